"""Scripted play: where it is recorded (``PlayBackend``: the built-in play table or CALVIN's scene D, with the
tasks its scripted expert performs there, their instructions and the geometry of its rewards) and one recorded
sequence of chained play tasks (``play_sequence``), which ``limt-dataset record-play`` annotates and writes.
"""

from __future__ import annotations

import contextlib
import os
import sys
from dataclasses import dataclass

import numpy as np

from limt_lerobot.data import BadInputError
from limt_lerobot.tasks.registry import PLAY_TASKS, get_task

ENVS = ("playtable", "calvin")

DEFAULT_MAX_TASK_STEPS = 200
DEFAULT_RANDOM_SEGMENT_STEPS = 16


@dataclass
class PlaySequence:
    """One recorded sequence: images (T, H, W, 3), robot_obs (T, 15), scene_obs (T, 24), actions (T, 7),
    per-frame task names and instructions, and the frame each sub-task began."""

    images: np.ndarray
    robot_obs: np.ndarray
    scene_obs: np.ndarray
    actions: np.ndarray
    task_names: list[str]
    instructions: list[str]
    segment_start: np.ndarray
    attempts: list[tuple[str, int, int, bool]]  # (task, first frame, frames, controller's own success)
    imitate: np.ndarray | None = None  # (T,) bool: False on random-action frames (None: no random segments)


@dataclass(frozen=True)
class PlayBackend:
    """Where play is recorded: the env, the tasks its scripted expert performs there, their instructions and
    the geometry its rewards use."""

    name: str
    tasks: tuple[str, ...]
    geometry: str

    def make_env(self, image_size: int):
        with _quiet_stdout():
            if self.name == "calvin":
                from limt_lerobot.envs.calvin import CalvinEnv

                return CalvinEnv(task=self.tasks[0], image_size=image_size, terminate_on_success=False)
            from limt_lerobot.envs.playtable import PlayTableEnv

            return PlayTableEnv(task=self.tasks[0], image_size=image_size, terminate_on_success=False)

    def make_controller(self, noise_std: float, seed: int):
        from limt_lerobot.envs.scripted import ScriptedController

        if self.name == "calvin":  # CALVIN's robot neither bounds its target pose nor lets it lead
            return ScriptedController(
                noise_std=noise_std, seed=seed, geometry=self.geometry, max_target_lead=None, workspace=None
            )
        return ScriptedController(noise_std=noise_std, seed=seed)

    def train_instructions(self, task: str) -> tuple[str, ...]:
        if self.name == "calvin":
            from limt_lerobot.tasks import calvin_language

            return calvin_language.train_instructions(task)
        return get_task(task).train_instructions

    def val_instruction(self, task: str) -> str:
        if self.name == "calvin":
            from limt_lerobot.tasks import calvin_language

            return calvin_language.val_instruction(task)
        return get_task(task).val_instruction


def play_backend(env: str) -> PlayBackend:
    """The recorder's backend for ``--env`` (``playtable`` or ``calvin``)."""
    if env == "playtable":
        return PlayBackend("playtable", PLAY_TASKS, "playtable")
    if env == "calvin":
        from limt_lerobot.envs.calvin import CALVIN_PLAY_TASKS, GEOMETRY, require_calvin_env

        require_calvin_env()
        return PlayBackend("calvin", CALVIN_PLAY_TASKS, GEOMETRY)
    raise BadInputError(f"--env must be one of {', '.join(ENVS)}, got {env!r}")


def _pick(
    rng: np.random.Generator,
    scene_obs: np.ndarray,
    exclude: str | None,
    tasks=PLAY_TASKS,
    geometry: str | None = None,
) -> str:
    feasible = [t for t in tasks if t != exclude and get_task(t).feasible(scene_obs, geometry)]
    if not feasible:
        feasible = [t for t in tasks if t != exclude]
    return feasible[int(rng.integers(len(feasible)))]


def random_instruction(rng: np.random.Generator, task: str, backend: PlayBackend | None = None) -> str:
    """One of ``task``'s training instructions in ``backend`` (the play table's by default), drawn with ``rng``."""
    train = (backend or play_backend("playtable")).train_instructions(task)
    return train[int(rng.integers(len(train)))]


def play_sequence(
    env,
    controller,
    rng: np.random.Generator,
    length: int,
    max_task_steps: int = DEFAULT_MAX_TASK_STEPS,
    tasks=PLAY_TASKS,
    backend: PlayBackend | None = None,
    random_segments: float = 0.0,
    random_segment_steps: int = DEFAULT_RANDOM_SEGMENT_STEPS,
) -> PlaySequence:
    """Record ``length`` frames of chained play tasks in ``env`` (a PlayTableEnv, or a CalvinEnv with the
    calvin ``backend``, whose tasks and instructions are then used). With ``random_segments`` = p, each task
    (the first included) is preceded with probability p by ``random_segment_steps`` uniform random actions (the
    diagnostics' random baseline), labeled with that task and flagged in ``imitate``; with p = 0 the random
    stream, and so the recording, is that of a recorder without the option."""
    if backend is not None:
        tasks = backend.tasks
    geometry = backend.geometry if backend is not None else None
    first = tasks[int(rng.integers(len(tasks)))]
    obs, _ = env.reset(seed=int(rng.integers(2**31)), options={"task": first})
    h, w = obs["pixels"].shape[:2]
    images = np.empty((length, h, w, 3), np.uint8)
    robot = np.empty((length, 15), np.float32)
    scene = np.empty((length, 24), np.float32)
    actions = np.empty((length, 7), np.float32)
    names, texts = [], []
    seg = np.zeros(length, np.int64)
    imitate = np.ones(length, bool)
    attempts = []

    def random_steps() -> int:
        return random_segment_steps if random_segments > 0 and rng.random() < random_segments else 0

    task, text, start, success = first, random_instruction(rng, first, backend), 0, False
    controller.reset(task, seed=int(rng.integers(2**31)))
    env.set_task(task, text)
    flail = random_steps()
    for t in range(length):
        images[t], robot[t], scene[t] = obs["pixels"], obs["robot_obs"], obs["scene_obs"]
        if flail:
            a = rng.uniform(-1.0, 1.0, 7).astype(np.float32)
            imitate[t] = False
        else:
            a = np.asarray(controller.act(obs), np.float32)
        actions[t] = a
        names.append(task)
        texts.append(text)
        seg[t] = start
        obs, _, _, _, info = env.step(a)
        if flail:
            flail -= 1
            if not flail:  # the expert starts the task from wherever the random actions left the scene
                start, success = t + 1, False
                controller.reset(task, seed=int(rng.integers(2**31)))
            continue
        success = success or bool(info.get("is_success"))
        if controller.done or t + 1 - start >= max_task_steps:
            attempts.append((task, start, t + 1 - start, success))
            task = _pick(rng, obs["scene_obs"], task, tasks, geometry)
            text, start, success = random_instruction(rng, task, backend), t + 1, False
            controller.reset(task, seed=int(rng.integers(2**31)))
            env.set_task(task, text)
            flail = random_steps()
    attempts.append((task, start, length - start, success))
    return PlaySequence(
        images, robot, scene, actions, names, texts, seg, attempts, imitate if random_segments > 0 else None
    )


@contextlib.contextmanager
def _quiet_stdout():
    """Hide what PyBullet's C code prints on import and connect ("pybullet build time", "argv[0]=")."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)
