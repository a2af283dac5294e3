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

Writes outputs/bench/train_path_speed.json (``train_path_speed_mtsac.json`` for MT-SAC; the runs under
``--workdir``, default outputs/bench/train_path_speed/).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

from timing import LEROBOT_TRAIN, OUT_DIR, ROOT, arguments, run_command, stage_medians, write_figures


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
    dataset: Path, out: Path, cache: bool, n: int, batch: int, extra: list[str], method: str = "limt"
) -> dict:
    """One lerobot-train: LIMT's four stages of ``n`` updates (configs/cpu.json) or MT-SAC's ``n`` updates."""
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
        flags = [f"--config_path={ROOT / 'configs' / 'cpu.json'}", f"--steps={4 * n}"]
        flags += [f"--policy.{s}_steps={n}" for s in ("tokenizer", "world_model", "filtered")]
    done = run_command([LEROBOT_TRAIN, *flags, *common, *extra])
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
    a = ap.parse_args(argv)
    out = Path(a.workdir)
    res = {}
    for cache in (True, False):
        d = out / ("cached" if cache else "windows")
        shutil.rmtree(d, ignore_errors=True)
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
    print(json.dumps(res["speedup"]))
    write_figures("train_path_speed" if a.method == "limt" else "train_path_speed_mtsac", res, a.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
