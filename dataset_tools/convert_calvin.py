"""``limt-dataset convert-calvin``: CALVIN's raw release (one split directory) to a LeRobot v3 dataset.

Each annotated window of ``lang_annotations/auto_lang_ann.npy`` becomes one episode whose ``task`` is
CALVIN's own instruction for it (training or validation split alike) and whose ``observation.task_id`` is
its canonical task name's index. Rewards and success come from the task registry (``limt_lerobot.data.contract``'s
docstring). Images are area-resized to 64x64 unless ``--image_size=native``. Block poses are reordered to
scene D's red, blue, pink (scenes A and C store them in another order; ``scene_info.npy`` says which
scene a frame is from; ``--scene`` overrides it, e.g. for old D splits whose scene_info wrongly said A).

The conversion streams window by window (memory bounded by one window), writes image datasets directly in
LeRobot v3's layout (``limt_lerobot.data.LeRobotV3Writer``; ``--video=true`` goes through LeRobot's writer),
runs shards of windows in parallel processes, and is resumable and atomic (``sharding``).
"""

from __future__ import annotations

import dataclasses
from collections import Counter
from pathlib import Path

import numpy as np

from dataset_tools.calvin_format import CalvinSplit, Window, block_permutation, read_frame
from dataset_tools.sharding import ShardJob, run_sharded, split_evenly
from limt_lerobot.data import (
    DEFAULT_IMAGE_SIZE,
    WRITER_FORMAT,
    BadInputError,
    EpisodeData,
    EpisodeWriter,
    Summary,
    default_repo_id,
    resize_image,
    write_limt_meta,
)

# Rewards of converted CALVIN data use scene D's positions (limt_lerobot.tasks.geometry.CALVIN_D); CALVIN's scenes
# A-C place the fixtures elsewhere, so their rewards' distance terms are approximate.
CALVIN_GEOMETRY = "calvin_d"

# windows per shard (~500 frames): the unit of parallelism and of resuming; small shards keep the workers
# evenly busy to the end, and the merge packs them into LeRobot-sized files anyway
DEFAULT_SHARD_SIZE = 8


def parse_image_size(value) -> int | None:
    """``64`` -> 64, ``native`` -> None."""
    if value is None or str(value).lower() == "native":
        return None
    try:
        size = int(value)
    except ValueError:
        raise BadInputError(f"--image_size must be a positive integer or 'native', got {value!r}") from None
    if size <= 0:
        raise BadInputError(f"--image_size must be positive, got {size}")
    return size


