"""The task registry: the only place that knows a task's instructions, success rule and reward.

Every consumer asks here: the play table (feasible resets, ``info["is_success"]``), the dataset
converter and relabeling (canonical names, rewards), the world-model training (relabeling on the
batch) and the evaluation (validation instructions).

* ``TARGET_TASKS``: the six tasks of the paper, in the order of its task weights w.
* ``PLAY_TASKS``: targets plus the other tasks the play table and its scripted controller perform;
  each has this project's own training paraphrases (at least ten) and one held-out validation
  instruction that appears in no training list (``limt_lerobot.tasks.paraphrases``).
* ``CALVIN_ONLY_TASKS``: the rest of CALVIN's 34 task names, so that converted CALVIN data keeps
  its canonical names (its instructions come from CALVIN's own annotation files). Their success
  rules need contact information that ``scene_obs`` alone does not carry, so CALVIN's annotations
  decide them; their rewards have a distance term and, where one scene value measures progress, a
  progress term.

Each task holds its rule object (``limt_lerobot.tasks.rules``: door, light, push, rotate, lift or
contact), which decides success (CALVIN's semantics, relative to the state at the start of the episode
or at the last task switch), feasibility from a start state and the play table's start-state draw; the
env and the scripted controller read the rule, not the task's name.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from limt_lerobot.tasks import calvin_language
from limt_lerobot.tasks import scene as S
from limt_lerobot.tasks.geometry import GEOMETRIES, Geometry, get_geometry
from limt_lerobot.tasks.instruction_text import normalize_instruction
from limt_lerobot.tasks.paraphrases import (
    EVALUATION_INSTRUCTIONS,
    FIXTURE_INSTRUCTIONS,
    block_push_instructions,
)
from limt_lerobot.tasks.rules import (
    DOOR_THRESHOLDS,
    NO_STATE_RULE,
    ContactRule,
    DoorRule,
    LiftRule,
    LightRule,
    PushRule,
    RotateRule,
    Rule,
)


@dataclass(frozen=True)
class RewardSpec:
    """The paper's reward for one task (appendix, "Reward Functions").

    ``kind="boolean"``: R_b = 1 - |(theta - g) * f_s| + beta_b * 1[scene[scene_index] == desired].
    ``kind="continuous"``: R_c = 1 - |(theta - g) * f_s| + beta_c * sign(desired - s_prev) * (s - s_prev),
    with s = scene[scene_index]; ``scene_index=None`` drops the progress term.

    The goal pose g (7,) follows the scene: g = goal_base + sum(coef * scene[i]) over
    ``goal_terms`` entries (pose_dim, scene_index, coef), so the goal tracks a moving drawer handle
    or block. Orientation goals are compared with angle wrapping.
    """

    kind: Literal["boolean", "continuous"]
    goal_base: tuple[float, ...]
    goal_terms: tuple[tuple[int, int, float], ...] = ()
    scene_index: int | None = None
    desired: float = 0.0

    def goal_pose(self, scene_obs: np.ndarray) -> np.ndarray:
        """Goal end-effector pose g for scene state(s) ``scene_obs`` (..., 24) -> (..., 7)."""
        scene_obs = np.asarray(scene_obs, dtype=np.float32)
        g = np.broadcast_to(np.asarray(self.goal_base, np.float32), scene_obs.shape[:-1] + (7,)).copy()
        for dim, idx, coef in self.goal_terms:
            g[..., dim] += coef * scene_obs[..., idx]
        return g


@dataclass(frozen=True)
class Task:
    name: str
    train_instructions: tuple[str, ...]
    val_instruction: str | None
    rewards: dict[str, RewardSpec] = field(repr=False)  # geometry name -> the reward in that environment
    is_target: bool = False
    in_playtable: bool = True
    rule: Rule = field(default_factory=ContactRule)  # success, feasibility, start states (task_rules)
    more_dev_instructions: tuple[str, ...] = ()
    test_instructions: tuple[str, ...] = ()

    @property
    def reward(self) -> RewardSpec:
        """The reward in the play table's geometry (``reward_in`` for another environment's)."""
        return self.rewards["playtable"]

    def reward_in(self, geometry: str | Geometry | None = None) -> RewardSpec:
        """The reward with goal poses in ``geometry``'s positions (``limt_lerobot.tasks.geometry``)."""
        return self.rewards[get_geometry(geometry).name]

    def success(self, start_scene_obs: np.ndarray, scene_obs: np.ndarray) -> bool:
        """CALVIN's success rule on (start, current) ``scene_obs`` (24,)."""
        return bool(self.success_batch(np.asarray(start_scene_obs)[None], np.asarray(scene_obs)[None])[0])

    def success_batch(self, start_scene_obs: np.ndarray, scene_obs: np.ndarray) -> np.ndarray:
        """Vectorised success rule: (B, 24), (B, 24) -> (B,) bool."""
        start = np.asarray(start_scene_obs, dtype=np.float64)
        now = np.asarray(scene_obs, dtype=np.float64)
        if start.shape[-1] != S.SCENE_OBS_DIM or now.shape[-1] != S.SCENE_OBS_DIM:
            raise ValueError(
                f"{self.name}: scene_obs must have {S.SCENE_OBS_DIM} values, got {start.shape} "
                f"and {now.shape}"
            )
        if not self.rule.state_based:
            raise ValueError(f"task {self.name!r} has {NO_STATE_RULE}")
        return self.rule.success(start, now)

    def feasible(self, scene_obs: np.ndarray, geometry: str | Geometry | None = None) -> bool:
        """Whether a start state ``scene_obs`` (24,) lets this task succeed under its rule, in ``geometry``'s
        environment (the play table's by default)."""
        return self.rule.feasible(np.asarray(scene_obs, dtype=np.float64), get_geometry(geometry))

    @property
    def dev_instructions(self) -> tuple[str, ...]:
        """The development set: the validation instruction first, then the others; every choice of recipe,
        lever and checkpoint is made on it."""
        return ((self.val_instruction,) if self.val_instruction else ()) + self.more_dev_instructions

    def instructions_of(self, split: str) -> tuple[str, ...]:
        """The instructions of ``split``: ``train``, ``dev``, ``test`` (or ``val``: the validation one)."""
        sets = {
            "train": self.train_instructions,
            "dev": self.dev_instructions,
            "test": self.test_instructions,
            "val": self.dev_instructions[:1],
        }
        if split not in sets:
            raise ValueError(f"instruction split {split!r} must be one of {', '.join(INSTRUCTION_SPLITS)}")
        return sets[split]

    @property
    def instructions(self) -> tuple[str, ...]:
        """Every instruction that names this task (training, development and test)."""
        return self.train_instructions + self.dev_instructions + self.test_instructions


