"""Seconds per lerobot-train update in each offline stage: ``cache_dataset`` on against LeRobot's windows.

Runs ``lerobot-train --config_path=configs/cpu.json`` on the same dataset with the same stage lengths, once with
``--policy.cache_dataset=true`` (the cpu config: one frame per sample from the loader, its window built by the
preprocessor's first step from the dataset in memory, tokens cached while the tokenizer is fixed) and once with
``false`` (LeRobot loads H + 1 frames of every windowed key per sample; the policy re-tokenizes them every
update), and reads LeRobot's own per-step log (``updt_s`` update time, ``data_s`` time waiting for the loader)
per stage. ``--before REF`` adds, in the same run, the cached path of the code at git ``REF`` (checked out in a
worktree under ``--workdir``, imported ahead of this tree's), so that a change of that path is timed against
what it replaced.

    .venv/bin/python bench/train_path_speed.py --dataset outputs/demo/data/play [--steps-per-stage 30] [--before REF]

``--method mtsac`` times MT-SAC's lerobot-train pretraining the same way (its ``cache_dataset`` against LeRobot's
2-frame windows), with the networks of ``configs/experiments/tier_b.json``'s MT-SAC:raw; ``--steps-per-stage`` is
then its number of updates.

Writes outputs/bench/train_path_speed.json (``train_path_speed_mtsac.json`` for MT-SAC; the runs under
``--workdir``, default outputs/bench/train_path_speed/).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

from timing import LEROBOT_TRAIN, OUT_DIR, ROOT, arguments, run_command, stage_medians, write_figures


def git(*args: str, check: bool = True) -> str:
    done = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=True, check=check)
    return done.stdout.strip()


def checkout(ref: str, where: Path) -> Path:
    """A detached worktree of ``ref`` at ``where`` (replacing an old one there)."""
    git("worktree", "remove", "--force", str(where), check=False)
    shutil.rmtree(where, ignore_errors=True)
    where.parent.mkdir(parents=True, exist_ok=True)
    git("worktree", "add", "--detach", str(where), ref)
    return where


def mtsac_config(dataset: Path, out: Path) -> Path:
    """A lerobot-train config file (beside ``out``) of tier (b)'s MT-SAC:raw as the experiment resolves it."""
    from limt_lerobot.runs.experiment.resolve import load_experiment
    from limt_lerobot.runs.experiment.starts import encode_policy, policy_config

    exp = load_experiment(ROOT / "configs" / "experiments" / "tier_b.json")
    policy = encode_policy(policy_config(exp.method("MT-SAC:raw"), exp, 0))
    policy = {k: v for k, v in policy.items() if k not in ("input_features", "output_features")}
    path = out.parent / f"{out.name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    dataset_block = {"repo_id": f"local/{dataset.name}", "root": str(dataset)}
    path.write_text(json.dumps({"dataset": dataset_block, "policy": policy}, indent=1))
    return path


def run(
    dataset: Path,
    out: Path,
    cache: bool,
    n: int,
    batch: int,
    extra: list[str],
    method: str = "limt",
    source: Path = ROOT,
) -> dict:
    """One lerobot-train: LIMT's four stages of ``n`` updates (``source``'s configs/cpu.json) or MT-SAC's ``n``
    updates; ``source`` other than this tree: that checkout's packages are imported first."""
    common = [
        f"--dataset.repo_id=local/{dataset.name}",
        f"--dataset.root={dataset}",
        f"--output_dir={out}",
        f"--batch_size={batch}",
        f"--save_freq={10 * n}",
        "--log_freq=1",
        "--wandb.enable=false",
        f"--policy.cache_dataset={str(cache).lower()}",
    ]
    if method == "mtsac":
        flags = [f"--config_path={mtsac_config(dataset, out)}", f"--steps={n}", "--num_workers=1"]
    else:
        flags = [f"--config_path={source / 'configs' / 'cpu.json'}", f"--steps={4 * n}"]
        flags += [f"--policy.{s}_steps={n}" for s in ("tokenizer", "world_model", "filtered")]
    env = None if source == ROOT else {"PYTHONPATH": f"{source}:{source / 'policies'}"}
    done = run_command([LEROBOT_TRAIN, *flags, *common, *extra], env=env)
    per = stage_medians(done.output, single="mtsac")
    return {"cache_dataset": cache, "wall_s": round(done.wall_s, 1), "per_stage": per}


def main(argv=None) -> int:
    ap = arguments(__doc__, "train_path_speed")
    ap.add_argument("--dataset", required=True, help="an annotated play dataset (limt-dataset record-play)")
    ap.add_argument("--steps-per-stage", type=int, default=30)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--extra", action="append", default=[], help="one more lerobot-train flag per use")
    ap.add_argument("--method", choices=("limt", "mtsac"), default="limt")
    ap.add_argument("--workdir", default=str(OUT_DIR / "train_path_speed"), help="where the runs go")
    ap.add_argument("--before", default=None, help="a git ref whose cached path is timed in the same run")
    a = ap.parse_args(argv)
    out = Path(a.workdir)
    dataset = Path(a.dataset).absolute()
    res = {}
    runs = [("cache_dataset", True, ROOT), ("lerobot_windows", False, ROOT)]
    if a.before:
        runs.append((f"cache_dataset@{a.before}", True, checkout(a.before, out / "before_src")))
    try:
        for name, cache, source in runs:
            d = out / name.replace("@", "_at_")
            shutil.rmtree(d, ignore_errors=True)
            res[name] = run(dataset, d, cache, a.steps_per_stage, a.batch_size, a.extra, a.method, source)
            if source != ROOT:
                res[name]["commit"] = git("rev-parse", a.before)
            print(json.dumps(res, indent=1), flush=True)
    finally:
        if a.before:
            git("worktree", "remove", "--force", str(out / "before_src"), check=False)
    c = res["cache_dataset"]["per_stage"]
    res["speedup"] = {  # how many times faster the cached path (this tree's) is than each other row
        other: {
            s: round(res[other]["per_stage"][s]["seconds_per_update"] / c[s]["seconds_per_update"], 2)
            for s in c
            if s in res[other]["per_stage"]
        }
        for other, _, _ in runs[1:]
    }
    res["commit"] = git("rev-parse", "HEAD")
    res["setup"] = {
        "dataset": str(a.dataset),
        "steps_per_stage": a.steps_per_stage,
        "batch_size": a.batch_size,
        "config": "configs/cpu.json" if a.method == "limt" else "configs/experiments/tier_b.json, MT-SAC:raw",
        "method": a.method,
        "cpus": os.cpu_count(),
        "extra": a.extra,
    }
    print(json.dumps(res["speedup"]))
    write_figures("train_path_speed" if a.method == "limt" else "train_path_speed_mtsac", res, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
