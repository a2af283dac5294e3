"""``limt-dataset relabel``: the paper's D_relabeled.

Every episode whose task is not a target task is given a target task (each with equal probability), a
random training instruction of that task, and the rewards and success of that task recomputed from its
stored ``observation.state`` and ``observation.scene_state`` (``limt_lerobot.data.compute_labels``; success
measured from the episode's first frame, no annotation). Target-task episodes are kept as they are.
The same ``--seed`` on the same source gives the same dataset.

The source is copied and only the changed columns are rewritten (``observation.task_id``,
``next.reward``, ``next.success``, ``task_index``), so images are never decoded or re-encoded; LeRobot's
task table, per-episode metadata (``tasks``, statistics) and ``meta/stats.json`` are updated to match
(with the contract's statistics helpers; no LeRobot import).
"""

from __future__ import annotations

import json
import shutil
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from limt_lerobot.data import (
    TASK_ID_KEY,
    BadInputError,
    Summary,
    aggregate_stats,
    atomic_dataset,
    compute_labels,
    default_repo_id,
    episode_table,
    numeric_stats,
    read_limt_meta,
    read_stats,
    read_tasks,
    reward_geometry_of,
    validate_dataset,
    write_limt_meta,
    write_stats,
    write_tasks,
)
from limt_lerobot.tasks.registry import ALL_TASKS, TARGET_TASKS, get_task

CHANGED = (TASK_ID_KEY, "next.reward", "next.success")


