"""Throughput and peak memory of ``limt-dataset convert-calvin``, beside the time to only read the npz files.

    python bench/convert_speed.py                      # 5,000 and 20,000 frames, 2 workers (+1 worker at 5,000)
    python bench/convert_speed.py --sizes 5000 --workers 2 --out outputs/bench/convert_speed.json

A CALVIN-format split is generated fast: ``--distinct`` (default 300) synthetic frames written once as
CALVIN writes them (``np.savez_compressed`` with rgb_static 200x200, rgb_gripper 84x84, depth maps,
actions, rel_actions, robot_obs, scene_obs), then hard-linked to fill N frames; the annotation tiles
the frames with 64-frame windows (tasks cycled), so exactly N frames are converted to 64x64.

Each conversion runs in its own process (``python -m dataset_tools.cli``-equivalent); its process tree
(the command, the forkserver and the workers) is sampled every 0.1 s: the peak of the summed RSS, of the
summed PSS (shared pages split between processes, the honest total) and the largest single-process
high-water mark are reported. ``convert_fps`` counts the conversion call (shards, merge, validation,
the workers' LeRobot import); ``end_to_end_s`` adds interpreter start and imports. The read-only
baseline loads the same four arrays of every frame in one process.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import tempfile
from argparse import BooleanOptionalAction
from pathlib import Path

import numpy as np
from timing import ROOT, arguments, clock, run_command, write_figures

sys.path.insert(0, str(ROOT))


def make_split(root: Path, n_frames: int, distinct: int, seed: int = 0) -> dict:
    from dataset_tools.calvin_format import frame_path, write_frame, write_split_meta
    from dataset_tools.synthetic import TASK_CYCLE, scripted_states, synthetic_image

    root.mkdir(parents=True)
    base = root.parent / f"{root.name}_base"
    if not base.exists():
        base.mkdir()
        rng = np.random.default_rng(seed)
        scene, robot, act = scripted_states(distinct, rng)
        for t in range(distinct):
            write_frame(
                base,
                t,
                synthetic_image(t, scene[t]),
                act[t],
                robot[t],
                scene[t],
                extra={
                    "actions": np.concatenate([robot[t, :6], act[t, 6:]]),
                    "rgb_gripper": np.full((84, 84, 3), t % 255, np.uint8),
                    "depth_static": np.full((200, 200), 0.5 + t / distinct, np.float32),
                    "depth_gripper": np.full((84, 84), 0.1, np.float32),
                },
            )
    for i in range(n_frames):
        os.link(frame_path(base, i % distinct), frame_path(root, i))
    windows = []
    for k, start in enumerate(range(0, n_frames, 64)):
        end = min(n_frames, start + 64) - 1
        task = TASK_CYCLE[k % len(TASK_CYCLE)]
        windows.append((start, end, f"instruction {k % 7} for {task}", task))
    write_split_meta(root, [(0, n_frames - 1)], windows)
    return {
        "frames": n_frames,
        "windows": len(windows),
        "bytes": sum(f.stat().st_size for f in base.glob("*.npz")) * n_frames // distinct,
    }


def read_only(root: Path, n_frames: int) -> dict:
    from dataset_tools.calvin_format import read_frame

    with clock() as c:
        for i in range(n_frames):
            read_frame(root, i)
    dt, cpu = c["s"], c["cpu_s"]
    return {"seconds": round(dt, 3), "cpu_seconds": round(cpu, 3), "frames_per_s": round(n_frames / dt, 1)}


def _tree(pid: int):
    import psutil

    try:
        p = psutil.Process(pid)
        return [p, *p.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []


def run_conversion(src: Path, out: Path, workers: int) -> dict:
    """Convert in a child process while sampling its process tree's memory."""
    import psutil

    peak = {"rss": 0, "pss": 0, "hwm": 0}
    cpu_seen: dict[int, float] = {}  # last CPU time (user + system) seen per process of the tree
    roles: dict[int, str] = {}

    def sample(pid: int) -> None:
        rss = pss = 0
        for p in _tree(pid):
            try:
                ct = p.cpu_times()
                cpu_seen[p.pid] = ct.user + ct.system
                if p.pid not in roles:  # workers are the forkserver's children; other helpers are ours
                    cmd = " ".join(p.cmdline())
                    roles[p.pid] = (
                        "main"
                        if p.pid == pid
                        else "worker"
                        if p.ppid() != pid
                        else "forkserver"
                        if "forkserver" in cmd
                        else "helper"
                    )
                mi = p.memory_full_info()
                rss += mi.rss
                pss += getattr(mi, "pss", mi.rss)
                with open(f"/proc/{p.pid}/status") as fh:
                    for line in fh:
                        if line.startswith("VmHWM:"):
                            peak["hwm"] = max(peak["hwm"], int(line.split()[1]) * 1024)
            except (psutil.NoSuchProcess, psutil.AccessDenied, FileNotFoundError, ProcessLookupError):
                pass
        peak["rss"], peak["pss"] = max(peak["rss"], rss), max(peak["pss"], pss)

    done = run_command([sys.executable, __file__, "--one", str(src), str(out), str(workers)], sample=sample)
    child = done.last_json()
    mb = 1024 * 1024
    cpu_tree = sum(cpu_seen.values())
    child["cpu_tree_s"] = round(cpu_tree, 2)  # sampled every 0.1 s: slightly under the true total
    by_role: dict[str, float] = {}
    for pid, cpu in cpu_seen.items():
        by_role[roles.get(pid, "worker")] = by_role.get(roles.get(pid, "worker"), 0.0) + cpu
    child["cpu_by_role_s"] = {k: round(v, 2) for k, v in sorted(by_role.items())}
    child["cpu_ms_per_frame"] = round(1e3 * cpu_tree / child["frames"], 3)
    child["capacity_fps_2_idle_cores"] = round(child["frames"] / (cpu_tree / min(2, max(1, workers))), 1)
    return {
        **child,
        "end_to_end_s": round(done.wall_s, 2),
        "peak_rss_sum_mb": round(peak["rss"] / mb, 1),
        "peak_pss_sum_mb": round(peak["pss"] / mb, 1),
        "peak_process_hwm_mb": round(peak["hwm"] / mb, 1),
    }