# ------------------------------------------------------------------------------ reward specs
def _fixture_goal(geo: Geometry, fixture, joint_index: int, offset=(0.0, 0.0, 0.0)):
    """Goal pose at a fixture's contact point (plus ``offset``: where the fingers work it), tracking its joint."""
    px, py, pz = fixture.point
    base = (px + offset[0], py + offset[1], pz + offset[2], *geo.tcp_euler, 0.0)
    terms = tuple((d, joint_index, c) for d, c in enumerate(fixture.direction) if c != 0.0)
    return base, terms


def _block_goal(geo: Geometry, block: str, x_offset: float, z_offset: float = 0.0):
    sl = S.BLOCK_SLICES[block]
    base = (x_offset, 0.0, z_offset, *geo.tcp_euler, 0.0)
    return base, ((0, sl.start, 1.0), (1, sl.start + 1, 1.0), (2, sl.start + 2, 1.0))


def _goals(geo: Geometry) -> dict[str, tuple]:
    """Goal poses of the fixture tasks in one geometry. The fingers push the door from beside its handle
    (the +x side to move it left, -x to move it right) and press the switch down from just above its knob."""
    push = geo.slider_push_offset
    return {
        "drawer": _fixture_goal(geo, geo.drawer_handle, S.DRAWER),
        "slider_left": _fixture_goal(geo, geo.slider_handle, S.SLIDER, (push, 0.0, 0.0)),
        "slider_right": _fixture_goal(geo, geo.slider_handle, S.SLIDER, (-push, 0.0, 0.0)),
        "switch": _fixture_goal(geo, geo.switch_handle, S.SWITCH),
        "switch_down": _fixture_goal(geo, geo.switch_handle, S.SWITCH, geo.switch_press_offset),
        "button": _fixture_goal(geo, geo.button_top, S.BUTTON),
        "neutral": (tuple(S.NEUTRAL_ROBOT_OBS[:6]) + (0.0,), ()),
    }


