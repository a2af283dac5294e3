"""LeRobot v3's on-disk layout as LeRobot 0.6.1 writes it (``datasets/utils.py``, ``dataset_metadata.py``,
``dataset_writer.py``): paths, ``meta/info.json``, the arrow schemas of the data and episode files, and the
task table, for the project's writer to produce directly."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from limt_lerobot.data.contract import FPS
from limt_lerobot.data.errors import DatasetToolError
from limt_lerobot.io import json_default

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk directory
DATA_FILES_SIZE_MB = 100
VIDEO_FILES_SIZE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
STATS_PATH = "meta/stats.json"
INFO_PATH = "meta/info.json"
LEROBOT_DEFAULT_FEATURES = {  # lerobot.utils.constants.DEFAULT_FEATURES
    "timestamp": {"dtype": "float32", "shape": (1,), "names": None},
    "frame_index": {"dtype": "int64", "shape": (1,), "names": None},
    "episode_index": {"dtype": "int64", "shape": (1,), "names": None},
    "index": {"dtype": "int64", "shape": (1,), "names": None},
    "task_index": {"dtype": "int64", "shape": (1,), "names": None},
}
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_NAMES = ("min", "max", "mean", "std", "count", *QUANTILES)
# The pandas metadata pandas' to_parquet writes for LeRobot's task table (index "task", column task_index),
# so that pd.read_parquet (LeRobot's load_tasks) restores the index without pandas being needed here.
_TASKS_PANDAS_META = {
    "index_columns": ["task"],
    "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                        "metadata": {"encoding": "UTF-8"}}],
    "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                 "numpy_type": "int64", "metadata": None},
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                 "metadata": None}],
    "attributes": {}, "creator": {"library": "pyarrow", "version": "unknown"}, "pandas_version": "2.0.0",
}
_ARROW_SCALARS = ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
                  "float16", "float32", "float64")


def lerobot_features(features: dict[str, dict]) -> dict[str, dict]:
    """``features`` plus LeRobot's automatic columns, as ``meta/info.json`` lists them."""
    out = {}
    for key, ft in {**features, **LEROBOT_DEFAULT_FEATURES}.items():
        out[key] = {**ft, "shape": list(ft["shape"])}
    return out


def info_dict(features: dict[str, dict], total_episodes: int, total_frames: int, total_tasks: int,
              robot_type: str | None) -> dict:
    """``meta/info.json`` of an image dataset with ``features`` (including LeRobot's automatic ones)."""
    return {
        "codebase_version": CODEBASE_VERSION, "fps": FPS, "features": features,
        "total_episodes": int(total_episodes), "total_frames": int(total_frames),
        "total_tasks": int(total_tasks),
        "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILES_SIZE_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_MB, "data_path": DATA_PATH,
        "video_path": None,
        "robot_type": robot_type, "splits": {"train": f"0:{int(total_episodes)}"},
    }


def write_json(path: Path, data: Any) -> None:
    """JSON as LeRobot writes its metadata (indent 4, UTF-8 as is); inside a dataset not yet published."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4, ensure_ascii=False, default=json_default))


def next_chunk_file(chunk: int, file: int) -> tuple[int, int]:
    """The (chunk, file) index after ``(chunk, file)`` (a chunk holds ``CHUNKS_SIZE`` files)."""
    return (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)


def data_schema(features: dict[str, dict]):
    """Arrow schema of LeRobot's data files for ``features`` (images as ``{"bytes", "path"}`` structs), with
    the ``huggingface`` schema metadata that ``datasets`` writes."""
    import pyarrow as pa

    fields, hf = [], {}
    for key, ft in features.items():
        dtype, shape = ft["dtype"], tuple(ft["shape"])
        if dtype == "image":
            fields.append(pa.field(key, pa.struct([("bytes", pa.binary()), ("path", pa.string())])))
            hf[key] = {"_type": "Image"}
        elif dtype not in _ARROW_SCALARS or len(shape) != 1:
            raise ValueError(f"feature {key}: {dtype}{shape} is not written directly "
                             "(images and 1-d arrays only)")
        elif shape == (1,):
            fields.append(pa.field(key, pa.from_numpy_dtype(np.dtype(dtype))))
            hf[key] = {"dtype": dtype, "_type": "Value"}
        else:
            fields.append(pa.field(key, pa.list_(pa.from_numpy_dtype(np.dtype(dtype)), shape[0])))
            hf[key] = {"feature": {"dtype": dtype, "_type": "Value"}, "length": shape[0], "_type": "List"}
    return pa.schema(fields, metadata={"huggingface": json.dumps({"info": {"features": hf}})})


def episodes_schema(features: dict[str, dict]):
    """Arrow schema of LeRobot's per-episode metadata (``meta/episodes/...``) for an image dataset."""
    import pyarrow as pa

    f64, i64 = pa.float64(), pa.int64()
    fields = [("episode_index", i64), ("tasks", pa.list_(pa.string())), ("length", i64),
              ("data/chunk_index", i64), ("data/file_index", i64), ("dataset_from_index", i64),
              ("dataset_to_index", i64)]
    for key, ft in features.items():
        if ft["dtype"] == "string":
            continue
        value = pa.list_(pa.list_(pa.list_(f64))) if ft["dtype"] == "image" else pa.list_(f64)
        fields += [(f"stats/{key}/{s}", pa.list_(i64) if s == "count" else value) for s in STAT_NAMES]
    fields += [("meta/episodes/chunk_index", i64), ("meta/episodes/file_index", i64)]
    return pa.schema(fields)


# ------------------------------------------------------------------------------------------------ tasks
def write_tasks(tasks: list[str], root: Path) -> None:
    """LeRobot's ``meta/tasks.parquet``: task ``i`` of ``tasks`` has task_index ``i``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()),
                      "task": pa.array(tasks, pa.string())})
    table = table.replace_schema_metadata({"pandas": json.dumps(_TASKS_PANDAS_META)})
    path = Path(root) / TASKS_PATH
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def read_tasks(root: Path) -> list[str]:
    """The task strings of ``meta/tasks.parquet`` in task_index order (their indices must be 0..n-1)."""
    import pyarrow.parquet as pq

    path = Path(root) / TASKS_PATH
    table = pq.ParquetFile(path).read(columns=["task", "task_index"])
    texts = [str(t) for t in table.column("task").to_pylist()]
    idx = [int(i) for i in table.column("task_index").to_pylist()]
    if sorted(idx) != list(range(len(idx))):
        raise DatasetToolError(f"{path}: task_index values are not 0..{len(idx) - 1}")
    out = [""] * len(idx)
    for t, i in zip(texts, idx):
        out[i] = t
    return out
