"""LIMTConfig: ``--policy.type=limt``. Defaults are the paper's appendix tables; ``configs/paper.json`` equals them.

The parts' options are nested configs (``--policy.tokenizer.vocab_size``, ``--policy.world_model.num_layers``,
``--policy.actor_critic.bc_weight``, ``--policy.language.snap``, ``--policy.planning.samples``), each documented
in its own class. Shapes shared between parts (vocabulary, tokens per frame, state / action / language sizes,
horizon) are set here from the features and the other parts; values given for them are overwritten.
The departures from the paper, each off here and measured, are listed in ``docs/departures.md``.

Offline training runs the paper's stages inside ``lerobot-train``; the stage follows from an update counter
kept as a registered buffer (it survives ``--resume``): ``tokenizer_steps`` tokenizer updates, then
``world_model_steps`` world-model updates with relabeling, ``filtered_steps`` on D_filtered (a mask on the
batch), then the actor-critic in imagination (the paper starts it with the online phase; offline it is the
policy ``select_action`` uses before fine-tuning).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig

from limt_lerobot.data.features import InputSpec, resolve_inputs
from limt_lerobot.data.keys import STATE_KEY
from limt_lerobot.models.actor_critic import ActorCriticConfig, ActorCriticOptions
from limt_lerobot.models.instructions import LanguageConfig
from limt_lerobot.models.limt import SCENE_PROBE_DIMS, STAGES, PlanningConfig
from limt_lerobot.models.tokenizer import TokenizerConfig, TokenizerOptions
from limt_lerobot.models.world_model import WorldModelConfig, WorldModelOptions
from limt_lerobot.tasks.registry import TARGET_TASKS, TASK_WEIGHTS

from .config_migration import (
    FlatConfigError,
    flat_fields,
    migrate_flat_config,
    removed_fields,
)

__all__ = [
    "LIMTConfig",
    "STAGES",
    "SCENE_PROBE_DIMS",
]


@PreTrainedConfig.register_subclass("limt")
@dataclass
class LIMTConfig(PreTrainedConfig):
    """LIMT's options. Defaults: the paper's appendix tables.

    Args:
        n_obs_steps: observation frames per decision (1).
        n_action_steps: actions executed per policy call (1; with planning, ``planning.execute_steps``).
        image_size: the tokenizer's input resolution; the preprocessor resizes the camera to it.
        image_key: the camera the tokenizer reads (a visual input feature); None: the first visual feature.
        scene_state_key: the 24-d CALVIN scene_obs feature relabeling reads; None: ``observation.scene_state``,
            else ``observation.environment_state`` when 24-d. Without one, relabeling and D_filtered are off.
        binary_gripper: binarise the action's last value (>= 0 -> +1, else -1) at the env boundary; None: on for
            7-d actions (CALVIN's layout).
        normalization_mapping: identity for every feature: rewards are computed from raw state, and the model
            normalises proprioception itself with the dataset's statistics.
        horizon: H, imagined steps and world-model window (H + 1 frames per training sample).
        tokenizer: the discrete autoencoder's options (``TokenizerOptions``; the module's whole spec, shapes
            included: ``tokenizer_config``).
        world_model: the GPT world model's options (``WorldModelOptions``; spec: ``world_model_config``).
        actor_critic: actor and critic MLPs and their objective (``ActorCriticOptions``; spec:
            ``actor_critic_config``).
        language: instruction encoders and the actor-critic's front-end (``LanguageConfig``).
        planning: CEM planning at inference (``PlanningConfig``; off).
        target_tasks: the tasks the agent learns (T).
        task_weights: w, directive relabeling's task weights (one per target task).
        relabel_probability: 1 - p, the share of actor-critic samples given another target task's instruction.
        reward_geometry: whose positions the registry's rewards use ("playtable" or "calvin_d"); the dataset's
            meta/limt.json says which.
        allow_validation_data: train on a dataset converted from CALVIN's validation split (refused otherwise).
        ac_scene_input: the actor-critic also reads the articulated scene estimated from the tokens by a probe
            trained on the recorded scene state (departure; acting needs the image alone).
        tokenizer_steps: N_t epochs x 200 updates of the tokenizer stage.
        world_model_steps: N_w epochs x 200 updates of the world-model stage (with relabeling).
        filtered_steps: N_f epochs x 200 updates on D_filtered.
        train_tokenizer_with_world_model: the world-model stages train the tokenizer too (the paper); False keeps
            it fixed after its stage (departure), which lets ``cache_dataset`` reuse each frame's tokens.
        adam_betas: Adam's betas.
        max_grad_norm: gradient clipping of every part.
        online: every update trains the parts jointly (the online phase; set by ``limt train-online``, whose
            config holds the online loop's settings: rollouts, T, updates per epoch, batch, n_max, p_max).
        online_frozen: parts kept fixed online ("tokenizer", "world_model"; departure).
        cache_dataset: the dataloader loads one frame per sample and the preprocessor's first step replaces it by
            its window, read by the batch's ``index`` from the training dataset held in memory (frames decoded
            once; ``dataset_windows``); the policy caches tokens by frame while the tokenizer is fixed. Same
            losses as LeRobot's windows (tested); no image augmentation in this mode.
    """

    n_obs_steps: int = 1
    n_action_steps: int = 1
    image_size: int = 64
    image_key: str | None = None
    scene_state_key: str | None = None
    binary_gripper: bool | None = None
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ENV": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )
    horizon: int = 8

    tokenizer: TokenizerOptions = field(default_factory=TokenizerOptions)
    world_model: WorldModelOptions = field(default_factory=WorldModelOptions)
    actor_critic: ActorCriticOptions = field(default_factory=ActorCriticOptions)
    language: LanguageConfig = field(default_factory=LanguageConfig)
    planning: PlanningConfig = field(default_factory=PlanningConfig)

    target_tasks: tuple[str, ...] = TARGET_TASKS
    task_weights: tuple[float, ...] = TASK_WEIGHTS
    relabel_probability: float = 0.15
    reward_geometry: str = "playtable"
    allow_validation_data: bool = False
    ac_scene_input: bool = False

    tokenizer_steps: int = 200 * 200
    world_model_steps: int = 100 * 200
    filtered_steps: int = 50 * 200
    train_tokenizer_with_world_model: bool = True
    adam_betas: tuple[float, float] = (0.9, 0.999)
    max_grad_norm: float = 10.0

    online: bool = False
    online_frozen: tuple[str, ...] = ()

    cache_dataset: bool = False

    def __post_init__(self):
        bad = sorted(set(self.online_frozen) - {"tokenizer", "world_model"})
        if bad:
            raise ValueError(
                f"online_frozen may name 'tokenizer' and 'world_model', got {list(self.online_frozen)} "
                '(on the command line as JSON: --policy.online_frozen=\'["tokenizer","world_model"]\')'
            )
        super().__post_init__()
        self.planning.check(self.horizon)
        from limt_lerobot.tasks.geometry import get_geometry

        get_geometry(self.reward_geometry)  # a ValueError names the known geometries
        if len(self.task_weights) != len(self.target_tasks):
            raise ValueError(
                f"task_weights has {len(self.task_weights)} entries for {len(self.target_tasks)} target tasks"
            )
        self.sync_parts()

    @property
    def batch_sample(self) -> str:
        """What one element of a training batch is, for a levers table (batch sizes differ in meaning across
        policies: LIMT's counts windows, MT-SAC's transitions, LC-BC's frames)."""
        return f"windows of {self.horizon + 1} frames"

    def levers(self) -> dict[str, str]:
        """The levers this config gives LIMT, as an experiment's levers table shows them."""
        from limt_lerobot.models.instructions import describe_front_end

        lang, ac = self.language, self.actor_critic
        bc = f"weight {ac.bc_weight:g}" if ac.bc_weight else "-"
        if not ac.imagination:
            bc += " (alone: no imagination, no critic, no world model)"
        priv = ["scene probe (true scene_state)"] * self.ac_scene_input
        return {
            "BC term": bc,
            "instruction front-end": describe_front_end(
                lang.actor_critic_encoder,
                lang.standardize,
                lang.snap,
                lang.snap_by,
                lang.prototype,
                lang.encoder,
            ),
            "return normalisation": ac.return_normalization if ac.imagination else "-",
            "online": f"frozen {'+'.join(self.online_frozen)}" if self.online_frozen else "all parts train",
            "privileged state": ", ".join(priv) or "none",
        }

    @property
    def training_instructions(self) -> dict[str, list[str]]:
        """The training dataset's instructions per task (``language.training_instructions``)."""
        return self.language.training_instructions

    @training_instructions.setter
    def training_instructions(self, bank: dict[str, list[str]]) -> None:
        self.language.training_instructions = {str(k): [str(t) for t in v] for k, v in bank.items()}

    @staticmethod
    def migrate_fields(fields: dict) -> dict:
        """A field dict that may use the flat pre-nesting names -> the nested layout, without the fields that are
        no longer options (``REMOVED_FIELDS``: shapes, online-loop settings, removed options at their kept value)
        (``limt migrate-checkpoint`` rewrites a checkpoint's config.json with it)."""
        return migrate_flat_config(dict(fields))

    @staticmethod
    def flat_fields(fields: dict) -> list[str]:
        """The flat pre-nesting names and the removed fields ``fields`` still uses (what ``migrate_fields``
        moves or drops)."""
        return flat_fields(fields) + removed_fields(fields)

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, **kwargs):
        """LeRobot's ``from_pretrained``; a local config.json in the flat pre-nesting layout raises
        ``FlatConfigError`` (the file, its old fields, the ``limt migrate-checkpoint`` command to run)."""
        config_file = Path(pretrained_name_or_path) / "config.json"
        if config_file.is_file():
            with open(config_file) as f:
                d = json.load(f)
            old = flat_fields(d) + removed_fields(d)
            if old:
                raise FlatConfigError(config_file, old)
        return super().from_pretrained(pretrained_name_or_path, **kwargs)

    def sync_parts(self) -> None:
        """Check that the parts' specs build from this config and the features (``tokenizer_config``,
        ``world_model_config``, ``actor_critic_config``: a ValueError names what is wrong)."""
        self.actor_critic_config  # noqa: B018 - builds (and so checks) all three
        # the shapes the nested tokenizer options' ``to_spec`` reads (``tokenizer_spec_of``)
        state_dim, _ = self._dims()
        self.tokenizer.shapes = {"image_size": self.image_size, "proprio_dim": state_dim}

    @property
    def tokenizer_config(self) -> TokenizerConfig:
        """The tokenizer module's spec: ``tokenizer``'s options with the image size and state size."""
        state_dim, _ = self._dims()
        return TokenizerConfig(
            **dataclasses.asdict(self.tokenizer), image_size=self.image_size, proprio_dim=state_dim
        )

    @property
    def world_model_config(self) -> WorldModelConfig:
        """The world-model module's spec: ``world_model``'s options with the shapes the other parts set."""
        state_dim, action_dim = self._dims()
        tok = self.tokenizer_config
        return WorldModelConfig(
            **dataclasses.asdict(self.world_model),
            vocab_size=tok.vocab_size,
            proprio_vocab_size=tok.vocab_size,
            image_tokens=tok.num_image_tokens,
            proprio_tokens=1,
            action_dim=action_dim,
            proprio_dim=state_dim,
            lang_dim=self.language.dim,
            horizon=self.horizon,
            context_steps=self.horizon + 1,
            max_grad_norm=self.max_grad_norm,
        )

    @property
    def actor_critic_config(self) -> ActorCriticConfig:
        """The actor-critic module's spec: ``actor_critic``'s options with the shapes the other parts set."""
        state_dim, action_dim = self._dims()
        tok = self.tokenizer_config
        self.world_model_config  # noqa: B018 - checked with the others
        return ActorCriticConfig(
            **dataclasses.asdict(self.actor_critic),
            obs_tokens=tok.num_tokens,
            token_dim=tok.embed_dim,
            lang_dim=self.language.dim,
            proprio_dim=state_dim + (SCENE_PROBE_DIMS if self.ac_scene_input else 0),
            action_dim=action_dim,
            max_grad_norm=self.max_grad_norm,
        )

    # ------------------------------------------------------------------ LeRobot contract
    @property
    def observation_delta_indices(self) -> list[int] | None:
        # o_t .. o_{t+H}; with cache_dataset the preprocessor builds the window from memory by the frame index
        return None if self.cache_dataset else list(range(self.horizon + 1))

    # H + 1 complete steps (observation, action, reward) per window: the world model's context is H + 1
    # blocks, and the reward of the last step is stored even though its next frame is not in the window.
    @property
    def action_delta_indices(self) -> list[int] | None:
        return None if self.cache_dataset else list(range(self.horizon + 1))

    @property
    def reward_delta_indices(self) -> list[int] | None:
        return None if self.cache_dataset else list(range(self.horizon + 1))

    @property
    def stage_boundaries(self) -> tuple[int, int, int]:
        """Update counts at which the world-model, filtered and actor-critic stages begin."""
        a = self.tokenizer_steps
        b = a + self.world_model_steps
        return a, b, b + self.filtered_steps

    def stage_at(self, update: int) -> str:
        """The stage of offline update number ``update`` (``online`` for the online phase)."""
        if self.online:
            return "online"
        a, b, c = self.stage_boundaries
        return STAGES[0 if update < a else 1 if update < b else 2 if update < c else 3]

    def get_optimizer_preset(self) -> AdamConfig:
        # per-part learning rates live in the parameter groups of LIMTPolicy.get_optim_params()
        return AdamConfig(
            lr=self.tokenizer.learning_rate, betas=self.adam_betas, grad_clip_norm=self.max_grad_norm
        )

    def get_scheduler_preset(self):
        return None

    @property
    def image_tokens(self) -> int:
        return self.tokenizer_config.num_image_tokens

    @property
    def inputs(self) -> InputSpec:
        """The camera key, state / action sizes and scene key read from ``input_features`` / ``output_features``."""
        return resolve_inputs(self, "LIMT", self.image_key, self.scene_state_key)

    @property
    def gripper_is_binary(self) -> bool:
        return self.binary_gripper if self.binary_gripper is not None else self._dims()[1] == 7

    def _dims(self) -> tuple[int, int]:
        """(state size, action size); the project's 7 / 7 while no features are set (e.g. a bare config)."""
        state = (self.input_features or {}).get(STATE_KEY)
        action = (self.output_features or {}).get("action")
        # before the features are known (or while validate_features has yet to name what is missing): 7 / 7
        return (int(state.shape[0]) if state is not None else 7), (
            int(action.shape[0]) if action is not None else 7
        )

    def validate_features(self) -> None:
        spec = self.inputs  # raises, naming what is missing
        self.sync_parts()
        if self.ac_scene_input and spec.scene_key is None:
            raise ValueError(
                "LIMT: ac_scene_input needs a 24-d scene state (observation.scene_state or "
                "observation.environment_state, CALVIN's scene_obs layout), which the features lack"
            )
