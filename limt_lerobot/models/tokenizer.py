"""The paper's discrete autoencoder: images and proprioception -> K = K_x + 1 tokens from two codebooks.

Structure (paper §Tokenizer and Table "Tokenizer hyperparameters", VQGAN-style as in IRIS): a conv encoder
with ``len(ch_mult)`` levels of ``num_res_blocks`` residual blocks, self-attention at the listed
resolutions and a downsampling between levels (64x64 -> 4x4 with 5 levels, so K_x = 16), a middle
block (res-attn-res), and a mirrored decoder. The 7-d proprioception goes through one affine layer to one
latent vector and back through one affine layer. Both latents are quantised to their nearest codebook
entry (Euclidean), with a straight-through gradient.

Loss (paper eq. L_A): L1 on images + MSE on proprio + codebook/commitment terms + perceptual (LPIPS).
Options beyond the paper (all off in the paper config) are documented on :class:`TokenizerConfig`.
Two choices of this implementation: GroupNorm uses at most 32 groups and at least 2 channels per group
(64 channels -> 32 groups as in IRIS; tiny widths avoid instance norm, which erased colours in a measured
8-channel run), and the last conv of each residual branch and each attention output start at zero.

Token ids: image tokens and the proprio token each lie in [0, vocab_size) of their own codebook; a world
model that shares one embedding table must offset the proprio ids itself.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "TokenizerOptions",
    "TokenizerConfig",
    "Tokenizer",
    "TokenizerEncoderOutput",
    "TokenizerDecoderOutput",
    "codebook_usage",
    "codebook_perplexity",
]


@dataclass
class TokenizerOptions:
    """The tokenizer options a LIMT config exposes (``--policy.tokenizer.*``); defaults are the paper's (Table
    "Tokenizer hyperparameters"). ``TokenizerConfig`` adds the shapes and the fixed internals."""

    vocab_size: int = 512
    """N: entries in each codebook (image and proprio)."""
    embed_dim: int = 512
    """d_enc: dimension of latents and codebook vectors."""
    channels: int = 64
    """Base convolution width; level i has ``channels * ch_mult[i]`` channels."""
    ch_mult: tuple[int, ...] = (1, 1, 1, 1, 1)
    """One entry per encoder/decoder level; there are len-1 downsamplings, so 64x64 -> 4x4 with 5 levels."""
    num_res_blocks: int = 2
    """Residual blocks per level (encoder and decoder)."""
    attn_resolutions: tuple[int, ...] = (8, 16)
    """Feature-map sizes at which each residual block is followed by self-attention."""
    perceptual_weight: float = 1.0
    """Weight of the LPIPS term; it only applies when ``compute_loss`` is given an LPIPS module."""
    foreground_weight: float = 1.0
    """Weight of the L1 on pixels that differ from the static background (see ``set_background``); 1 is
    plain L1 (paper; departure, docs/departures.md). Values != 1 require ``set_background`` before training."""
    background_residual: bool = False
    """Code each frame relative to the static background (``set_background``): the encoder reads image -
    background and the decoder paints colour and alpha over the background (paper: off, the image itself).
    The static desk then costs neither codes nor decoder capacity; the moving parts get both."""
    dead_code_reinit: bool = False
    """Re-initialise codes whose usage EMA falls below ``dead_code_threshold`` from recent encoder outputs,
    after the first training step and then every ``reinit_every`` steps (paper: off; departure, docs/departures.md)."""
    learning_rate: float = 1e-4
    """Adam learning rate of the tokenizer (paper: 1e-4)."""
    batch_size: int = 64
    """Frames per tokenizer update, drawn from the valid frames of a training batch (paper: 64)."""
    perceptual_every: int = 1
    """Compute the LPIPS term every n-th tokenizer update (1 = every update, the paper; CPU economy above)."""

    def __post_init__(self) -> None:
        self.ch_mult = tuple(int(m) for m in self.ch_mult)
        self.attn_resolutions = tuple(int(r) for r in self.attn_resolutions)

    def to_spec(self) -> str:
        """The spec (``TokenizerConfig.to_spec``) of the tokenizer these options build, with the shapes its owner
        gave them (``LIMTConfig`` does, from its features; ``tokenizer_spec_of`` is the way to ask)."""
        shapes = getattr(self, "shapes", None)
        if shapes is None:
            raise ValueError(
                "these tokenizer options carry no shapes: ask their LIMTConfig's tokenizer_config"
            )
        return TokenizerConfig(**dataclasses.asdict(self), **shapes).to_spec()


@dataclass
class TokenizerConfig(TokenizerOptions):
    """The tokenizer module's spec: the options, the shapes (``image_size``, ``proprio_dim``: a LIMT policy sets
    them from its features, ``LIMTConfig.tokenizer_config``) and the fixed internals at the values every shipped
    config uses."""

    image_size: int = 64
    """Input height = width."""
    image_channels: int = 3
    proprio_dim: int = 7
    """Proprioception size: TCP position (3), euler (3), gripper width (1), already normalised."""
    dropout: float = 0.0
    commitment_beta: float = 1.0
    """Weight of ``||z - sg(q)||^2`` (the paper weighs both codebook terms 1; VQ-VAE used 0.25)."""
    perceptual_subbatch: int | None = None
    """Compute LPIPS on the first this-many images of a batch only (LPIPS dominates CPU cost). None: all."""
    proprio_weight: float = 1.0
    """Weight of the proprio MSE (paper: 1)."""
    foreground_threshold: float = 0.05
    """A pixel is foreground when some channel differs from the background by more than this ([0, 1] scale)."""
    reinit_every: int = 50
    """Training steps (calls of ``compute_loss`` in train mode) between dead-code checks."""
    dead_code_threshold: float = 0.01
    """A code is dead when its EMA of assignments per step is below this (about: used less than once per
    1/threshold steps). A re-initialised code that stays unused until the next check is drawn again."""
    usage_decay: float = 0.99
    """EMA decay of per-code usage counts."""
    reinit_pool_size: int = 4096
    """Recent encoder outputs kept (per codebook) to draw re-initialised codes from."""

    def __post_init__(self) -> None:
        self.ch_mult = tuple(int(m) for m in self.ch_mult)
        self.attn_resolutions = tuple(int(r) for r in self.attn_resolutions)
        down = 2 ** (len(self.ch_mult) - 1)
        if not self.ch_mult:
            raise ValueError("ch_mult needs at least one level")
        if self.image_size % down:
            raise ValueError(f"image_size {self.image_size} is not divisible by 2**(len(ch_mult)-1) = {down}")
        if self.vocab_size < 2 or self.embed_dim < 1 or self.channels < 1 or self.proprio_dim < 1:
            raise ValueError(
                f"invalid tokenizer sizes: vocab_size={self.vocab_size}, embed_dim={self.embed_dim}, "
                f"channels={self.channels}, proprio_dim={self.proprio_dim}"
            )
        if self.foreground_weight <= 0:
            raise ValueError(f"foreground_weight must be > 0, got {self.foreground_weight}")
        if self.reinit_every < 1:
            raise ValueError(f"reinit_every must be >= 1, got {self.reinit_every}")

    @property
    def latent_size(self) -> int:
        """h = w of the image latent grid."""
        return self.image_size // 2 ** (len(self.ch_mult) - 1)

    @property
    def num_image_tokens(self) -> int:
        return self.latent_size**2

    @property
    def num_tokens(self) -> int:
        """K = K_x + 1."""
        return self.num_image_tokens + 1

    def to_spec(self) -> str:
        """Every field as sorted JSON: how a frozen tokenizer's architecture travels in another config."""
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_spec(cls, spec: str) -> "TokenizerConfig":
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(spec).items()})