def relabel_plan(
    rows: list[dict], seed: int, targets: Sequence[str] = TARGET_TASKS
) -> dict[int, tuple[str, str, str]]:
    """{episode: (old task, new task, new instruction)} for the non-target episodes, drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    plan = {}
    for r in rows:
        if r["task_name"] in targets:
            continue
        new = targets[int(rng.integers(len(targets)))]
        train = get_task(new).train_instructions
        plan[r["episode_index"]] = (r["task_name"], new, train[int(rng.integers(len(train)))])
    return plan


def relabel_dataset(
    src: str | Path,
    out: str | Path,
    seed: int = 0,
    overwrite: bool = False,
    repo_id: str | None = None,
    targets: Sequence[str] | None = None,
) -> Summary:
    """Write ``src`` relabeled (see the module docstring) to ``out``."""
    src, out = Path(src).absolute(), Path(out).absolute()
    targets = tuple(targets or TARGET_TASKS)
    for t in targets:
        try:
            get_task(t)
        except ValueError as exc:
            raise BadInputError(f"--targets: {exc}") from None
    summary = validate_dataset(src, require_limt=False)
    meta = read_limt_meta(src) or {}
    if meta.get("kind") == "play":
        raise BadInputError(f"{src} is an unsegmented play dataset; relabel its annotated sibling instead")
    if tuple(meta.get("task_names", ALL_TASKS)) != ALL_TASKS:
        raise BadInputError(
            f"{src}: its task-name table differs from this registry's; cannot recompute rewards"
        )
    rows = episode_table(src)
    mixed = [r["episode_index"] for r in rows if len(r["task_ids"]) != 1]
    if mixed:
        raise BadInputError(
            f"{src}: episodes {mixed[:5]} mix several task ids; relabel needs one task per episode"
        )
    plan = relabel_plan(rows, seed, targets)
    repo_id = repo_id or default_repo_id(out)
    with atomic_dataset(out, overwrite, src=src) as tmp:
        shutil.copytree(src, tmp)
        if plan:
            _apply(tmp, plan, reward_geometry_of(meta))
        final_tasks = Counter(
            plan[r["episode_index"]][1] if r["episode_index"] in plan else r["task_name"] for r in rows
        )
        write_limt_meta(
            tmp,
            "relabeled",
            source={
                "type": "dataset",
                "path": str(src),
                "kind": meta.get("kind"),
                "source": meta.get("source"),
            },
            image_hw=tuple(summary["image_size"]),
            reward_geometry=reward_geometry_of(meta),
            repo_id=repo_id,
            seed=int(seed),
            targets=list(targets),
            episodes_per_task=dict(sorted(final_tasks.items())),
            relabeled={
                str(e): {"from": o, "to": n, "instruction": i} for e, (o, n, i) in sorted(plan.items())
            },
            created_by="limt-dataset relabel",
        )
        result = validate_dataset(
            tmp, expect_episodes=summary["episodes"], expect_frames=summary["frames"], full=True
        )
    return Summary(
        str(out),
        result["episodes"],
        result["frames"],
        {"relabeled": len(plan), "episodes_per_task": dict(sorted(final_tasks.items()))},
    )


def _apply(root: Path, plan: dict[int, tuple[str, str, str]], geometry: str) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    info_path = root / "meta" / "info.json"
    info = json.loads(info_path.read_text())

    # 1. the task table: keep every existing string and index, append the new instructions
    tasks = read_tasks(root)
    new_texts = sorted({instr for _, _, instr in plan.values()} - set(tasks))
    if new_texts:
        tasks = tasks + new_texts
        write_tasks(tasks, root)
    text_index = {t: i for i, t in enumerate(tasks)}

    # 2. data files: recompute the changed columns of relabeled episodes (whole episodes live in one file)
    ep_stats: dict[int, dict] = {}
    for f in sorted((root / "data").glob("*/*.parquet")):
        pf = pq.ParquetFile(f)
        table = pf.read()
        n_groups = pf.metadata.num_row_groups
        group_rows = [pf.metadata.row_group(i).num_rows for i in range(n_groups)]
        del pf
        ep = table.column("episode_index").to_numpy()
        if not np.isin(ep, list(plan)).any():
            continue
        state = np.stack(table.column("observation.state").to_numpy(zero_copy_only=False)).astype(np.float32)
        scene = np.stack(table.column("observation.scene_state").to_numpy(zero_copy_only=False)).astype(
            np.float32
        )
        cols = {k: table.column(k).to_numpy(zero_copy_only=False).copy() for k in (*CHANGED, "task_index")}
        for e in np.unique(ep):
            if int(e) not in plan:
                continue
            sel = np.flatnonzero(ep == e)
            _, new, instr = plan[int(e)]
            tid = np.full(len(sel), ALL_TASKS.index(new), np.int64)
            labels = compute_labels(state[sel], scene[sel], tid, annotated=False, geometry=geometry)
            cols[TASK_ID_KEY][sel] = tid
            cols["next.reward"][sel] = labels["next.reward"]
            cols["next.success"][sel] = labels["next.success"]
            cols["task_index"][sel] = text_index[instr]
            ep_stats[int(e)] = {
                TASK_ID_KEY: numeric_stats(tid),
                "next.reward": numeric_stats(labels["next.reward"]),
                "next.success": numeric_stats(labels["next.success"]),
            }
        for k, v in cols.items():
            i = table.schema.get_field_index(k)
            table = table.set_column(i, table.schema.field(i), pa.array(v, type=table.schema.field(i).type))
        tmp = f.with_suffix(".relabel.tmp")
        with pq.ParquetWriter(tmp, table.schema, compression="snappy", use_dictionary=True) as w:
            offset = 0
            for n in group_rows:  # keep the source's row groups (one per episode as LeRobot writes them)
                w.write_table(table.slice(offset, n))
                offset += n
        tmp.replace(f)

    # 3. per-episode metadata: tasks and the statistics of the changed features
    for f in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        table = pq.ParquetFile(f).read()
        eps = table.column("episode_index").to_pylist()
        if not any(e in plan for e in eps):
            continue
        tasks_col = table.column("tasks").to_pylist()
        for j, e in enumerate(eps):
            if e in plan:
                tasks_col[j] = [plan[e][2]]
        i = table.schema.get_field_index("tasks")
        table = table.set_column(
            i, table.schema.field(i), pa.array(tasks_col, type=table.schema.field(i).type)
        )
        for key in CHANGED:
            for stat in ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"):
                name = f"stats/{key}/{stat}"
                i = table.schema.get_field_index(name)
                if i < 0:
                    continue
                vals = table.column(name).to_pylist()
                for j, e in enumerate(eps):
                    if e in ep_stats and stat in ep_stats[e][key]:
                        vals[j] = np.asarray(ep_stats[e][key][stat]).reshape(-1).tolist()
                table = table.set_column(
                    i, table.schema.field(i), pa.array(vals, type=table.schema.field(i).type)
                )
        tmp = f.with_suffix(".relabel.tmp")
        pq.write_table(table, tmp)
        tmp.replace(f)

    # 4. dataset statistics of the changed features, from every episode's (updated) statistics
    per_episode = []
    for f in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        t = pq.ParquetFile(f).read().to_pylist()
        for row in t:
            per_episode.append(
                {
                    key: {
                        stat: np.asarray(row[f"stats/{key}/{stat}"])
                        for stat in ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
                        if row.get(f"stats/{key}/{stat}") is not None
                    }
                    for key in CHANGED
                }
            )
    stats = read_stats(root) or {}
    stats.update(aggregate_stats(per_episode))
    write_stats(stats, root)
    info["total_tasks"] = len(tasks)
    info_path.write_text(json.dumps(info, indent=4))
