"""What the baselines' configs share: inputs read from the dataset's features and the gripper rule."""

from __future__ import annotations


class FeatureInputs:
    """For a ``PreTrainedConfig`` with ``image_key`` and ``binary_gripper`` fields; ``method_name`` names the
    method in the errors a missing feature raises."""

    method_name = "policy"

    @property
    def inputs(self):
        """Camera key, state / action sizes read from the features (``limt_lerobot.features.resolve_inputs``): one
        camera (``image_key`` or the first visual feature), the state and the action, any sizes."""
        from limt_lerobot.features import resolve_inputs

        return resolve_inputs(self, self.method_name, self.image_key)

    @property
    def gripper_is_binary(self) -> bool:
        """The last action value is a ±1 gripper: ``binary_gripper``, else for 7-d actions."""
        return self.binary_gripper if self.binary_gripper is not None else self.inputs.action_dim == 7

    def validate_features(self) -> None:
        """A ValueError naming what is missing when the features lack a camera, the state or the action."""
        _ = self.inputs
