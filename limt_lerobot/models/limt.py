"""LIMTModel: tokenizer, world model, actor-critic, instruction front-end and scene probe as one ``nn.Module``.

Every training loss goes through :meth:`LIMTModel.compute_loss` on a :class:`LIMTBatch` (windows of
T = H + 1 steps) and a stage:

* ``tokenizer``: the tokenizer's reconstruction loss (L1, LPIPS, commitment, proprio);
* ``world_model``: + the world model's losses, non-target samples relabeled to a target task (the paper's
  relabeling: one of its instructions, rewards recomputed from the stored state by the task registry);
* ``filtered``: the same on target-task samples only (D_filtered);
* ``actor_critic``: imagination from start states of the batch, directive relabeling (probability
  1 - p, weights w), lambda-returns, optional behaviour cloning and scene probe;
* ``online``: tokenizer, world model (D_filtered rules) and actor-critic together (``online_frozen`` drops
  parts).

``lerobot-train`` (through ``LIMTPolicy.forward``) and the online learner call it; nothing else computes a
loss. Acting: :meth:`act` (the actor, or CEM planning with ``planning.samples``), :meth:`imagine`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from limt_lerobot.models.actor_critic import ActorCritic, BCBatch, ImaginedBatch
from limt_lerobot.models.imagination import ImagineOutput, imagine, open_loop_policy
from limt_lerobot.models.instructions import (
    InstructionFrontEnd,
    relabel_goals,
    relabel_targets,
    training_instructions,
)
from limt_lerobot.models.tokenizer import Tokenizer
from limt_lerobot.models.world_model import WorldModel
from limt_lerobot.tasks import scene as S
from limt_lerobot.tasks.registry import task_index
from limt_lerobot.tasks.rewards import reward_torch

STAGES = ("tokenizer", "world_model", "filtered", "actor_critic", "online")
SCENE_PROBE_DIMS = 6  # the articulated part of scene_state: drawer, slider, button, switch, lightbulb, LED


@dataclass
class PlanningConfig:
    """CEM planning with the world model at inference (departure: the paper's stated limitation).

    Args:
        samples: candidate H-step action sequences per iteration; 0 = act with the actor.
        iterations: CEM iterations.
        elites: best candidates refitted per iteration.
        std: initial std of the candidates around the actor's own imagined sequence.
        execute_steps: actions of a plan executed before replanning.
    """

    samples: int = 0
    iterations: int = 2
    elites: int = 8
    std: float = 0.5
    execute_steps: int = 4

    def check(self, horizon: int) -> None:
        if self.samples and not (
            0 < self.elites <= self.samples
            and self.iterations >= 1
            and 1 <= self.execute_steps <= horizon
            and self.std > 0
        ):
            raise ValueError(
                f"planning needs 0 < elites ({self.elites}) <= samples ({self.samples}), iterations >= 1, "
                f"1 <= execute_steps ({self.execute_steps}) <= horizon ({horizon}) and std > 0"
            )


@dataclass
class LIMTBatch:
    """Windows of T = H + 1 steps, as the model trains on them (raw, un-normalised values).

    ``tokens`` may be given instead of ``images`` (a token cache); ``compute_loss`` writes the tokens it
    computes back here, so a caller can cache them.
    """

    state: Tensor  # (B, T, S) raw proprioception
    actions: Tensor  # (B, T, A)
    valid: Tensor  # (B, T) bool: a real frame (False: padding after the episode's end)
    action_valid: Tensor  # (B, T) bool: a real action
    texts: list[str]  # (B,) the instruction of each window
    task_ids: Tensor  # (B,) long: registry ids, else the dataset's task index
    relabel_off: str | None = None  # why the task registry cannot relabel this batch (None: it can)
    images: Tensor | None = None  # (B, T, 3, S, S) float in [0, 1], at the tokenizer's resolution
    tokens: Tensor | None = None  # (B, T, K) long
    rewards: Tensor | None = None  # (B, T) the dataset's rewards; None: computed by the registry
    scene: Tensor | None = None  # (B, T, 24) CALVIN scene_obs layout
    imitate: Tensor | None = None  # (B, T) bool: frames behaviour cloning may imitate (online rollouts)

    @property
    def size(self) -> int:
        return self.state.shape[0]

    def head(self, n: int) -> "LIMTBatch":
        """The first ``n`` windows (a shuffled loader's batch: a random subset)."""
        if n >= self.size:
            return self
        cut = lambda x: None if x is None else x[:n]  # noqa: E731
        return LIMTBatch(
            state=self.state[:n],
            actions=self.actions[:n],
            valid=self.valid[:n],
            action_valid=self.action_valid[:n],
            texts=self.texts[:n],
            task_ids=self.task_ids[:n],
            relabel_off=self.relabel_off,
            images=cut(self.images),
            tokens=cut(self.tokens),
            rewards=cut(self.rewards),
            scene=cut(self.scene),
            imitate=cut(self.imitate),
        )


class LIMTModel(nn.Module):
    """The method. ``config`` is a ``LIMTConfig`` (any object with its fields); ``proprio_stats`` /
    ``scene_stats`` are {"mean", "std"} of the dataset's state and scene state."""

    def __init__(self, config, proprio_stats: dict | None = None, scene_stats: dict | None = None):
        super().__init__()
        self.config = c = config
        self.tokenizer = Tokenizer(c.tokenizer_config)
        self.world_model = WorldModel(c.world_model_config)
        self.actor_critic = ActorCritic(c.actor_critic_config)
        d = self.tokenizer.config.proprio_dim
        self.register_buffer("proprio_mean", torch.zeros(d))
        self.register_buffer("proprio_std", torch.ones(d))
        self.register_buffer("instruction_stats_set", torch.zeros((), dtype=torch.bool))
        if proprio_stats is not None:
            self.proprio_mean.copy_(torch.as_tensor(proprio_stats["mean"], dtype=torch.float32).reshape(d))
            self.proprio_std.copy_(
                torch.as_tensor(proprio_stats["std"], dtype=torch.float32).reshape(d).clamp(min=1e-3)
            )
        if c.ac_scene_input:
            self._build_scene_probe(scene_stats)
        self.language = InstructionFrontEnd(c.language)
        self._relabel_goals: tuple[Tensor, Tensor] | None = None  # from the bank, on first use
        self.__dict__["_lpips"] = (
            None  # a fixed metric network, kept out of the module tree and the checkpoint
        )
        self.register_buffer(
            "target_ids", torch.tensor([task_index(t) for t in c.target_tasks]), persistent=False
        )

    # ------------------------------------------------------------------ parts
    def _build_scene_probe(self, scene_stats: dict | None) -> None:
        c = self.config
        k = self.tokenizer.config.num_tokens
        self.scene_probe = nn.Sequential(
            nn.Flatten(-2),
            nn.Linear(k * c.tokenizer.embed_dim, 256),
            nn.ELU(),
            nn.Linear(256, SCENE_PROBE_DIMS),
        ).to(self.proprio_mean.device)
        mean, std = torch.zeros(SCENE_PROBE_DIMS), torch.ones(SCENE_PROBE_DIMS)
        if scene_stats is not None:
            mean = torch.as_tensor(scene_stats["mean"], dtype=torch.float32).flatten()[:SCENE_PROBE_DIMS]
            std = (
                torch.as_tensor(scene_stats["std"], dtype=torch.float32)
                .flatten()[:SCENE_PROBE_DIMS]
                .clamp(min=1e-2)
            )
        self.register_buffer("scene_mean", mean.clone().to(self.proprio_mean.device))
        self.register_buffer("scene_std", std.clone().to(self.proprio_mean.device))

    def load_parts(self, other: "LIMTModel", parts) -> None:
        """Take ``parts`` of another model: ``tokenizer`` (with the proprioception statistics it encodes with) and
        ``world_model`` (which needs the tokenizer it predicts the tokens of). Each part's config, and for the world
        model the instruction encoder it reads, must be the same: a ValueError names what differs."""
        parts = set(parts)
        if (
            not parts
            or parts - {"tokenizer", "world_model"}
            or ("world_model" in parts and "tokenizer" not in parts)
        ):
            raise ValueError(
                f"parts must be ['tokenizer'] or ['tokenizer', 'world_model'], got {sorted(parts)}"
            )
        diff = {}
        for part in sorted(parts):
            mine, theirs = (
                dataclasses.asdict(getattr(self, part).config),
                dataclasses.asdict(getattr(other, part).config),
            )
            diff.update({f"{part}.{k}": (mine[k], theirs.get(k)) for k in mine if mine[k] != theirs.get(k)})
        if "world_model" in parts and self.config.language.encoder != other.config.language.encoder:
            diff["language.encoder"] = (self.config.language.encoder, other.config.language.encoder)
        if diff:
            raise ValueError(f"the shared parts' configs differ (this model, the other): {diff}")
        self.tokenizer.load_state_dict(other.tokenizer.state_dict())
        self.proprio_mean.copy_(other.proprio_mean)
        self.proprio_std.copy_(other.proprio_std)
        if "world_model" in parts:
            self.world_model.load_state_dict(other.world_model.state_dict())

    def reset_actor_critic(self, scene_stats: dict | None = None) -> None:
        """A fresh actor-critic (and scene probe) from the current config."""
        self.actor_critic = ActorCritic(self.config.actor_critic_config).to(self.proprio_mean.device)
        if self.config.ac_scene_input:
            self._build_scene_probe(scene_stats)
        self.instruction_stats_set.fill_(False)

    @property
    def lpips(self):
        if self._lpips is None:
            from limt_lerobot.models.perceptual import LPIPS

            self.__dict__["_lpips"] = LPIPS().to(self.proprio_mean.device)
        return self._lpips

    def actor_critic_parameters(self) -> list[nn.Parameter]:
        """What the actor-critic stage trains: the actor-critic and the scene probe it reads."""
        extra = list(self.scene_probe.parameters()) if self.config.ac_scene_input else []
        return list(self.actor_critic.trainable_parameters()) + extra

    def optim_groups(self) -> list[dict]:
        """Adam parameter groups with each part's learning rate (weight decay on the world model's Linear weights)."""
        c = self.config
        decay, no_decay = [], []
        for mod in self.world_model.modules():
            for pname, p in mod.named_parameters(recurse=False):
                (decay if isinstance(mod, nn.Linear) and pname == "weight" else no_decay).append(p)
        wm = self.world_model.config
        return [
            {"params": list(self.tokenizer.parameters()), "lr": c.tokenizer.learning_rate},
            {"params": decay, "lr": wm.learning_rate, "weight_decay": wm.weight_decay},
            {"params": no_decay, "lr": wm.learning_rate, "weight_decay": 0.0},
            {"params": self.actor_critic_parameters(), "lr": c.actor_critic.learning_rate},
        ]

    def tokenizer_trains(self, stage: str) -> bool:
        """Whether ``stage`` updates the tokenizer (tokens computed before an update are then stale)."""
        if stage == "tokenizer":
            return True
        if stage in ("world_model", "filtered"):
            return self.config.train_tokenizer_with_world_model
        return stage == "online" and "tokenizer" not in self.config.online_frozen

    def after_update(self, stage: str) -> None:
        """After every optimiser step: the target critic's schedule."""
        if stage in ("actor_critic", "online"):
            self.actor_critic.after_update()

    # ------------------------------------------------------------------ encoding
    def normalize_proprio(self, state: Tensor) -> Tensor:
        return (state - self.proprio_mean) / self.proprio_std

    def unnormalize_proprio(self, proprio: Tensor) -> Tensor:
        return proprio * self.proprio_std + self.proprio_mean

    @torch.no_grad()
    def tokenize(self, images: Tensor, proprio_n: Tensor) -> Tensor:
        """(..., 3, S, S) images and (..., P) normalised proprio -> (..., K) tokens, no gradient."""
        lead = images.shape[:-3]
        enc = self.tokenizer.encode(
            images.reshape(-1, *images.shape[-3:]), proprio_n.reshape(-1, proprio_n.shape[-1])
        )
        return enc.tokens.view(*lead, -1)

    def embed_tokens(self, tokens: Tensor) -> Tensor:
        """(..., K) token ids -> (..., K, d_enc)."""
        flat = self.tokenizer.embed(tokens.reshape(-1, tokens.shape[-1]))
        return flat.reshape(*tokens.shape, flat.shape[-1])

    def decode_proprio(self, tokens: Tensor) -> Tensor:
        return self.tokenizer.decode_tokens(tokens).proprio

    def embed_instructions(self, texts: list[str], task_ids: Tensor | None = None) -> Tensor:
        """The world model's instruction embeddings (B, dim)."""
        return self.language.embed_world_model(list(texts), task_ids, self.proprio_mean.device)

    def embed_ac_instructions(
        self, texts: list[str], task_ids: Tensor | None = None, jitter: bool = False
    ) -> Tensor:
        """The actor-critic's instruction embeddings (B, dim); ``jitter``: with ``language.paraphrase_noise`` (the
        training losses' inputs, never acting's)."""
        emb = self.language.embed_actor_critic(list(texts), task_ids, self.proprio_mean.device)
        return self.language.jitter(emb) if jitter else emb

    def ac_proprio(
        self, tokens: Tensor, proprio_n: Tensor | None, emb: Tensor | None = None
    ) -> Tensor | None:
        """The actor-critic's proprio input: normalised proprio, with ``ac_scene_input`` followed by the scene
        probe's estimate from the tokens (detached: the actor-critic does not train the probe)."""
        if not self.config.ac_scene_input or proprio_n is None:
            return proprio_n
        with torch.no_grad():
            scene = self.scene_probe(self.embed_tokens(tokens) if emb is None else emb)
        return torch.cat([proprio_n, scene], -1)

    def act_out(self, action: Tensor) -> Tensor:
        """The env boundary: binarised gripper (>= 0 -> +1) for CALVIN-layout actions, else clamped to [-1, 1]."""
        if self.config.gripper_is_binary:
            a = action.clone()
            a[..., -1] = S.gripper_command(a[..., -1])
            return a
        return action.clamp(-1, 1)

    def _ensure_instruction_stats(self) -> None:
        if not self.config.language.standardize or bool(self.instruction_stats_set):
            return
        # the training dataset's instructions only (never held-out ones)
        self.actor_critic.set_instruction_stats(self.embed_ac_instructions(self.language.training_texts()))
        self.instruction_stats_set.fill_(True)

    # ------------------------------------------------------------------ losses
    def compute_loss(self, batch: LIMTBatch, stage: str, update: int = 0) -> tuple[Tensor, dict]:
        """The loss of update number ``update`` in ``stage`` and its metrics (``update`` schedules the LPIPS term:
        every ``tokenizer.perceptual_every``-th); raises FloatingPointError on a non-finite loss."""
        if stage not in STAGES:
            raise ValueError(f"unknown LIMT stage {stage!r}; stages: {STAGES}")
        metrics: dict[str, float] = {}
        frozen = set(self.config.online_frozen) if stage == "online" else set()
        zero = batch.state.new_zeros(())
        loss = zero
        if self.tokenizer_trains(stage) and batch.images is not None:
            loss = loss + self.tokenizer_loss(batch, metrics, update)
        if stage in ("world_model", "filtered", "online") and "world_model" not in frozen:
            if batch.valid.shape[1] < 2:
                raise ValueError("LIMT world-model stages need windows of frames (H + 1 steps per sample)")
            loss = loss + self.world_model_loss(batch, "filtered" if stage == "online" else stage, metrics)
        if stage in ("actor_critic", "online"):
            loss = loss + self.actor_critic_loss(batch, metrics)
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"LIMT: the {stage} loss became {loss.item()} (components: "
                f"{ {k: round(v, 4) for k, v in metrics.items()} }); lower the learning rates or check the dataset "
                "for NaN/inf values"
            )
        if not loss.requires_grad and torch.is_grad_enabled():
            # nothing to learn in this batch (no target-task window in a filtered batch): a zero loss that still
            # reaches the parameters, so that any trainer (LeRobot's calls backward) can take the step
            loss = loss + sum((p.sum() * 0.0 for p in self.parameters() if p.requires_grad), zero)
        metrics["loss"] = loss.item()
        return loss, metrics

    def batch_tokens(self, batch: LIMTBatch) -> Tensor:
        """(B, T, K) tokens of the batch's frames: given ones, else computed (and stored in ``batch.tokens``)."""
        if batch.tokens is None:
            if batch.images is None:
                raise ValueError("LIMTBatch needs images or tokens")
            batch.tokens = self.tokenize(batch.images, self.normalize_proprio(batch.state))
        return batch.tokens

    def tokenizer_loss(self, batch: LIMTBatch, metrics: dict, update: int = 0) -> Tensor:
        tc = self.config.tokenizer
        flat_img, flat_pro = batch.images[batch.valid], self.normalize_proprio(batch.state[batch.valid])
        if tc.foreground_weight != 1.0 and not bool(self.tokenizer.has_background):
            # the static scene: per-pixel median of the first batch's frames (the arm moves, the desk stays)
            self.tokenizer.set_background(flat_img)
        n = min(tc.batch_size, flat_img.shape[0])
        idx = torch.randperm(flat_img.shape[0], device=flat_img.device)[:n]
        use_lpips = tc.perceptual_weight > 0 and update % max(1, tc.perceptual_every) == 0
        loss, m = self.tokenizer.compute_loss(flat_img[idx], flat_pro[idx], self.lpips if use_lpips else None)
        metrics.update({f"tok_{k}": v for k, v in m.items()})
        return loss

    def step_rewards(self, batch: LIMTBatch) -> tuple[Tensor, Tensor, Tensor]:
        """Rewards (B, T), ends (B, T) and step validity (B, T) of the windows. Rewards are the batch's, else
        computed by the task registry from the stored states (then the last step, whose next frame is outside the
        window, is not valid)."""
        valid, t = batch.valid, batch.valid.shape[1]
        step_valid = valid & batch.action_valid[:, :t]
        if batch.rewards is not None:
            rewards = batch.rewards.reshape(batch.size, -1)[:, :t].float()
        else:
            if batch.relabel_off:
                raise KeyError(
                    f"LIMT: the batch has no rewards, and the task registry cannot compute them: "
                    f"{batch.relabel_off}"
                )
            rewards = self.registry_rewards(batch, batch.task_ids)
            step_valid = step_valid.clone()
            step_valid[:, -1] = False
        nxt_valid = torch.cat([valid[:, 1:], torch.zeros_like(valid[:, :1])], 1)
        ends = valid & ~nxt_valid  # frame t is the episode's last (unknown for the window's last step: 0)
        ends[:, -1] = False
        return rewards, ends, step_valid

    def registry_rewards(self, batch: LIMTBatch, task_ids: Tensor) -> Tensor:
        """(B, T) rewards of ``task_ids`` recomputed from the stored states (the last step: 0)."""
        state, scene, t = batch.state, batch.scene, batch.valid.shape[1]
        rewards = state.new_zeros(state.shape[:2])
        rewards[:, :-1] = reward_torch(
            task_ids[:, None].expand(-1, t - 1),
            state[:, 1:, :7].float(),
            scene[:, 1:].float(),
            scene[:, :-1].float(),
            self.config.reward_geometry,
        )
        return rewards

    def world_model_targets(self, batch: LIMTBatch, stage: str, metrics: dict | None = None):
        """Rewards, ends, step validity, task ids and instructions the world model learns from in ``stage``:
        ``world_model`` relabels non-target samples to a target task (one of its training instructions, rewards
        recomputed by the registry), ``filtered`` keeps target-task samples only. Both need the registry
        (``batch.relabel_off`` None); without it the batch is used as is."""
        metrics = {} if metrics is None else metrics
        rewards, ends, step_valid = self.step_rewards(batch)
        task_ids, texts = batch.task_ids, list(batch.texts)
        is_target = torch.isin(task_ids, self.target_ids)
        goals = self.relabel_goal_ids()[0].to(task_ids.device)
        if stage == "world_model" and not batch.relabel_off and not bool(is_target.all()) and len(goals):
            relabel = ~is_target
            new = goals[torch.randint(len(goals), (int(relabel.sum()),), device=task_ids.device)]
            task_ids = task_ids.clone()
            task_ids[relabel] = new
            bank = self.language.instructions
            for i, text in zip(relabel.nonzero().flatten().tolist(), training_instructions(new, bank)):
                texts[i] = text
            rewards = torch.where(relabel[:, None], self.registry_rewards(batch, task_ids), rewards)
            step_valid = step_valid.clone()
            step_valid[relabel, -1] = False  # the last step's reward needs the frame after the window
            metrics["relabeled_frac"] = float(relabel.float().mean())
        elif stage == "filtered" and not batch.relabel_off:
            step_valid = step_valid & is_target[:, None]
            metrics["filtered_frac"] = float(is_target.float().mean())
        return rewards, ends, step_valid, task_ids, texts

    def world_model_loss(self, batch: LIMTBatch, stage: str, metrics: dict) -> Tensor:
        """The world model's losses on :meth:`world_model_targets`; the first ``world_model.batch_size`` windows
        of the batch are used."""
        batch = batch.head(self.config.world_model.batch_size)
        tokens = self.batch_tokens(batch)
        rewards, ends, step_valid, task_ids, texts = self.world_model_targets(batch, stage, metrics)
        if not bool(step_valid.any()):
            return batch.state.new_zeros(())
        step_valid = torch.cumprod(
            step_valid.long(), 1
        ).bool()  # a step is valid only if all earlier ones are
        lang = self.embed_instructions(texts, task_ids)
        proprio_n = self.normalize_proprio(batch.state)
        proprio_next = torch.cat([proprio_n[:, 1:], torch.full_like(proprio_n[:, :1], float("nan"))], 1)
        loss, m = self.world_model.compute_loss(
            tokens,
            batch.actions[:, : tokens.shape[1]],
            lang,
            rewards,
            ends,
            step_valid,
            proprio_next=proprio_next,
        )
        metrics.update({f"wm_{k}": v for k, v in m.items()})
        return loss

    def goal_instructions(self, batch: LIMTBatch) -> tuple[Tensor, list[str]]:
        """Directive relabeling (``relabel_goals``) with probability 1 - p, weights w; tasks the registry does not
        know keep their own goals."""
        if batch.relabel_off:
            return batch.task_ids.clone(), list(batch.texts)
        goals, weights = (t.to(batch.task_ids.device) for t in self.relabel_goal_ids())
        tid, texts, _ = relabel_goals(
            batch.task_ids,
            batch.texts,
            goals,
            weights,
            self.config.relabel_probability,
            self.language.instructions,
        )
        return tid, texts

    def relabel_goal_ids(self) -> tuple[Tensor, Tensor]:
        """Registry ids and weights w of the target tasks a relabeled goal can be: those the training bank names."""
        if self._relabel_goals is None:
            c = self.config
            self._relabel_goals = relabel_targets(self.language.instructions, c.target_tasks, c.task_weights)
        return self._relabel_goals

    def actor_critic_loss(self, batch: LIMTBatch, metrics: dict) -> Tensor:
        """Imagination from ``actor_critic.batch_size`` start states drawn among the batch's valid frames
        (directive relabeling), plus behaviour cloning on the recorded frames and the scene probe."""
        c = self.config
        self._ensure_instruction_stats()
        tokens = self.batch_tokens(batch)
        proprio_n = self.normalize_proprio(batch.state)
        if not c.actor_critic.imagination:
            return self.bc_control_loss(batch, tokens, proprio_n, metrics)
        valid = batch.valid
        frames = valid.nonzero()  # (F, 2) window, step
        pick = frames[torch.randint(len(frames), (c.actor_critic.batch_size,), device=frames.device)]
        w, t0 = pick[:, 0], pick[:, 1]
        task_ids, texts = self.goal_instructions(batch)
        task_ids, texts = task_ids[w], [texts[i] for i in w.tolist()]
        lang_wm = self.embed_instructions(texts, task_ids)
        lang_ac = self.embed_ac_instructions(texts, task_ids, jitter=True)
        out = self.imagine(
            tokens[w, t0],
            proprio_n[w, t0],
            lang_wm,
            lang_ac,
            start_scene=None if batch.scene is None else batch.scene[w, t0],
        )
        imagined = ImaginedBatch.from_imagine(out, self.tokenizer.embed)
        imagined.lang = lang_ac
        imagined.proprio = self.ac_proprio(out.tokens, imagined.proprio)
        loss, m = self.actor_critic.compute_loss(imagined, self._bc_batch(batch, tokens, proprio_n, metrics))
        metrics.update({f"ac_{k}": v for k, v in m.items()})
        if c.ac_scene_input:
            loss = loss + self.scene_probe_loss(batch, tokens, metrics)
        return loss

    def bc_control_loss(self, batch: LIMTBatch, tokens: Tensor, proprio_n: Tensor, metrics: dict) -> Tensor:
        """``actor_critic.imagination=false``: the BC term on the recorded frames (and the scene probe), nothing
        imagined; a batch with no frame worth imitating gives a zero loss on the actor's parameters."""
        c = self.config
        bc = self._bc_batch(batch, tokens, proprio_n, metrics)
        if bc is None:
            loss = sum(p.sum() * 0.0 for p in self.actor_critic.parameters())
            metrics.update(ac_bc_nll=0.0, ac_loss=0.0)
        else:
            loss, m = self.actor_critic.compute_loss(None, bc)
            metrics.update({f"ac_{k}": v for k, v in m.items()})
        if c.ac_scene_input:
            loss = loss + self.scene_probe_loss(batch, tokens, metrics)
        return loss

    def _bc_batch(self, batch: LIMTBatch, tokens: Tensor, proprio_n: Tensor, metrics: dict) -> BCBatch | None:
        """The recorded (observation, instruction, action) frames behaviour cloning imitates."""
        c = self.config
        if c.actor_critic.bc_weight <= 0:
            return None
        k = batch.valid.shape[1]
        sel = batch.valid & batch.action_valid[:, :k]
        if batch.imitate is not None:
            sel = (
                sel & batch.imitate[:, :k].bool()
            )  # online rollouts up to their success; no recorded random actions
        metrics["bc_frames"] = float(sel.sum())
        if not bool(sel.any()):
            return None
        lang_real = self.embed_ac_instructions(list(batch.texts), batch.task_ids, jitter=True)
        with torch.no_grad():
            emb = self.tokenizer.embed(tokens[sel])
        return BCBatch(
            obs_emb=emb,
            lang=lang_real[:, None].expand(-1, k, -1)[sel],
            proprio=self.ac_proprio(tokens[sel], proprio_n[sel], emb),
            actions=batch.actions[:, :k][sel],
        )

    def scene_probe_loss(self, batch: LIMTBatch, tokens: Tensor, metrics: dict) -> Tensor:
        """MSE of the scene probe on the recorded articulated scene state (normalised)."""
        if batch.scene is None:
            raise KeyError(
                "ac_scene_input needs the recorded scene state (observation.scene_state) in the batch"
            )
        valid, k = batch.valid, batch.valid.shape[1]
        target = (batch.scene[:, :k, :SCENE_PROBE_DIMS].float() - self.scene_mean) / self.scene_std
        with torch.no_grad():
            emb = self.embed_tokens(tokens[:, :k][valid])
        mse = ((self.scene_probe(emb) - target[valid]) ** 2).mean()
        metrics["scene_probe_mse"] = mse.item()
        return mse

    # ------------------------------------------------------------------ imagination and acting
    def imagination_policy(self, lang_ac: Tensor):
        """The actor as imagination's policy, reading ``lang_ac`` (the actor-critic's instruction encoding)."""
        fn = self.actor_critic.policy_fn(self.tokenizer.embed)

        def policy(inp):
            inp.lang = lang_ac
            if self.config.ac_scene_input:
                inp = dataclasses.replace(inp, proprio=self.ac_proprio(inp.tokens, inp.proprio))
            return fn(inp)

        return policy

    def imagine(
        self,
        start_tokens: Tensor,
        start_proprio: Tensor,
        lang_wm: Tensor,
        lang_ac: Tensor,
        horizon: int | None = None,
        **kwargs,
    ) -> ImagineOutput:
        """H imagined steps of the actor in the world model from (B, K) start tokens and normalised proprio."""
        decoder = None if self.world_model.config.has_proprio_head else self.decode_proprio
        return imagine(
            self.world_model,
            self.imagination_policy(lang_ac),
            start_tokens,
            lang_wm,
            horizon or self.config.horizon,
            start_proprio=start_proprio,
            proprio_decoder=decoder,
            action_transform=self.act_out,
            **kwargs,
        )

    @torch.no_grad()
    def act(
        self,
        images: Tensor,
        state: Tensor,
        texts: list[str],
        task_ids: Tensor | None = None,
        sample: bool = False,
    ) -> Tensor:
        """(B, 3, S, S) images, (B, S) raw state and instructions -> (B, n, A) actions at the env boundary: the
        actor's mode (``sample``: a draw from its distribution), or a CEM plan's first steps with planning on."""
        proprio_n = self.normalize_proprio(state.float())
        tokens = self.tokenize(images.float(), proprio_n)
        lang = self.embed_ac_instructions(texts, task_ids)
        if self.config.planning.samples > 0 and not sample:
            return self.act_out(self.plan(tokens, proprio_n, texts, lang))
        emb = self.tokenizer.embed(tokens)
        action = self.actor_critic.act(
            emb, lang, self.ac_proprio(tokens, proprio_n, emb), deterministic=not sample
        )
        return self.act_out(action)[:, None]

    @torch.no_grad()
    def plan(self, tokens: Tensor, proprio_n: Tensor, texts: list[str], lang_ac: Tensor) -> Tensor:
        """CEM with the world model: (B, K) start tokens -> (B, execute_steps, A) actions to execute."""
        return self.plan_sequence(tokens, proprio_n, texts, lang_ac)[0][
            :, : self.config.planning.execute_steps
        ]

    @torch.no_grad()
    def plan_sequence(
        self, tokens: Tensor, proprio_n: Tensor, texts: list[str], lang_ac: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """The best (B, H, A) sequence, its score (B,) and the actor's score (B,). Candidates are sequences around
        the actor's own imagined one (kept as a candidate, so the plan can only improve on the actor as the world
        model judges it), scored by imagined discounted reward + gamma^H critic value of the last state."""
        p, h = self.config.planning, self.config.horizon
        b, n, e = tokens.shape[0], p.samples, p.elites
        lang_wm = self.embed_instructions(texts)
        guide = self.imagine(tokens, proprio_n, lang_wm, lang_ac, h, greedy=True, deterministic_policy=True)
        mean = guide.actions.clamp(-1, 1)
        std = torch.full_like(mean, p.std)
        best, best_score, actor_score = mean, None, None
        ar = torch.arange(b)
        for _ in range(p.iterations):
            cand = (
                mean[:, None] + std[:, None] * torch.randn(b, n, *mean.shape[1:], device=mean.device)
            ).clamp(-1, 1)
            cand[:, 0] = best
            score = self.plan_scores(tokens, proprio_n, lang_wm, lang_ac, cand)
            top = score.argmax(1)
            if best_score is None:
                best_score = score.new_full((b,), -float("inf"))
            better = score[ar, top] > best_score
            best = torch.where(better[:, None, None], cand[ar, top], best)
            best_score = torch.maximum(best_score, score[ar, top])
            if actor_score is None:
                actor_score = score[:, 0]
            elite = cand.gather(
                1, score.topk(e, dim=1).indices[..., None, None].expand(-1, -1, *mean.shape[1:])
            )
            mean, std = elite.mean(1), elite.std(1).clamp(min=0.05)
        return best, best_score, actor_score

    @torch.no_grad()
    def plan_scores(
        self, tokens: Tensor, proprio_n: Tensor, lang_wm: Tensor, lang_ac: Tensor, cand: Tensor
    ) -> Tensor:
        """(B, N) imagined discounted reward + gamma^H critic value of candidate sequences (B, N, H, A)."""
        gamma = self.config.actor_critic.gamma
        b, n, h = cand.shape[:3]
        rep = lambda x: x.repeat_interleave(n, 0)  # noqa: E731  (B, ...) -> (B * n, ...)
        decoder = None if self.world_model.config.has_proprio_head else self.decode_proprio
        out = imagine(
            self.world_model,
            open_loop_policy(self.act_out(cand.reshape(b * n, h, -1))),
            rep(tokens),
            rep(lang_wm),
            h,
            start_proprio=rep(proprio_n),
            proprio_decoder=decoder,
            greedy=True,
        )
        last_pro = None if out.proprio is None else self.ac_proprio(out.tokens[:, -1], out.proprio[:, -1])
        value = self.actor_critic.value(self.tokenizer.embed(out.tokens[:, -1]), rep(lang_ac), last_pro)
        disc = gamma ** torch.arange(h, dtype=cand.dtype, device=cand.device)
        return ((out.rewards * disc).sum(1) + gamma**h * value).reshape(b, n)
