"""The one change the project makes to LeRobot's own code: a monkeypatch of its episode writer.

What: ``lerobot.datasets.dataset_writer.embed_images`` (LeRobot 0.6.1), which ``save_episode`` calls to embed
each frame's PNG in the episode's parquet table, is replaced by ``_embed_images_batched``, the same embedding
done in one batched ``datasets.map`` call per episode.

Why: LeRobot runs one ``map`` call per frame, which rebuilds the table each time; the batched call writes the
same files for markedly less CPU per frame. It matters only where the project goes through
LeRobot's writer (``EpisodeWriter`` with ``video`` or ``through_lerobot``); image datasets are written by the
project's own ``LeRobotV3Writer`` and never reach it.

Scope: applied by ``use_batched_image_embedding()`` (the LeRobot-backed ``EpisodeWriter`` calls it), only
while ``dataset_writer.embed_images`` is still LeRobot's ``io_utils.embed_images``: a LeRobot that changes
the function keeps its own.
"""

from __future__ import annotations


def _embed_images_batched(dataset):
    """``lerobot.datasets.io_utils.embed_images`` with ``batched=True``: the same table, built once per batch
    of frames instead of once per frame."""
    from datasets.table import embed_table_storage

    fmt = dataset.format
    dataset = dataset.with_format("arrow")
    dataset = dataset.map(embed_table_storage, batched=True)
    return dataset.with_format(**fmt)


def use_batched_image_embedding() -> bool:
    """Make LeRobot's episode writer embed images in one batch per episode (the written files are the same);
    True when the patch is in place. Only replaces the function it knows."""
    import lerobot.datasets.dataset_writer as dw
    from lerobot.datasets import io_utils

    if getattr(dw, "embed_images", None) is io_utils.embed_images:
        dw.embed_images = _embed_images_batched
    return dw.embed_images is _embed_images_batched
