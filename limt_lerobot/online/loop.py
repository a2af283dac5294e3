"""The online phase (the paper's Algorithm 1, last stage): ``limt train-online``.

Each epoch e = 1 .. ``epochs``:

1. **collect**: ``n_rollout`` rollouts of T = ``episode_steps`` steps, spread evenly over the target tasks
   (the remainder rotates with the epoch), vectorised (``envs_per_task`` sub-envs per task, all tasks
   stepped in lockstep with one policy call), with the *training* instructions, the policy sampling its
   actions; appended to the online buffer (``OUTPUT/online_buffer``, capped at ``n_max`` episodes);
2. **train**: ``steps_per_epoch`` updates on batches from the mixture of the offline (filtered) dataset and
   the buffer (``p_online = p_max |D_online| / n_max``, quarter-prioritised online episodes), with
   ``policy.config.online = True`` (LIMT: tokenizer, world model and actor-critic jointly), Adam with the
   policy's per-module learning rates, gradients clipped at the policy's ``max_grad_norm``, ``policy.update()``
   after every step (LIMT refreshes its target critic every ``critic_update_interval`` updates);
3. **evaluate** with the *validation* instructions: ``eval_episodes`` rollouts per task from fixed start
   states (the same every epoch), per-task and multi-task success;
4. **checkpoint**: ``OUTPUT/checkpoints/<step>/{pretrained_model, training_state}`` in LeRobot's layout
   (``policy.save_pretrained``, the processors, ``save_training_state``: optimizer, rng, step) plus
   ``training_state/loop_state.json`` (epoch, metrics history), renamed into place atomically, then the
   ``last`` link; then ``OUTPUT/metrics.json`` (the history) and ``OUTPUT/success_curves.png``.

Before epoch 1 the pretrained policy and a random policy are evaluated the same way (epoch 0 and the
baseline) and checkpoint 0 is written, so a resumed run always starts from a checkpoint.

**Resume** (``--resume true`` with the same ``--output_dir``): the policy, optimizer, rng and history come
from the last complete checkpoint; the buffer is reopened as it is on disk. A kill therefore loses at most
the epoch in progress: if its rollouts had reached the buffer (its newest chunk is tagged with the epoch),
they are kept and not collected again; the training steps of that epoch are redone from the checkpoint.
``OUTPUT/progress.json`` says what the run is doing (epoch, phase, step).

**Learners.** The loop trains any LeRobot policy through a small ``Learner`` (``update(batch)``, ``act(batch)``
and ``actor(env_cfg)`` for rollouts, ``save(ckpt_dir, step)`` / ``load(ckpt_dir)``):
the default one runs the policy's ``forward`` loss with one Adam over ``get_optim_params()`` (the policy
preset's learning rates), clips gradients at the preset's norm and calls ``policy.update()`` after every step,
which is LIMT's training and also that of the baselines in ``limt_lerobot.baselines`` (MT-SAC, MBRL-ST,
LC-BC). A policy may bring its own learner (``policy.make_learner(policy_cfg)``). Its config may set
``uses_online_data = False`` (LC-BC: nothing is collected, the updates use the offline dataset only) and
``online_ratio`` (MT-SAC: a fixed online share of each batch once the buffer holds episodes, instead of
``p_online``).

Everything is read through LeRobot's registries: the policy (``PreTrainedConfig`` / ``get_policy_class``,
after ``register_third_party_plugins``), its processors, the env (``EnvConfig.create_envs``), the
dataset (``LeRobotDataset`` with ``resolve_delta_timestamps``); ``limt_lerobot`` never imports the plugin.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from limt_lerobot.data.keys import IMAGE_KEY
from limt_lerobot.io import atomic_write_json
from limt_lerobot.online.buffer import OnlineBuffer, OnlineEpisode
from limt_lerobot.online.sampling import MixtureSampler, open_offline_dataset, with_sampler_keys

log = logging.getLogger("limt.train_online")

LOOP_STATE = "loop_state.json"
CONFIG_FILE = "train_online_config.json"
METRICS_FILE = "metrics.json"
CURVES_FILE = "success_curves.png"
PROGRESS_FILE = "progress.json"
BUFFER_DIR = "online_buffer"
# values used when neither the command line nor the policy config gives one (the paper's)
PAPER_DEFAULTS = {"n_rollout": 120, "episode_steps": 50, "steps_per_epoch": 200, "n_max": 5000, "p_max": 0.5}
EVAL_SEED_OFFSET = 1_000_000_000
ROLLOUT_SEED_STRIDE = 1_000_000


# ------------------------------------------------------------------------------------------------ config
try:  # the config classes need LeRobot; the rest of this module's helpers do not
    from lerobot.configs import parser
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.configs import EnvConfig
    from lerobot.optim.schedulers import LRSchedulerConfig
except ImportError:  # pragma: no cover
    parser = PreTrainedConfig = EnvConfig = LRSchedulerConfig = None


@dataclass
class OfflineDatasetConfig:
    """The offline dataset mixed with the online buffer: D_filtered (``limt-dataset filter``)."""

    root: str | None = None
    repo_id: str | None = None
    video_backend: str = "pyav"


@dataclass
class TrainOnlineConfig:
    """``limt train-online`` (draccus, LeRobot's style: ``--policy.path``, ``--env.type``, ``--dataset.root``).

    Fields left at None take the policy config's value (LIMT's ``n_rollout``, ``episode_steps``,
    ``steps_per_epoch``, ``n_max``, ``p_max``, ``ac_batch_size``, ``target_tasks``), else the paper's.
    """

    env: EnvConfig | None = None
    dataset: OfflineDatasetConfig = field(default_factory=OfflineDatasetConfig)
    policy: PreTrainedConfig | None = None
    output_dir: Path | None = None
    resume: bool = False
    seed: int = 1000
    epochs: int = 100
    n_rollout: int | None = None  # rollouts per epoch (paper 120)
    episode_steps: int | None = None  # T (paper 50)
    steps_per_epoch: int | None = None  # updates per epoch (paper 200)
    batch_size: int | None = None  # windows per update (LIMT: ac_batch_size, paper 120)
    n_max: int | None = None  # online buffer cap, episodes (paper 5000)
    p_max: float | None = None  # maximum online share (paper 0.5)
    tasks: list[str] | None = None  # target tasks (default: the policy's)
    eval_episodes: int = 20  # per task (paper 20); 0: no evaluation per epoch (evaluate the checkpoints instead)
    eval_steps: int | None = None  # default T
    eval_at_start: bool = True  # evaluate the pretrained policy as epoch 0
    random_baseline: bool = True  # evaluate a random policy once, the same way
    envs_per_task: int = 2  # parallel sub-envs per task while collecting
    eval_envs_per_task: int | None = None  # default: envs_per_task
    use_async_envs: bool = False
    rollout_sampling: bool = True  # collect with sampled actions (IRIS/Dreamer); False: the actor's mode
    keep_checkpoints: int = 0  # keep the newest k epoch checkpoints (0: all)
    # LeRobot's learning-rate schedulers over the run's epochs x steps_per_epoch updates, scaling every param
    # group's rate (e.g. ``--scheduler.type=cosine_annealing_with_warmup --scheduler.num_warmup_steps=0``);
    # None: constant rates, as in the paper.
    scheduler: LRSchedulerConfig | None = None
    # torch intra-op threads (0: torch's default). On a shared 2-core machine 1 thread ran the tiny update
    # ~10x faster than 2 (0.25 s vs 2-5 s at load average 8): spinning threads fight the other processes.
    torch_threads: int = 0
    progress: bool = True
    log_freq: int = 50

    def __post_init__(self):
        # LeRobot's pattern (EvalPipelineConfig): --policy.path is taken off the command line by parser.wrap
        # and loaded here with the --policy.* overrides.
        if self.policy is None and parser is not None:
            path = parser.get_path_arg("policy")
            if path:
                overrides = parser.get_cli_overrides("policy") or []
                self.policy = PreTrainedConfig.from_pretrained(path, cli_overrides=overrides)
                self.policy.pretrained_path = Path(path)

    @classmethod
    def __get_path_fields__(cls) -> list[str]:
        return ["policy"]


@dataclass
class Resolved:
    """The effective loop settings of a run (config, else policy config, else the paper's)."""

    n_rollout: int
    episode_steps: int
    steps_per_epoch: int
    batch_size: int
    n_max: int
    p_max: float
    tasks: tuple[str, ...]
    eval_steps: int


def resolve(cfg: TrainOnlineConfig, policy_cfg) -> Resolved:
    def pick(name):
        v = getattr(cfg, name)
        if v is None:
            v = getattr(policy_cfg, name, None)
        return PAPER_DEFAULTS[name] if v is None else v

    from limt_lerobot.tasks import TARGET_TASKS, get_task

    tasks = tuple(cfg.tasks or getattr(policy_cfg, "target_tasks", None) or TARGET_TASKS)
    for t in tasks:
        get_task(t)
    batch = cfg.batch_size or getattr(getattr(policy_cfg, "actor_critic", None), "batch_size", None) or 32
    r = Resolved(int(pick("n_rollout")), int(pick("episode_steps")), int(pick("steps_per_epoch")), int(batch),
                 int(pick("n_max")), float(pick("p_max")), tasks, 0)
    r.eval_steps = int(cfg.eval_steps or r.episode_steps)
    for name in ("n_rollout", "episode_steps", "steps_per_epoch", "batch_size", "n_max", "eval_steps"):
        if getattr(r, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(r, name)}")
    if cfg.epochs < 0 or cfg.eval_episodes < 0 or cfg.envs_per_task < 1:
        raise ValueError("epochs and eval_episodes must be >= 0 (0: no evaluation per epoch), envs_per_task >= 1")
    return r


# ------------------------------------------------------------------------------------------------ files
def _complete(ckpt: Path) -> bool:
    return ((ckpt / "pretrained_model" / "config.json").is_file()
            and (ckpt / "pretrained_model" / "model.safetensors").is_file()
            and (ckpt / "training_state" / LOOP_STATE).is_file())


def find_last_checkpoint(output_dir: Path) -> Path | None:
    """The newest complete checkpoint of a run: the highest step whose directory is complete (a checkpoint
    is renamed into place whole, so the ``last`` link, updated just after, can only lag behind it)."""
    ckdir = Path(output_dir) / "checkpoints"
    if not ckdir.is_dir():
        return None
    cands = [d for d in ckdir.iterdir() if d.name.isdigit() and not d.is_symlink() and _complete(d)]
    return max(cands, key=lambda d: int(d.name)) if cands else None


def read_loop_state(ckpt: Path) -> dict:
    return json.loads((Path(ckpt) / "training_state" / LOOP_STATE).read_text())


def save_checkpoint(output_dir: Path, step: int, policy, optimizer, preprocessor, postprocessor,
                    loop_state: dict, train_config: TrainOnlineConfig | None = None, learner: Learner | None = None
                    ) -> Path:
    """Write ``checkpoints/<step>`` (LeRobot layout + loop_state.json) atomically and point ``last`` at it.
    With ``learner`` its ``save`` writes the policy and training state (``policy`` / ``optimizer`` unused)."""
    from lerobot.common.train_utils import save_training_state

    ckdir = Path(output_dir) / "checkpoints"
    ckdir.mkdir(parents=True, exist_ok=True)
    name = f"{int(step):06d}"
    for stale in ckdir.glob(".tmp-*"):
        with contextlib.suppress(ValueError, ProcessLookupError, PermissionError):
            pid = int(stale.name.rsplit("-", 1)[1])
            if pid != os.getpid():
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    shutil.rmtree(stale, ignore_errors=True)
    tmp = ckdir / f".tmp-{name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    pm = tmp / "pretrained_model"
    if learner is not None:
        learner.save(tmp, int(step))
    else:
        policy.save_pretrained(pm)
        save_training_state(tmp, int(step), optimizer)
    if preprocessor is not None:
        preprocessor.save_pretrained(pm)
    if postprocessor is not None:
        postprocessor.save_pretrained(pm)
    if train_config is not None:
        _dump_config(train_config, pm / CONFIG_FILE)
    atomic_write_json(tmp / "training_state" / LOOP_STATE, loop_state)
    final = ckdir / name
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    link = ckdir / f".last-{os.getpid()}"
    with contextlib.suppress(FileNotFoundError):
        link.unlink()
    link.symlink_to(name)
    os.replace(link, ckdir / "last")
    return final


def _prune_checkpoints(output_dir: Path, keep: int) -> None:
    if keep <= 0:
        return
    ckdir = Path(output_dir) / "checkpoints"
    last = (ckdir / "last").resolve()
    steps = sorted((d for d in ckdir.iterdir() if d.name.isdigit() and d.is_dir()), key=lambda d: int(d.name))
    for d in steps[:-keep]:
        if d.resolve() != last:
            shutil.rmtree(d, ignore_errors=True)


def _dump_config(cfg: TrainOnlineConfig, path: Path) -> None:
    import draccus

    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(path, "w") as f, draccus.config_type("json"):
            draccus.dump(cfg, f, indent=2)
    except Exception as exc:  # noqa: BLE001 - the config file is informational; never fail a run on it
        log.warning("could not write %s (%s: %s)", path, type(exc).__name__, exc)


# ------------------------------------------------------------------------------------------------ learners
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
        self.clip = float(getattr(preset, "grad_clip_norm", None) or getattr(policy_cfg, "max_grad_norm", 10.0))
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
        from limt_lerobot.training import update_step

        return update_step(self.policy, self.optimizer, batch, self.clip, self.scheduler)

    def act(self, batch: dict, sample: bool = False):
        """Actions (B, 7) for a preprocessed observation batch (``task`` = the instructions); the mode unless
        ``sample``. Rollouts go through ``actor``, which adds the env's and the checkpoint's processors."""
        torch = self._torch
        was_training = self.policy.training
        self.policy.eval()
        try:
            with torch.inference_mode():
                return self.policy.select_action(batch, sample=True) if sample else self.policy.select_action(batch)
        finally:
            self.policy.train(was_training)

    def actor(self, env_cfg, preprocessor=None, postprocessor=None, sample: bool = False):
        """An ``act(raw_obs, instructions) -> (N, 7)`` actor on the policy (``sample``: draw actions)."""
        from limt_lerobot.evaluation import PolicyActor

        return PolicyActor(self.policy, env_cfg, preprocessor, postprocessor, sample=sample)

    def save(self, ckpt_dir: Path, step: int) -> None:
        """``ckpt_dir/pretrained_model`` (config + weights) and ``ckpt_dir/training_state`` (LeRobot's)."""
        from lerobot.common.train_utils import save_training_state

        self.policy.save_pretrained(Path(ckpt_dir) / "pretrained_model")
        save_training_state(Path(ckpt_dir), int(step), self.optimizer, self.scheduler)

    def load(self, ckpt_dir: Path) -> int:
        """Restore optimizer and rng state from ``ckpt_dir``; returns the step (the policy loads separately)."""
        from lerobot.common.train_utils import load_training_state

        step, self.optimizer, self.scheduler = load_training_state(Path(ckpt_dir), self.optimizer, self.scheduler)
        return int(step)


def make_learner(policy, policy_cfg) -> Learner:
    """The policy's own learner (``policy.make_learner(policy_cfg)``) if it has one, else the default."""
    factory = getattr(policy, "make_learner", None)
    return factory(policy_cfg) if callable(factory) else Learner(policy, policy_cfg)


def make_sampler(offline, buffer, policy_cfg, p_max: float, seed: int, online_ratio: float | None,
                 in_memory: bool = False):
    """The mixture sampler; with ``online_ratio`` the online share is fixed once the buffer holds episodes;
    ``in_memory``: frames decoded once and held in memory."""
    if online_ratio is None:
        return MixtureSampler(offline, buffer, policy_cfg, p_max, seed=seed, in_memory=in_memory)
    return FixedRatioSampler(offline, buffer, policy_cfg, p_max, seed=seed, online_ratio=online_ratio,
                             in_memory=in_memory)


class FixedRatioSampler(MixtureSampler):
    """``MixtureSampler`` with a constant online share (RLPD's symmetric sampling for off-policy learners)."""

    def __init__(self, *args, online_ratio: float = 0.5, **kwargs):
        self.online_ratio = float(online_ratio)
        super().__init__(*args, **kwargs)

    @property
    def p_online(self) -> float:
        return self.online_ratio if self.n_online > 0 else 0.0


# ------------------------------------------------------------------------------------------------ the loop
class _Progress:
    def __init__(self, output_dir: Path):
        self.path = Path(output_dir) / PROGRESS_FILE

    def __call__(self, **state) -> None:
        atomic_write_json(self.path, {"time": time.time(), "pid": os.getpid(), **state})


def _rollouts_to_episodes(rollouts, epoch: int) -> list[OnlineEpisode]:
    return [OnlineEpisode(r.images, r.robot_obs, r.scene_obs, r.actions, r.task, r.instruction, r.success,
                          {"seed": r.seed, "epoch": epoch, "success_step": r.success_step}) for r in rollouts]


def _mean_metrics(rows: list[dict]) -> dict:
    keys = sorted({k for r in rows for k, v in r.items() if isinstance(v, (int, float)) and math.isfinite(v)})
    return {k: float(np.mean([r[k] for r in rows if k in r and math.isfinite(r[k])])) for k in keys}


def train_online(cfg: TrainOnlineConfig) -> dict:
    """Run (or resume) the online phase; returns the metrics document written to ``OUTPUT/metrics.json``."""
    import torch
    from lerobot.utils.random_utils import set_seed

    from limt_lerobot.evaluation import (
        RandomActor,
        TaskEnvs,
        ensure_plugins,
        evaluate,
        load_policy,
        load_policy_config,
        make_policy_processors,
        run_rollouts,
        split_counts,
    )
    from limt_lerobot.viz import plot_success_curves

    ensure_plugins()
    if cfg.env is None:
        raise ValueError("train-online needs an env: --env.type=limt_playtable (or another registered EnvConfig)")
    if not cfg.dataset.root:
        raise ValueError("train-online needs the offline (filtered) dataset: --dataset.root=DIR "
                         "(make it with `limt-dataset filter`)")
    if cfg.output_dir is None:
        cfg.output_dir = Path("outputs/train_online") / time.strftime("%Y-%m-%d/%H-%M-%S")
    out = Path(cfg.output_dir).absolute()

    # ---- where to start from
    ckpt = find_last_checkpoint(out)
    if ckpt is not None and not cfg.resume:
        raise FileExistsError(f"{out} already holds a train-online run (checkpoint {ckpt.name}); pass --resume true "
                              "to continue it or choose another --output_dir")
    if ckpt is None and any((out / BUFFER_DIR / "chunks").glob("[0-9]*")):
        raise FileExistsError(f"{out / BUFFER_DIR} holds rollouts but {out}/checkpoints no complete checkpoint: they "
                              "belong to another run; choose another --output_dir (or remove that folder)")
    if ckpt is None and cfg.resume:
        log.warning("--resume: no complete checkpoint in %s; starting from --policy.path", out)
    if ckpt is not None:
        overrides = (parser.get_cli_overrides("policy") or []) if parser is not None else []
        policy_path = ckpt / "pretrained_model"
        policy_cfg = load_policy_config(policy_path, overrides)
    else:
        if cfg.policy is None or not getattr(cfg.policy, "pretrained_path", None):
            raise ValueError("train-online fine-tunes a pretrained policy: pass --policy.path=CHECKPOINT/pretrained_model")
        policy_cfg, policy_path = cfg.policy, Path(cfg.policy.pretrained_path)
    res = resolve(cfg, policy_cfg)
    if hasattr(policy_cfg, "online"):
        policy_cfg.online = True
    in_memory = bool(getattr(policy_cfg, "cache_dataset", False))
    if in_memory:
        # the sampler holds the offline data and the buffer's chunks in memory and builds the windows itself
        policy_cfg.cache_dataset = False
    for name in ("n_rollout", "episode_steps", "steps_per_epoch", "n_max", "p_max"):
        if hasattr(policy_cfg, name):
            setattr(policy_cfg, name, getattr(res, name))
    out.mkdir(parents=True, exist_ok=True)
    _dump_config(cfg, out / CONFIG_FILE)
    progress = _Progress(out)

    state = read_loop_state(ckpt) if ckpt is not None else None
    threads_before = torch.get_num_threads()
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    set_seed(cfg.seed)
    policy = load_policy(policy_path, config=policy_cfg)
    preprocessor, postprocessor = make_policy_processors(policy)
    learner = make_learner(policy, policy_cfg)
    if cfg.scheduler is not None:
        learner.set_scheduler(cfg.scheduler, cfg.epochs * res.steps_per_epoch)
    step = 0
    if ckpt is not None:
        step = learner.load(ckpt)  # optimizer and rng state
        log.info("resuming from %s: epoch %d, step %d", ckpt, state["epoch"], step)

    offline = open_offline_dataset(cfg.dataset.root, policy_cfg, cfg.dataset.repo_id, cfg.dataset.video_backend)
    image_size = int(offline.meta.features[IMAGE_KEY]["shape"][0]) \
        if IMAGE_KEY in offline.meta.features else 64
    buffer = OnlineBuffer(out / BUFFER_DIR, res.n_max, image_size=image_size,
                          geometry=getattr(cfg.env, "reward_geometry", None))
    sampler = make_sampler(offline, buffer, policy_cfg, res.p_max, cfg.seed + 7 + step, learner.online_ratio,
                           in_memory=in_memory)

    history: list[dict] = list(state["history"]) if state else []
    baseline = state.get("random_baseline") if state else None
    doc_config = {"resolved": dataclasses.asdict(res), "policy_path": str(cfg.policy.pretrained_path)
                  if cfg.policy is not None and cfg.policy.pretrained_path else str(policy_path),
                  "policy_type": policy_cfg.type, "dataset": str(cfg.dataset.root), "seed": cfg.seed,
                  "uses_online_data": learner.uses_online_data, "online_ratio": learner.online_ratio}

    def write_metrics():
        doc = {"config": doc_config, "random_baseline": baseline, "history": history}
        atomic_write_json(out / METRICS_FILE, doc)
        try:
            plot_success_curves(history, out / CURVES_FILE, baseline=baseline)
        except Exception as exc:  # noqa: BLE001 - a plot must never stop training
            log.warning("could not plot the success curves (%s: %s)", type(exc).__name__, exc)
        return doc

    n_tasks = len(res.tasks)
    per_task_max = max(split_counts(res.n_rollout, n_tasks))
    train_envs = eval_envs = None
    try:
        train_envs = TaskEnvs(cfg.env, res.tasks, max(1, min(cfg.envs_per_task, per_task_max)), split="train",
                              max_steps=res.episode_steps, use_async_envs=cfg.use_async_envs)
        if cfg.eval_episodes > 0:
            eval_envs = TaskEnvs(cfg.env, res.tasks, min(cfg.eval_envs_per_task or cfg.envs_per_task, cfg.eval_episodes),
                                 split="val", max_steps=res.eval_steps, use_async_envs=cfg.use_async_envs)
        collector = learner.actor(train_envs.env_cfg, preprocessor, postprocessor, sample=cfg.rollout_sampling)
        evaluator = learner.actor((eval_envs or train_envs).env_cfg, preprocessor, postprocessor)
        eval_seed = cfg.seed + EVAL_SEED_OFFSET

        def run_eval(actor, desc):
            if eval_envs is None:
                return None
            r = evaluate(actor, eval_envs, cfg.eval_episodes, res.eval_steps, eval_seed, progress=cfg.progress, desc=desc)
            return r.as_dict()

        if state is None:  # a fresh run: epoch 0 = the pretrained policy (and the random baseline)
            progress(epoch=0, phase="eval", step=step)
            entry = {"epoch": 0, "step": 0, "buffer_episodes": 0, "p_online": 0.0}
            if cfg.eval_at_start and eval_envs is not None:
                entry["eval"] = run_eval(evaluator, "eval epoch 0 (pretrained)")
                log.info("epoch 0 (pretrained): multi-task success %.3f %s", entry["eval"]["multi_task"],
                         _fmt(entry["eval"]["per_task"]))
            if cfg.random_baseline and eval_envs is not None:
                baseline = run_eval(RandomActor(cfg.seed), "eval random policy")
                log.info("random policy: multi-task success %.3f %s", baseline["multi_task"], _fmt(baseline["per_task"]))
            history.append(entry)
            progress(epoch=0, phase="checkpoint", step=step)
            save_checkpoint(out, step, policy, learner.optimizer, preprocessor, postprocessor,
                            {"epoch": 0, "step": step, "history": history, "random_baseline": baseline}, cfg,
                            learner=learner)
            write_metrics()
        else:
            write_metrics()  # the history as of the checkpoint (drops what an interrupted epoch wrote)

        start_epoch = (state["epoch"] + 1) if state else 1
        for epoch in range(start_epoch, cfg.epochs + 1):
            times = {}
            # ---- 1. collect
            t0 = time.perf_counter()
            tag = buffer.latest_tag() or {}
            rollout_success = None
            if not learner.uses_online_data:
                pass  # the method learns from the offline dataset only (LC-BC): nothing to collect
            elif tag.get("epoch") == epoch:
                log.info("epoch %d: its %d rollouts reached the buffer before the interruption; keeping them",
                         epoch, buffer.chunks()[-1].num_episodes)
                chunk = buffer.chunks()[-1]
                rollout_success = _success_by_task(chunk.tasks, chunk.successes)
            else:
                progress(epoch=epoch, phase="collect", step=step)
                counts = split_counts(res.n_rollout, n_tasks, offset=epoch - 1)
                rollouts = run_rollouts(train_envs, collector, counts, res.episode_steps,
                                        cfg.seed + ROLLOUT_SEED_STRIDE * epoch, record=True, progress=cfg.progress,
                                        desc=f"collect epoch {epoch}")
                times["rollout_env_steps"] = int(sum(r.steps for r in rollouts))
                times["collect_s"] = time.perf_counter() - t0
                t1 = time.perf_counter()
                buffer.append(_rollouts_to_episodes(rollouts, epoch), tag={"epoch": epoch, "step": step})
                times["write_s"] = time.perf_counter() - t1
                rollout_success = _success_by_task([r.task for r in rollouts], [r.success for r in rollouts])
            sampler.refresh()
            # ---- 2. train
            progress(epoch=epoch, phase="train", step=step, epoch_step=0)
            t0 = time.perf_counter()
            rows, n_online = [], 0
            bar = None
            if cfg.progress:
                from tqdm.auto import tqdm

                bar = tqdm(total=res.steps_per_epoch, desc=f"train epoch {epoch}", unit="update", leave=False)
            for i in range(res.steps_per_epoch):
                raw = sampler.sample(res.batch_size)
                batch = with_sampler_keys(preprocessor(raw), raw)
                n_online += sampler.last_online
                row = learner.update(batch)
                step += 1
                rows.append(row)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{row['loss']:.3f}")
                if cfg.log_freq and (i + 1) % cfg.log_freq == 0:
                    progress(epoch=epoch, phase="train", step=step, epoch_step=i + 1)
                    log.info("epoch %d update %d/%d: loss %.4f", epoch, i + 1, res.steps_per_epoch, row["loss"])
            if bar is not None:
                bar.close()
            times["train_s"] = time.perf_counter() - t0
            times["update_s"] = times["train_s"] / max(1, res.steps_per_epoch)
            # ---- 3. evaluate
            progress(epoch=epoch, phase="eval", step=step)
            t0 = time.perf_counter()
            ev = run_eval(evaluator, f"eval epoch {epoch}")
            times["eval_s"] = time.perf_counter() - t0
            entry = {"epoch": epoch, "step": step, "buffer_episodes": buffer.num_episodes,
                     "p_online": sampler.p_online, "online_sample_share": n_online / max(1, len(rows) * res.batch_size),
                     "rollout_success": rollout_success, "train": _mean_metrics(rows), "eval": ev, "times": times}
            history.append(entry)
            log.info("epoch %d: multi-task success %s %s | buffer %d, p_online %.3f, loss %.4f, %.2fs/update",
                     epoch, "n/a" if ev is None else f"{ev['multi_task']:.3f}", "" if ev is None else _fmt(ev["per_task"]),
                     buffer.num_episodes, sampler.p_online, entry["train"].get("loss", float("nan")),
                     times["update_s"])
            # ---- 4. checkpoint, then the metrics files
            progress(epoch=epoch, phase="checkpoint", step=step)
            save_checkpoint(out, step, policy, learner.optimizer, preprocessor, postprocessor,
                            {"epoch": epoch, "step": step, "history": history, "random_baseline": baseline}, cfg,
                            learner=learner)
            _prune_checkpoints(out, cfg.keep_checkpoints)
            write_metrics()
        progress(epoch=cfg.epochs, phase="done", step=step)
        return {"config": doc_config, "random_baseline": baseline, "history": history}
    finally:
        for envs in (train_envs, eval_envs):
            if envs is not None:
                envs.close()
        torch.set_num_threads(threads_before)


def _success_by_task(tasks, successes) -> dict:
    out: dict[str, list[bool]] = {}
    for t, s in zip(tasks, successes):
        out.setdefault(t, []).append(bool(s))
    return {t: float(np.mean(v)) for t, v in out.items()}


def _fmt(per_task: dict) -> str:
    return "(" + ", ".join(f"{t} {v:.2f}" for t, v in per_task.items()) + ")"
