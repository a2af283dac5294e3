"""A LeRobot dataset held in memory, served the way ``LeRobotDataset.__getitem__`` serves it, a batch at a time.

On 2 CPU cores decoding PNG frames costs more than a LIMT update: ``lerobot-train --policy.cache_dataset=true``
and the online phase's sampler read windows from here instead. Every frame is decoded once (image columns kept
as uint8, returned as float in [0, 1] like LeRobot's ``hf_transform_to_torch``); a window of offsets
``d`` from row ``r`` reads rows ``clamp(r + d)`` inside the row's episode and flags the others in
``{key}_is_pad``, exactly as LeRobot's reader does. ``FRAME_ID_KEY`` names each window frame's row, so a
consumer can cache per-frame work (LIMT's tokens) across batches.
"""

from __future__ import annotations

import logging

import numpy as np
import torch
from torch import Tensor

from limt_lerobot.data.keys import FRAME_ID_KEY

log = logging.getLogger(__name__)

_LANGUAGE_COLUMNS = ("task",)


class FrameMemory:
    """Every row of a LeRobot dataset (a whole one, image frames, not videos) decoded once.

    Args:
        dataset: a ``LeRobotDataset``.
        columns: the columns to keep (default: all of them); ``index``, ``episode_index`` and ``task_index`` are
            always kept.
        image_size: resize image columns to this square size when decoding (None: as stored).
        chunk: rows decoded per pass.
    """

    def __init__(
        self,
        dataset,
        columns: list[str] | None = None,
        image_size: int | None = None,
        chunk: int = 1024,
        progress: bool = True,
    ):
        from tqdm.auto import tqdm

        meta = dataset.meta
        if meta.video_keys:
            raise ValueError(
                f"frames in memory read image frames stored in the dataset; {meta.video_keys} of "
                f"{meta.root} are videos"
            )
        if getattr(dataset, "episodes", None) is not None:
            raise ValueError(
                "FrameMemory reads whole datasets; make an episode subset with `limt-dataset filter`"
            )
        hf = dataset.hf_dataset
        names = [c for c in hf.column_names if c not in _LANGUAGE_COLUMNS]
        keep = names if columns is None else [c for c in columns if c in names]
        for c in ("index", "episode_index", "task_index"):
            if c not in keep:
                keep.append(c)
        self.image_keys = [k for k in keep if k in meta.camera_keys]
        cols = hf.select_columns(keep)
        parts: dict[str, list[Tensor]] = {k: [] for k in keep}
        for a in tqdm(
            range(0, len(cols), chunk),
            desc=f"decoding frames of {meta.root.name}",
            leave=False,
            disable=not progress or len(cols) <= chunk,
        ):
            part = cols[a : a + chunk]
            for k in keep:
                if k in self.image_keys:
                    img = torch.stack(part[k]).float()
                    if img.max() > 1.5:
                        img = img / 255.0
                    if image_size is not None and img.shape[-1] != image_size:
                        from limt_lerobot.data.processing import resize_images

                        img = resize_images(img, image_size).clamp(0, 1)
                    parts[k].append((img * 255).round().to(torch.uint8))
                else:
                    parts[k].append(torch.stack([torch.as_tensor(v) for v in part[k]]))
        self.data = {k: torch.cat(v) for k, v in parts.items()}
        n = len(self.data["index"])
        ep = self.data["episode_index"].reshape(-1).numpy()
        # each row's episode bounds [start, end), the rows of an episode being contiguous as LeRobot stores them
        change = np.flatnonzero(np.diff(ep)) + 1
        bounds = np.concatenate([[0], change, [n]])
        self.episode_start = np.repeat(bounds[:-1], np.diff(bounds))
        self.episode_end = np.repeat(bounds[1:], np.diff(bounds))
        index = self.data["index"].reshape(-1).long().numpy()
        self.row_of_index = np.full(int(index.max()) + 1 if n else 0, -1, np.int64)
        self.row_of_index[index] = np.arange(n)
        self.tasks = list(meta.tasks.index)
        self.delta_indices: dict[str, list[int]] | None = None
        if getattr(dataset, "delta_timestamps", None):
            from lerobot.datasets.feature_utils import get_delta_indices

            self.delta_indices = get_delta_indices(dataset.delta_timestamps, dataset.fps)
        log.info(
            "%d frames of %s in memory (%.0f MB of images)",
            n,
            meta.root,
            sum(self.data[k].numel() for k in self.image_keys) / 2**20,
        )

    def __len__(self) -> int:
        return len(self.data["index"])

    @property
    def keys(self) -> list[str]:
        return list(self.data)

    def rows_of(self, index: Tensor | np.ndarray) -> np.ndarray:
        """Dataset frame indices (the ``index`` column) -> rows; a KeyError names indices not held here."""
        idx = np.asarray(
            index.reshape(-1).long().cpu() if torch.is_tensor(index) else index, np.int64
        ).reshape(-1)
        if len(idx) and (
            idx.max() >= len(self.row_of_index) or idx.min() < 0 or (self.row_of_index[idx] < 0).any()
        ):
            raise KeyError(
                f"frame indices {idx.tolist()[:4]}... are not in the dataset held in memory; the batch must "
                "come from that dataset"
            )
        return self.row_of_index[idx]

    def window_rows(self, rows: np.ndarray, offsets: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """(B,) rows and offsets -> (B, T) rows read (clamped to each row's episode) and (B, T) padding flags."""
        raw = rows[:, None] + np.asarray(offsets, np.int64)[None]
        start, end = self.episode_start[rows][:, None], self.episode_end[rows][:, None]
        return np.clip(raw, start, end - 1), (raw < start) | (raw >= end)

    def _column(self, key: str, rows: np.ndarray) -> Tensor:
        v = self.data[key][torch.as_tensor(rows)]
        return v.float() / 255.0 if key in self.image_keys else v

    def batch(
        self, rows: np.ndarray, delta_indices: dict[str, list[int]] | None = None, id_offset: int = 0
    ) -> dict:
        """The collated items of ``rows`` as ``dataset[row]`` gives them (``delta_indices``: default the dataset's),
        with ``FRAME_ID_KEY`` (B, T) when some key is windowed: the rows of the windowed camera (else of a
        windowed key), plus ``id_offset``."""
        rows = np.asarray(rows, np.int64).reshape(-1)
        delta = self.delta_indices if delta_indices is None else delta_indices
        out = {k: self._column(k, rows) for k in self.data}
        frame_rows = None
        for key, offsets in (delta or {}).items():
            if key not in self.data:
                continue
            win, pad = self.window_rows(rows, offsets)
            out[key] = self._column(key, win)
            out[f"{key}_is_pad"] = torch.as_tensor(pad)
            if frame_rows is None or key in self.image_keys:
                frame_rows = win
        if frame_rows is not None:
            out[FRAME_ID_KEY] = torch.as_tensor(frame_rows + id_offset)
        out["task"] = [self.tasks[int(t)] for t in out["task_index"].reshape(-1)]
        return out


def concat_batches(parts: list[tuple[dict, np.ndarray]], size: int) -> dict:
    """Batches of several sources -> one batch of ``size`` samples; ``parts`` holds (batch, positions): where
    each of its samples goes. Keys missing from some part are dropped (sources may differ in extra columns)."""
    parts = [(b, np.asarray(p, np.int64)) for b, p in parts if len(p)]
    if len(parts) == 1 and np.array_equal(parts[0][1], np.arange(size)):
        return parts[0][0]
    keys = [k for k in parts[0][0] if all(k in b for b, _ in parts[1:])]
    order = np.argsort(np.concatenate([p for _, p in parts]), kind="stable")
    out: dict = {}
    for k in keys:
        vals = [b[k] for b, _ in parts]
        if isinstance(vals[0], Tensor):
            out[k] = torch.cat(vals)[torch.as_tensor(order)]
        else:
            flat = [x for v in vals for x in v]
            out[k] = [flat[i] for i in order]
    return out
