"""LIMTPolicy: tokenizer + language + world model + actor-critic as a LeRobot policy.

``forward(batch)`` trains the current stage (see ``configuration_limt``); ``select_action(batch)``
acts from an observation and the instruction in the batch's ``task``. The batch is LeRobot's:
windows of H + 1 frames of ``observation.*`` and H + 1 actions / rewards with ``*_is_pad`` masks
(padding only at the end of an episode), plus the list of instruction strings ``task``.

Relabeling (world-model stage) and directive relabeling (actor-critic) happen on the batch: a
sample gets another target task, one of its training instructions, and rewards recomputed from
``observation.state`` / ``observation.scene_state`` with the task registry's R_b / R_c.
"""

# No ``from __future__ import annotations``: LeRobot checks ``__init__``'s ``config`` annotation as a class.
import dataclasses
import logging
import random
from collections import deque
from pathlib import Path

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from torch import Tensor

from limt_lerobot.dataset_contract import IMITATE_KEY
from limt_lerobot.features import REWARD_KEY, TASK_ID_KEY, TASK_INDEX_KEY, BatchTasks, batch_tasks, relabel_unavailable
from limt_lerobot.processing import resize_images
from limt_lerobot.imagination import imagine, open_loop_policy
from limt_lerobot.language import InstructionEncoder, TaskIdEncoder
from limt_lerobot.models.actor_critic import ActorCritic, BCBatch, ImaginedBatch
from limt_lerobot.models.tokenizer import Tokenizer
from limt_lerobot.models.world_model import WorldModel
from limt_lerobot.dataset_contract import check_training_dataset
from limt_lerobot.rewards import reward_torch
from limt_lerobot.tasks import ALL_TASKS, PLAY_TASKS, get_task, task_index, task_of_instruction

from .configuration_limt import SCENE_PROBE_DIMS, STAGES, STATE_KEY, LIMTConfig

log = logging.getLogger(__name__)


