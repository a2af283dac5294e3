"""Choose the demo's online recipe on development data, never on the demo's held-out evaluation.

From a finished demo's offline checkpoint, runs ``limt train-online`` once per candidate recipe and scores the
final policy with the *training* instructions from other start states (seed 777, 10 rollouts per task): the
demo's report uses the held-out validation instructions at seed 10000 + seed, which this never reads.

    .venv/bin/python studies/demo_online_recipe.py --demo outputs/demo [--out outputs/studies/demo_online_recipe]

Writes one JSON per candidate and summary.json (dev success of the offline policy and of each candidate, wall time).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
COSINE = ["--scheduler.type=cosine_annealing_with_warmup", "--scheduler.num_warmup_steps=0"]
CANDIDATES = {
    "lr1e-4_nmax150": [
        "--epochs=2",
        "--n_rollout=36",
        "--steps_per_epoch=90",
        "--n_max=150",
        "--policy.actor_critic.learning_rate=1e-4",
        *COSINE,
    ],
    "lr3e-4_nmax72": [
        "--epochs=2",
        "--n_rollout=36",
        "--steps_per_epoch=90",
        "--n_max=72",
        "--policy.actor_critic.learning_rate=3e-4",
        *COSINE,
    ],
    "3epochs_lr3e-4_nmax108": [
        "--epochs=3",
        "--n_rollout=36",
        "--steps_per_epoch=90",
        "--n_max=108",
        "--policy.actor_critic.learning_rate=3e-4",
        *COSINE,
    ],
}
DEV_SEED, DEV_EPISODES = 777, 10


def dev_success(path: Path) -> dict:
    from lerobot.envs.configs import EnvConfig

    from limt_lerobot.evaluation.rollouts import PolicyActor, TaskEnvs, evaluate
    from limt_lerobot.factory import ensure_plugins, load_policy
    from limt_lerobot.tasks.registry import TARGET_TASKS

    ensure_plugins()
    env_cfg = EnvConfig.get_choice_class("limt_playtable")()
    with TaskEnvs(env_cfg, TARGET_TASKS, 4, split="train", max_steps=50) as envs:
        return evaluate(
            PolicyActor(load_policy(path), env_cfg), envs, DEV_EPISODES, 50, DEV_SEED, progress=False
        ).as_dict()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--demo", type=Path, required=True, help="a finished `limt demo --out` folder")
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench" / "demo_online_recipe")
    args = ap.parse_args(argv)
    from limt_lerobot.tasks.registry import TARGET_TASKS

    pre = args.demo / "pretrain" / "checkpoints" / "last" / "pretrained_model"
    args.out.mkdir(parents=True, exist_ok=True)
    summary = {
        "protocol": f"training instructions, start states of seed {DEV_SEED}, {DEV_EPISODES} rollouts per task",
        "offline": dev_success(pre)["multi_task"],
        "candidates": {},
    }
    print(f"offline policy: dev success {summary['offline']:.3f}", flush=True)
    for name, flags in CANDIDATES.items():
        run = args.out / name
        t0 = time.perf_counter()
        if not (run / "checkpoints" / "last" / "pretrained_model").is_dir():
            subprocess.run(
                [
                    str(Path(sys.executable).parent / "limt"),
                    "train-online",
                    f"--policy.path={pre}",
                    "--env.type=limt_playtable",
                    f"--dataset.root={args.demo / 'data' / 'play_filtered'}",
                    f"--output_dir={run}",
                    "--episode_steps=50",
                    "--batch_size=32",
                    "--eval_episodes=0",
                    "--envs_per_task=2",
                    f"--tasks=[{','.join(TARGET_TASKS)}]",
                    "--seed=0",
                    "--random_baseline=false",
                    "--progress=false",
                    '--policy.online_frozen=["tokenizer","world_model"]',
                    *flags,
                ],
                check=True,
            )
        wall = time.perf_counter() - t0
        r = dev_success(run / "checkpoints" / "last" / "pretrained_model")
        summary["candidates"][name] = {
            "flags": flags,
            "train_online_wall_s": round(wall, 1),
            "dev_multi_task": r["multi_task"],
            "dev_per_task": r["per_task"],
        }
        print(f"{name}: dev success {r['multi_task']:.3f} ({wall:.0f}s)", flush=True)
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
