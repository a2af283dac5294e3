"""Seconds per update and peak memory per process of LIMT at the paper's width, against configs/cpu.json's, by stage.

What a user sizing a multi-GPU run of configs/paper.json needs per process: one update of each offline stage
(``tokenizer``, ``world_model``, ``actor_critic``) through ``LIMTModel.compute_loss``, backward and Adam, on a
synthetic batch of the paper's shapes (lerobot-train batch 128 windows of H + 1 = 9 frames at 64x64; the parts
subsample it as the config says), measured on this CPU. Each (width, stage) runs in its own process so that its
peak resident memory (``ru_maxrss``) is that stage's alone; it bounds the activations and optimizer state a GPU
process holds (fp32, no mixed precision).

    .venv/bin/python bench/paper_width.py [--updates 2] [--batch 128] [--widths paper,cpu]

Writes outputs/bench/paper_width.json.
"""

from __future__ import annotations

import json
import sys

from timing import ROOT, arguments, peak_rss_gb, run_command, timed, write_figures

STAGES = ("tokenizer", "world_model", "actor_critic")


def config(width: str):
    """LIMT's config at ``width``: the defaults (the paper's tables) or configs/cpu.json's policy fields."""
    import draccus
    from lerobot.configs.types import FeatureType, PolicyFeature

    import lerobot_policy_limt  # noqa: F401
    from lerobot_policy_limt import LIMTConfig

    fields = {}
    if width == "cpu":
        fields = json.loads((ROOT / "configs" / "cpu.json").read_text())["policy"]
    fields = {k: v for k, v in fields.items() if k not in ("type", "push_to_hub")}
    cfg = draccus.decode(LIMTConfig, fields)
    cfg.device, cfg.push_to_hub, cfg.cache_dataset = "cpu", False, False
    cfg.input_features = {
        "observation.images.static": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
        "observation.scene_state": PolicyFeature(FeatureType.STATE, (24,)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (7,))}
    return cfg


def measure(width: str, stage: str, updates: int, batch: int) -> dict:
    """One process: ``updates`` timed updates (after one warm-up) of ``stage`` at ``width``."""
    import torch

    from lerobot_policy_limt import LIMTPolicy
    from limt_lerobot.models.limt import LIMTBatch
    from limt_lerobot.tasks.registry import TARGET_TASKS, get_task, task_index

    torch.manual_seed(0)
    cfg = config(width)
    policy = LIMTPolicy(cfg)
    model = policy.model.train()
    params = sum(p.numel() for p in model.parameters())
    opt = torch.optim.Adam(policy.get_optim_params(), lr=1e-4)
    t = cfg.horizon + 1
    g = torch.Generator().manual_seed(0)
    tasks = [TARGET_TASKS[i % len(TARGET_TASKS)] for i in range(batch)]

    def make_batch() -> LIMTBatch:
        return LIMTBatch(
            state=torch.rand(batch, t, 7, generator=g),
            actions=torch.rand(batch, t, 7, generator=g) * 2 - 1,
            valid=torch.ones(batch, t, dtype=torch.bool),
            action_valid=torch.ones(batch, t, dtype=torch.bool),
            texts=[get_task(n).train_instructions[0] for n in tasks],
            task_ids=torch.tensor([task_index(n) for n in tasks]),
            images=torch.rand(batch, t, 3, 64, 64, generator=g),
            rewards=torch.rand(batch, t, generator=g),
            scene=torch.rand(batch, t, 24, generator=g),
        )

    batches = iter([make_batch() for _ in range(updates + 1)])  # made outside the timed calls

    def update() -> None:
        loss, _ = model.compute_loss(next(batches), stage, update=0)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    row = timed(update, updates, warmup=1)  # warm-up: lazy MiniLM / VGG16 loads, allocator
    return {
        "width": width,
        "stage": stage,
        "parameters": params,
        "batch_windows": batch,
        "frames_per_window": t,
        "update_s": row["times"],
        "median_update_s": row["median"],
        "peak_rss_gb": peak_rss_gb(),
        "torch_threads": torch.get_num_threads(),
    }


def main() -> None:
    ap = arguments(__doc__, "paper_width")
    ap.add_argument("--updates", type=int, default=2)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--widths", default="paper,cpu")
    ap.add_argument("--one", nargs=2, metavar=("WIDTH", "STAGE"), help="measure one (width, stage) here")
    args = ap.parse_args()
    if args.one:
        print(json.dumps(measure(args.one[0], args.one[1], args.updates, args.batch)))
        return
    rows = []
    for width in args.widths.split(","):
        for stage in STAGES:
            cmd = [sys.executable, __file__, "--one", width, stage, "--updates", str(args.updates)]
            row = run_command([*cmd, "--batch", str(args.batch)]).last_json()
            rows.append(row)
            print(
                f"{width:>5} {stage:<12} {row['parameters'] / 1e6:7.1f} M params  "
                f"{row['median_update_s']:7.2f} s/update  peak {row['peak_rss_gb']:5.2f} GB",
                flush=True,
            )
    ratio = {
        s: next(r["median_update_s"] for r in rows if r["width"] == "paper" and r["stage"] == s)
        / next(r["median_update_s"] for r in rows if r["width"] == "cpu" and r["stage"] == s)
        for s in STAGES
        if {r["width"] for r in rows} >= {"paper", "cpu"}
    }
    write_figures(
        "paper_width", {"rows": rows, "paper_over_cpu_time": ratio, "batch_windows": args.batch}, args.out
    )


if __name__ == "__main__":
    main()
