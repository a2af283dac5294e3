"""Seconds per lerobot-train update of tier (a)'s MBRL-ST in each offline stage, ``cache_dataset`` on and off,
beside tier (a)'s LIMT (cached, as the experiment runs it) in the same run.

MBRL-ST is six single-task LIMTs. Without ``cache_dataset`` LeRobot's loader decodes H + 1 frames of every
windowed key per sample and every member re-tokenizes its windows on every update; with it the policy holds the
dataset in memory once, builds each sample's window before routing it, and each member caches its own tokens.
Both run ``configs/experiments/tier_a.json``'s MBRL-ST (networks, batch 120, one loader worker) with its stages
cut to ``--steps-per-stage`` updates; the medians skip each stage's first two updates (caches being built).

    .venv/bin/python bench/mbrl_st_speed.py --dataset data/play_d [--steps-per-stage 12]

Writes outputs/bench/mbrl_st_speed.json (the runs under ``--workdir``, default outputs/bench/mbrl_st_speed/).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from timing import LEROBOT_TRAIN, OUT_DIR, ROOT, arguments, run_command, stage_medians, write_figures

FILTERED_STEPS = 2  # too few to time: the filtered stage's two updates are its warm-up


def train_config(method_name: str, dataset: Path, out: Path, n: int, cache: bool) -> dict:
    """tier (a)'s lerobot-train config of ``method_name`` with every stage cut to ``n`` updates."""
    from limt_lerobot.runs.experiment.resolve import load_experiment
    from limt_lerobot.runs.experiment.starts import encode_policy, policy_config

    exp = load_experiment(ROOT / "configs" / "experiments" / "tier_a.json")
    method = exp.method(method_name)
    cfg = policy_config(
        method,
        exp,
        0,
        tokenizer_steps=n,
        world_model_steps=n,
        filtered_steps=FILTERED_STEPS,
        cache_dataset=cache,
    )
    policy = {k: v for k, v in encode_policy(cfg).items() if k not in ("input_features", "output_features")}
    return {
        "dataset": {"repo_id": f"local/{dataset.name}", "root": str(dataset)},
        "policy": policy,
        "output_dir": str(out),
        "job_name": out.name,
        "seed": 0,
        "steps": 3 * n + FILTERED_STEPS,
        "batch_size": int(method.pretrain["batch_size"]),
        "num_workers": int(method.pretrain.get("num_workers", 0)),
        "save_freq": 10**6,
        "log_freq": 1,
        "env_eval_freq": 0,
        "wandb": {"enable": False},
    }


def run(method_name: str, dataset: Path, out: Path, n: int, cache: bool) -> dict:
    if out.exists():
        shutil.rmtree(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cfg_path = out.parent / f"{out.name}.json"
    cfg_path.write_text(json.dumps(train_config(method_name, dataset, out, n, cache), indent=1))
    done = run_command([LEROBOT_TRAIN, f"--config_path={cfg_path}"])
    per = stage_medians(done.output)
    if "tokenizer" not in per or "actor_critic" not in per:
        raise RuntimeError(
            f"no per-step log lines for every stage in lerobot-train's output:\n{done.output[-2000:]}"
        )
    return {"method": method_name, "cache_dataset": cache, "wall_s": round(done.wall_s, 1), "per_stage": per}


def main(argv=None) -> int:
    ap = arguments(__doc__, "mbrl_st_speed")
    ap.add_argument("--dataset", required=True, help="tier (a)'s play dataset (data/play_d)")
    ap.add_argument("--steps-per-stage", type=int, default=12)
    ap.add_argument("--workdir", default=str(OUT_DIR / "mbrl_st_speed"), help="where the runs go")
    a = ap.parse_args(argv)
    dataset, out, n = Path(a.dataset).absolute(), Path(a.workdir), a.steps_per_stage
    if n < 4:
        raise SystemExit(
            "--steps-per-stage must be at least 4 (the first two updates of a stage are not timed)"
        )
    res = {}
    for key, method, cache in (
        ("mbrl_st_cached", "MBRL-ST", True),
        ("mbrl_st_lerobot_windows", "MBRL-ST", False),
        ("limt_cached", "LIMT", True),
    ):
        res[key] = run(method, dataset, out / key, n, cache)
        print(json.dumps({key: res[key]}, indent=1), flush=True)
    c, w, ref = (res[k]["per_stage"] for k in ("mbrl_st_cached", "mbrl_st_lerobot_windows", "limt_cached"))
    res["speedup_of_the_cache"] = {
        s: round(w[s]["seconds_per_update"] / c[s]["seconds_per_update"], 2) for s in c if s in w
    }
    res["mbrl_st_cached_over_limt"] = {
        s: round(c[s]["seconds_per_update"] / ref[s]["seconds_per_update"], 2) for s in c if s in ref
    }
    res["setup"] = {
        "dataset": str(a.dataset),
        "steps_per_stage": n,
        "filtered_steps": FILTERED_STEPS,
        "config": "configs/experiments/tier_a.json (MBRL-ST, LIMT), stages cut",
        "cpus": os.cpu_count(),
    }
    print(json.dumps({k: res[k] for k in ("speedup_of_the_cache", "mbrl_st_cached_over_limt")}))
    write_figures("mbrl_st_speed", res, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
