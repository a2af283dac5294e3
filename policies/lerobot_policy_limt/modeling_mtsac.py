"""MTSACPolicy: multi-task SAC on raw images or frozen LIMT tokens (see ``configuration_mtsac``).

``forward(batch)`` takes LeRobot windows of two frames (``observation.*`` (B, 2, ...), ``action`` (B, 1, 7),
``next.reward`` (B, 1), ``*_is_pad``, ``task``) and returns critic + actor + temperature losses; ``update()``
moves the target networks. Transitions whose next frame is padding (an episode's last frame) are masked out;
episodes end by the time limit, so every other transition bootstraps.
"""

# No ``from __future__ import annotations``: LeRobot checks ``__init__``'s ``config`` annotation as a class.
import copy
import json
import math
from collections import deque

import torch
import torch.nn as nn
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from limt_lerobot.data import check_training_dataset
from limt_lerobot.data.features import batch_tasks
from limt_lerobot.data.processing import resize_images
from limt_lerobot.models.actor_critic import TanhNormal
from limt_lerobot.models.instructions import relabel_goals, relabel_targets
from limt_lerobot.tasks.registry import task_index
from limt_lerobot.tasks.rewards import reward_torch

from .baseline_common import (
    REWARD_KEY,
    STATE_KEY,
    ConvEncoder,
    InputMLP,
    InstructionInput,
    ProprioNorm,
    acting_task_ids,
    env_action,
    frame_imitate,
    observation_inputs,
    random_shift,
    straight_through_gripper,
)
from .config_inputs import adopt_dataset_instructions, seen_instructions
from .configuration_mtsac import MTSACConfig, tokenizer_spec_of
from .dataset_windows import check_windowed
from .distributed import same_keys_on_every_rank


