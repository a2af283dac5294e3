"""The online buffer D_online: rollouts kept on disk as LeRobot v3 datasets, capped at ``n_max`` episodes.

Layout under ``root``::

    chunks/000001/        one LeRobot v3 dataset per ``append()`` (in the loop: one epoch's rollouts),
    chunks/000002/        in the data contract (DESIGN.md), with ``meta/limt.json`` of kind "online"
    .cache/000001/        the arrow cache HF ``datasets`` builds when a chunk is read (deleted with it)
    .tmp-000003-PID/      a chunk being written (removed once process PID is gone)
    buffer.json           a summary for people and tools (rewritten atomically; not authoritative)

**The cap, and why a kill cannot corrupt it.** The chunk directories are the only state. A chunk is
written completely in a hidden temporary directory by LeRobot's own writer, finalised, validated, and
then moved into ``chunks/`` with one atomic ``rename``. The live episodes are, by definition, the
newest ``n_max`` episodes over the chunks in sequence order, so no index can disagree with the data:
a kill before the rename loses only the chunk being written (the loop collects it again), a kill after
it loses nothing. Chunks that lie wholly outside the newest ``n_max`` are garbage and are deleted after
each append and on every open (a kill in the middle of a deletion leaves garbage that the next open
removes; a half-deleted chunk is never read because it is dead by the same rule). The oldest live chunk
may be partly dead: its first episodes are skipped. Disk use is therefore bounded by ``n_max`` plus one
chunk. One process writes a buffer at a time (the online loop); readers in other processes see whole
chunks only.

Chosen over one growing LeRobot dataset (``LeRobotDataset.resume``): v3 appends to open parquet files
and a kill before ``finalize`` leaves files without footers; deleting the oldest episodes would mean
rewriting the whole dataset. Each chunk is a plain LeRobot dataset (``LeRobotDataset(root=...)`` loads
it), and ``export()`` merges the live episodes into one with LeRobot's ``aggregate_datasets``.

Episodes follow the data contract: ``limt_lerobot.data.episode_frames`` computes ``next.reward`` with
``limt_lerobot.tasks.rewards`` (the paper's R_b / R_c of the episode's task), ``next.success`` with the task
registry's rule from the episode's first frame, ``observation.task_id`` and the instruction as LeRobot's
``task`` (the contract's only implementation, shared with ``dataset_tools``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

from limt_lerobot.data import pid_alive
from limt_lerobot.io import atomic_write_json
from limt_lerobot.online.buffer_chunk import (
    KIND,
    ChunkInfo,
    OnlineEpisode,
    check_episode,
    read_chunk_info,
    write_chunk_meta,
)

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
CHUNKS_DIR = "chunks"
CACHE_DIR = ".cache"
SUMMARY_FILE = "buffer.json"


@dataclass(frozen=True)
class EpisodeRef:
    """One live episode: its chunk, its index in the chunk, first frame index and length, task name."""

    chunk: int
    episode: int
    start: int
    length: int
    task: str


@contextlib.contextmanager
def hf_cache(path: Path) -> Iterator[None]:
    """Point HF ``datasets``' arrow cache at ``path`` while a chunk is opened (so it can be deleted with it)."""
    import datasets

    old = datasets.config.HF_DATASETS_CACHE
    datasets.config.HF_DATASETS_CACHE = Path(path)
    try:
        yield
    finally:
        datasets.config.HF_DATASETS_CACHE = old


