"""One chunk of the online buffer: the rollouts appended to it (``OnlineEpisode``, checked against the data
contract before they are written), its ``meta/limt.json`` and what is read back from a chunk on disk
(``ChunkInfo``). ``limt_lerobot.online.buffer`` writes, keeps and drops the chunks.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from limt_lerobot.tasks.registry import get_task, task_index

KIND = "online"


@dataclass
class OnlineEpisode:
    """One rollout, frame-aligned: ``images`` (T, H, W, 3) uint8, ``robot_obs`` (T, 15), ``scene_obs`` (T, 24),
    ``actions`` (T, 7) (frame t's observation and the action taken in it), the canonical ``task`` name and
    the ``instruction`` the policy was given. ``success`` is the env's own verdict (the task's rule held at
    some step, including after the last action); ``info`` is free-form (seed, epoch, ...)."""

    images: np.ndarray
    robot_obs: np.ndarray
    scene_obs: np.ndarray
    actions: np.ndarray
    task: str
    instruction: str
    success: bool = False
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @classmethod
    def from_rollout(cls, r, **info) -> "OnlineEpisode":
        """A recorded rollout (``limt_lerobot.evaluation.rollouts.Rollout``) as an episode; ``info`` after its seed."""
        return cls(
            r.images,
            r.robot_obs,
            r.scene_obs,
            r.actions,
            r.task,
            r.instruction,
            r.success,
            {"seed": r.seed, **info},
        )


@dataclass(frozen=True)
class ChunkInfo:
    """A chunk on disk: sequence number, directory, per-episode lengths / tasks and the ``tag`` it was
    appended with (the loop stores ``{"epoch": e}``)."""

    seq: int
    root: Path
    lengths: tuple[int, ...]
    starts: tuple[int, ...]  # dataset_from_index of each episode
    tasks: tuple[str, ...]
    successes: tuple[bool, ...]
    tag: dict
    success_steps: tuple[int | None, ...] = ()  # per episode: actions taken when its task first held

    @property
    def num_episodes(self) -> int:
        return len(self.lengths)


def read_chunk_info(seq: int, root: Path) -> ChunkInfo:
    """Chunk ``seq`` at ``root`` as its ``meta/info.json``, episodes and ``meta/limt.json`` describe it."""
    from limt_lerobot.data import read_light_meta, read_limt_meta

    meta = read_light_meta(root)
    limt = read_limt_meta(root) or {}
    eps = limt.get("episodes") or []
    if len(eps) != meta.total_episodes:
        raise ValueError(f"meta/limt.json lists {len(eps)} episodes, info.json {meta.total_episodes}")
    return ChunkInfo(
        seq=seq,
        root=root,
        lengths=tuple(int(m["length"]) for m in meta.episodes),
        starts=tuple(int(m["dataset_from_index"]) for m in meta.episodes),
        tasks=tuple(str(e["task"]) for e in eps),
        successes=tuple(bool(e.get("success", False)) for e in eps),
        tag=dict(limt.get("tag") or {}),
        success_steps=tuple(None if e.get("success_step") is None else int(e["success_step"]) for e in eps),
    )


def check_episode(ep: OnlineEpisode, i: int, image_size: int) -> None:
    """A ValueError naming episode ``i`` unless its arrays, task and instruction fit the data contract."""
    T = len(ep)
    where = f"episode {i} ({ep.task})"
    if T < 1:
        raise ValueError(f"{where} has no frames")
    if ep.images.shape != (T, image_size, image_size, 3) or ep.images.dtype != np.uint8:
        raise ValueError(
            f"{where}: images are {ep.images.dtype}{ep.images.shape}, expected uint8 "
            f"({T}, {image_size}, {image_size}, 3)"
        )
    for name, arr, d in (
        ("robot_obs", ep.robot_obs, 15),
        ("scene_obs", ep.scene_obs, 24),
        ("actions", ep.actions, 7),
    ):
        if np.asarray(arr).shape != (T, d):
            raise ValueError(f"{where}: {name} has shape {np.asarray(arr).shape}, expected ({T}, {d})")
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{where}: {name} holds NaN or inf")
    get_task(ep.task)
    if not ep.instruction or not isinstance(ep.instruction, str):
        raise ValueError(f"{where}: the instruction must be a non-empty string, got {ep.instruction!r}")


def write_chunk_meta(
    root: Path,
    seq: int,
    episodes: list[OnlineEpisode],
    tag: dict,
    repo_id: str,
    image_size: int,
    geometry: str = "playtable",
) -> None:
    """``meta/limt.json`` of a chunk: the common fields of every project dataset plus the episodes' tasks."""
    from limt_lerobot.data import FORMAT_VERSION as LIMT_FORMAT
    from limt_lerobot.data import FPS, IMAGE_KEY, LIMT_META, REWARD_RULE, TASK_ID_KEY
    from limt_lerobot.tasks.registry import ALL_TASKS

    per_task: dict[str, int] = {}
    for ep in episodes:
        per_task[ep.task] = per_task.get(ep.task, 0) + 1
    meta = {
        "format_version": LIMT_FORMAT,
        "kind": KIND,
        "source": {"type": "online_rollouts", "chunk": seq, "tag": tag},
        "task_names": list(ALL_TASKS),
        "task_id_key": TASK_ID_KEY,
        "image_key": IMAGE_KEY,
        "image_size": [image_size, image_size],
        "fps": FPS,
        "reward": REWARD_RULE,
        "reward_geometry": geometry,
        "repo_id": f"{repo_id}_{seq:06d}",
        "tag": tag,
        "episodes_per_task": dict(sorted(per_task.items())),
        "episodes": [
            {
                "task": ep.task,
                "task_id": task_index(ep.task),
                "instruction": ep.instruction,
                "length": len(ep),
                "success": bool(ep.success),
                **_jsonable(ep.info),
            }
            for ep in episodes
        ],
        "created_by": "limt_lerobot.online.buffer.OnlineBuffer.append",
    }
    path = root / LIMT_META
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(meta, indent=2) + "\n")


def _jsonable(d: dict) -> dict:
    out = {}
    for k, v in (d or {}).items():
        if isinstance(v, (np.integer,)):
            v = int(v)
        elif isinstance(v, (np.floating,)):
            v = float(v)
        elif isinstance(v, np.bool_):
            v = bool(v)
        out[str(k)] = v
    return out
