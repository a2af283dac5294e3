"""Does the world model rank the recorded actions above random ones where the simulator does?

``expert_ranked_above_random`` (``limt_lerobot.evaluation.diagnostics``) compares two imagined returns; it assumes the
recorded actions truly beat uniform random ones. This bench steps both action sequences in the play table from
each window's recorded start state (``reset(options={"robot_obs", "scene_obs"})``) and scores them with the
registry's reward, so every window gets a true ranking beside the imagined one. It reads the target-task windows
of the development episodes (record-play seed 777), the group the offline floor reads, with the same random
actions as the report (same seed, same windows).

    .venv/bin/python studies/ranking_truth.py --checkpoint control=outputs/bench/wm_study/control/train/checkpoints/002000 \\
        --checkpoint segments=outputs/bench/wm_study/segments/train/checkpoints/002000 --windows 512

Writes ``OUT/ranking_truth.json``: per checkpoint, all target-task windows and by task: the imagined and true
returns of both action sequences, the imagined and the true ranking, how often they agree, and the replay's
fidelity (the recorded actions' return stepped in the simulator against the return stored in the data).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def true_return(env, task: str, robot_obs, scene_obs, actions, gamma: float) -> float:
    """Discounted registry reward of ``actions`` stepped from a recorded state (the reward of the data: r_t from
    state t+1 against state t)."""
    from limt_lerobot.tasks.rewards import reward_np, task_ids

    obs, _ = env.reset(options={"task": task, "robot_obs": robot_obs, "scene_obs": scene_obs})
    tid = task_ids([task])[0]
    prev_scene, ret = obs["scene_obs"], 0.0
    for t, a in enumerate(actions):
        obs, *_ = env.step(np.asarray(a, np.float32))
        ret += gamma**t * float(reward_np(tid, obs["agent_pos"], obs["scene_obs"], prev_scene))
        prev_scene = obs["scene_obs"]
    return ret


def summarize(rows: list[dict]) -> dict:
    def mean(key):
        return float(np.mean([r[key] for r in rows]))

    return {
        "windows": len(rows),
        "imagined_return_expert": mean("imagined_expert"),
        "imagined_return_random": mean("imagined_random"),
        "true_return_expert_data": mean("true_expert_data"),
        "true_return_expert_replayed": mean("true_expert_sim"),
        "true_return_random": mean("true_random_sim"),
        "imagined_expert_above_random": float(
            np.mean([r["imagined_expert"] > r["imagined_random"] for r in rows])
        ),
        "true_expert_above_random": float(
            np.mean([r["true_expert_sim"] > r["true_random_sim"] for r in rows])
        ),
        "ranking_agrees_with_simulator": float(
            np.mean(
                [
                    (r["imagined_expert"] > r["imagined_random"])
                    == (r["true_expert_sim"] > r["true_random_sim"])
                    for r in rows
                ]
            )
        ),
        "random_return_abs_error": float(
            np.mean([abs(r["imagined_random"] - r["true_random_sim"]) for r in rows])
        ),
        "expert_return_abs_error": float(
            np.mean([abs(r["imagined_expert"] - r["true_expert_sim"]) for r in rows])
        ),
    }


def score(checkpoint: Path, dev: Path, n: int, seed: int) -> dict:
    import torch
    from tqdm import tqdm

    import lerobot_policy_limt  # noqa: F401
    from lerobot_policy_limt import LIMTPolicy
    from limt_lerobot.data.keys import IMAGE_KEY, STATE_KEY
    from limt_lerobot.envs.playtable import PlayTableEnv
    from limt_lerobot.evaluation.diagnostics import discounted_return, expert_vs_random, held_out_batch
    from limt_lerobot.tasks.registry import ALL_TASKS

    torch.manual_seed(seed)
    policy = LIMTPolicy.from_pretrained(checkpoint / "pretrained_model")
    policy.eval()
    model, cfg = policy.model, policy.config
    batch = held_out_batch(dev, cfg.horizon, n=n, seed=seed)
    with torch.no_grad():
        mb = policy.model_batch(batch)
        rewards, _, step_valid, task_ids, texts = model.world_model_targets(mb, "world_model")
        step_valid = torch.cumprod(step_valid.long(), 1).bool()
        target = torch.isin(mb.task_ids, model.target_ids)
        sub = {k: v[target] for k, v in batch.items() if isinstance(v, torch.Tensor)}
        proprio_n = model.normalize_proprio(sub[STATE_KEY])
        tokens = model.tokenize(sub[IMAGE_KEY], proprio_n)
        lang = model.embed_instructions([t for t, m in zip(texts, target.tolist()) if m], task_ids[target])
        ranked = expert_vs_random(policy, sub, tokens, proprio_n, lang, step_valid[target], seed)
    sel, h, gamma = ranked["windows"], cfg.horizon, cfg.actor_critic.gamma
    true_data = discounted_return(rewards[target][sel, :h], gamma)
    env = PlayTableEnv(terminate_on_success=False)
    rows = []
    try:
        for k, j in enumerate(tqdm(sel.tolist(), desc=f"replay {checkpoint.name}")):
            task = ALL_TASKS[int(task_ids[target][j])]
            start = (sub["observation.robot_obs"][j, 0].numpy(), sub["observation.scene_state"][j, 0].numpy())
            rows.append(
                {
                    "task": task,
                    "imagined_expert": float(ranked["return_expert"][k]),
                    "imagined_random": float(ranked["return_random"][k]),
                    "true_expert_data": float(true_data[k]),
                    "true_expert_sim": true_return(env, task, *start, sub["action"][j, :h].numpy(), gamma),
                    "true_random_sim": true_return(
                        env, task, *start, ranked["random_actions"][k].numpy(), gamma
                    ),
                }
            )
    finally:
        env.close()
    tasks = sorted({r["task"] for r in rows})
    return {
        "train_step": int(policy.train_step),
        "all": summarize(rows),
        "by_task": {t: summarize([r for r in rows if r["task"] == t]) for t in tasks},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", action="append", required=True, help="NAME=checkpoint directory")
    ap.add_argument("--dev", default=str(ROOT / "outputs" / "bench" / "data" / "play_dev"))
    ap.add_argument("--windows", type=int, default=512)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "outputs" / "bench" / "ranking_truth"))
    args = ap.parse_args(argv)

    dev, out = Path(args.dev), Path(args.out)
    if not (dev / "meta" / "info.json").is_file():
        raise SystemExit(
            f"{dev}: no dataset; record it with limt-dataset record-play --seed=777 --episodes=48"
        )
    results = {"dev": str(dev), "windows_drawn": args.windows, "checkpoints": {}}
    for spec in args.checkpoint:
        name, _, path = spec.partition("=")
        t0 = time.time()
        results["checkpoints"][name] = {"checkpoint": path, **score(Path(path), dev, args.windows, args.seed)}
        results["checkpoints"][name]["wall_s"] = round(time.time() - t0, 1)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "ranking_truth.json"
    path.write_text(json.dumps(results, indent=2))
    print(
        json.dumps(
            {n: c["all"] | {"by_task": c["by_task"]} for n, c in results["checkpoints"].items()}, indent=2
        )
    )
    print(f"[ranking_truth] wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
