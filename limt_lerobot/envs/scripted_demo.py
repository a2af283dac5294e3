"""Measure the scripted controller on the six target tasks and write the results.

``run_scripted_demo(out_dir, trials=20, seed=0)`` runs ``trials`` episodes per target task from random
feasible start states (``PlayTableEnv.reset(options={"task": ...})``), each up to CALVIN's 360
steps, and writes under ``out_dir``:

* ``success.json``: per task successes, trials, success rate, mean / median / max steps to success,
  and the settings;
* ``success.md``: the same as a Markdown table;
* ``<task>.png``: a strip of 8 frames across the first episode of each task (200x200 renders).

Command line: ``limt scripted-demo [--out=outputs/scripted] [--trials=20] [--seed=0] [--noise=0.0]``.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from limt_lerobot.envs.playtable import DEFAULT_MAX_EPISODE_STEPS, PlayTableEnv
from limt_lerobot.envs.scripted import ScriptedController
from limt_lerobot.tasks.registry import TARGET_TASKS

STRIP_FRAMES = 8
STRIP_SIZE = 200


def _strip(frames: list[np.ndarray]) -> np.ndarray:
    idx = np.linspace(0, len(frames) - 1, STRIP_FRAMES).round().astype(int)
    return np.concatenate([frames[i] for i in idx], axis=1)


def run_scripted_demo(
    out_dir: Path,
    trials: int = 20,
    seed: int = 0,
    noise_std: float = 0.0,
    max_steps: int = DEFAULT_MAX_EPISODE_STEPS,
    tasks=TARGET_TASKS,
) -> dict:
    """Run the scripted controller ``trials`` times on each task; write JSON, Markdown and PNG strips.

    Returns the dict written to ``success.json``.
    """
    from PIL import Image

    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials!r}")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    env = PlayTableEnv(image_size=64, terminate_on_success=False)
    controller = ScriptedController(noise_std=noise_std, seed=seed)
    results: dict[str, dict] = {}
    t0 = time.perf_counter()
    bar = tqdm(total=trials * len(tasks), desc="scripted demo", unit="episode")
    try:
        for k, task in enumerate(tasks):
            steps_to_success: list[int] = []
            frames: list[np.ndarray] = []
            for trial in range(trials):
                obs, info = env.reset(seed=seed * 100_003 + k * 1009 + trial, options={"task": task})
                controller.reset(task)
                record = trial == 0
                if record:
                    frames = [env.scene.render(STRIP_SIZE)]
                first = None
                for t in range(max_steps):
                    obs, _, _, _, info = env.step(controller.act(obs))
                    if record:
                        frames.append(env.scene.render(STRIP_SIZE))
                    if info["is_success"] and first is None:
                        first = t + 1
                    if controller.done:  # finished (or gave up after its attempts)
                        break
                if first is not None:
                    steps_to_success.append(first)
                if record:
                    Image.fromarray(_strip(frames)).save(out_dir / f"{task}.png")
                bar.update(1)
                bar.set_postfix(task=task, ok=f"{len(steps_to_success)}/{trial + 1}")
            s = np.asarray(steps_to_success, float)
            results[task] = {
                "successes": len(steps_to_success),
                "trials": trials,
                "success_rate": len(steps_to_success) / trials,
                "mean_steps_to_success": float(s.mean()) if len(s) else None,
                "median_steps_to_success": float(np.median(s)) if len(s) else None,
                "max_steps_to_success": int(s.max()) if len(s) else None,
            }
    finally:
        bar.close()
        env.close()
    summary = {
        "tasks": results,
        "mean_success_rate": float(np.mean([r["success_rate"] for r in results.values()])),
        "settings": {
            "trials": trials,
            "seed": seed,
            "noise_std": noise_std,
            "max_steps": max_steps,
            "image_size": 64,
            "strip_size": STRIP_SIZE,
        },
        "wall_seconds": round(time.perf_counter() - t0, 1),
    }
    (out_dir / "success.json").write_text(json.dumps(summary, indent=2) + "\n")
    lines = [
        f"# Scripted controller on the play table ({trials} trials per task, noise_std={noise_std}, "
        f"at most {max_steps} steps)",
        "",
        "| task | successes / trials | mean steps to success | max steps to success |",
        "|---|---|---|---|",
    ]
    for task, r in results.items():
        mean = f"{r['mean_steps_to_success']:.1f}" if r["mean_steps_to_success"] is not None else "-"
        mx = r["max_steps_to_success"] if r["max_steps_to_success"] is not None else "-"
        lines.append(f"| {task} | {r['successes']}/{r['trials']} | {mean} | {mx} |")
    lines += ["", f"Mean success rate: {summary['mean_success_rate']:.3f}. Frame strips: `<task>.png`.", ""]
    (out_dir / "success.md").write_text("\n".join(lines))
    return summary


@dataclass
class ScriptedDemoConfig:
    """``limt scripted-demo``: the scripted controller's success on the play table's target tasks."""

    # output folder
    out: Path = Path("outputs/scripted")
    # episodes per task
    trials: int = 20
    seed: int = 0
    # Gaussian action noise (action units)
    noise: float = 0.0


def main(argv=None) -> None:
    import draccus

    cfg = draccus.parse(ScriptedDemoConfig, args=argv, prog="limt scripted-demo")
    summary = run_scripted_demo(cfg.out, trials=cfg.trials, seed=cfg.seed, noise_std=cfg.noise)
    print((cfg.out / "success.md").read_text())
    print(
        f"wrote {cfg.out}/success.json, success.md and one PNG strip per task ({summary['wall_seconds']} s)"
    )


if __name__ == "__main__":
    main()
