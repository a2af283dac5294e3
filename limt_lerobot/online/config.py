"""``limt train-online``'s configuration: the draccus config (the one home of the online loop's settings, the
paper's values by default), and the settings a run resolves from it."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

log = logging.getLogger("limt.train_online")

# the online loop's settings in the paper (appendix, "Online training"): TrainOnlineConfig's defaults
PAPER_DEFAULTS = {
    "n_rollout": 120,
    "episode_steps": 50,
    "steps_per_epoch": 200,
    "batch_size": 120,
    "n_max": 5000,
    "p_max": 0.5,
}

try:  # the config classes need LeRobot; the rest of this module's helpers do not
    from lerobot.configs import parser
    from lerobot.configs.default import WandBConfig
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.envs.configs import EnvConfig
    from lerobot.optim.schedulers import LRSchedulerConfig
except ImportError:  # pragma: no cover
    parser = PreTrainedConfig = EnvConfig = LRSchedulerConfig = WandBConfig = None


@dataclass
class OfflineDatasetConfig:
    """The offline dataset mixed with the online buffer: D_filtered (``limt-dataset filter``)."""

    root: str | None = None
    repo_id: str | None = None
    video_backend: str = "pyav"


@dataclass
class TrainOnlineConfig:
    """``limt train-online`` (draccus, LeRobot's style: ``--policy.path``, ``--env.type``, ``--dataset.root``).

    The online loop's settings (``n_rollout``, ``episode_steps``, ``steps_per_epoch``, ``batch_size``, ``n_max``,
    ``p_max``) live here only, at the paper's values by default; no policy config holds them. ``tasks`` left
    unset are the policy's ``target_tasks`` (what it learns).
    """

    env: EnvConfig | None = None
    dataset: OfflineDatasetConfig = field(default_factory=OfflineDatasetConfig)
    policy: PreTrainedConfig | None = None
    output_dir: Path | None = None
    resume: bool = False
    seed: int = 1000
    epochs: int = 100
    n_rollout: int = PAPER_DEFAULTS["n_rollout"]  # rollouts per epoch
    episode_steps: int = PAPER_DEFAULTS["episode_steps"]  # T
    steps_per_epoch: int = PAPER_DEFAULTS["steps_per_epoch"]  # updates per epoch
    batch_size: int = PAPER_DEFAULTS["batch_size"]  # windows per update
    n_max: int = PAPER_DEFAULTS["n_max"]  # online buffer cap, episodes: p_online = p_max |D_online| / n_max
    p_max: float = PAPER_DEFAULTS["p_max"]  # maximum online share of a batch
    tasks: list[str] | None = None  # target tasks (default: the policy's target_tasks)
    eval_episodes: int = (
        20  # per task (paper 20); 0: no evaluation per epoch (evaluate the checkpoints instead)
    )
    eval_steps: int | None = None  # default T
    eval_instructions: str = "val"  # the per-epoch evaluation's instruction split: train / dev / test / val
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
    # Weights & Biases, LeRobot's fields (--wandb.enable=true --wandb.project=... --wandb.mode=offline): every
    # update's losses, and per epoch success per task and instruction, p_online, env steps
    wandb: WandBConfig = field(default_factory=lambda: WandBConfig())
    job_name: str | None = None  # the W&B run name (default: POLICY-online-seedS)
    wandb_group: str | None = None  # the W&B group (``limt experiment``: the experiment's name)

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
    """The effective loop settings of a run (the config's, checked; tasks: else the policy's)."""

    n_rollout: int
    episode_steps: int
    steps_per_epoch: int
    batch_size: int
    n_max: int
    p_max: float
    tasks: tuple[str, ...]
    eval_steps: int


def resolve(cfg: TrainOnlineConfig, policy_cfg) -> Resolved:
    from limt_lerobot.tasks.registry import TARGET_TASKS, get_task

    tasks = tuple(cfg.tasks or getattr(policy_cfg, "target_tasks", None) or TARGET_TASKS)
    for t in tasks:
        get_task(t)
    r = Resolved(
        int(cfg.n_rollout),
        int(cfg.episode_steps),
        int(cfg.steps_per_epoch),
        int(cfg.batch_size),
        int(cfg.n_max),
        float(cfg.p_max),
        tasks,
        0,
    )
    r.eval_steps = int(cfg.eval_steps or r.episode_steps)
    for name in ("n_rollout", "episode_steps", "steps_per_epoch", "batch_size", "n_max", "eval_steps"):
        if getattr(r, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(r, name)}")
    from limt_lerobot.tasks.registry import INSTRUCTION_SPLITS

    if cfg.eval_instructions not in INSTRUCTION_SPLITS:
        raise ValueError(
            f"--eval_instructions={cfg.eval_instructions!r} must be one of {', '.join(INSTRUCTION_SPLITS)}"
        )
    if cfg.epochs < 0 or cfg.eval_episodes < 0 or cfg.envs_per_task < 1:
        raise ValueError(
            "epochs and eval_episodes must be >= 0 (0: no evaluation per epoch), envs_per_task >= 1"
        )
    return r


def require_one_process() -> None:
    """The online loop collects, trains and evaluates in lockstep with one policy and one buffer: under
    ``torchrun`` / ``accelerate launch`` (``WORLD_SIZE`` > 1) it stops, saying so, instead of running copies that
    would write the same buffer and checkpoints."""
    import os

    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    if world > 1:
        raise SystemExit(
            f"limt train-online runs in one process (WORLD_SIZE={world}): its rollouts, buffer and checkpoints "
            "are one run's. Start it without torchrun / accelerate launch; parallel rollouts come from "
            "--envs_per_task and --use_async_envs=true."
        )


def dump_config(cfg: TrainOnlineConfig, path: Path) -> None:
    import draccus

    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with open(path, "w") as f, draccus.config_type("json"):
            draccus.dump(cfg, f, indent=2)
    except Exception as exc:  # noqa: BLE001 - the config file is informational; never fail a run on it
        log.warning("could not write %s (%s: %s)", path, type(exc).__name__, exc)
