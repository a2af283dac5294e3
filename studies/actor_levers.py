"""What each actor-side departure buys, measured in the play table (issue 5's ablation).

From one pretrained checkpoint (tokenizer and world model frozen; default: the one
studies/offline_learning.py leaves), a fresh actor-critic is trained on the training play data through the
policy's own loss (``forward`` in the actor-critic stage with ``cache_dataset``: imagination from start states
of the batch, directive relabeling, behaviour cloning; ``limt_lerobot.online.update_step.update_step``) with each
variant's options, then evaluated
with the held-out validation instructions (and, for reference, the training ones) on the six target tasks:

    base        the checkpoint's actor-critic options (cpu config: BC term, percentile returns, standardised
                instructions)
    scene       + ``ac_scene_input`` (the actor-critic reads a scene estimate decoded from the tokens)
    nobc        base without the behaviour-cloning term (the paper's objective)
    prototype   scene + ``ac_instruction_prototype`` (one instruction vector per task for the actor-critic,
                held-out instructions mapped to it by the snap classifier)

Each trained variant is also evaluated with ``instruction_snap`` (held-out instructions mapped to a training
paraphrase; no retraining), and with ``--plan N`` acting by CEM planning with N samples.

    .venv/bin/python studies/actor_levers.py --variants base scene [--steps 600] [--episodes 10]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]

VARIANTS = {
    "base": {},
    "scene": {"ac_scene_input": True},
    "nobc": {"actor_critic.bc_weight": 0.0},
    # scene + the actor-critic reads one prototype vector per task; held-out instructions reach it through
    # the classifier of the instruction snap
    "prototype": {"ac_scene_input": True, "language.prototype": True, "language.snap_by": "classifier"},
}


def evaluate(policy, episodes: int, split: str, seed: int = 10_000) -> dict:
    from lerobot.envs.configs import EnvConfig

    from limt_lerobot.evaluation.rollouts import PolicyActor, TaskEnvs
    from limt_lerobot.evaluation.rollouts import evaluate as run_eval
    from limt_lerobot.tasks.registry import TARGET_TASKS

    env_cfg = EnvConfig.get_choice_class("limt_playtable")()
    actor = PolicyActor(policy, env_cfg)
    with TaskEnvs(env_cfg, TARGET_TASKS, min(episodes, 5), split=split, max_steps=50) as envs:
        r = run_eval(actor, envs, episodes, 50, seed=seed, progress=False)
    return {
        "multi_task": round(r.multi_task, 4),
        "per_task": {k: round(v, 3) for k, v in r.per_task.items()},
        "episodes_per_task": episodes,
        "split": split,
        "seconds": round(r.seconds, 1),
    }


def set_option(config, key: str, value) -> None:
    """``key``: a top-level field or a dotted one of a part (``language.snap``)."""
    *parts, name = key.split(".")
    target = config
    for p in parts:
        target = getattr(target, p)
    setattr(target, name, value)


def train_actor_critic(policy, meta, steps: int, batch_size: int, seed: int = 0) -> list[dict]:
    """``steps`` actor-critic updates on random windows of ``meta``'s dataset, through ``policy.forward``."""
    from lerobot.policies.factory import make_pre_post_processors

    from limt_lerobot.online.update_step import update_step

    c = policy.config
    c.cache_dataset = True
    pre, _ = make_pre_post_processors(c, dataset_stats=meta.stats, dataset_meta=meta)  # windows from memory
    policy.train_step.fill_(c.stage_boundaries[2])  # the actor-critic stage
    opt = torch.optim.Adam(
        policy.model.actor_critic_parameters(), lr=c.actor_critic.learning_rate, betas=tuple(c.adam_betas)
    )
    gen = torch.Generator().manual_seed(seed)
    log, t0 = [], time.time()
    for step in range(1, steps + 1):
        row = update_step(
            policy,
            opt,
            pre({"index": torch.randint(meta.total_frames, (batch_size,), generator=gen)}),
            c.max_grad_norm,
        )
        if step % 50 == 0 or step == steps:
            log.append({"step": step, "elapsed_s": round(time.time() - t0, 1), **row})
            print(f"[actor_levers] step {step}/{steps} loss {row['loss']:.4f}", flush=True)
    policy.eval()
    return log


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--policy-path", default=str(ROOT / "outputs" / "bench" / "ol_cached" / "cached_extended")
    )
    ap.add_argument("--train-data", default=str(ROOT / "outputs" / "bench" / "data" / "play_train"))
    ap.add_argument("--variants", nargs="+", default=["base", "scene"], choices=sorted(VARIANTS))
    ap.add_argument("--steps", type=int, default=600, help="actor-critic updates per variant")
    ap.add_argument(
        "--batch-size",
        type=int,
        default=32,
        help="windows per update (start states: actor_critic.batch_size)",
    )
    ap.add_argument("--episodes", type=int, default=10, help="evaluation rollouts per task and split")
    ap.add_argument(
        "--plan", type=int, default=0, help="also evaluate acting by CEM planning with this many samples"
    )
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "outputs" / "bench" / "actor_levers"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    import lerobot_policy_limt  # noqa: F401
    from lerobot_policy_limt import LIMTPolicy
    from limt_lerobot.factory import ensure_plugins

    ensure_plugins()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    policy = LIMTPolicy.from_pretrained(args.policy_path)
    root = Path(args.train_data)
    meta = LeRobotDatasetMetadata(f"local/{root.name}", root=root)
    scene = meta.stats.get("observation.scene_state")
    scene_stats = (
        None
        if scene is None
        else {"mean": torch.as_tensor(scene["mean"]), "std": torch.as_tensor(scene["std"])}
    )
    results = {}
    for name in args.variants:
        path = out / f"{name}.json"
        if path.is_file():  # resumable: a finished variant is kept
            results[name] = json.loads(path.read_text())
            continue
        policy = LIMTPolicy.from_pretrained(args.policy_path)
        for k, v in VARIANTS[name].items():
            set_option(policy.config, k, v)
        policy.config.sync_parts()
        torch.manual_seed(0)
        policy.model.reset_actor_critic(scene_stats=scene_stats)
        t1 = time.time()
        log = train_actor_critic(policy, meta, args.steps, args.batch_size)
        train_s = time.time() - t1
        policy.eval()
        res = {
            "variant": name,
            "options": VARIANTS[name],
            "steps": args.steps,
            "train_s": round(train_s, 1),
            "last_log": log[-1] if log else None,
            "val": evaluate(policy, args.episodes, "val"),
            "train": evaluate(policy, args.episodes, "train"),
        }
        # the instruction front-end (``instruction_snap``) needs no retraining: training paraphrases map to themselves
        snap = policy.config.language.snap
        policy.config.language.snap = True
        res["val_snap"] = evaluate(policy, args.episodes, "val")
        policy.config.language.snap = snap
        if args.plan:
            policy.config.planning.samples = args.plan
            policy.reset()
            res["val_planning"] = {"plan_samples": args.plan, **evaluate(policy, args.episodes, "val")}
            policy.config.planning.samples = 0
        policy.save_pretrained(out / f"{name}_model")
        path.write_text(json.dumps(res, indent=2))
        results[name] = res
        print(
            f"[actor_levers] {name}: val {res['val']['multi_task']:.3f} train {res['train']['multi_task']:.3f} "
            f"({train_s:.0f} s training)",
            flush=True,
        )
    summary = {
        "policy_path": args.policy_path,
        "machine_cpus": os.cpu_count(),
        "threads": args.threads,
        "results": results,
    }
    (out / "actor_levers.json").write_text(json.dumps(summary, indent=2))
    print(
        json.dumps(
            {
                k: {s: v[s]["multi_task"] for s in ("val", "train", "val_snap", "val_planning") if s in v}
                for k, v in results.items()
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