def convert_calvin(
    src: str | Path,
    out: str | Path,
    image_size: int | str | None = DEFAULT_IMAGE_SIZE,
    workers: int = 1,
    repo_id: str | None = None,
    overwrite: bool = False,
    video: bool = False,
    scene: str = "auto",
    shard_size: int = DEFAULT_SHARD_SIZE,
    progress: bool = True,
) -> Summary:
    """Convert the CALVIN split directory ``src`` into a LeRobot dataset at ``out``; returns a Summary."""
    src, out = Path(src).absolute(), Path(out).absolute()
    size = parse_image_size(image_size) if not isinstance(image_size, int) else image_size
    split = CalvinSplit(src, scene=scene)
    if not split.windows:
        raise BadInputError(f"{split.ann_path}: no annotated windows")
    clipped = split.check_windows()
    first = split.read_frame(split.windows[0].start, split.windows[0])
    native_hw = tuple(first["rgb_static"].shape[:2])
    image_hw = native_hw if size is None else (size, size)
    repo_id = repo_id or default_repo_id(out)

    shards = split_evenly(split.windows, max(1, int(shard_size)))
    specs = [
        {
            "src": str(src),
            "windows": [dataclasses.astuple(w) for w in ws],
            "size": size,
            "native_hw": native_hw,
            "image_hw": image_hw,
            "video": video,
            "scene_ranges": split.scene_ranges,
            "repo_id": repo_id,
        }
        for ws in shards
    ]
    total = sum(w.length for w in split.windows)
    per_task = Counter(w.task for w in split.windows)

    def finalize(name: str, root: Path, results: list[dict]) -> None:
        write_limt_meta(
            root,
            "annotated",
            source={
                "type": "calvin",
                "path": str(src),
                "split": src.name,
                "windows": len(split.windows),
                "scenes": sorted({s for s, _, _ in split.scene_ranges}),
                "calvin_split": split.split_kind,
            },
            image_hw=image_hw,
            reward_geometry=CALVIN_GEOMETRY,
            repo_id=repo_id,
            episodes_per_task=dict(sorted(per_task.items())),
            native_image_size=list(native_hw),
            resize="PIL box (area)" if size is not None else None,
            block_order="scene D: red, blue, pink",
            windows_shortened_at_recording_end=clipped,
            created_by="limt-dataset convert-calvin",
        )

    job = ShardJob(
        outputs={"": out},
        repo_ids={"": repo_id},
        fingerprint={
            "cmd": "convert-calvin",
            **split.fingerprint(),
            "size": size,
            "video": video,
            "scene": scene,
            "shard_size": int(shard_size),
            "repo_id": repo_id,
            "writer": WRITER_FORMAT,
        },
        shards=specs,
        worker=convert_shard,
        total=total,
        unit="frame",
        desc=f"convert {src.name}",
        finalize=finalize,
        uses_lerobot=video,
    )
    results = run_sharded(job, workers=workers, overwrite=overwrite, progress_bar=progress)
    frames = sum(r["counts"][""]["frames"] for r in results)
    return Summary(
        str(out),
        len(split.windows),
        frames,
        {
            "episodes_per_task": dict(sorted(per_task.items())),
            "image_size": list(image_hw),
            "timing": job.extra.get("timing", {}),
        },
    )


def read_window(src: Path, w: Window, size: int | None, native_hw, scene_ranges) -> EpisodeData:
    """Frames ``w.start..w.end`` of a split as one episode (images resized, blocks in scene D order)."""
    scene_letters = {s for s, lo, hi in scene_ranges if not (hi < w.start or lo > w.end)}
    if len(scene_letters) != 1:
        raise BadInputError(
            f"{src}: window {w.index} (frames {w.start}..{w.end}) spans scenes {sorted(scene_letters)} "
            "in scene_info.npy"
        )
    perm = block_permutation(scene_letters.pop())
    T = w.length
    h, wd = native_hw if size is None else (size, size)
    images = np.empty((T, h, wd, 3), np.uint8)
    robot = np.empty((T, 15), np.float32)
    scene = np.empty((T, 24), np.float32)
    actions = np.empty((T, 7), np.float32)
    for t, f in enumerate(range(w.start, w.end + 1)):
        fr = read_frame(src, f, w, native_hw)
        images[t] = resize_image(fr["rgb_static"], size)
        robot[t] = fr["robot_obs"]
        scene[t] = fr["scene_obs"] if perm is None else fr["scene_obs"][perm]
        actions[t] = fr["rel_actions"]
    return EpisodeData(images, robot, scene, actions, [w.task] * T, [w.instruction] * T, annotated=True)


def convert_shard(spec: dict, dirs: dict[str, Path], progress) -> dict:
    """Worker: write one shard's windows as a LeRobot dataset at ``dirs[""]``."""
    src = Path(spec["src"])
    writer = EpisodeWriter(
        dirs[""],
        spec["repo_id"] + "_shard",
        tuple(spec["image_hw"]),
        video=spec["video"],
        geometry=CALVIN_GEOMETRY,
    )
    frames = 0
    try:
        for fields in spec["windows"]:
            w = Window(*fields)
            ep = read_window(src, w, spec["size"], tuple(spec["native_hw"]), spec["scene_ranges"])
            frames += writer.add_episode(ep)
            progress(len(ep))
        writer.finalize()
    except BaseException:
        writer.abort()
        raise
    return {"units": frames}
