"""Pre/post-processors for MBRL-ST: LeRobot's default pipeline (rename, batch, device, normalise) after the
training dataset's step (``dataset_windows``: stored imitate flags; the members' windows with ``cache_dataset``,
built once for all of them), with the camera resized to the policy's input resolution
(``limt_lerobot.data.processing``).

The normalisation mapping is IDENTITY throughout (as LIMT's): actions are already in [-1, 1] and the policy
standardises proprioception itself with the dataset statistics it keeps as buffers.
"""

from __future__ import annotations

from limt_lerobot.data.processing import make_pre_post_processors

from .configuration_mbrl_st import MBRLSTConfig
from .dataset_windows import dataset_windows_step


def make_mbrl_st_pre_post_processors(
    config: MBRLSTConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs
):
    source = dataset_windows_step(config, dataset_meta)
    return make_pre_post_processors(
        config, dataset_stats, config.image_size, [config.inputs.image_key], [source]
    )
