"""Writing contract episodes as a LeRobot v3 dataset: directly in LeRobot's layout (``LeRobotV3Writer``), or
through LeRobot's own writer for video (``EpisodeWriter`` picks)."""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from limt_lerobot.data import schema
from limt_lerobot.data.contract import FPS, contract_features
from limt_lerobot.data.episodes import EpisodeData, episode_columns, episode_frames
from limt_lerobot.data.lerobot_patch import batched_image_embedding
from limt_lerobot.data.libraries import VIDEO_BACKEND, quiet_libraries
from limt_lerobot.data.schema import (
    DATA_PATH,
    EPISODES_PATH,
    INFO_PATH,
    LEROBOT_DEFAULT_FEATURES,
    STAT_NAMES,
    data_schema,
    episodes_schema,
    info_dict,
    lerobot_features,
    next_chunk_file,
    write_json,
    write_tasks,
)
from limt_lerobot.data.stats import aggregate_stats, image_stats, numeric_stats, write_stats
from limt_lerobot.tasks.geometry import get_geometry

PNG_COMPRESS_LEVEL = 1  # lossless either way; LeRobot's 6 is slower for somewhat smaller files
# Changes when the direct writer's output changes (it is part of sharded jobs' fingerprints).
WRITER_FORMAT = "limt-direct-v3-1"


def encode_png(image: np.ndarray, compress_level: int = PNG_COMPRESS_LEVEL) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(image).save(buf, format="PNG", compress_level=compress_level)
    return buf.getvalue()


