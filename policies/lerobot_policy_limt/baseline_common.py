"""Pieces the baselines share: observation encoders, the LIMT-shaped MLP input, instructions, relabeling.

The MLPs are LIMT's actor-critic networks (``limt_lerobot.models.actor_critic.ResidualMLP``: ELU, skip
connections of stride 2, pre-LayerNorm) fed the way LIMT feeds them: K observation vectors of width d, each
through a LayerNorm and flattened, the instruction through a learned linear projection, and the normalised
proprioception repeated b times (the critic of SAC also gets the action, repeated the same way).
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from torch import Tensor

from limt_lerobot.data.features import batch_tasks
from limt_lerobot.data.keys import IMAGE_KEY, IMITATE_KEY, REWARD_KEY, SCENE_KEY, STATE_KEY, TASK_ID_KEY
from limt_lerobot.data.processing import resize_images
from limt_lerobot.models.actor_critic import ResidualMLP
from limt_lerobot.models.instructions import InstructionFrontEnd, LanguageConfig
from limt_lerobot.tasks import scene as S

__all__ = [
    "ConvEncoder",
    "InputMLP",
    "ProprioNorm",
    "InstructionInput",
    "observation_inputs",
    "batch_task_ids",
    "binarize_gripper",
    "straight_through_gripper",
    "env_action",
    "random_shift",
    "IMAGE_KEY",
    "STATE_KEY",
    "SCENE_KEY",
    "REWARD_KEY",
    "TASK_ID_KEY",
]


# ------------------------------------------------------------------------------------------------ instructions
def batch_task_ids(batch: dict, device=None) -> Tensor:
    """(B,) task ids: registry ids from ``observation.task_id`` or the instructions, else LeRobot's task_index
    (``limt_lerobot.data.features.batch_tasks``, which also says which of the two they are)."""
    return batch_tasks(batch, device).ids


# ------------------------------------------------------------------------------------------------ actions
def binarize_gripper(action: Tensor) -> Tensor:
    """The env boundary's rule (``S.gripper_command``) on the last action value: >= 0 -> +1, else -1."""
    a = action.clone()
    a[..., -1] = S.gripper_command(a[..., -1])
    return a


def env_action(action: Tensor, binary_gripper: bool) -> Tensor:
    """What goes to the env: the gripper binarised when the action space has one (``gripper_is_binary``)."""
    return binarize_gripper(action) if binary_gripper else action


def straight_through_gripper(action: Tensor) -> Tensor:
    """The binarised gripper in the forward pass, the identity's gradient in the backward pass: the critic sees
    the gripper command the env executes (replayed actions are exactly +-1), the actor still gets a gradient."""
    return action + (binarize_gripper(action) - action).detach()


# ------------------------------------------------------------------------------------------------ images
def random_shift(images: Tensor, pad: int) -> Tensor:
    """DrQ's augmentation: pad by replication, crop back at a random offset per image. (B, C, S, S)."""
    if pad <= 0:
        return images
    b, _, h, w = images.shape
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate")
    ox = torch.randint(0, 2 * pad + 1, (b,), device=images.device)
    oy = torch.randint(0, 2 * pad + 1, (b,), device=images.device)
    rows = oy[:, None] + torch.arange(h, device=images.device)[None]  # (B, H)
    cols = ox[:, None] + torch.arange(w, device=images.device)[None]  # (B, W)
    idx_b = torch.arange(b, device=images.device)[:, None, None]
    return padded.permute(0, 2, 3, 1)[idx_b, rows[:, :, None], cols[:, None, :]].permute(0, 3, 1, 2)


