"""Does the task registry judge success in CALVIN D the way calvin_env's own oracle does?

Rollouts in scene D: for each CALVIN-backend task, the scripted expert (noise 0.1, so it sometimes fails)
followed by random actions; at every transition, each of the backend's tasks is judged twice from the
episode's start state to now: by the registry's rule on ``scene_obs`` and by calvin_env's
``Tasks.get_task_info_for_set`` (``conf/tasks/new_playtable_tasks.yaml``) on calvin_env's info dicts.
Reports per task the transitions compared, how many either judge calls a success, and the agreement.

    .venv/bin/python studies/calvin_oracle.py --episodes-per-task 3     # -> outputs/studies/calvin_oracle.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def compare(episodes_per_task: int, seed: int, expert_steps: int = 150, random_steps: int = 30) -> dict:
    from dataset_tools.scripted_play import play_backend
    from limt_lerobot.envs.calvin import CALVIN_TASKS, calvin_oracle
    from limt_lerobot.tasks.registry import get_task

    backend = play_backend("calvin")
    env = backend.make_env(64)
    oracle = calvin_oracle()
    names = set(CALVIN_TASKS)
    rows = {
        t: {"transitions": 0, "agree": 0, "registry_success": 0, "oracle_success": 0} for t in CALVIN_TASKS
    }
    rng = np.random.default_rng(seed)
    disagreements = []
    t0 = time.perf_counter()
    try:
        for task in CALVIN_TASKS:
            for _k in range(episodes_per_task):
                obs, _ = env.reset(seed=int(rng.integers(2**31)), options={"task": task})
                ctrl = backend.make_controller(0.1, int(rng.integers(2**31)))
                ctrl.reset(task)
                start_scene, start_info = obs["scene_obs"].copy(), env.start_sim_info
                for t in range(expert_steps + random_steps):
                    if t < expert_steps and not ctrl.done:
                        action = ctrl.act(obs)
                    else:
                        action = rng.uniform(-1, 1, 7)
                    obs, *_ = env.step(action)
                    said = oracle.get_task_info_for_set(start_info, env.sim_info, names)
                    for name in CALVIN_TASKS:
                        ours = get_task(name).success(start_scene, obs["scene_obs"])
                        theirs = name in said
                        r = rows[name]
                        r["transitions"] += 1
                        r["agree"] += int(ours == theirs)
                        r["registry_success"] += int(ours)
                        r["oracle_success"] += int(theirs)
                        if ours != theirs and len(disagreements) < 20:
                            disagreements.append(
                                {
                                    "task": name,
                                    "episode_task": task,
                                    "step": t,
                                    "registry": ours,
                                    "oracle": theirs,
                                    "start": start_scene[:6].round(4).tolist(),
                                    "now": obs["scene_obs"][:6].round(4).tolist(),
                                }
                            )
            print(f"{task:20s} done ({time.perf_counter() - t0:.0f}s)", flush=True)
    finally:
        env.close()
    for r in rows.values():
        r["agreement"] = r["agree"] / max(1, r["transitions"])
    return {
        "episodes_per_task": episodes_per_task,
        "seed": seed,
        "per_task": rows,
        "disagreements": disagreements,
        "seconds": round(time.perf_counter() - t0, 1),
    }


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes-per-task", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="outputs/studies/calvin_oracle.json")
    args = ap.parse_args(argv)
    result = compare(args.episodes_per_task, args.seed)
    print(f"{'task':20s} {'transitions':>11s} {'registry+':>9s} {'oracle+':>8s} {'agreement':>9s}")
    for name, r in result["per_task"].items():
        print(
            f"{name:20s} {r['transitions']:11d} {r['registry_success']:9d} {r['oracle_success']:8d} "
            f"{r['agreement']:9.4f}"
        )
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    return result


if __name__ == "__main__":
    main()
