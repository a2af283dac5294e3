"""The paper's rewards R_b and R_c (appendix, "Reward Functions"), batched, in numpy and torch.

R_b(theta, g, s)          = 1 - |(theta - g) * f_s|_2 + beta_b * 1[s[i] == s_g]
R_c(theta, g, s, s_prev)  = 1 - |(theta - g) * f_s|_2 + beta_c * sign(s_g - s_prev[i]) * (s[i] - s_prev[i])

theta is the 7-d proprioception after the step (TCP position, TCP euler, gripper width), g the
task's goal pose (which follows the scene, e.g. a moving drawer handle), s and s_prev the 24-d scene
state after and before the step. Orientation differences are wrapped to [-pi, pi): the gripper's
roll sits near +-pi, where a raw difference would jump by 2 pi. The boolean indicator compares the
light's logical state with the desired one; the task registry's feasible resets make it start at the
other state, so it equals CALVIN's "toggled since the start" rule.

Both backends evaluate the same table of per-task coefficients (``RewardTable``), so a batch may mix
tasks (relabeling) and numpy and torch give the same values. The goal poses g are an environment's
(``geometry``: ``"playtable"`` by default, ``"calvin_d"`` for CALVIN's scene D; ``limt_lerobot.tasks.geometry``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from limt_lerobot.tasks import scene as S
from limt_lerobot.tasks.geometry import get_geometry
from limt_lerobot.tasks.registry import ALL_TASKS, get_task

F_S = (1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.0)
BETA_B = 10.0
BETA_C = 50.0
LIGHT_TOLERANCE = 0.5  # logical light states are 0 or 1


@dataclass(frozen=True)
class RewardTable:
    """Per-task reward coefficients, indexed by task id (position in ``ALL_TASKS``).

    goal_base (T, 7), goal_matrix (T, 7, 24), boolean (T,), has_progress (T,), scene_index (T,),
    desired (T,).
    """

    goal_base: np.ndarray
    goal_matrix: np.ndarray
    boolean: np.ndarray
    has_progress: np.ndarray
    scene_index: np.ndarray
    desired: np.ndarray


def reward_table(geometry=None) -> RewardTable:
    """The coefficients of every task with goal poses in ``geometry`` (a name or ``Geometry``; default the play table's)."""
    return _reward_table(get_geometry(geometry).name)


@lru_cache(maxsize=None)
def _reward_table(geometry: str) -> RewardTable:
    n = len(ALL_TASKS)
    base = np.zeros((n, 7), np.float32)
    mat = np.zeros((n, 7, S.SCENE_OBS_DIM), np.float32)
    boolean = np.zeros(n, bool)
    has_progress = np.zeros(n, bool)
    index = np.zeros(n, np.int64)
    desired = np.zeros(n, np.float32)
    for t, name in enumerate(ALL_TASKS):
        spec = get_task(name).reward_in(geometry)
        base[t] = spec.goal_base
        for dim, idx, coef in spec.goal_terms:
            mat[t, dim, idx] += coef
        boolean[t] = spec.kind == "boolean"
        has_progress[t] = spec.scene_index is not None
        index[t] = spec.scene_index or 0
        desired[t] = spec.desired
    return RewardTable(base, mat, boolean, has_progress, index, desired)


def task_ids(tasks) -> np.ndarray:
    """Task names (or ids) -> int64 ids (B,)."""
    return np.asarray(
        [t if isinstance(t, (int, np.integer)) else ALL_TASKS.index(get_task(t).name) for t in tasks],
        np.int64,
    )


def _check(proprio, scene, prev_scene):
    if proprio.shape[-1] != S.PROPRIO_DIM:
        raise ValueError(f"proprio must end in {S.PROPRIO_DIM} values, got shape {tuple(proprio.shape)}")
    for name, x in (("scene", scene), ("prev_scene", prev_scene)):
        if x.shape[-1] != S.SCENE_OBS_DIM:
            raise ValueError(f"{name} must end in {S.SCENE_OBS_DIM} values, got shape {tuple(x.shape)}")


def reward_np(task_id, proprio, scene, prev_scene, geometry=None) -> np.ndarray:
    """Rewards for task ids (...) and states proprio (..., 7), scene / prev_scene (..., 24) -> (...), with the
    goal poses of ``geometry``'s environment."""
    proprio = np.asarray(proprio, np.float32)
    scene = np.asarray(scene, np.float32)
    prev_scene = np.asarray(prev_scene, np.float32)
    _check(proprio, scene, prev_scene)
    tab = reward_table(geometry)
    tid = np.broadcast_to(np.asarray(task_id, np.int64), proprio.shape[:-1])
    goal = tab.goal_base[tid] + np.einsum("...dk,...k->...d", tab.goal_matrix[tid], scene)
    diff = proprio - goal
    diff[..., 3:6] = np.mod(diff[..., 3:6] + math.pi, 2 * math.pi) - math.pi
    dist = np.sqrt(np.sum((diff * np.asarray(F_S, np.float32)) ** 2, axis=-1))
    idx = tab.scene_index[tid][..., None]
    s = np.take_along_axis(scene, idx, axis=-1)[..., 0]
    s_prev = np.take_along_axis(prev_scene, idx, axis=-1)[..., 0]
    desired = tab.desired[tid]
    bonus = BETA_B * (np.abs(s - desired) < LIGHT_TOLERANCE).astype(np.float32)
    progress = BETA_C * np.sign(desired - s_prev) * (s - s_prev) * tab.has_progress[tid]
    return (1.0 - dist + np.where(tab.boolean[tid], bonus, progress)).astype(np.float32)


def reward_torch(task_id, proprio, scene, prev_scene, geometry=None):
    """Torch version of ``reward_np`` (same table, same values); differentiable in the states."""
    import torch

    _check(proprio, scene, prev_scene)
    tab = reward_table(geometry)
    dev, dt = proprio.device, proprio.dtype
    scene, prev_scene = scene.to(dt), prev_scene.to(dt)
    tid = torch.as_tensor(task_id, dtype=torch.long, device=dev).expand(proprio.shape[:-1])
    goal = torch.as_tensor(tab.goal_base, device=dev, dtype=dt)[tid] + torch.einsum(
        "...dk,...k->...d", torch.as_tensor(tab.goal_matrix, device=dev, dtype=dt)[tid], scene
    )
    diff = proprio - goal
    diff = torch.cat(
        [diff[..., :3], torch.remainder(diff[..., 3:6] + math.pi, 2 * math.pi) - math.pi, diff[..., 6:]], -1
    )
    dist = torch.linalg.vector_norm(diff * torch.as_tensor(F_S, device=dev, dtype=dt), dim=-1)
    idx = torch.as_tensor(tab.scene_index, device=dev)[tid].unsqueeze(-1)
    s = torch.gather(scene, -1, idx).squeeze(-1)
    s_prev = torch.gather(prev_scene, -1, idx).squeeze(-1)
    desired = torch.as_tensor(tab.desired, device=dev, dtype=dt)[tid]
    bonus = BETA_B * ((s - desired).abs() < LIGHT_TOLERANCE).to(dt)
    progress = (
        BETA_C
        * torch.sign(desired - s_prev)
        * (s - s_prev)
        * torch.as_tensor(tab.has_progress, device=dev)[tid].to(dt)
    )
    return 1.0 - dist + torch.where(torch.as_tensor(tab.boolean, device=dev)[tid], bonus, progress)


def episode_rewards(
    task: str,
    proprio: np.ndarray,
    scene: np.ndarray,
    next_proprio_last=None,
    next_scene_last=None,
    geometry=None,
) -> np.ndarray:
    """Per-frame ``next.reward`` of an episode: r_t from (state t+1, state t).

    proprio (T, 7), scene (T, 24) are the episode's states; the state after the last frame is
    ``next_*_last`` when known (the next frame of the source stream), else the last frame itself.
    """
    proprio = np.asarray(proprio, np.float32)
    scene = np.asarray(scene, np.float32)
    nxt_p = np.concatenate(
        [
            proprio[1:],
            (proprio[-1:] if next_proprio_last is None else np.asarray(next_proprio_last, np.float32)[None]),
        ]
    )
    nxt_s = np.concatenate(
        [
            scene[1:],
            (scene[-1:] if next_scene_last is None else np.asarray(next_scene_last, np.float32)[None]),
        ]
    )
    tid = task_ids([task])[0]
    return reward_np(tid, nxt_p, nxt_s, scene, geometry)