class ConvEncoder(nn.Module):
    """A small conv net for raw frames: stride-2 4x4 convs with ELU, 64x64 -> a 4x4 grid, so a frame becomes
    16 vectors of width ``channels[-1]`` (the shape of LIMT's 16 image tokens). (B, 3, S, S) -> (B, K, d)."""

    def __init__(self, channels: tuple[int, ...] = (32, 64, 128, 256), image_size: int = 64):
        super().__init__()
        layers, c_in = [], 3
        for i, c in enumerate(channels):
            layers.append(nn.Conv2d(c_in, c, 4, stride=2, padding=1))
            if i < len(channels) - 1:
                layers.append(nn.ELU())
            c_in = c
        self.net = nn.Sequential(*layers)
        side = image_size // 2 ** len(channels)
        if side < 1:
            raise ValueError(f"{len(channels)} stride-2 convs leave nothing of a {image_size}px image")
        self.num_vectors = side * side
        self.dim = int(channels[-1])

    def forward(self, images: Tensor) -> Tensor:
        return self.net(images * 2.0 - 1.0).flatten(2).transpose(1, 2)


# ------------------------------------------------------------------------------------------------ the MLP
class InputMLP(nn.Module):
    """LIMT's actor-critic network shape: [LayerNorm(obs vectors) flattened, Linear(instruction), proprio x b,
    (action x b)] -> ResidualMLP -> ``out_dim``."""

    def __init__(
        self,
        num_vectors: int,
        vector_dim: int,
        out_dim: int,
        lang_dim: int = 384,
        lang_proj_dim: int = 256,
        proprio_dim: int = 7,
        proprio_repeats: int = 10,
        action_dim: int = 0,
        action_repeats: int = 10,
        hidden_dim: int = 2048,
        hidden_layers: int = 9,
    ):
        super().__init__()
        self.proprio_repeats, self.action_repeats = proprio_repeats, action_repeats
        self.action_dim = action_dim
        self.obs_norm = nn.LayerNorm(vector_dim)
        self.lang_proj = nn.Linear(lang_dim, lang_proj_dim)
        in_dim = (
            num_vectors * vector_dim
            + lang_proj_dim
            + proprio_dim * proprio_repeats
            + action_dim * action_repeats
        )
        self.mlp = ResidualMLP(in_dim, hidden_dim, hidden_layers, out_dim)

    def forward(self, obs: Tensor, lang: Tensor, proprio: Tensor, action: Tensor | None = None) -> Tensor:
        """obs (B, K, d), lang (B, L), proprio (B, P), action (B, A) -> (B, out_dim)."""
        parts = [self.obs_norm(obs).flatten(1), self.lang_proj(lang), proprio.repeat(1, self.proprio_repeats)]
        if self.action_dim:
            parts.append(action.repeat(1, self.action_repeats))
        return self.mlp(torch.cat(parts, -1))


# ------------------------------------------------------------------------------------------------ input modules
class ProprioNorm(nn.Module):
    """Proprioception standardised with the dataset's statistics (kept as buffers, so they are in the checkpoint)."""

    def __init__(self, dataset_stats: dict | None = None, dim: int = 7):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))
        if dataset_stats and STATE_KEY in dataset_stats:
            st = dataset_stats[STATE_KEY]
            self.mean.copy_(torch.as_tensor(st["mean"], dtype=torch.float32).reshape(dim))
            self.std.copy_(torch.as_tensor(st["std"], dtype=torch.float32).reshape(dim).clamp(min=1e-3))

    def forward(self, state: Tensor) -> Tensor:
        return (state.float() - self.mean) / self.std


