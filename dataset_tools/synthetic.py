"""Small CALVIN-format split directories for tests and benchmarks, written from the documented format.

``make_synthetic_split`` scripts scene-state trajectories that perform play-table tasks (the drawer
opens, the slider moves, the lights toggle, a block is pushed), renders a cheap image per frame from
the state, and annotates the windows with ``annotate`` (the registry's success rules) plus, optionally,
one window of a CALVIN-only task (whose success only an annotation can tell). The play-table variant
of the same writer lives in ``record_play.export_calvin_split`` (real rendered rollouts).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dataset_tools.annotate import annotate
from dataset_tools.calvin_format import write_frame, write_split_meta
from limt_lerobot.tasks import scene as S
from limt_lerobot.tasks.registry import get_task

# task -> (scene index, from, to); lights also move their switch/button joint
_MOVES = {
    "open_drawer": (S.DRAWER, 0.0, 0.2),
    "close_drawer": (S.DRAWER, 0.2, 0.0),
    "move_slider_left": (S.SLIDER, 0.02, 0.26),
    "move_slider_right": (S.SLIDER, 0.26, 0.02),
    "turn_on_lightbulb": (S.LIGHTBULB, 0.0, 1.0),
    "turn_off_lightbulb": (S.LIGHTBULB, 1.0, 0.0),
    "turn_on_led": (S.LED, 0.0, 1.0),
    "turn_off_led": (S.LED, 1.0, 0.0),
    "push_red_block_right": (S.BLOCK_SLICES["red"].start, 0.05, 0.2),
    "push_blue_block_left": (S.BLOCK_SLICES["blue"].start, 0.25, 0.1),
}
TASK_CYCLE = tuple(_MOVES)


def initial_scene() -> np.ndarray:
    s = np.zeros(S.SCENE_OBS_DIM)
    s[S.BLOCK_SLICES["red"]] = (0.05, -0.12, 0.46, 0.0, 0.0, 1.57)
    s[S.BLOCK_SLICES["blue"]] = (0.25, -0.10, 0.46, 0.0, 0.0, 0.0)
    s[S.BLOCK_SLICES["pink"]] = (0.10, 0.08, 0.46, 0.0, 0.0, 1.57)
    return s


def scripted_states(n_frames: int, rng: np.random.Generator, seg_len: int = 70, move_len: int = 20):
    """scene_obs (T, 24), robot_obs (T, 15), rel_actions (T, 7) of a sequence doing TASK_CYCLE's tasks
    (each feasible one in turn), each in ``seg_len`` frames of which ``move_len`` move."""
    scene = initial_scene()
    robot = np.asarray(S.NEUTRAL_ROBOT_OBS, np.float64).copy()
    scenes, robots, acts = [], [], []
    k = int(rng.integers(len(TASK_CYCLE)))
    while len(scenes) < n_frames:
        name = TASK_CYCLE[k % len(TASK_CYCLE)]
        k += 1
        idx, a, b = _MOVES[name]
        if not get_task(name).feasible(scene) or abs(scene[idx] - a) > 1e-6:
            if name.startswith("push"):
                scene[idx] = a  # blocks are put back between pushes
            else:
                continue
        pause = seg_len - move_len
        for t in range(seg_len):
            u = np.clip((t - pause // 2) / move_len, 0.0, 1.0)
            scene[idx] = a + (b - a) * u if idx not in (S.LIGHTBULB, S.LED) else (b if u >= 0.5 else a)
            if idx == S.LIGHTBULB:
                scene[S.SWITCH] = 0.088 * scene[S.LIGHTBULB]
            step = rng.normal(0, 0.3, 7).clip(-1, 1)
            step[6] = 1.0 if rng.random() < 0.7 else -1.0
            robot[:3] += 0.02 * step[:3] * 0.1
            robot[6] = 0.08 if step[6] > 0 else 0.02
            robot[14] = step[6]
            scenes.append(scene.copy())
            robots.append(robot.copy())
            acts.append(step)
            if len(scenes) >= n_frames:
                break
    return np.asarray(scenes), np.asarray(robots), np.asarray(acts)


def synthetic_image(frame: int, scene_obs: np.ndarray, size: int = 200) -> np.ndarray:
    """A cheap, deterministic, state-dependent (H, W, 3) uint8 picture (distinct per frame)."""
    y, x = np.mgrid[0:size, 0:size]
    img = np.empty((size, size, 3), np.uint8)
    img[..., 0] = (x + 3 * frame) % 256
    img[..., 1] = (y * 2 + int(scene_obs[S.DRAWER] * 800)) % 256
    img[..., 2] = ((x // 20 + y // 20) % 2) * 120 + int(scene_obs[S.SLIDER] * 400) % 100
    if scene_obs[S.LED] > 0.5:
        img[10:30, 10:30] = (0, 255, 0)
    return img


def make_synthetic_split(
    root: Path,
    n_recordings: int = 2,
    frames_per_recording: int = 200,
    seed: int = 0,
    image_size: int = 200,
    calvin_only_window: bool = True,
    instruction_set: str = "train",
    image_pool: int | None = None,
    extra_keys: bool = True,
    compressed: bool = True,
    scene_info: dict | None = None,
) -> dict:
    """Write a CALVIN split at ``root``; returns {"windows": [(start, end, instruction, task)], "frames": N}.

    ``instruction_set`` "train" draws each window's instruction from the task's training list, "val" uses
    its validation instruction (as in CALVIN's validation split). ``image_pool`` reuses that many distinct
    pictures (fast generation for benchmarks). ``extra_keys`` also writes keys CALVIN has and the
    converter ignores (``actions``, ``rgb_gripper``, ``depth_static``). ``compressed`` uses
    ``np.savez_compressed`` (as CALVIN's files are zip archives either way). ``scene_info`` replaces the
    default ``{"calvin_scene_D": [0, last]}``.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    recordings, windows = [], []
    pool = None
    if image_pool:
        pool = [synthetic_image(i, initial_scene(), image_size) for i in range(image_pool)]
    frame = 0
    for _ in range(n_recordings):
        scene, robot, act = scripted_states(frames_per_recording, rng)
        start = frame
        for t in range(len(scene)):
            img = pool[frame % len(pool)] if pool else synthetic_image(frame, scene[t], image_size)
            extra = None
            if extra_keys:
                extra = {
                    "actions": np.concatenate([robot[t, :6], act[t, 6:]]),
                    "rgb_gripper": np.zeros((84, 84, 3), np.uint8),
                    "depth_static": np.zeros((image_size, image_size), np.float32),
                }
            write_frame(root, frame, img, act[t], robot[t], scene[t], extra=extra, compressed=compressed)
            frame += 1
        recordings.append((start, frame - 1))
        for w in annotate(scene, rng):
            task = get_task(w.task)
            text = (
                task.val_instruction
                if instruction_set == "val"
                else task.train_instructions[int(rng.integers(len(task.train_instructions)))]
            )
            windows.append((start + w.start, start + w.end, text, w.task))
    if calvin_only_window and frame >= 40:
        windows.append((frame - 40, frame - 1, "stack the blocks on top of each other", "stack_block"))
    write_split_meta(root, recordings, windows, scene_info=scene_info)
    return {"windows": windows, "frames": frame, "recordings": recordings}
