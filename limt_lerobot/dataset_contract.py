"""What every dataset the project writes has in common (the dataset tools and the online buffer): the data
contract, episode building, writing LeRobot v3's files directly (``LeRobotV3Writer``), ``meta/limt.json``,
validation and atomic output.

Data contract (DESIGN.md, "Data contract"); every key is per frame:

==============================  =====================  ==========================================================
key                             dtype, shape           meaning
==============================  =====================  ==========================================================
observation.images.static       image (H, W, 3)        static camera, 64x64 by default (``video`` with --video)
observation.state               float32 (7,)           robot_obs[:7]: TCP position, TCP euler, gripper width
observation.robot_obs           float32 (15,)          CALVIN's robot_obs
observation.scene_state         float32 (24,)          CALVIN's scene_obs (blocks in scene D order red, blue, pink)
observation.task_id             int64 (1,)             ``tasks.task_index(name)`` of the frame's canonical task
action                          float32 (7,)           relative Cartesian action, gripper exactly -1 or +1
next.reward                     float32 (1,)           the paper's reward of the frame's task (see below)
next.done                       bool (1,)              True on the episode's last frame
next.success                    bool (1,)              the task's success rule holds after the step (see below)
task                            string                 the instruction (LeRobot's task)
==============================  =====================  ==========================================================

Rewards and success are functions of the stored states only, so that relabeling and training recompute
exactly the stored values: ``next.reward[t] = R(task, state[t+1], scene[t+1], scene[t])`` and
``next.success[t] = rule(scene[start], scene[t+1])`` with ``start`` the episode's first frame (for play
sequences: the frame the current sub-task began). On the last frame of an episode there is no stored
``t+1``; the frame itself stands in (no progress term). Annotated episodes (a window that, by its
annotation, ends with the task completed) have ``next.success`` True on the last frame; tasks without a
state rule (CALVIN's contact-based ones) are True only there.

``observation.task_id`` is int64: LeRobot 0.6.1's writer, statistics and loader handle it (stats come
out as float64 arrays, the loader returns an int64 tensor of shape ``()``, as for every ``(1,)``
feature). It is named ``observation.*`` so that lerobot-train's preprocessor keeps it; a policy must
not normalise it (it is an index).
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import shutil
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from limt_lerobot import scene as S
from limt_lerobot.geometry import get_geometry
from limt_lerobot.rewards import reward_np
from limt_lerobot.tasks import ALL_TASKS, get_task

FPS = S.CONTROL_HZ  # 30
IMAGE_KEY = "observation.images.static"
TASK_ID_KEY = "observation.task_id"
LIMT_META = "meta/limt.json"
# Not stored: added to each window by the online sampler. (H + 1,) bool, whether the recorded action of a
# frame is worth imitating (offline play: always; an online rollout: only before its success).
IMITATE_KEY = "limt.imitate"
FORMAT_VERSION = 1
KINDS = ("annotated", "play", "filtered", "relabeled")
DEFAULT_IMAGE_SIZE = 64
VIDEO_BACKEND = "pyav"  # passing it explicitly keeps LeRobot from probing torchcodec (noisy when FFmpeg is absent)

log = logging.getLogger("limt_dataset")


class DatasetToolError(RuntimeError):
    """A user-facing error: the message says what was wrong, where, and what to do."""


class BadInputError(DatasetToolError):
    """The input (CALVIN files, a source dataset, arguments) is unusable."""


class OutputExistsError(DatasetToolError):
    pass


# ------------------------------------------------------------------------------------------------ features
def contract_features(image_hw: tuple[int, int], video: bool = False) -> dict[str, dict]:
    """LeRobot ``features`` of the data contract for images of ``image_hw`` = (H, W)."""
    h, w = (int(image_hw[0]), int(image_hw[1]))
    return {
        IMAGE_KEY: {"dtype": "video" if video else "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (7,),
                              "names": ["tcp_x", "tcp_y", "tcp_z", "tcp_roll", "tcp_pitch", "tcp_yaw", "gripper_width"]},
        "observation.robot_obs": {"dtype": "float32", "shape": (S.ROBOT_OBS_DIM,), "names": None},
        "observation.scene_state": {"dtype": "float32", "shape": (S.SCENE_OBS_DIM,), "names": None},
        TASK_ID_KEY: {"dtype": "int64", "shape": (1,), "names": None},
        "action": {"dtype": "float32", "shape": (7,),
                   "names": ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
    }


CONTRACT_KEYS = tuple(contract_features((1, 1)))


def resize_image(rgb: np.ndarray, size: int | None) -> np.ndarray:
    """Area (box-filter) resize of an (H, W, 3) uint8 image to (size, size, 3); ``None`` keeps it."""
    if size is None or (rgb.shape[0] == size and rgb.shape[1] == size):
        return np.ascontiguousarray(rgb)
    from PIL import Image

    return np.asarray(Image.fromarray(rgb).resize((size, size), Image.BOX))


# ------------------------------------------------------------------------------------------------ episodes
@dataclass
class EpisodeData:
    """One episode, frame-aligned arrays of length T.

    images (T, H, W, 3) uint8, robot_obs (T, 15), scene_obs (T, 24), actions (T, 7); ``task_names`` and
    ``instructions`` per frame (lists of T strings, constant for annotated windows); ``segment_start``
    (T,) the frame each frame's success rule is measured from (0 for annotated windows);
    ``annotated`` marks a window whose annotation says the task is completed at its end.
    """

    images: np.ndarray
    robot_obs: np.ndarray
    scene_obs: np.ndarray
    actions: np.ndarray
    task_names: list[str]
    instructions: list[str]
    segment_start: np.ndarray | None = None
    annotated: bool = True

    def __len__(self) -> int:
        return int(self.robot_obs.shape[0])


def binarize_gripper(actions: np.ndarray) -> np.ndarray:
    a = np.asarray(actions, np.float32).copy()
    a[..., 6] = np.where(a[..., 6] >= 0, 1.0, -1.0)
    return a


@functools.lru_cache(maxsize=None)
def has_state_rule(name: str) -> bool:
    """Whether the registry decides task ``name``'s success from scene states alone."""
    z = np.zeros((1, S.SCENE_OBS_DIM))
    try:
        get_task(name).success_batch(z, z)
    except ValueError:
        return False
    return True


