"""Sampling for the online phase: the mixture of D_filtered and D_online, and windows of H + 1 frames.

* ``p_online(n, n_max, p_max) = p_max * min(n, n_max) / n_max``: the share of a batch drawn from D_online
  (the paper's appendix, "Online training"); it starts at 0 and reaches ``p_max`` when the buffer is full.
  A batch of B takes ``B * p_online`` online samples with stochastic rounding (unbiased; Algorithm 1 splits
  B(1 - p) / Bp).
* Online episodes are drawn with the paper's (and IRIS') priorities on recency: the live episodes, oldest
  first, are cut into quarters; 50 % of the draws come from the last quarter, 25 % from the third and the
  remaining 25 % uniformly from the first half (``quarter_probabilities``). With fewer than four episodes a
  group may be empty; its share then goes to the others in proportion.
* Offline episodes are drawn uniformly.
* Within an episode the start frame is uniform over its frames; the window is the start and the next H
  frames, H + 1 actions and rewards, read through ``LeRobotDataset`` with the policy's delta timestamps
  (``lerobot.datasets.factory.resolve_delta_timestamps``), so frames past the episode's end are padded
  and flagged in ``*_is_pad`` exactly as lerobot-train does (padding only at the end, since the start is
  inside the episode).

The batch is what lerobot-train gives a policy: ``observation.images.static`` (B, H+1, 3, S, S) float in
[0, 1], ``observation.state`` (B, H+1, 7), ``observation.scene_state`` (B, H+1, 24),
``observation.task_id`` (B, H+1) int64, ``action`` (B, H+1, 7), ``next.reward`` (B, H+1), the ``*_is_pad``
masks (B, H+1) and ``task`` (list of B instructions), plus LeRobot's index columns, and one key of the sampler's
own: ``limt.imitate`` (B, H+1) bool, whether a frame's recorded action is worth imitating (offline play: every
frame but those its dataset flags in its own ``limt.imitate``; an online rollout: only a successful one, before
its ``success_step``). LeRobot's preprocessor drops keys
it does not know, so the loop puts it back with ``with_sampler_keys``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from limt_lerobot.data.frame_memory import FRAME_ID_KEY, FrameMemory, concat_batches
from limt_lerobot.data.keys import IMITATE_KEY
from limt_lerobot.data.readers import ImitateFlags
from limt_lerobot.online.buffer import OnlineBuffer

log = logging.getLogger(__name__)

# shares of (first half, third quarter, last quarter)
QUARTER_SHARES = (0.25, 0.25, 0.5)


def p_online(n_online: int, n_max: int, p_max: float) -> float:
    """p_max * |D_online| / n_max, with |D_online| capped at n_max."""
    if n_max < 1:
        raise ValueError(f"n_max must be >= 1, got {n_max!r}")
    if not 0.0 <= p_max <= 1.0:
        raise ValueError(f"p_max must lie in [0, 1], got {p_max!r}")
    return float(p_max) * min(max(int(n_online), 0), int(n_max)) / float(n_max)


def quarter_groups(n: int) -> tuple[range, range, range]:
    """Index ranges (first half, third quarter, last quarter) of ``n`` episodes ordered oldest first."""
    half, three_q = n // 2, (3 * n) // 4
    return range(0, half), range(half, three_q), range(three_q, n)


def quarter_probabilities(n: int, shares=QUARTER_SHARES) -> np.ndarray:
    """Per-episode sampling probabilities (n,) of the quarter priorities (oldest first); sums to 1."""
    if n <= 0:
        return np.zeros(0)
    p = np.zeros(n)
    groups = quarter_groups(n)
    total = sum(s for s, g in zip(shares, groups) if len(g))
    for s, g in zip(shares, groups):
        if len(g):
            p[g.start : g.stop] = s / total / len(g)
    return p


def stochastic_round(x: float, rng: np.random.Generator) -> int:
    lo = int(np.floor(x))
    return lo + int(rng.random() < x - lo)


@dataclass
class _Source:
    """Episodes of one LeRobotDataset: (dataset, first frame index (n,), lengths (n,))."""

    dataset: object
    starts: np.ndarray
    lengths: np.ndarray
    # per episode: frames before this index have actions worth imitating (None: every frame)
    imitate_until: np.ndarray | None = None
    memory: FrameMemory | None = None  # the dataset's frames in memory (``in_memory``)
    id_offset: int = 0  # added to its rows in FRAME_ID_KEY (unique over the sampler's sources)
    # where the dataset stores limt.imitate (record-play --random_segments): its flags by frame index
    stored_imitate: ImitateFlags | None = None


def _episode_table(dataset) -> tuple[np.ndarray, np.ndarray]:
    eps = dataset.meta.episodes
    starts = np.asarray(eps["dataset_from_index"], np.int64)
    ends = np.asarray(eps["dataset_to_index"], np.int64)
    if getattr(dataset, "episodes", None) is not None:
        raise ValueError(
            "MixtureSampler reads whole datasets; make an episode subset with `limt-dataset filter`"
        )
    return starts, ends - starts


def _imitate_until(info) -> np.ndarray:
    """Per episode of a chunk: its success step if it succeeded (no steps of a failed rollout are imitated)."""
    steps = info.success_steps or (None,) * info.num_episodes
    return np.asarray(
        [
            (s if s is not None else length) if ok else 0
            for ok, s, length in zip(info.successes, steps, info.lengths)
        ],
        np.int64,
    )


def open_offline_dataset(
    root: str | Path, policy_config, repo_id: str | None = None, video_backend: str = "pyav"
):
    """The offline (filtered) dataset with the policy's windows (LeRobot's ``resolve_delta_timestamps``)."""
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = Path(root).absolute()
    if not (root / "meta" / "info.json").is_file():
        raise FileNotFoundError(
            f"--dataset.root {root} is not a LeRobot dataset (no meta/info.json); "
            "make D_filtered with `limt-dataset filter --src ... --out ...`"
        )
    repo_id = repo_id or f"local/{root.name}"
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    delta = resolve_delta_timestamps(policy_config, meta)
    return LeRobotDataset(repo_id, root=root, delta_timestamps=delta, video_backend=video_backend)


def collate(items: list[dict]) -> dict:
    """Stack LeRobot items into a batch (tensors stacked, strings listed); uint8 images become [0, 1] floats."""
    batch: dict = {}
    keys = [k for k in items[0] if all(k in it for it in items[1:])]  # sources may differ in extra columns
    for k in keys:
        v = [it[k] for it in items]
        batch[k] = torch.stack(v) if isinstance(v[0], torch.Tensor) else v
    for k, v in batch.items():
        if k.startswith("observation.image") and isinstance(v, torch.Tensor) and v.dtype == torch.uint8:
            batch[k] = v.float() / 255.0
    return batch


def with_sampler_keys(processed: dict, raw: dict) -> dict:
    """``processed`` (a LeRobot preprocessor's output) with the keys the sampler adds (``IMITATE_KEY``) put back:
    LeRobot's pipeline keeps only the keys it knows (observations, action, reward, padding, task)."""
    dev = processed["action"].device if isinstance(processed.get("action"), torch.Tensor) else None
    for k in (IMITATE_KEY, FRAME_ID_KEY):
        if k in raw and k not in processed:
            processed[k] = raw[k].to(dev) if dev is not None else raw[k]
    return processed


class MixtureSampler:
    """Batches of windows from the offline dataset and the online buffer (see the module docstring).

    Args:
        offline: a ``LeRobotDataset`` with the policy's delta timestamps (``open_offline_dataset``).
        buffer: the ``OnlineBuffer`` (None: offline only).
        policy_config: the policy's ``PreTrainedConfig`` (its delta indices give the online windows).
        p_max: maximum online share; ``n_max`` comes from the buffer.
        seed: seed of the sampler's own generator (episode, start and mixture draws).
        in_memory: hold every source's frames in memory (decoded once; ``limt_lerobot.data.frame_memory``) and name each
            window frame in ``FRAME_ID_KEY``; the same batches as reading them from disk, for the same draws.
    """

    def __init__(
        self,
        offline,
        buffer: OnlineBuffer | None,
        policy_config,
        p_max: float,
        seed: int = 0,
        in_memory: bool = False,
    ):
        self.in_memory = bool(in_memory)
        if self.in_memory and offline.meta.video_keys:
            log.warning(
                "the offline dataset stores %s as videos: windows are read from disk, not from memory",
                offline.meta.video_keys,
            )
            self.in_memory = False
        self._memory: dict[
            object, tuple[FrameMemory, int]
        ] = {}  # "offline" / chunk seq -> (frames, id offset)
        self._next_id = 0
        self.offline = self._source("offline", offline, *_episode_table(offline))
        if len(self.offline.starts) == 0:
            raise ValueError("the offline dataset has no episodes")
        self.buffer = buffer
        self.p_max = float(p_max)
        self.rng = np.random.default_rng(seed)
        self.policy_config = policy_config
        self._online: list[_Source] = []
        self._online_index = np.zeros((0, 2), np.int64)  # (source, episode) per live episode, oldest first
        self._online_probs = np.zeros(0)
        self._opened: dict[int, object] = {}
        self.last_online = 0
        self.refresh()

    def _source(self, key, dataset, starts, lengths, imitate_until=None) -> _Source:
        """The source of ``dataset`` (``key``: "offline" or the chunk's seq); in memory, its frames are decoded on
        its first use only (a chunk's source is rebuilt on every refresh)."""
        stored = ImitateFlags.of(dataset.meta)
        if not self.in_memory:
            return _Source(dataset, starts, lengths, imitate_until, stored_imitate=stored)
        if key not in self._memory:
            memory = FrameMemory(dataset)
            self._memory[key] = (memory, self._next_id)
            self._next_id += len(memory)
        memory, offset = self._memory[key]
        return _Source(dataset, starts, lengths, imitate_until, memory, offset, stored)

    @property
    def n_online(self) -> int:
        return 0 if self.buffer is None else self.buffer.num_episodes

    @property
    def p_online(self) -> float:
        return (
            0.0 if self.buffer is None else p_online(self.buffer.num_episodes, self.buffer.n_max, self.p_max)
        )

    def refresh(self) -> None:
        """Re-read the buffer's live episodes (call after each ``append``)."""
        if self.buffer is None:
            return
        live = self.buffer.live_chunks()
        keep = {info.seq for info, _ in live}
        self._opened = {s: d for s, d in self._opened.items() if s in keep}
        self._memory = {k: m for k, m in self._memory.items() if k == "offline" or k in keep}
        sources, index = [], []
        for info, first in live:
            if info.seq not in self._opened:
                self._opened[info.seq] = self.buffer.open_chunk(info.seq, policy_config=self.policy_config)
            n = info.num_episodes - first
            sources.append(
                self._source(
                    info.seq,
                    self._opened[info.seq],
                    np.asarray(info.starts[first:], np.int64),
                    np.asarray(info.lengths[first:], np.int64),
                    _imitate_until(info)[first:],
                )
            )
            index.extend((len(sources) - 1, e) for e in range(n))
        self._online = sources
        self._online_index = np.asarray(index, np.int64).reshape(-1, 2)
        self._online_probs = quarter_probabilities(len(self._online_index))

    def sample_online_episodes(self, n: int) -> np.ndarray:
        """Indices (n,) into the live episodes (oldest first) drawn with the quarter priorities."""
        if n == 0:
            return np.zeros(0, np.int64)
        if len(self._online_index) == 0:
            raise ValueError("the online buffer is empty")
        return self.rng.choice(len(self._online_index), size=n, p=self._online_probs)

    @staticmethod
    def _imitate(source: _Source, episode: int, start: int, n: int) -> Tensor:
        steps = torch.arange(start, start + n)
        if source.imitate_until is None:  # offline play: every recorded action (padding is flagged apart)
            keep = torch.ones(n, dtype=torch.bool)
        else:
            keep = steps < int(source.imitate_until[episode])
        if source.stored_imitate is not None:  # and never a recorded random action
            rows = int(source.starts[episode]) + steps.clamp(max=int(source.lengths[episode]) - 1)
            keep = keep & torch.as_tensor(source.stored_imitate.frames(rows.numpy()))
        return keep

    def _window(self, source: _Source, episode: int) -> dict | tuple[_Source, int, int]:
        """A window starting at a uniform frame of the episode: read from disk, or (source, episode, start)."""
        start = int(self.rng.integers(int(source.lengths[episode])))
        if source.memory is not None:
            return source, episode, start
        item = source.dataset[int(source.starts[episode]) + start]
        n = item["action"].shape[0] if item["action"].dim() > 1 else 1
        item[IMITATE_KEY] = self._imitate(source, episode, start, n)
        return item

    def sample(self, batch_size: int) -> dict:
        """One batch of ``batch_size`` windows; ``self.last_online`` says how many came from D_online."""
        n_on = min(batch_size, stochastic_round(batch_size * self.p_online, self.rng)) if self._online else 0
        items = []
        for e in self.rng.integers(len(self.offline.starts), size=batch_size - n_on):
            items.append(self._window(self.offline, int(e)))
        for i in self.sample_online_episodes(n_on):
            s, e = self._online_index[i]
            items.append(self._window(self._online[s], int(e)))
        self.last_online = n_on
        return self._memory_batch(items) if self.in_memory else collate(items)

    def _memory_batch(self, draws: list[tuple[_Source, int, int]]) -> dict:
        groups: dict[int, list[int]] = {}
        for pos, (src, _, _) in enumerate(draws):
            groups.setdefault(id(src), []).append(pos)
        parts = []
        for positions in groups.values():
            src = draws[positions[0]][0]
            index = np.asarray([int(src.starts[draws[p][1]]) + draws[p][2] for p in positions], np.int64)
            b = src.memory.batch(src.memory.rows_of(index), id_offset=src.id_offset)
            n = b["action"].shape[1] if b["action"].dim() > 2 else 1
            b[IMITATE_KEY] = torch.stack([self._imitate(src, draws[p][1], draws[p][2], n) for p in positions])
            parts.append((b, positions))
        return concat_batches(parts, len(draws))