@dataclass
class TokenizerEncoderOutput:
    """Encoder output for B observations; K = K_x + 1 (image tokens row-major, then the proprio token)."""

    tokens: torch.Tensor
    """(B, K) long; image ids index the image codebook, the last id the proprio codebook, each in [0, N)."""
    z: torch.Tensor
    """(B, K, d_enc) continuous latents before quantisation."""
    z_q: torch.Tensor
    """(B, K, d_enc) quantised latents with a straight-through gradient to ``z`` (values = codebook vectors)."""

    @property
    def image_tokens(self) -> torch.Tensor:
        """(B, K_x)."""
        return self.tokens[:, :-1]

    @property
    def proprio_tokens(self) -> torch.Tensor:
        """(B, 1)."""
        return self.tokens[:, -1:]


class TokenizerDecoderOutput(NamedTuple):
    images: torch.Tensor
    """(B, 3, H, W), nominally [0, 1] (clamped by ``decode_tokens``)."""
    proprio: torch.Tensor
    """(B, proprio_dim), in the normalised space of the input."""


def codebook_usage(tokens: torch.Tensor, vocab_size: int) -> float:
    """Fraction of the ``vocab_size`` codes that occur in ``tokens`` (any shape)."""
    return torch.unique(tokens).numel() / float(vocab_size)


