"""LIMTPolicy: LeRobot's adapter over ``limt_lerobot.models.limt.LIMTModel``.

``forward(batch)`` turns LeRobot's batch (windows of H + 1 frames of ``observation.*``, actions and
rewards with ``*_is_pad`` masks, the instruction strings under ``task``) into a ``LIMTBatch`` and returns
the model's loss for the current stage; ``select_action(batch)`` acts from an observation and its
instruction. The stage follows from the update counter ``train_step``, advanced in ``update()``.
"""

# No ``from __future__ import annotations``: LeRobot checks ``__init__``'s ``config`` annotation as a class.
import logging
from collections import deque

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from safetensors.torch import load_file
from torch import Tensor

from limt_lerobot.data import check_training_dataset
from limt_lerobot.data.features import batch_tasks, relabel_unavailable
from limt_lerobot.data.keys import (
    FRAME_ID_KEY,
    IMITATE_KEY,
    REWARD_KEY,
    STATE_KEY,
    TASK_ID_KEY,
    TASK_INDEX_KEY,
)
from limt_lerobot.data.processing import resize_images
from limt_lerobot.models.limt import STAGES, LIMTBatch, LIMTModel

from .config_inputs import adopt_dataset_instructions
from .configuration_limt import LIMTConfig
from .dataset_windows import check_windowed
from .distributed import same_keys_on_every_rank
from .token_cache import TokenCache

log = logging.getLogger(__name__)
LEGACY_TOP_LEVEL = (
    "tokenizer.",
    "world_model.",
    "actor_critic.",
    "scene_probe.",
    "proprio_mean",
    "proprio_std",
    "instruction_stats_set",
    "scene_mean",
    "scene_std",
)


