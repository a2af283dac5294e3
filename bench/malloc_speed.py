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
Writes outputs/bench/malloc_speed.json (the runs under ``--workdir``, default outputs/bench/malloc_speed/).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

from timing import LEROBOT_TRAIN, OUT_DIR, ROOT, arguments, run_command, stage_medians, write_figures

sys.path.insert(0, str(ROOT))

from limt_lerobot.runs.phases import MALLOC_SETTINGS  # noqa: E402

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
        LEROBOT_TRAIN,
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
    done = run_command(cmd, env={"GLIBC_TUNABLES": tunables})  # None: glibc's defaults
    per = stage_medians(done.output)
    usage = done.usage
    return {
        "glibc_tunables": tunables,
        "wall_s": round(done.wall_s, 1),
        "user_cpu_s": round(usage.ru_utime, 1),
        "system_cpu_s": round(usage.ru_stime, 1),
        "minor_page_faults": usage.ru_minflt,
        "peak_rss_mib": round(usage.ru_maxrss / 1024),
        "update_s": {s: r["update_s"] for s, r in per.items()},
        "updates_timed": {s: r["updates_timed"] for s, r in per.items()},
    }


def main(argv=None) -> int:
    ap = arguments(__doc__, "malloc_speed")
    ap.add_argument("--dataset", required=True, help="an annotated play dataset (limt-dataset record-play)")
    ap.add_argument("--config", default=str(ROOT / "configs" / "cpu.json"), help="a lerobot-train config")
    ap.add_argument("--steps-per-stage", type=int, default=8)
    ap.add_argument("--workdir", default=str(OUT_DIR / "malloc_speed"), help="where the runs go")
    a = ap.parse_args(argv)
    res = {}
    for name, tunables in VARIANTS.items():
        d = Path(a.workdir) / name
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
    print(json.dumps(res["speedup_vs_default"]))
    write_figures("malloc_speed", res, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
