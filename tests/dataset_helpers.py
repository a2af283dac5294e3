"""Shared helpers of the dataset-tool tests (tests/test_dataset_*.py); not a test module."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

WINDOW = [i / 30 for i in range(8)]  # 8-frame windows at 30 fps


def load_dataset(root: Path, windows: bool = False):
    """Plain LeRobotDataset of a local dataset (optionally with 8-frame windows of image, state, action)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    delta = None
    if windows:
        delta = {
            "observation.images.static": WINDOW,
            "observation.state": WINDOW,
            "action": WINDOW,
            "next.reward": WINDOW,
        }
    return LeRobotDataset(f"local/{Path(root).name}", root=root, delta_timestamps=delta, video_backend="pyav")


def source_window(split_dir: Path, start: int, end: int) -> dict[str, np.ndarray]:
    """The raw arrays of frames start..end (inclusive) of a CALVIN-format split."""
    keys = ("rgb_static", "rel_actions", "robot_obs", "scene_obs")
    out = {k: [] for k in keys}
    for f in range(start, end + 1):
        with np.load(Path(split_dir) / f"episode_{f:07d}.npz") as z:
            for k in keys:
                out[k].append(z[k])
    return {k: np.stack(v) for k, v in out.items()}


def data_columns(root: Path, columns: list[str]) -> dict[str, np.ndarray]:
    from limt_lerobot.data import read_columns

    return read_columns(root, columns)


def tree_snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """{relative path: (size, mtime_ns)} of every file under root (to show a directory was not touched)."""
    root = Path(root)
    out = {}
    for dirpath, _, files in os.walk(root):
        for f in files:
            p = Path(dirpath) / f
            st = p.stat()
            out[str(p.relative_to(root))] = (st.st_size, st.st_mtime_ns)
    return out


def hidden_siblings(out: Path) -> list[str]:
    out = Path(out)
    return sorted(p.name for p in out.parent.glob(f".{out.name}.*"))
