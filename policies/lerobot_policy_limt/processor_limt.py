"""Pre/post-processors for LIMT: LeRobot's default pipeline (rename, batch, device, normalise) after the step that
completes lerobot-train's batches from the training dataset (``dataset_windows``: stored imitate flags; the
windows with ``cache_dataset``), plus a resize of the camera LIMT reads to the tokenizer's resolution, so any
dataset's or env's image size works.

LIMT's normalisation mapping is IDENTITY throughout: rewards are computed from raw state by the task
registry, actions are already in [-1, 1], and the tokenizer normalises proprioception itself with
the dataset statistics it keeps as buffers.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline

from limt_lerobot.data.processing import make_pre_post_processors

from .configuration_limt import LIMTConfig
from .dataset_windows import dataset_windows_step


def make_limt_pre_post_processors(
    config: LIMTConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
    dataset_meta=None,
    **kwargs,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    source = dataset_windows_step(config, dataset_meta)
    return make_pre_post_processors(
        config, dataset_stats, config.image_size, [config.inputs.image_key], [source]
    )