def _spec(kind, goal, scene_index=None, desired=0.0) -> RewardSpec:
    return RewardSpec(
        kind=kind, goal_base=goal[0], goal_terms=goal[1], scene_index=scene_index, desired=desired
    )


# ------------------------------------------------------------------------------ instructions
# Instruction splits (issue 16's protocol): ``train`` the paraphrases the methods learn from, ``dev`` the
# validation instruction and the others of ``paraphrases.EVALUATION_INSTRUCTIONS`` (every choice of recipe,
# lever and checkpoint is made on them), ``test`` instructions written for the final tables only.
INSTRUCTION_SPLITS: tuple[str, ...] = ("train", "dev", "test", "val")


# ------------------------------------------------------------------------------ the registry
TARGET_TASKS: tuple[str, ...] = (
    "open_drawer",
    "close_drawer",
    "move_slider_left",
    "move_slider_right",
    "turn_on_lightbulb",
    "turn_on_led",
)
TASK_WEIGHTS: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 2.0 / 3.0, 2.0 / 3.0)  # paper's w, same order


def _build() -> dict[str, Task]:
    t: dict[str, Task] = {}

    def add(name, reward, rule, instructions=None, in_playtable=True):
        """``reward``: geometry -> RewardSpec (built for every known geometry)."""
        train, val = instructions if instructions else ((), None)
        rewards = {g.name: reward(g) for g in GEOMETRIES.values()}
        dev, test = EVALUATION_INSTRUCTIONS.get(name, ((), ()))
        t[name] = Task(name, tuple(train), val, rewards, name in TARGET_TASKS, in_playtable, rule, dev, test)

    def fixture(kind, goal, scene_index, desired):
        return lambda geo: _spec(kind, _goals(geo)[goal], scene_index, desired)

    # start ranges: where the play table puts the joint, clear of the threshold and of the far end
    drawer_hi, slider_hi = S.JOINT_RANGES["drawer"][1], S.JOINT_RANGES["slider"][1]
    switch_hi = S.JOINT_RANGES["switch"][1]
    drawer_th, slider_th = DOOR_THRESHOLDS["drawer"], DOOR_THRESHOLDS["slider"]
    add(
        "open_drawer",
        fixture("continuous", "drawer", S.DRAWER, drawer_hi),
        DoorRule("drawer", drawer_th, (0.0, 0.05)),
        FIXTURE_INSTRUCTIONS["open_drawer"],
    )
    add(
        "close_drawer",
        fixture("continuous", "drawer", S.DRAWER, 0.0),
        DoorRule("drawer", -drawer_th, (0.17, drawer_hi)),
        FIXTURE_INSTRUCTIONS["close_drawer"],
    )
    add(
        "move_slider_left",
        fixture("continuous", "slider_left", S.SLIDER, slider_hi),
        DoorRule("slider", slider_th, (0.0, 0.07)),
        FIXTURE_INSTRUCTIONS["move_slider_left"],
    )
    add(
        "move_slider_right",
        fixture("continuous", "slider_right", S.SLIDER, 0.0),
        DoorRule("slider", -slider_th, (0.21, slider_hi)),
        FIXTURE_INSTRUCTIONS["move_slider_right"],
    )
    add(
        "turn_on_lightbulb",
        fixture("boolean", "switch", S.LIGHTBULB, 1.0),
        LightRule("lightbulb", 0, 1, (0.0, 0.025)),
        FIXTURE_INSTRUCTIONS["turn_on_lightbulb"],
    )
    add(
        "turn_on_led",
        fixture("boolean", "button", S.LED, 1.0),
        LightRule("led", 0, 1),
        FIXTURE_INSTRUCTIONS["turn_on_led"],
    )
    add(
        "turn_off_lightbulb",
        fixture("boolean", "switch_down", S.LIGHTBULB, 0.0),
        LightRule("lightbulb", 1, 0, (0.065, switch_hi)),
        FIXTURE_INSTRUCTIONS["turn_off_lightbulb"],
    )
    add(
        "turn_off_led",
        fixture("boolean", "button", S.LED, 0.0),
        LightRule("led", 1, 0),
        FIXTURE_INSTRUCTIONS["turn_off_led"],
    )
    for color in S.BLOCKS:
        sl = S.BLOCK_SLICES[color]
        for side, direction in (("left", -1.0), ("right", 1.0)):
            # the effector pushes from the far side of the block, so the goal sits opposite the motion
            add(
                f"push_{color}_block_{side}",
                lambda geo, c=color, d=direction, i=sl.start: _spec(
                    "continuous", _block_goal(geo, c, -d * 0.04, 0.01), i, d * 10.0
                ),
                PushRule(color, direction),
                block_push_instructions(color, side),
            )
    # CALVIN-only names (no play-table instructions)
    for color in S.BLOCKS:
        sl = S.BLOCK_SLICES[color]
        for side, direction in (("left", 1.0), ("right", -1.0)):  # CALVIN: left = counter-clockwise yaw
            add(
                f"rotate_{color}_block_{side}",
                lambda geo, c=color, d=direction, i=sl.start + 5: _spec(
                    "continuous", _block_goal(geo, c, 0.0, 0.02), i, d * 10.0
                ),
                RotateRule(color, direction),
                in_playtable=False,
            )
        for surface in ("table", "slider", "drawer"):
            add(
                f"lift_{color}_block_{surface}",
                lambda geo, c=color, i=sl.start + 2: _spec(
                    "continuous", _block_goal(geo, c, 0.0, 0.0), i, 10.0
                ),
                LiftRule(color),
                in_playtable=False,
            )
    for name in ("place_in_slider", "place_in_drawer", "stack_block", "unstack_block", "push_into_drawer"):
        add(name, lambda geo: _spec("continuous", _goals(geo)["neutral"]), ContactRule(), in_playtable=False)
    return t


