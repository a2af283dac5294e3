"""``limt-dataset info --dir=DIR``: episodes and frames per task, instructions, image size (a table, or --json=true)."""

from __future__ import annotations

from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from limt_lerobot.data import (
    IMAGE_KEY,
    TASK_ID_KEY,
    read_columns,
    read_light_meta,
    read_limt_meta,
    task_names_of,
)
from limt_lerobot.tasks.registry import TARGET_TASKS


def dataset_info(root: str | Path) -> dict:
    """Everything ``info`` shows, as a JSON-able dict (per-task counts come from the per-frame task ids,
    so play sequences that mix tasks are counted correctly)."""
    import pandas as pd

    root = Path(root).absolute()
    meta = read_light_meta(root)
    limt = read_limt_meta(root) or {}
    names = task_names_of(root)
    has_ids = TASK_ID_KEY in meta.features  # any LeRobot dataset works; ours name the task per frame
    cols = read_columns(root, ["episode_index", "task_index"] + ([TASK_ID_KEY] if has_ids else []))
    tasks_df = pd.read_parquet(root / "meta" / "tasks.parquet")
    text_of = {int(i): str(t) for t, i in zip(tasks_df.index, tasks_df["task_index"])}
    ep = cols["episode_index"].astype(np.int64)
    tix = cols["task_index"].astype(np.int64)
    if has_ids:
        tid = cols[TASK_ID_KEY].astype(np.int64).reshape(-1)
    else:  # no canonical names: one row per instruction
        names = tuple(text_of[i] for i in sorted(text_of))
        tid = np.asarray([sorted(text_of).index(int(i)) for i in tix], np.int64)
    frames = Counter(tid.tolist())
    episodes = Counter(t for _, t in set(zip(ep.tolist(), tid.tolist())))
    instr: dict[int, Counter] = defaultdict(Counter)
    for _e, t, i in set(zip(ep.tolist(), tid.tolist(), tix.tolist())):
        instr[t][text_of.get(i, f"<task_index {i}>")] += 1
    lengths = [int(m["length"]) for m in meta.episodes]
    img = meta.features.get(IMAGE_KEY, {})
    tasks = []
    for t in sorted(frames):
        name = names[t] if 0 <= t < len(names) else f"<task id {t}>"
        tasks.append(
            {
                "task": name,
                "task_id": int(t),
                "target": name in TARGET_TASKS,
                "episodes": episodes[t],
                "frames": frames[t],
                "instructions": dict(instr[t].most_common()),
            }
        )
    return {
        "root": str(root),
        "kind": limt.get("kind"),
        "source": limt.get("source"),
        "fps": meta.info.get("fps"),
        "image_size": list(img.get("shape", [None, None])[:2]),
        "image_storage": img.get("dtype"),
        "episodes": meta.total_episodes,
        "frames": meta.total_frames,
        "episode_length": {
            "min": min(lengths, default=0),
            "max": max(lengths, default=0),
            "mean": round(sum(lengths) / max(1, len(lengths)), 1),
        },
        "instructions_total": len({text_of.get(i) for i in set(tix.tolist())}),
        "tasks": tasks,
        "features": sorted(meta.features),
        "limt": {k: v for k, v in limt.items() if k not in ("relabeled", "source_episodes", "task_names")},
    }


def format_info(info: dict, max_instructions: int = 3) -> str:
    """A readable table of ``dataset_info``."""
    src = info.get("source") or {}
    src_text = (
        src.get("type", "?") + (f" {src.get('path')}" if src.get("path") else "")
        if isinstance(src, dict)
        else str(src)
    )
    h, w = info["image_size"]
    lines = [
        f"dataset   {info['root']}",
        f"kind      {info.get('kind') or '(no meta/limt.json)'}    source: {src_text}",
        f"frames    {info['frames']} in {info['episodes']} episodes (length {info['episode_length']['min']}"
        f"-{info['episode_length']['max']}, mean {info['episode_length']['mean']}) at {info['fps']} fps",
        f"images    {h}x{w} ({info['image_storage']})    instructions: {info['instructions_total']} distinct",
        "",
    ]
    name_w = max([len("task")] + [len(str(t["task"])) for t in info["tasks"]])
    lines.append(
        f"{'task':<{name_w}}  {'id':>3}  {'target':>6}  {'episodes':>8}  {'frames':>7}  instructions (most used)"
    )
    lines.append("-" * (name_w + 40 + 30))
    for t in info["tasks"]:
        instr = list(t["instructions"].items())
        shown = "; ".join(f"{k!r} x{v}" for k, v in instr[:max_instructions])
        more = f" (+{len(instr) - max_instructions} more)" if len(instr) > max_instructions else ""
        tid = "" if t["task_id"] is None else t["task_id"]
        lines.append(
            f"{str(t['task']):<{name_w}}  {tid:>3}  {'yes' if t['target'] else '':>6}  {t['episodes']:>8}  "
            f"{t['frames']:>7}  {len(instr)}: {shown}{more}"
        )
    return "\n".join(lines)
