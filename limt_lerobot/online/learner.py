"""How the online phase trains one method: a ``Learner`` (the policy, its optimiser, one update) and the
mixture sampler it draws its batches from."""

from __future__ import annotations

from pathlib import Path

from limt_lerobot.online.sampling import MixtureSampler


class Learner:
    """How the loop trains and runs one method: a LeRobot policy, its optimiser and one update.

    ``update(batch)`` runs one optimiser step on a preprocessed batch and returns its metrics (floats, with
    ``loss`` and ``grad_norm``); ``act(batch)`` gives actions for an observation batch with instructions;
    ``actor(env_cfg, ...)`` gives the ``act(raw_obs, instructions)`` object the rollouts and the evaluation
    use; ``save(ckpt_dir, step)`` / ``load(ckpt_dir)`` write and restore the training state (optimizer, rng,
    step) beside ``policy.save_pretrained`` in LeRobot's layout.
    """

    def __init__(self, policy, policy_cfg):
        import torch

        self.policy, self.config = policy, policy_cfg
        preset = policy_cfg.get_optimizer_preset()
        self.optimizer = preset.build(policy.get_optim_params())
        self.clip = float(
            getattr(preset, "grad_clip_norm", None) or getattr(policy_cfg, "max_grad_norm", 10.0)
        )
        self.scheduler = None
        self._torch = torch

    def set_scheduler(self, scheduler_cfg, num_training_steps: int) -> None:
        """Step a LeRobot ``LRSchedulerConfig``'s scheduler after every update (before ``load`` on resume)."""
        self.scheduler = scheduler_cfg.build(self.optimizer, int(num_training_steps))

    @property
    def uses_online_data(self) -> bool:
        """False: the method learns from the offline dataset only, so the loop collects no rollouts."""
        return bool(getattr(self.config, "uses_online_data", True))

    @property
    def online_ratio(self) -> float | None:
        """A fixed share of online samples per batch once the buffer holds episodes; None: the paper's p_online."""
        v = getattr(self.config, "online_ratio", None)
        return None if v is None else float(v)

    def update(self, batch: dict) -> dict:
        from limt_lerobot.online.update_step import update_step

        return update_step(self.policy, self.optimizer, batch, self.clip, self.scheduler)

    def act(self, batch: dict, sample: bool = False):
        """Actions (B, 7) for a preprocessed observation batch (``task`` = the instructions); the mode unless
        ``sample``. Rollouts go through ``actor``, which adds the env's and the checkpoint's processors."""
        torch = self._torch
        was_training = self.policy.training
        self.policy.eval()
        try:
            with torch.inference_mode():
                return (
                    self.policy.select_action(batch, sample=True)
                    if sample
                    else self.policy.select_action(batch)
                )
        finally:
            self.policy.train(was_training)

    def actor(self, env_cfg, preprocessor=None, postprocessor=None, sample: bool = False):
        """An ``act(raw_obs, instructions) -> (N, 7)`` actor on the policy (``sample``: draw actions)."""
        from limt_lerobot.evaluation.rollouts import PolicyActor

        return PolicyActor(self.policy, env_cfg, preprocessor, postprocessor, sample=sample)

    def save(self, ckpt_dir: Path, step: int) -> None:
        """``ckpt_dir/pretrained_model`` (config + weights) and ``ckpt_dir/training_state`` (LeRobot's)."""
        from lerobot.common.train_utils import save_training_state

        self.policy.save_pretrained(Path(ckpt_dir) / "pretrained_model")
        save_training_state(Path(ckpt_dir), int(step), self.optimizer, self.scheduler)

    def load(self, ckpt_dir: Path) -> int:
        """Restore optimizer and rng state from ``ckpt_dir``; returns the step (the policy loads separately)."""
        from lerobot.common.train_utils import load_training_state

        step, self.optimizer, self.scheduler = load_training_state(
            Path(ckpt_dir), self.optimizer, self.scheduler
        )
        return int(step)


def make_learner(policy, policy_cfg) -> Learner:
    """The policy's own learner (``policy.make_learner(policy_cfg)``) if it has one, else the default."""
    factory = getattr(policy, "make_learner", None)
    return factory(policy_cfg) if callable(factory) else Learner(policy, policy_cfg)


def make_sampler(
    offline, buffer, policy_cfg, p_max: float, seed: int, online_ratio: float | None, in_memory: bool = False
):
    """The mixture sampler; with ``online_ratio`` the online share is fixed once the buffer holds episodes;
    ``in_memory``: frames decoded once and held in memory."""
    if online_ratio is None:
        return MixtureSampler(offline, buffer, policy_cfg, p_max, seed=seed, in_memory=in_memory)
    return FixedRatioSampler(
        offline, buffer, policy_cfg, p_max, seed=seed, online_ratio=online_ratio, in_memory=in_memory
    )


class FixedRatioSampler(MixtureSampler):
    """``MixtureSampler`` with a constant online share (RLPD's symmetric sampling for off-policy learners)."""

    def __init__(self, *args, online_ratio: float = 0.5, **kwargs):
        self.online_ratio = float(online_ratio)
        super().__init__(*args, **kwargs)

    @property
    def p_online(self) -> float:
        return self.online_ratio if self.n_online > 0 else 0.0
