"""How much a trained actor's success depends on the wording of the instruction (the diagnostic behind
``ac_instruction_prototype``).

For each target task, every training paraphrase and the held-out validation instruction are given in turn
to the same checkpoint, from the same start states (the evaluation's fixed seeds), and the success rate of
each wording is recorded. A language-conditioned actor that has learned the *task* scores about the same
on every paraphrase of it; one that keys on wording varies widely.

    .venv/bin/python studies/paraphrase_sensitivity.py --policy-path CKPT [--episodes 8] \\
        [--set instruction_snap=true --set instruction_snap_by=classifier] [--out outputs/bench/paraphrases.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


class FixedInstruction:
    """An actor that replaces the env's instruction by ``text``."""

    def __init__(self, actor, text: str):
        self.actor, self.text = actor, text

    def reset(self) -> None:
        self.actor.reset()

    def act(self, raw_obs, instructions):
        return self.actor.act(raw_obs, [self.text] * len(instructions))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--policy-path", required=True)
    ap.add_argument("--episodes", type=int, default=8, help="rollouts per wording")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="policy config override, e.g. --set instruction_snap=true",
    )
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=str(ROOT / "outputs" / "bench" / "paraphrases.json"))
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from lerobot.envs.configs import EnvConfig

    from limt_lerobot.evaluation.rollouts import PolicyActor, TaskEnvs, evaluate
    from limt_lerobot.factory import ensure_plugins, load_policy
    from limt_lerobot.tasks.registry import TARGET_TASKS, get_task

    ensure_plugins()
    policy = load_policy(args.policy_path, [f"--{kv}" for kv in args.set])
    env_cfg = EnvConfig.get_choice_class("limt_playtable")()
    actor = PolicyActor(policy, env_cfg)
    t0 = time.time()
    per_task = {}
    for name in TARGET_TASKS:
        task = get_task(name)
        with TaskEnvs(env_cfg, [name], min(args.episodes, 4), split="val", max_steps=50) as envs:
            train = {
                text: evaluate(
                    FixedInstruction(actor, text), envs, args.episodes, 50, progress=False
                ).per_task[name]
                for text in task.train_instructions
            }
            held = evaluate(
                FixedInstruction(actor, task.val_instruction), envs, args.episodes, 50, progress=False
            ).per_task[name]
        rates = list(train.values())
        per_task[name] = {
            "train_paraphrases": train,
            "validation": {task.val_instruction: held},
            "train_mean": round(statistics.mean(rates), 3),
            "train_min": min(rates),
            "train_max": max(rates),
            "train_std": round(statistics.pstdev(rates), 3),
        }
        print(
            f"[paraphrases] {name}: training paraphrases mean {per_task[name]['train_mean']:.2f} "
            f"(min {min(rates):.2f}, max {max(rates):.2f}), held-out {held:.2f}",
            flush=True,
        )
    doc = {
        "policy_path": args.policy_path,
        "overrides": args.set,
        "episodes_per_wording": args.episodes,
        "seconds": round(time.time() - t0, 1),
        "machine_cpus": os.cpu_count(),
        "threads": args.threads,
        "per_task": per_task,
        "mean_within_task_std": round(statistics.mean(v["train_std"] for v in per_task.values()), 3),
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(doc, indent=2))
    print(
        f"[paraphrases] mean within-task std of success over paraphrases {doc['mean_within_task_std']:.3f}; "
        f"wrote {out}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