def compute_labels(robot_obs: np.ndarray, scene_obs: np.ndarray, task_ids: np.ndarray,
                   segment_start: np.ndarray | None = None, annotated: bool = False,
                   geometry: str | None = None) -> dict[str, np.ndarray]:
    """Rewards, success and done of one episode from its stored states (see the module docstring); the
    rewards' goal poses are ``geometry``'s (the environment the states come from; the play table's by default).

    robot_obs (T, 15) or (T, 7), scene_obs (T, 24), task_ids (T,) -> dict of (T,) arrays
    ``next.reward`` float32, ``next.success`` bool, ``next.done`` bool.
    """
    proprio = np.asarray(robot_obs, np.float32)[:, : S.PROPRIO_DIM]
    scene = np.asarray(scene_obs, np.float32)
    task_ids = np.asarray(task_ids, np.int64).reshape(-1)
    T = proprio.shape[0]
    nxt_p = np.concatenate([proprio[1:], proprio[-1:]])
    nxt_s = np.concatenate([scene[1:], scene[-1:]])
    reward = reward_np(task_ids, nxt_p, nxt_s, scene, geometry).astype(np.float32)
    start_idx = np.zeros(T, np.int64) if segment_start is None else np.asarray(segment_start, np.int64)
    success = np.zeros(T, bool)
    for tid in np.unique(task_ids):
        name = ALL_TASKS[int(tid)]
        sel = task_ids == tid
        if has_state_rule(name):  # CALVIN's contact-based tasks have none: their annotation decides
            success[sel] = get_task(name).success_batch(scene[start_idx[sel]], nxt_s[sel])
    if annotated:
        success[-1] = True
    done = np.zeros(T, bool)
    done[-1] = True
    return {"next.reward": reward, "next.success": success, "next.done": done}


def episode_columns(ep: EpisodeData, geometry: str | None = None) -> tuple[dict[str, np.ndarray], list[str]]:
    """The contract's per-frame columns of ``ep`` (key -> array with T rows; ``(1,)`` features as (T,)) and
    its per-frame instructions (LeRobot's ``task``); rewards in ``geometry``'s positions."""
    T = len(ep)
    if not (ep.images.shape[0] == ep.scene_obs.shape[0] == ep.actions.shape[0] == T == len(ep.task_names) == len(ep.instructions)):
        raise ValueError("episode arrays have different lengths")
    index_of = {n: ALL_TASKS.index(get_task(n).name) for n in set(ep.task_names)}
    tids = np.asarray([index_of[n] for n in ep.task_names], np.int64)
    robot_obs = np.asarray(ep.robot_obs, np.float32)
    scene = np.asarray(ep.scene_obs, np.float32)
    labels = compute_labels(robot_obs, scene, tids, ep.segment_start, ep.annotated, geometry)
    columns = {
        IMAGE_KEY: ep.images,
        "observation.state": robot_obs[:, : S.PROPRIO_DIM],
        "observation.robot_obs": robot_obs,
        "observation.scene_state": scene,
        TASK_ID_KEY: tids,
        "action": binarize_gripper(ep.actions),
        **labels,
    }
    return columns, list(ep.instructions)


def episode_frames(ep: EpisodeData, geometry: str | None = None) -> Iterator[dict[str, Any]]:
    """Frames of ``ep`` in the exact form ``LeRobotDataset.add_frame`` wants."""
    columns, instructions = episode_columns(ep, geometry)
    for t in range(len(ep)):
        frame = {k: (v[t] if k == IMAGE_KEY or v.ndim > 1 else v[t : t + 1]) for k, v in columns.items()}
        frame["observation.state"] = frame["observation.state"].copy()
        frame["task"] = instructions[t]
        yield frame


