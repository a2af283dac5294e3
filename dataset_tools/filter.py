"""``limt-dataset filter``: the paper's D_filtered, the episodes of the target tasks (or of ``--tasks``).

Episodes are selected by their canonical task (``observation.task_id``), not by instruction text, and
copied with LeRobot's own ``delete_episodes`` (images and videos are not re-encoded). The output is
atomic like every other: written beside ``--out`` and renamed into place when complete.
"""

from __future__ import annotations

import shutil
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

from limt_lerobot.data import (
    VIDEO_BACKEND,
    BadInputError,
    Summary,
    atomic_dataset,
    default_repo_id,
    episode_table,
    quiet_libraries,
    read_limt_meta,
    reward_geometry_of,
    scratch_hf_cache,
    validate_dataset,
    write_limt_meta,
)
from limt_lerobot.tasks.registry import TARGET_TASKS, get_task


def filter_dataset(
    src: str | Path,
    out: str | Path,
    tasks: Sequence[str] | None = None,
    overwrite: bool = False,
    repo_id: str | None = None,
) -> Summary:
    """Keep the episodes of ``tasks`` (default: the six target tasks) of ``src``; write them to ``out``."""
    src, out = Path(src).absolute(), Path(out).absolute()
    tasks = tuple(TARGET_TASKS if not tasks else tasks)
    for t in tasks:
        try:
            get_task(t)
        except ValueError as exc:
            raise BadInputError(f"--tasks: {exc}") from None
    src_summary = validate_dataset(src, require_limt=False)
    meta = read_limt_meta(src) or {}
    if meta.get("kind") == "play":
        raise BadInputError(
            f"{src} is an unsegmented play dataset (its episodes mix tasks); filter its annotated "
            "sibling instead"
        )
    rows = episode_table(src)
    mixed = [r["episode_index"] for r in rows if len(r["task_ids"]) != 1]
    if mixed:
        raise BadInputError(
            f"{src}: episodes {mixed[:5]} mix several task ids; filter needs one task per episode"
        )
    keep = [r["episode_index"] for r in rows if r["task_name"] in tasks]
    drop = [r["episode_index"] for r in rows if r["task_name"] not in tasks]
    if not keep:
        raise BadInputError(f"{src}: no episode of {', '.join(tasks)}; nothing to write")
    repo_id = repo_id or default_repo_id(out)
    per_task = Counter(r["task_name"] for r in rows if r["task_name"] in tasks)
    with atomic_dataset(out, overwrite, src=src) as tmp:
        if drop:
            quiet_libraries()
            from lerobot.datasets.dataset_tools import delete_episodes
            from lerobot.datasets.lerobot_dataset import LeRobotDataset

            with scratch_hf_cache(tmp.parent / f".{tmp.name}.hf_cache"):
                ds = LeRobotDataset(f"local/{src.name}", root=src, video_backend=VIDEO_BACKEND)
                delete_episodes(ds, drop, output_dir=tmp, repo_id=repo_id)
        else:
            shutil.copytree(src, tmp)
        write_limt_meta(
            tmp,
            "filtered",
            source={
                "type": "dataset",
                "path": str(src),
                "kind": meta.get("kind"),
                "source": meta.get("source"),
            },
            image_hw=tuple(src_summary["image_size"]),
            reward_geometry=reward_geometry_of(meta),
            repo_id=repo_id,
            tasks=list(tasks),
            episodes_per_task=dict(sorted(per_task.items())),
            source_episodes=keep,
            created_by="limt-dataset filter",
        )
        summary = validate_dataset(tmp, expect_episodes=len(keep), full=True, lerobot=bool(drop))
    return Summary(
        str(out),
        summary["episodes"],
        summary["frames"],
        {"episodes_per_task": dict(sorted(per_task.items())), "dropped": len(drop)},
    )
