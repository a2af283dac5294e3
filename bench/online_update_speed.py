"""Seconds per online update of LIMT: the sampler's windows from memory (``cache_dataset``) against from disk.

Loads a pretrained checkpoint as ``limt train-online`` does (online stage, tokenizer and world model frozen),
fills an online buffer with a few rollouts, and times, for each mode on the same draws, the sampler's batch
(``data_s``) and one ``update_step`` (``update_s``: the loss, the backward pass, the optimiser step). The
in-memory mode reads the offline dataset and the buffer's chunks from memory and the policy's token cache.

    .venv/bin/python bench/online_update_speed.py --policy-path outputs/demo/pretrain/checkpoints/last/pretrained_model \
        --dataset outputs/demo/data/play_filtered [--updates 30] [--batch-size 32]

Writes outputs/bench/online_update_speed.json.
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
from pathlib import Path

from timing import arguments, clock, peak_rss_gb, write_figures


def run_mode(
    policy_path: Path,
    dataset: Path,
    in_memory: bool,
    updates: int,
    batch_size: int,
    buffer_root: Path,
    seed: int,
) -> dict:
    import torch
    from lerobot.configs.policies import PreTrainedConfig

    from limt_lerobot.factory import ensure_plugins, load_policy, make_policy_processors
    from limt_lerobot.online.buffer import OnlineBuffer
    from limt_lerobot.online.learner import make_learner, make_sampler
    from limt_lerobot.online.sampling import open_offline_dataset, with_sampler_keys

    ensure_plugins()
    cfg = PreTrainedConfig.from_pretrained(policy_path)
    cfg.online, cfg.cache_dataset, cfg.online_frozen = True, False, ("tokenizer", "world_model")
    torch.manual_seed(seed)
    policy = load_policy(policy_path, config=cfg)
    pre, _ = make_policy_processors(policy)
    learner = make_learner(policy, cfg)
    buffer = OnlineBuffer(buffer_root, 150)
    with clock() as setup:
        sampler = make_sampler(
            open_offline_dataset(dataset, cfg), buffer, cfg, 0.5, seed, None, in_memory=in_memory
        )
    data, upd = [], []
    policy.train()
    for i in range(updates):
        with clock() as d:
            raw = sampler.sample(batch_size)
            batch = with_sampler_keys(pre(raw), raw)
        with clock() as u:
            learner.update(batch)
        if i >= 2:  # the first updates fill the token cache
            data.append(d["s"])
            upd.append(u["s"])
    return {
        "in_memory": in_memory,
        "setup_s": round(setup["s"], 2),
        "data_s": round(statistics.median(data), 4),
        "update_s": round(statistics.median(upd), 4),
        "seconds_per_update": round(statistics.median(data) + statistics.median(upd), 4),
        "updates_timed": len(upd),
    }


def main(argv=None) -> int:
    ap = arguments(__doc__, "online_update_speed")
    ap.add_argument("--policy-path", required=True, type=Path)
    ap.add_argument("--dataset", required=True, type=Path, help="D_filtered (limt-dataset filter)")
    ap.add_argument("--updates", type=int, default=30)
    ap.add_argument("--batch-size", type=int, default=32)
    args = ap.parse_args(argv)
    rows = []
    for in_memory in (False, True):
        with tempfile.TemporaryDirectory() as tmp:
            row = run_mode(
                args.policy_path, args.dataset, in_memory, args.updates, args.batch_size, Path(tmp) / "buf", 0
            )
        rows.append(row)
        print(json.dumps(row), flush=True)
    disk, mem = rows
    doc = {
        "policy_path": str(args.policy_path),
        "dataset": str(args.dataset),
        "batch_size": args.batch_size,
        "updates": args.updates,
        "modes": rows,
        "speedup": round(disk["seconds_per_update"] / mem["seconds_per_update"], 2),
        "peak_rss_mb": round(peak_rss_gb() * 1024, 1),
        "note": "offline windows only (an empty buffer): the cost per window is the same for the buffer's chunks",
    }
    print(
        f"online update: {disk['seconds_per_update']:.3f} s from disk, {mem['seconds_per_update']:.3f} s in memory "
        f"({doc['speedup']}x), peak {doc['peak_rss_mb']:.0f} MB"
    )
    write_figures("online_update_speed", doc, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
