"""Tokens per frame, for batches that name their frames (``FRAME_ID_KEY``: the windows the preprocessor builds from
the dataset in memory with ``cache_dataset``, and the online sampler's): a frozen tokenizer need not tokenize a
frame twice.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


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


__all__ = ["TokenCache"]