def convert_once(src: str, out: str, workers: int) -> None:
    """One conversion in this process (``--one``): its figures as JSON on the last line of stdout."""
    import resource

    from dataset_tools.convert_calvin import convert_calvin

    with clock() as c:
        s = convert_calvin(src, out, workers=workers, progress=False)
    dt = c["s"]
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    timing = s.extra.get("timing", {})
    steady = s.frames / timing["shards_s"] if timing.get("shards_s") else None
    print(
        json.dumps(
            {
                "frames": s.frames,
                "episodes": s.episodes,
                "workers": workers,
                "convert_s": round(dt, 2),
                "phase_s": timing,
                "shard_phase_fps": round(steady, 1) if steady else None,
                "convert_fps": round(s.frames / dt, 1),
                "cpu_self_s": round(c["cpu_s"], 2),
                "cpu_waited_children_s": round(ch.ru_utime + ch.ru_stime, 2),
            }
        )
    )


def main() -> None:
    ap = arguments(__doc__, "convert_speed")
    ap.add_argument("--sizes", type=int, nargs="+", default=[5000, 20000])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument(
        "--also-one-worker",
        action=BooleanOptionalAction,
        default=True,
        help="also convert the smallest size with 1 worker",
    )
    ap.add_argument("--distinct", type=int, default=300, help="distinct frames generated (then hard-linked)")
    ap.add_argument("--workdir", default=None, help="where to generate (default: a temp dir, removed)")
    ap.add_argument("--one", nargs=3, metavar=("SRC", "OUT", "WORKERS"), help="convert once here (a child)")
    args = ap.parse_args()
    if args.one:
        convert_once(args.one[0], args.one[1], int(args.one[2]))
        return

    work = Path(args.workdir or tempfile.mkdtemp(prefix="limt_convert_bench_"))
    results = {
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "loadavg_start": list(os.getloadavg()),
        },
        "runs": [],
    }
    try:
        for n in args.sizes:
            split = work / f"split_{n}"
            with clock() as c:
                gen = make_split(split, n, args.distinct)
            gen["generate_s"] = round(c["s"], 2)
            ro = read_only(split, n)
            plan = [args.workers] + (
                [1] if args.also_one_worker and n == min(args.sizes) and args.workers != 1 else []
            )
            for w in plan:
                out = work / f"out_{n}_{w}"
                conv = run_conversion(split, out, w)
                shutil.rmtree(out, ignore_errors=True)
                row = {
                    "input_frames": n,
                    "windows": gen["windows"],
                    "input_mb": round(gen["bytes"] / 2**20, 1),
                    "read_only": ro,
                    **conv,
                }
                row["read_share_of_convert"] = round(ro["seconds"] / (conv["convert_s"] * w), 3)
                results["runs"].append(row)
                print(json.dumps(row))
            shutil.rmtree(split, ignore_errors=True)
    finally:
        results["machine"]["loadavg_end"] = list(os.getloadavg())
        if not args.workdir:
            shutil.rmtree(work, ignore_errors=True)
    floor = 400.0
    main_runs = [r for r in results["runs"] if r["workers"] == args.workers]
    results["summary"] = {
        "convert_fps": {str(r["input_frames"]): r["convert_fps"] for r in main_runs},
        "peak_pss_sum_mb": {str(r["input_frames"]): r["peak_pss_sum_mb"] for r in main_runs},
        "floor_fps": floor,
        "meets_floor": all(r["convert_fps"] >= floor for r in main_runs),
        "capacity_fps_2_idle_cores": {
            str(r["input_frames"]): r.get("capacity_fps_2_idle_cores") for r in main_runs
        },
        "note": (
            "2-core machine shared with other jobs: compare loadavg. cpu_tree_s is the CPU time of the "
            "conversion's whole process tree; capacity_fps_2_idle_cores = frames / (cpu_tree_s / 2) is "
            "what two idle cores would give with perfect overlap"
        ),
    }
    print(json.dumps(results["summary"], indent=2))
    write_figures("convert_speed", results, args.out)


if __name__ == "__main__":
    main()
