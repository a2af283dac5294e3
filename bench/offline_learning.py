"""Offline learning of LIMT on recorded play-table data, with the cpu config (issue 4's evidence).

1. records a training dataset and a held-out dataset (another seed) with ``limt-dataset record-play``
   (reused when already present under ``--data``);
2. pretrains with LeRobot's own trainer: ``lerobot-train --config_path=configs/cpu.json`` (tokenizer ->
   world model with relabeling -> filtered -> actor-critic with behaviour cloning);
3. measures every stage on the held-out episodes against its baseline
   (``lerobot_policy_limt.diagnostics``) and writes JSON and a PNG of a decoded imagined trajectory.

    .venv/bin/python bench/offline_learning.py [--episodes 300] [--steps N] [--out outputs/bench/offline_learning]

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


def record(out: Path, episodes: int, seed: int, workers: int) -> None:
    if (out / "meta" / "info.json").is_file():
        print(f"[offline_learning] reusing {out}")
        return
    cmd = [str(VENV_BIN / "limt-dataset"), "record-play", "--out", str(out), "--episodes", str(episodes),
           "--workers", str(workers), "--seed", str(seed)]
    print("[offline_learning]", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def cached_tokenizer_stage(policy, cfg: dict, args, train_root: Path) -> dict:
    """``--tok-extra-steps`` tokenizer updates on the decoded frames of the -play dataset (or the state
    saved in ``--tok-state`` by an earlier run of the same stage); replaces ``policy.tokenizer``."""
    import torch

    from lerobot_policy_limt.token_cache import FrameCache, train_tokenizer
    from limt_lerobot.models.tokenizer import Tokenizer

    c = policy.config
    if args.tok_reinit:
        # a fresh tokenizer with --config's tokenizer options (the checkpoint may predate them)
        for k, v in cfg["policy"].items():
            if k.startswith("tokenizer_") or k in ("foreground_weight", "perceptual_every", "dead_code_reinit"):
                setattr(c, k, tuple(v) if isinstance(v, list) else v)
        torch.manual_seed(0)
        policy.tokenizer = Tokenizer(c.tokenizer_config())
    state = Path(args.tok_state) if args.tok_state else None
    if state is not None and args.tok_wait and not args.tok_only:
        while not state.is_file():
            print(f"[offline_learning] waiting for {state}", flush=True)
            time.sleep(30)
    if state is not None and state.is_file():
        from safetensors.torch import load_file

        policy.tokenizer.load_state_dict(load_file(state))
        policy.tokenizer.eval()
        info = json.loads(state.with_suffix(".json").read_text())
        print(f"[offline_learning] tokenizer from {state} ({info['steps']} cached steps, {info['train_s']} s)")
        return info
    t1 = time.time()
    play_root = train_root.with_name(train_root.name + "-play")
    frames = FrameCache.build(play_root if play_root.is_dir() else train_root)
    t_build = time.time() - t1
    log = train_tokenizer(policy, frames, args.tok_extra_steps, batch_size=args.tok_extra_batch,
                          final_lr_fraction=args.tok_final_lr_fraction)
    info = {"steps": args.tok_extra_steps, "batch_size": args.tok_extra_batch, "reinit": args.tok_reinit,
            "final_lr_fraction": args.tok_final_lr_fraction, "frames": int(frames.images.shape[0]),
            "cache_build_s": round(t_build, 1), "train_s": round(time.time() - t1 - t_build, 1), "log": log}
    if state is not None:
        from safetensors.torch import save_file

        state.parent.mkdir(parents=True, exist_ok=True)
        tmp = state.with_suffix(".tmp")
        save_file({k: v.contiguous() for k, v in policy.tokenizer.state_dict().items()}, str(tmp))
        state.with_suffix(".json").write_text(json.dumps(info, indent=2))
        tmp.replace(state)  # the state file appears only complete
    return info


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=300, help="annotated training episodes to record")
    ap.add_argument("--heldout-episodes", type=int, default=48)
    ap.add_argument("--data", default=str(ROOT / "outputs" / "bench" / "data"))
    ap.add_argument("--out", default=str(ROOT / "outputs" / "bench" / "offline_learning"))
    ap.add_argument("--config", default=str(ROOT / "configs" / "cpu.json"))
    ap.add_argument("--steps", type=int, default=None, help="override the config's total updates")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--extra", nargs="*", default=[], help="extra lerobot-train overrides, e.g. --policy.bc_weight=0")
    ap.add_argument("--skip-train", action="store_true", help="only evaluate an existing run in --out")
    ap.add_argument("--wm-extra-steps", type=int, default=0,
                    help="after lerobot-train: this many more world-model updates on the frozen tokenizer's cached "
                         "tokens (token_cache), then evaluate again")
    ap.add_argument("--wm-extra-lr", type=float, default=1e-3)
    ap.add_argument("--tok-extra-steps", type=int, default=0,
                    help="then N tokenizer updates on cached decoded frames of the -play dataset (before the world model)")
    ap.add_argument("--tok-extra-batch", type=int, default=32)
    ap.add_argument("--tok-final-lr-fraction", type=float, default=0.1, help="cosine decay of the tokenizer lr to this")
    ap.add_argument("--tok-reinit", action="store_true",
                    help="start the cached tokenizer updates from a fresh tokenizer built with --config's options")
    ap.add_argument("--tok-state", default=None,
                    help="a file for the cached tokenizer's result: loaded when present (its training is skipped), "
                         "written after training otherwise")
    ap.add_argument("--tok-only", default=None, metavar="CKPT",
                    help="only the cached tokenizer stage, from checkpoint CKPT (e.g. an early lerobot-train one: "
                         "it supplies the dataset statistics), saved to --tok-state; runs beside lerobot-train")
    ap.add_argument("--tok-wait", action="store_true",
                    help="wait for --tok-state to appear (a --tok-only run beside this one writes it)")
    ap.add_argument("--ac-reinit", action="store_true",
                    help="start the cached actor-critic updates from a fresh actor-critic built with --config's options")
    ap.add_argument("--ac-extra-steps", type=int, default=0,
                    help="last, N actor-critic updates on cached tokens (tokenizer and world model frozen)")
    args = ap.parse_args(argv)

    if args.tok_only and not (args.tok_state and args.tok_extra_steps):
        ap.error("--tok-only needs --tok-state and --tok-extra-steps")
    data, out = Path(args.data), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    train_root, heldout_root = data / "play_train", data / "play_heldout"
    record(train_root, args.episodes, seed=1, workers=args.workers)
    record(heldout_root, args.heldout_episodes, seed=12345, workers=args.workers)

    train_dir = out / "train"
    cfg = json.loads(Path(args.config).read_text())
    steps = args.steps or cfg["steps"]
    t0 = time.time()
    if args.tok_only:
        import torch

        import lerobot_policy_limt  # noqa: F401
        from lerobot_policy_limt import LIMTPolicy

        policy = LIMTPolicy.from_pretrained(args.tok_only)
        cached_tokenizer_stage(policy, cfg, args, train_root)
        return 0
    if not args.skip_train:
        cmd = [str(VENV_BIN / "lerobot-train"), f"--config_path={args.config}", "--dataset.repo_id=local/play_train",
               f"--dataset.root={train_root}", f"--output_dir={train_dir}", f"--steps={steps}", *args.extra]
        resume = (train_dir / "checkpoints" / "last" / "pretrained_model" / "train_config.json")
        if resume.is_file():
            cmd = [str(VENV_BIN / "lerobot-train"), f"--config_path={resume}", "--resume=true", f"--steps={steps}"]
        print("[offline_learning]", " ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, env={**os.environ, "HF_HUB_OFFLINE": "1"})
    train_wall = time.time() - t0

    import torch

    import lerobot_policy_limt  # noqa: F401
    from lerobot_policy_limt import LIMTPolicy
    from lerobot_policy_limt.diagnostics import full_report

    torch.manual_seed(0)
    policy = LIMTPolicy.from_pretrained(train_dir / "checkpoints" / "last" / "pretrained_model")
    report = full_report(policy, heldout_root, n=96, png_path=out / "imagined_trajectory.png")
    c = policy.config
    extra = {}
    if args.tok_extra_steps or args.wm_extra_steps or args.ac_extra_steps:
        # CPU-budget continuation of the same three losses from in-memory caches (token_cache.py)
        from lerobot_policy_limt.token_cache import TokenCache, train_actor_critic, train_world_model

        report_lerobot_train = report
        if args.tok_extra_steps:
            extra["tokenizer"] = cached_tokenizer_stage(policy, cfg, args, train_root)
        if args.wm_extra_steps or args.ac_extra_steps:
            t1 = time.time()
            cache = TokenCache.build(policy, train_root)
            t_cache = time.time() - t1
        if args.wm_extra_steps:
            t1 = time.time()
            log = train_world_model(policy, cache, args.wm_extra_steps, lr=args.wm_extra_lr)
            extra["world_model"] = {"steps": args.wm_extra_steps, "lr": args.wm_extra_lr, "batch_size": 32,
                                    "cache_frames": int(cache.tokens.shape[0]), "cache_build_s": round(t_cache, 1),
                                    "train_s": round(time.time() - t1, 1), "log": log}
        if args.ac_extra_steps:
            t1 = time.time()
            if args.ac_reinit:
                # a fresh actor-critic with the --config's actor-critic options (the checkpoint may predate them)
                for k, v in cfg["policy"].items():
                    if (k.startswith("ac_") or k in ("bc_weight", "return_normalization", "entropy_weight", "lam",
                                                     "gamma", "critic_update_interval", "proprio_repeats",
                                                     "scene_probe_weight")):
                        setattr(c, k, tuple(v) if isinstance(v, list) else v)
                torch.manual_seed(0)
                stats = None if cache.scene is None else {"mean": cache.scene.mean(0), "std": cache.scene.std(0)}
                policy.reset_actor_critic(scene_stats=stats)
            log = train_actor_critic(policy, cache, args.ac_extra_steps)
            extra["actor_critic"] = {"steps": args.ac_extra_steps, "batch_size": c.ac_batch_size, "reinit": args.ac_reinit,
                                     "train_s": round(time.time() - t1, 1), "log": log}
        policy.save_pretrained(out / "cached_extended")
        torch.manual_seed(0)
        report = full_report(policy, heldout_root, n=96, png_path=out / "imagined_trajectory.png")
        report["after_lerobot_train_only"] = report_lerobot_train
        report["cached_extra"] = extra
    report["budget"] = {
        "train_wall_s": round(train_wall, 1), "steps": steps, "batch_size": cfg["batch_size"],
        "stage_boundaries": list(c.stage_boundaries), "config": str(Path(args.config).relative_to(ROOT)),
        "machine_cpus": os.cpu_count(), "train_episodes": args.episodes, "heldout_episodes": args.heldout_episodes,
        "overrides": args.extra,
        "cached_extra_train_s": {k: v["train_s"] for k, v in extra.items()},
    }
    tok, wm = report["tokenizer"], report["world_model"]
    report["checks"] = {
        "tokenizer_l1_at_most_third_of_mean_image": tok["l1_ratio_to_mean_image"] <= 1 / 3,
        "tokenizer_foreground_beats_mean_image": tok["foreground_image_l1"] < tok["foreground_mean_image_l1"],
        "codebook_not_collapsed": tok["image_codes_used"] >= 0.25 * tok["vocab_size"],
        "world_model_changed_tokens_beat_copy": wm["changed_token_acc"] > wm["changed_token_copy_acc"],
        "reward_mse_under_half_variance": wm["reward_mse_over_variance"] < 0.5,
        "effector_tracked_open_loop": wm.get("open_loop_error_ratio", 9.0) < 0.5,
        "expert_ranked_above_random": wm.get("expert_ranked_above_random", 0.0) > 0.5,
        "actions_depend_on_instruction": report["select_action"]["min_pairwise_max_abs_diff"] > 1e-3,
    }
    path = out / "offline_learning.json"
    path.write_text(json.dumps(report, indent=2))
    print(json.dumps({k: report[k] for k in ("tokenizer", "world_model", "checks", "budget")}, indent=2))
    print(f"[offline_learning] wrote {path} and {out / 'imagined_trajectory.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
