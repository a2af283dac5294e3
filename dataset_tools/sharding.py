"""Parallel, resumable, atomic dataset writing: LeRobot's own pattern for porting large datasets.

Work is split into shards (fixed by the job, not by the worker count). Each shard is written by one
process into its own LeRobot dataset under ``.OUT.parts/shard-NNNNN/`` beside ``--out``; a shard that
finished is validated and marked (``shard-NNNNN.done.json``), so a rerun of the same job (after a crash,
a kill or Ctrl-C) skips it and redoes only the rest. When every shard is done, the shards are merged
(``dataset_tools.shard_merge``: a row-group copy for image datasets, LeRobot's ``aggregate_datasets`` for
video ones) into a hidden temporary sibling of ``--out``, the project's ``meta/limt.json`` is written, the
result is validated, and only then renamed to ``--out``.
``--out`` is never a half-written dataset, and it is left untouched by a failed run.

A job whose parameters or source changed (see ``fingerprint``) discards the old shards. A lock file
keeps two runs from writing the same output at once.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import multiprocessing as mp
import os
import queue
import shutil
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dataset_tools.shard_merge import merge_shards
from limt_lerobot.data import (
    DatasetToolError,
    check_output,
    publish,
    quiet_libraries,
    temp_sibling,
    validate_dataset,
)
from limt_lerobot.io import atomic_write_json

# progress(n): report n more units done
Progress = Callable[[int], None]
# worker(spec, shard_dirs {output name: dir to create}, progress) -> result (JSON-able dict)
Worker = Callable[[Any, dict[str, Path], Progress], dict]


@dataclass
class ShardJob:
    """A sharded write.

    ``outputs`` maps an output name to its final directory (record-play writes two datasets, the
    others one); they are published in this order, so list the one whose presence means "complete"
    last. ``worker`` must be a module-level function (it is pickled into worker processes).
    """

    outputs: dict[str, Path]
    repo_ids: dict[str, str]
    fingerprint: dict
    shards: Sequence[Any]
    worker: Worker
    total: int
    unit: str = "frame"
    desc: str = "writing"
    # finalize(output name, merged dir, shard results) writes meta/limt.json (and anything else)
    finalize: Callable[[str, Path, list[dict]], None] | None = None
    parts_dir: Path | None = None
    extra: dict = field(default_factory=dict)
    # the workers write through LeRobot (video): preload it in the forkserver, import it here for the merge
    uses_lerobot: bool = False


# ------------------------------------------------------------------------------------------------ workers
_MAIN_PID: int | None = None
_PPID: int | None = None
_QUEUE = None


def _init_worker(main_pid: int, q) -> None:
    global _MAIN_PID, _PPID, _QUEUE
    _MAIN_PID, _PPID, _QUEUE = main_pid, os.getppid(), q
    quiet_libraries(load=False)


def _main_gone() -> bool:
    if _MAIN_PID is None:
        return False
    if os.getppid() != _PPID:
        return True
    try:
        os.kill(_MAIN_PID, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        pass
    return False


def _child_progress(n: int) -> None:
    if _main_gone():
        os._exit(3)  # the run that started us is gone (killed): stop writing
    if _QUEUE is not None:
        _QUEUE.put(n)


def _run_shard(
    worker: Worker,
    spec: Any,
    index: int,
    parts: str,
    outputs: Sequence[str],
    progress: Progress | None = None,
) -> dict:
    parts_dir = Path(parts)
    shard_root = parts_dir / f"shard-{index:05d}"
    shutil.rmtree(shard_root, ignore_errors=True)  # a partial shard from an interrupted run
    shard_root.mkdir(parents=True)
    dirs = {name: shard_root / (name or "data") for name in outputs}
    result = worker(spec, dirs, progress or _child_progress)
    counts = result.setdefault("counts", {})
    for name, d in dirs.items():
        summary = validate_dataset(d, require_limt=False)
        counts[name] = {"episodes": summary["episodes"], "frames": summary["frames"]}
    marker = parts_dir / f"shard-{index:05d}.done.json"
    atomic_write_json(marker, result, indent=None)
    return result


# ------------------------------------------------------------------------------------------------ driver
def parts_dir_for(out: Path) -> Path:
    out = Path(out).absolute()
    return out.parent / f".{out.name}.parts"


@contextlib.contextmanager
def _locked(parts: Path):
    parts.mkdir(parents=True, exist_ok=True)
    fh = open(parts / ".lock", "w")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.close()
        raise DatasetToolError(
            f"another limt-dataset run is writing {parts} (its lock is held); wait for it or stop it first"
        ) from None
    try:
        yield
    finally:
        fh.close()


def _valid_done(parts: Path, index: int, outputs: Sequence[str]) -> dict | None:
    marker = parts / f"shard-{index:05d}.done.json"
    if not marker.is_file():
        return None
    try:
        result = json.loads(marker.read_text())
        for name in outputs:
            d = parts / f"shard-{index:05d}" / (name or "data")
            want = result["counts"][name]
            validate_dataset(
                d, expect_episodes=want["episodes"], expect_frames=want["frames"], require_limt=False
            )
        return result
    except Exception:  # noqa: BLE001 - anything wrong: redo the shard
        marker.unlink(missing_ok=True)
        return None


def run_sharded(
    job: ShardJob, workers: int = 1, overwrite: bool = False, progress_bar: bool = True
) -> list[dict]:
    """Run ``job``; returns the shard results. Raises DatasetToolError (outputs untouched) on failure."""
    from tqdm.auto import tqdm

    outs = {name: check_output(path, overwrite) for name, path in job.outputs.items()}
    last_out = list(outs.values())[-1]
    parts = Path(job.parts_dir) if job.parts_dir else parts_dir_for(last_out)
    names = list(outs)
    with _locked(parts):
        job_file = parts / "job.json"
        fingerprint = json.loads(json.dumps(job.fingerprint, default=str))
        if job_file.is_file():
            old = json.loads(job_file.read_text())
            if old != fingerprint:
                print(
                    f"limt-dataset: the job changed since {parts} was written; discarding its shards",
                    file=sys.stderr,
                )
                for p in parts.iterdir():
                    if p.name != ".lock":
                        shutil.rmtree(p) if p.is_dir() else p.unlink()
        job_file.write_text(json.dumps(fingerprint, indent=1))

        results: dict[int, dict] = {}
        for i in range(len(job.shards)):
            r = _valid_done(parts, i, names)
            if r is not None:
                results[i] = r
        pending = [i for i in range(len(job.shards)) if i not in results]
        timing = job.extra.setdefault("timing", {})
        t_start = time.perf_counter()
        timing.update(shards=len(job.shards), shards_skipped=len(results))
        done_units = sum(r.get("units", 0) for r in results.values())
        bar = tqdm(
            total=job.total,
            initial=min(done_units, job.total),
            unit=job.unit,
            desc=job.desc,
            disable=not progress_bar,
            dynamic_ncols=True,
            smoothing=0.1,
        )
        if results and pending:
            bar.write(f"limt-dataset: resuming; {len(results)} of {len(job.shards)} shards already done")
        try:
            if workers <= 1 or len(pending) <= 1:
                for i in pending:
                    results[i] = _run_shard(
                        job.worker, job.shards[i], i, str(parts), names, progress=bar.update
                    )
            else:
                results.update(_run_pool(job, pending, parts, names, workers, bar))
        finally:
            bar.close()
        t_shards = time.perf_counter()
        timing["shards_s"] = round(t_shards - t_start, 3)

        ordered = [results[i] for i in range(len(job.shards))]
        merged = {}
        try:
            for name, out in outs.items():
                tmp = temp_sibling(out, "tmp")
                shard_dirs = [parts / f"shard-{i:05d}" / (name or "data") for i in range(len(job.shards))]
                merge_shards(shard_dirs, tmp, job.repo_ids[name], parts)
                if job.finalize is not None:
                    job.finalize(name, tmp, ordered)
                want_ep = sum(r["counts"][name]["episodes"] for r in ordered)
                want_fr = sum(r["counts"][name]["frames"] for r in ordered)
                validate_dataset(tmp, expect_episodes=want_ep, expect_frames=want_fr, full=True)
                merged[name] = tmp
            timing["merge_validate_s"] = round(time.perf_counter() - t_shards, 3)
            for name, out in outs.items():
                publish(merged[name], out, overwrite)
        except BaseException:
            for tmp in merged.values():
                shutil.rmtree(tmp, ignore_errors=True)
            raise
    shutil.rmtree(parts, ignore_errors=True)
    return ordered


def _run_pool(
    job: ShardJob, pending: list[int], parts: Path, names: list[str], workers: int, bar
) -> dict[int, dict]:
    # forkserver: workers fork from a clean server process that imported the worker's module and its
    # writer's libraries once, instead of each paying the imports (spawn) or inheriting our threads
    # (fork). pyarrow imports pandas on its first pa.array call, hence pandas.
    ctx = mp.get_context("forkserver")
    preload = (
        ["lerobot.datasets.lerobot_dataset"]
        if job.uses_lerobot
        else ["pyarrow.parquet", "pandas", "PIL.PngImagePlugin"]
    )
    with contextlib.suppress(Exception):
        ctx.set_forkserver_preload([job.worker.__module__, *preload])
    q = ctx.Queue()
    results: dict[int, dict] = {}
    pool = ProcessPoolExecutor(
        max_workers=min(workers, len(pending)),
        mp_context=ctx,
        initializer=_init_worker,
        initargs=(os.getpid(), q),
    )
    futures = {pool.submit(_run_shard, job.worker, job.shards[i], i, str(parts), names): i for i in pending}
    # import what the merge needs while the workers run (it would otherwise add its import time after
    # the last shard): LeRobot's aggregate_datasets for video, else pyarrow's compute and pandas shim
    threading.Thread(target=_preimport, args=(job.uses_lerobot,), daemon=True).start()
    try:
        remaining = set(futures)
        while remaining:
            done, remaining = wait(remaining, timeout=0.2, return_when=FIRST_EXCEPTION)
            _drain(q, bar)
            for f in done:
                results[futures[f]] = f.result()  # re-raises a worker's error here
        _drain(q, bar)
    except BaseException:
        for f in futures:
            f.cancel()
        _terminate(pool)
        raise
    pool.shutdown(wait=True)
    return results


def _preimport(lerobot: bool) -> None:
    with contextlib.suppress(Exception):
        if lerobot:
            import lerobot.datasets.aggregate  # noqa: F401
        else:
            import pandas  # noqa: F401
            import pyarrow.compute  # noqa: F401


def _drain(q, bar) -> None:
    with contextlib.suppress(queue.Empty, OSError, ValueError):
        while True:
            bar.update(q.get_nowait())


def _terminate(pool: ProcessPoolExecutor) -> None:
    """Stop a pool's workers now (they are ours: the pool started them)."""
    procs = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        with contextlib.suppress(Exception):
            p.terminate()
    deadline = time.time() + 5
    for p in procs:
        with contextlib.suppress(Exception):
            p.join(max(0.0, deadline - time.time()))


def split_evenly(items: Sequence[Any], max_per_shard: int, min_shards: int = 1) -> list[list[Any]]:
    """Contiguous chunks of ``items``: at least ``min_shards`` (if there are enough items), each at most
    ``max_per_shard`` long."""
    n = len(items)
    if n == 0:
        return []
    k = max(min(min_shards, n), -(-n // max_per_shard))
    bounds = [round(j * n / k) for j in range(k + 1)]
    return [list(items[bounds[j] : bounds[j + 1]]) for j in range(k)]
