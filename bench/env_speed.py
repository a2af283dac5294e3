"""Play-table speed: env steps per second beside the bare loop of the same scene.

For each image size (64 and 200 by default) this measures, in one process:

* ``env``: ``PlayTableEnv.step`` with random actions (seeded), i.e. the full gym step: action checks,
  target pose, IK, 8 physics substeps, state read, lights, success check, one camera image, obs dict;
* ``bare``: the same scene (``PlayScene``) driven without any wrapper: it replays the joint targets
  the env commanded (same motion, same contacts), one motor command, the 8 physics substeps and one
  camera image per step (no gym API, no IK, no state read, no obs assembly).

The two loops alternate for ``--repeats`` rounds and the best round of each is kept (the machine is
shared; best-of is the least noisy estimate). Each figure is given per wall second and per CPU
second of this process (``time.process_time``): the latter is the per-core throughput, robust to
other processes competing for the cores. ``ratio`` = env / bare steps per second.

CALVIN (when calvin_env is installed, ``make calvin``; ``--no-calvin`` skips it), static camera only at 64x64:

* ``env``: ``CalvinEnv.step`` (the gym step: action checks, binarised gripper, calvin_env's step, block
  reordering, success check, obs dict);
* ``bare``: calvin_env's own ``PlayTableSimEnv.step`` on the same actions (IK, 8 substeps, ``scene.step``, the
  camera render and its obs and info dicts), i.e. what any user of calvin_env pays.

Usage: ``python bench/env_speed.py [--steps 300] [--repeats 3] [--sizes 64 200] [--no-calvin]
[--out outputs/bench/env_speed.json]``
"""

from __future__ import annotations

import os
import platform
import sys

from timing import ROOT, arguments, peak_rss_gb, timed, write_figures

sys.path.insert(0, str(ROOT))

import pybullet  # noqa: E402

from limt_lerobot.envs.playtable import PlayTableEnv  # noqa: E402


def _timed(fn, steps: int) -> tuple[float, float]:
    """Steps per wall and per CPU second of one round of ``steps`` calls of ``fn``."""
    row = timed(lambda: [fn() for _ in range(steps)], repeats=1, warmup=0)
    return steps / row["best"], steps / max(row["cpu_best"], 1e-9)


def bench_size(size: int, steps: int, repeats: int, seed: int = 0) -> dict:
    env = PlayTableEnv(image_size=size, terminate_on_success=False)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    scene = env.scene

    # Record the joint targets the env commands, so the bare loop replays the same motion (same
    # contacts, same pixels covered by the arm) and only the wrapper's work differs.
    commands = []
    original = scene.command_joints
    scene.command_joints = lambda joints, grip=None: (
        commands.append((list(joints[:7]), grip)),
        original(joints, grip),
    )
    env.reset(seed=seed)
    for a in actions:
        env.step(a)
    scene.command_joints = original

    it = iter(())

    def env_step():
        env.step(next(it))

    def bare_step():
        joints, grip = next(it)
        scene.command_joints(joints, grip)
        scene.simulate()
        scene.render()

    best = {"env": (0.0, 0.0), "bare": (0.0, 0.0)}
    for _ in range(repeats):
        for name in ("bare", "env"):
            env.reset(seed=seed)
            it = iter(actions if name == "env" else commands)
            best[name] = max(best[name], _timed(env_step if name == "env" else bare_step, steps))
    env.close()
    return {"image_size": size, **_figures(best)}


def _figures(best: dict) -> dict:
    """Steps per wall and per CPU second of the best ``env`` and ``bare`` rounds, and their ratios."""
    (ew, ec), (bw, bc) = best["env"], best["bare"]
    return {
        "env_steps_per_s": round(ew, 1),
        "bare_steps_per_s": round(bw, 1),
        "ratio": round(ew / bw, 3),
        "env_steps_per_cpu_s": round(ec, 1),
        "bare_steps_per_cpu_s": round(bc, 1),
        "ratio_cpu": round(ec / bc, 3),
    }


def bench_calvin(steps: int, repeats: int, size: int = 64, seed: int = 0) -> dict:
    from limt_lerobot.envs.calvin import CalvinEnv, binarize_gripper

    env = CalvinEnv(task="open_drawer", image_size=size, terminate_on_success=False)
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]
    sim = env.sim
    it = iter(())

    def env_step():
        env.step(next(it))

    def bare_step():
        sim.step(binarize_gripper(next(it)))

    best = {"env": (0.0, 0.0), "bare": (0.0, 0.0)}
    for _ in range(repeats):
        for name in ("bare", "env"):
            env.reset(seed=seed)
            it = iter(actions)
            best[name] = max(best[name], _timed(env_step if name == "env" else bare_step, steps))
    env.close()
    fig = _figures(best)
    return {
        "env": "calvin_env scene D (static camera only)",
        "image_size": size,
        **fig,
        "wrapper_overhead_cpu": round(fig["bare_steps_per_cpu_s"] / fig["env_steps_per_cpu_s"] - 1.0, 3),
    }


def main(argv=None) -> dict:
    parser = arguments(__doc__, "env_speed")
    parser.add_argument("--steps", type=int, default=300, help="steps per measured round")
    parser.add_argument("--repeats", type=int, default=3, help="rounds per loop (best kept)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 200])
    parser.add_argument(
        "--no-calvin", action="store_true", help="skip CALVIN (also skipped without calvin_env)"
    )
    args = parser.parse_args(argv)
    results = [bench_size(s, args.steps, args.repeats) for s in args.sizes]
    from limt_lerobot.envs.calvin import calvin_available

    calvin = bench_calvin(args.steps, args.repeats) if calvin_available() and not args.no_calvin else None
    report = {
        "results": results,
        "calvin": calvin,
        "steps": args.steps,
        "repeats": args.repeats,
        "processes": 1,
        "cpu_count": os.cpu_count(),
        "load_average_1m": round(os.getloadavg()[0], 2),
        "pybullet_numpy": bool(pybullet.isNumpyEnabled()),
        "python": platform.python_version(),
        "renderer": "ER_TINY_RENDERER, DIRECT, low-poly Panda",
        "peak_rss_gb": round(peak_rss_gb(), 2),
    }
    for r in results:
        print(
            f"{r['image_size']}x{r['image_size']}: env {r['env_steps_per_s']:.0f} steps/s "
            f"(per CPU s {r['env_steps_per_cpu_s']:.0f}), bare loop {r['bare_steps_per_s']:.0f} "
            f"(per CPU s {r['bare_steps_per_cpu_s']:.0f}), ratio {r['ratio']:.2f} (CPU {r['ratio_cpu']:.2f})"
        )
    if calvin:
        print(
            f"CALVIN D {calvin['image_size']}x{calvin['image_size']}: env {calvin['env_steps_per_s']:.1f} steps/s "
            f"(per CPU s {calvin['env_steps_per_cpu_s']:.1f}), bare calvin_env {calvin['bare_steps_per_s']:.1f} "
            f"(per CPU s {calvin['bare_steps_per_cpu_s']:.1f}); wrapper overhead {100 * calvin['wrapper_overhead_cpu']:.1f}% "
            "of CPU time"
        )
    print(
        f"pybullet numpy: {report['pybullet_numpy']}, load average {report['load_average_1m']}, "
        f"peak {report['peak_rss_gb']:.2f} GB"
    )
    write_figures("env_speed", report, args.out)
    return report


if __name__ == "__main__":
    main()