TASKS: dict[str, Task] = _build()
PLAY_TASKS: tuple[str, ...] = tuple(n for n, task in TASKS.items() if task.in_playtable)
CALVIN_ONLY_TASKS: tuple[str, ...] = tuple(n for n, task in TASKS.items() if not task.in_playtable)
ALL_TASKS: tuple[str, ...] = tuple(TASKS)  # stable order: a task's integer id is its index here

_BY_INSTRUCTION: dict[str, str] = {}
for _task in TASKS.values():
    for _text in _task.instructions:
        if normalize_instruction(_text) in _BY_INSTRUCTION:
            raise AssertionError(f"instruction {_text!r} belongs to two tasks")
        _BY_INSTRUCTION[normalize_instruction(_text)] = _task.name


def get_task(name: str) -> Task:
    """The registered task ``name``; a ValueError names the value and the known tasks otherwise."""
    try:
        return TASKS[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown task {name!r}; known tasks: {', '.join(ALL_TASKS)}") from None


def task_index(name: str) -> int:
    """Integer id of a task (its position in ``ALL_TASKS``)."""
    get_task(name)
    return ALL_TASKS.index(name)


def task_of_instruction(text: str) -> str | None:
    """Task name of one of this registry's instructions (training or held-out) or of one of CALVIN's own
    directives for the CALVIN backend's tasks (``limt_lerobot.tasks.calvin_language``), else None; compared after
    ``normalize_instruction``."""
    return _BY_INSTRUCTION.get(normalize_instruction(text)) or calvin_language.task_of(text)


def calvin_instructions_of(task: str, split: str) -> tuple[str, ...]:
    """The instructions of ``split`` for ``task`` in CALVIN D: ``train`` CALVIN's training directives, ``test`` its
    validation directive (the paper's evaluation), ``dev`` this registry's development instructions of the task
    (this project's wording, in none of CALVIN's lists) and ``val`` the first of them (as in the play table:
    ``val`` is never the test set)."""
    if split == "train":
        return calvin_language.train_instructions(task)
    if split == "test":
        return (calvin_language.val_instruction(task),)
    if split in ("dev", "val"):
        dev = get_task(task).dev_instructions
        return dev[:1] if split == "val" else dev
    raise ValueError(f"instruction split {split!r} must be one of {', '.join(INSTRUCTION_SPLITS)}")
