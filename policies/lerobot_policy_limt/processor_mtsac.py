"""Pre/post-processors for MT-SAC: LeRobot's default pipeline (rename, batch, device, normalise) with the
camera resized to the policy's input resolution (``limt_lerobot.data.processing``).

The normalisation mapping is IDENTITY throughout (as LIMT's): actions are already in [-1, 1] and the policy
standardises proprioception itself with the dataset statistics it keeps as buffers.
"""

from __future__ import annotations

from limt_lerobot.data.processing import make_pre_post_processors

from .configuration_mtsac import MTSACConfig


def make_mtsac_pre_post_processors(config: MTSACConfig, dataset_stats: dict | None = None, **kwargs):
    return make_pre_post_processors(config, dataset_stats, config.image_size, [config.inputs.image_key])
