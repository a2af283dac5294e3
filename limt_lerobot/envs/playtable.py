"""The built-in play table: a PyBullet scene shaped like CALVIN's environment D.

``PlayTableEnv`` is a gymnasium env (registered as ``limt/PlayTable-v0``): a Franka Panda from
``pybullet_data`` (rendered through a low-polygon visual model: its visual meshes are pointed at the
collision meshes, about ten times faster with the tiny renderer) in front of a desk with a drawer, a
sliding door, a button that toggles a green LED and a switch that lights a lightbulb, plus three
blocks (red, blue, pink: scene D's sizes). One static camera looks at the desk from the front right
like CALVIN's static camera.

Control follows CALVIN's: 7-d relative Cartesian actions in [-1, 1]
(position x 0.02 m, euler x 0.05 rad) added to an internal target pose, the gripper binarised
(>= 0 open, < 0 close), 30 Hz control over 240 Hz physics (8 substeps), the fixtures' lights updated
once per step after physics. Two guards CALVIN lacks keep the target pose meaningful: it is clipped to
a workspace box and to ``max_target_lead`` (metres / radians) around the measured TCP pose, so an
arm pushing against a fixture cannot wind the target up far out of sight of the observation.

Observations: ``pixels`` (H, W, 3) uint8, ``agent_pos`` (7,) = ``robot_obs[:7]``, ``robot_obs`` (15,)
and ``scene_obs`` (24,) in CALVIN's layouts (``limt_lerobot.tasks.scene``). ``info`` carries
``is_success`` (the task registry's predicate on the state at the episode start or the last
``set_task`` and the current state) and ``task`` (the canonical task name).

The reward is 1.0 on steps where the task has succeeded (the paper's rewards live in
``limt_lerobot.tasks.rewards``); the episode terminates at the first success unless
``terminate_on_success=False`` (play recording). The arm's IK is PyBullet's null-space IK towards
CALVIN's neutral joints; at those joints this Panda's TCP is 3.5 cm higher than CALVIN's
longer-finger one, so ``robot_obs[7:14]`` and the TCP pose relate as for this robot, not CALVIN's.

The world geometry is built from the numbers in ``limt_lerobot.tasks.scene``; the contact points there are
where the scripted controller and the rewards put the TCP. The PyBullet world is ``playtable_scene.PlayScene``;
its generated URDFs (the low-poly Panda, the desk) come from ``playtable_assets``, cached in
``$LIMT_CACHE_DIR/playtable`` or a per-user temp folder, never in the tree.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from limt_lerobot.envs.playtable_scene import NEUTRAL_JOINTS, PlayScene
from limt_lerobot.tasks import registry as task_registry
from limt_lerobot.tasks import scene as S
from limt_lerobot.tasks.rules import Rule, StartDraw

GYM_ID = "limt/PlayTable-v0"
DEFAULT_MAX_EPISODE_STEPS = 360  # CALVIN's EP_LEN
DEFAULT_MAX_TARGET_LEAD = 0.05  # m (x 5 in rad): how far the target pose may run ahead of the TCP
STATE_BOUND = 10.0  # |robot_obs|, |scene_obs| bound of the observation space
# target-pose workspace (world frame): keeps the IK target in front of the robot, above the floor
WORKSPACE_LOW = np.array([-0.55, -0.65, 0.30])
WORKSPACE_HIGH = np.array([0.45, 0.25, 0.85])

# Where blocks may rest, as (x, y) footprint limits per spawn area: the table area stays in front of
# the sliding door, the two slider areas inside the cabinet.
_BLOCK_CONTAINERS = {
    "table": ((-0.43, 0.43), (-0.22, 0.0)),
    "slider_left": ((-0.40, 0.17), (0.02, 0.17)),
    "slider_right": ((-0.40, 0.17), (0.02, 0.17)),
}


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def _block_footprint_ok(name: str, x: float, y: float, yaw: float, container) -> bool:
    sx, sy, _ = S.BLOCK_SIZES[name]
    c, s = abs(math.cos(yaw)), abs(math.sin(yaw))
    ex, ey = (c * sx + s * sy) / 2, (s * sx + c * sy) / 2
    (x0, x1), (y0, y1) = container
    return x0 <= x - ex and x + ex <= x1 and y0 <= y - ey and y + ey <= y1


class PlayTableEnv(gym.Env):
    """Gymnasium env of the play table; see the module docstring.

    Args:
        task: canonical task name from ``limt_lerobot.tasks.registry.PLAY_TASKS`` (default ``open_drawer``).
        image_size: side of the square static-camera image (64 = the paper's input; 200 = CALVIN's).
        render_mode: only ``"rgb_array"`` (``render()`` returns the last camera frame).
        instruction_split: which instructions an episode draws from (``limt_lerobot.tasks.registry``): ``"train"``
            (a random training paraphrase per episode), ``"dev"`` / ``"test"`` (a random development / test
            instruction per episode) or ``"val"`` (the one validation instruction, the first of ``dev``).
        terminate_on_success: end the episode (``terminated=True``) at the first successful step.
        max_target_lead: how far (metres, and x 5 in radians) the internal target pose may run ahead of
            the measured TCP pose.
        robot_noise: half-width (rad) of the uniform noise on the neutral arm joints at reset.

    ``reset(options=...)`` takes ``task``, ``instruction``, and ``robot_obs`` with ``scene_obs`` (a recorded
    state, as CALVIN's ``reset(robot_obs, scene_obs)``: the controller's target starts at the restored pose).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": S.CONTROL_HZ}

    def __init__(
        self,
        task: str = "open_drawer",
        image_size: int = 64,
        render_mode: str | None = "rgb_array",
        instruction_split: str = "train",
        terminate_on_success: bool = True,
        max_target_lead: float = DEFAULT_MAX_TARGET_LEAD,
        robot_noise: float = 0.04,
    ):
        super().__init__()
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is not supported; use 'rgb_array' (or None)")
        if instruction_split not in task_registry.INSTRUCTION_SPLITS:
            raise ValueError(
                f"instruction_split {instruction_split!r} must be one of "
                f"{', '.join(task_registry.INSTRUCTION_SPLITS)}"
            )
        if int(image_size) < 8:
            raise ValueError(f"image_size {image_size!r} is too small; use e.g. 64 or 200")
        self._task = self._play_task(task)
        self.render_mode = render_mode
        self.image_size = int(image_size)
        self.instruction_split = instruction_split
        self.terminate_on_success = bool(terminate_on_success)
        self.max_target_lead = float(max_target_lead)
        self.robot_noise = float(robot_noise)
        self.action_space = spaces.Box(-1.0, 1.0, (7,), np.float32)
        lim = STATE_BOUND  # loose finite bounds: metres, radians, 0/1 light states all lie well inside
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Box(0, 255, (self.image_size, self.image_size, 3), np.uint8),
                "agent_pos": spaces.Box(-lim, lim, (S.PROPRIO_DIM,), np.float32),
                "robot_obs": spaces.Box(-lim, lim, (S.ROBOT_OBS_DIM,), np.float32),
                "scene_obs": spaces.Box(-lim, lim, (S.SCENE_OBS_DIM,), np.float32),
            }
        )
        self.scene = PlayScene(self.image_size)
        # until the first reset: the split's first instruction
        self.task_description = self.split_instructions[0]
        self._start_scene = np.zeros(S.SCENE_OBS_DIM, np.float32)
        self._robot = np.zeros(S.ROBOT_OBS_DIM, np.float32)
        self._scene_obs = np.zeros(S.SCENE_OBS_DIM, np.float32)
        self._pixels = np.zeros((self.image_size, self.image_size, 3), np.uint8)
        self._target_pos = np.zeros(3)
        self._target_euler = np.zeros(3)
        self._success = False

    # ------------------------------------------------------------ task and instruction
    @staticmethod
    def _play_task(name) -> task_registry.Task:
        if name not in task_registry.PLAY_TASKS:
            raise ValueError(
                f"unknown play-table task {name!r}; known tasks: {', '.join(task_registry.PLAY_TASKS)}"
            )
        return task_registry.get_task(name)

    @property
    def task_name(self) -> str:
        """Canonical name of the current task (e.g. ``open_drawer``)."""
        return self._task.name

    @property
    def task(self) -> str:
        """The current instruction (LeRobot falls back to ``task`` when ``task_description`` is missing)."""
        return self.task_description

    def _pick_instruction(self, instruction: str | None) -> str:
        if instruction is not None:
            if not isinstance(instruction, str) or not instruction.strip():
                raise ValueError(f"instruction must be a non-empty string, got {instruction!r}")
            return instruction
        texts = self.split_instructions
        return texts[int(self.np_random.integers(len(texts)))]

    @property
    def split_instructions(self) -> tuple[str, ...]:
        """The instructions of the current task in this env's ``instruction_split``."""
        texts = self._task.instructions_of(self.instruction_split)
        if not texts:
            raise ValueError(f"task {self._task.name!r} has no {self.instruction_split!r} instructions")
        return texts

    def set_task(self, name: str, instruction: str | None = None) -> None:
        """Switch to task ``name`` mid-episode; success is then measured from the current state."""
        self._task = self._play_task(name)
        self.task_description = self._pick_instruction(instruction)
        self._start_scene = self._scene_obs.copy()
        self._success = False

    # ------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        # LeRobot's rollout marks a new rollout with this flag; it needs no action here.
        options.pop("lerobot_new_rollout", None)
        unknown = set(options) - {"task", "instruction", "robot_obs", "scene_obs"}
        if unknown:
            raise ValueError(
                f"unknown reset options {sorted(unknown)}; accepted: 'task', 'instruction', 'robot_obs', 'scene_obs'"
            )
        if options.get("task") is not None:
            self._task = self._play_task(options["task"])
        if options.get("robot_obs") is not None or options.get("scene_obs") is not None:
            self._restore(options.get("robot_obs"), options.get("scene_obs"))
        else:
            self._sample_start()
        self._target_pos = self._robot[0:3].astype(np.float64)
        self._target_euler = self._robot[3:6].astype(np.float64)
        self.task_description = self._pick_instruction(options.get("instruction"))
        self._start_scene = self._scene_obs.copy()
        self._success = False
        self._pixels = self.scene.render()
        return self._obs(), self._info()

    def _restore(self, robot_obs, scene_obs) -> None:
        """Put the world in a recorded state (CALVIN's ``reset(robot_obs, scene_obs)``): arm joints and gripper
        from ``robot_obs`` (15,), fixtures, LED and block poses from ``scene_obs`` (24,); the lightbulb follows
        the switch, as it does when the scene steps."""
        if robot_obs is None or scene_obs is None:
            raise ValueError("reset options 'robot_obs' and 'scene_obs' restore a state together; pass both")
        robot = np.asarray(robot_obs, np.float64).reshape(-1)
        scene = np.asarray(scene_obs, np.float64).reshape(-1)
        if robot.shape != (S.ROBOT_OBS_DIM,) or scene.shape != (S.SCENE_OBS_DIM,):
            raise ValueError(
                f"reset option 'robot_obs' must hold {S.ROBOT_OBS_DIM} values and 'scene_obs' {S.SCENE_OBS_DIM}; "
                f"got {robot.size} and {scene.size}"
            )
        blocks = [(scene[6 + 6 * i : 9 + 6 * i], scene[9 + 6 * i : 12 + 6 * i]) for i in range(3)]
        self.scene.set_state(
            robot[7:14], scene[0:4], int(scene[5] > 0.5), blocks, gripper_open=robot[14] >= 0
        )
        self._robot, self._scene_obs = self.scene.read()

    def _sample_start(self) -> None:
        rng = self.np_random
        for _ in range(100):
            fixtures, led, blocks = self._sample_scene(self._task.rule, rng)
            joints = np.asarray(NEUTRAL_JOINTS) + rng.uniform(-self.robot_noise, self.robot_noise, 7)
            self.scene.set_state(joints, fixtures, led, blocks)
            self._robot, self._scene_obs = self.scene.read()
            if self._task.feasible(self._scene_obs) and not self._task.success(
                self._scene_obs, self._scene_obs
            ):
                break
        else:  # pragma: no cover - the samplers below are built to be feasible
            raise RuntimeError(f"could not sample a feasible start state for task {self._task.name!r}")

    def step(self, action):
        a = self._check_action(action)
        robot = self._robot
        lead = self.max_target_lead
        self._target_pos = np.clip(self._target_pos + a[:3] * S.MAX_REL_POS, WORKSPACE_LOW, WORKSPACE_HIGH)
        self._target_pos = np.clip(self._target_pos, robot[0:3] - lead, robot[0:3] + lead)
        euler = robot[3:6]
        self._target_euler = euler + np.clip(
            _wrap(self._target_euler + a[3:6] * S.MAX_REL_ORN - euler), -5 * lead, 5 * lead
        )
        sc = self.scene
        quat = sc.p.getQuaternionFromEuler(self._target_euler)
        sc.command_joints(sc.ik(self._target_pos, quat), float(S.gripper_command(a[S.ACTION_GRIPPER])))
        sc.simulate()
        self._robot, self._scene_obs = sc.read()
        self._success = self._task.success(self._start_scene, self._scene_obs)
        self._pixels = sc.render()
        terminated = self._success and self.terminate_on_success
        return self._obs(), float(self._success), terminated, False, self._info()

    def render(self):
        return self._pixels.copy() if self.render_mode == "rgb_array" else None

    def close(self):
        if getattr(self, "scene", None) is not None:
            self.scene.close()
            self.scene = None

    # ------------------------------------------------------------ helpers
    def _obs(self) -> dict:
        return {
            "pixels": self._pixels,
            "agent_pos": self._robot[: S.PROPRIO_DIM].copy(),
            "robot_obs": self._robot.copy(),
            "scene_obs": self._scene_obs.copy(),
        }

    def _info(self) -> dict:
        return {"is_success": bool(self._success), "task": self._task.name}

    @staticmethod
    def _check_action(action) -> np.ndarray:
        try:
            a = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"action {action!r} is not a numeric array of shape (7,)") from None
        if a.shape != (7,):
            raise ValueError(
                f"action {action!r} has shape {a.shape}; expected (7,): dpos (3), deuler (3), gripper"
            )
        if not np.all(np.isfinite(a)):
            raise ValueError(f"action {action!r} contains NaN or inf")
        return np.clip(a, -1.0, 1.0)

    # ------------------------------------------------------------ start-state sampling
    def _sample_scene(self, rule: Rule, rng: np.random.Generator):
        """Fixture joints (slider, drawer, button, switch), LED state and block poses: uniform, then
        changed by the task's ``rule`` (``Rule.start_draw``) where the task needs it to be feasible."""
        R = S.JOINT_RANGES
        draw = StartDraw(
            slider=rng.uniform(*R["slider"]),
            drawer=rng.uniform(*R["drawer"]),
            switch=rng.uniform(*R["switch"]),
            led=int(rng.integers(2)),
        )
        draw = rule.start_draw(draw, rng)
        switch = draw.switch
        if abs(switch - S.SWITCH_THRESHOLD) < 0.01:  # no switch resting right at the threshold
            switch = S.SWITCH_THRESHOLD + math.copysign(0.01, switch - S.SWITCH_THRESHOLD)
        blocks = self._sample_blocks(rng, draw.pushed, draw.push_side)
        return (draw.slider, draw.drawer, 0.0, switch), draw.led, blocks

    @staticmethod
    def _sample_blocks(rng, pushed: str | None, push_side: str | None):
        """Non-overlapping block poses on scene D's spawn areas (uniform yaw); a block to push starts in
        ``scene.PUSH_START_AREAS[push_side]`` (room to move 0.1 m that way), the others in the cabinet."""
        placed: list[tuple[float, float]] = []
        poses = []
        areas = tuple(S.BLOCK_AREAS)
        for name in S.BLOCKS:
            for _ in range(1000):
                if pushed is not None:
                    area = "table" if name == pushed else areas[1 + int(rng.integers(2))]
                else:
                    area = areas[int(rng.integers(len(areas)))]
                (x0, x1), (y0, y1) = S.BLOCK_AREAS[area]
                if name == pushed:
                    (x0, x1), (y0, y1) = S.PUSH_START_AREAS[push_side]
                x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
                yaw = rng.uniform(-math.pi, math.pi)
                if not _block_footprint_ok(name, x, y, yaw, _BLOCK_CONTAINERS[area]):
                    continue
                if any((x - px) ** 2 + (y - py) ** 2 < 0.09**2 for px, py in placed):
                    continue
                break
            placed.append((x, y))
            z = S.DESK_TOP_Z + S.BLOCK_SIZES[name][2] / 2 + 1e-4
            poses.append(((x, y, z), (0.0, 0.0, yaw)))
        return poses


def make_playtable_env(disable_env_checker: bool = True, **gym_kwargs) -> gym.Env:
    """``gym.make("limt/PlayTable-v0", **gym_kwargs)`` after importing the registration. A module-level
    function, so vector envs can pickle it (AsyncVectorEnv's forkserver workers import only this light
    module, not the LeRobot plugin)."""
    import limt_lerobot.envs  # noqa: F401  (registers the gym id)

    return gym.make(GYM_ID, disable_env_checker=disable_env_checker, **gym_kwargs)
