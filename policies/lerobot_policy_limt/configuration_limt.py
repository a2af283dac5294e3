"""LIMTConfig: every hyperparameter of the paper's appendix tables, registered as ``--policy.type=limt``.

Defaults are the paper's values (``configs/paper.json`` spells them out); ``configs/cpu.json`` keeps
the architecture and shrinks widths, depths and budgets to fit 2 CPU cores. Options that depart
from the paper (each off in the paper config) are documented where they are declared, with the
measurement that motivated them (reference/learning-on-cpu.md).

Offline training runs the paper's stages inside ``lerobot-train`` (there is no stage hook there,
so the stage follows from a step counter kept as a registered buffer and advanced in ``update()``;
it survives ``--resume``):

* stage 0 ``tokenizer``: ``tokenizer_steps`` updates of the discrete autoencoder (N_t epochs);
* stage 1 ``world_model``: ``world_model_steps`` updates of tokenizer and world model jointly, with
  non-target samples relabeled on the batch to a target task (N_w epochs);
* stage 2 ``filtered``: ``filtered_steps`` more updates on target-task samples only (D_filtered,
  realised as a mask on the batch so one command and one dataset suffice; N_f epochs);
* stage 3 ``actor_critic``: after that, the actor-critic trains in imagination (the paper starts it
  with the online phase; offline it is the policy that ``select_action`` uses before fine-tuning).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.configs.types import FeatureType
from lerobot.optim import AdamConfig

from limt_lerobot.features import InputSpec, resolve_inputs
from limt_lerobot.tasks import TARGET_TASKS, TASK_WEIGHTS

IMAGE_KEY = "observation.images.static"  # the camera of the project's own datasets (any camera works: image_key)
STATE_KEY = "observation.state"
SCENE_KEY = "observation.scene_state"
SCENE_PROBE_DIMS = 6  # the articulated part of scene_state: drawer, slider, button, switch, lightbulb, LED
TASK_ID_KEY = "observation.task_id"
STAGES = ("tokenizer", "world_model", "filtered", "actor_critic", "online")


@PreTrainedConfig.register_subclass("limt")
@dataclass
class LIMTConfig(PreTrainedConfig):
    # ------------------------------------------------------------------ inputs / outputs
    n_obs_steps: int = 1
    n_action_steps: int = 1
    # The tokenizer's input resolution; the preprocessor resizes the camera to it (any dataset image size works).
    image_size: int = 64
    # The camera the tokenizer reads: a visual input feature's key; None = the first visual feature (LeRobot's
    # order of the dataset's features). The state is ``observation.state`` of any size, the action any size.
    image_key: str | None = None
    # The 24-d CALVIN scene_obs feature that relabeling reads; None = ``observation.scene_state`` (the project's
    # datasets), else ``observation.environment_state`` (LeRobot's name; the Hub's CALVIN datasets) when 24-d.
    # Without one, relabeling and D_filtered are switched off (the dataset's own rewards are used as they are).
    scene_state_key: str | None = None
    # Binarise the action's last value (the gripper: >= 0 -> +1, else -1) at the env boundary. None = on for
    # 7-d actions (CALVIN's layout, gripper last), off for other action sizes.
    binary_gripper: bool | None = None
    # Inputs reach the policy un-normalised: rewards are computed from raw state by the task
    # registry, and the tokenizer normalises proprioception itself with the dataset's statistics.
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ENV": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )

    # ------------------------------------------------------------------ tokenizer (Table: Tokenizer)
    vocab_size: int = 512  # N, both codebooks
    image_tokens: int = 16  # K_x (4x4 latent grid at 64x64)
    proprio_tokens: int = 1  # K_theta
    tokenizer_embed_dim: int = 512  # d_enc
    tokenizer_channels: int = 64
    tokenizer_ch_mult: tuple[int, ...] = (1, 1, 1, 1, 1)  # 5 encoder/decoder layers
    tokenizer_res_blocks: int = 2
    tokenizer_attn_resolutions: tuple[int, ...] = (8, 16)
    tokenizer_lr: float = 1e-4
    tokenizer_batch_size: int = 64  # frames per tokenizer update, drawn from the windows of a batch
    perceptual_weight: float = 1.0  # LPIPS (VGG16) term; 0 disables (departure)
    perceptual_every: int = 1  # compute LPIPS every n-th tokenizer update (CPU economy; 1 = paper)
    # Codebook collapse is the default failure of VQ training (12/256 codes used in the prototype):
    # dead codes are re-initialised from recent encoder outputs.
    dead_code_reinit: bool = True
    # Extra L1 weight on pixels that differ from the static scene (small moving parts, e.g. the
    # slider, vanished under plain L1 in the prototype). 1.0 = the paper's plain L1.
    foreground_weight: float = 1.0
    # Code each frame as its difference from the static scene (needs the background the tokenizer
    # stage sets from its first batch). False = the paper: the image itself.
    tokenizer_background_residual: bool = False

    # ------------------------------------------------------------------ language
    # "minilm": frozen all-MiniLM-L6-v2 (the paper). "task_id": integer task ids repeated to the
    # embedding width (LIMT:nl). ``actor_critic_instruction`` may differ (LIMT:nlac = minilm + task_id).
    instruction_encoder: str = "minilm"
    actor_critic_instruction: str = "minilm"
    lang_dim: int = 384

    # ------------------------------------------------------------------ world model (Table: World Model)
    horizon: int = 8  # H
    wm_embed_dim: int = 512  # D
    wm_layers: int = 10  # L
    wm_heads: int = 4
    wm_embed_dropout: float = 0.1
    wm_resid_dropout: float = 0.1
    wm_attn_dropout: float = 0.1
    wm_weight_decay: float = 1e-4
    wm_lr: float = 2e-5
    wm_head_layers: int = 3
    reward_loss_weight: float = 10.0  # rho
    # Whose positions the rewards computed inside the policy use (relabeled goals, imagined rewards from predicted
    # state): "playtable" or "calvin_d" (limt_lerobot.geometry), the environment the data were recorded in; the
    # dataset's meta/limt.json ``reward_geometry`` says which.
    reward_geometry: str = "playtable"
    # A dataset converted from CALVIN's validation split (meta/limt.json says so) is the paper's evaluation data:
    # training on it is refused unless this is set.
    allow_validation_data: bool = False
    # Departure: regression head for the next raw proprioception (the actor-critic consumes
    # "predicted raw proprioception"); it cut 8-step effector drift 3x in the prototype. 0 = off.
    proprio_head_weight: float = 0.0
    # Departure: regression head for the next scene state, so rewards can be computed from
    # predicted state with the task registry's R_b / R_c (``reward_from_state``). 0 = off.
    scene_head_weight: float = 0.0
    reward_from_state: bool = False
    # Departure: weight only the position dims of the proprio regression (the prototype: 300 on position
    # worked, 1000 on the full vector raised the reward error).
    proprio_head_position_only: bool = False
    # Departures that help the transformer copy static tokens (measured on a synthetic world: copying learned
    # in 1 of 3 seeds with the paper's layout, 3 of 3 with copy_hint): a learned per-slot embedding, and the
    # previous frame's token of the same slot fed to the position that predicts it.
    wm_slot_embedding: bool = False
    wm_copy_hint: bool = False

    # ------------------------------------------------------------------ actor-critic (Table: Actor Critic)
    ac_hidden_layers: int = 9  # n
    ac_width: int = 2048
    lam: float = 0.9
    gamma: float = 0.65
    ac_lr: float = 4e-5
    critic_update_interval: int = 200  # target critic refresh, training steps
    proprio_repeats: int = 10  # b
    entropy_weight: float = 1e-4  # eta
    # Departures (off in the paper config): return normalisation by the 5-95 percentile range
    # (DreamerV3), and a behaviour-cloning term on offline data (the prototype's biggest lever).
    return_normalization: str = "none"
    bc_weight: float = 0.0
    # Departure: standardise the actor-critic's instruction embedding per dimension with the statistics of
    # the training paraphrases (never the held-out ones). Frozen MiniLM puts opposite instructions at cosine
    # 0.9+, so without it the actor's input barely changes with the task. With task ids (LIMT:nl/nlac)
    # it standardises the repeated ids the same way.
    ac_standardize_instructions: bool = False
    # Departure: the actor-critic also reads an estimate of the articulated scene (drawer, slider, button,
    # switch, lightbulb, LED) decoded from the observation tokens by a probe trained on the recorded
    # ``observation.scene_state`` (a training-time label only: acting needs the image alone). A cloner given
    # that state solves the tasks from the play data (bench/bc_probe.py) where image cloners do not.
    ac_scene_input: bool = False
    scene_probe_weight: float = 1.0
    # Departure: an instruction front-end for unseen paraphrases. Each MiniLM instruction embedding is
    # replaced by the embedding of its nearest training paraphrase (cosine) among all play tasks' training
    # instructions; training instructions map to themselves, so it changes nothing in training. Frozen MiniLM
    # puts each held-out CALVIN instruction nearest to its own task's paraphrases, but the actor, trained on
    # a handful of paraphrases, does not generalise to the raw held-out embedding.
    instruction_snap: bool = False
    # How the snap picks the task: "mean_cosine" (the task whose paraphrases are closest on average) or
    # "classifier" (logistic regression on the standardised embeddings of the training paraphrases; leave-one-
    # paraphrase-out accuracy on the training instructions 0.905 vs 0.863 for mean cosine). The chosen task's
    # nearest training paraphrase replaces the embedding in both cases.
    instruction_snap_by: str = "mean_cosine"
    # Departure: the actor-critic reads one vector per task, the prototype (mean MiniLM embedding) of the task's
    # training paraphrases, for the task each instruction names (its own for a training paraphrase, else the
    # ``instruction_snap_by`` choice); the world model keeps the instruction's own embedding. An actor trained
    # on individual paraphrases succeeded 0-100% on one task depending on which *training* paraphrase it was
    # given (bench/paraphrase_sensitivity.py), so snapping a held-out instruction to one paraphrase inherits that
    # paraphrase's luck (close_drawer: 0.74 mean over its paraphrases, 0.0 on the one its held-out instruction
    # snaps to). Same checkpoint, 600 cached actor-critic updates (bench/actor_levers.py "prototype" vs "scene"),
    # 20 held-out rollouts per task: 0.625 with it vs 0.325 for "scene" with the classifier snap (that model's
    # epoch-0 evaluation in bench/online_learning.py). MiniLM only (task ids need none).
    ac_instruction_prototype: bool = False

    # ------------------------------------------------------------------ training (Table: General)
    tokenizer_steps: int = 200 * 200  # N_t epochs x 200 steps
    world_model_steps: int = 100 * 200  # N_w epochs x 200 steps
    filtered_steps: int = 50 * 200  # N_f epochs x 200 steps
    steps_per_epoch: int = 200
    wm_batch_size: int = 128
    ac_batch_size: int = 120
    adam_betas: tuple[float, float] = (0.9, 0.999)
    max_grad_norm: float = 10.0
    target_tasks: tuple[str, ...] = TARGET_TASKS
    task_weights: tuple[float, ...] = TASK_WEIGHTS  # w
    relabel_probability: float = 0.15  # 1 - p (directive relabeling for the actor-critic)
    # online phase (limt train-online). With ``online=True`` every update trains tokenizer, world model
    # (on target-task samples: D_filtered and D_online) and actor-critic jointly, as in the paper's
    # last stage; the offline stage counter no longer applies.
    online: bool = False
    p_max: float = 0.5
    n_rollout: int = 120
    episode_steps: int = 50  # T
    n_max: int = 5000
    # Departure: parts kept fixed in the online phase ("tokenizer", "world_model"); the paper trains all
    # three. At small batches every tokenizer update moves the codes the actor reads and the pretrained
    # policy unlearns (measured: bench/online_learning.py).
    online_frozen: tuple[str, ...] = ()
    # With bc_weight > 0, online rollouts are imitated only where they are worth it: the actions of a
    # successful episode up to its success (self-imitation); False imitates every recorded online action.
    bc_online_successes_only: bool = True

    # ------------------------------------------------------------------ acting
    # Departure: plan with the world model at inference (CEM over H-step action sequences around the
    # actor's own imagined sequence, scored by imagined discounted reward + gamma^H critic value), the
    # paper's own stated limitation. 0 samples = act with the actor.
    plan_samples: int = 0
    plan_iterations: int = 2
    plan_elites: int = 8
    plan_std: float = 0.5  # initial std of the sampled actions around the actor's sequence
    plan_execute_steps: int = 4  # actions of the plan executed before replanning

    def __post_init__(self):
        if self.instruction_snap_by not in ("mean_cosine", "classifier"):
            raise ValueError(f"instruction_snap_by must be 'mean_cosine' or 'classifier', got {self.instruction_snap_by!r}")
        bad = sorted(set(self.online_frozen) - {"tokenizer", "world_model"})
        if bad:
            raise ValueError(f"online_frozen may name 'tokenizer' and 'world_model', got {list(self.online_frozen)} "
                             "(on the command line as JSON: --policy.online_frozen='[\"tokenizer\",\"world_model\"]')")
        super().__post_init__()
        if self.plan_samples and not (0 < self.plan_elites <= self.plan_samples and self.plan_iterations >= 1
                                      and 1 <= self.plan_execute_steps <= self.horizon and self.plan_std > 0):
            raise ValueError(f"planning needs 0 < plan_elites ({self.plan_elites}) <= plan_samples ({self.plan_samples}), "
                             f"plan_iterations >= 1, 1 <= plan_execute_steps ({self.plan_execute_steps}) <= horizon "
                             f"({self.horizon}) and plan_std > 0")
        from limt_lerobot.geometry import get_geometry

        get_geometry(self.reward_geometry)  # a ValueError names the known geometries
        if self.instruction_encoder not in ("minilm", "task_id"):
            raise ValueError(f"instruction_encoder must be 'minilm' or 'task_id', got {self.instruction_encoder!r}")
        if self.actor_critic_instruction not in ("minilm", "task_id"):
            raise ValueError(
                f"actor_critic_instruction must be 'minilm' or 'task_id', got {self.actor_critic_instruction!r}"
            )
        if len(self.task_weights) != len(self.target_tasks):
            raise ValueError(
                f"task_weights has {len(self.task_weights)} entries for {len(self.target_tasks)} target tasks"
            )
        if self.image_size % 16 != 0 or (self.image_size // 16) ** 2 != self.image_tokens:
            raise ValueError(
                f"image_size {self.image_size} with 4 downsamplings gives {(self.image_size // 16) ** 2} image tokens, "
                f"not image_tokens={self.image_tokens}"
            )

    # ------------------------------------------------------------------ LeRobot contract
    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(self.horizon + 1))  # o_t .. o_{t+H}

    # H + 1 complete steps (observation, action, reward) per window: the world model's context is H + 1
    # blocks, and the reward of the last step is stored in the dataset even though its next frame is not
    # in the window.
    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.horizon + 1))  # a_t .. a_{t+H}

    @property
    def reward_delta_indices(self) -> list[int]:
        return list(range(self.horizon + 1))  # r_t .. r_{t+H}

    @property
    def stage_boundaries(self) -> tuple[int, int, int]:
        """Update counts at which the world-model, filtered and actor-critic stages begin."""
        a = self.tokenizer_steps
        b = a + self.world_model_steps
        return a, b, b + self.filtered_steps

    def get_optimizer_preset(self) -> AdamConfig:
        # Per-module learning rates live in the param groups of LIMTPolicy.get_optim_params().
        return AdamConfig(lr=self.tokenizer_lr, betas=self.adam_betas, grad_clip_norm=self.max_grad_norm)

    def get_scheduler_preset(self):
        return None

    @property
    def inputs(self) -> InputSpec:
        """The camera key, state / action sizes and scene key read from ``input_features`` / ``output_features``."""
        return resolve_inputs(self, "LIMT", self.image_key, self.scene_state_key)

    @property
    def gripper_is_binary(self) -> bool:
        return self.binary_gripper if self.binary_gripper is not None else self._dims()[1] == 7

    def _dims(self) -> tuple[int, int]:
        """(state size, action size); the project's 7 / 7 while no features are set (e.g. a bare config)."""
        if not self.input_features and not self.output_features:
            return 7, 7
        spec = self.inputs
        return spec.state_dim, spec.action_dim

    def validate_features(self) -> None:
        spec = self.inputs  # raises, naming what is missing
        needs_scene = [n for n, on in (("ac_scene_input", self.ac_scene_input), ("scene_head_weight > 0",
                       self.scene_head_weight > 0), ("reward_from_state", self.reward_from_state)) if on]
        if needs_scene and spec.scene_key is None:
            raise ValueError(f"LIMT: {', '.join(needs_scene)} need a 24-d scene state (observation.scene_state or "
                             "observation.environment_state, CALVIN's scene_obs layout), which the features lack")
        if self.reward_from_state and not spec.registry_state:
            raise ValueError(f"LIMT: reward_from_state needs {STATE_KEY} to begin with CALVIN's 7 values (TCP position, "
                             f"euler, gripper width); it has {spec.state_dim}")

    # ------------------------------------------------------------------ component configs
    def tokenizer_config(self):
        from limt_lerobot.models.tokenizer import TokenizerConfig

        return TokenizerConfig(
            vocab_size=self.vocab_size, embed_dim=self.tokenizer_embed_dim, channels=self.tokenizer_channels,
            ch_mult=tuple(self.tokenizer_ch_mult), num_res_blocks=self.tokenizer_res_blocks,
            attn_resolutions=tuple(self.tokenizer_attn_resolutions), image_size=self.image_size,
            proprio_dim=self._dims()[0],
            perceptual_weight=self.perceptual_weight, foreground_weight=self.foreground_weight,
            dead_code_reinit=self.dead_code_reinit, background_residual=self.tokenizer_background_residual,
        )

    def world_model_config(self):
        from limt_lerobot.models.world_model import WorldModelConfig

        return WorldModelConfig(
            vocab_size=self.vocab_size, image_tokens=self.image_tokens, proprio_tokens=self.proprio_tokens,
            action_dim=self._dims()[1], proprio_dim=self._dims()[0], lang_dim=self.lang_dim, horizon=self.horizon, embed_dim=self.wm_embed_dim,
            num_layers=self.wm_layers, num_heads=self.wm_heads, embed_dropout=self.wm_embed_dropout,
            resid_dropout=self.wm_resid_dropout, attn_dropout=self.wm_attn_dropout,
            head_layers=self.wm_head_layers, reward_loss_weight=self.reward_loss_weight,
            proprio_head_weight=self.proprio_head_weight,
            proprio_loss_dim_weights=((1, 1, 1) + (0,) * (self._dims()[0] - 3)) if self.proprio_head_position_only else None,
            slot_embedding=self.wm_slot_embedding, copy_hint=self.wm_copy_hint,
            scene_head_dim=24 if self.scene_head_weight > 0 else 0, scene_head_weight=self.scene_head_weight,
            learning_rate=self.wm_lr, weight_decay=self.wm_weight_decay, max_grad_norm=self.max_grad_norm,
        )

    def actor_critic_config(self):
        from limt_lerobot.models.actor_critic import ActorCriticConfig

        return ActorCriticConfig(
            obs_tokens=self.image_tokens + self.proprio_tokens, token_dim=self.tokenizer_embed_dim,
            lang_dim=self.lang_dim, proprio_repeats=self.proprio_repeats, hidden_layers=self.ac_hidden_layers,
            hidden_dim=self.ac_width, gamma=self.gamma, lam=self.lam, learning_rate=self.ac_lr,
            target_update_interval=self.critic_update_interval, entropy_weight=self.entropy_weight,
            proprio_dim=self._dims()[0] + (SCENE_PROBE_DIMS if self.ac_scene_input else 0), action_dim=self._dims()[1],
            return_normalization=self.return_normalization, bc_weight=self.bc_weight,
            max_grad_norm=self.max_grad_norm,
        )