class InstructionInput(nn.Module):
    """Instruction strings -> (B, 384) embeddings of ``kind`` through LIMT's front-end (``InstructionFrontEnd``,
    fitted on ``bank``, the training dataset's ``{task: [instruction, ...]}``): optionally snapped to the nearest
    training instruction of the task it names (``snap``, ``snap_by``) or read as that task's prototype
    (``prototype``), then with ``standardize`` standardised per dimension with the statistics of the bank's
    instructions (LIMT's ``language.standardize``), set on first use and saved.
    For "task_id" standardisation turns the raw ids (up to 30, repeated) into z-scores: unscaled ids kept a small
    critic from fitting a two-task reward (MSE 2.3 after 1000 steps, against 0.07 with a one-hot code)."""

    def __init__(
        self,
        kind: str = "minilm",
        standardize: bool = False,
        dim: int = 384,
        bank: dict[str, list[str]] | None = None,
        snap: bool = False,
        snap_by: str = "mean_cosine",
        prototype: bool = False,
    ):
        """``forward(texts, task_ids=None)``: with task ids, the task-id encoder encodes them directly."""
        super().__init__()
        self.kind, self.standardize = kind, bool(standardize)
        if kind not in ("minilm", "task_id"):
            raise ValueError(f"instruction encoder must be 'minilm' or 'task_id', got {kind!r}")
        self.bank = dict(bank or {})
        self.training_texts = [t for texts in self.bank.values() for t in texts]
        if self.standardize and not self.training_texts:
            raise ValueError("InstructionInput: standardize needs the training instructions to fit on")
        lang = LanguageConfig(
            encoder="minilm",  # the front-end's bank and classifier are MiniLM's whatever the actor reads
            actor_critic_encoder=kind,
            dim=dim,
            snap=snap,
            snap_by=snap_by,
            prototype=prototype,
            training_instructions=self.bank,
        )
        self.__dict__["front_end"] = InstructionFrontEnd(lang)  # not a module: nothing of it is saved
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("scale", torch.ones(dim))
        self.register_buffer("stats_set", torch.zeros((), dtype=torch.bool))

    @torch.no_grad()
    def forward(self, texts: list[str], task_ids: Tensor | None = None) -> Tensor:
        if isinstance(texts, str):
            texts = [texts]
        emb = self.front_end.embed_actor_critic(list(texts), task_ids, self.mean.device).float()
        if self.standardize:
            if not bool(self.stats_set):
                e = self.front_end.embed_actor_critic(self.training_texts, None, self.mean.device).float()
                self.mean.copy_(e.mean(0))
                self.scale.copy_(e.std(0).clamp(min=1e-3))
                self.stats_set.fill_(True)
            emb = (emb - self.mean) / self.scale
        return emb


def observation_inputs(
    batch: dict, image_key: str = IMAGE_KEY, image_size: int | None = None
) -> tuple[Tensor, Tensor, list[str]]:
    """images (B, 3, S, S) at ``image_size``, state (B, D) and B instructions from an acting batch (the last frame
    of a window)."""
    for k in (image_key, STATE_KEY, "task"):
        if k not in batch:
            raise KeyError(
                f"the batch lacks {k!r}; acting needs {image_key}, {STATE_KEY} and task (the instruction)"
            )
    images, state = batch[image_key], batch[STATE_KEY]
    if images.dim() == 5:
        images, state = images[:, -1], state[:, -1]
    if image_size is not None:
        images = resize_images(images, image_size)
    texts = batch["task"]
    if isinstance(texts, str):
        texts = [texts] * images.shape[0]
    if len(texts) != images.shape[0] or any(not t for t in texts):
        raise ValueError(
            f"select_action needs one non-empty instruction per observation in batch['task'], got {texts!r}"
        )
    return images.float(), state.float(), list(texts)


def acting_task_ids(batch: dict, texts: list[str]) -> Tensor | None:
    """Task ids given with an observation (``observation.task_id`` / task_index) for the task-id encoder; None
    when there are none (the encoder then looks the instructions up in the registry)."""
    if TASK_ID_KEY in batch or "task_index" in batch:
        return batch_tasks({**batch, "task": texts}).ids
    return None


def frame_imitate(batch: dict) -> Tensor | None:
    """(B,) or (B, T): whether each sample's recorded action is worth imitating, ``limt.imitate``: the online
    sampler's, or the training dataset's stored flags (the preprocessor's ``dataset_windows`` step adds them);
    None: every frame."""
    got = batch.get(IMITATE_KEY)
    return None if got is None else got.to(batch[STATE_KEY].device)
