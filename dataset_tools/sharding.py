"""Parallel, resumable, atomic dataset writing: LeRobot's own pattern for porting large datasets.

Work is split into shards (fixed by the job, not by the worker count). Each shard is written by one
process into its own LeRobot dataset under ``.OUT.parts/shard-NNNNN/`` beside ``--out``; a shard that
finished is validated and marked (``shard-NNNNN.done.json``), so a rerun of the same job (after a crash,
a kill or Ctrl-C) skips it and redoes only the rest. When every shard is done, the shards are merged
(``merge_shards``: a row-group copy for image datasets, LeRobot's ``aggregate_datasets`` for video ones)
into a hidden temporary sibling of ``--out``, the project's ``meta/limt.json`` is written, the result is
validated, and only then renamed to ``--out``.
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

import numpy as np

from limt_lerobot.data import (
    CHUNKS_SIZE,
    DATA_FILES_SIZE_MB,
    EPISODES_PATH,
    DatasetToolError,
    aggregate_stats,
    check_output,
    publish,
    quiet_libraries,
    read_stats,
    read_tasks,
    scratch_hf_cache,
    temp_sibling,
    validate_dataset,
    write_json,
    write_stats,
    write_tasks,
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


# ------------------------------------------------------------------------------------------------ merging
def merge_shards(shard_dirs: list[Path], dst: Path, repo_id: str, scratch: Path) -> None:
    """Merge shard datasets into ``dst`` (which must not exist).

    Image datasets are merged by ``concat_image_shards`` (a streaming pyarrow copy, one row group at a
    time: no PNG is decoded or re-embedded, memory does not grow with the dataset). Video datasets go
    through LeRobot's ``aggregate_datasets``, which knows how to concatenate the mp4 files.
    """
    if len(shard_dirs) == 1:
        try:  # hard links: the shard's files are never written again
            shutil.copytree(shard_dirs[0], dst, copy_function=os.link)
        except OSError:
            shutil.rmtree(dst, ignore_errors=True)
            shutil.copytree(shard_dirs[0], dst)
        return
    info = json.loads((Path(shard_dirs[0]) / "meta" / "info.json").read_text())
    if not any(f.get("dtype") == "video" for f in info["features"].values()):
        concat_image_shards(shard_dirs, dst)
        return
    quiet_libraries()
    from lerobot.datasets.aggregate import aggregate_datasets

    with scratch_hf_cache(scratch / "hf_cache"):  # aggregate reads shards through datasets' cache
        aggregate_datasets(
            repo_ids=[f"{repo_id}_shard{i}" for i in range(len(shard_dirs))],
            aggr_repo_id=repo_id,
            roots=list(shard_dirs),
            aggr_root=dst,
        )


def _parquet_mb(path: Path) -> float:
    """Uncompressed size of a parquet file's row groups in MB (LeRobot's measure for its file-size limit)."""
    import pyarrow.parquet as pq

    md = pq.read_metadata(path)
    return sum(md.row_group(i).total_byte_size for i in range(md.num_row_groups)) / 2**20


def concat_image_shards(shard_dirs: list[Path], dst: Path) -> None:
    """What ``lerobot.datasets.aggregate.aggregate_datasets`` produces for datasets without videos, by
    copying parquet row groups with shifted indices (no LeRobot import, no image decoded).

    Data files are packed like LeRobot packs them: the source files, in order, are appended to one
    destination file until it would reach ``data_files_size_in_mb`` (uncompressed), then the next file
    (chunks rotate every ``chunks_size`` files); the episode metadata goes to files of the same limit.
    Episode rows get their episode, frame and file indices shifted; tasks are unified (first-seen order)
    and ``task_index`` remapped; ``meta/stats.json`` aggregates the shards' statistics as LeRobot does.
    """
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    shard_dirs = [Path(d) for d in shard_dirs]
    infos = [json.loads((d / "meta" / "info.json").read_text()) for d in shard_dirs]
    base = infos[0]
    for d, inf in zip(shard_dirs, infos):
        if inf["features"] != base["features"] or inf["fps"] != base["fps"]:
            raise DatasetToolError(f"shard {d} has other features or fps than {shard_dirs[0]}; cannot merge")
    chunks_size = int(base.get("chunks_size", CHUNKS_SIZE))
    limit_mb = float(base.get("data_files_size_in_mb", DATA_FILES_SIZE_MB))
    dst = Path(dst)
    (dst / "meta").mkdir(parents=True)

    def step(cf: tuple[int, int]) -> tuple[int, int]:
        return (cf[0] + 1, 0) if cf[1] == chunks_size - 1 else (cf[0], cf[1] + 1)

    tasks: dict[str, int] = {}
    task_maps = []
    for d in shard_dirs:
        task_maps.append({i: tasks.setdefault(text, len(tasks)) for i, text in enumerate(read_tasks(d))})

    def shifted(table: pa.Table, name: str, delta: int) -> pa.Table:
        i = table.schema.get_field_index(name)
        col = pc.add(table.column(i), pa.scalar(delta, table.schema.field(i).type))
        return table.set_column(i, table.schema.field(i), col)

    def put(table: pa.Table, name: str, values) -> pa.Table:
        i = table.schema.get_field_index(name)
        return table.set_column(i, table.schema.field(i), pa.array(values, type=table.schema.field(i).type))

    def conform(table: pa.Table, schema: pa.Schema, where: Path) -> pa.Table:
        if table.schema.equals(schema, check_metadata=False):
            return table
        try:
            return table.select(schema.names).cast(schema)
        except (KeyError, ValueError, pa.ArrowInvalid) as exc:
            raise DatasetToolError(
                f"{where}: its columns differ from the first shard's; cannot merge ({exc})"
            ) from None

    class Packer:
        """Appends tables to files at ``template`` (one open ParquetWriter), a new file at the size limit."""

        def __init__(self, template: str):
            self.template, self.cf, self.writer, self.schema, self.mb = template, (0, 0), None, None, 0.0

        def start(self, size_mb: float, schema: pa.Schema) -> tuple[int, int]:
            if self.writer is not None and self.mb + size_mb >= limit_mb:
                self.writer.close()
                self.writer, self.cf = None, step(self.cf)
            if self.writer is None:
                path = dst / self.template.format(chunk_index=self.cf[0], file_index=self.cf[1])
                path.parent.mkdir(parents=True, exist_ok=True)
                self.schema = self.schema or schema
                self.writer = pq.ParquetWriter(path, self.schema, compression="snappy", use_dictionary=True)
                self.mb = 0.0
            self.mb += size_mb
            return self.cf

        def close(self) -> None:
            if self.writer is not None:
                self.writer.close()
                self.writer = None

    data, episodes = Packer(base["data_path"]), Packer(EPISODES_PATH)
    ep_off = fr_off = 0
    try:
        for d, inf, tmap in zip(shard_dirs, infos, task_maps):
            lut = np.zeros(max(tmap, default=-1) + 1, np.int64)
            for i, j in tmap.items():
                lut[i] = j
            file_map = {}
            for src in sorted((d / "data").glob("chunk-*/file-*.parquet")):
                c, f = int(src.parent.name.split("-")[1]), int(src.stem.split("-")[1])
                pf = pq.ParquetFile(src)
                file_map[(c, f)] = data.start(_parquet_mb(src), pf.schema_arrow)
                for g in range(pf.metadata.num_row_groups):
                    t = conform(pf.read_row_group(g), data.schema, src)
                    t = shifted(shifted(t, "episode_index", ep_off), "index", fr_off)
                    t = put(t, "task_index", lut[t.column("task_index").to_numpy()])
                    data.writer.write_table(t)
            for src in sorted((d / "meta" / "episodes").glob("chunk-*/file-*.parquet")):
                t = pq.ParquetFile(src).read()
                t = shifted(t, "episode_index", ep_off)
                t = shifted(shifted(t, "dataset_from_index", fr_off), "dataset_to_index", fr_off)
                keys = list(
                    zip(t.column("data/chunk_index").to_pylist(), t.column("data/file_index").to_pylist())
                )
                t = put(t, "data/chunk_index", [file_map[k][0] for k in keys])
                t = put(t, "data/file_index", [file_map[k][1] for k in keys])
                t = _shift_bookkeeping_stats(t, ep_off, fr_off, tasks)
                mc, mf = episodes.start(t.nbytes / 2**20, t.schema)
                t = conform(t, episodes.schema, src)
                t = put(
                    put(t, "meta/episodes/chunk_index", [mc] * len(t)),
                    "meta/episodes/file_index",
                    [mf] * len(t),
                )
                episodes.writer.write_table(t)
            ep_off += int(inf["total_episodes"])
            fr_off += int(inf["total_frames"])
    finally:
        data.close()
        episodes.close()

    write_tasks(list(tasks), dst)
    shard_stats = [st for st in (read_stats(d) for d in shard_dirs) if st]
    write_stats(aggregate_stats(shard_stats) if shard_stats else {}, dst)
    info = dict(base)
    info.update(
        total_episodes=ep_off, total_frames=fr_off, total_tasks=len(tasks), splits={"train": f"0:{ep_off}"}
    )
    write_json(dst / "meta" / "info.json", info)


_SHIFT_STATS = ("min", "max", "mean", "q01", "q10", "q50", "q90", "q99")
_QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}


def _shift_bookkeeping_stats(t, ep_off: int, fr_off: int, tasks: dict[str, int]):
    """Per-episode stats of episode_index / index shift with them; task_index stats follow the unified
    task table (as ``aggregate.update_meta_data`` does)."""
    import pyarrow as pa

    def put(t, col, values):
        i = t.schema.get_field_index(col)
        return t.set_column(i, t.schema.field(i), pa.array(values, type=t.schema.field(i).type))

    for name, off in (("episode_index", ep_off), ("index", fr_off)):
        for stat in _SHIFT_STATS:
            col = f"stats/{name}/{stat}"
            if col in t.schema.names and off:
                t = put(
                    t, col, [None if v is None else [x + off for x in v] for v in t.column(col).to_pylist()]
                )
    ids = [np.asarray([tasks[x] for x in row], np.float64) for row in t.column("tasks").to_pylist()]
    for stat in ("min", "max", "mean", "std", *_QUANTILES):
        col = f"stats/task_index/{stat}"
        if col not in t.schema.names:
            continue
        old = t.column(col).to_pylist()
        new = []
        for o, a in zip(old, ids):
            v = {"min": a.min(), "max": a.max(), "std": a.std(), "mean": a.mean()}.get(stat)
            if v is None:
                v = np.quantile(a, _QUANTILES[stat])
            new.append([float(v)] * len(o))
        t = put(t, col, new)
    return t


def split_evenly(items: Sequence[Any], max_per_shard: int, min_shards: int = 1) -> list[list[Any]]:
    """Contiguous chunks of ``items``: at least ``min_shards`` (if there are enough items), each at most
    ``max_per_shard`` long."""
    n = len(items)
    if n == 0:
        return []
    k = max(min(min_shards, n), -(-n // max_per_shard))
    bounds = [round(j * n / k) for j in range(k + 1)]
    return [list(items[bounds[j] : bounds[j + 1]]) for j in range(k)]
