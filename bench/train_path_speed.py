"""Seconds per lerobot-train update in each offline stage: ``cache_dataset`` on against LeRobot's windows.

Runs ``lerobot-train --config_path=configs/cpu.json`` twice on the same dataset with the same stage lengths,
once with ``--policy.cache_dataset=true`` (the cpu config: frames in memory, one frame per sample from the
loader, tokens cached while the tokenizer is fixed) and once with ``false`` (LeRobot loads H + 1 frames of
every windowed key per sample; the policy re-tokenizes them every update), and reads LeRobot's own per-step
log (``updt_s`` update time, ``data_s`` time waiting for the loader) per stage.

    .venv/bin/python bench/train_path_speed.py --dataset outputs/demo/data/play [--steps-per-stage 30]

``--method mtsac`` times MT-SAC's lerobot-train pretraining the same way (its ``cache_dataset`` against LeRobot's
2-frame windows), with the networks of ``configs/experiments/tier_b.json``'s MT-SAC:raw; ``--steps-per-stage`` is
then its number of updates.

Writes outputs/bench/train_path_speed.json (``train_path_speed_mtsac.json`` for MT-SAC).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
STAGES = ("tokenizer", "world_model", "filtered", "actor_critic")


def timed_run(cmd: list[str]) -> tuple[float, str]:
    """Run a lerobot-train command offline: (wall seconds, its stdout and stderr)."""
    t0 = time.perf_counter()
    p = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"lerobot-train failed:\n{p.stderr[-3000:]}")
    return wall, p.stdout + p.stderr


def mtsac_flags() -> list[str]:
    """tier (b)'s MT-SAC:raw policy block as lerobot-train flags."""
    cfg = json.loads((ROOT / "configs" / "experiments" / "tier_b.json").read_text())
    block = next(m for m in cfg["methods"] if m["name"] == "MT-SAC:raw")["policy"]
    return ["--policy.type=mtsac"] + [
        f"--policy.{k}={json.dumps(v) if isinstance(v, list) else str(v).lower() if isinstance(v, bool) else v}"
        for k, v in block.items()
    ]


def run(
    dataset: Path, out: Path, cache: bool, n: int, batch: int, extra: list[str], method: str = "limt"
) -> dict:
    if method == "mtsac":
        return run_single_stage(dataset, out, cache, n, batch, extra)
    cmd = [
        str(BIN / "lerobot-train"),
        f"--config_path={ROOT / 'configs' / 'cpu.json'}",
        f"--dataset.repo_id=local/{dataset.name}",
        f"--dataset.root={dataset}",
        f"--output_dir={out}",
        f"--steps={4 * n}",
        f"--batch_size={batch}",
        f"--save_freq={10 * n}",
        "--log_freq=1",
        "--wandb.enable=false",
        f"--policy.tokenizer_steps={n}",
        f"--policy.world_model_steps={n}",
        f"--policy.filtered_steps={n}",
        f"--policy.cache_dataset={str(cache).lower()}",
        *extra,
    ]
    wall, output = timed_run(cmd)
    rows = {s: {"updt_s": [], "data_s": []} for s in STAGES}
    for m in re.finditer(r"step:(\d+) .*?updt_s:([\d.]+) data_s:([\d.]+).*?stage:([\d.]+)", output):
        step, stage = int(m.group(1)), STAGES[int(float(m.group(4)))]
        if (step - 1) % n < 2:  # the first two updates of a stage build caches and warm up
            continue
        rows[stage]["updt_s"].append(float(m.group(2)))
        rows[stage]["data_s"].append(float(m.group(3)))
    per = {
        s: {
            "update_s": round(statistics.median(r["updt_s"]), 4),
            "data_wait_s": round(statistics.median(r["data_s"]), 4),
            "seconds_per_update": round(statistics.median(r["updt_s"]) + statistics.median(r["data_s"]), 4),
            "updates_timed": len(r["updt_s"]),
        }
        for s, r in rows.items()
        if r["updt_s"]
    }
    return {"cache_dataset": cache, "wall_s": round(wall, 1), "per_stage": per}


def run_single_stage(dataset: Path, out: Path, cache: bool, n: int, batch: int, extra: list[str]) -> dict:
    cmd = [
        str(BIN / "lerobot-train"),
        *mtsac_flags(),
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        f"--dataset.repo_id=local/{dataset.name}",
        f"--dataset.root={dataset}",
        f"--output_dir={out}",
        f"--steps={n}",
        f"--batch_size={batch}",
        "--num_workers=1",
        f"--save_freq={10 * n}",
        "--log_freq=1",
        "--wandb.enable=false",
        f"--policy.cache_dataset={str(cache).lower()}",
        *extra,
    ]
    wall, output = timed_run(cmd)
    updt, data = [], []
    for m in re.finditer(r"step:(\d+) .*?updt_s:([\d.]+) data_s:([\d.]+)", output):
        if int(m.group(1)) > 2:  # the first two updates build the cache and warm up
            updt.append(float(m.group(2)))
            data.append(float(m.group(3)))
    if not updt:
        raise RuntimeError(f"no per-step log lines in lerobot-train's output:\n{(output)[-2000:]}")
    stage = {
        "update_s": round(statistics.median(updt), 4),
        "data_wait_s": round(statistics.median(data), 4),
        "seconds_per_update": round(statistics.median(updt) + statistics.median(data), 4),
        "updates_timed": len(updt),
    }
    return {"cache_dataset": cache, "wall_s": round(wall, 1), "per_stage": {"mtsac": stage}}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True, help="an annotated play dataset (limt-dataset record-play)")
    ap.add_argument("--steps-per-stage", type=int, default=30)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--extra", action="append", default=[], help="one more lerobot-train flag per use")
    ap.add_argument("--method", choices=("limt", "mtsac"), default="limt")
    ap.add_argument("--out", default=str(ROOT / "outputs" / "bench" / "train_path_speed"))
    a = ap.parse_args(argv)
    out = Path(a.out)
    res = {}
    for cache in (True, False):
        d = out / ("cached" if cache else "windows")
        if d.exists():
            import shutil

            shutil.rmtree(d)
        res["cache_dataset" if cache else "lerobot_windows"] = run(
            Path(a.dataset).absolute(), d, cache, a.steps_per_stage, a.batch_size, a.extra, a.method
        )
        print(json.dumps(res, indent=1), flush=True)
    c, w = res["cache_dataset"]["per_stage"], res["lerobot_windows"]["per_stage"]
    res["speedup"] = {
        s: round(w[s]["seconds_per_update"] / c[s]["seconds_per_update"], 2) for s in c if s in w
    }
    res["setup"] = {
        "dataset": str(a.dataset),
        "steps_per_stage": a.steps_per_stage,
        "batch_size": a.batch_size,
        "config": "configs/cpu.json" if a.method == "limt" else "configs/experiments/tier_b.json, MT-SAC:raw",
        "method": a.method,
        "cpus": os.cpu_count(),
        "extra": a.extra,
    }
    path = (
        ROOT
        / "outputs"
        / "bench"
        / ("train_path_speed.json" if a.method == "limt" else "train_path_speed_mtsac.json")
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(res, indent=2))
    print(json.dumps(res["speedup"]), f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
