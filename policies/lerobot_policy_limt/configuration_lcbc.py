"""LCBCConfig: language-conditioned behaviour cloning, ``--policy.type=lcbc`` (LC-BC).

The policy of MT-SAC:raw without the critics: a small conv net over the 64x64 frame, the projected
instruction (MiniLM by default) and the proprioception repeated b times into LIMT's actor network (ELU MLP
with stride-2 skips), a tanh-squashed Gaussian trained by the log-likelihood of the recorded actions (LIMT's
behaviour-cloning term on its own). It learns from the offline play data only: ``lerobot-train`` on the
play dataset is its pretraining; in ``limt train-online`` it collects nothing (``uses_online_data`` False)
and keeps cloning D_filtered for the same number of updates, so its curve shares the others' axis.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamConfig

from limt_lerobot.tasks.registry import TARGET_TASKS

from .config_inputs import FeatureInputs, front_end_lever


@PreTrainedConfig.register_subclass("lcbc")
@dataclass
class LCBCConfig(FeatureInputs, PreTrainedConfig):
    method_name = "LC-BC"  # in the errors of missing features
    uses_online_data = False  # class attribute (not a field): the online loop skips collection for LC-BC

    n_obs_steps: int = 1
    n_action_steps: int = 1
    image_size: int = 64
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
    conv_channels: tuple[int, ...] = (32, 64, 128, 512)
    random_shift: int = 4
    allow_validation_data: bool = False  # train on a dataset converted from CALVIN's validation split
    instruction_encoder: str = "minilm"
    lang_dim: int = 384
    lang_proj_dim: int = 256
    standardize_instructions: bool = False
    # {task: [instruction, ...]} of the training dataset (filled from it; saved): standardisation and relabeling
    training_instructions: dict[str, list[str]] = field(default_factory=dict)
    # LIMT's instruction front-end, fitted on training_instructions (MiniLM only): an unseen instruction snapped
    # to the nearest training one of the task it names (by "mean_cosine" or "classifier"), or read as the task's
    # prototype, the mean embedding of its training instructions
    instruction_snap: bool = False
    instruction_snap_by: str = "mean_cosine"
    instruction_prototype: bool = False
    hidden_layers: int = 9
    hidden_dim: int = 2048
    proprio_repeats: int = 10
    lr: float = 3e-4
    max_grad_norm: float = 10.0
    adam_betas: tuple[float, float] = (0.9, 0.999)
    action_clip: float = 0.98  # recorded actions (gripper exactly +-1) are clipped before atanh
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    mean_limit: float = 4.0
    target_tasks: tuple[str, ...] = TARGET_TASKS  # the tasks it is evaluated on (it clones every task's data)

    @property
    def batch_sample(self) -> str:
        """What one element of a training batch is, for a levers table."""
        return "frames"

    def levers(self) -> dict[str, str]:
        """The levers this config gives LC-BC, as an experiment's levers table shows them."""
        return {
            "BC term": "its objective",
            "instruction front-end": front_end_lever(self),
            "return normalisation": "-",
            "online": "no online data" if not self.uses_online_data else "-",
            "privileged state": "none",
        }

    def __post_init__(self):
        super().__post_init__()
        if self.instruction_encoder not in ("minilm", "task_id"):
            raise ValueError(
                f"instruction_encoder must be 'minilm' or 'task_id', got {self.instruction_encoder!r}"
            )
        if not 0 < self.action_clip < 1:
            raise ValueError(f"action_clip must be in (0, 1), got {self.action_clip}")

    @property
    def observation_delta_indices(self) -> None:
        return None  # single frames

    @property
    def action_delta_indices(self) -> None:
        return None

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamConfig:
        return AdamConfig(lr=self.lr, betas=self.adam_betas, grad_clip_norm=self.max_grad_norm)

    def get_scheduler_preset(self):
        return None
