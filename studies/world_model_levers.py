"""World-model levers from one tokenizer checkpoint, scored on development episodes (not the held-out ones).

Each variant resumes ``lerobot-train`` from the same checkpoint taken at the end of the tokenizer stage (a
copy, so the source run is untouched), trains ``--wm-steps`` world-model updates with its overrides, and is
scored by ``limt_lerobot.evaluation.diagnostics.world_model_report`` on episodes recorded with another seed (``--dev``,
seed 777 by default). The control variant has no overrides; a checkpoint of the source run at the same update
count can stand in for it (``--control-checkpoint``).

    .venv/bin/python studies/world_model_levers.py --source outputs/bench/ol_item3_full/train/checkpoints/003000 \\
        --variant symlog=--policy.world_model.reward_target=symlog \\
        --variant raw_w1=--policy.world_model.reward_loss_weight=1.0 \\
        --control-checkpoint outputs/bench/ol_item3_full/train/checkpoints/004500

Writes ``OUT/world_model_levers.json`` (each variant's scores, all windows and by group, and its wall time).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent
KEYS = (
    "token_acc",
    "copy_acc",
    "changed_token_acc",
    "reward_mse_over_variance",
    "open_loop_error_ratio",
    "expert_ranked_above_random",
    "imagined_return_expert",
    "imagined_return_random",
    "true_return_expert",
    "ranked_windows",
    "ranking_by_task",
)


def prepare(source: Path, run: Path) -> Path:
    """Copy the checkpoint into ``run/train/checkpoints`` and point its train config at the copy."""
    ckpts = run / "train" / "checkpoints"
    dst = ckpts / source.name
    if not dst.is_dir():
        ckpts.mkdir(parents=True, exist_ok=True)
        shutil.copytree(source, dst)
        cfg_path = dst / "pretrained_model" / "train_config.json"
        cfg = json.loads(cfg_path.read_text())
        cfg["output_dir"] = str(run / "train")
        cfg_path.write_text(json.dumps(cfg, indent=2))
    last = ckpts / "last"
    if not last.exists():
        last.symlink_to(source.name)
    return last / "pretrained_model" / "train_config.json"


def score(checkpoint: Path, dev: Path, n: int) -> dict:
    import torch

    import lerobot_policy_limt  # noqa: F401
    from lerobot_policy_limt import LIMTPolicy
    from limt_lerobot.evaluation.diagnostics import held_out_batch, world_model_report

    torch.manual_seed(0)
    policy = LIMTPolicy.from_pretrained(checkpoint / "pretrained_model")
    report = world_model_report(policy, held_out_batch(dev, policy.config.horizon, n=n, seed=0))
    pick = lambda d: {k: d[k] for k in KEYS if k in d}  # noqa: E731
    return {
        "train_step": int(policy.train_step),
        "all": pick(report),
        "by_group": {g: pick(v) for g, v in report["by_group"].items()},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--source", required=True, help="a checkpoint directory at the end of the tokenizer stage"
    )
    ap.add_argument("--variant", action="append", default=[], help="NAME=--override[,--override...]")
    ap.add_argument(
        "--control-checkpoint", default=None, help="the source run's checkpoint at the same count"
    )
    ap.add_argument("--wm-steps", type=int, default=1500)
    ap.add_argument("--dev", default=str(ROOT / "outputs" / "bench" / "data" / "play_dev"))
    ap.add_argument("--dev-episodes", type=int, default=48)
    ap.add_argument("--windows", type=int, default=96)
    ap.add_argument("--out", default=str(ROOT / "outputs" / "bench" / "wm_study"))
    args = ap.parse_args(argv)

    source, out, dev = Path(args.source).resolve(), Path(args.out), Path(args.dev)
    if not (dev / "meta" / "info.json").is_file():
        subprocess.run(
            [str(VENV_BIN / "limt-dataset"), "record-play", f"--out={dev}"]
            + [f"--episodes={args.dev_episodes}", "--seed=777", "--workers=2"],
            check=True,
        )
    start = json.loads((source / "training_state" / "training_step.json").read_text())["step"]
    steps = start + args.wm_steps
    results = {"source": str(source), "dev": str(dev), "wm_steps": args.wm_steps, "variants": {}}
    if args.control_checkpoint:
        results["variants"]["control"] = {
            "overrides": [],
            "checkpoint": args.control_checkpoint,
            **score(Path(args.control_checkpoint), dev, args.windows),
        }
    for spec in args.variant:
        name, _, flags = spec.partition("=")
        run = out / name
        final = run / "train" / "checkpoints" / f"{steps:06d}"
        t0 = time.time()
        if not final.is_dir():
            cmd = [
                str(VENV_BIN / "lerobot-train"),
                f"--config_path={prepare(source, run)}",
                "--resume=true",
                f"--steps={steps}",
                *[f for f in flags.split(",") if f],
            ]
            print("[world_model_levers]", " ".join(cmd), flush=True)
            with open(run / "train.log", "a") as log:
                subprocess.run(
                    cmd,
                    check=True,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    env={**os.environ, "HF_HUB_OFFLINE": "1"},
                )
        wall = time.time() - t0
        results["variants"][name] = {
            "overrides": flags.split(","),
            "checkpoint": str(final),
            "train_wall_s": round(wall, 1),
            **score(final, dev, args.windows),
        }
    path = out / "world_model_levers.json"
    out.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(results, indent=2))
    print(json.dumps(results, indent=2))
    print(f"[world_model_levers] wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
