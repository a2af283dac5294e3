"""LCBCPolicy: language-conditioned behaviour cloning (see ``configuration_lcbc``)."""

# No ``from __future__ import annotations``: LeRobot checks ``__init__``'s ``config`` annotation as a class.
from collections import deque

import torch
import torch.nn as nn
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from limt_lerobot.data import check_training_dataset
from limt_lerobot.data.features import batch_tasks
from limt_lerobot.data.processing import resize_images
from limt_lerobot.models.actor_critic import TanhNormal

from .baseline_common import (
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
)
from .config_inputs import adopt_dataset_instructions, seen_instructions
from .configuration_lcbc import LCBCConfig
from .distributed import same_keys_on_every_rank


class LCBCPolicy(PreTrainedPolicy):
    config_class = LCBCConfig
    name = "lcbc"

    def __init__(self, config: LCBCConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        if dataset_meta is not None:
            check_training_dataset(dataset_meta, config, "LC-BC")
        adopt_dataset_instructions(config, dataset_meta, "LC-BC")
        self.config = c = config
        self.spec = spec = c.inputs
        self.action_dim = spec.action_dim
        self.proprio = ProprioNorm(dataset_stats, spec.state_dim)
        self.instructions = InstructionInput(
            c.instruction_encoder,
            c.standardize_instructions,
            c.lang_dim,
            seen_instructions(c),
            c.instruction_snap,
            c.instruction_snap_by,
            c.instruction_prototype,
        )
        self.encoder = ConvEncoder(tuple(c.conv_channels), c.image_size)
        self.actor = InputMLP(
            self.encoder.num_vectors,
            self.encoder.dim,
            2 * self.action_dim,
            c.lang_dim,
            c.lang_proj_dim,
            proprio_dim=spec.state_dim,
            proprio_repeats=c.proprio_repeats,
            hidden_dim=c.hidden_dim,
            hidden_layers=c.hidden_layers,
        )
        nn.init.zeros_(self.actor.mlp.out.weight)
        nn.init.zeros_(self.actor.mlp.out.bias)
        self.register_buffer("train_step", torch.zeros((), dtype=torch.long))
        self.reset()

    def get_optim_params(self):
        return [
            {"params": list(self.encoder.parameters()) + list(self.actor.parameters()), "lr": self.config.lr}
        ]

    def reset(self):
        self._action_queue = deque(maxlen=self.config.n_action_steps)

    def update(self):
        self.train_step += 1

    def dist(self, images: Tensor, proprio_n: Tensor, lang: Tensor) -> TanhNormal:
        c = self.config
        mean, log_std = self.actor(self.encoder(images), lang, proprio_n).chunk(2, -1)
        mean = c.mean_limit * torch.tanh(mean / c.mean_limit)
        log_std = c.log_std_min + 0.5 * (c.log_std_max - c.log_std_min) * (torch.tanh(log_std) + 1)
        return TanhNormal(mean, log_std.exp())

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        c = self.config
        for k in (self.spec.image_key, STATE_KEY, "action", "task"):
            if k not in batch:
                raise KeyError(f"LC-BC: the batch lacks {k!r}; keys: {sorted(batch)}")
        images = resize_images(batch[self.spec.image_key].float(), c.image_size)
        state, action = batch[STATE_KEY].float(), batch["action"].float()
        ids = batch_tasks(batch, state.device).ids if c.instruction_encoder == "task_id" else None
        imitate = frame_imitate(batch)  # False: a recorded random action, a failed rollout
        if images.dim() == 5:  # windows (another policy's delta indices): every valid frame is a sample
            valid = ~batch.get(
                f"{STATE_KEY}_is_pad", torch.zeros(images.shape[:2], dtype=torch.bool, device=images.device)
            )
            k = images.shape[1]
            if imitate is not None:
                valid = valid & imitate.reshape(valid.shape[0], -1)[:, :k].to(valid.device).bool()
            texts = [t for t in batch["task"] for _ in range(k)]
            keep = valid.flatten().tolist()
            texts = [t for t, ok in zip(texts, keep) if ok]
            if ids is not None:
                ids = ids[:, None].expand(-1, k)[valid]
            images, state, action = images[valid], state[valid], action[:, :k][valid]
        else:
            texts = list(batch["task"])
            if imitate is not None:
                keep = imitate.reshape(images.shape[0], -1)[:, 0].to(images.device).bool()
                texts = [t for t, ok in zip(texts, keep.tolist()) if ok]
                ids = None if ids is None else ids[keep]
                images, state, action = images[keep], state[keep], action[keep]
        if images.shape[0] == 0:  # nothing worth imitating in this batch: a zero loss, no update
            zero = images.new_zeros((), requires_grad=True)
            return zero, same_keys_on_every_rank(
                {"loss": 0.0, "bc_nll": 0.0, "bc_frames": 0.0, "train_step": float(int(self.train_step))}
            )
        if self.training:
            images = random_shift(images, c.random_shift)
        d = self.dist(images, self.proprio(state), self.instructions(texts, ids))
        target = action.reshape(-1, self.action_dim).clamp(-c.action_clip, c.action_clip)
        nll = -d.log_prob(target, clip=c.action_clip).mean()
        if not torch.isfinite(nll):
            raise FloatingPointError(f"LC-BC: the loss became {nll.item()} at update {int(self.train_step)}")
        mse = ((d.mode().detach() - action.reshape(-1, self.action_dim)) ** 2).mean()
        return nll, same_keys_on_every_rank(
            {
                "loss": nll.item(),
                "bc_nll": nll.item(),
                "bc_mode_mse": mse.item(),
                "bc_frames": float(images.shape[0]),
                "train_step": float(int(self.train_step)),
            }
        )

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        images, state, texts = observation_inputs(batch, self.spec.image_key, self.config.image_size)
        d = self.dist(images, self.proprio(state), self.instructions(texts, acting_task_ids(batch, texts)))
        action = d.sample() if kwargs.get("sample", False) else d.mode()
        return env_action(action, self.config.gripper_is_binary)[:, None]

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        if not self._action_queue:
            self._action_queue.extend(self.predict_action_chunk(batch, **kwargs).transpose(0, 1))
        return self._action_queue.popleft()
