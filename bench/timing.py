"""What every speed benchmark here shares: its arguments, timing a call after a warm-up, peak memory, running a
child process (a lerobot-train, or the benchmark itself for one measurement alone), and writing the JSON figures.

    from timing import arguments, clock, peak_rss_gb, run_command, stage_medians, timed, write_figures
    ap = arguments(__doc__, "paper_width")   # description from the docstring, --out (outputs/bench/NAME.json)
    row = timed(step, repeats=5, warmup=1)   # {"times", "best", "median", "cpu_times", "cpu_best"} in seconds
    with clock() as c: work()                # c["s"], c["cpu_s"]: one block's wall and CPU seconds
    done = run_command([LEROBOT_TRAIN, ...]) # offline child: done.wall_s, .output, .usage (wait4), .last_json()
    per = stage_medians(done.output)         # lerobot-train's per-step log (log_freq=1) -> medians per stage
    write_figures("paper_width", doc, args.out)  # outputs/bench/paper_width.json (or --out), its path printed
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
OUT_DIR = ROOT / "outputs" / "bench"
LEROBOT_TRAIN = str(Path(sys.executable).parent / "lerobot-train")
STAGES = ("tokenizer", "world_model", "filtered", "actor_critic")  # LIMT's offline stages, in order


def arguments(doc: str, name: str) -> argparse.ArgumentParser:
    """A benchmark's parser: described by ``doc``'s first paragraph, with ``--out`` for its JSON."""
    ap = argparse.ArgumentParser(description=doc.strip().split("\n\n")[0])
    ap.add_argument("--out", default=None, help=f"where the JSON goes (default outputs/bench/{name}.json)")
    return ap


@contextmanager
def clock() -> Iterator[dict]:
    """Wall (``s``) and this process's CPU (``cpu_s``) seconds of the ``with`` block."""
    c: dict = {}
    w0, c0 = time.perf_counter(), time.process_time()
    try:
        yield c
    finally:
        c["s"], c["cpu_s"] = time.perf_counter() - w0, time.process_time() - c0


def timed(fn: Callable[[], object], repeats: int, warmup: int = 1) -> dict:
    """Seconds of ``repeats`` calls of ``fn`` after ``warmup`` untimed ones (lazy loads, allocator, caches)."""
    for _ in range(warmup):
        fn()
    times, cpu = [], []
    for _ in range(repeats):
        with clock() as c:
            fn()
        times.append(c["s"])
        cpu.append(c["cpu_s"])
    return {
        "times": times,
        "best": min(times),
        "median": statistics.median(times),
        "cpu_times": cpu,
        "cpu_best": min(cpu),
    }


def peak_rss_gb() -> float:
    """This process's peak resident memory so far (Linux reports ``ru_maxrss`` in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2


def write_figures(name: str, doc: dict, out: str | Path | None = None) -> Path:
    """Write ``doc`` as ``outputs/bench/NAME.json`` (or ``out``) and say where."""
    path = Path(out) if out else OUT_DIR / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2) + "\n")
    print(f"wrote {path}")
    return path


@dataclass
class Finished:
    """A child process that exited 0: its wall seconds, output and resource usage (``os.wait4``)."""

    wall_s: float
    stdout: str
    stderr: str
    usage: resource.struct_rusage

    @property
    def output(self) -> str:
        return self.stdout + self.stderr

    def last_json(self) -> dict:
        """The JSON object on the last line of stdout (how a benchmark's child hands back its figures)."""
        return json.loads(self.stdout.strip().splitlines()[-1])


def run_command(
    cmd: list[str],
    env: dict[str, str | None] | None = None,
    sample: Callable[[int], None] | None = None,
    every_s: float = 0.1,
) -> Finished:
    """Run ``cmd`` offline (``HF_HUB_OFFLINE=1``, ``TQDM_DISABLE=1``, then ``env``: a ``None`` value unsets a
    variable), its output in temporary files, calling ``sample(pid)`` every ``every_s`` while it runs (memory
    sampling). Raises ``RuntimeError`` with the output's tail when it fails."""
    full = {**os.environ, "HF_HUB_OFFLINE": "1", "TQDM_DISABLE": "1", **(env or {})}
    full = {k: v for k, v in full.items() if v is not None}
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        p = subprocess.Popen(cmd, stdout=out, stderr=err, text=True, env=full)
        while True:
            pid, status, usage = os.wait4(p.pid, os.WNOHANG if sample else 0)
            if pid:
                break
            sample(p.pid)
            time.sleep(every_s)
        wall = time.perf_counter() - t0
        p.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        err.seek(0)
        done = Finished(wall, out.read(), err.read(), usage)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:2])} ... failed ({p.returncode}):\n{done.output[-3000:]}")
    return done


STEP_LINE = re.compile(r"step:(\d+) .*?updt_s:([\d.]+) data_s:([\d.]+)(?:.*?stage:([\d.]+))?")


def stage_medians(output: str, stages: tuple[str, ...] = STAGES, skip: int = 2, single: str = "all") -> dict:
    """Medians of lerobot-train's per-step log (``--log_freq=1``) per offline stage (the policy's ``stage``
    metric; ``single`` names the one stage of a policy without it): ``update_s`` (update), ``data_wait_s``
    (waiting for the loader), ``seconds_per_update`` (their sum), ``updates_timed``. Each stage's first
    ``skip`` updates (caches being built, warm-up) are left out."""
    seen: dict[str, int] = {}
    rows: dict[str, tuple[list, list]] = {}
    for m in STEP_LINE.finditer(output):
        name = single if m.group(4) is None else stages[int(round(float(m.group(4))))]
        seen[name] = seen.get(name, 0) + 1
        if seen[name] > skip:
            updt, data = rows.setdefault(name, ([], []))
            updt.append(float(m.group(2)))
            data.append(float(m.group(3)))
    per = {}
    for name, (updt, data) in rows.items():
        u, d = statistics.median(updt), statistics.median(data)
        per[name] = {
            "update_s": round(u, 4),
            "data_wait_s": round(d, 4),
            "seconds_per_update": round(u + d, 4),
            "updates_timed": len(updt),
        }
    if not per:
        raise RuntimeError(f"no per-step log lines in lerobot-train's output:\n{output[-2000:]}")
    return per
