"""LIMT world model G: a GPT-2-style (pre-LN) causal transformer over observation tokens, instruction, action.

Sequence layout. One block of ``K + 2`` positions per time step t (K = image_tokens + proprio_tokens):

    [ w_t[slot 0] ... w_t[slot K-1],  l,  a_t ]

* ``w_t`` are the K observation tokens in *block order*. The public API (``compute_loss``, ``imagine``) takes
  tokens in the tokenizer's layout ``[image_1..image_Kx, proprio]``; with ``proprio_first=True`` (default) the
  block order is ``[proprio, image_1..image_Kx]``. Reason: the action position then predicts the next proprio
  token first (the token the action determines most directly) and every image token of ``w_{t+1}`` is
  conditioned on the predicted effector state. ``to_block_order`` / ``to_api_order`` convert.
* ``l`` is the instruction embedding (384-d MiniLM or an integer-id vector) through a linear projection. It sits
  after the observation so that the action position sees the instruction (rewards are task dependent), while
  the frame tokens of w_0 are instruction-free.
* ``a_t`` is the 7-d action through a linear projection (continuous actions, no discretisation).

Predictions. Position of slot j-1 predicts slot j of the same frame (j >= 1); the action position of step t
predicts slot 0 of ``w_{t+1}`` and the per-step quantities of step t: reward r_t, episode end d_t, and the
optional regressions of the next raw (normalised) proprioception and the next scene state. Frame 0's tokens are
never targets (the paper's loss sums over next frames only; imagination always starts from a real frame).

Context. The learned positional embedding covers ``context_steps`` blocks (default ``horizon + 1``): an
H-step imagined rollout from one real frame needs blocks w_0..w_H, and training windows of ``horizon + 1``
frames (the prototype's 9 x 19 tokens) use exactly those positions. Longer rollouts slide the window
(see ``limt_lerobot.models.imagination``).

Options beyond the paper (all off in ``WorldModelConfig()``, which is the paper's model):
``proprio_head_weight`` (next raw proprio regression), ``scene_head_dim``/``scene_head_weight`` (next scene
state), ``slot_embedding`` and ``copy_hint`` (learning speed for static tokens). On a synthetic token world
(tests/test_world_model.py, 300 steps, held-out accuracy on static tokens) the paper's layout learned to copy
static tokens in 1 of 3 seeds (0.53 / 0.53 / 0.997), slot embeddings in 2 of 3, ``copy_hint`` in 3 of 3
(0.99-0.996); a CPU config should turn ``copy_hint`` (and ``slot_embedding``) on.

KV cache. ``new_cache`` preallocates per-layer key/value tensors (the prototype measured this 2.4x faster than
growing with ``torch.cat``); ``forward_step`` appends any number of embedded positions and returns their
hidden states. ``embed_obs`` / ``embed_lang`` / ``embed_action`` build the inputs, ``token_logits`` and
``step_heads`` read the outputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = [
    "WorldModelOptions",
    "WorldModelConfig",
    "WorldModel",
    "WorldModelOutput",
    "StepHeads",
    "KVCache",
    "make_optimizer",
    "symlog",
    "symexp",
]

REWARD_TARGETS = ("raw", "symlog")


def symlog(x: torch.Tensor) -> torch.Tensor:
    """sign(x) log(1 + |x|): compresses large magnitudes, near identity around 0."""
    return torch.sign(x) * torch.log1p(x.abs())


def symexp(x: torch.Tensor) -> torch.Tensor:
    """The inverse of :func:`symlog`."""
    return torch.sign(x) * torch.expm1(x.abs())


@dataclass
class WorldModelOptions:
    """The world-model options a LIMT config exposes (``--policy.world_model.*``); defaults are the paper's
    (appendix, World Model table). ``WorldModelConfig`` adds the shapes and the fixed internals."""

    embed_dim: int = 512
    num_layers: int = 10
    num_heads: int = 4
    reward_target: str = "raw"
    """What the reward head regresses: ``raw`` r_t (the paper) or ``symlog`` sign(r) log(1 + |r|), decoded with
    its inverse wherever rewards are read, so that relabeled far-goal rewards (large negative distance terms)
    do not dominate the loss (departure, docs/departures.md). ``reward_mse`` is reported in reward units."""
    slot_embedding: bool = False
    """Option (not in the paper): add a learned per-slot embedding (K+2 vectors shared by all steps) to the
    learned absolute positions, so "same slot one step ago" is easy to attend to."""
    copy_hint: bool = False
    """Option (not in the paper): add to each position that predicts slot j of frame t an embedding of the
    token in slot j of frame t-1 (separate hint tables). Most image tokens are static between frames; with the
    hint, copying them needs no attention circuit and capacity goes to what changes. Hints never reach across
    the window start (the first block of a window gets none), so cached and recomputed windows agree."""
    proprio_head_weight: float = 0.0
    """Weight of a regression head predicting the next raw (normalised) proprioception from the action
    position; 0 = no head (the paper decodes the proprio token instead; departure, docs/departures.md)."""
    proprio_head_position_only: bool = False
    """Weight only the first three (position) dimensions of the proprio regression (sets
    ``proprio_loss_dim_weights``; departure, docs/departures.md)."""
    batch_size: int = 128
    """Windows per world-model update (the paper: 128): the first this-many windows of a training batch."""
    learning_rate: float = 2e-5


@dataclass
class WorldModelConfig(WorldModelOptions):
    """The world-model module's spec: the options, the shapes (a LIMT policy sets them from its features and
    parts, ``LIMTConfig.world_model_config``) and the fixed internals (the paper's values unless noted)."""

    vocab_size: int = 512
    """N, image codebook size."""
    proprio_vocab_size: int | None = None
    """Proprio codebook size (separate codebook); None = ``vocab_size`` (the paper's)."""
    image_tokens: int = 16
    proprio_tokens: int = 1
    action_dim: int = 7
    lang_dim: int = 384
    horizon: int = 8
    """H, imagination horizon and the paper's context window in steps."""
    context_steps: int | None = None
    """Blocks covered by the positional embedding; None = ``horizon + 1`` (see module docstring)."""
    embed_dropout: float = 0.1
    resid_dropout: float = 0.1
    attn_dropout: float = 0.1
    head_layers: int = 3
    """Linear layers in each MLP head (the last one is the output layer)."""
    reward_loss_weight: float = 10.0
    """rho: weight of the reward MSE."""
    end_head: bool = True
    """Predict episode end d_t (2-way CE at the action position)."""
    end_loss_weight: float = 1.0
    proprio_first: bool = True
    """Block order [proprio, image...] (True) or the tokenizer's [image..., proprio] (False)."""
    proprio_dim: int = 7
    proprio_loss_dim_weights: tuple[float, ...] | None = None
    """Per-dimension weights of the proprio regression (normalised to sum 1), e.g. (1,1,1,0.1,0.1,0.1,0.1) to
    emphasise position; None = uniform. The loss is ``proprio_head_weight * sum_d w_d mse_d / sum_d w_d``."""
    scene_head_dim: int = 0
    """Dimension of the optional next-scene-state regression (24 for CALVIN's scene_obs); 0 = no head. With
    it, rewards can be computed from predicted state through the task registry instead of the reward head."""
    scene_head_weight: float = 0.0
    weight_decay: float = 1e-4
    max_grad_norm: float = 10.0

    def __post_init__(self) -> None:
        if self.proprio_vocab_size is None:
            self.proprio_vocab_size = self.vocab_size
        if self.context_steps is None:
            self.context_steps = self.horizon + 1
        positive = [
            "vocab_size",
            "proprio_vocab_size",
            "image_tokens",
            "action_dim",
            "lang_dim",
            "horizon",
            "embed_dim",
            "num_layers",
            "num_heads",
            "head_layers",
        ]
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"WorldModelConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.reward_target not in REWARD_TARGETS:
            raise ValueError(f"reward_target must be one of {REWARD_TARGETS}, got {self.reward_target!r}")
        if self.proprio_tokens < 0:
            raise ValueError(f"WorldModelConfig.proprio_tokens must be >= 0, got {self.proprio_tokens}")
        if self.context_steps < 2:
            raise ValueError(
                f"WorldModelConfig.context_steps must be >= 2 (current and next frame), "
                f"got {self.context_steps}"
            )
        if self.embed_dim % self.num_heads:
            raise ValueError(f"embed_dim {self.embed_dim} must be divisible by num_heads {self.num_heads}")
        if self.proprio_head_position_only:
            self.proprio_loss_dim_weights = (1.0, 1.0, 1.0) + (0.0,) * (self.proprio_dim - 3)
        if self.proprio_loss_dim_weights is not None:
            w = tuple(float(x) for x in self.proprio_loss_dim_weights)
            if len(w) != self.proprio_dim or min(w) < 0 or sum(w) <= 0:
                raise ValueError(
                    f"proprio_loss_dim_weights must be {self.proprio_dim} non-negative values with a "
                    f"positive sum, got {self.proprio_loss_dim_weights}"
                )
            self.proprio_loss_dim_weights = w
        if self.scene_head_weight > 0 and self.scene_head_dim <= 0:
            raise ValueError("scene_head_weight > 0 needs scene_head_dim > 0 (24 for CALVIN's scene_obs)")

    @property
    def tokens_per_frame(self) -> int:
        """K."""
        return self.image_tokens + self.proprio_tokens

    @property
    def block_size(self) -> int:
        """K + 2 positions per step."""
        return self.tokens_per_frame + 2

    @property
    def max_positions(self) -> int:
        return self.context_steps * self.block_size

    @property
    def has_proprio_head(self) -> bool:
        return self.proprio_head_weight > 0

    @property
    def has_scene_head(self) -> bool:
        return self.scene_head_dim > 0 and self.scene_head_weight > 0

    def block_permutation(self) -> list[int]:
        """perm with ``block[..., j] = api[..., perm[j]]``."""
        img = list(range(self.image_tokens))
        pro = list(range(self.image_tokens, self.tokens_per_frame))
        return pro + img if self.proprio_first else img + pro


@dataclass
class WorldModelOutput:
    """Teacher-forced forward pass over T steps (block order)."""

    hidden: torch.Tensor
    """(B, T, K+2, D) final hidden states."""
    token_logits_image: torch.Tensor
    """(B, T-1, K_x, N) logits of the image slots of frames 1..T-1 (block order of image slots)."""
    token_logits_proprio: torch.Tensor | None
    """(B, T-1, K_p, N_p) logits of the proprio slots of frames 1..T-1, or None without proprio tokens."""
    rewards: torch.Tensor
    """(B, T) predicted r_t in reward units."""
    rewards_raw: torch.Tensor
    """(B, T) the reward head's output in the space of ``config.reward_target``."""
    end_logits: torch.Tensor | None
    """(B, T, 2)."""
    proprio: torch.Tensor | None
    """(B, T, proprio_dim) predicted next raw proprio."""
    scene: torch.Tensor | None
    """(B, T, scene_head_dim) predicted next scene state."""


@dataclass
class StepHeads:
    """Per-step predictions read at one action position."""

    reward: torch.Tensor
    """(B,) predicted r_t in reward units."""
    reward_raw: torch.Tensor
    """(B,) the head's output in the space of ``reward_target`` (what the loss compares)."""
    end_logits: torch.Tensor | None
    """(B, 2)"""
    proprio: torch.Tensor | None
    """(B, proprio_dim)"""
    scene: torch.Tensor | None
    """(B, scene_head_dim)"""


@dataclass
class KVCache:
    """Preallocated keys/values for all layers: ``k``, ``v`` are (L, B, heads, capacity, head_dim)."""

    k: torch.Tensor
    v: torch.Tensor
    length: int = 0

    @property
    def capacity(self) -> int:
        return self.k.shape[3]

    @property
    def batch_size(self) -> int:
        return self.k.shape[1]

    def reset(self) -> None:
        self.length = 0


def _mlp_head(dim: int, out_dim: int, layers: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    for _ in range(layers - 1):
        mods += [nn.Linear(dim, dim), nn.GELU()]
    mods.append(nn.Linear(dim, out_dim))
    return nn.Sequential(*mods)


class _SelfAttention(nn.Module):
    def __init__(self, cfg: WorldModelConfig):
        super().__init__()
        self.num_heads = cfg.num_heads
        self.qkv = nn.Linear(cfg.embed_dim, 3 * cfg.embed_dim)
        self.proj = nn.Linear(cfg.embed_dim, cfg.embed_dim)
        self.attn_dropout = cfg.attn_dropout
        self.resid_drop = nn.Dropout(cfg.resid_dropout)

    def forward(self, x: torch.Tensor, cache: KVCache | None = None, layer: int = 0) -> torch.Tensor:
        b, n, d = x.shape
        h = self.num_heads
        q, k, v = self.qkv(x).view(b, n, 3, h, d // h).permute(2, 0, 3, 1, 4)
        mask = None
        causal = True
        if cache is not None:
            start = cache.length
            cache.k[layer, :, :, start : start + n] = k
            cache.v[layer, :, :, start : start + n] = v
            k = cache.k[layer, :, :, : start + n]
            v = cache.v[layer, :, :, : start + n]
            if n == 1:
                causal = False
            elif start > 0:
                causal = False
                keys = torch.arange(start + n, device=x.device)
                mask = keys[None, :] <= (start + torch.arange(n, device=x.device))[:, None]
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, is_causal=causal, dropout_p=self.attn_dropout if self.training else 0.0
        )
        y = y.transpose(1, 2).reshape(b, n, d)
        return self.resid_drop(self.proj(y))


class _Block(nn.Module):
    def __init__(self, cfg: WorldModelConfig):
        super().__init__()
        d = cfg.embed_dim
        self.ln1 = nn.LayerNorm(d)
        self.attn = _SelfAttention(cfg)
        self.ln2 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(
            nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d), nn.Dropout(cfg.resid_dropout)
        )

    def forward(self, x: torch.Tensor, cache: KVCache | None = None, layer: int = 0) -> torch.Tensor:
        x = x + self.attn(self.ln1(x), cache, layer)
        return x + self.mlp(self.ln2(x))


class WorldModel(nn.Module):
    """Language-conditioned token world model. See the module docstring for the sequence layout."""

    def __init__(self, config: WorldModelConfig | None = None):
        super().__init__()
        cfg = config or WorldModelConfig()
        self.config = cfg
        d = cfg.embed_dim
        k = cfg.tokens_per_frame
        perm = cfg.block_permutation()
        self.register_buffer("_perm", torch.tensor(perm, dtype=torch.long), persistent=False)
        self.register_buffer("_inv_perm", torch.argsort(torch.tensor(perm)), persistent=False)
        slot_is_proprio = torch.tensor([p >= cfg.image_tokens for p in perm], dtype=torch.bool)
        self.register_buffer("_slot_is_proprio", slot_is_proprio, persistent=False)
        self._image_slots = [j for j in range(k) if not bool(slot_is_proprio[j])]
        self._proprio_slots = [j for j in range(k) if bool(slot_is_proprio[j])]

        self.image_embedding = nn.Embedding(cfg.vocab_size, d)
        self.proprio_embedding = nn.Embedding(cfg.proprio_vocab_size, d) if cfg.proprio_tokens else None
        self.lang_proj = nn.Linear(cfg.lang_dim, d)
        self.action_proj = nn.Linear(cfg.action_dim, d)
        self.pos_embedding = nn.Parameter(torch.zeros(cfg.max_positions, d))
        self.slot_pos_embedding = nn.Parameter(torch.zeros(cfg.block_size, d)) if cfg.slot_embedding else None
        self.image_hint = nn.Embedding(cfg.vocab_size, d) if cfg.copy_hint else None
        self.proprio_hint = (
            nn.Embedding(cfg.proprio_vocab_size, d) if cfg.copy_hint and cfg.proprio_tokens else None
        )
        self.embed_drop = nn.Dropout(cfg.embed_dropout)
        self.blocks = nn.ModuleList(_Block(cfg) for _ in range(cfg.num_layers))
        self.ln_f = nn.LayerNorm(d)

        self.image_head = _mlp_head(d, cfg.vocab_size, cfg.head_layers)
        self.proprio_token_head = (
            _mlp_head(d, cfg.proprio_vocab_size, cfg.head_layers) if cfg.proprio_tokens else None
        )
        self.reward_head = _mlp_head(d, 1, cfg.head_layers)
        self.end_head = _mlp_head(d, 2, cfg.head_layers) if cfg.end_head else None
        self.proprio_head = _mlp_head(d, cfg.proprio_dim, cfg.head_layers) if cfg.has_proprio_head else None
        self.scene_head = _mlp_head(d, cfg.scene_head_dim, cfg.head_layers) if cfg.has_scene_head else None
        if cfg.proprio_loss_dim_weights is not None:
            w = torch.tensor(cfg.proprio_loss_dim_weights)
        else:
            w = torch.ones(cfg.proprio_dim)
        self.register_buffer("_proprio_dim_w", w / w.sum(), persistent=False)
        self._init_weights()

    def _init_weights(self) -> None:
        # GPT-2 initialisation; residual output projections scaled by 1/sqrt(2L).
        for m in self.modules():
            if isinstance(m, (nn.Linear, nn.Embedding)):
                nn.init.normal_(m.weight, std=0.02)
                if isinstance(m, nn.Linear) and m.bias is not None:
                    nn.init.zeros_(m.bias)
        nn.init.normal_(self.pos_embedding, std=0.02)
        if self.slot_pos_embedding is not None:
            nn.init.normal_(self.slot_pos_embedding, std=0.02)
        scale = 0.02 / math.sqrt(2 * self.config.num_layers)
        for blk in self.blocks:
            nn.init.normal_(blk.attn.proj.weight, std=scale)
            nn.init.normal_(blk.mlp[2].weight, std=scale)

    # ----------------------------------------------------------------------------------------- layout helpers
    def to_block_order(self, tokens: torch.Tensor) -> torch.Tensor:
        """(..., K) tokenizer layout -> block order."""
        return tokens[..., self._perm]

    def to_api_order(self, tokens: torch.Tensor) -> torch.Tensor:
        """(..., K) block order -> tokenizer layout."""
        return tokens[..., self._inv_perm]

    def slot_is_proprio(self, slot: int) -> bool:
        return bool(self._slot_is_proprio[slot])

    # ----------------------------------------------------------------------------------------- embeddings
    def _lookup(
        self,
        tokens: torch.Tensor,
        slots: slice,
        image_table: nn.Embedding,
        proprio_table: nn.Embedding | None,
    ) -> torch.Tensor:
        """tokens (..., n) of block-order slots ``slots`` -> (..., n, D) from the table of each slot's type."""
        is_p = self._slot_is_proprio[slots]
        img = image_table(tokens.clamp(0, self.config.vocab_size - 1))
        if proprio_table is None or not bool(is_p.any()):
            return img
        pro = proprio_table(tokens.clamp(0, self.config.proprio_vocab_size - 1))
        return torch.where(is_p[:, None], pro, img)

    def _hint(self, prev_frame: torch.Tensor | None, first: int, n: int) -> torch.Tensor | None:
        """Copy hints for positions of slots first..first+n-1: the previous frame's token of the *next* slot."""
        if self.image_hint is None or prev_frame is None:
            return None
        k = self.config.tokens_per_frame
        last = min(first + n, k - 1)  # slot K-1 predicts nothing (the instruction follows)
        if last <= first:
            return None
        h = self._lookup(
            prev_frame[..., first + 1 : last + 1],
            slice(first + 1, last + 1),
            self.image_hint,
            self.proprio_hint,
        )
        if last < first + n:
            h = torch.cat([h, h.new_zeros(*h.shape[:-2], first + n - last, h.shape[-1])], dim=-2)
        return h

    def embed_obs(
        self, tokens: torch.Tensor, first_slot: int = 0, prev_frame: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Block-order tokens of consecutive slots ``first_slot..`` -> embeddings.

        tokens: (..., n) long with n + first_slot <= K; prev_frame: (..., K) block-order tokens of the previous
        frame for the copy hints (None at the first frame of a window). Returns (..., n, D)."""
        n = tokens.shape[-1]
        k = self.config.tokens_per_frame
        if first_slot < 0 or first_slot + n > k:
            raise ValueError(f"slots {first_slot}..{first_slot + n - 1} are outside a frame of K={k} tokens")
        x = self._lookup(
            tokens, slice(first_slot, first_slot + n), self.image_embedding, self.proprio_embedding
        )
        hint = self._hint(prev_frame, first_slot, n)
        return x if hint is None else x + hint

    def embed_lang(self, lang: torch.Tensor) -> torch.Tensor:
        """(..., lang_dim) -> (..., 1, D)."""
        return self.lang_proj(lang).unsqueeze(-2)

    def embed_action(self, action: torch.Tensor, frame: torch.Tensor | None = None) -> torch.Tensor:
        """(..., action_dim) -> (..., 1, D). ``frame`` (..., K): this step's block-order tokens, whose slot 0 is
        the copy hint for the next frame's slot 0 (used only with ``copy_hint``)."""
        x = self.action_proj(action).unsqueeze(-2)
        if self.image_hint is not None:
            if frame is None:
                raise ValueError("copy_hint needs the current frame's tokens at the action position")
            x = x + self._lookup(frame[..., :1], slice(0, 1), self.image_hint, self.proprio_hint)
        return x

    def embed_blocks(self, tokens: torch.Tensor, actions: torch.Tensor, lang: torch.Tensor) -> torch.Tensor:
        """Full blocks without positions. tokens (B, T, K) block order, actions (B, T, A), lang (B, T, L).

        Returns (B, T*(K+2), D)."""
        b, t, k = tokens.shape
        obs = self.embed_obs(tokens)
        if t > 1:
            hint = self._hint(tokens[:, :-1], 0, k)
            if hint is not None:
                obs = torch.cat([obs[:, :1], obs[:, 1:] + hint], dim=1)
        x = torch.cat([obs, self.embed_lang(lang), self.embed_action(actions, tokens)], dim=2)
        return x.reshape(b, t * self.config.block_size, -1)

    # ----------------------------------------------------------------------------------------- transformer
    def _positions(self, start: int, n: int) -> torch.Tensor:
        pos = self.pos_embedding[start : start + n]
        if self.slot_pos_embedding is None:
            return pos
        slots = torch.arange(start, start + n, device=pos.device) % self.config.block_size
        return pos + self.slot_pos_embedding[slots]

    def transformer(self, x: torch.Tensor) -> torch.Tensor:
        """Causal pass over embeddings starting at position 0, no cache. x (B, n, D) -> hidden (B, n, D)."""
        n = x.shape[1]
        if n > self.config.max_positions:
            raise ValueError(
                f"sequence of {n} positions exceeds max_positions={self.config.max_positions} "
                f"(context_steps={self.config.context_steps} x {self.config.block_size})"
            )
        x = self.embed_drop(x + self._positions(0, n))
        for blk in self.blocks:
            x = blk(x)
        return self.ln_f(x)

    def new_cache(self, batch_size: int, capacity: int | None = None) -> KVCache:
        """Preallocated KV cache for ``batch_size`` sequences (capacity defaults to max_positions)."""
        cfg = self.config
        cap = capacity or cfg.max_positions
        p = self.pos_embedding
        shape = (cfg.num_layers, batch_size, cfg.num_heads, cap, cfg.embed_dim // cfg.num_heads)
        return KVCache(
            torch.empty(shape, device=p.device, dtype=p.dtype),
            torch.empty(shape, device=p.device, dtype=p.dtype),
        )

    def forward_step(self, cache: KVCache, x: torch.Tensor) -> torch.Tensor:
        """Append embedded positions to the cache. x (B, n, D) -> hidden (B, n, D) of those positions."""
        n = x.shape[1]
        start = cache.length
        if start + n > min(cache.capacity, self.config.max_positions):
            raise ValueError(
                f"KV cache overflow: {start} + {n} positions > capacity "
                f"{min(cache.capacity, self.config.max_positions)}; slide the window first"
            )
        if x.shape[0] != cache.batch_size:
            raise ValueError(f"batch {x.shape[0]} does not match the cache's batch {cache.batch_size}")
        x = self.embed_drop(x + self._positions(start, n))
        for i, blk in enumerate(self.blocks):
            x = blk(x, cache, i)
        cache.length = start + n
        return self.ln_f(x)

    # ----------------------------------------------------------------------------------------- heads
    def token_logits(self, hidden: torch.Tensor, slot: int) -> torch.Tensor:
        """Logits for block-order slot ``slot`` read from the hidden state that predicts it. (..., D) -> (..., N)."""
        if self.slot_is_proprio(slot):
            return self.proprio_token_head(hidden)
        return self.image_head(hidden)

    def step_heads(self, hidden: torch.Tensor) -> StepHeads:
        """Per-step heads at action positions. hidden (..., D)."""
        raw = self.reward_head(hidden).squeeze(-1)
        return StepHeads(
            reward=symexp(raw) if self.config.reward_target == "symlog" else raw,
            reward_raw=raw,
            end_logits=self.end_head(hidden) if self.end_head is not None else None,
            proprio=self.proprio_head(hidden) if self.proprio_head is not None else None,
            scene=self.scene_head(hidden) if self.scene_head is not None else None,
        )

    def forward(self, tokens: torch.Tensor, actions: torch.Tensor, lang: torch.Tensor) -> WorldModelOutput:
        """Teacher-forced pass. tokens (B, T, K) long in *block order*, actions (B, T, A), lang (B, T, L)."""
        cfg = self.config
        b, t, k = tokens.shape
        h = self.transformer(self.embed_blocks(tokens, actions, lang)).view(b, t, cfg.block_size, -1)
        act_h = h[:, :, k + 1]
        # Predictor of slot 0 of frame t+1 is the action position of step t; of slot j>0 the slot j-1 position.
        pred = torch.cat([act_h[:, :-1, None], h[:, 1:, : k - 1]], dim=2)
        logits_img = self.image_head(pred[:, :, self._image_slots])
        logits_pro = (
            self.proprio_token_head(pred[:, :, self._proprio_slots])
            if self.proprio_token_head is not None
            else None
        )
        heads = self.step_heads(act_h)
        return WorldModelOutput(
            hidden=h,
            token_logits_image=logits_img,
            token_logits_proprio=logits_pro,
            rewards=heads.reward,
            rewards_raw=heads.reward_raw,
            end_logits=heads.end_logits,
            proprio=heads.proprio,
            scene=heads.scene,
        )

    # ----------------------------------------------------------------------------------------- loss
    def _check_inputs(self, tokens, actions, lang, rewards, ends, mask):
        cfg = self.config
        if tokens.dim() != 3 or tokens.shape[2] != cfg.tokens_per_frame:
            raise ValueError(f"tokens must be (B, T, K={cfg.tokens_per_frame}), got {tuple(tokens.shape)}")
        if tokens.dtype not in (torch.long, torch.int32, torch.int64):
            raise ValueError(f"tokens must be integer ids, got dtype {tokens.dtype}")
        b, t, _ = tokens.shape
        if t > cfg.context_steps:
            raise ValueError(f"T={t} steps exceeds context_steps={cfg.context_steps}; sample shorter windows")
        img = tokens[..., : cfg.image_tokens]
        if img.numel() and (int(img.min()) < 0 or int(img.max()) >= cfg.vocab_size):
            raise ValueError(
                f"image token ids must be in [0, {cfg.vocab_size}), got range "
                f"[{int(img.min())}, {int(img.max())}]"
            )
        pro = tokens[..., cfg.image_tokens :]
        if pro.numel() and (int(pro.min()) < 0 or int(pro.max()) >= cfg.proprio_vocab_size):
            raise ValueError(
                f"proprio token ids must be in [0, {cfg.proprio_vocab_size}), got range "
                f"[{int(pro.min())}, {int(pro.max())}]"
            )
        if actions.shape != (b, t, cfg.action_dim):
            raise ValueError(
                f"actions must be (B, T, {cfg.action_dim}) = {(b, t, cfg.action_dim)}, "
                f"got {tuple(actions.shape)}"
            )
        if lang.shape not in ((b, cfg.lang_dim), (b, t, cfg.lang_dim)):
            raise ValueError(
                f"lang must be (B, {cfg.lang_dim}) or (B, T, {cfg.lang_dim}), got {tuple(lang.shape)}"
            )
        if rewards.shape != (b, t):
            raise ValueError(f"rewards must be (B, T) = {(b, t)}, got {tuple(rewards.shape)}")
        if ends is not None and ends.shape != (b, t):
            raise ValueError(f"ends must be (B, T) = {(b, t)}, got {tuple(ends.shape)}")
        if mask is not None:
            if mask.shape != (b, t):
                raise ValueError(f"mask must be (B, T) = {(b, t)}, got {tuple(mask.shape)}")
            m = mask.bool()
            if t > 1 and bool((m[:, 1:] & ~m[:, :-1]).any()):
                raise ValueError(
                    "mask must mark a prefix of valid steps per sequence (pad at the end): a valid "
                    "step after padding would attend to padded positions"
                )

    def compute_loss(
        self,
        tokens: torch.Tensor,
        actions: torch.Tensor,
        lang: torch.Tensor,
        rewards: torch.Tensor,
        ends: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        proprio_next: torch.Tensor | None = None,
        scene_next: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """L_G of the paper plus the optional regressions.

        tokens (B, T, K) long in the tokenizer's layout; actions (B, T, A); lang (B, L) or (B, T, L);
        rewards (B, T) r_t of the transition t -> t+1; ends (B, T) bool d_t (None: no end loss);
        mask (B, T) bool valid steps, a prefix per row (None: all valid);
        proprio_next (B, T, P) raw normalised proprio of frame t+1, NaN where unknown;
        scene_next (B, T, S) scene state of frame t+1, NaN where unknown.

        Returns (loss, metrics). Metrics: token_ce / token_acc over all target tokens (frames 1..T-1),
        image_ce, proprio_token_ce, copy_acc (accuracy of copying the previous frame's token, the baseline),
        changed_frac, changed_acc / static_acc (model accuracy where the target differs from / equals the
        previous frame's token; the copy baseline scores 0 / 1 there by construction), reward_mse, end_ce,
        proprio_mse (unweighted, all dims), scene_mse.
        """
        cfg = self.config
        self._check_inputs(tokens, actions, lang, rewards, ends, mask)
        b, t, k = tokens.shape
        tokens = tokens.long()
        if lang.dim() == 2:
            lang = lang[:, None].expand(b, t, cfg.lang_dim)
        valid = torch.ones(b, t, dtype=torch.bool, device=tokens.device) if mask is None else mask.bool()
        tok = self.to_block_order(tokens)
        out = self(tok, actions.to(self.pos_embedding.dtype), lang.to(self.pos_embedding.dtype))
        metrics: dict[str, float] = {}
        zero = out.rewards.sum() * 0.0

        # Next-frame tokens (frames 1..T-1).
        loss = zero
        if t > 1:
            target = tok[:, 1:]
            tv = valid[:, 1:, None].expand(b, t - 1, k)
            ce = torch.zeros(b, t - 1, k, dtype=out.rewards.dtype, device=tok.device)
            hit = torch.zeros(b, t - 1, k, dtype=torch.bool, device=tok.device)
            li = out.token_logits_image
            ce[:, :, self._image_slots] = F.cross_entropy(
                li.flatten(0, 2), target[:, :, self._image_slots].flatten(), reduction="none"
            ).view(li.shape[:3])
            hit[:, :, self._image_slots] = li.argmax(-1) == target[:, :, self._image_slots]
            if out.token_logits_proprio is not None:
                lp = out.token_logits_proprio
                ce[:, :, self._proprio_slots] = F.cross_entropy(
                    lp.flatten(0, 2), target[:, :, self._proprio_slots].flatten(), reduction="none"
                ).view(lp.shape[:3])
                hit[:, :, self._proprio_slots] = lp.argmax(-1) == target[:, :, self._proprio_slots]
            n_tok = tv.sum().clamp(min=1)
            token_ce = (ce * tv).sum() / n_tok
            loss = loss + token_ce
            changed = (target != tok[:, :-1]) & tv
            static = (~changed) & tv
            is_p = self._slot_is_proprio[None, None, :].expand_as(tv)
            metrics.update(
                token_ce=token_ce.item(),
                token_acc=((hit & tv).sum() / n_tok).item(),
                image_ce=((ce * (tv & ~is_p)).sum() / (tv & ~is_p).sum().clamp(min=1)).item(),
                proprio_token_ce=((ce * (tv & is_p)).sum() / (tv & is_p).sum().clamp(min=1)).item(),
                copy_acc=(static.sum() / n_tok).item(),
                changed_frac=(changed.sum() / n_tok).item(),
                changed_acc=((hit & changed).sum() / changed.sum().clamp(min=1)).item(),
                static_acc=((hit & static).sum() / static.sum().clamp(min=1)).item(),
            )

        vf = valid.to(out.rewards.dtype)
        n_steps = vf.sum().clamp(min=1)
        rewards = rewards.to(out.rewards.dtype)
        reward_mse = (((out.rewards - rewards) ** 2) * vf).sum() / n_steps
        if cfg.reward_target == "symlog":
            fit = (((out.rewards_raw - symlog(rewards)) ** 2) * vf).sum() / n_steps
            metrics["reward_symlog_mse"] = fit.item()
        else:
            fit = reward_mse
        loss = loss + cfg.reward_loss_weight * fit
        metrics["reward_mse"] = reward_mse.item()

        if out.end_logits is not None and ends is not None:
            end_ce = (
                F.cross_entropy(out.end_logits.flatten(0, 1), ends.long().flatten(), reduction="none").view(
                    b, t
                )
                * vf
            ).sum() / n_steps
            loss = loss + cfg.end_loss_weight * end_ce
            metrics["end_ce"] = end_ce.item()

        if out.proprio is not None and proprio_next is not None:
            mse_d, sq = self._masked_regression(out.proprio, proprio_next, valid, "proprio_next")
            loss = loss + cfg.proprio_head_weight * (mse_d * self._proprio_dim_w).sum()
            metrics["proprio_mse"] = sq.item()
            if cfg.proprio_dim >= 3:
                metrics["proprio_pos_mse"] = mse_d[:3].mean().item()
        if out.scene is not None and scene_next is not None:
            mse_d, sq = self._masked_regression(out.scene, scene_next, valid, "scene_next")
            loss = loss + cfg.scene_head_weight * mse_d.mean()
            metrics["scene_mse"] = sq.item()
        metrics["loss"] = loss.item()
        return loss, metrics

    @staticmethod
    def _masked_regression(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, name: str):
        """Per-dimension MSE over valid, non-NaN entries. Returns ((dims,), scalar mean over all entries)."""
        if target.shape != pred.shape:
            raise ValueError(f"{name} must be {tuple(pred.shape)}, got {tuple(target.shape)}")
        target = target.to(pred.dtype)
        ok = valid[..., None] & ~torch.isnan(target)
        err = torch.where(ok, pred - torch.nan_to_num(target), torch.zeros_like(pred)) ** 2
        okf = ok.to(pred.dtype)
        per_dim = err.sum((0, 1)) / okf.sum((0, 1)).clamp(min=1)
        return per_dim, err.sum() / okf.sum().clamp(min=1)


def make_optimizer(
    model: WorldModel,
    lr: float | None = None,
    weight_decay: float | None = None,
    betas: tuple[float, float] = (0.9, 0.999),
) -> torch.optim.Optimizer:
    """AdamW with weight decay on Linear weights only (not embeddings, positions, LayerNorm, biases).

    Defaults come from the model's config (paper: lr 2e-5, weight decay 1e-4, Adam betas 0.9/0.999)."""
    cfg = model.config
    decay, no_decay = [], []
    for mod in model.modules():
        for name, p in mod.named_parameters(recurse=False):
            (decay if isinstance(mod, nn.Linear) and name == "weight" else no_decay).append(p)
    groups = [
        {"params": decay, "weight_decay": cfg.weight_decay if weight_decay is None else weight_decay},
        {"params": no_decay, "weight_decay": 0.0},
    ]
    return torch.optim.AdamW(groups, lr=cfg.learning_rate if lr is None else lr, betas=betas)