class LeRobotV3Writer:
    """Writes an image dataset straight in LeRobot v3's on-disk layout, without LeRobot.

    The files are what ``LeRobotDataset.create`` + ``add_frame``/``save_episode`` + ``finalize`` write:
    ``data/chunk-CCC/file-FFF.parquet`` (one row group per episode, images embedded as PNG in
    ``{"bytes", "path"}`` structs, a new file when one reaches ``schema.DATA_FILES_SIZE_MB``),
    ``meta/episodes/...`` (LeRobot's columns, per-episode statistics included), ``meta/tasks.parquet``,
    ``meta/stats.json`` and, written last by ``finalize``, ``meta/info.json``. Differences, all within the
    format: PNGs at ``PNG_COMPRESS_LEVEL``, exact statistics (see ``numeric_stats``/``image_stats``), tasks
    numbered in first-seen order. Memory holds one episode.
    """

    META_BATCH = 256  # episode metadata rows per row group

    def __init__(self, root: Path, features: dict[str, dict], robot_type: str | None = None):
        import pyarrow as pa  # noqa: F401 - fail early if missing

        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=False)
        self.features = lerobot_features(features)
        self.robot_type = robot_type
        self.schema = data_schema(self.features)
        self.meta_schema = episodes_schema(self.features)
        self.tasks: dict[str, int] = {}
        self.episodes = 0
        self.frames = 0
        self.stats: dict | None = None
        self._data = None  # open ParquetWriter of the current data file
        self._data_cf = (0, 0)
        self._data_bytes = 0
        self._meta = None
        self._meta_cf = (0, 0)
        self._meta_bytes = 0
        self._meta_rows: list[dict] = []
        self._finalized = False

    def add_episode(self, columns: dict[str, np.ndarray], tasks: list[str]) -> int:
        """Append one episode: ``columns`` holds every declared feature (T rows each; images uint8
        (T, H, W, 3), ``(1,)`` features as (T,)), ``tasks`` its T per-frame task strings."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        T = len(tasks)
        if T == 0:
            raise ValueError("an episode needs at least one frame")
        want = [k for k in self.features if k not in LEROBOT_DEFAULT_FEATURES]
        if set(columns) != set(want):
            raise ValueError(f"episode columns {sorted(columns)} differ from the features {sorted(want)}")
        cols = dict(columns)
        task_ids = dict(self.tasks)  # committed once the episode is written
        for t in dict.fromkeys(tasks):
            task_ids.setdefault(t, len(task_ids))
        frame_index = np.arange(T, dtype=np.int64)
        cols["timestamp"] = (frame_index / FPS).astype(np.float32)
        cols["frame_index"] = frame_index
        cols["episode_index"] = np.full(T, self.episodes, np.int64)
        cols["index"] = np.arange(self.frames, self.frames + T, dtype=np.int64)
        cols["task_index"] = np.asarray([task_ids[t] for t in tasks], np.int64)

        arrays, stats = [], {}
        for field in self.schema:
            key, ft = field.name, self.features[field.name]
            shape = tuple(ft["shape"])
            v = np.asarray(cols[key])
            if ft["dtype"] == "image":
                if v.dtype != np.uint8 or v.shape != (T, *shape):
                    raise ValueError(f"{key}: images are {v.dtype}{v.shape}, expected uint8 {(T, *shape)}")
                png = [encode_png(img) for img in v]
                paths = [f"frame-{t:06d}.png" for t in range(T)]
                arrays.append(pa.StructArray.from_arrays(
                    [pa.array(png, pa.binary()), pa.array(paths, pa.string())], fields=list(field.type)))
                stats[key] = image_stats(v)
                continue
            v = v.astype(ft["dtype"], copy=False)
            if shape == (1,):
                v = v.reshape(T)
                arrays.append(pa.array(v, type=field.type))
            else:
                if v.shape != (T, *shape):
                    raise ValueError(f"{key}: values are {v.shape}, expected {(T, *shape)}")
                flat = pa.array(np.ascontiguousarray(v).reshape(-1))
                arrays.append(pa.FixedSizeListArray.from_arrays(flat, shape[0]))
            stats[key] = numeric_stats(v)
        table = pa.Table.from_arrays(arrays, schema=self.schema)

        size = table.nbytes
        if self._data is not None and self._data_bytes + size >= self._file_limit():
            self._data.close()
            self._data = None
            self._data_cf = next_chunk_file(*self._data_cf)
        if self._data is None:
            path = self.root / DATA_PATH.format(chunk_index=self._data_cf[0], file_index=self._data_cf[1])
            path.parent.mkdir(parents=True, exist_ok=True)
            self._data = pq.ParquetWriter(path, self.schema, compression="snappy", use_dictionary=True)
            self._data_bytes = 0
        self._data.write_table(table, row_group_size=T)
        self._data_bytes += size

        row = {"episode_index": self.episodes, "tasks": list(dict.fromkeys(tasks)), "length": T,
               "data/chunk_index": self._data_cf[0], "data/file_index": self._data_cf[1],
               "dataset_from_index": self.frames, "dataset_to_index": self.frames + T}
        for key, st in stats.items():
            for s in STAT_NAMES:
                row[f"stats/{key}/{s}"] = st[s].tolist()
        self._meta_rows.append(row)
        if len(self._meta_rows) >= self.META_BATCH:
            self._flush_meta()
        self.stats = stats if self.stats is None else aggregate_stats([self.stats, stats])
        self.tasks = task_ids
        self.episodes += 1
        self.frames += T
        return T

    @staticmethod
    def _file_limit() -> float:
        """Bytes after which a new data (or episode metadata) file starts: ``schema.DATA_FILES_SIZE_MB``, read
        when used, so that the one setting governs these files and the info.json that merges follow."""
        return schema.DATA_FILES_SIZE_MB * 2**20

    def _flush_meta(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self._meta_rows:
            return
        table = pa.Table.from_pylist(self._meta_rows, schema=pa.schema(list(self.meta_schema)[:-2]))
        self._meta_rows = []
        if self._meta is not None and self._meta_bytes + table.nbytes >= self._file_limit():
            self._meta.close()
            self._meta = None
            self._meta_cf = next_chunk_file(*self._meta_cf)
        n = table.num_rows
        table = table.append_column("meta/episodes/chunk_index", pa.array([self._meta_cf[0]] * n, pa.int64()))
        table = table.append_column("meta/episodes/file_index", pa.array([self._meta_cf[1]] * n, pa.int64()))
        if self._meta is None:
            path = self.root / EPISODES_PATH.format(chunk_index=self._meta_cf[0], file_index=self._meta_cf[1])
            path.parent.mkdir(parents=True, exist_ok=True)
            self._meta = pq.ParquetWriter(path, self.meta_schema, compression="snappy", use_dictionary=True)
            self._meta_bytes = 0
        self._meta.write_table(table)
        self._meta_bytes += table.nbytes

    def finalize(self) -> None:
        """Close the files and write tasks, statistics and, last, ``meta/info.json``."""
        if self._finalized:
            return
        if self._data is not None:
            self._data.close()
            self._data = None
        self._flush_meta()
        if self._meta is not None:
            self._meta.close()
            self._meta = None
        write_tasks(list(self.tasks), self.root)
        write_stats(self.stats or {}, self.root)
        write_json(self.root / INFO_PATH,
                   info_dict(self.features, self.episodes, self.frames, len(self.tasks), self.robot_type))
        self._finalized = True

    def abort(self) -> None:
        """Close open files without completing the dataset (no info.json is written)."""
        for w in (self._data, self._meta):
            with contextlib.suppress(Exception):
                if w is not None:
                    w.close()
        self._data = self._meta = None
        self._finalized = True


class EpisodeWriter:
    """Contract episodes written as a LeRobot v3 dataset at ``root`` (which must not exist).

    Image datasets are written directly in LeRobot's layout (``LeRobotV3Writer``: no per-frame LeRobot
    calls, no LeRobot import); video datasets, and image datasets with ``through_lerobot`` (the tests'
    reference), go through LeRobot's own writer (``LeRobotDataset.create``/``add_frame``/``save_episode``).
    """

    def __init__(self, root: Path, repo_id: str, image_hw: tuple[int, int], video: bool = False,
                 image_writer_threads: int = 0, through_lerobot: bool = False, geometry: str | None = None,
                 imitate: bool = False):
        self.root = Path(root)
        self.geometry = get_geometry(geometry).name  # whose positions the rewards use
        self.video = bool(video)
        self.episodes = 0
        self.frames = 0
        features = contract_features(image_hw, video, imitate)  # imitate: every episode carries its flags
        self.ds = None
        self.direct = None
        if not (self.video or through_lerobot):
            self.direct = LeRobotV3Writer(self.root, features, robot_type="franka_panda")
            return
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        quiet_libraries()
        self.ds = LeRobotDataset.create(
            repo_id, fps=FPS, features=features, root=self.root, robot_type="franka_panda",
            use_videos=self.video, image_writer_threads=image_writer_threads, video_backend=VIDEO_BACKEND,
        )

    def add_episode(self, ep: EpisodeData) -> int:
        if self.direct is not None:
            columns, instructions = episode_columns(ep, self.geometry)
            self.direct.add_episode(columns, instructions)
        else:
            for frame in episode_frames(ep, self.geometry):
                self.ds.add_frame(frame)
            with batched_image_embedding():  # LeRobot's own embedding is back after the call
                self.ds.save_episode()
        self.episodes += 1
        self.frames += len(ep)
        return len(ep)

    def finalize(self) -> None:
        if self.direct is not None:
            self.direct.finalize()
            return
        self.ds.finalize()
        # drop the writer now: its __del__ at interpreter shutdown prints a spurious AttributeError
        self.ds.writer = None
        self.ds = None

    def abort(self) -> None:
        if self.direct is not None:
            self.direct.abort()
            return
        with contextlib.suppress(Exception):
            if self.ds is not None:
                self.ds.finalize()
        self.ds = None