class OnlineBuffer:
    """D_online at ``root`` (created if missing), keeping the newest ``n_max`` episodes; see the module doc.

    Args:
        root: the buffer's directory.
        n_max: the cap (the paper: 5000 episodes). Reopening with another value applies it at once.
        image_size: side of the stored square images (64, the paper's input).
        repo_id: LeRobot repo id prefix of the chunks (default ``local/<root name>``).
        video: store images as video (LeRobot ``video`` features) instead of PNG images.
        geometry: the env's geometry (``limt_lerobot.tasks.geometry``), whose positions the rewards use.
    """

    def __init__(
        self,
        root: str | Path,
        n_max: int,
        image_size: int = 64,
        repo_id: str | None = None,
        video: bool = False,
        geometry: str | None = None,
    ):
        if int(n_max) < 1:
            raise ValueError(f"n_max must be >= 1 (episodes), got {n_max!r}")
        self.root = Path(root).absolute()
        self.n_max = int(n_max)
        self.image_size = int(image_size)
        self.repo_id = repo_id or f"local/{self.root.name}"
        self.video = bool(video)
        from limt_lerobot.tasks.geometry import get_geometry

        self.geometry = get_geometry(geometry).name
        (self.root / CHUNKS_DIR).mkdir(parents=True, exist_ok=True)
        self._infos: dict[int, ChunkInfo] = {}
        self._clean_stale_temps()
        self._scan()
        self.collect_garbage()

    # ------------------------------------------------------------------ state
    def _clean_stale_temps(self) -> None:
        for tmp in self.root.glob(".tmp-*"):
            with contextlib.suppress(ValueError, IndexError):
                if not pid_alive(int(tmp.name.rsplit("-", 1)[1])):
                    shutil.rmtree(tmp, ignore_errors=True)

    def _scan(self) -> None:
        seen = {}
        for d in sorted((self.root / CHUNKS_DIR).iterdir()):
            if not d.is_dir() or not d.name.isdigit():
                continue
            seq = int(d.name)
            if seq in self._infos:
                seen[seq] = self._infos[seq]
                continue
            try:
                seen[seq] = read_chunk_info(seq, d)
            except Exception as exc:  # noqa: BLE001 - a chunk that does not read is reported, never used
                raise RuntimeError(
                    f"online buffer {self.root}: chunk {d.name} does not read ({type(exc).__name__}: {exc}). "
                    "Chunks only appear by an atomic rename of a complete dataset, so this one was changed by "
                    f"something else; move it away (mv {d} {self.root}/broken-{d.name}) and rerun."
                ) from exc
        self._infos = seen

    def chunks(self) -> list[ChunkInfo]:
        """All chunks on disk (live or not yet collected), oldest first."""
        return [self._infos[s] for s in sorted(self._infos)]

    def _live_offsets(self) -> dict[int, int]:
        """{chunk seq: index of its first live episode} for the chunks holding live episodes."""
        out: dict[int, int] = {}
        left = self.n_max
        for info in reversed(self.chunks()):
            if left <= 0:
                break
            n = info.num_episodes
            out[info.seq] = max(0, n - left)
            left -= n
        return out

    def live_chunks(self) -> list[tuple[ChunkInfo, int]]:
        """(chunk, first live episode) of the chunks holding live episodes, oldest first."""
        off = self._live_offsets()
        return [(self._infos[s], off[s]) for s in sorted(off)]

    def live_episodes(self) -> list[EpisodeRef]:
        """The live episodes, oldest first (the order the quarter priorities of the sampler use)."""
        out = []
        for info, first in self.live_chunks():
            for e in range(first, info.num_episodes):
                out.append(EpisodeRef(info.seq, e, info.starts[e], info.lengths[e], info.tasks[e]))
        return out

    @property
    def num_episodes(self) -> int:
        """|D_online|: live episodes (at most n_max)."""
        return min(self.n_max, sum(i.num_episodes for i in self._infos.values()))

    @property
    def num_frames(self) -> int:
        return sum(sum(i.lengths[first:]) for i, first in self.live_chunks())

    def latest_tag(self) -> dict | None:
        """The tag of the newest chunk (the loop's ``{"epoch": e}``), None when the buffer is empty."""
        chunks = self.chunks()
        return dict(chunks[-1].tag) if chunks else None

    def chunk_root(self, seq: int) -> Path:
        return self.root / CHUNKS_DIR / f"{seq:06d}"

    # ------------------------------------------------------------------ writing
    def append(
        self, episodes: list[OnlineEpisode], tag: dict | None = None, progress: bool = False
    ) -> ChunkInfo:
        """Write ``episodes`` as one new chunk (atomic), then drop what falls outside the newest ``n_max``."""
        from limt_lerobot.data import EpisodeData, EpisodeWriter, validate_dataset

        if not episodes:
            raise ValueError("append() needs at least one episode")
        for i, ep in enumerate(episodes):
            check_episode(ep, i, self.image_size)
        seq = max(self._infos, default=0) + 1
        tmp = self.root / f".tmp-{seq:06d}-{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        t0 = time.perf_counter()
        writer = None
        try:
            writer = EpisodeWriter(
                tmp,
                f"{self.repo_id}_{seq:06d}",
                (self.image_size, self.image_size),
                video=self.video,
                geometry=self.geometry,
            )
            it = episodes
            if progress:
                from tqdm.auto import tqdm

                it = tqdm(episodes, desc="write online episodes", unit="ep", leave=False)
            for ep in it:
                T = len(ep)
                writer.add_episode(
                    EpisodeData(
                        ep.images,
                        ep.robot_obs,
                        ep.scene_obs,
                        ep.actions,
                        [ep.task] * T,
                        [ep.instruction] * T,
                        segment_start=None,
                        annotated=False,
                    )
                )
            writer.finalize()
            writer = None
            write_chunk_meta(tmp, seq, episodes, tag or {}, self.repo_id, self.image_size, self.geometry)
            validate_dataset(tmp, expect_episodes=len(episodes), expect_frames=sum(len(e) for e in episodes))
            os.rename(tmp, self.chunk_root(seq))  # the commit point
        except BaseException:
            if writer is not None:
                writer.abort()
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        info = read_chunk_info(seq, self.chunk_root(seq))
        self._infos[seq] = info
        self.collect_garbage()
        log.debug(
            "online buffer: chunk %06d, %d episodes in %.1fs", seq, len(episodes), time.perf_counter() - t0
        )
        return info

    def collect_garbage(self) -> list[int]:
        """Delete the chunks (and their caches) that hold no live episode; returns their sequence numbers."""
        live = self._live_offsets()
        dead = [s for s in sorted(self._infos) if s not in live]
        for s in dead:
            # rename first, so a half-deleted chunk never sits under chunks/ with a valid-looking name
            trash = self.root / f".tmp-dead{s:06d}-{os.getpid()}"
            with contextlib.suppress(FileNotFoundError):
                os.rename(self.chunk_root(s), trash)
            shutil.rmtree(trash, ignore_errors=True)
            del self._infos[s]
        live_names = {f"{s:06d}" for s in self._infos}
        cache = self.root / CACHE_DIR
        if cache.is_dir():
            for d in cache.iterdir():
                if d.name not in live_names:
                    shutil.rmtree(d, ignore_errors=True)
        self._write_summary()
        return dead

    def _write_summary(self) -> None:
        chunks = self.live_chunks()
        atomic_write_json(
            self.root / SUMMARY_FILE,
            {
                "format_version": FORMAT_VERSION,
                "kind": KIND,
                "n_max": self.n_max,
                "episodes": self.num_episodes,
                "frames": self.num_frames,
                "image_size": self.image_size,
                "chunks": [
                    {
                        "seq": i.seq,
                        "dir": f"{CHUNKS_DIR}/{i.seq:06d}",
                        "episodes": i.num_episodes,
                        "first_live_episode": first,
                        "tag": i.tag,
                    }
                    for i, first in chunks
                ],
                "note": "the chunk directories are authoritative: the live episodes are the newest n_max of them",
            },
        )

    # ------------------------------------------------------------------ reading
    def open_chunk(
        self, seq: int, delta_timestamps: dict | None = None, policy_config=None, video_backend: str = "pyav"
    ):
        """A ``LeRobotDataset`` of chunk ``seq`` (its arrow cache under ``.cache/``), with ``delta_timestamps``
        or those of ``policy_config`` (LeRobot's ``resolve_delta_timestamps``)."""
        from lerobot.datasets.factory import resolve_delta_timestamps
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from limt_lerobot.data import quiet_libraries, read_light_meta

        quiet_libraries()
        root = self.chunk_root(seq)
        if policy_config is not None and delta_timestamps is None:
            info = read_light_meta(root).info

            class _Meta:  # the two attributes resolve_delta_timestamps reads
                features, fps = info["features"], info["fps"]

            delta_timestamps = resolve_delta_timestamps(policy_config, _Meta)
        with hf_cache(self.root / CACHE_DIR / f"{seq:06d}"):
            return LeRobotDataset(
                f"{self.repo_id}_{seq:06d}",
                root=root,
                delta_timestamps=delta_timestamps,
                video_backend=video_backend,
            )

    def export(self, out: str | Path, repo_id: str | None = None) -> Path:
        """Merge the live episodes into one LeRobot dataset at ``out`` (which must not exist)."""
        from lerobot.datasets.aggregate import aggregate_datasets

        from limt_lerobot.data import (
            LIMT_META,
            atomic_dataset,
            quiet_libraries,
            read_limt_meta,
            scratch_hf_cache,
        )

        quiet_libraries()
        out = Path(out).absolute()
        repo_id = repo_id or f"local/{out.name}"
        chunks = self.live_chunks()
        if not chunks:
            raise ValueError(f"online buffer {self.root} is empty; nothing to export")
        with atomic_dataset(out, overwrite=False) as tmp:
            work = tmp.parent / f".{tmp.name}.parts"
            try:
                with scratch_hf_cache(tmp.parent / f".{tmp.name}.hf_cache"):
                    roots, ids = [], []
                    for info, first in chunks:
                        root = info.root
                        if first > 0:  # the oldest live chunk may be partly dead: copy its live episodes
                            from lerobot.datasets.dataset_tools import delete_episodes
                            from lerobot.datasets.lerobot_dataset import LeRobotDataset

                            ds = LeRobotDataset(
                                f"{self.repo_id}_{info.seq:06d}", root=root, video_backend="pyav"
                            )
                            root = work / f"{info.seq:06d}"
                            delete_episodes(
                                ds, list(range(first)), output_dir=root, repo_id=f"local/part{info.seq}"
                            )
                        roots.append(root)
                        ids.append(f"{self.repo_id}_{info.seq:06d}")
                    aggregate_datasets(ids, repo_id, roots=roots, aggr_root=tmp)
            finally:
                shutil.rmtree(work, ignore_errors=True)
            first_meta = read_limt_meta(chunks[0][0].root) or {}
            episodes = [
                e
                for info, first in chunks
                for e in (read_limt_meta(info.root) or {}).get("episodes", [])[first:]
            ]
            per_task: dict[str, int] = {}
            for e in episodes:
                per_task[e["task"]] = per_task.get(e["task"], 0) + 1
            meta = {
                k: v
                for k, v in first_meta.items()
                if k not in ("source", "tag", "repo_id", "episodes", "episodes_per_task", "created_by")
            }
            meta.update(
                {
                    "source": {
                        "type": "online_buffer",
                        "path": str(self.root),
                        "chunks": [{"seq": i.seq, "first_live_episode": f, "tag": i.tag} for i, f in chunks],
                    },
                    "repo_id": repo_id,
                    "episodes_per_task": dict(sorted(per_task.items())),
                    "episodes": episodes,
                    "created_by": "limt_lerobot.online.buffer.OnlineBuffer.export",
                }
            )
            (tmp / LIMT_META).write_text(json.dumps(meta, indent=2) + "\n")
        return out
