"""The training dataset in memory, for ``--policy.cache_dataset=true``: windows served by frame index.

``lerobot-train`` decodes H + 1 PNG frames of every windowed key per sample and the policy re-tokenizes
them on every update; on 2 CPU cores that costs more than the update. With the cache, LeRobot's loader
reads one frame per sample (the config's delta indices are None) and the policy rebuilds each sample's
window from memory by its ``index``, padded at episode ends exactly as LeRobot pads (the edge frame
repeated, ``*_is_pad`` set). Tokens are cached per frame and reused while the tokenizer does not change.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from limt_lerobot.processing import resize_images

log = logging.getLogger(__name__)


class DatasetWindows:
    """Every frame of a LeRobot dataset's windowed keys, decoded once, and a per-frame token cache."""

    def __init__(self, root: str | Path, repo_id: str, image_key: str, keys: list[str], image_size: int,
                 horizon: int, chunk: int = 1024):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from tqdm.auto import tqdm

        ds = LeRobotDataset(repo_id, root=root, video_backend="pyav")
        if ds.meta.video_keys:
            raise ValueError(f"cache_dataset reads image frames stored in the dataset; {ds.meta.video_keys} are videos "
                             "(train without --policy.cache_dataset)")
        self.image_key, self.horizon = image_key, horizon
        self.keys = [k for k in keys if k in ds.hf_dataset.column_names]
        cols = ds.hf_dataset.select_columns([image_key, *self.keys, "index", "episode_index", "task_index"])
        images, data = [], {k: [] for k in [*self.keys, "index", "episode_index", "task_index"]}
        for a in tqdm(range(0, len(cols), chunk), desc="cache_dataset: decoding frames", leave=False):
            part = cols[a : a + chunk]
            img = torch.stack(part[image_key]).float()
            if img.max() > 1.5:
                img = img / 255.0
            img = resize_images(img, image_size)
            images.append((img.clamp(0, 1) * 255).round().to(torch.uint8))
            for k in data:
                data[k].append(torch.stack([torch.as_tensor(v) for v in part[k]]))
        self.images = torch.cat(images)  # (N, 3, S, S) uint8
        self.data = {k: torch.cat(v) for k, v in data.items()}
        index = self.data["index"].reshape(-1).long().numpy()
        self.row_of_index = np.full(int(index.max()) + 1, -1, np.int64)
        self.row_of_index[index] = np.arange(len(index))
        ep = self.data["episode_index"].reshape(-1).numpy()
        # each row's episode end (exclusive row), rows of an episode being contiguous as LeRobot stores them
        change = np.flatnonzero(np.diff(ep)) + 1
        bounds = np.concatenate([[0], change, [len(ep)]])
        self.episode_end = np.repeat(bounds[1:], np.diff(bounds))
        self.tasks = list(ds.meta.tasks.index)
        self.tokens: Tensor | None = None  # (N, K) long
        self.token_version = torch.full((len(index),), -1, dtype=torch.long)
        log.info("cache_dataset: %d frames of %s in memory (%.0f MB)", len(index), root,
                 self.images.numel() / 2**20)

    def __len__(self) -> int:
        return len(self.images)

    def rows(self, index: Tensor) -> tuple[np.ndarray, np.ndarray]:
        """(B,) frame indices -> (B, H + 1) dataset rows of their windows and (B, H + 1) padding mask."""
        idx = index.reshape(-1).long().cpu().numpy()
        if idx.max() >= len(self.row_of_index) or (self.row_of_index[idx] < 0).any():
            raise KeyError(f"cache_dataset: frame indices {idx.tolist()[:4]}... are not in the cached dataset; the batch "
                           "must come from the dataset the policy was built with")
        start = self.row_of_index[idx]
        raw = start[:, None] + np.arange(self.horizon + 1)[None]
        end = self.episode_end[start][:, None]
        return np.minimum(raw, end - 1), raw >= end

    def windows(self, index: Tensor, device) -> tuple[dict, np.ndarray]:
        """A LeRobot-style windowed batch (the keys LeRobot's loader would give, ``*_is_pad`` included) for the
        samples starting at frame ``index``, and its (B, H + 1) dataset rows."""
        rows, pad = self.rows(index)
        r = torch.as_tensor(rows)
        pad_t = torch.as_tensor(pad, device=device)
        batch = {self.image_key: (self.images[r].float() / 255.0).to(device), f"{self.image_key}_is_pad": pad_t}
        for k in self.keys:
            batch[k] = self.data[k][r].to(device)
            batch[f"{k}_is_pad"] = pad_t
        first = torch.as_tensor(rows[:, 0])
        batch["index"] = self.data["index"][first].reshape(-1).to(device)
        batch["task_index"] = self.data["task_index"][first].reshape(-1).to(device)
        batch["task"] = [self.tasks[int(t)] for t in batch["task_index"]]
        return batch, rows

    def tokens_for(self, rows: np.ndarray, version: int, tokenize, device, chunk: int = 512) -> Tensor:
        """(B, H + 1, K) tokens of the windows' frames under tokenizer ``version``. The first call under a version
        tokenizes every frame of the dataset (``tokenize(images, state)``, one pass); later ones read them back."""
        from tqdm.auto import tqdm

        r = torch.as_tensor(rows)
        stale = torch.nonzero(self.token_version != version).flatten() if bool((self.token_version[r] != version).any()) \
            else r[:0]
        for a in tqdm(range(0, len(stale), chunk), desc="cache_dataset: tokenizing frames", leave=False,
                      disable=len(stale) <= chunk):
            part = stale[a : a + chunk]
            tok = tokenize((self.images[part].float() / 255.0).to(device), self.data["observation.state"][part].float().to(device))
            if self.tokens is None:
                self.tokens = torch.zeros(len(self), tok.shape[-1], dtype=torch.long)
            self.tokens[part] = tok.cpu()
            self.token_version[part] = version
        return self.tokens[r].to(device)

