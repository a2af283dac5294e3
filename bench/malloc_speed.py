"""Seconds per lerobot-train update, kernel CPU time and page faults under glibc's default malloc against
glibc tunables: transparent huge pages for malloc's blocks, and keeping freed memory for reuse.

PyTorch's CPU allocator takes every tensor from malloc and gives it back when freed; glibc hands large
blocks back to the kernel at once, so each update faults its activations in again page by page. This runs
the same short lerobot-train (every stage of the given config, ``--steps-per-stage`` updates each) once per
malloc setting and reads LeRobot's per-step log (``updt_s``) per stage, with the child's user and system CPU
seconds, minor page faults and peak resident memory from ``wait4``.

    .venv/bin/python bench/malloc_speed.py --dataset data/play_d [--config configs/cpu.json] [--steps-per-stage 8]

The settings: glibc's defaults, :data:`limt_lerobot.runs.phases.MALLOC_SETTINGS` (what ``limt`` and its
lerobot-train children run with), a fixed mmap threshold with no heap trimming, and both.
Writes outputs/bench/malloc_speed.json.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from limt_lerobot.runs.phases import MALLOC_SETTINGS  # noqa: E402

BIN = Path(sys.executable).parent
STAGES = ("tokenizer", "world_model", "filtered", "actor_critic")
# freed blocks kept for reuse: a fixed mmap threshold at glibc's 32 MiB ceiling and no trimming of the heap
KEEP_MEMORY = "glibc.malloc.mmap_threshold=33554432:glibc.malloc.trim_threshold=1073741824"
VARIANTS = {
    "glibc_default": None,
    "runner_setting": MALLOC_SETTINGS,
    "keep_memory": KEEP_MEMORY,
    "runner_setting_and_keep_memory": f"{MALLOC_SETTINGS}:{KEEP_MEMORY}",
}


def run(config: Path, dataset: Path, out: Path, n: int, tunables: str | None) -> dict:
    cmd = [
        str(BIN / "lerobot-train"),
        f"--config_path={config}",
        f"--dataset.repo_id=local/{dataset.name}",
        f"--dataset.root={dataset}",
        f"--output_dir={out}",
        f"--steps={4 * n}",
        f"--save_freq={10 * n}",
        "--log_freq=1",
        "--wandb.enable=false",
        "--policy.pretrained_path=null",
        f"--policy.tokenizer_steps={n}",
        f"--policy.world_model_steps={n}",
        f"--policy.filtered_steps={n}",
    ]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TQDM_DISABLE": "1"}
    env.pop("GLIBC_TUNABLES", None)
    if tunables:
        env["GLIBC_TUNABLES"] = tunables
    with tempfile.TemporaryFile("w+") as log:
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, text=True, env=env)
        _, status, usage = os.wait4(p.pid, 0)
        wall = time.perf_counter() - t0
        log.seek(0)
        output = log.read()
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"lerobot-train failed ({tunables}):\n{output[-3000:]}")
    rows = {s: [] for s in STAGES}
    for m in re.finditer(r"step:(\d+) .*?updt_s:([\d.]+) .*?stage:([\d.]+)", output):
        step, stage = int(m.group(1)), STAGES[int(float(m.group(3)))]
        if (step - 1) % n >= 2:  # the first two updates of a stage build caches and warm up
            rows[stage].append(float(m.group(2)))
    if not any(rows.values()):
        raise RuntimeError(f"no per-step log lines in lerobot-train's output:\n{output[-2000:]}")
    return {
        "glibc_tunables": tunables,
        "wall_s": round(wall, 1),
        "user_cpu_s": round(usage.ru_utime, 1),
        "system_cpu_s": round(usage.ru_stime, 1),
        "minor_page_faults": usage.ru_minflt,
        "peak_rss_mib": round(usage.ru_maxrss / 1024),
        "update_s": {s: round(statistics.median(r), 4) for s, r in rows.items() if r},
        "updates_timed": {s: len(r) for s, r in rows.items() if r},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True, help="an annotated play dataset (limt-dataset record-play)")
    ap.add_argument("--config", default=str(ROOT / "configs" / "cpu.json"), help="a lerobot-train config")
    ap.add_argument("--steps-per-stage", type=int, default=8)
    ap.add_argument("--out", default=str(ROOT / "outputs" / "bench" / "malloc_speed"))
    a = ap.parse_args(argv)
    res = {}
    for name, tunables in VARIANTS.items():
        d = Path(a.out) / name
        shutil.rmtree(d, ignore_errors=True)
        res[name] = run(Path(a.config).absolute(), Path(a.dataset).absolute(), d, a.steps_per_stage, tunables)
        print(name, json.dumps(res[name]), flush=True)
    base = res["glibc_default"]["update_s"]
    res["speedup_vs_default"] = {
        name: {s: round(base[s] / r["update_s"][s], 2) for s in base if s in r["update_s"]}
        for name, r in res.items()
        if name in VARIANTS and name != "glibc_default"
    }
    res["setup"] = {
        "dataset": str(a.dataset),
        "config": str(a.config),
        "steps_per_stage": a.steps_per_stage,
        "cpus": os.cpu_count(),
    }
    path = ROOT / "outputs" / "bench" / "malloc_speed.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(res, indent=2))
    print(json.dumps(res["speedup_vs_default"]), f"\nwrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
