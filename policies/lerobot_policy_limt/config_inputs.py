"""What the policies' configs share: inputs read from the dataset's features, the gripper rule, the
training instructions they keep."""

from __future__ import annotations

import logging

log = logging.getLogger(__name__)


class FeatureInputs:
    """For a ``PreTrainedConfig`` with ``image_key`` and ``binary_gripper`` fields; ``method_name`` names the
    method in the errors a missing feature raises."""

    method_name = "policy"

    @property
    def inputs(self):
        """Camera key, state / action sizes read from the features (``limt_lerobot.data.features.resolve_inputs``): one
        camera (``image_key`` or the first visual feature), the state and the action, any sizes."""
        from limt_lerobot.data.features import resolve_inputs

        return resolve_inputs(self, self.method_name, self.image_key)

    @property
    def gripper_is_binary(self) -> bool:
        """The last action value is a ±1 gripper: ``binary_gripper``, else for 7-d actions."""
        return self.binary_gripper if self.binary_gripper is not None else self.inputs.action_dim == 7

    def validate_features(self) -> None:
        """A ValueError naming what is missing when the features lack a camera, the state or the action."""
        _ = self.inputs


def adopt_dataset_instructions(config, dataset_meta, who: str) -> None:
    """Fill ``config.training_instructions`` (``{task: [instruction, ...]}``) from the training dataset, once: a
    loaded checkpoint keeps its own bank, which is what its front-end and statistics were fitted on."""
    if dataset_meta is None or getattr(dataset_meta, "tasks", None) is None or config.training_instructions:
        return
    from limt_lerobot.data.instructions import dataset_instructions

    config.training_instructions = dataset_instructions(dataset_meta)
    n = sum(len(v) for v in config.training_instructions.values())
    log.info(
        "%s: fitted on the dataset's %d instructions of %d tasks", who, n, len(config.training_instructions)
    )


def seen_instructions(config) -> dict[str, list[str]]:
    """``{task: [instruction, ...]}`` a policy of ``config`` was fitted on (``limt_lerobot``'s ``config_bank``)."""
    from limt_lerobot.models.instructions import config_bank

    return config_bank(config)


def front_end_lever(config) -> str:
    """A baseline's instruction front-end (``instruction_encoder``, standardisation, snap, prototype) for the levers
    table, in LIMT's words (``describe_front_end``)."""
    from limt_lerobot.models.instructions import describe_front_end

    return describe_front_end(
        config.instruction_encoder,
        config.standardize_instructions,
        config.instruction_snap,
        config.instruction_snap_by,
        config.instruction_prototype,
    )
