"""Reading a LeRobot v3 dataset without LeRobot where that is enough (json and pyarrow: fast, no image
decoding), and LeRobot's own metadata object where it is needed (``load_meta``)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from limt_lerobot.data.contract import task_names_of
from limt_lerobot.data.errors import BadInputError, DatasetToolError
from limt_lerobot.data.keys import IMITATE_KEY, TASK_ID_KEY
from limt_lerobot.data.libraries import quiet_libraries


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


class ImitateFlags:
    """A dataset's per-frame ``limt.imitate`` (``record-play --random_segments``: False on random actions), looked
    up by frame index. LeRobot's converters drop batch keys they do not know, so the policies' preprocessor step
    ``limt_dataset_windows`` reads the flags of a lerobot-train batch's frames here, by the ``index`` it keeps."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self._flags: np.ndarray | None = None

    @staticmethod
    def of(meta) -> "ImitateFlags | None":
        """The flags of a dataset (LeRobot's metadata, or anything with ``features`` and ``root``) that stores
        them, else None."""
        if meta is None or IMITATE_KEY not in (getattr(meta, "features", None) or {}):
            return None
        return ImitateFlags(meta.root)

    def frames(self, index) -> np.ndarray:
        """Frame indices (any shape) -> their flags (same shape); indices past the end read the last frame (they
        are padding, which every consumer masks apart)."""
        if self._flags is None:
            cols = read_columns(self.root, ["index", IMITATE_KEY])
            self._flags = cols[IMITATE_KEY].reshape(-1).astype(bool)
        idx = np.asarray(index, np.int64)
        return self._flags[np.clip(idx, 0, len(self._flags) - 1)]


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