class MTSACPolicy(PreTrainedPolicy):
    config_class = MTSACConfig
    name = "mtsac"

    def __init__(self, config: MTSACConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        if dataset_meta is not None:
            check_training_dataset(dataset_meta, config, "MT-SAC")
        adopt_dataset_instructions(config, dataset_meta, "MT-SAC")
        self.config = config
        c = config
        self.spec = spec = c.inputs
        self.action_dim = spec.action_dim
        self.proprio = ProprioNorm(dataset_stats, spec.state_dim)
        self.bank = seen_instructions(c)
        self.instructions = InstructionInput(
            c.instruction_encoder,
            c.standardize_instructions,
            c.lang_dim,
            self.bank,
            c.instruction_snap,
            c.instruction_snap_by,
            c.instruction_prototype,
        )
        if c.encoder == "raw":
            self.encoder = ConvEncoder(tuple(c.conv_channels), c.image_size)
            self.target_encoder = copy.deepcopy(self.encoder).requires_grad_(False)
            k, d = self.encoder.num_vectors, self.encoder.dim
            self.tokenizer = None
        else:
            from limt_lerobot.models.tokenizer import Tokenizer

            self.tokenizer = Tokenizer(c.tokenizer_config()).requires_grad_(False)
            self.encoder = self.target_encoder = None
            k, d = self.tokenizer.num_tokens, self.tokenizer.config.embed_dim
        net = dict(
            num_vectors=k,
            vector_dim=d,
            lang_dim=c.lang_dim,
            lang_proj_dim=c.lang_proj_dim,
            proprio_dim=spec.state_dim,
            proprio_repeats=c.proprio_repeats,
            hidden_dim=c.hidden_dim,
            hidden_layers=c.hidden_layers,
        )
        self.actor = InputMLP(out_dim=2 * self.action_dim, **net)
        self.critics = nn.ModuleList(
            InputMLP(out_dim=1, action_dim=self.action_dim, action_repeats=c.action_repeats, **net)
            for _ in range(c.num_critics)
        )
        nn.init.zeros_(self.actor.mlp.out.weight)
        nn.init.zeros_(self.actor.mlp.out.bias)
        self.target_critics = copy.deepcopy(self.critics).requires_grad_(False)
        n_alpha = len(c.target_tasks) if c.per_task_temperature else 1
        self.log_alpha = nn.Parameter(torch.full((n_alpha,), math.log(c.init_temperature)))
        self.target_entropy = float(-self.action_dim if c.target_entropy is None else c.target_entropy)
        self.register_buffer("train_step", torch.zeros((), dtype=torch.long))
        self._target_ids = torch.tensor([task_index(t) for t in c.target_tasks])
        self._relabel_ids, self._relabel_weights = relabel_targets(self.bank, c.target_tasks, c.task_weights)
        self.reset()

    # ------------------------------------------------------------------ LeRobot API
    def get_optim_params(self) -> list[dict]:
        c = self.config
        critic = list(self.critics.parameters()) + (
            list(self.encoder.parameters()) if self.encoder is not None else []
        )
        return [
            {"params": critic, "lr": c.critic_lr},
            {"params": list(self.actor.parameters()), "lr": c.actor_lr},
            {"params": [self.log_alpha], "lr": c.temperature_lr},
        ]

    def reset(self):
        self._action_queue = deque(maxlen=self.config.n_action_steps)

    def train(self, mode: bool = True):
        super().train(mode)
        if self.tokenizer is not None:
            self.tokenizer.eval()  # frozen: never in training mode
        return self

    @torch.no_grad()
    def update(self):
        """After every optimiser step: Polyak-average the target critics (and the raw encoder's copy)."""
        tau = self.config.target_tau
        pairs = [(self.target_critics, self.critics)]
        if self.encoder is not None:
            pairs.append((self.target_encoder, self.encoder))
        for target, online in pairs:
            for tp, p in zip(target.parameters(), online.parameters()):
                tp.lerp_(p, tau)
        self.train_step += 1

    @torch.no_grad()
    def copy_tokenizer_from(self, limt_policy) -> None:
        """MT-SAC:token: take a pretrained LIMT's tokenizer (weights and proprio statistics), frozen."""
        if self.tokenizer is None:
            raise ValueError("copy_tokenizer_from needs encoder='token'")
        mine, theirs = (
            json.loads(self.config.tokenizer_spec),
            json.loads(tokenizer_spec_of(limt_policy.config)),
        )
        diff = {
            k: (mine.get(k), theirs.get(k))
            for k in sorted(set(mine) | set(theirs))
            if mine.get(k) != theirs.get(k)
        }
        if diff:
            raise ValueError(
                f"the MT-SAC tokenizer config differs from the LIMT checkpoint's: {diff}; build the "
                "config with lerobot_policy_limt.configuration_mtsac.mtsac_token_config(limt_config)"
            )
        self.tokenizer.load_state_dict(limt_policy.tokenizer.state_dict())
        self.proprio.mean.copy_(limt_policy.model.proprio_mean)
        self.proprio.std.copy_(limt_policy.model.proprio_std)

    # ------------------------------------------------------------------ networks
    def observe(self, images: Tensor, proprio_n: Tensor, target: bool = False) -> Tensor:
        """(B, 3, S, S), (B, 7) -> observation vectors (B, K, d): conv grid (raw) or token embeddings (token)."""
        if self.tokenizer is not None:
            with torch.no_grad():
                return self.tokenizer.embed(self.tokenizer.encode(images, proprio_n).tokens)
        return (self.target_encoder if target else self.encoder)(images)

    def dist(self, obs: Tensor, lang: Tensor, proprio_n: Tensor) -> TanhNormal:
        c = self.config
        mean, log_std = self.actor(obs, lang, proprio_n).chunk(2, -1)
        mean = c.mean_limit * torch.tanh(mean / c.mean_limit)
        log_std = c.log_std_min + 0.5 * (c.log_std_max - c.log_std_min) * (torch.tanh(log_std) + 1)
        return TanhNormal(mean, log_std.exp())

    def q_values(
        self, obs: Tensor, lang: Tensor, proprio_n: Tensor, action: Tensor, target: bool = False
    ) -> Tensor:
        """(num_critics, B) Q-values of ``action`` (the gripper binarised straight-through)."""
        nets = self.target_critics if target else self.critics
        a = straight_through_gripper(action) if self.config.gripper_is_binary else action
        return torch.stack([q(obs, lang, proprio_n, a).squeeze(-1) for q in nets])

    def _alpha_slot(self, task_ids: Tensor) -> Tensor:
        if not self.config.per_task_temperature:
            return torch.zeros_like(task_ids)
        return (task_ids[:, None] == self._target_ids.to(task_ids.device)[None]).long().argmax(1)

    # ------------------------------------------------------------------ training
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        c = self.config
        if c.cache_dataset and self.training:
            check_windowed(batch, "MT-SAC")
        for k in (self.spec.image_key, STATE_KEY, "action", REWARD_KEY, "task"):
            if k not in batch:
                raise KeyError(
                    f"MT-SAC: the batch lacks {k!r}; train with windows of 2 frames (delta indices "
                    f"[0, 1]) from a dataset in the data contract. Keys: {sorted(batch)}"
                )
        images, state = batch[self.spec.image_key], batch[STATE_KEY]
        if images.dim() != 5 or images.shape[1] < 2:
            raise ValueError(f"MT-SAC needs (B, 2, 3, S, S) windows (s_t, s_t+1), got {tuple(images.shape)}")
        b = images.shape[0]
        valid = ~batch.get(
            f"{STATE_KEY}_is_pad", torch.zeros(state.shape[:2], dtype=torch.bool, device=state.device)
        )[:, 1]
        action = batch["action"].reshape(b, -1, self.action_dim)[:, 0].float()
        reward = batch[REWARD_KEY].reshape(b, -1)[:, 0].float()
        tasks = batch_tasks(batch, state.device)
        scene_key = self.spec.scene_key
        if tasks.registry and scene_key in batch and self.spec.registry_state:
            task_ids, texts, swapped = relabel_goals(
                tasks.ids,
                list(batch["task"]),
                self._relabel_ids,
                self._relabel_weights,
                c.relabel_probability,
                self.bank,
            )
        else:  # tasks the registry does not know, or no scene state to recompute rewards from: own goals, own rewards
            task_ids, texts = tasks.ids, list(batch["task"])
            swapped = torch.zeros_like(task_ids, dtype=torch.bool)
        if bool(swapped.any()):
            scene = batch[scene_key].float()
            r_new = reward_torch(
                task_ids, state[:, 1, :7].float(), scene[:, 1], scene[:, 0], c.reward_geometry
            )
            reward = torch.where(swapped, r_new, reward)
        lang = self.instructions(texts, task_ids)
        pro0, pro1 = self.proprio(state[:, 0]), self.proprio(state[:, 1])
        images = resize_images(images, c.image_size)  # the preprocessor resizes; a direct caller may not have
        img0, img1 = images[:, 0].float(), images[:, 1].float()
        if (
            self.encoder is not None and self.training
        ):  # DrQ: one random shift per frame, shared by both encoders
            img0, img1 = random_shift(img0, c.random_shift), random_shift(img1, c.random_shift)
        obs0 = self.observe(img0, pro0)
        with torch.no_grad():
            obs1 = self.observe(img1, pro1)
            obs1_target = obs1 if self.encoder is None else self.observe(img1, pro1, target=True)
        slot = self._alpha_slot(task_ids)
        alpha = self.log_alpha.exp()[slot]
        w = valid.float()
        n = w.sum().clamp(min=1.0)

        # critics: y = r + gamma * (min_i Q'_i(s', a') - alpha log pi(a'|s'))
        with torch.no_grad():
            a1, logp1 = self.dist(obs1, lang, pro1).rsample_with_log_prob()
            q_next = self.q_values(obs1_target, lang, pro1, a1, target=True).min(0).values
            y = reward + c.gamma * (q_next - alpha * logp1)
        q = self.q_values(obs0, lang, pro0, action)
        critic_loss = (((q - y[None]) ** 2) * w[None]).sum(1).div(n).sum()

        # actor: alpha log pi(a|s) - min_i Q_i(s, a), critics frozen (no gradient into them or the encoder)
        obs0_d = obs0.detach()
        a0, logp0 = self.dist(obs0_d, lang, pro0).rsample_with_log_prob()
        with _frozen(self.critics):
            q_pi = self.q_values(obs0_d, lang, pro0, a0).min(0).values
        actor_loss = ((alpha.detach() * logp0 - q_pi) * w).sum() / n
        bc_nll, bc_frac = None, 0.0
        if c.bc_weight > 0:
            imitate = frame_imitate(batch)
            keep = (w > 0) & ~swapped
            if imitate is not None:
                keep = keep & imitate.reshape(b, -1)[:, 0].to(keep.device).bool()
            bc_frac = float(keep.float().mean())
            if bool(keep.any()):
                target = action[keep].clamp(-c.bc_action_clip, c.bc_action_clip)
                d = self.dist(obs0_d[keep], lang[keep], pro0[keep])
                bc_nll = -d.log_prob(target, clip=c.bc_action_clip).mean()
                actor_loss = actor_loss + c.bc_weight * bc_nll
        # temperature: entropy towards target_entropy, per task
        alpha_loss = (-(self.log_alpha[slot] * (logp0.detach() + self.target_entropy)) * w).sum() / n

        loss = critic_loss + actor_loss + alpha_loss
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"MT-SAC: the loss became {loss.item()} at update {int(self.train_step)} "
                f"(critic {critic_loss.item()}, actor {actor_loss.item()}); lower the learning rates"
            )
        metrics = {
            "loss": loss.item(),
            "critic_loss": critic_loss.item(),
            "actor_loss": actor_loss.item(),
            "temperature_loss": alpha_loss.item(),
            "q_mean": float((q.detach().mean(0) * w).sum() / n),
            "target_q_mean": float((y * w).sum() / n),
            "reward_mean": float((reward * w).sum() / n),
            "entropy": float((-logp0.detach() * w).sum() / n),
            "temperature": float(alpha.detach().mean()),
            "relabeled_frac": float(swapped.float().mean()),
            "bc_frac": bc_frac,
            **({"bc_nll": bc_nll.item()} if bc_nll is not None else {}),
            "valid_frac": float(w.mean()),
            "train_step": float(int(self.train_step)),
        }
        return loss, same_keys_on_every_rank(metrics)

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        images, state, texts = observation_inputs(batch, self.spec.image_key, self.config.image_size)
        pro = self.proprio(state)
        d = self.dist(self.observe(images, pro), self.instructions(texts, acting_task_ids(batch, texts)), pro)
        action = d.sample() if kwargs.get("sample", False) else d.mode()
        return env_action(action, self.config.gripper_is_binary)[:, None]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        if not self._action_queue:
            self._action_queue.extend(self.predict_action_chunk(batch, **kwargs).transpose(0, 1))
        return self._action_queue.popleft()


class _frozen:
    """Parameters of ``module`` excluded from autograd inside the block (gradients still flow to the inputs)."""

    def __init__(self, module: nn.Module):
        self.params = [p for p in module.parameters() if p.requires_grad]

    def __enter__(self):
        for p in self.params:
            p.requires_grad_(False)

    def __exit__(self, *exc):
        for p in self.params:
            p.requires_grad_(True)