def codebook_perplexity(tokens: torch.Tensor, vocab_size: int) -> float:
    """exp(entropy) of the code histogram of ``tokens``: the effective number of codes in use."""
    counts = torch.bincount(tokens.reshape(-1), minlength=vocab_size).float()
    p = counts / counts.sum().clamp_min(1)
    return float(torch.exp(-(p * torch.log(p.clamp_min(1e-12))).sum()))


def _groups(channels: int) -> int:
    # At most 32 groups (IRIS/VQGAN: 64 channels -> 32) and at least 2 channels per group: one channel per
    # group is instance norm, which erases each image's absolute per-channel level (its colours).
    for g in range(min(32, channels // 2), 0, -1):
        if channels % g == 0:
            return g
    return 1


def _norm(channels: int) -> nn.GroupNorm:
    return nn.GroupNorm(_groups(channels), channels, eps=1e-6)


class ResBlock(nn.Module):
    """(B, C_in, h, w) -> (B, C_out, h, w): GN-SiLU-conv twice, plus a (1x1 if needed) skip."""

    def __init__(self, c_in: int, c_out: int, dropout: float = 0.0):
        super().__init__()
        self.body = nn.Sequential(
            _norm(c_in),
            nn.SiLU(),
            nn.Conv2d(c_in, c_out, 3, padding=1),
            _norm(c_out),
            nn.SiLU(),
            nn.Dropout(dropout),
            nn.Conv2d(c_out, c_out, 3, padding=1),
        )
        self.skip = nn.Identity() if c_in == c_out else nn.Conv2d(c_in, c_out, 1)
        nn.init.zeros_(self.body[-1].weight)  # start as the identity: deep narrow stacks train much faster
        nn.init.zeros_(self.body[-1].bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.skip(x) + self.body(x)


class SelfAttention2d(nn.Module):
    """Single-head self-attention over the h*w positions of a feature map, residual."""

    def __init__(self, channels: int):
        super().__init__()
        self.norm = _norm(channels)
        self.qkv = nn.Conv2d(channels, 3 * channels, 1)
        self.proj = nn.Conv2d(channels, channels, 1)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, c, h, w = x.shape
        q, k, v = (
            self.qkv(self.norm(x)).reshape(b, 3, c, h * w).transpose(-1, -2).unbind(1)
        )  # (B, hw, C) each
        out = F.scaled_dot_product_attention(q, k, v)
        return x + self.proj(out.transpose(-1, -2).reshape(b, c, h, w))


class _Level(nn.Module):
    def __init__(self, c_in: int, c_out: int, n_blocks: int, attn: bool, dropout: float):
        super().__init__()
        blocks: list[nn.Module] = []
        if n_blocks == 0 and c_in != c_out:
            blocks.append(nn.Conv2d(c_in, c_out, 1))
        for i in range(n_blocks):
            blocks.append(ResBlock(c_in if i == 0 else c_out, c_out, dropout))
            if attn:
                blocks.append(SelfAttention2d(c_out))
        self.blocks = nn.Sequential(*blocks)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.blocks(x)


class Encoder(nn.Module):
    """(B, 3, S, S) in [-1, 1] -> (B, d_enc, S / 2^(L-1), S / 2^(L-1))."""

    def __init__(self, cfg: TokenizerConfig):
        super().__init__()
        widths = [cfg.channels * m for m in cfg.ch_mult]
        self.conv_in = nn.Conv2d(cfg.image_channels, cfg.channels, 3, padding=1)
        self.levels = nn.ModuleList()
        self.downs = nn.ModuleList()
        res, c = cfg.image_size, cfg.channels
        for i, w in enumerate(widths):
            self.levels.append(_Level(c, w, cfg.num_res_blocks, res in cfg.attn_resolutions, cfg.dropout))
            c = w
            if i < len(widths) - 1:
                self.downs.append(nn.Conv2d(c, c, 3, stride=2, padding=1))
                res //= 2
        self.mid = nn.Sequential(ResBlock(c, c, cfg.dropout), SelfAttention2d(c), ResBlock(c, c, cfg.dropout))
        self.out = nn.Sequential(_norm(c), nn.SiLU(), nn.Conv2d(c, cfg.embed_dim, 3, padding=1))
        self.pre_quant = nn.Conv2d(cfg.embed_dim, cfg.embed_dim, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv_in(x)
        for i, level in enumerate(self.levels):
            h = level(h)
            if i < len(self.downs):
                h = self.downs[i](h)
        return self.pre_quant(self.out(self.mid(h)))


class Decoder(nn.Module):
    """(B, d_enc, h, w) -> (B, 3, h * 2^(L-1), w * 2^(L-1)) in (roughly) [-1, 1]."""

    def __init__(self, cfg: TokenizerConfig):
        super().__init__()
        widths = [cfg.channels * m for m in cfg.ch_mult]
        c = widths[-1]
        self.post_quant = nn.Conv2d(cfg.embed_dim, cfg.embed_dim, 1)
        self.conv_in = nn.Conv2d(cfg.embed_dim, c, 3, padding=1)
        self.mid = nn.Sequential(ResBlock(c, c, cfg.dropout), SelfAttention2d(c), ResBlock(c, c, cfg.dropout))
        self.levels = nn.ModuleList()
        self.ups = nn.ModuleList()
        res = cfg.latent_size
        for i in reversed(range(len(widths))):
            self.levels.append(
                _Level(c, widths[i], cfg.num_res_blocks, res in cfg.attn_resolutions, cfg.dropout)
            )
            c = widths[i]
            if i > 0:
                self.ups.append(nn.Conv2d(c, c, 3, padding=1))
                res *= 2
        # with background_residual a 4th channel is the alpha of the composite over the background
        out_ch = cfg.image_channels + (1 if cfg.background_residual else 0)
        self.out = nn.Sequential(_norm(c), nn.SiLU(), nn.Conv2d(c, out_ch, 3, padding=1))

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        h = self.mid(self.conv_in(self.post_quant(z)))
        for i, level in enumerate(self.levels):
            h = level(h)
            if i < len(self.ups):
                h = self.ups[i](F.interpolate(h, scale_factor=2.0, mode="nearest"))
        return self.out(h)


class VectorQuantizer(nn.Module):
    """Nearest-neighbour codebook of ``n`` vectors of size ``d``, with optional dead-code re-initialisation.

    Buffers: ``usage_ema`` (n,) EMA of assignments per step (saved, so reinit survives resume);
    ``pool`` (P, d) recent encoder outputs (not saved).
    """

    def __init__(self, n: int, d: int, pool_size: int):
        super().__init__()
        self.n, self.d = n, d
        self.codebook = nn.Embedding(n, d)
        nn.init.uniform_(self.codebook.weight, -1.0 / n, 1.0 / n)
        self.register_buffer("usage_ema", torch.zeros(n))
        self.register_buffer("pool", torch.zeros(0, d), persistent=False)
        self.pool_size = pool_size

    def lookup(self, z: torch.Tensor) -> torch.Tensor:
        """(M, d) -> (M,) ids of the nearest codes (squared Euclidean distance)."""
        w = self.codebook.weight
        dist = z.pow(2).sum(1, keepdim=True) - 2.0 * z @ w.t() + w.pow(2).sum(1)[None]
        return dist.argmin(dim=1)

    @torch.no_grad()
    def track(self, z: torch.Tensor, ids: torch.Tensor, decay: float, keep_pool: bool = True) -> None:
        """Update the usage EMA with this step's assignments; with ``keep_pool`` prepend ``z`` (M, d) to the pool."""
        counts = torch.bincount(ids, minlength=self.n).to(self.usage_ema.dtype)
        self.usage_ema.mul_(decay).add_(counts, alpha=1.0 - decay)
        if not keep_pool:
            return
        pool = torch.cat([z.detach().to(self.codebook.weight.dtype), self.pool], dim=0)
        self.pool = pool[: self.pool_size]

    @torch.no_grad()
    def reinit_dead(self, threshold: float, restart: float, generator: torch.Generator | None = None) -> int:
        """Replace codes with usage EMA < ``threshold`` by random pooled encoder outputs; returns how many.

        Replaced codes restart with usage EMA ``restart``.
        """
        dead = (self.usage_ema < threshold).nonzero().squeeze(1)
        if dead.numel() == 0 or self.pool.shape[0] == 0:
            return 0
        p = self.pool.shape[0]
        if p >= dead.numel():
            idx = torch.randperm(p, generator=generator, device="cpu")[: dead.numel()].to(self.pool.device)
        else:
            idx = torch.randint(p, (dead.numel(),), generator=generator, device="cpu").to(self.pool.device)
        new = self.pool[idx]
        # A little noise so codes drawn from near-identical outputs do not coincide exactly.
        # (A pool of one vector has no sample std: a batch of one frame, e.g. MBRL-ST's share of a task.)
        spread = self.pool.std(dim=0, keepdim=True) if p > 1 else torch.zeros_like(self.pool[:1])
        scale = spread.clamp_min(1e-6) * 0.01
        noise = torch.randn(new.shape, generator=generator, device="cpu").to(new.device)
        self.codebook.weight.data[dead] = new + noise * scale
        self.usage_ema[dead] = restart
        return int(dead.numel())


class Tokenizer(nn.Module):
    """Discrete autoencoder (E, D) of the paper for 64x64 images and proprioception.

    Images enter as (B, 3, S, S) in [0, 1]; proprio as (B, proprio_dim), already normalised.
    """

    def __init__(self, config: TokenizerConfig | None = None):
        super().__init__()
        self.config = cfg = config if config is not None else TokenizerConfig()
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)
        self.proprio_in = nn.Linear(cfg.proprio_dim, cfg.embed_dim)
        self.proprio_out = nn.Linear(cfg.embed_dim, cfg.proprio_dim)
        self.image_vq = VectorQuantizer(cfg.vocab_size, cfg.embed_dim, cfg.reinit_pool_size)
        self.proprio_vq = VectorQuantizer(cfg.vocab_size, cfg.embed_dim, cfg.reinit_pool_size)
        s = cfg.image_size
        self.register_buffer("background", torch.zeros(cfg.image_channels, s, s))
        self.register_buffer("has_background", torch.tensor(False))
        self.register_buffer("num_updates", torch.tensor(0, dtype=torch.long))

    # -- sizes -------------------------------------------------------------------------------------------
    @property
    def num_image_tokens(self) -> int:
        return self.config.num_image_tokens

    @property
    def num_tokens(self) -> int:
        return self.config.num_tokens

    @property
    def vocab_size(self) -> int:
        return self.config.vocab_size

    # -- background for the foreground-weighted L1 -----------------------------------------------------------
    @torch.no_grad()
    def set_background(self, images: torch.Tensor) -> torch.Tensor:
        """Set the static background from (3, S, S) or the per-pixel median of (N, 3, S, S) frames.

        Values in [0, 1] (uint8 is divided by 255). Call it once before training with
        ``foreground_weight != 1``, e.g. on a few hundred dataset frames; it is saved in the state dict.
        Returns the background (3, S, S).
        """
        if images.dtype == torch.uint8:
            images = images.float() / 255.0
        images = images.to(self.background.device, torch.float32)
        if images.dim() == 4:
            images = images.median(dim=0).values
        expected = tuple(self.background.shape)
        if tuple(images.shape) != expected:
            raise ValueError(
                f"set_background expects (3, S, S) or (N, 3, S, S) with (3, S, S) = {expected}, "
                f"got {tuple(images.shape)}"
            )
        self.background.copy_(images)
        self.has_background.fill_(True)
        return self.background.clone()

    def foreground_mask(self, images: torch.Tensor) -> torch.Tensor:
        """(B, 3, S, S) -> (B, 1, S, S) float, 1 where a pixel differs from the background."""
        diff = (images - self.background[None]).abs().amax(dim=1, keepdim=True)
        return (diff > self.config.foreground_threshold).float()

    # -- encode / decode ---------------------------------------------------------------------------------
    def _check_inputs(self, images: torch.Tensor, proprio: torch.Tensor) -> None:
        c, s = self.config.image_channels, self.config.image_size
        if images.dim() != 4 or tuple(images.shape[1:]) != (c, s, s):
            raise ValueError(f"images must be (B, {c}, {s}, {s}) floats in [0, 1], got {tuple(images.shape)}")
        if (
            proprio.dim() != 2
            or proprio.shape[1] != self.config.proprio_dim
            or proprio.shape[0] != images.shape[0]
        ):
            raise ValueError(
                f"proprio must be (B, {self.config.proprio_dim}) with B = {images.shape[0]}, "
                f"got {tuple(proprio.shape)}"
            )
        if images.dtype == torch.uint8:
            raise TypeError("images are uint8; pass floats in [0, 1] (divide by 255)")

    def encode(self, images: torch.Tensor, proprio: torch.Tensor) -> TokenizerEncoderOutput:
        """images (B, 3, S, S) in [0, 1], proprio (B, P) -> tokens (B, K), z and z_q (B, K, d_enc)."""
        self._check_inputs(images, proprio)
        b = images.shape[0]
        x = images - self.background[None] if self.config.background_residual else images * 2.0 - 1.0
        z_img = self.encoder(x).flatten(2).transpose(1, 2)  # (B, K_x, d)
        z_pro = self.proprio_in(proprio)[:, None]  # (B, 1, d)
        img_ids = self.image_vq.lookup(z_img.reshape(-1, z_img.shape[-1]).detach()).view(b, -1)
        pro_ids = self.proprio_vq.lookup(z_pro.reshape(-1, z_pro.shape[-1]).detach()).view(b, 1)
        tokens = torch.cat([img_ids, pro_ids], dim=1)
        z = torch.cat([z_img, z_pro], dim=1)
        q = self.embed(tokens)
        z_q = z + (q - z).detach()
        return TokenizerEncoderOutput(tokens=tokens, z=z, z_q=z_q)

    def embed(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, K) ids -> (B, K, d_enc) codebook vectors (image codebook for the first K_x, proprio for the last)."""
        if tokens.dim() != 2 or tokens.shape[1] != self.num_tokens:
            raise ValueError(f"tokens must be (B, {self.num_tokens}), got {tuple(tokens.shape)}")
        return torch.cat(
            [self.image_vq.codebook(tokens[:, :-1]), self.proprio_vq.codebook(tokens[:, -1:])], dim=1
        )

    def decode(self, z_q: torch.Tensor) -> TokenizerDecoderOutput:
        """(B, K, d_enc) latents -> images (B, 3, S, S) (unclamped, ~[0, 1]) and proprio (B, P)."""
        b, k, d = z_q.shape
        if k != self.num_tokens or d != self.config.embed_dim:
            raise ValueError(
                f"z_q must be (B, {self.num_tokens}, {self.config.embed_dim}), got {tuple(z_q.shape)}"
            )
        h = w = self.config.latent_size
        grid = z_q[:, :-1].transpose(1, 2).reshape(b, d, h, w)
        out = self.decoder(grid)
        if self.config.background_residual:
            # composite over the static scene: alpha starts low (sigmoid(-2) = 0.12), so the untrained
            # decoder already shows the background and learns to paint only where the scene changed
            bg = self.background[None]
            alpha = torch.sigmoid(out[:, 3:4] - 2.0)
            images = bg + alpha * (out[:, :3] * 0.5 + 0.5 - bg)
        else:
            images = out * 0.5 + 0.5
        proprio = self.proprio_out(z_q[:, -1])
        return TokenizerDecoderOutput(images=images, proprio=proprio)

    @torch.no_grad()
    def decode_tokens(self, tokens: torch.Tensor, clamp: bool = True) -> TokenizerDecoderOutput:
        """(B, K) ids -> images (B, 3, S, S) in [0, 1] (clamped unless ``clamp=False``) and proprio (B, P)."""
        out = self.decode(self.embed(tokens))
        return TokenizerDecoderOutput(out.images.clamp(0.0, 1.0) if clamp else out.images, out.proprio)

    def forward(
        self, images: torch.Tensor, proprio: torch.Tensor
    ) -> tuple[TokenizerEncoderOutput, TokenizerDecoderOutput]:
        enc = self.encode(images, proprio)
        return enc, self.decode(enc.z_q)

    def codebook_usage(self, tokens: torch.Tensor) -> tuple[float, float]:
        """(B, K) ids -> (image, proprio) fraction of codes used."""
        n = self.vocab_size
        return codebook_usage(tokens[:, :-1], n), codebook_usage(tokens[:, -1:], n)

    # -- training ----------------------------------------------------------------------------------------
    def _maybe_reinit(self) -> dict[str, float]:
        cfg = self.config
        step = int(self.num_updates)
        # Step 1 is a data-dependent initialisation: codes move slowly under Adam, encoder outputs do not.
        if not (cfg.dead_code_reinit and step > 0 and (step == 1 or step % cfg.reinit_every == 0)):
            return {}
        gen = torch.Generator().manual_seed(step)  # seeded by the step, so a resumed run draws the same codes
        # A fresh code unused until the next check has decayed below the threshold by then and is redrawn.
        restart = cfg.dead_code_threshold / cfg.usage_decay ** (cfg.reinit_every - 1)
        return {
            "reinit_image_codes": float(self.image_vq.reinit_dead(cfg.dead_code_threshold, restart, gen)),
            "reinit_proprio_codes": float(self.proprio_vq.reinit_dead(cfg.dead_code_threshold, restart, gen)),
        }

    def compute_loss(
        self, images: torch.Tensor, proprio: torch.Tensor, lpips: nn.Module | None = None
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Paper loss L_A on images (B, 3, S, S) in [0, 1] and proprio (B, P).

        loss = L1 (foreground-weighted if configured) + proprio_weight * MSE
               + ||sg(z) - q||^2 + beta * ||z - sg(q)||^2 (image and proprio latents, each a mean)
               + perceptual_weight * LPIPS (only if ``lpips`` is given).
        In train mode it also tracks code usage and, with ``dead_code_reinit``, re-initialises dead codes
        before the forward pass after the first call and every ``reinit_every`` calls. Returns (loss, float metrics).
        """
        cfg = self.config
        metrics: dict[str, float] = {}
        is_update = self.training and torch.is_grad_enabled()
        if is_update:
            metrics.update(self._maybe_reinit())
        if cfg.foreground_weight != 1.0 and not bool(self.has_background):
            raise RuntimeError(
                f"foreground_weight={cfg.foreground_weight} needs a background image: call "
                "tokenizer.set_background(frames) (e.g. a few hundred dataset frames) before training"
            )

        enc = self.encode(images, proprio)
        dec = self.decode(enc.z_q)
        q = self.embed(enc.tokens)
        z = enc.z

        abs_err = (dec.images - images).abs()
        image_l1 = abs_err.mean()
        if cfg.foreground_weight != 1.0:
            fg = self.foreground_mask(images)
            rec = (abs_err * (1.0 + (cfg.foreground_weight - 1.0) * fg)).mean()
            with torch.no_grad():
                metrics["foreground_fraction"] = float(fg.mean())
                metrics["foreground_l1"] = float(
                    (abs_err * fg).sum() / (fg.sum() * abs_err.shape[1]).clamp_min(1)
                )
        else:
            rec = image_l1
        proprio_mse = F.mse_loss(dec.proprio, proprio)

        def vq_terms(z_part: torch.Tensor, q_part: torch.Tensor) -> torch.Tensor:
            return F.mse_loss(q_part, z_part.detach()) + cfg.commitment_beta * F.mse_loss(
                z_part, q_part.detach()
            )

        commitment = vq_terms(z[:, :-1], q[:, :-1]) + vq_terms(z[:, -1:], q[:, -1:])

        perceptual = images.new_zeros(())
        if lpips is not None and cfg.perceptual_weight > 0:
            n = (
                images.shape[0]
                if cfg.perceptual_subbatch is None
                else min(cfg.perceptual_subbatch, images.shape[0])
            )
            perceptual = lpips(dec.images[:n], images[:n]).mean()

        loss = rec + cfg.proprio_weight * proprio_mse + commitment + cfg.perceptual_weight * perceptual

        with torch.no_grad():
            if is_update:
                d = cfg.embed_dim
                self.image_vq.track(
                    z[:, :-1].reshape(-1, d),
                    enc.tokens[:, :-1].reshape(-1),
                    cfg.usage_decay,
                    keep_pool=cfg.dead_code_reinit,
                )
                self.proprio_vq.track(
                    z[:, -1], enc.tokens[:, -1], cfg.usage_decay, keep_pool=cfg.dead_code_reinit
                )
                self.num_updates += 1
            img_usage, pro_usage = self.codebook_usage(enc.tokens)
            metrics.update(
                loss=float(loss),
                image_l1=float(image_l1),
                proprio_mse=float(proprio_mse),
                commitment=float(commitment),
                perceptual=float(perceptual),
                image_code_usage=img_usage,
                proprio_code_usage=pro_usage,
                perplexity=codebook_perplexity(enc.tokens[:, :-1], cfg.vocab_size),
                proprio_perplexity=codebook_perplexity(enc.tokens[:, -1:], cfg.vocab_size),
            )
            if cfg.dead_code_reinit:
                metrics["image_codes_alive"] = float(
                    (self.image_vq.usage_ema >= cfg.dead_code_threshold).sum()
                )
                metrics["proprio_codes_alive"] = float(
                    (self.proprio_vq.usage_ema >= cfg.dead_code_threshold).sum()
                )
        return loss, metrics
