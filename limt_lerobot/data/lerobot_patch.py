"""A faster image embedding for LeRobot's episode writer, in place only while the project saves an episode.

What: ``lerobot.datasets.dataset_writer.embed_images`` (LeRobot 0.6.1), which ``save_episode`` calls to embed
each frame's PNG in the episode's parquet table, is swapped for ``_embed_images_batched``, the same embedding
done in one batched ``datasets.map`` call per episode, inside ``with batched_image_embedding():`` only.

Why: LeRobot runs one ``map`` call per frame, which rebuilds the table each time; the batched call writes the
same files for markedly less CPU per frame. It matters only where the project goes through
LeRobot's writer (``EpisodeWriter`` with ``video`` or ``through_lerobot``); image datasets are written by the
project's own ``LeRobotV3Writer`` and never reach it.

Scope: nothing happens at import. ``EpisodeWriter.add_episode`` wraps its ``save_episode`` call in
``batched_image_embedding()``, which puts LeRobot's function back when the block ends (also on an error), and
swaps only while ``dataset_writer.embed_images`` is still LeRobot's ``io_utils.embed_images``: a LeRobot that
changes the function keeps its own, and so does a block nested in another one.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator


def _embed_images_batched(dataset):
    """``lerobot.datasets.io_utils.embed_images`` with ``batched=True``: the same table, built once per batch
    of frames instead of once per frame."""
    from datasets.table import embed_table_storage

    fmt = dataset.format
    dataset = dataset.with_format("arrow")
    dataset = dataset.map(embed_table_storage, batched=True)
    return dataset.with_format(**fmt)


@contextlib.contextmanager
def batched_image_embedding() -> Iterator[bool]:
    """While the block runs, LeRobot's episode writer embeds images in one batch per episode (the written files
    are the same); yields True when this block put the batched function in place. LeRobot's own function is
    back when the block ends."""
    import lerobot.datasets.dataset_writer as dw
    from lerobot.datasets import io_utils

    original = io_utils.embed_images
    if getattr(dw, "embed_images", None) is not original:
        yield False  # a LeRobot with another function, or an enclosing block: leave it as it is
        return
    dw.embed_images = _embed_images_batched
    try:
        yield True
    finally:
        if dw.embed_images is _embed_images_batched:
            dw.embed_images = original
