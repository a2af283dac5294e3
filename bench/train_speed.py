"""World-model training throughput and imagination speed (issue 4, performance).

* World-model training steps at the cpu and the paper width: windows/s, tokens/s, and the FLOP rate
  (counted with torch's FlopCounterMode over forward + backward) as a fraction of this CPU's fp32
  matrix-multiply peak, measured in the same run (best of repeated square matmuls).
* Imagination of H = 8 steps with the preallocated KV cache against recomputing the context for every
  token, greedy, same outputs (checked), both timed.

    .venv/bin/python bench/train_speed.py [--paper-batch 8] [--cpu-batch 16] [--steps 3]

The cpu width is what lerobot-train builds from configs/cpu.json's policy (its tokenizer's vocabulary and
tokens per frame, its world model's embed_dim / num_layers / num_heads, the horizon); both widths leave the
world model's other options at their defaults, so only the width differs.

Writes outputs/bench/train_speed.json.
"""

from __future__ import annotations

import json
import os

import torch
from timing import ROOT, arguments, peak_rss_gb, timed, write_figures
from torch.utils.flop_counter import FlopCounterMode

from limt_lerobot.models.imagination import imagine, imagine_without_cache, open_loop_policy
from limt_lerobot.models.world_model import WorldModel, WorldModelConfig, make_optimizer


def matmul_peak(n: int = 2048, reps: int = 8) -> float:
    a, b = torch.randn(n, n), torch.randn(n, n)
    return 2 * n**3 / timed(lambda: torch.mm(a, b), reps, warmup=1)["best"]


def cpu_width(common: dict) -> WorldModelConfig:
    """configs/cpu.json's world-model width, read from the LIMT config lerobot-train decodes from it."""
    import draccus

    from lerobot_policy_limt import LIMTConfig

    fields = json.loads((ROOT / "configs" / "cpu.json").read_text())["policy"]
    fields = {k: v for k, v in fields.items() if k not in ("type", "push_to_hub")}
    wm = draccus.decode(LIMTConfig, fields).world_model_config  # the options with the shapes the parts set
    width = ("vocab_size", "image_tokens", "horizon", "embed_dim", "num_layers", "num_heads")
    return WorldModelConfig(**{**common, **{k: getattr(wm, k) for k in width}})


def wm_batch(cfg: WorldModelConfig, b: int, g: torch.Generator):
    t = cfg.horizon + 1
    return dict(
        tokens=torch.randint(0, cfg.vocab_size, (b, t, cfg.tokens_per_frame), generator=g),
        actions=torch.rand(b, t, cfg.action_dim, generator=g) * 2 - 1,
        lang=torch.randn(b, cfg.lang_dim, generator=g),
        rewards=torch.randn(b, t, generator=g),
        ends=torch.zeros(b, t, dtype=torch.bool),
    )


def train_throughput(cfg: WorldModelConfig, batch: int, steps: int, peak: float) -> dict:
    torch.manual_seed(0)
    wm = WorldModel(cfg)
    opt = make_optimizer(wm)
    g = torch.Generator().manual_seed(0)
    data = wm_batch(cfg, batch, g)

    def step():
        loss, _ = wm.compute_loss(**data)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(wm.parameters(), cfg.max_grad_norm)
        opt.step()

    with FlopCounterMode(display=False) as fc:
        step()
    flops = fc.get_total_flops()
    row = timed(step, steps, warmup=1)
    best, med = row["best"], row["median"]
    tokens = batch * (cfg.horizon + 1) * cfg.block_size
    return {
        "embed_dim": cfg.embed_dim,
        "layers": cfg.num_layers,
        "heads": cfg.num_heads,
        "batch_windows": batch,
        "tokens_per_batch": tokens,
        "params": sum(p.numel() for p in wm.parameters()),
        "step_s_median": round(med, 4),
        "step_s_best": round(best, 4),
        "windows_per_s": round(batch / med, 2),
        "tokens_per_s": round(tokens / med, 1),
        "flops_per_step": flops,
        "gflop_per_s": round(flops / med / 1e9, 2),
        "fraction_of_matmul_peak": round(flops / med / peak, 3),
    }


def imagination_speed(cfg: WorldModelConfig, batch: int, reps: int) -> dict:
    torch.manual_seed(0)
    wm = WorldModel(cfg).eval()
    g = torch.Generator().manual_seed(1)
    h = cfg.horizon
    start = torch.randint(0, cfg.vocab_size, (batch, cfg.tokens_per_frame), generator=g)
    lang = torch.randn(batch, cfg.lang_dim, generator=g)
    acts = torch.rand(batch, h, cfg.action_dim, generator=g) * 2 - 1
    pol = open_loop_policy(acts)

    @torch.no_grad()
    def run(fn):
        return fn(wm, pol, start, lang, h, greedy=True)

    a, b = run(imagine), run(imagine_without_cache)  # the outputs compared; also the warm-up
    t_cache = timed(lambda: run(imagine), reps, warmup=0)["best"]
    t_full = timed(lambda: run(imagine_without_cache), reps, warmup=0)["best"]
    same = bool(torch.equal(a.tokens, b.tokens)) and bool(torch.allclose(a.rewards, b.rewards, atol=1e-4))
    return {
        "embed_dim": cfg.embed_dim,
        "layers": cfg.num_layers,
        "batch": batch,
        "horizon": h,
        "kv_cache_s": round(t_cache, 4),
        "recompute_s": round(t_full, 4),
        "speedup": round(t_full / t_cache, 2),
        "same_outputs": same,
        "ms_per_imagined_trajectory_cached": round(1000 * t_cache / batch, 3),
    }


def main(argv=None) -> int:
    ap = arguments(__doc__, "train_speed")
    ap.add_argument("--paper-batch", type=int, default=8, help="windows per step at paper width (paper: 128)")
    ap.add_argument("--cpu-batch", type=int, default=16)
    ap.add_argument("--steps", type=int, default=3)
    args = ap.parse_args(argv)
    common = dict(vocab_size=512, image_tokens=16, proprio_tokens=1, horizon=8)
    paper, cpu = WorldModelConfig(**common), cpu_width(common)
    peak = matmul_peak()
    result = {
        "torch_threads": torch.get_num_threads(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "matmul_peak_gflop_s": round(peak / 1e9, 1),
        "train_cpu_width": train_throughput(cpu, args.cpu_batch, args.steps, peak),
        "train_paper_width": train_throughput(paper, args.paper_batch, args.steps, peak),
        "imagination_cpu_width": imagination_speed(cpu, 64, 3),
        "imagination_paper_width": imagination_speed(paper, 4, 1),
    }
    result["peak_rss_gb"] = round(peak_rss_gb(), 2)
    print(json.dumps(result, indent=2))
    write_figures("train_speed", result, args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
