"""LIMT actor-critic, trained in imagination (paper: Policy Learning; appendix Actor Critic table).

Inputs of both networks, per state: the K observation token embeddings (the tokenizer's codebook vectors,
(B, K, d_enc), each through a LayerNorm because codebook scales are arbitrary, then flattened), the instruction
embedding through a learned linear projection, and the raw normalised proprio repeated b times (the paper's
trick: 7 numbers would otherwise be lost among K * d_enc inputs).

Why a projection of the instruction: frozen MiniLM barely separates opposite instructions (cosine 0.905 for
open/close drawer, 0.977 for door left/right), so the raw vector is a near-constant input. A learned projection
(trained by the actor and critic losses) can scale up the task-discriminative directions; optionally
``set_instruction_stats`` standardises each dimension over the training instructions first, which removes the
shared component before the projection.

Networks: n-layer ELU MLPs of width W with skip connections of stride 2 (a residual add every 2 layers) and
pre-LayerNorm in each residual pair (the paper does not specify normalisation; this keeps 9 x 2048 stable).

Actor: tanh-squashed Gaussian over the 7-d action, state-dependent std bounded in [min_std, max_std], the
pre-tanh mean softly bounded to +-mean_limit so samples never saturate tanh in float32. ``mode()`` = tanh(mean).

Actor gradient: the world model emits discrete tokens, so returns cannot be backpropagated through it as in
Dreamer; the actor uses REINFORCE with the lambda-return advantage and the critic as baseline (IRIS's choice:
unbiased), plus the entropy bonus eta * H, plus optionally a behaviour-cloning log-likelihood term on offline
(obs, instruction, action) samples (the prototype's biggest lever). Lambda-returns use the target critic,
refreshed every ``target_update_interval`` updates (``after_update``) or by ``refresh_target``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F

from limt_lerobot.models.imagination import ImagineOutput, PolicyFn, PolicyInput, lambda_returns

__all__ = [
    "ActorCriticOptions",
    "ActorCriticConfig",
    "ActorCritic",
    "TanhNormal",
    "ImaginedBatch",
    "BCBatch",
    "ResidualMLP",
    "alive_mask",
]

_LOG2 = math.log(2.0)


@dataclass
class ActorCriticOptions:
    """The actor-critic options a LIMT config exposes (``--policy.actor_critic.*``); defaults are the paper's.
    ``ActorCriticConfig`` adds the shapes and the fixed internals."""

    proprio_repeats: int = 10
    """b: the raw proprio is repeated b times in the input."""
    hidden_layers: int = 9
    hidden_dim: int = 2048
    gamma: float = 0.65
    learning_rate: float = 4e-5
    target_update_interval: int = 200
    return_normalization: str = "none"
    """How advantages are scaled before the policy gradient: "none" (paper); "percentile" (DreamerV3: divide by
    max(limit, EMA(P95) - EMA(P5)) of the lambda-returns); "advantage_std" (divide by the batch std of the
    advantages, which also scales *up* tiny differences such as the prototype's 0.04-per-step reaching signal)."""
    bc_weight: float = 0.0
    """Weight of the behaviour-cloning negative log-likelihood on offline samples (0 = paper)."""
    batch_size: int = 120
    """Imagination start states per actor-critic update, drawn from the valid frames of a training batch."""
    imagination: bool = True
    """False: the BC control (issue 37): the actor learns from the behaviour-cloning term alone, on the same
    tokens, instructions and data; no imagination, no critic, the world model unused (needs ``bc_weight`` > 0)."""


@dataclass
class ActorCriticConfig(ActorCriticOptions):
    """The actor-critic module's spec: the options, the shapes (a LIMT policy sets them from its features and
    parts, ``LIMTConfig.actor_critic_config``) and the fixed internals (the paper's values unless noted)."""

    obs_tokens: int = 17
    """K tokens per frame whose embeddings are inputs."""
    token_dim: int = 512
    """d_enc of the tokenizer's codebook vectors."""
    lang_dim: int = 384
    lang_proj_dim: int = 256
    """Width of the learned instruction projection (not in the paper's table)."""
    proprio_dim: int = 7
    action_dim: int = 7
    layer_norm: bool = True
    lam: float = 0.9
    entropy_weight: float = 1e-4
    """eta."""
    value_loss_weight: float = 1.0
    min_std: float = 0.1
    max_std: float = 1.0
    init_std: float = 0.5
    mean_limit: float = 4.0
    actor_grad: str = "reinforce"
    """Only "reinforce": the token world model is not differentiable end to end."""
    return_norm_percentiles: tuple[float, float] = (0.05, 0.95)
    return_norm_rate: float = 0.01
    return_norm_limit: float = 1.0
    bc_action_clip: float = 0.98
    """Expert actions are clipped to +-this before atanh (the gripper is exactly +-1 in the data)."""
    max_grad_norm: float = 10.0
    """Training value (the paper's general max gradient norm); the training loop applies it."""

    def __post_init__(self) -> None:
        if not self.imagination and self.bc_weight <= 0:
            raise ValueError(
                "imagination=false trains the actor by behaviour cloning alone: set bc_weight > 0"
            )
        if self.actor_grad != "reinforce":
            raise ValueError(
                f"actor_grad={self.actor_grad!r} is not supported: only 'reinforce' (the world model "
                "samples discrete tokens, so there is no pathwise gradient through it)"
            )
        if self.return_normalization not in ("none", "percentile", "advantage_std"):
            raise ValueError(
                f"return_normalization must be 'none', 'percentile' or 'advantage_std', "
                f"got {self.return_normalization!r}"
            )
        if not 0 < self.min_std <= self.init_std <= self.max_std:
            raise ValueError(
                f"need 0 < min_std <= init_std <= max_std, got {self.min_std}, {self.init_std}, "
                f"{self.max_std}"
            )
        if self.hidden_layers < 1:
            raise ValueError(f"hidden_layers must be >= 1, got {self.hidden_layers}")
        if not 0 < self.bc_action_clip < 1:
            raise ValueError(f"bc_action_clip must be in (0, 1), got {self.bc_action_clip}")

    @property
    def input_dim(self) -> int:
        return self.obs_tokens * self.token_dim + self.lang_proj_dim + self.proprio_dim * self.proprio_repeats


class TanhNormal:
    """a = tanh(u), u ~ N(mean, std), independent per dimension. mean, std: (B, A)."""

    def __init__(self, mean: torch.Tensor, std: torch.Tensor):
        self.mean, self.std = mean, std

    def _log_prob_u(self, u: torch.Tensor) -> torch.Tensor:
        normal = -0.5 * ((u - self.mean) / self.std) ** 2 - torch.log(self.std) - 0.5 * math.log(2 * math.pi)
        log_det = 2.0 * (_LOG2 - u - F.softplus(-2.0 * u))  # log(1 - tanh(u)^2), stable
        return (normal - log_det).sum(-1)

    def rsample_with_log_prob(self) -> tuple[torch.Tensor, torch.Tensor]:
        u = self.mean + self.std * torch.randn_like(self.mean)
        return torch.tanh(u), self._log_prob_u(u)

    def sample(self) -> torch.Tensor:
        with torch.no_grad():
            return torch.tanh(self.mean + self.std * torch.randn_like(self.mean))

    def mode(self) -> torch.Tensor:
        return torch.tanh(self.mean)

    def log_prob(self, action: torch.Tensor, clip: float = 1.0 - 1e-6) -> torch.Tensor:
        """(B, A) actions in (-1, 1) -> (B,). Actions are clipped to +-clip before atanh."""
        u = torch.atanh(action.clamp(-clip, clip))
        return self._log_prob_u(u)

    def entropy(self) -> torch.Tensor:
        """Single-sample (reparameterised) estimate of the squashed distribution's entropy, (B,)."""
        return -self.rsample_with_log_prob()[1]

    def gaussian_entropy(self) -> torch.Tensor:
        """Entropy of the pre-tanh Gaussian, (B,)."""
        return (0.5 + 0.5 * math.log(2 * math.pi) + torch.log(self.std)).sum(-1)


class ResidualMLP(nn.Module):
    """ELU MLP with ``hidden_layers`` hidden layers of width ``hidden_dim``: an input layer, then residual pairs
    (stride-2 skips, pre-LayerNorm), an extra plain layer if the count is even, then a linear output."""

    def __init__(
        self, in_dim: int, hidden_dim: int, hidden_layers: int, out_dim: int, layer_norm: bool = True
    ):
        super().__init__()
        self.inp = nn.Linear(in_dim, hidden_dim)
        rest = hidden_layers - 1
        norm = (lambda: nn.LayerNorm(hidden_dim)) if layer_norm else nn.Identity
        self.pairs = nn.ModuleList(
            nn.Sequential(
                norm(), nn.Linear(hidden_dim, hidden_dim), nn.ELU(), nn.Linear(hidden_dim, hidden_dim)
            )
            for _ in range(rest // 2)
        )
        self.extra = nn.Sequential(nn.Linear(hidden_dim, hidden_dim), nn.ELU()) if rest % 2 else None
        self.out_norm = norm()
        self.out = nn.Linear(hidden_dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = F.elu(self.inp(x))
        for pair in self.pairs:
            h = h + pair(h)
        if self.extra is not None:
            h = self.extra(h)
        return self.out(F.elu(self.out_norm(h)))


class _Net(nn.Module):
    """Input encoding + residual MLP (one per actor / critic, so the target critic is a plain copy)."""

    def __init__(self, cfg: ActorCriticConfig, out_dim: int):
        super().__init__()
        self.cfg = cfg
        self.token_norm = nn.LayerNorm(cfg.token_dim)
        self.lang_proj = nn.Linear(cfg.lang_dim, cfg.lang_proj_dim)
        self.mlp = ResidualMLP(cfg.input_dim, cfg.hidden_dim, cfg.hidden_layers, out_dim, cfg.layer_norm)

    def forward(
        self, obs_emb: torch.Tensor, lang: torch.Tensor, proprio: torch.Tensor | None
    ) -> torch.Tensor:
        parts = [self.token_norm(obs_emb).flatten(-2), self.lang_proj(lang)]
        if self.cfg.proprio_dim and self.cfg.proprio_repeats:
            parts.append(proprio.repeat(*([1] * (proprio.dim() - 1)), self.cfg.proprio_repeats))
        return self.mlp(torch.cat(parts, -1))


@dataclass
class ImaginedBatch:
    """What the actor-critic loss needs from an imagined rollout."""

    obs_emb: torch.Tensor
    """(B, H+1, K, d_enc) token embeddings of s_0..s_H (no gradient into the tokenizer)."""
    lang: torch.Tensor
    """(B, L)"""
    proprio: torch.Tensor | None
    """(B, H+1, P) real proprio at 0, predicted after."""
    actions: torch.Tensor
    """(B, H, A) actions taken (in (-1, 1))."""
    rewards: torch.Tensor
    """(B, H)"""
    ends: torch.Tensor
    """(B, H) bool"""

    @classmethod
    def from_imagine(
        cls, out: ImagineOutput, embed_tokens: Callable[[torch.Tensor], torch.Tensor]
    ) -> "ImaginedBatch":
        """``embed_tokens``: (N, K) ids -> (N, K, d_enc), e.g. ``tokenizer.embed``."""
        b, h1, k = out.tokens.shape
        with torch.no_grad():
            emb = embed_tokens(out.tokens.reshape(b * h1, k)).reshape(b, h1, k, -1)
        return cls(
            obs_emb=emb,
            lang=out.lang,
            proprio=out.proprio,
            actions=out.actions.detach(),
            rewards=out.rewards,
            ends=out.ends,
        )


@dataclass
class BCBatch:
    """Offline (observation, instruction, action) samples for the behaviour-cloning term."""

    obs_emb: torch.Tensor
    """(M, K, d_enc)"""
    lang: torch.Tensor
    """(M, L)"""
    proprio: torch.Tensor | None
    """(M, P)"""
    actions: torch.Tensor
    """(M, A) expert actions in [-1, 1]."""


def alive_mask(ends: torch.Tensor) -> torch.Tensor:
    """(B, H) bool ends -> (B, H) float: 1 for steps at or before the first predicted end, 0 after it."""
    before = torch.cumsum(ends.float(), 1) - ends.float()
    return (before == 0).float()


class ActorCritic(nn.Module):
    """Actor pi(a | w, l, theta) and critic v(w, l, theta), with a target critic."""

    def __init__(self, config: ActorCriticConfig | None = None):
        super().__init__()
        cfg = config or ActorCriticConfig()
        self.config = cfg
        self.actor = _Net(cfg, 2 * cfg.action_dim)
        self.critic = _Net(cfg, 1)
        # Zero output layers: the actor starts at mean 0, std init_std; the critic at 0.
        for net in (self.actor, self.critic):
            nn.init.zeros_(net.mlp.out.weight)
            nn.init.zeros_(net.mlp.out.bias)
        frac = (cfg.init_std - cfg.min_std) / max(cfg.max_std - cfg.min_std, 1e-8)
        frac = min(max(frac, 1e-4), 1 - 1e-4)
        self._std_offset = math.log(frac / (1 - frac))
        self.target_critic = copy.deepcopy(self.critic)
        self.target_critic.requires_grad_(False)
        self.register_buffer("lang_mean", torch.zeros(cfg.lang_dim))
        self.register_buffer("lang_scale", torch.ones(cfg.lang_dim))
        self.register_buffer("ret_low", torch.zeros(()))
        self.register_buffer("ret_high", torch.zeros(()))
        self.register_buffer("ret_norm_ready", torch.zeros((), dtype=torch.bool))
        self.register_buffer("num_updates", torch.zeros((), dtype=torch.long))

    # ----------------------------------------------------------------------------------------- inputs
    @torch.no_grad()
    def set_instruction_stats(self, embeddings: torch.Tensor, eps: float = 1e-3) -> None:
        """Standardise instruction embeddings per dimension with the mean / std of ``embeddings`` (M, L),
        e.g. all training paraphrases of the target tasks (held-out instructions must not be included)."""
        if embeddings.dim() != 2 or embeddings.shape[1] != self.config.lang_dim or embeddings.shape[0] < 2:
            raise ValueError(
                f"embeddings must be (M >= 2, {self.config.lang_dim}), got {tuple(embeddings.shape)}"
            )
        e = embeddings.to(self.lang_mean)
        self.lang_mean.copy_(e.mean(0))
        self.lang_scale.copy_(e.std(0).clamp(min=eps))

    def _lang(self, lang: torch.Tensor) -> torch.Tensor:
        return (lang - self.lang_mean) / self.lang_scale

    def _check(self, obs_emb: torch.Tensor, lang: torch.Tensor, proprio: torch.Tensor | None) -> None:
        cfg = self.config
        if obs_emb.shape[-2:] != (cfg.obs_tokens, cfg.token_dim):
            raise ValueError(
                f"obs_emb must be (..., K={cfg.obs_tokens}, d_enc={cfg.token_dim}), "
                f"got {tuple(obs_emb.shape)}"
            )
        if lang.shape[-1] != cfg.lang_dim:
            raise ValueError(f"lang must be (..., {cfg.lang_dim}), got {tuple(lang.shape)}")
        if cfg.proprio_dim and cfg.proprio_repeats:
            if proprio is None or proprio.shape[-1] != cfg.proprio_dim:
                got = None if proprio is None else tuple(proprio.shape)
                raise ValueError(f"proprio must be (..., {cfg.proprio_dim}), got {got}")

    # ----------------------------------------------------------------------------------------- networks
    def dist(self, obs_emb: torch.Tensor, lang: torch.Tensor, proprio: torch.Tensor | None) -> TanhNormal:
        """obs_emb (..., K, d_enc), lang (..., L), proprio (..., P) -> TanhNormal over (..., A)."""
        self._check(obs_emb, lang, proprio)
        cfg = self.config
        out = self.actor(obs_emb, self._lang(lang), proprio)
        mean_raw, std_raw = out.chunk(2, -1)
        mean = cfg.mean_limit * torch.tanh(mean_raw / cfg.mean_limit)
        std = cfg.min_std + (cfg.max_std - cfg.min_std) * torch.sigmoid(std_raw + self._std_offset)
        return TanhNormal(mean, std)

    def value(
        self, obs_emb: torch.Tensor, lang: torch.Tensor, proprio: torch.Tensor | None, target: bool = False
    ) -> torch.Tensor:
        """(..., K, d_enc), (..., L), (..., P) -> (...) values (target critic if ``target``)."""
        self._check(obs_emb, lang, proprio)
        net = self.target_critic if target else self.critic
        return net(obs_emb, self._lang(lang), proprio).squeeze(-1)

    @torch.no_grad()
    def act(
        self,
        obs_emb: torch.Tensor,
        lang: torch.Tensor,
        proprio: torch.Tensor | None,
        deterministic: bool = True,
    ) -> torch.Tensor:
        """Actions (B, A) in (-1, 1) for real observations; the env boundary binarises the gripper."""
        d = self.dist(obs_emb, lang, proprio)
        return d.mode() if deterministic else d.sample()

    def policy_fn(self, embed_tokens: Callable[[torch.Tensor], torch.Tensor]) -> PolicyFn:
        """A policy for ``imagine``: ``embed_tokens`` maps (B, K) ids -> (B, K, d_enc) (e.g. tokenizer.embed)."""

        def fn(inp: PolicyInput) -> TanhNormal:
            with torch.no_grad():
                emb = embed_tokens(inp.tokens)
            return self.dist(emb, inp.lang, inp.proprio)

        return fn

    @torch.no_grad()
    def refresh_target(self) -> None:
        self.target_critic.load_state_dict(self.critic.state_dict())

    def after_update(self) -> bool:
        """Count one optimiser update; refresh the target critic every ``target_update_interval``. Returns
        whether it refreshed."""
        self.num_updates += 1
        if int(self.num_updates) % self.config.target_update_interval == 0:
            self.refresh_target()
            return True
        return False

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Actor and critic parameters (not the target critic), for the optimiser (paper: Adam, lr 4e-5)."""
        return list(self.actor.parameters()) + list(self.critic.parameters())

    # ----------------------------------------------------------------------------------------- loss
    def _advantage_scale(self, returns: torch.Tensor, adv: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        if cfg.return_normalization == "none":
            return torch.ones((), device=returns.device, dtype=returns.dtype)
        if cfg.return_normalization == "advantage_std":
            sel = adv[alive > 0]
            return sel.std().clamp(min=1e-6) if sel.numel() > 1 else torch.ones((), device=adv.device)
        sel = returns[alive > 0].detach().float()
        lo_q, hi_q = cfg.return_norm_percentiles
        lo, hi = torch.quantile(sel, lo_q), torch.quantile(sel, hi_q)
        if self.training:
            if not bool(self.ret_norm_ready):
                self.ret_low.copy_(lo)
                self.ret_high.copy_(hi)
                self.ret_norm_ready.fill_(True)
            else:
                r = cfg.return_norm_rate
                self.ret_low.mul_(1 - r).add_(r * lo)
                self.ret_high.mul_(1 - r).add_(r * hi)
        return (self.ret_high - self.ret_low).clamp(min=cfg.return_norm_limit).to(returns.dtype)

    def compute_loss(
        self, imagined: ImaginedBatch | None, bc_batch: BCBatch | None = None
    ) -> tuple[torch.Tensor, dict[str, float]]:
        """Actor-critic loss on an imagined batch, plus ``bc_weight`` x behaviour cloning on ``bc_batch``.

        actor:  -mean_t[ log pi(a_t|s_t) * sg(A_t) / scale ] - eta * mean_t H[pi(.|s_t)],  A_t = V^lam_t - v(s_t)
        critic: mean_t (v(s_t) - sg(V^lam_t))^2,  V^lam from the target critic (``lambda_returns``)
        bc:     -mean log pi(a_expert | s)
        Means run over steps up to and including the first predicted end. ``imagined`` may be None for pure BC.
        """
        cfg = self.config
        metrics: dict[str, float] = {}
        loss = None
        if imagined is not None:
            b, h = imagined.rewards.shape
            obs, lang, pro = imagined.obs_emb.detach(), imagined.lang, imagined.proprio
            if obs.shape[:2] != (b, h + 1) or imagined.actions.shape[:2] != (b, h):
                raise ValueError(
                    f"imagined batch shapes disagree: obs_emb {tuple(obs.shape)}, actions "
                    f"{tuple(imagined.actions.shape)}, rewards {(b, h)}"
                )
            lang_s = lang[:, None].expand(b, h + 1, lang.shape[-1]) if lang.dim() == 2 else lang
            pro = None if pro is None else pro.detach()
            rewards = imagined.rewards.detach()
            ends = imagined.ends.bool()
            with torch.no_grad():
                v_target = self.value(obs, lang_s, pro, target=True)  # (B, H+1)
                returns = lambda_returns(rewards, v_target, ends, cfg.gamma, cfg.lam)
            alive = alive_mask(ends)
            n = alive.sum().clamp(min=1)
            pro_h = None if pro is None else pro[:, :h]
            values = self.value(obs[:, :h], lang_s[:, :h], pro_h)
            value_loss = (((values - returns) ** 2) * alive).sum() / n
            adv = returns - values.detach()
            scale = self._advantage_scale(returns, adv, alive)
            adv_n = adv / scale
            d = self.dist(obs[:, :h], lang_s[:, :h], pro_h)
            logp = d.log_prob(imagined.actions.detach())
            pg_loss = -((logp * adv_n.detach()) * alive).sum() / n
            ent = d.entropy()
            ent_mean = (ent * alive).sum() / n
            loss = pg_loss - cfg.entropy_weight * ent_mean + cfg.value_loss_weight * value_loss
            sel = adv_n[alive > 0]
            metrics.update(
                actor_pg_loss=pg_loss.item(),
                value_loss=value_loss.item(),
                actor_entropy=ent_mean.item(),
                actor_gaussian_entropy=((d.gaussian_entropy() * alive).sum() / n).item(),
                actor_std=d.std.mean().item(),
                imagined_return=returns[:, 0].mean().item(),
                imagined_reward=((rewards * alive).sum() / n).item(),
                value_mean=((values.detach() * alive).sum() / n).item(),
                target_value_mean=v_target.mean().item(),
                advantage_mean=sel.mean().item() if sel.numel() else 0.0,
                advantage_std=sel.std().item() if sel.numel() > 1 else 0.0,
                advantage_scale=float(scale),
                alive_frac=alive.mean().item(),
            )
        if bc_batch is not None and cfg.bc_weight > 0:
            d_bc = self.dist(bc_batch.obs_emb.detach(), bc_batch.lang, bc_batch.proprio)
            target = bc_batch.actions.clamp(-cfg.bc_action_clip, cfg.bc_action_clip)
            nll = -d_bc.log_prob(target, clip=cfg.bc_action_clip).mean()
            bc_term = cfg.bc_weight * nll
            loss = bc_term if loss is None else loss + bc_term
            metrics["bc_nll"] = nll.item()
            metrics["bc_mode_mse"] = ((d_bc.mode().detach() - bc_batch.actions) ** 2).mean().item()
        if loss is None:
            raise ValueError("compute_loss needs an imagined batch, or a bc_batch with bc_weight > 0")
        metrics["loss"] = loss.item()
        return loss, metrics
