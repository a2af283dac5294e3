"""The scripted expert in CALVIN's scene D: success per task over N trials from feasible random starts.

Each trial: ``CalvinEnv.reset(seed, task)`` (a start state in which the task is feasible under scene D's
geometry), then the scripted controller with scene D's geometry for at most 360 steps (CALVIN's EP_LEN).
Success is the registry's rule (``studies/calvin_oracle.py`` checks it against calvin_env's oracle). Runs at the
recorder's action noise too (``--noise``, record-play's default 0.1) unless ``--noise`` is given.

    .venv/bin/python studies/calvin_expert.py --trials 20        # -> outputs/studies/calvin_expert.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def run(tasks, trials: int, noise: float, seed: int, max_steps: int = 360) -> dict:
    from dataset_tools.scripted_play import play_backend

    backend = play_backend("calvin")
    env = backend.make_env(64)
    out = {}
    try:
        for task in tasks:
            ok, steps, t0 = 0, [], time.perf_counter()
            for i in range(trials):
                obs, _ = env.reset(seed=seed + i, options={"task": task})
                ctrl = backend.make_controller(noise, seed + i)
                ctrl.reset(task)
                success = False
                for t in range(max_steps):  # noqa: B007 (t: the steps taken, read after the loop)
                    obs, _, _, _, info = env.step(ctrl.act(obs))
                    success |= bool(info["is_success"])
                    if success or ctrl.done:
                        break
                ok += success
                steps.append(t + 1)
            out[task] = {
                "success": ok / trials,
                "successes": ok,
                "trials": trials,
                "mean_steps": float(np.mean(steps)),
                "seconds": round(time.perf_counter() - t0, 1),
            }
            print(f"{task:20s} noise {noise:.2f}: {ok}/{trials}  mean steps {np.mean(steps):.0f}", flush=True)
    finally:
        env.close()
    return out


def main(argv=None) -> dict:
    from limt_lerobot.envs.calvin import CALVIN_TASKS

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--tasks", nargs="+", default=list(CALVIN_TASKS))
    ap.add_argument("--noise", type=float, nargs="+", default=[0.0, 0.1])
    ap.add_argument("--seed", type=int, default=5000)
    ap.add_argument("--out", default="outputs/studies/calvin_expert.json")
    args = ap.parse_args(argv)
    result = {"trials": args.trials, "seed": args.seed, "by_noise": {}}
    for noise in args.noise:
        result["by_noise"][str(noise)] = run(args.tasks, args.trials, noise, args.seed)
    path = Path(args.out)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
