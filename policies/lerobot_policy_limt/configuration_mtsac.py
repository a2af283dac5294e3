"""MTSACConfig: multi-task soft actor-critic, ``--policy.type=mtsac`` (the paper's MT-SAC:raw and MT-SAC:token).

* ``encoder="raw"`` (MT-SAC:raw): a small conv net turns the 64x64 frame into a 4x4 grid of vectors (the shape
  of LIMT's 16 image tokens); it is trained by the critic loss, the actor reads its output without gradient
  (SAC-AE / DrQ practice), the target critics have their own Polyak copy. DrQ's random shift augments frames.
* ``encoder="token"`` (MT-SAC:token): the frozen tokenizer of a pretrained LIMT (its 17 token embeddings,
  image and proprio), copied into this policy with ``MTSACPolicy.copy_tokenizer_from(limt_policy)``; its
  ``TokenizerConfig`` travels in ``tokenizer_spec`` (``mtsac_token_config`` fills it in).

Actor and critics are LIMT's actor-critic networks (the paper: "the same network architecture used in our
method for all policy networks, including the actors, the critics and the targets"): ELU MLPs with stride-2
skips, the observation vectors, the projected instruction (MiniLM by default) and the proprioception repeated
b times; the critics also get the action repeated b times. SAC: twin critics (``num_critics``), Polyak target
critics, a learned temperature per target task (garage's "disentangled" alpha) with target entropy -|A|.

Why not LeRobot's own SAC (``lerobot.rl.algorithms.sac`` with ``GaussianActorPolicy``): it keeps critics,
targets and temperature in the algorithm object outside the policy checkpoint, its critic heads are plain MLPs
over an encoder without language input, and its factory accepts only its own policy. The loss here is written
for LIMT's network shape and for lerobot-train's one-optimiser contract: ``forward`` returns critic + actor +
temperature losses, the actor term computed with the critics frozen, so one backward step is exact SAC.

Data and budget (``limt train-online``): one-step transitions (frames t, t+1) drawn from the same mixture as
LIMT's online phase, D_filtered and D_online, with a fixed online share ``online_ratio`` once the buffer holds
episodes (RLPD's symmetric sampling; None = LIMT's p_online = p_max |D_online| / n_max, which starves an
off-policy learner of its own data early on). Same updates per epoch and batch size as LIMT. Rewards of a
relabeled goal (non-target samples always, others with ``relabel_probability``) are recomputed from the stored
states with the task registry's R_b / R_c, as LIMT's relabeling does. No pretraining: the paper trains MT-SAC
under the online budget only.

``bc_weight`` (0 in the paper) adds to the actor's loss a behaviour-cloning term on the recorded actions, the
lever LIMT's actor-critic has as ``actor_critic.bc_weight``: over the samples with their own goal (not relabeled)
whose frame is worth imitating (``limt.imitate``: offline play, and online rollouts up to their success).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig

from limt_lerobot.tasks.registry import TARGET_TASKS, TASK_WEIGHTS

from .config_inputs import FeatureInputs, front_end_lever

ENCODERS = ("raw", "token")


@PreTrainedConfig.register_subclass("mtsac")
@dataclass
class MTSACConfig(FeatureInputs, PreTrainedConfig):
    method_name = "MT-SAC"  # in the errors of missing features
    n_obs_steps: int = 1
    n_action_steps: int = 1
    image_size: int = 64
    # inputs reach the policy raw: proprioception is standardised inside with the dataset's statistics
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ENV": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    # The camera the policy reads (a visual input feature's key); None = the first visual feature. The preprocessor
    # resizes it to image_size; observation.state and action may have any size (read from the features).
    image_key: str | None = None
    # Binarise the action's last value (the gripper) at the env boundary; None = on for 7-d actions (CALVIN's layout).
    binary_gripper: bool | None = None
    # ------------------------------------------------------------------ observation encoder
    encoder: str = "raw"
    conv_channels: tuple[int, ...] = (
        32,
        64,
        128,
        512,
    )  # raw: 4 stride-2 convs, 64 -> 4x4 x 512 (d_enc of LIMT)
    random_shift: int = 4  # raw: DrQ's pad-and-crop, pixels (0 = off)
    # token: the TokenizerConfig of the pretrained LIMT whose tokenizer this policy holds, as JSON (every field,
    # so a new tokenizer option travels with it); ``mtsac_token_config`` / ``tokenizer_spec_of`` fill it in
    tokenizer_spec: str | None = None
    tokenizer_source: str | None = None  # informational: the LIMT checkpoint the tokenizer came from

    # ------------------------------------------------------------------ language
    instruction_encoder: str = "minilm"  # or "task_id" (integer ids repeated, as LIMT:nl)
    lang_dim: int = 384
    lang_proj_dim: int = 256
    standardize_instructions: bool = False  # as LIMT's ac_standardize_instructions
    # {task: [instruction, ...]} of the training dataset (filled from it; saved): standardisation and relabeling
    training_instructions: dict[str, list[str]] = field(default_factory=dict)
    # LIMT's instruction front-end, fitted on training_instructions (MiniLM only): an unseen instruction snapped
    # to the nearest training one of the task it names (by "mean_cosine" or "classifier"), or read as the task's
    # prototype, the mean embedding of its training instructions
    instruction_snap: bool = False
    instruction_snap_by: str = "mean_cosine"
    instruction_prototype: bool = False

    # ------------------------------------------------------------------ networks (LIMT's actor-critic table)
    hidden_layers: int = 9
    hidden_dim: int = 2048
    proprio_repeats: int = 10  # b
    action_repeats: int = 10  # the critic's action input, repeated like the proprioception
    num_critics: int = 2

    # ------------------------------------------------------------------ SAC
    gamma: float = 0.65  # the paper's only discount (LIMT's); compare like with like
    target_tau: float = 0.005  # Polyak rate of the target critics (and the raw encoder's target copy)
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    temperature_lr: float = 3e-4
    init_temperature: float = 0.1
    target_entropy: float | None = None  # None: -action_dim
    per_task_temperature: bool = True
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    mean_limit: float = 4.0  # pre-tanh mean softly bounded (as LIMT's actor)
    max_grad_norm: float = 10.0  # the paper's general max gradient norm
    adam_betas: tuple[float, float] = (0.9, 0.999)
    bc_weight: float = (
        0.0  # not in the paper: + bc_weight x -log pi(recorded action) on the frames worth imitating
    )
    bc_action_clip: float = 0.98  # recorded actions (gripper exactly +-1) are clipped before atanh

    # ------------------------------------------------------------------ data
    target_tasks: tuple[str, ...] = TARGET_TASKS
    task_weights: tuple[float, ...] = TASK_WEIGHTS
    relabel_probability: float = 0.15
    reward_geometry: str = "playtable"  # whose positions relabeled rewards use ("playtable" or "calvin_d")
    allow_validation_data: bool = False  # train on a dataset converted from CALVIN's validation split
    online_ratio: float | None = 0.5
    # the loader gives single frames and the preprocessor reads each sample's (s_t, s_t+1) pair from the training
    # dataset in memory, as LIMT's cache_dataset does; online, the sampler holds its data in memory instead
    cache_dataset: bool = False

    @property
    def batch_sample(self) -> str:
        """What one element of a training batch is, for a levers table."""
        return "transitions"

    def levers(self) -> dict[str, str]:
        """The levers this config gives MT-SAC, as an experiment's levers table shows them."""
        return {
            "BC term": f"weight {self.bc_weight:g}" if self.bc_weight else "-",
            "instruction front-end": front_end_lever(self),
            "return normalisation": "- (SAC)",
            "online": f"online share {self.online_ratio}" if self.online_ratio is not None else "p_online",
            "privileged state": "none",
        }

    def __post_init__(self):
        super().__post_init__()
        if self.encoder not in ENCODERS:
            raise ValueError(f"mtsac encoder must be one of {ENCODERS}, got {self.encoder!r}")
        if self.instruction_encoder not in ("minilm", "task_id"):
            raise ValueError(
                f"instruction_encoder must be 'minilm' or 'task_id', got {self.instruction_encoder!r}"
            )
        if len(self.task_weights) != len(self.target_tasks):
            raise ValueError(
                f"task_weights has {len(self.task_weights)} entries for {len(self.target_tasks)} tasks"
            )
        if self.bc_weight < 0 or not 0 < self.bc_action_clip < 1:
            raise ValueError(
                f"bc_weight must be >= 0 and bc_action_clip in (0, 1), got {self.bc_weight}, {self.bc_action_clip}"
            )
        if self.num_critics < 1 or not 0 < self.target_tau <= 1:
            raise ValueError(
                f"need num_critics >= 1 and 0 < target_tau <= 1, got {self.num_critics}, {self.target_tau}"
            )
        if self.encoder == "token" and not self.tokenizer_spec:
            raise ValueError(
                "MT-SAC:token (encoder='token') needs tokenizer_spec, the pretrained LIMT tokenizer's "
                "config: build it with lerobot_policy_limt.configuration_mtsac.mtsac_token_config"
            )
        if self.online_ratio is not None and not 0 <= self.online_ratio <= 1:
            raise ValueError(f"online_ratio must lie in [0, 1] or be None, got {self.online_ratio}")

    # ------------------------------------------------------------------ LeRobot contract
    @property
    def observation_delta_indices(self) -> list[int] | None:
        return None if self.cache_dataset else [0, 1]  # s_t, s_{t+1} (with the cache: the preprocessor's)

    @property
    def action_delta_indices(self) -> list[int] | None:
        return None if self.cache_dataset else [0]

    @property
    def reward_delta_indices(self) -> list[int] | None:
        return None if self.cache_dataset else [0]

    def get_optimizer_preset(self) -> AdamConfig:
        # per-network learning rates live in the param groups of MTSACPolicy.get_optim_params()
        return AdamConfig(lr=self.critic_lr, betas=self.adam_betas, grad_clip_norm=self.max_grad_norm)

    def get_scheduler_preset(self):
        return None

    def tokenizer_config(self):
        """The frozen tokenizer's ``TokenizerConfig`` (encoder="token")."""
        from limt_lerobot.models.tokenizer import TokenizerConfig

        return TokenizerConfig.from_spec(self.tokenizer_spec)


def tokenizer_spec_of(limt_config) -> str:
    """The JSON ``tokenizer_spec`` of a LIMT config (its ``tokenizer`` config, every field)."""
    return limt_config.tokenizer_config.to_spec()


def mtsac_token_config(limt_config, **fields) -> MTSACConfig:
    """An MT-SAC:token config holding a pretrained LIMT's tokenizer config (and its features)."""
    kw = dict(
        input_features=dict(limt_config.input_features),
        output_features=dict(limt_config.output_features),
        device=limt_config.device,
        push_to_hub=False,
        encoder="token",
        image_size=limt_config.image_size,
        tokenizer_spec=tokenizer_spec_of(limt_config),
        tokenizer_source=str(getattr(limt_config, "pretrained_path", None) or "") or None,
    )
    kw.update(fields)
    return MTSACConfig(**kw)
