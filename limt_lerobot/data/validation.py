"""Checking a written dataset (``validate_dataset``): what the data contract and LeRobot's loader need of it,
without decoding every image."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from limt_lerobot.data.contract import LIMT_META, contract_features, read_limt_meta, task_names_of
from limt_lerobot.data.errors import DatasetToolError
from limt_lerobot.data.keys import IMAGE_KEY, TASK_ID_KEY
from limt_lerobot.data.readers import LightMeta, data_files, load_meta, read_columns, read_light_meta
from limt_lerobot.data.schema import STATS_PATH, TASKS_PATH, read_tasks
from limt_lerobot.data.stats import read_stats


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
        raise DatasetToolError(f"{root}: codebase_version {meta.info.get('codebase_version')!r}, "
                               "expected 'v3.0'")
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
        raise DatasetToolError(f"{root}: episode metadata lists {len(meta.episodes)} episodes, "
                               f"info.json {n_ep}")
    cols = read_columns(root, ["index", "episode_index", TASK_ID_KEY])
    if len(cols["index"]) != n_fr or not np.array_equal(cols["index"], np.arange(n_fr)):
        raise DatasetToolError(f"{root}: data files hold {len(cols['index'])} frames with gaps or "
                               f"duplicates; metadata says {n_fr}")
    lengths = np.bincount(cols["episode_index"].astype(np.int64), minlength=n_ep)
    if len(lengths) != n_ep:
        raise DatasetToolError(f"{root}: data files reference episodes beyond the {n_ep} in the metadata")
    for e, m in enumerate(meta.episodes):
        span = int(m["dataset_to_index"]) - int(m["dataset_from_index"])
        if int(m["length"]) != lengths[e] or span != lengths[e]:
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


_EPISODE_FILE_COLUMNS = ("data/chunk_index", "data/file_index", "meta/episodes/chunk_index",
                         "meta/episodes/file_index")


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
    need = [*_EPISODE_FILE_COLUMNS,
            *(f"videos/{k}/{c}" for k in video_keys for c in ("chunk_index", "file_index"))]
    files = set()
    for f in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        names = pq.read_schema(f).names
        lacking = [c for c in need if c not in names]
        if lacking:
            raise DatasetToolError(f"{f}: episode metadata lacks the columns {lacking}")
        t = pq.ParquetFile(f).read(columns=need)
        cols = [t.column(c).to_pylist() for c in need]
        files.update(meta.info["data_path"].format(chunk_index=c, file_index=i)
                     for c, i in zip(cols[0], cols[1]))
        for j, k in enumerate(video_keys):
            files.update(meta.info["video_path"].format(video_key=k, chunk_index=c, file_index=i)
                         for c, i in zip(cols[4 + 2 * j], cols[5 + 2 * j]))
    absent = sorted(p for p in files if not (root / p).is_file())
    if absent:
        raise DatasetToolError(f"{root}: the episode metadata names files that do not exist: {absent[:3]}")