def quiet_libraries(load: bool = True) -> None:
    """Silence per-episode progress bars and chatter of ``datasets``/LeRobot (our own tqdm bar reports).
    ``load=False`` leaves ``datasets`` alone unless it is already imported (it costs ~1.5 s to import)."""
    if load or "datasets" in sys.modules:
        with contextlib.suppress(Exception):
            import datasets

            datasets.disable_progress_bars()
            datasets.logging.set_verbosity_error()
    for name in ("lerobot", "datasets", "huggingface_hub"):
        logging.getLogger(name).setLevel(logging.WARNING)
    # LeRobot logs a long traceback whenever it probes a torchcodec that cannot load (no system FFmpeg);
    # it then falls back to pyav, which is what these tools use anyway.
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore", message="Cannot enable progress bars")
    warnings.filterwarnings("ignore", category=FutureWarning)
    warnings.filterwarnings("ignore", category=DeprecationWarning)


@contextlib.contextmanager
def scratch_hf_cache(path: Path) -> Iterator[Path]:
    """Point ``datasets``' arrow cache at ``path`` for the block (LeRobot reads parquet through it, which
    would otherwise leave a copy of the data under ~/.cache), then delete it."""
    quiet_libraries()
    import datasets

    path = Path(path)
    old = datasets.config.HF_DATASETS_CACHE
    datasets.config.HF_DATASETS_CACHE = path
    try:
        yield path
    finally:
        datasets.config.HF_DATASETS_CACHE = old
        shutil.rmtree(path, ignore_errors=True)


def _embed_images_batched(dataset):
    """``lerobot.datasets.io_utils.embed_images`` with ``batched=True``: the same table, built ~1000x
    fewer times (LeRobot 0.6.1 embeds each frame's PNG in its own ``datasets.map`` call)."""
    from datasets.table import embed_table_storage

    fmt = dataset.format
    dataset = dataset.with_format("arrow")
    dataset = dataset.map(embed_table_storage, batched=True)
    return dataset.with_format(**fmt)


def use_batched_image_embedding() -> bool:
    """Make LeRobot's episode writer embed images in one batch per episode (about 25 % less CPU per
    frame at 64x64; the written files are the same). Only replaces the function it knows."""
    import lerobot.datasets.dataset_writer as dw
    from lerobot.datasets import io_utils

    if getattr(dw, "embed_images", None) is io_utils.embed_images:
        dw.embed_images = _embed_images_batched
    return dw.embed_images is _embed_images_batched


# ------------------------------------------------------------------------------------------------ LeRobot v3 layout
# What LeRobot 0.6.1 writes (datasets/utils.py, dataset_metadata.py, dataset_writer.py), written here directly.
CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk directory
DATA_FILES_SIZE_MB = 100
VIDEO_FILES_SIZE_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
STATS_PATH = "meta/stats.json"
INFO_PATH = "meta/info.json"
LEROBOT_DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": (1,), "names": None},
    "frame_index": {"dtype": "int64", "shape": (1,), "names": None},
    "episode_index": {"dtype": "int64", "shape": (1,), "names": None},
    "index": {"dtype": "int64", "shape": (1,), "names": None},
    "task_index": {"dtype": "int64", "shape": (1,), "names": None},
}
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_NAMES = ("min", "max", "mean", "std", "count", *QUANTILES)
PNG_COMPRESS_LEVEL = 1  # lossless either way; LeRobot's 6 took ~35 % longer at 64x64 for ~25 % smaller files
WRITER_FORMAT = "limt-direct-v3-1"  # changes when the direct writer's output changes (sharded jobs' fingerprints)
# The pandas metadata pandas' to_parquet writes for LeRobot's task table (index "task", column task_index),
# so that pd.read_parquet (LeRobot's load_tasks) restores the index without pandas being needed here.
_TASKS_PANDAS_META = {
    "index_columns": ["task"],
    "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                        "metadata": {"encoding": "UTF-8"}}],
    "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                 "metadata": None},
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                 "metadata": None}],
    "attributes": {}, "creator": {"library": "pyarrow", "version": "unknown"}, "pandas_version": "2.0.0",
}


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
        "total_episodes": int(total_episodes), "total_frames": int(total_frames), "total_tasks": int(total_tasks),
        "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": DATA_FILES_SIZE_MB,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_MB, "data_path": DATA_PATH,
        "video_path": None,
        "robot_type": robot_type, "splits": {"train": f"0:{int(total_episodes)}"},
    }


def write_json(path: Path, data: Any) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=4, ensure_ascii=False, default=json_default))


def next_chunk_file(chunk: int, file: int) -> tuple[int, int]:
    """The (chunk, file) index after ``(chunk, file)`` (a chunk holds ``CHUNKS_SIZE`` files)."""
    return (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)