class LIMTPolicy(PreTrainedPolicy):
    config_class = LIMTConfig
    name = "limt"

    def __init__(self, config: LIMTConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.spec = spec = config.inputs
        self.tokenizer = Tokenizer(config.tokenizer_config())
        self.world_model = WorldModel(config.world_model_config())
        self.actor_critic = ActorCritic(config.actor_critic_config())
        self.register_buffer("train_step", torch.zeros((), dtype=torch.long))
        d = spec.state_dim
        self.register_buffer("proprio_mean", torch.zeros(d))
        self.register_buffer("proprio_std", torch.ones(d))
        self.register_buffer("instruction_stats_set", torch.zeros((), dtype=torch.bool))
        if dataset_stats and STATE_KEY in dataset_stats:
            st = dataset_stats[STATE_KEY]
            self.proprio_mean.copy_(torch.as_tensor(st["mean"], dtype=torch.float32).reshape(d))
            self.proprio_std.copy_(torch.as_tensor(st["std"], dtype=torch.float32).reshape(d).clamp(min=1e-3))
        if config.ac_scene_input:
            self._build_scene_probe(dataset_stats.get(spec.scene_key) if dataset_stats else None)
        self.__dict__["_notices"] = set()
        # What the dataset offers beyond the LeRobot basics (rewards, registry tasks, a scene state), when known
        self._relabel_reason = _check_dataset(config, spec, dataset_meta)
        # Frozen helpers that are not part of the checkpoint (kept out of the module tree on purpose).
        self.__dict__["_lpips"] = None
        self.__dict__["_encoders"] = {}
        self._target_ids = torch.tensor([task_index(t) for t in config.target_tasks])
        self._task_weights = torch.tensor(config.task_weights, dtype=torch.float32)
        self.reset()

    # ------------------------------------------------------------------ LeRobot API
    def get_optim_params(self) -> list[dict]:
        c = self.config
        decay, no_decay = [], []
        for mod in self.world_model.modules():
            for pname, p in mod.named_parameters(recurse=False):
                (decay if isinstance(mod, torch.nn.Linear) and pname == "weight" else no_decay).append(p)
        return [
            {"params": list(self.tokenizer.parameters()), "lr": c.tokenizer_lr},
            {"params": decay, "lr": c.wm_lr, "weight_decay": c.wm_weight_decay},
            {"params": no_decay, "lr": c.wm_lr, "weight_decay": 0.0},
            {"params": self.actor_critic_parameters(), "lr": c.ac_lr},
        ]

    def _build_scene_probe(self, scene_stats: dict | None = None) -> None:
        c = self.config
        k = c.image_tokens + c.proprio_tokens
        self.scene_probe = torch.nn.Sequential(
            torch.nn.Flatten(-2), torch.nn.Linear(k * c.tokenizer_embed_dim, 256), torch.nn.ELU(),
            torch.nn.Linear(256, SCENE_PROBE_DIMS)).to(self.proprio_mean.device)
        mean, std = torch.zeros(SCENE_PROBE_DIMS), torch.ones(SCENE_PROBE_DIMS)
        if scene_stats is not None:
            mean = torch.as_tensor(scene_stats["mean"], dtype=torch.float32).flatten()[:SCENE_PROBE_DIMS]
            std = torch.as_tensor(scene_stats["std"], dtype=torch.float32).flatten()[:SCENE_PROBE_DIMS].clamp(min=1e-2)
        self.register_buffer("scene_mean", mean.clone().to(self.proprio_mean.device))
        self.register_buffer("scene_std", std.clone().to(self.proprio_mean.device))

    def reset_actor_critic(self, scene_stats: dict | None = None) -> None:
        """A fresh actor-critic (and scene probe) built from the current config, e.g. after changing its options."""
        self.actor_critic = ActorCritic(self.config.actor_critic_config()).to(self.proprio_mean.device)
        if self.config.ac_scene_input:
            self._build_scene_probe(scene_stats)
        self.instruction_stats_set.fill_(False)

    def actor_critic_parameters(self) -> list:
        """What the actor-critic stage trains: the actor-critic (and the scene probe it reads, if any)."""
        extra = list(self.scene_probe.parameters()) if self.config.ac_scene_input else []
        return list(self.actor_critic.trainable_parameters()) + extra

    def ac_proprio(self, tokens: Tensor, proprio_n: Tensor | None, emb: Tensor | None = None) -> Tensor | None:
        """The actor-critic's proprio input: the normalised proprio, with ``ac_scene_input`` followed by the
        scene probe's estimate from the tokens (detached: the actor-critic does not train the probe).
        ``emb``: the tokens' embeddings when the caller already has them."""
        if not self.config.ac_scene_input or proprio_n is None:
            return proprio_n
        with torch.no_grad():
            scene = self.scene_probe(self._embed_any(tokens) if emb is None else emb)
        return torch.cat([proprio_n, scene], -1)

    def _embed_any(self, tokens: Tensor) -> Tensor:
        """(..., K) token ids -> (..., K, d_enc)."""
        flat = self.tokenizer.embed(tokens.reshape(-1, tokens.shape[-1]))
        return flat.reshape(*tokens.shape, flat.shape[-1])

    def reset(self):
        c = self.config
        self._action_queue = deque(maxlen=max(c.n_action_steps, c.plan_execute_steps if c.plan_samples else 1))

    @property
    def stage(self) -> int:
        """0 tokenizer, 1 world model + relabeling, 2 filtered, 3 actor-critic, 4 online (all jointly)."""
        if self.config.online:
            return 4
        a, b, c = self.config.stage_boundaries
        s = int(self.train_step)
        return 0 if s < a else 1 if s < b else 2 if s < c else 3

    def update(self):
        """Called by lerobot-train after every optimiser step."""
        if self.stage >= 3:
            self.actor_critic.after_update()
        self.train_step += 1

    # ------------------------------------------------------------------ helpers
    def normalize_proprio(self, state: Tensor) -> Tensor:
        return (state - self.proprio_mean) / self.proprio_std

    def unnormalize_proprio(self, proprio: Tensor) -> Tensor:
        return proprio * self.proprio_std + self.proprio_mean

    @property
    def lpips(self):
        if self._lpips is None:
            from limt_lerobot.models.perceptual import LPIPS

            self.__dict__["_lpips"] = LPIPS().to(self.proprio_mean.device)
        return self._lpips

    def _encoder(self, kind: str):
        if kind not in self._encoders:
            self._encoders[kind] = (
                InstructionEncoder() if kind == "minilm" else TaskIdEncoder(ALL_TASKS, _task_of_instruction_strict)
            )  # task ids: registry indices, or the dataset's task_index for tasks the registry does not know
        return self._encoders[kind]

    def embed_instructions(self, texts: list[str], kind: str | None = None, task_ids: Tensor | None = None) -> Tensor:
        """Instruction strings -> (B, lang_dim) embeddings for the world model (kind None) or a given kind.
        ``task_ids`` (B,): the samples' task ids, which the task-id encoder uses instead of looking the strings
        up in the registry (so instructions the registry does not know work)."""
        kind = kind or self.config.instruction_encoder
        if kind == "task_id" and task_ids is not None:
            return self._encoder(kind).encode_ids(task_ids).to(self.proprio_mean.device)
        emb = self._encoder(kind).encode(list(texts)).to(self.proprio_mean.device)
        if self.config.instruction_snap and kind == "minilm":
            emb = self._snap_to_training_paraphrases(emb)
        return emb

    def embed_ac_instructions(self, texts: list[str], task_ids: Tensor | None = None) -> Tensor:
        """The actor-critic's instruction input: ``embed_instructions`` with ``actor_critic_instruction``, or
        with ``ac_instruction_prototype`` (MiniLM only) the prototype of the task each instruction names."""
        c = self.config
        if not (c.ac_instruction_prototype and c.actor_critic_instruction == "minilm"):
            return self.embed_instructions(texts, c.actor_critic_instruction, task_ids)
        emb = self._encoder("minilm").encode(list(texts)).to(self.proprio_mean.device)
        task, _ = self._instruction_tasks(emb)
        protos = self._paraphrase_bank()[4].to(emb.device)
        return protos[task].to(emb.dtype)

    def _paraphrase_bank(self) -> tuple[Tensor, ...]:
        """The play tasks' training paraphrases under MiniLM, computed once: raw embeddings (P, D), unit
        vectors, owning task (P,), per-task averaging weights (P, N) and task prototypes (N, D), the mean
        raw embedding of each task's paraphrases."""
        bank = self.__dict__.get("_paraphrase_bank_cache")
        if bank is None:
            pairs = [(i, text) for i, name in enumerate(PLAY_TASKS) for text in get_task(name).train_instructions]
            raw = self._encoder("minilm").encode([t for _, t in pairs]).float().cpu()
            owner = torch.tensor([i for i, _ in pairs])
            onehot = torch.nn.functional.one_hot(owner, len(PLAY_TASKS)).float()
            avg = onehot / onehot.sum(0).clamp(min=1)
            bank = (raw, torch.nn.functional.normalize(raw, dim=-1), owner, avg, avg.T @ raw)
            self.__dict__["_paraphrase_bank_cache"] = bank
        return bank

    def _instruction_tasks(self, emb: Tensor) -> tuple[Tensor, Tensor]:
        """(B,) play-task index named by each MiniLM embedding, and (B, P) cosines to the training paraphrases.
        A training paraphrase names its own task; any other instruction the task ``instruction_snap_by``
        picks (mean cosine to the task's paraphrases, or a classifier fitted on them)."""
        bank = self._paraphrase_bank()
        _, vecs, owner, avg, _ = (t.to(emb.device) for t in bank)
        sim = torch.nn.functional.normalize(emb.float(), dim=-1) @ vecs.T  # (B, P)
        if self.config.instruction_snap_by == "classifier":
            if self.__dict__.get("_snap_classifier") is None:  # fitted once, on first use
                self.__dict__["_snap_classifier"] = _fit_instruction_classifier(bank[0], bank[2], len(PLAY_TASKS))
            mean, std, w, b = (t.to(emb.device) for t in self.__dict__["_snap_classifier"])
            task = (((emb.float() - mean) / std) @ w + b).argmax(-1)
        else:
            task = (sim @ avg).argmax(-1)  # (B,) mean cosine per task
        exact = sim.max(-1).values > 0.9999
        return torch.where(exact, owner[sim.argmax(-1)], task), sim

    def _snap_to_training_paraphrases(self, emb: Tensor) -> Tensor:
        """Each embedding -> a training paraphrase's embedding (``instruction_snap``): the task chosen by
        ``_instruction_tasks``, then that task's nearest paraphrase. A training paraphrase maps to itself. (On
        the play table's held-out instructions of the six target tasks: mean cosine picks 5 of 6 --
        close_drawer's lands on open_drawer -- the classifier all 6.)"""
        raw, _, owner = (t.to(emb.device) for t in self._paraphrase_bank()[:3])
        task, sim = self._instruction_tasks(emb)
        pick = sim.masked_fill(owner[None] != task[:, None], -2.0).argmax(-1)
        return raw[pick].to(emb.dtype)

    def _check_batch(self, batch: dict, keys: list[str]) -> None:
        missing = [k for k in keys if k not in batch]
        if missing:
            sp = self.spec
            raise KeyError(
                f"LIMT: the batch lacks {missing}; the policy reads {sp.image_key} (its camera), {STATE_KEY}, action, "
                f"{REWARD_KEY} (or a scene state to compute it from) and task (the instruction). "
                f"Batch keys: {sorted(k for k in batch if not k.endswith('_is_pad'))}"
            )

    def _notice(self, key: str, message: str) -> None:
        """Log ``message`` once per policy (a switched-off option, not an error)."""
        if key not in self._notices:
            self._notices.add(key)
            log.warning("LIMT: %s", message)

    def _scene(self, batch: dict) -> Tensor | None:
        return batch.get(self.spec.scene_key) if self.spec.scene_key else None

    def _batch_tasks(self, batch: dict) -> BatchTasks:
        return batch_tasks(batch, self.proprio_mean.device)

    def _task_ids(self, batch: dict) -> Tensor:
        """(B,) task ids: registry ids from ``observation.task_id`` or the instruction, else LeRobot's task_index."""
        return self._batch_tasks(batch).ids

    def _registry_off(self, tasks: BatchTasks, batch: dict) -> str | None:
        """Why the registry cannot relabel this batch (None: it can)."""
        if self._relabel_reason:
            return self._relabel_reason
        if not tasks.registry:
            return f"the batch's tasks are not in the task registry (they come from {tasks.source})"
        if self._scene(batch) is None:
            return "the batch has no 24-d scene state (observation.scene_state / observation.environment_state)"
        if not self.spec.registry_state:
            return f"{STATE_KEY} has {self.spec.state_dim} values, not CALVIN's 7 TCP/gripper values first"
        return None

    def _images(self, batch: dict) -> Tensor:
        """The camera, at the tokenizer's resolution (the preprocessor resizes; a direct caller may not have)."""
        return resize_images(batch[self.spec.image_key], self.config.image_size)

    def _act_out(self, action: Tensor) -> Tensor:
        return binarize_gripper(action) if self.config.gripper_is_binary else action.clamp(-1, 1)

    def _tokenize(self, images: Tensor, proprio_n: Tensor) -> Tensor:
        """(B, T, 3, S, S), (B, T, 7) -> tokens (B, T, K) without gradient."""
        b, t = images.shape[:2]
        with torch.no_grad():
            enc = self.tokenizer.encode(images.flatten(0, 1), proprio_n.flatten(0, 1))
        return enc.tokens.view(b, t, -1)

    def _random_instructions(self, task_ids: Tensor) -> list[str]:
        return [random.choice(get_task(ALL_TASKS[int(i)]).train_instructions) for i in task_ids]

    # ------------------------------------------------------------------ training
    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        self._check_batch(batch, [self.spec.image_key, STATE_KEY, "action", "task"])
        stage = self.stage
        images = self._images(batch)
        if images.dim() == 4:  # a single frame per sample (no delta timestamps): tokenizer only
            images, state = images[:, None], batch[STATE_KEY][:, None]
            valid = torch.ones(images.shape[:2], dtype=torch.bool, device=images.device)
        else:
            state = batch[STATE_KEY]
            valid = ~batch.get(f"{STATE_KEY}_is_pad", torch.zeros(images.shape[:2], dtype=torch.bool, device=images.device))
        proprio_n = self.normalize_proprio(state)
        metrics: dict[str, float] = {"stage": float(stage), "train_step": float(int(self.train_step))}

        frozen = set(self.config.online_frozen) if stage == 4 else set()
        loss = images.new_zeros(()) if "tokenizer" in frozen else self._tokenizer_loss(images, proprio_n, valid, metrics)
        if stage in (1, 2):
            if images.shape[1] < 2:
                raise ValueError("LIMT world-model stages need windows of frames: train with lerobot-train, "
                                 "which sets delta_timestamps from the policy config")
            loss = loss + self._world_model_loss(batch, images, state, proprio_n, valid, stage, metrics)
        elif stage == 3:
            loss = self._actor_critic_loss(batch, images, state, proprio_n, valid, metrics)
        elif stage == 4:
            if "world_model" not in frozen:
                loss = loss + self._world_model_loss(batch, images, state, proprio_n, valid, 2, metrics)
            loss = loss + self._actor_critic_loss(batch, images, state, proprio_n, valid, metrics)

        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"LIMT: the {STAGES[stage]} loss became {loss.item()} at update {int(self.train_step)} "
                f"(components: { {k: round(v, 4) for k, v in metrics.items()} }). Training stopped before "
                "writing a checkpoint; lower the learning rates or check the dataset for NaN/inf values."
            )
        metrics["loss"] = loss.item()
        return loss, metrics

    def _tokenizer_loss(self, images, proprio_n, valid, metrics) -> Tensor:
        c = self.config
        if self.stage == 3:  # offline actor-critic stage: tokenizer and world model stay fixed
            return images.new_zeros(())
        flat_img, flat_pro = images[valid], proprio_n[valid]
        if c.foreground_weight != 1.0 and not bool(self.tokenizer.has_background):
            # The static scene: per-pixel median of the first batch's frames (the arm moves, the desk stays).
            self.tokenizer.set_background(flat_img)
        n = min(c.tokenizer_batch_size, flat_img.shape[0])
        idx = torch.randperm(flat_img.shape[0], device=flat_img.device)[:n]
        use_lpips = c.perceptual_weight > 0 and int(self.train_step) % max(1, c.perceptual_every) == 0
        loss, m = self.tokenizer.compute_loss(flat_img[idx], flat_pro[idx], self.lpips if use_lpips else None)
        metrics.update({f"tok_{k}": v for k, v in m.items()})
        return loss

    def _wm_targets(self, batch, state, valid, tasks: BatchTasks | None = None):
        """Rewards (B, T), ends (B, T), proprio/scene next (B, T, .) for the H + 1 steps of a window. Rewards are
        the dataset's ``next.reward``, else computed by the task registry from the stored states."""
        t = valid.shape[1]
        computed = False
        # LeRobot's preprocessor puts a scalar 0.0 under next.reward when the dataset has none
        if torch.is_tensor(batch.get(REWARD_KEY)) and batch[REWARD_KEY].dim() > 0:
            rewards = batch[REWARD_KEY]
            rewards = rewards.reshape(rewards.shape[0], -1).float()
        else:
            tasks = tasks if tasks is not None else self._batch_tasks(batch)
            why = self._registry_off(tasks, batch)
            if why:
                raise KeyError(f"LIMT: the batch has no {REWARD_KEY}, and the task registry cannot compute rewards: {why}")
            scene = self._scene(batch)
            rewards = state.new_zeros(state.shape[:2])
            rewards[:, :-1] = reward_torch(tasks.ids[:, None].expand(-1, t - 1), state[:, 1:, :7].float(),
                                           scene[:, 1:].float(), scene[:, :-1].float(), self.config.reward_geometry)
            computed = True
        nxt_valid = torch.cat([valid[:, 1:], torch.zeros_like(valid[:, :1])], 1)
        # d_t: frame t is the episode's last (unknown for the window's last step, taken as 0)
        ends = valid & ~nxt_valid
        ends[:, -1] = False
        step_valid = valid & ~batch.get("action_is_pad", torch.zeros_like(valid))[:, :t]
        if computed:  # the last step's reward needs the frame after the window
            step_valid[:, -1] = False
        return rewards, ends, step_valid

    def _world_model_loss(self, batch, images, state, proprio_n, valid, stage, metrics) -> Tensor:
        c = self.config
        tokens = self._tokenize(images, proprio_n)
        tasks = self._batch_tasks(batch)
        rewards, ends, step_valid = self._wm_targets(batch, state, valid, tasks)
        actions = batch["action"][:, : valid.shape[1]]
        task_ids = tasks.ids
        is_target = torch.isin(task_ids, self._target_ids.to(task_ids.device))
        texts = list(batch["task"])
        scene = self._scene(batch)
        off = self._registry_off(tasks, batch) if stage in (1, 2) else None
        if off:
            self._notice("relabel", f"relabeling and D_filtered are off: {off}")
        if stage == 1 and not off and not bool(is_target.all()):
            # The paper's relabeling: non-target samples get a target task (equal probability), one of its
            # instructions, and rewards recomputed from the stored state.
            relabel = ~is_target
            new = self._target_ids.to(task_ids.device)[torch.randint(len(self._target_ids), (int(relabel.sum()),), device=task_ids.device)]
            task_ids = task_ids.clone()
            task_ids[relabel] = new
            for i, text in zip(relabel.nonzero().flatten().tolist(), self._random_instructions(new)):
                texts[i] = text
            r = reward_torch(task_ids[:, None].expand(-1, scene.shape[1] - 1), state[:, 1:, :7], scene[:, 1:], scene[:, :-1],
                             self.config.reward_geometry)
            rewards = rewards.clone()
            rewards[relabel, :-1] = r[relabel]
            # the last step's reward needs the frame after the window: drop that step for relabeled samples
            step_valid = step_valid.clone()
            step_valid[relabel, -1] = False
            metrics["relabeled_frac"] = float(relabel.float().mean())
        elif stage == 2 and not off:
            step_valid = step_valid & is_target[:, None]  # D_filtered: target-task episodes only
            metrics["filtered_frac"] = float(is_target.float().mean())
        if not bool(step_valid.any()):
            return images.new_zeros(())
        # the prefix rule of the world model: a step is valid only if all earlier steps are
        step_valid = torch.cumprod(step_valid.long(), 1).bool()
        lang = self.embed_instructions(texts, task_ids=task_ids)
        nan = torch.full_like(proprio_n[:, :1], float("nan"))
        proprio_next = torch.cat([proprio_n[:, 1:], nan], 1)
        scene_next = None
        if scene is not None and self.world_model.config.has_scene_head:
            scene_next = torch.cat([scene[:, 1:], torch.full_like(scene[:, :1], float("nan"))], 1)
        wm_loss, m = self.world_model.compute_loss(
            tokens, actions, lang, rewards, ends, step_valid, proprio_next=proprio_next, scene_next=scene_next
        )
        metrics.update({f"wm_{k}": v for k, v in m.items()})
        return wm_loss

    def _goal_instructions(self, task_ids: Tensor, texts: list[str], registry: bool = True) -> tuple[Tensor, list[str]]:
        """Non-target samples get a target task; then directive relabeling with probability 1 - p (weights w).
        Tasks the registry does not know (``registry`` False) keep their own goals."""
        c = self.config
        tid = task_ids.clone()
        texts = list(texts)
        if not registry:
            return tid, texts
        targets = self._target_ids.to(tid.device)
        non_target = ~torch.isin(tid, targets)
        swap = non_target | (torch.rand(tid.shape, device=tid.device) < c.relabel_probability)
        if bool(swap.any()):
            draw = torch.multinomial(self._task_weights, int(swap.sum()), replacement=True).to(tid.device)
            tid[swap] = targets[draw]
            for i, text in zip(swap.nonzero().flatten().tolist(), self._random_instructions(tid[swap])):
                texts[i] = text
        return tid, texts

    def _ensure_instruction_stats(self) -> None:
        c = self.config
        if not c.ac_standardize_instructions or bool(self.instruction_stats_set):
            return
        # no held-out instructions; for task ids the same standardisation keeps raw ids (up to ~30) in range
        train = [text for name in PLAY_TASKS for text in get_task(name).train_instructions]
        self.actor_critic.set_instruction_stats(self.embed_ac_instructions(train))
        self.instruction_stats_set.fill_(True)

    def _actor_critic_loss(self, batch, images, state, proprio_n, valid, metrics, tokens: Tensor | None = None) -> Tensor:
        """Imagination from start states of the batch's windows (+ behaviour cloning). ``tokens`` (B, T, K)
        skips tokenizing ``images`` (cached-token training passes them; ``images`` may then be None)."""
        c = self.config
        self._ensure_instruction_stats()
        b, dev = proprio_n.shape[0], proprio_n.device
        if tokens is None:
            tokens = self._tokenize(images, proprio_n)
        # start states drawn uniformly among each window's valid frames
        n_valid = valid.long().sum(1).clamp(min=1)
        t0 = (torch.rand(b, device=dev) * n_valid).long()
        ar = torch.arange(b, device=dev)
        start_tokens, start_pro = tokens[ar, t0], proprio_n[ar, t0]
        scene = self._scene(batch)
        tasks = self._batch_tasks(batch)
        off = self._registry_off(tasks, batch)
        if off:
            self._notice("goal_relabel", f"directive relabeling is off: {off}")
        task_ids, texts = self._goal_instructions(tasks.ids, list(batch["task"]), registry=not off)
        lang_wm = self.embed_instructions(texts, task_ids=task_ids)
        lang_ac = self.embed_ac_instructions(texts, task_ids=task_ids)
        out = imagine(
            self.world_model,
            self._imagination_policy(lang_ac),
            start_tokens,
            lang_wm,
            c.horizon,
            start_proprio=start_pro,
            start_scene=None if scene is None else scene[ar, t0],
            proprio_decoder=None if self.world_model.config.has_proprio_head else self._decode_proprio,
            action_transform=self._act_out,
        )
        imagined = ImaginedBatch.from_imagine(out, self.tokenizer.embed)
        imagined.lang = lang_ac
        imagined.proprio = self.ac_proprio(out.tokens, imagined.proprio)
        if c.reward_from_state and out.scene is not None and out.proprio is not None:
            raw = self.unnormalize_proprio(out.proprio)
            imagined.rewards = reward_torch(task_ids[:, None].expand(-1, c.horizon), raw[:, 1:], out.scene[:, 1:],
                                            out.scene[:, :-1], c.reward_geometry)
        bc = None
        if c.bc_weight > 0:
            # behaviour cloning on the recorded (observation, instruction, action) pairs
            lang_real = self.embed_ac_instructions(list(batch["task"]), task_ids=tasks.ids)
            k = valid.shape[1]
            acts = batch["action"][:, :k]
            sel = valid & ~batch.get("action_is_pad", torch.zeros_like(valid))[:, :k]
            if c.bc_online_successes_only and IMITATE_KEY in batch:
                sel = sel & batch[IMITATE_KEY][:, :k].bool()  # online rollouts: only up to their success
            metrics["bc_frames"] = float(sel.sum())
            if bool(sel.any()):
                with torch.no_grad():
                    emb = self.tokenizer.embed(tokens[sel])
                bc = BCBatch(obs_emb=emb, lang=lang_real[:, None].expand(-1, k, -1)[sel],
                             proprio=self.ac_proprio(tokens[sel], proprio_n[sel], emb), actions=acts[sel])
        loss, m = self.actor_critic.compute_loss(imagined, bc)
        metrics.update({f"ac_{k}": v for k, v in m.items()})
        if c.ac_scene_input:
            loss = loss + c.scene_probe_weight * self._scene_probe_loss(tokens, scene, valid, metrics)
        return loss

    def _scene_probe_loss(self, tokens: Tensor, scene: Tensor | None, valid: Tensor, metrics: dict) -> Tensor:
        """MSE of the scene probe on the real frames' recorded articulated scene state (normalised)."""
        if scene is None:
            raise KeyError(f"ac_scene_input needs {self.spec.scene_key!r} (observation.scene_state) in the training batch "
                           "(the recorded scene state)")
        k = valid.shape[1]
        target = (scene[:, :k, :SCENE_PROBE_DIMS].float() - self.scene_mean) / self.scene_std
        with torch.no_grad():
            emb = self._embed_any(tokens[:, :k][valid])
        pred = self.scene_probe(emb)
        mse = ((pred - target[valid]) ** 2).mean()
        metrics["scene_probe_mse"] = mse.item()
        return mse

    def _imagination_policy(self, lang_ac: Tensor):
        fn = self.actor_critic.policy_fn(self.tokenizer.embed)

        def policy(inp):
            inp.lang = lang_ac  # the actor-critic may read another instruction encoding (LIMT:nlac)
            if self.config.ac_scene_input:
                inp = dataclasses.replace(inp, proprio=self.ac_proprio(inp.tokens, inp.proprio))
            return fn(inp)

        return policy

    def _decode_proprio(self, tokens: Tensor) -> Tensor:
        return self.tokenizer.decode_tokens(tokens).proprio

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        self._check_batch(batch, [self.spec.image_key, STATE_KEY, "task"])
        images, state = self._images(batch), batch[STATE_KEY]
        if images.dim() == 5:
            images, state = images[:, -1], state[:, -1]
        texts = batch["task"]
        if isinstance(texts, str):
            texts = [texts] * images.shape[0]
        if len(texts) != images.shape[0] or any(not t for t in texts):
            raise ValueError(f"LIMT.select_action needs one non-empty instruction per observation in batch['task'], got {texts!r}")
        proprio_n = self.normalize_proprio(state.float())
        tokens = self.tokenizer.encode(images.float(), proprio_n).tokens
        emb = self.tokenizer.embed(tokens)
        ids = None
        if TASK_ID_KEY in batch or TASK_INDEX_KEY in batch:  # task-id encoders: ids given with the observation
            ids = self._batch_tasks({**batch, "task": list(texts)}).ids
        lang = self.embed_ac_instructions(list(texts), task_ids=ids)
        if self.config.plan_samples > 0 and not kwargs.get("sample", False):
            return self._act_out(self.plan(tokens, proprio_n, list(texts), lang))
        # ``sample=True`` (the online loop's data collection) draws from the actor's distribution; default: its mode
        action = self.actor_critic.act(emb, lang, self.ac_proprio(tokens, proprio_n, emb),
                                       deterministic=not kwargs.get("sample", False))
        return self._act_out(action)[:, None]

    @torch.no_grad()
    def plan(self, tokens: Tensor, proprio_n: Tensor, texts: list[str], lang_ac: Tensor) -> Tensor:
        """CEM with the world model: (B, K) start tokens -> (B, plan_execute_steps, A) actions to execute."""
        return self.plan_sequence(tokens, proprio_n, texts, lang_ac)[0][:, : self.config.plan_execute_steps]

    @torch.no_grad()
    def plan_sequence(self, tokens: Tensor, proprio_n: Tensor, texts: list[str], lang_ac: Tensor
                      ) -> tuple[Tensor, Tensor, Tensor]:
        """CEM with the world model: the best (B, H, A) sequence, its score (B,) and the actor's score (B,).

        Candidates are H-step sequences around the actor's own imagined sequence (kept as one candidate, so
        the plan can only improve on the actor as the world model judges it); each is scored by its imagined
        discounted reward plus gamma^H times the critic's value of the last imagined state."""
        c = self.config
        b, h, n, e = tokens.shape[0], c.horizon, c.plan_samples, c.plan_elites
        lang_wm = self.embed_instructions(texts)
        decoder = None if self.world_model.config.has_proprio_head else self._decode_proprio
        guide = imagine(self.world_model, self._imagination_policy(lang_ac), tokens, lang_wm, h, start_proprio=proprio_n,
                        proprio_decoder=decoder, greedy=True, deterministic_policy=True, action_transform=self._act_out)
        mean = guide.actions.clamp(-1, 1)  # (B, H, A)
        std = torch.full_like(mean, c.plan_std)
        best, best_score, actor_score = mean, None, None
        for _ in range(c.plan_iterations):
            cand = (mean[:, None] + std[:, None] * torch.randn(b, n, *mean.shape[1:], device=mean.device)).clamp(-1, 1)
            cand[:, 0] = best  # the actor's sequence first, then the best so far
            score = self.plan_scores(tokens, proprio_n, lang_wm, lang_ac, cand)
            top = score.argmax(1)
            if best_score is None:
                best_score = score.new_full((b,), -float("inf"))
            better = score[torch.arange(b), top] > best_score
            best = torch.where(better[:, None, None], cand[torch.arange(b), top], best)
            best_score = torch.maximum(best_score, score[torch.arange(b), top])
            if actor_score is None:
                actor_score = score[:, 0]
            elite = cand.gather(1, score.topk(e, dim=1).indices[..., None, None].expand(-1, -1, *mean.shape[1:]))
            mean, std = elite.mean(1), elite.std(1).clamp(min=0.05)
        return best, best_score, actor_score

    @torch.no_grad()
    def plan_scores(self, tokens: Tensor, proprio_n: Tensor, lang_wm: Tensor, lang_ac: Tensor, cand: Tensor) -> Tensor:
        """(B, N) imagined discounted reward + gamma^H critic value of candidate sequences (B, N, H, A)."""
        c = self.config
        b, n, h = cand.shape[:3]
        rep = lambda x: x.repeat_interleave(n, 0)  # noqa: E731  (B, ...) -> (B * n, ...)
        decoder = None if self.world_model.config.has_proprio_head else self._decode_proprio
        out = imagine(self.world_model, open_loop_policy(self._act_out(cand.reshape(b * n, h, -1))), rep(tokens),
                      rep(lang_wm), h, start_proprio=rep(proprio_n), proprio_decoder=decoder, greedy=True)
        last_pro = None if out.proprio is None else self.ac_proprio(out.tokens[:, -1], out.proprio[:, -1])
        value = self.actor_critic.value(self.tokenizer.embed(out.tokens[:, -1]), rep(lang_ac), last_pro)
        disc = c.gamma ** torch.arange(h, dtype=cand.dtype, device=cand.device)
        return ((out.rewards * disc).sum(1) + c.gamma**h * value).reshape(b, n)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        if not self._action_queue:
            self._action_queue.extend(self.predict_action_chunk(batch, **kwargs).transpose(0, 1))
        return self._action_queue.popleft()

    # ------------------------------------------------------------------ hub
    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None, **kwargs):
        from .hub import make_model_card

        return make_model_card(self.config, dataset_repo_id, license, tags, cfg=cfg, dataset_meta=dataset_meta)

    def push_model_to_hub(self, cfg, peft_model=None, state_dict=None, dataset_meta=None):
        from .hub import hub_errors_as_messages

        with hub_errors_as_messages(self.config.repo_id):
            return super().push_model_to_hub(cfg, peft_model=peft_model, state_dict=state_dict, dataset_meta=dataset_meta)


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
        log.warning("LIMT: relabeling and D_filtered are off (the dataset's own rewards and tasks are used): %s", reason)
    return reason