class LIMTPolicy(PreTrainedPolicy):
    config_class = LIMTConfig
    name = "limt"

    def __init__(self, config: LIMTConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        adopt_dataset_instructions(config, dataset_meta, "LIMT")
        self.config = config
        self.spec = spec = config.inputs
        stats = dataset_stats or {}
        self.model = LIMTModel(
            config,
            proprio_stats=stats.get(STATE_KEY),
            scene_stats=stats.get(spec.scene_key) if spec.scene_key else None,
        )
        self.register_buffer("train_step", torch.zeros((), dtype=torch.long))
        # why relabeling / D_filtered are off for the training dataset (None: on, or no dataset to judge by)
        self._relabel_reason = _check_dataset(config, spec, dataset_meta)
        self._notices: set[str] = set()
        self._token_cache = TokenCache()  # tokens of frames the batches name (FRAME_ID_KEY)
        self._tokenizer_version = 0  # advanced by every update that trains the tokenizer
        self.reset()

    # ------------------------------------------------------------------ the parts (public shortcuts)
    @property
    def tokenizer(self):
        return self.model.tokenizer

    @property
    def world_model(self):
        return self.model.world_model

    @property
    def actor_critic(self):
        return self.model.actor_critic

    @property
    def stage(self) -> str:
        """The current stage: tokenizer, world_model, filtered, actor_critic or online."""
        return self.config.stage_at(int(self.train_step))

    # ------------------------------------------------------------------ LeRobot API
    def get_optim_params(self) -> list[dict]:
        return self.model.optim_groups()

    def reset(self):
        c = self.config
        self._action_queue = deque(
            maxlen=max(c.n_action_steps, c.planning.execute_steps if c.planning.samples else 1)
        )

    def update(self):
        """Called by lerobot-train (and the online learner) after every optimiser step."""
        stage = self.stage
        self.model.after_update(stage)
        if self.model.tokenizer_trains(stage):
            self._tokenizer_version += 1
        self.train_step += 1

    def forward(
        self, batch: dict[str, Tensor], reduction: str = "mean", sync_metrics: bool = True
    ) -> tuple[Tensor, dict]:
        """The current stage's loss and metrics; with several processes the metrics carry every rank's keys
        (``same_keys_on_every_rank``; ``sync_metrics=False`` for a caller that syncs them itself, MBRL-ST)."""
        stage = self.stage
        if self.config.cache_dataset and self.training:
            check_windowed(batch, "LIMT")
        mb = self.model_batch(batch)
        ids = batch.get(FRAME_ID_KEY)
        if (
            ids is not None
            and ids.shape == mb.valid.shape
            and stage != "tokenizer"
            and not self.model.tokenizer_trains(stage)
        ):
            model = self.model
            mb.tokens = self._token_cache.tokens_for(
                ids,
                self._tokenizer_version,
                mb.images,
                mb.state,
                lambda im, st: model.tokenize(im, model.normalize_proprio(st)),
            )
        loss, metrics = self.model.compute_loss(mb, stage, update=int(self.train_step))
        metrics.update({"stage": float(STAGES.index(stage)), "train_step": float(int(self.train_step))})
        return loss, same_keys_on_every_rank(metrics) if sync_metrics else metrics

    def model_batch(self, batch: dict) -> LIMTBatch:
        """LeRobot's windowed batch -> the model's ``LIMTBatch`` (a KeyError names what is missing)."""
        self._check_batch(batch, [self.spec.image_key, STATE_KEY, "action", "task"])
        images = resize_images(batch[self.spec.image_key], self.config.image_size)
        state = batch[STATE_KEY]
        if images.dim() == 4:  # single frames (no delta timestamps): the tokenizer stage only
            images, state = images[:, None], state[:, None]
        b, t = images.shape[:2]
        no_pad = torch.zeros(b, t, dtype=torch.bool, device=images.device)
        valid = ~batch.get(f"{STATE_KEY}_is_pad", no_pad)
        actions = batch["action"]
        if actions.dim() == 2:
            actions = actions[:, None]
        action_valid = ~batch.get("action_is_pad", no_pad[:, : actions.shape[1]])
        tasks = batch_tasks(batch, images.device)
        rewards = batch.get(REWARD_KEY)
        # LeRobot's preprocessor puts a scalar 0.0 under next.reward when the dataset has none
        rewards = rewards.reshape(b, -1).float() if torch.is_tensor(rewards) and rewards.dim() > 0 else None
        scene = batch.get(self.spec.scene_key) if self.spec.scene_key else None
        if scene is not None and scene.dim() == 2:
            scene = scene[:, None]
        off = self._registry_off(tasks, scene)
        if off:
            self._notice("relabel", f"relabeling, D_filtered and directive relabeling are off: {off}")
        imitate = batch.get(IMITATE_KEY)
        imitate = None if imitate is None else imitate.reshape(b, -1).bool()
        if imitate is not None and imitate.shape[1] != t:
            imitate = None  # flags of other windows than this batch's (a caller's own batch)
        elif imitate is not None:
            imitate = imitate.to(images.device)
        return LIMTBatch(
            state=state.float(),
            actions=actions.float(),
            valid=valid,
            action_valid=action_valid,
            texts=list(batch["task"]),
            task_ids=tasks.ids,
            relabel_off=off,
            images=images.float(),
            rewards=rewards,
            scene=None if scene is None else scene.float(),
            imitate=imitate,
        )

    @property
    def token_cache(self) -> TokenCache:
        """Tokens of the frames batches name in ``FRAME_ID_KEY``, kept while the tokenizer does not change."""
        return self._token_cache

    def adopt_parts(self, other: "LIMTPolicy", parts) -> int:
        """Start from ``parts`` of another pretrained LIMT of the same data (``LIMTModel.load_parts``): the update
        counter moves to where this policy's own training starts (the world-model stage; with the world model, the
        actor-critic stage), which the other must have passed with the same stage lengths. Returns that count."""
        parts = set(parts)
        a, _, c = self.config.stage_boundaries
        start = c if "world_model" in parts else a
        if (
            other.config.stage_boundaries[: 3 if "world_model" in parts else 1]
            != self.config.stage_boundaries[: 3 if "world_model" in parts else 1]
        ):
            raise ValueError(
                f"the shared stages differ in length: {other.config.stage_boundaries} (the other) and "
                f"{self.config.stage_boundaries}; share parts between runs of the same stage lengths"
            )
        if int(other.train_step) < start:
            raise ValueError(
                f"the other policy is at update {int(other.train_step)}, before the {start} shared"
            )
        self.model.load_parts(other.model, parts)
        self.train_step.fill_(start)
        return start

    def _check_batch(self, batch: dict, keys: list[str]) -> None:
        missing = [k for k in keys if k not in batch]
        if missing:
            raise KeyError(
                f"LIMT: the batch lacks {missing}; the policy reads {self.spec.image_key} (its camera), {STATE_KEY}, "
                f"action, {REWARD_KEY} (or a scene state to compute it from) and task (the instruction). "
                f"Batch keys: {sorted(k for k in batch if not k.endswith('_is_pad'))}"
            )

    def _notice(self, key: str, message: str) -> None:
        """Log ``message`` once per policy (a switched-off option, not an error)."""
        if key not in self._notices:
            self._notices.add(key)
            log.warning("LIMT: %s", message)

    def _registry_off(self, tasks, scene) -> str | None:
        """Why the registry cannot relabel this batch (None: it can)."""
        if self._relabel_reason:
            return self._relabel_reason
        if not tasks.registry:
            return f"the batch's tasks are not in the task registry (they come from {tasks.source})"
        if scene is None:
            return (
                "the batch has no 24-d scene state (observation.scene_state / observation.environment_state)"
            )
        if not self.spec.registry_state:
            return f"{STATE_KEY} has {self.spec.state_dim} values, not CALVIN's 7 TCP/gripper values first"
        return None

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """(B, n, A) actions: the actor's mode (``sample=True``: a draw, for online data collection) or a plan."""
        self._check_batch(batch, [self.spec.image_key, STATE_KEY, "task"])
        images, state = resize_images(batch[self.spec.image_key], self.config.image_size), batch[STATE_KEY]
        if images.dim() == 5:
            images, state = images[:, -1], state[:, -1]
        texts = batch["task"]
        if isinstance(texts, str):
            texts = [texts] * images.shape[0]
        if len(texts) != images.shape[0] or any(not t for t in texts):
            raise ValueError(
                f"LIMT.select_action needs one non-empty instruction per observation in batch['task'], "
                f"got {texts!r}"
            )
        ids = None
        if (
            TASK_ID_KEY in batch or TASK_INDEX_KEY in batch
        ):  # task-id encoders: ids given with the observation
            ids = batch_tasks({**batch, "task": list(texts)}).ids
        return self.model.act(images, state, list(texts), ids, sample=kwargs.get("sample", False))

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        if not self._action_queue:
            self._action_queue.extend(self.predict_action_chunk(batch, **kwargs).transpose(0, 1))
        return self._action_queue.popleft()

    # ------------------------------------------------------------------ checkpoints and hub
    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """Loads today's layout and the flat one written before ``LIMTModel`` (parts at the top level)."""
        state = load_file(model_file, device=str(map_location) if map_location else "cpu")
        state = {("model." + k if k.startswith(LEGACY_TOP_LEVEL) else k): v for k, v in state.items()}
        missing, unexpected = model.load_state_dict(state, strict=strict)
        if missing or unexpected:
            log.warning("LIMT checkpoint: missing %s, unexpected %s", missing, unexpected)
        return model

    def generate_model_card(
        self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None, **kwargs
    ):
        from .hub import make_model_card

        return make_model_card(
            self.config, dataset_repo_id, license, tags, cfg=cfg, dataset_meta=dataset_meta
        )

    def push_model_to_hub(self, cfg, peft_model=None, state_dict=None, dataset_meta=None):
        from .hub import hub_errors_as_messages

        with hub_errors_as_messages(self.config.repo_id):
            return super().push_model_to_hub(
                cfg, peft_model=peft_model, state_dict=state_dict, dataset_meta=dataset_meta
            )


def _check_dataset(config: LIMTConfig, spec, dataset_meta) -> str | None:
    """Why relabeling / D_filtered are off for the training dataset (None: on, or no dataset to judge by);
    a ValueError if the dataset has no rewards and the registry cannot compute them."""
    if dataset_meta is None or getattr(dataset_meta, "features", None) is None:
        return None
    check_training_dataset(dataset_meta, config, "LIMT")
    tasks = getattr(dataset_meta, "tasks", None)
    names = list(tasks.index) if tasks is not None else []
    reason = relabel_unavailable(spec, dataset_meta.features, names, "LIMT")
    if reason:
        log.warning(
            "LIMT: relabeling and D_filtered are off (the dataset's own rewards and tasks are used): %s",
            reason,
        )
    return reason