_ARROW_SCALARS = ("bool", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64",
                  "float16", "float32", "float64")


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
            raise ValueError(f"feature {key}: {dtype}{shape} is not written directly (images and 1-d arrays only)")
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
    fields = [("episode_index", i64), ("tasks", pa.list_(pa.string())), ("length", i64), ("data/chunk_index", i64),
              ("data/file_index", i64), ("dataset_from_index", i64), ("dataset_to_index", i64)]
    for key, ft in features.items():
        if ft["dtype"] == "string":
            continue
        value = pa.list_(pa.list_(pa.list_(f64))) if ft["dtype"] == "image" else pa.list_(f64)
        fields += [(f"stats/{key}/{s}", pa.list_(i64) if s == "count" else value) for s in STAT_NAMES]
    fields += [("meta/episodes/chunk_index", i64), ("meta/episodes/file_index", i64)]
    return pa.schema(fields)


# ------------------------------------------------------------------------------------------------ statistics
def numeric_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-feature statistics of (T,) or (T, D) values: min, max, mean, std (population), count and
    the quantiles (exact, linear interpolation; LeRobot approximates them with histograms)."""
    a = np.asarray(values, np.float64)
    a = a.reshape(a.shape[0], -1)
    q = np.quantile(a, list(QUANTILES.values()), axis=0)
    out = {"min": a.min(0), "max": a.max(0), "mean": a.mean(0), "std": a.std(0), "count": np.array([a.shape[0]])}
    out.update({name: q[i] for i, name in enumerate(QUANTILES)})
    return out


def image_stats(images: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel statistics of uint8 images (T, H, W, C) in [0, 1], shaped (C, 1, 1) like LeRobot's; from
    the exact histogram of every pixel of every frame (LeRobot samples up to ~100 frames). count = T."""
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != 4:
        raise ValueError(f"images must be uint8 (T, H, W, C), got {images.dtype}{images.shape}")
    T, C = images.shape[0], images.shape[3]
    offsets = (np.arange(C, dtype=np.intp) * 256)
    hist = np.zeros(256 * C, np.int64)
    step = max(1, (1 << 20) // max(1, images[0].size))  # about 1M pixels (8 MB of indices) at a time
    for s in range(0, T, step):
        idx = images[s:s + step].reshape(-1, C).astype(np.intp)
        idx += offsets
        hist += np.bincount(idx.ravel(), minlength=256 * C)
    hist = hist.reshape(C, 256)
    levels = np.arange(256, dtype=np.float64)
    n = hist.sum(1).astype(np.float64)
    mean = hist @ levels / n
    std = np.sqrt(np.maximum(hist @ (levels**2) / n - mean**2, 0.0))
    present = hist > 0
    mn = present.argmax(1).astype(np.float64)
    mx = 255.0 - present[:, ::-1].argmax(1)
    cum = np.cumsum(hist, axis=1)
    out = {"min": mn, "max": mx, "mean": mean, "std": std}
    for name, q in QUANTILES.items():
        vals = np.empty(C)
        for c in range(C):
            pos = q * (n[c] - 1)
            lo = int(np.floor(pos))
            v = np.searchsorted(cum[c], [lo, min(lo + 1, n[c] - 1)], side="right").astype(np.float64)
            vals[c] = v[0] + (pos - lo) * (v[1] - v[0])
        out[name] = vals
    out = {k: (v / 255.0).reshape(C, 1, 1) for k, v in out.items()}
    out["count"] = np.array([T])
    return out


def aggregate_stats(stats_list: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """Statistics of the union of the data behind ``stats_list``, combined as LeRobot's ``aggregate_stats``
    does: count-weighted means and quantiles, the parallel variance formula, min of mins, max of maxes."""
    keys: dict[str, None] = {}
    for st in stats_list:
        keys.update(dict.fromkeys(st))
    out = {}
    for key in keys:
        parts = [st[key] for st in stats_list if key in st]
        counts = np.stack([np.asarray(p["count"], np.float64) for p in parts])  # (n, 1)
        means = np.stack([np.asarray(p["mean"], np.float64) for p in parts])
        w = counts.reshape(counts.shape[0], *([1] * (means.ndim - 1)))
        total = counts.sum(0)
        tw = w.sum(0)
        mean = (means * w).sum(0) / tw
        var = ((np.stack([np.asarray(p["std"], np.float64) ** 2 for p in parts]) + (means - mean) ** 2) * w).sum(0) / tw
        agg = {"min": np.min(np.stack([np.asarray(p["min"], np.float64) for p in parts]), 0),
               "max": np.max(np.stack([np.asarray(p["max"], np.float64) for p in parts]), 0),
               "mean": mean, "std": np.sqrt(var), "count": total.astype(np.int64)}
        for q in QUANTILES:
            if all(q in p for p in parts):
                agg[q] = (np.stack([np.asarray(p[q], np.float64) for p in parts]) * w).sum(0) / tw
        out[key] = agg
    return out


def stats_to_json(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in st.items()} for k, st in stats.items()}


def read_stats(root: Path) -> dict[str, dict[str, np.ndarray]] | None:
    """``meta/stats.json`` as arrays (what LeRobot's ``load_stats`` gives), None if absent."""
    path = Path(root) / STATS_PATH
    if not path.is_file():
        return None
    raw = json.loads(path.read_text())
    return {k: {s: np.atleast_1d(np.asarray(v)) for s, v in st.items()} for k, st in raw.items()}


def write_stats(stats: dict[str, dict[str, np.ndarray]], root: Path) -> None:
    write_json(Path(root) / STATS_PATH, stats_to_json(stats))


# ------------------------------------------------------------------------------------------------ tasks
def write_tasks(tasks: list[str], root: Path) -> None:
    """LeRobot's ``meta/tasks.parquet``: task ``i`` of ``tasks`` has task_index ``i``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({"task_index": pa.array(range(len(tasks)), pa.int64()), "task": pa.array(tasks, pa.string())})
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


# ------------------------------------------------------------------------------------------------ writing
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
    ``{"bytes", "path"}`` structs, a new file when one reaches ``DATA_FILES_SIZE_MB``), ``meta/episodes/...``
    (LeRobot's columns, per-episode statistics included), ``meta/tasks.parquet``, ``meta/stats.json`` and,
    written last by ``finalize``, ``meta/info.json``. Differences, all within the format: PNGs at
    ``PNG_COMPRESS_LEVEL``, exact statistics (see ``numeric_stats``/``image_stats``), tasks numbered in
    first-seen order. Memory holds one episode.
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
                arrays.append(pa.StructArray.from_arrays([pa.array(png, pa.binary()), pa.array(paths, pa.string())],
                                                         fields=list(field.type)))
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
        if self._data is not None and self._data_bytes + size >= DATA_FILES_SIZE_MB * 2**20:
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

    def _flush_meta(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self._meta_rows:
            return
        table = pa.Table.from_pylist(self._meta_rows, schema=pa.schema(list(self.meta_schema)[:-2]))
        self._meta_rows = []
        if self._meta is not None and self._meta_bytes + table.nbytes >= DATA_FILES_SIZE_MB * 2**20:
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
        write_json(self.root / INFO_PATH, info_dict(self.features, self.episodes, self.frames, len(self.tasks),
                                                    self.robot_type))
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
                 image_writer_threads: int = 0, through_lerobot: bool = False, geometry: str | None = None):
        self.root = Path(root)
        self.geometry = get_geometry(geometry).name  # whose positions the rewards use
        self.video = bool(video)
        self.episodes = 0
        self.frames = 0
        features = contract_features(image_hw, video)
        self.ds = None
        self.direct = None
        if not (self.video or through_lerobot):
            self.direct = LeRobotV3Writer(self.root, features, robot_type="franka_panda")
            return
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        quiet_libraries()
        use_batched_image_embedding()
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


# ------------------------------------------------------------------------------------------------ limt.json
def write_limt_meta(root: Path, kind: str, source: dict, image_hw: tuple[int, int], reward_geometry: str | None = None,
                    **extra) -> dict:
    """Write ``meta/limt.json`` (the project's own metadata, beside LeRobot's ``meta/info.json``);
    ``reward_geometry`` names the environment whose positions ``next.reward`` was computed with."""
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    meta = {
        "format_version": FORMAT_VERSION,
        "kind": kind,
        "source": source,
        "task_names": list(ALL_TASKS),
        "task_id_key": TASK_ID_KEY,
        "image_key": IMAGE_KEY,
        "image_size": [int(image_hw[0]), int(image_hw[1])],
        "fps": FPS,
        "reward": "next.reward[t] = R(task, state[t+1], scene[t+1], scene[t]); the last frame uses itself as t+1",
        "reward_geometry": get_geometry(reward_geometry).name,
        **extra,
    }
    path = Path(root) / LIMT_META
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(meta, indent=2, default=json_default) + "\n")
    return meta


def read_limt_meta(root: Path) -> dict | None:
    path = Path(root) / LIMT_META
    if not path.is_file():
        return None
    return json.loads(path.read_text())


def reward_geometry_of(meta: dict | None) -> str:
    """The geometry a dataset's rewards were computed with (datasets written before it was recorded: the play table's)."""
    return get_geometry((meta or {}).get("reward_geometry")).name


def check_training_dataset(dataset_meta, policy_config, who: str) -> None:
    """What a policy checks of its training dataset's ``meta/limt.json`` (``dataset_meta``: LeRobot's metadata,
    with ``root``; datasets without limt.json pass): a dataset converted from CALVIN's *validation* split is
    refused unless ``policy_config.allow_validation_data`` (its episodes are the paper's evaluation data), and
    the rewards computed inside the policy take the geometry the dataset's rewards were computed with."""
    root = getattr(dataset_meta, "root", None)
    meta = read_limt_meta(Path(root)) if root is not None else None
    if not meta:
        return
    source = meta.get("source") or {}
    split = source.get("calvin_split") or (source.get("source") or {}).get("calvin_split")
    if split == "validation" and not getattr(policy_config, "allow_validation_data", False):
        raise BadInputError(f"{root}: converted from CALVIN's validation split ({source.get('path') or 'see meta/limt.json'}); "
                            f"{who} refuses to train on evaluation data. Pass --policy.allow_validation_data=true if "
                            "that is what you want.")
    geometry = meta.get("reward_geometry")
    if geometry and hasattr(policy_config, "reward_geometry") and policy_config.reward_geometry != geometry:
        import logging

        logging.getLogger(__name__).info("%s: the dataset's rewards use the %s geometry; the policy's do too "
                                         "(reward_geometry %s -> %s)", who, geometry, policy_config.reward_geometry,
                                         geometry)
        policy_config.reward_geometry = get_geometry(geometry).name


def json_default(x):
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x)}")


