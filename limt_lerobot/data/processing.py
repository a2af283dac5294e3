"""The policies' LeRobot pre/post-processors: LeRobot's default pipeline plus one step that resizes the camera
the policy reads to its input resolution (any dataset's or env's image size works, as for LeRobot's policies).

The step is registered with LeRobot's processor registry, so a saved ``policy_preprocessor.json`` reloads it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry
from torch import Tensor


def resize_images(images: Tensor, size: int) -> Tensor:
    """(..., C, H, W) float images -> (..., C, size, size): area-style (antialiased bilinear) resize, unchanged
    when already that size."""
    if tuple(images.shape[-2:]) == (size, size):
        return images
    lead = images.shape[:-3]
    flat = images.reshape(-1, *images.shape[-3:]).float()
    out = F.interpolate(flat, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return out.clamp(0.0, 1.0).reshape(*lead, *out.shape[-3:])


@ProcessorStepRegistry.register("limt_resize_images")
@dataclass
class ResizeImagesProcessorStep(ObservationProcessorStep):
    """Resizes the observation images ``image_keys`` to ``size`` x ``size`` (windows (B, T, C, H, W) or frames)."""

    image_keys: list[str] = field(default_factory=list)
    size: int = 64

    def observation(self, observation: dict) -> dict:
        out = dict(observation)
        for key in self.image_keys:
            if key in out and torch.is_tensor(out[key]) and out[key].dim() >= 3:
                out[key] = resize_images(out[key], self.size)
        return out

    def get_config(self) -> dict[str, Any]:
        return {"image_keys": list(self.image_keys), "size": self.size}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = features.get(PipelineFeatureType.OBSERVATION, {})
        for key in self.image_keys:
            if key in obs:
                obs[key] = PolicyFeature(type=obs[key].type, shape=(obs[key].shape[0], self.size, self.size))
        return features


def make_pre_post_processors(
    config,
    dataset_stats: dict | None = None,
    image_size: int | None = None,
    image_keys: list[str] | None = None,
    source_steps: list | None = None,
):
    """LeRobot's default pipelines (rename -> batch -> device -> normalise; unnormalise -> cpu) with the camera
    resize between device and normalisation; ``source_steps`` come first (they complete the loader's batch)."""
    from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines

    s = make_default_policy_processor_steps(config, dataset_stats)
    resize = ResizeImagesProcessorStep(
        image_keys=list(image_keys or []), size=int(image_size or config.image_size)
    )
    return make_policy_processor_pipelines(
        input_steps=[*(source_steps or []), s.rename_observations, s.add_batch_dim, s.to_device, resize, s.normalize],
        output_steps=[s.unnormalize, s.to_cpu],
    )