def _fit_instruction_classifier(x: Tensor, y: Tensor, n_classes: int, weight_decay: float = 0.1):
    """Multinomial logistic regression on standardised embeddings (deterministic: zero init, L-BFGS).
    Returns (mean, std, W, b). Fitted on the training paraphrases only, in well under a second."""
    # evaluation may run under torch.inference_mode: fit outside it, on plain copies of the inputs
    with torch.inference_mode(False), torch.enable_grad():
        x, y = x.detach().clone(), y.detach().clone()
        mean, std = x.mean(0), x.std(0) + 1e-6
        z = (x - mean) / std
        w = torch.zeros(x.shape[1], n_classes, requires_grad=True)
        b = torch.zeros(n_classes, requires_grad=True)
        opt = torch.optim.LBFGS([w, b], max_iter=300)

        def closure():
            opt.zero_grad()
            loss = torch.nn.functional.cross_entropy(z @ w + b, y) + weight_decay * (w ** 2).sum()
            loss.backward()
            return loss

        opt.step(closure)
    return mean, std, w.detach(), b.detach()


def binarize_gripper(action: Tensor) -> Tensor:
    """The env boundary's rule: gripper >= 0 -> +1 (open), else -1 (close)."""
    a = action.clone()
    a[..., -1] = torch.where(a[..., -1] >= 0, 1.0, -1.0)
    return a


def _task_of_instruction_strict(text: str) -> str:
    name = task_of_instruction(text)
    if name is None:
        raise ValueError(f"instruction {text!r} is not in the task registry; integer task ids (LIMT:nl/nlac) need a "
                         f"registry instruction or the sample's task id ({TASK_ID_KEY} or LeRobot's {TASK_INDEX_KEY})")
    return name