def task_names_of(root: Path) -> tuple[str, ...]:
    """The task-name table a dataset's ``observation.task_id`` indexes (its limt.json, else ALL_TASKS)."""
    meta = read_limt_meta(root)
    return tuple(meta["task_names"]) if meta and "task_names" in meta else ALL_TASKS


# ------------------------------------------------------------------------------------------------ reading
def data_files(root: Path) -> list[Path]:
    return sorted((Path(root) / "data").glob("*/*.parquet"))


def read_columns(root: Path, columns: list[str]) -> dict[str, np.ndarray]:
    """Non-image columns of all data files, concatenated in index order (pyarrow, no image decoding)."""
    import pyarrow.parquet as pq

    parts: dict[str, list[np.ndarray]] = {c: [] for c in columns}
    for f in data_files(root):
        table = pq.ParquetFile(f).read(columns=columns)
        for c in columns:
            col = table.column(c).combine_chunks()
            arr = col.to_numpy(zero_copy_only=False)
            if arr.dtype == object:  # list columns
                arr = np.stack(arr) if len(arr) else np.zeros((0,))
            parts[c].append(arr)
    out = {c: (np.concatenate(v) if v else np.zeros((0,))) for c, v in parts.items()}
    if "index" in out and len(out["index"]):
        order = np.argsort(out["index"], kind="stable")
        out = {c: v[order] for c, v in out.items()}
    return out


