"""Merging the shards of a sharded write (``dataset_tools.sharding``) into one LeRobot dataset: a streaming
row-group copy for image datasets (what LeRobot's ``aggregate_datasets`` produces, without decoding an image),
LeRobot's ``aggregate_datasets`` itself for video ones."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from limt_lerobot.data import (
    CHUNKS_SIZE,
    DATA_FILES_SIZE_MB,
    EPISODES_PATH,
    DatasetToolError,
    aggregate_stats,
    quiet_libraries,
    read_stats,
    read_tasks,
    scratch_hf_cache,
    write_json,
    write_stats,
    write_tasks,
)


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
