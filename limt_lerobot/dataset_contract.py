"""What every dataset the project writes has in common (the dataset tools and the online buffer): the data contract, episode building, ``meta/limt.json``,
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
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from limt_lerobot import scene as S
from limt_lerobot.rewards import reward_np
from limt_lerobot.tasks import ALL_TASKS, get_task

FPS = S.CONTROL_HZ  # 30
IMAGE_KEY = "observation.images.static"
TASK_ID_KEY = "observation.task_id"
LIMT_META = "meta/limt.json"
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
                   segment_start: np.ndarray | None = None, annotated: bool = False) -> dict[str, np.ndarray]:
    """Rewards, success and done of one episode from its stored states (see the module docstring).

    robot_obs (T, 15) or (T, 7), scene_obs (T, 24), task_ids (T,) -> dict of (T,) arrays
    ``next.reward`` float32, ``next.success`` bool, ``next.done`` bool.
    """
    proprio = np.asarray(robot_obs, np.float32)[:, : S.PROPRIO_DIM]
    scene = np.asarray(scene_obs, np.float32)
    task_ids = np.asarray(task_ids, np.int64).reshape(-1)
    T = proprio.shape[0]
    nxt_p = np.concatenate([proprio[1:], proprio[-1:]])
    nxt_s = np.concatenate([scene[1:], scene[-1:]])
    reward = reward_np(task_ids, nxt_p, nxt_s, scene).astype(np.float32)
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


def episode_frames(ep: EpisodeData) -> Iterator[dict[str, Any]]:
    """Frames of ``ep`` in the exact form ``LeRobotDataset.add_frame`` wants."""
    T = len(ep)
    if not (ep.images.shape[0] == ep.scene_obs.shape[0] == ep.actions.shape[0] == T == len(ep.task_names) == len(ep.instructions)):
        raise ValueError("episode arrays have different lengths")
    tids = np.asarray([ALL_TASKS.index(get_task(n).name) for n in ep.task_names], np.int64)
    robot_obs = np.asarray(ep.robot_obs, np.float32)
    scene = np.asarray(ep.scene_obs, np.float32)
    actions = binarize_gripper(ep.actions)
    labels = compute_labels(robot_obs, scene, tids, ep.segment_start, ep.annotated)
    for t in range(T):
        yield {
            IMAGE_KEY: ep.images[t],
            "observation.state": robot_obs[t, : S.PROPRIO_DIM].copy(),
            "observation.robot_obs": robot_obs[t],
            "observation.scene_state": scene[t],
            TASK_ID_KEY: tids[t : t + 1],
            "action": actions[t],
            "next.reward": labels["next.reward"][t : t + 1],
            "next.done": labels["next.done"][t : t + 1],
            "next.success": labels["next.success"][t : t + 1],
            "task": ep.instructions[t],
        }


def quiet_libraries() -> None:
    """Silence per-episode progress bars and chatter of ``datasets``/LeRobot (our own tqdm bar reports)."""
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


class EpisodeWriter:
    """A LeRobot v3 dataset being written at ``root`` through LeRobot's own writer."""

    def __init__(self, root: Path, repo_id: str, image_hw: tuple[int, int], video: bool = False,
                 image_writer_threads: int = 0):
        quiet_libraries()
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        use_batched_image_embedding()

        self.root = Path(root)
        self.ds = LeRobotDataset.create(
            repo_id, fps=FPS, features=contract_features(image_hw, video), root=self.root, robot_type="franka_panda",
            use_videos=video, image_writer_threads=image_writer_threads, video_backend=VIDEO_BACKEND,
        )
        self.episodes = 0
        self.frames = 0

    def add_episode(self, ep: EpisodeData) -> int:
        for frame in episode_frames(ep):
            self.ds.add_frame(frame)
        self.ds.save_episode()
        self.episodes += 1
        self.frames += len(ep)
        return len(ep)

    def finalize(self) -> None:
        self.ds.finalize()
        # drop the writer now: its __del__ at interpreter shutdown prints a spurious AttributeError
        self.ds.writer = None
        self.ds = None

    def abort(self) -> None:
        with contextlib.suppress(Exception):
            if self.ds is not None:
                self.ds.finalize()
        self.ds = None


# ------------------------------------------------------------------------------------------------ limt.json
def write_limt_meta(root: Path, kind: str, source: dict, image_hw: tuple[int, int], **extra) -> dict:
    """Write ``meta/limt.json`` (the project's own metadata, beside LeRobot's ``meta/info.json``)."""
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
        table = pq.read_table(f, columns=columns)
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
        t = pq.read_table(f, columns=EPISODE_COLUMNS).to_pylist()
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
                     require_limt: bool = True, full: bool = False) -> dict:
    """Check a written dataset without decoding every image; raises DatasetToolError on a problem.

    Checks: info.json and the episode metadata are readable; the contract's features are declared with
    their dtypes; the data files hold exactly the frames and episodes the metadata says, contiguous and in
    order; task ids are valid; one image decodes to the declared shape; ``meta/limt.json`` exists
    (``require_limt``). ``full`` also loads LeRobot's own metadata object (tasks, stats).
    Returns a summary dict (episodes, frames, image_size, kind).
    """
    import io

    import pyarrow.parquet as pq

    root = Path(root)
    try:
        meta = read_light_meta(root)
        if full:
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