def load_meta(root: Path, repo_id: str | None = None):
    """LeRobot's own metadata object of a local dataset; never reaches for the Hub (a clear error instead)."""
    root = Path(root)
    if not (root / "meta" / "info.json").is_file():
        raise BadInputError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    quiet_libraries()
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    return LeRobotDatasetMetadata(repo_id or f"local/{root.name}", root=root)


@dataclass
class LightMeta:
    """info.json and the per-episode metadata of a dataset, read with json/pyarrow only (fast)."""

    root: Path
    info: dict
    episodes: list[dict]

    @property
    def features(self) -> dict:
        return self.info["features"]

    @property
    def total_episodes(self) -> int:
        return int(self.info["total_episodes"])

    @property
    def total_frames(self) -> int:
        return int(self.info["total_frames"])


EPISODE_COLUMNS = ["episode_index", "length", "tasks", "dataset_from_index", "dataset_to_index"]


def read_light_meta(root: Path) -> LightMeta:
    import pyarrow.parquet as pq

    root = Path(root)
    info_path = root / "meta" / "info.json"
    if not info_path.is_file():
        raise BadInputError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    try:
        info = json.loads(info_path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetToolError(f"{info_path}: not valid JSON ({exc})") from None
    rows: list[dict] = []
    for f in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        t = pq.ParquetFile(f).read(columns=EPISODE_COLUMNS).to_pylist()
        rows.extend(t)
    rows.sort(key=lambda r: r["episode_index"])
    return LightMeta(root, info, rows)


def episode_table(root: Path) -> list[dict]:
    """Per episode: index, length, instruction(s), task name (from observation.task_id), from/to index."""
    meta = read_light_meta(root)
    names = task_names_of(root)
    cols = read_columns(root, ["episode_index", TASK_ID_KEY, "index"])
    ep = cols["episode_index"].astype(np.int64)
    tid = cols[TASK_ID_KEY].astype(np.int64).reshape(-1)
    first: dict[int, int] = {}
    ids_per_ep: dict[int, set] = {}
    for e, t in zip(ep.tolist(), tid.tolist()):
        first.setdefault(e, t)
        ids_per_ep.setdefault(e, set()).add(t)
    rows = []
    for m in meta.episodes:
        e = int(m["episode_index"])
        t0 = first.get(e)
        rows.append({
            "episode_index": e,
            "length": int(m["length"]),
            "tasks": list(m["tasks"]),
            "task_name": names[t0] if t0 is not None and 0 <= t0 < len(names) else None,
            "task_ids": sorted(ids_per_ep.get(e, ())),
            "from": int(m["dataset_from_index"]),
            "to": int(m["dataset_to_index"]),
        })
    return rows


# ------------------------------------------------------------------------------------------------ validation
def validate_dataset(root: Path, *, expect_episodes: int | None = None, expect_frames: int | None = None,
                     require_limt: bool = True, full: bool = False, lerobot: bool = False) -> dict:
    """Check a written dataset without decoding every image; raises DatasetToolError on a problem.

    Checks: info.json and the episode metadata are readable; the contract's features are declared with
    their dtypes; the data files hold exactly the frames and episodes the metadata says, contiguous and in
    order; task ids are valid; one image decodes to the declared shape; ``meta/limt.json`` exists
    (``require_limt``). ``full`` also checks what LeRobot's loader needs beyond that (``_check_lerobot_meta``:
    the task table, the statistics, the episodes' file columns and files); ``lerobot`` also builds LeRobot's
    own metadata object (seconds of LeRobot import in a process that has not loaded it).
    Returns a summary dict (episodes, frames, image_size, kind).
    """
    import io

    import pyarrow.parquet as pq

    root = Path(root)
    try:
        meta = read_light_meta(root)
        if full:
            _check_lerobot_meta(root, meta)
        if lerobot:
            load_meta(root)
    except DatasetToolError:
        raise
    except Exception as exc:  # noqa: BLE001 - any failure to read metadata means an invalid dataset
        raise DatasetToolError(f"{root}: metadata does not load ({type(exc).__name__}: {exc})") from exc
    if meta.info.get("codebase_version") != "v3.0":
        raise DatasetToolError(f"{root}: codebase_version {meta.info.get('codebase_version')!r}, expected 'v3.0'")
    feats = meta.features
    want = contract_features(tuple(feats.get(IMAGE_KEY, {}).get("shape", (1, 1, 3))[:2]))
    for key, spec in want.items():
        if key not in feats:
            raise DatasetToolError(f"{root}: feature {key!r} missing (the data contract needs it)")
        if key == IMAGE_KEY:
            if feats[key]["dtype"] not in ("image", "video"):
                raise DatasetToolError(f"{root}: {key} has dtype {feats[key]['dtype']}")
        elif feats[key]["dtype"] != spec["dtype"] or tuple(feats[key]["shape"]) != tuple(spec["shape"]):
            raise DatasetToolError(f"{root}: {key} is {feats[key]['dtype']}{tuple(feats[key]['shape'])}, "
                                   f"expected {spec['dtype']}{tuple(spec['shape'])}")
    n_ep, n_fr = meta.total_episodes, meta.total_frames
    if expect_episodes is not None and n_ep != expect_episodes:
        raise DatasetToolError(f"{root}: {n_ep} episodes, expected {expect_episodes}")
    if expect_frames is not None and n_fr != expect_frames:
        raise DatasetToolError(f"{root}: {n_fr} frames, expected {expect_frames}")
    if len(meta.episodes) != n_ep or [m["episode_index"] for m in meta.episodes] != list(range(n_ep)):
        raise DatasetToolError(f"{root}: episode metadata lists {len(meta.episodes)} episodes, info.json {n_ep}")
    cols = read_columns(root, ["index", "episode_index", TASK_ID_KEY])
    if len(cols["index"]) != n_fr or not np.array_equal(cols["index"], np.arange(n_fr)):
        raise DatasetToolError(f"{root}: data files hold {len(cols['index'])} frames with gaps or duplicates; "
                               f"metadata says {n_fr}")
    lengths = np.bincount(cols["episode_index"].astype(np.int64), minlength=n_ep)
    if len(lengths) != n_ep:
        raise DatasetToolError(f"{root}: data files reference episodes beyond the {n_ep} in the metadata")
    for e, m in enumerate(meta.episodes):
        if int(m["length"]) != lengths[e] or int(m["dataset_to_index"]) - int(m["dataset_from_index"]) != lengths[e]:
            raise DatasetToolError(f"{root}: episode {e} has {lengths[e]} frames in the data, "
                                   f"{m['length']} in the metadata")
    names = task_names_of(root)
    tid = cols[TASK_ID_KEY].astype(np.int64).reshape(-1)
    if len(tid) and (tid.min() < 0 or tid.max() >= len(names)):
        raise DatasetToolError(f"{root}: observation.task_id outside [0, {len(names)})")
    image_hw = tuple(feats[IMAGE_KEY]["shape"][:2])
    if feats[IMAGE_KEY]["dtype"] == "image" and n_fr:
        from PIL import Image

        f0 = data_files(root)[0]
        cell = pq.ParquetFile(f0).read_row_group(0, columns=[IMAGE_KEY]).column(0)[0].as_py()
        img = np.asarray(Image.open(io.BytesIO(cell["bytes"])))
        if img.shape[:2] != image_hw:
            raise DatasetToolError(f"{root}: stored image is {img.shape}, features say {image_hw}")
    limt = read_limt_meta(root)
    if require_limt and limt is None:
        raise DatasetToolError(f"{root}: {LIMT_META} missing")
    return {"episodes": n_ep, "frames": n_fr, "image_size": list(image_hw), "kind": (limt or {}).get("kind")}


_EPISODE_FILE_COLUMNS = ("data/chunk_index", "data/file_index", "meta/episodes/chunk_index", "meta/episodes/file_index")


def _check_lerobot_meta(root: Path, meta: LightMeta) -> None:
    """What ``LeRobotDataset(repo_id, root=...)`` reads besides the data: the task table (indices 0..n-1,
    as many as info.json says, covering the data's task_index), ``meta/stats.json`` (every non-string
    feature with min/max/mean/std/count), and the episodes' file columns (every file they name exists)."""
    import pyarrow.parquet as pq

    tasks = read_tasks(root)
    if len(tasks) != int(meta.info.get("total_tasks", -1)):
        raise DatasetToolError(f"{root}: {len(tasks)} tasks in {TASKS_PATH}, "
                               f"info.json says {meta.info.get('total_tasks')}")
    ti = read_columns(root, ["task_index"])["task_index"]
    if len(ti) and (ti.min() < 0 or ti.max() >= len(tasks)):
        raise DatasetToolError(f"{root}: task_index outside the {len(tasks)} tasks of {TASKS_PATH}")
    stats = read_stats(root)
    if stats is None:
        raise DatasetToolError(f"{root}: {STATS_PATH} missing")
    for key, ft in meta.features.items():
        if ft["dtype"] in ("string", "language"):
            continue
        missing = [s for s in ("min", "max", "mean", "std", "count") if s not in stats.get(key, {})]
        if missing:
            raise DatasetToolError(f"{root}: {STATS_PATH} lacks {missing} of {key}")
    video_keys = [k for k, ft in meta.features.items() if ft["dtype"] == "video"]
    need = [*_EPISODE_FILE_COLUMNS, *(f"videos/{k}/{c}" for k in video_keys for c in ("chunk_index", "file_index"))]
    files = set()
    for f in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        names = pq.read_schema(f).names
        lacking = [c for c in need if c not in names]
        if lacking:
            raise DatasetToolError(f"{f}: episode metadata lacks the columns {lacking}")
        t = pq.ParquetFile(f).read(columns=need)
        cols = [t.column(c).to_pylist() for c in need]
        files.update((meta.info["data_path"].format(chunk_index=c, file_index=i)) for c, i in zip(cols[0], cols[1]))
        for j, k in enumerate(video_keys):
            files.update(meta.info["video_path"].format(video_key=k, chunk_index=c, file_index=i)
                         for c, i in zip(cols[4 + 2 * j], cols[5 + 2 * j]))
    absent = sorted(p for p in files if not (root / p).is_file())
    if absent:
        raise DatasetToolError(f"{root}: the episode metadata names files that do not exist: {absent[:3]}")


# ------------------------------------------------------------------------------------------------ atomic output
def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def temp_sibling(out: Path, tag: str) -> Path:
    """A fresh hidden sibling of ``out`` (``.NAME.TAG-PID``); stale ones of dead processes are removed."""
    out = Path(out).absolute()
    out.parent.mkdir(parents=True, exist_ok=True)
    for stale in out.parent.glob(f".{out.name}.{tag}-*"):
        with contextlib.suppress(ValueError):
            if not pid_alive(int(stale.name.rsplit("-", 1)[1])):
                shutil.rmtree(stale, ignore_errors=True)
    tmp = out.parent / f".{out.name}.{tag}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    return tmp


def check_output(out: Path, overwrite: bool, src: Path | None = None) -> Path:
    out = Path(out).absolute()
    if src is not None and Path(src).absolute() == out:
        raise BadInputError(f"--out {out} is the source itself; write to another directory")
    if out.exists() and not overwrite:
        raise OutputExistsError(f"{out} already exists; pass --overwrite to replace it (it is replaced only "
                                "once the new dataset is complete)")
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"{out} exists and is not a directory")
    return out


def publish(tmp: Path, out: Path, overwrite: bool) -> None:
    """Move a complete, validated dataset ``tmp`` to ``out`` (replacing it only with ``overwrite``)."""
    out = Path(out).absolute()
    if out.exists():
        if not overwrite:
            raise OutputExistsError(f"{out} appeared while writing; the new dataset is kept at {tmp}")
        trash = temp_sibling(out, "old")
        os.rename(out, trash)
        os.rename(tmp, out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.rename(tmp, out)


@contextlib.contextmanager
def atomic_dataset(out: Path, overwrite: bool, src: Path | None = None) -> Iterator[Path]:
    """``with atomic_dataset(out, overwrite) as tmp:`` write a dataset at ``tmp`` (not yet existing);
    it is renamed to ``out`` when the block ends without error and removed otherwise."""
    out = check_output(out, overwrite, src)
    tmp = temp_sibling(out, "tmp")
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    publish(tmp, out, overwrite)


def default_repo_id(out: Path) -> str:
    return f"local/{Path(out).name}"


@dataclass
class Summary:
    """What a command produced (returned by every tool function, printed by the CLI)."""

    out: str
    episodes: int
    frames: int
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"out": self.out, "episodes": self.episodes, "frames": self.frames, **self.extra}
