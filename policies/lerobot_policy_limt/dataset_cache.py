"""The training data in memory, for ``--policy.cache_dataset=true``: windows by frame index, tokens by frame id.

``lerobot-train`` decodes H + 1 PNG frames of every windowed key per sample and the policy re-tokenizes
them on every update; on 2 CPU cores that costs more than the update. With the cache, LeRobot's loader
reads one frame per sample (the config's delta indices are None) and the policy rebuilds each sample's
window from memory by its ``index`` (``limt_lerobot.data.frame_memory``: padded at episode ends exactly as LeRobot
pads). Batches that name their frames (``FRAME_ID_KEY``: these windows, and the online sampler's) get their
tokens from a per-frame cache, reused while the tokenizer does not change.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from limt_lerobot.data.frame_memory import FRAME_ID_KEY, FrameMemory
from limt_lerobot.data.keys import ACTION_KEY, IMITATE_KEY, REWARD_KEY, STATE_KEY, TASK_ID_KEY


class DatasetWindows:
    """A LeRobot dataset's windowed keys in memory; ``windows(index)`` is lerobot-train's windowed batch."""

    def __init__(
        self, root: str | Path, repo_id: str, image_key: str, keys: list[str], image_size: int, horizon: int
    ):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        ds = LeRobotDataset(repo_id, root=root, video_backend="pyav")
        if ds.meta.video_keys:
            raise ValueError(
                f"cache_dataset reads image frames stored in the dataset; {ds.meta.video_keys} are videos "
                "(train without --policy.cache_dataset)"
            )
        required = [image_key, *(k for k in keys if k in (STATE_KEY, ACTION_KEY))]
        missing = [k for k in required if k not in ds.meta.features]
        if missing:
            raise ValueError(
                f"cache_dataset reads the dataset's own feature names, and {root} has no {missing} "
                f"(its features: {sorted(ds.meta.features)}). A --rename_map renames the loader's batches, not "
                "the stored columns: name the dataset's own keys in the policy, or train without "
                "--policy.cache_dataset"
            )
        self.image_key = image_key
        self.memory = FrameMemory(ds, [image_key, *keys], image_size=image_size)
        self.delta = {k: list(range(horizon + 1)) for k in self.memory.keys if k == image_key or k in keys}

    def __len__(self) -> int:
        return len(self.memory)

    def windows(self, index: Tensor, device) -> dict:
        """A LeRobot-style windowed batch (the keys LeRobot's loader would give, ``*_is_pad`` included, and
        ``FRAME_ID_KEY``) for the samples starting at frame ``index``."""
        batch = self.memory.batch(self.memory.rows_of(index), self.delta)
        return {k: v.to(device) if isinstance(v, Tensor) else v for k, v in batch.items()}


def training_windows(meta, spec, image_size: int, horizon: int) -> DatasetWindows:
    """The keys a training batch carries (camera, state, action, reward, task id, stored imitate flags, the scene
    state where the policy reads one), in windows of ``horizon`` + 1 frames."""
    keys = [STATE_KEY, ACTION_KEY, REWARD_KEY, TASK_ID_KEY, IMITATE_KEY] + (
        [spec.scene_key] if spec.scene_key else []
    )
    return DatasetWindows(meta.root, meta.repo_id, spec.image_key, keys, image_size, horizon)


def cached_windows(
    cache: DatasetWindows | None, batch: dict, meta, open_cache
) -> tuple[DatasetWindows, dict]:
    """``cache_dataset``: the windows of ``batch``'s samples (by their ``index``) from ``cache``, opened with
    ``open_cache(meta)`` on first use. Returns (cache, windows); errors say what lerobot-train must provide."""
    if "index" not in batch:
        raise KeyError(
            "cache_dataset reads each sample's window by its frame index: the batch has no 'index' "
            "(LeRobot datasets provide it)"
        )
    if cache is None:
        if meta is None or getattr(meta, "root", None) is None:
            raise ValueError(
                "cache_dataset needs the training dataset's metadata (lerobot-train passes it to the "
                "policy); call policy.attach_dataset(meta) first"
            )
        cache = open_cache(meta)
    return cache, cache.windows(batch["index"], batch["index"].device)


class TokenCache:
    """Tokens per frame id under a tokenizer version. A frame is read back only if its id was tokenized under the
    current version from the same pixels and state (a checksum is kept per id, so ids reused for other frames
    are tokenized again); the others are tokenized from the batch that names them."""

    def __init__(self):
        self.tokens: Tensor | None = None  # (N, K) long
        self.version = torch.zeros(0, dtype=torch.long)
        self.checksum = torch.zeros(0, dtype=torch.float64)

    def _grow(self, n: int, k: int) -> None:
        if self.tokens is not None and len(self.tokens) >= n:
            return
        size = max(n, 2 * (0 if self.tokens is None else len(self.tokens)))
        tokens = torch.zeros(size, k, dtype=torch.long)
        version = torch.full((size,), -1, dtype=torch.long)
        checksum = torch.zeros(size, dtype=torch.float64)
        if self.tokens is not None:
            m = len(self.tokens)
            tokens[:m], version[:m], checksum[:m] = self.tokens, self.version, self.checksum
        self.tokens, self.version, self.checksum = tokens, version, checksum

    def tokens_for(self, ids: Tensor, version: int, images: Tensor, state: Tensor, tokenize) -> Tensor:
        """(B, T, K) tokens of the frames ``ids`` (B, T), whose images (B, T, 3, S, S) and state (B, T, P) the batch
        holds; ``tokenize(images, state)`` computes the missing ones."""
        flat = ids.reshape(-1).long().cpu()
        sums = (images.flatten(2).double().sum(-1) + state.double().sum(-1)).reshape(-1).cpu()
        if self.tokens is not None and len(flat) and int(flat.max()) < len(self.tokens):
            hit = (self.version[flat] == version) & (self.checksum[flat] == sums)
        else:
            hit = torch.zeros(len(flat), dtype=torch.bool)
        if not bool(hit.all()):
            miss = (~hit).nonzero().flatten()
            uniq, first = np.unique(flat[miss].numpy(), return_index=True)
            pos = miss[torch.as_tensor(first)]
            tok = tokenize(
                images.flatten(0, 1)[pos.to(images.device)], state.flatten(0, 1)[pos.to(state.device)]
            )
            self._grow(int(flat.max()) + 1, tok.shape[-1])
            u = torch.as_tensor(uniq)
            self.tokens[u], self.version[u], self.checksum[u] = tok.cpu(), version, sums[pos]
            hit = (self.version[flat] == version) & (self.checksum[flat] == sums)
            if not bool(hit.all()):  # one id, two different frames in this batch: tokenize them all
                return tokenize(images.flatten(0, 1), state.flatten(0, 1)).reshape(*ids.shape, -1)
        return self.tokens[flat].reshape(*ids.shape, -1).to(images.device)


__all__ = ["DatasetWindows", "TokenCache", "FRAME_ID_KEY"]
