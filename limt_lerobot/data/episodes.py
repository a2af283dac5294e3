"""One episode in the data contract's form: its arrays (``EpisodeData``), and the columns and labels stored
for it (``episode_columns``: rewards and success computed from the stored states, as the contract says)."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, Iterator

import numpy as np

from limt_lerobot.tasks import scene as S
from limt_lerobot.data.keys import (
    ACTION_KEY,
    DONE_KEY,
    IMAGE_KEY,
    IMITATE_KEY,
    REWARD_KEY,
    ROBOT_OBS_KEY,
    SCENE_KEY,
    STATE_KEY,
    SUCCESS_KEY,
    TASK_ID_KEY,
    TASK_KEY,
)
from limt_lerobot.tasks.rewards import reward_np
from limt_lerobot.tasks.registry import ALL_TASKS, get_task


@dataclass
class EpisodeData:
    """One episode, frame-aligned arrays of length T.

    images (T, H, W, 3) uint8, robot_obs (T, 15), scene_obs (T, 24), actions (T, 7); ``task_names`` and
    ``instructions`` per frame (lists of T strings, constant for annotated windows); ``segment_start``
    (T,) the frame each frame's success rule is measured from (0 for annotated windows);
    ``annotated`` marks a window whose annotation says the task is completed at its end; ``imitate`` (T,) bool,
    where given, is stored as ``limt.imitate`` (False: a random action that behaviour cloning must not copy).
    """

    images: np.ndarray
    robot_obs: np.ndarray
    scene_obs: np.ndarray
    actions: np.ndarray
    task_names: list[str]
    instructions: list[str]
    segment_start: np.ndarray | None = None
    annotated: bool = True
    imitate: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.robot_obs.shape[0])


def resize_image(rgb: np.ndarray, size: int | None) -> np.ndarray:
    """Area (box-filter) resize of an (H, W, 3) uint8 image to (size, size, 3); ``None`` keeps it."""
    if size is None or (rgb.shape[0] == size and rgb.shape[1] == size):
        return np.ascontiguousarray(rgb)
    from PIL import Image

    return np.asarray(Image.fromarray(rgb).resize((size, size), Image.BOX))


def binarize_gripper(actions: np.ndarray) -> np.ndarray:
    """A float32 copy of (..., 7) actions, the gripper as the contract stores it (``S.gripper_command``)."""
    a = np.asarray(actions, np.float32).copy()
    a[..., S.ACTION_GRIPPER] = S.gripper_command(a[..., S.ACTION_GRIPPER])
    return a


@functools.lru_cache(maxsize=None)
def has_state_rule(name: str) -> bool:
    """Whether the registry decides task ``name``'s success from scene states alone."""
    z = np.zeros((1, S.SCENE_OBS_DIM))
    try:
        get_task(name).success_batch(z, z)
    except ValueError:
        return False
    return True


def compute_labels(robot_obs: np.ndarray, scene_obs: np.ndarray, task_ids: np.ndarray,
                   segment_start: np.ndarray | None = None, annotated: bool = False,
                   geometry: str | None = None) -> dict[str, np.ndarray]:
    """Rewards, success and done of one episode from its stored states (see ``limt_lerobot.data.contract``);
    the rewards' goal poses are ``geometry``'s (the environment the states come from; the play table's by
    default).

    robot_obs (T, 15) or (T, 7), scene_obs (T, 24), task_ids (T,) -> dict of (T,) arrays
    ``next.reward`` float32, ``next.success`` bool, ``next.done`` bool.
    """
    proprio = np.asarray(robot_obs, np.float32)[:, : S.PROPRIO_DIM]
    scene = np.asarray(scene_obs, np.float32)
    task_ids = np.asarray(task_ids, np.int64).reshape(-1)
    T = proprio.shape[0]
    nxt_p = np.concatenate([proprio[1:], proprio[-1:]])
    nxt_s = np.concatenate([scene[1:], scene[-1:]])
    reward = reward_np(task_ids, nxt_p, nxt_s, scene, geometry).astype(np.float32)
    start_idx = np.zeros(T, np.int64) if segment_start is None else np.asarray(segment_start, np.int64)
    success = np.zeros(T, bool)
    for tid in np.unique(task_ids):
        name = ALL_TASKS[int(tid)]
        sel = task_ids == tid
        if has_state_rule(name):  # CALVIN's contact-based tasks have none: their annotation decides
            success[sel] = get_task(name).success_batch(scene[start_idx[sel]], nxt_s[sel])
    if annotated:
        success[-1] = True
    done = np.zeros(T, bool)
    done[-1] = True
    return {REWARD_KEY: reward, SUCCESS_KEY: success, DONE_KEY: done}


def episode_columns(ep: EpisodeData, geometry: str | None = None) -> tuple[dict[str, np.ndarray], list[str]]:
    """The contract's per-frame columns of ``ep`` (key -> array with T rows; ``(1,)`` features as (T,)) and
    its per-frame instructions (LeRobot's ``task``); rewards in ``geometry``'s positions."""
    T = len(ep)
    if not (ep.images.shape[0] == ep.scene_obs.shape[0] == ep.actions.shape[0] == T
            == len(ep.task_names) == len(ep.instructions)):
        raise ValueError("episode arrays have different lengths")
    index_of = {n: ALL_TASKS.index(get_task(n).name) for n in set(ep.task_names)}
    tids = np.asarray([index_of[n] for n in ep.task_names], np.int64)
    robot_obs = np.asarray(ep.robot_obs, np.float32)
    scene = np.asarray(ep.scene_obs, np.float32)
    labels = compute_labels(robot_obs, scene, tids, ep.segment_start, ep.annotated, geometry)
    columns = {
        IMAGE_KEY: ep.images,
        STATE_KEY: robot_obs[:, : S.PROPRIO_DIM],
        ROBOT_OBS_KEY: robot_obs,
        SCENE_KEY: scene,
        TASK_ID_KEY: tids,
        ACTION_KEY: binarize_gripper(ep.actions),
        **labels,
    }
    if ep.imitate is not None:
        if len(ep.imitate) != T:
            raise ValueError(f"episode imitate flags have {len(ep.imitate)} rows for {T} frames")
        columns[IMITATE_KEY] = np.asarray(ep.imitate, bool)
    return columns, list(ep.instructions)


def episode_frames(ep: EpisodeData, geometry: str | None = None) -> Iterator[dict[str, Any]]:
    """Frames of ``ep`` in the exact form ``LeRobotDataset.add_frame`` wants."""
    columns, instructions = episode_columns(ep, geometry)
    for t in range(len(ep)):
        frame = {k: (v[t] if k == IMAGE_KEY or v.ndim > 1 else v[t : t + 1]) for k, v in columns.items()}
        frame[STATE_KEY] = frame[STATE_KEY].copy()
        frame[TASK_KEY] = instructions[t]
        yield frame
