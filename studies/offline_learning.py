"""Offline learning of LIMT on recorded play-table data, with the cpu config (issue 4's evidence).

1. records a training dataset and a held-out dataset (another seed) with ``limt-dataset record-play``
   (reused when already present under ``--data``);
2. pretrains with LeRobot's own trainer: ``lerobot-train --config_path=configs/cpu.json`` (tokenizer ->
   world model with relabeling -> filtered -> actor-critic with behaviour cloning);
3. measures every stage on the held-out episodes against its baseline
   (``limt_lerobot.evaluation.diagnostics``) and writes JSON and a PNG of a decoded imagined trajectory.

    .venv/bin/python studies/offline_learning.py [--episodes 300] [--steps N] [--out outputs/studies/offline_learning]

Budget: stated in the JSON (``train_wall_s``, steps, batch size); on 2 cores the default is about an hour.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent


def record(out: Path, episodes: int, seed: int, workers: int, random_segments: float = 0.0) -> None:
    if (out / "meta" / "info.json").is_file():
        print(f"[offline_learning] reusing {out}")
        return
    cmd = [
        str(VENV_BIN / "limt-dataset"),
        "record-play",
        "--out",
        str(out),
        "--episodes",
        str(episodes),
        "--workers",
        str(workers),
        "--seed",
        str(seed),
    ]
    if random_segments:
        cmd += ["--random_segments", str(random_segments)]
    print("[offline_learning]", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=300, help="annotated training episodes to record")
    ap.add_argument("--heldout-episodes", type=int, default=48)
    ap.add_argument("--data", default=str(ROOT / "outputs" / "bench" / "data"))
    ap.add_argument("--out", default=str(ROOT / "outputs" / "bench" / "offline_learning"))
    ap.add_argument("--config", default=str(ROOT / "configs" / "cpu.json"))
    ap.add_argument("--steps", type=int, default=None, help="override the config's total updates")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--extra",
        action="append",
        default=[],
        help="one more lerobot-train override per use, e.g. --extra=--policy.actor_critic.bc_weight=0",
    )
    ap.add_argument(
        "--random-segments",
        type=float,
        default=0.0,
        help="record the training data with random-action segments before this fraction of tasks",
    )
    ap.add_argument(
        "--windows",
        type=int,
        default=512,
        help="held-out windows scored (96 until the development study showed its noise: docs/results.md)",
    )
    ap.add_argument("--skip-train", action="store_true", help="only evaluate an existing run in --out")
    args = ap.parse_args(argv)

    data, out = Path(args.data), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    train_name = f"play_train_segments{args.random_segments:g}" if args.random_segments else "play_train"
    train_root, heldout_root = data / train_name, data / "play_heldout"
    record(train_root, args.episodes, seed=1, workers=args.workers, random_segments=args.random_segments)
    record(heldout_root, args.heldout_episodes, seed=12345, workers=args.workers)

    train_dir = out / "train"
    cfg = json.loads(Path(args.config).read_text())
    steps = args.steps or cfg["steps"]
    if args.skip_train:  # the run's own count, not the config's
        state = train_dir / "checkpoints" / "last" / "training_state" / "training_step.json"
        steps = json.loads(state.read_text())["step"] if state.is_file() else steps
    t0 = time.time()
    if not args.skip_train:
        cmd = [
            str(VENV_BIN / "lerobot-train"),
            f"--config_path={args.config}",
            f"--dataset.repo_id=local/{train_name}",
            f"--dataset.root={train_root}",
            f"--output_dir={train_dir}",
            f"--steps={steps}",
            *args.extra,
        ]
        resume = train_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json"
        if resume.is_file():
            cmd = [
                str(VENV_BIN / "lerobot-train"),
                f"--config_path={resume}",
                "--resume=true",
                f"--steps={steps}",
            ]
        print("[offline_learning]", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    train_wall = time.time() - t0

    import torch

    import lerobot_policy_limt  # noqa: F401
    from lerobot_policy_limt import LIMTPolicy
    from limt_lerobot.evaluation.diagnostics import full_report

    torch.manual_seed(0)
    policy = LIMTPolicy.from_pretrained(train_dir / "checkpoints" / "last" / "pretrained_model")
    report = full_report(policy, heldout_root, n=args.windows, png_path=out / "imagined_trajectory.png")
    c = policy.config
    report["budget"] = {
        "train_wall_s": round(train_wall, 1),
        "steps": steps,
        "batch_size": cfg["batch_size"],
        "stage_boundaries": list(c.stage_boundaries),
        "config": str(Path(args.config).relative_to(ROOT)),
        "machine_cpus": os.cpu_count(),
        "train_episodes": args.episodes,
        "train_data": train_name,
        "heldout_episodes": args.heldout_episodes,
        "heldout_windows": args.windows,
        "overrides": args.extra,
    }
    tok, wm = report["tokenizer"], report["world_model"]
    report["checks"] = {
        "tokenizer_l1_at_most_third_of_mean_image": tok["l1_ratio_to_mean_image"] <= 1 / 3,
        "tokenizer_foreground_beats_mean_image": tok["foreground_image_l1"] < tok["foreground_mean_image_l1"],
        "codebook_not_collapsed": tok["image_codes_used"] >= 0.25 * tok["vocab_size"],
        "world_model_changed_tokens_beat_copy": wm["changed_token_acc"] > wm["changed_token_copy_acc"],
        "reward_mse_under_half_variance": wm["reward_mse_over_variance"] < 0.5,
        "effector_tracked_open_loop": wm.get("open_loop_error_ratio", 9.0) < 0.5,
        # the recorded actions are expert only for their own instruction: the target-task windows
        "expert_ranked_above_random": wm["by_group"]
        .get("target_task", wm)
        .get("expert_ranked_above_random", 0.0)
        > 0.5,
        "actions_depend_on_instruction": report["select_action"]["min_pairwise_max_abs_diff"] > 1e-3,
    }
    path = out / "offline_learning.json"
    path.write_text(json.dumps(report, indent=2))
    print(json.dumps({k: report[k] for k in ("tokenizer", "world_model", "checks", "budget")}, indent=2))
    print(f"[offline_learning] wrote {path} and {out / 'imagined_trajectory.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
