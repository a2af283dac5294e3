"""The first step of the policies' preprocessor: lerobot-train's batches completed from the training dataset.

LeRobot's ``batch_to_transition`` keeps only the keys it knows, so the dataset's per-frame ``limt.imitate``
flags (``record-play --random_segments``) never reach a policy; this step looks them up by each sample's
``index`` and passes them on. With ``cache_dataset`` it also builds the windows: the policy's delta indices are
then None, so LeRobot's loader decodes one frame per sample, and the step replaces that frame by its window of
frames read from the dataset held in memory (``limt_lerobot.data.frame_memory``: decoded once, padded at
episode ends as LeRobot pads, each window frame named in ``FRAME_ID_KEY`` so LIMT can reuse its tokens). The
steps after it (rename, device, resize, normalisation) see the windows as they would see LeRobot's.

The dataset is the one the policy was built on: LeRobot's ``make_policy`` leaves it on the config as
``_runtime_dataset_meta`` (LeRobot's own processors read it there too), or a caller passes ``dataset_meta``.
The saved step keeps its location, so a resumed lerobot-train finds it; a batch whose frames are not that
dataset's is refused. Batches without ``index`` (an env's observations, the online sampler's, which carries
its own flags) pass unchanged, and ``limt_lerobot.factory.make_policy_processors`` leaves the step out.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import EnvTransition, ProcessorStep, ProcessorStepRegistry, TransitionKey

from limt_lerobot.data.keys import (
    ACTION_KEY,
    DATASET_WINDOWS_STEP,
    FRAME_ID_KEY,
    IMITATE_KEY,
    REWARD_KEY,
    STATE_KEY,
    TASK_ID_KEY,
)
from limt_lerobot.data.readers import ImitateFlags

_TRANSITION_KEYS = {ACTION_KEY: TransitionKey.ACTION, REWARD_KEY: TransitionKey.REWARD}


@ProcessorStepRegistry.register(DATASET_WINDOWS_STEP)
@dataclass
class DatasetWindowsStep(ProcessorStep):
    """Imitate flags (always) and, with ``from_memory``, windows of the training dataset, by the batch's ``index``.

    Args:
        repo_id, root: the training dataset (None: the step passes every batch unchanged).
        deltas: the frame offsets of each key LeRobot's loader would window (``{key: [0, 1, ...]}``); ``IMITATE_KEY``
            follows the state's.
        image_size: the square size the camera is kept at in memory (the policy's input resolution).
        from_memory: build the windows (``cache_dataset``); False: the loader gives them, the step adds flags.
    """

    repo_id: str | None = None
    root: str | None = None
    deltas: dict[str, list[int]] = field(default_factory=dict)
    image_size: int | None = None
    from_memory: bool = False

    # a step that reads lerobot-train's training dataset: pipelines fed by other sources drop it
    reads_training_dataset: ClassVar[bool] = True

    def __post_init__(self):
        self._memory = None
        self._flags: ImitateFlags | None | bool = False  # False: not looked up yet

    # ------------------------------------------------------------------ LeRobot's step API
    def __call__(self, transition: EnvTransition) -> EnvTransition:
        comp = transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
        if self.root is None or "index" not in comp:
            return transition
        index = torch.as_tensor(comp["index"]).reshape(-1)
        windowed = any(k.endswith("_is_pad") for k in comp)
        if self.from_memory and not windowed:
            return self._windows(transition, index)
        flags = self.flags
        if flags is None:
            return transition
        pad = comp.get(f"{STATE_KEY}_is_pad")
        frames = index[:, None] + torch.arange(pad.shape[1] if pad is not None else 1)[None]
        out = dict(transition)
        out[TransitionKey.COMPLEMENTARY_DATA] = {
            **comp,
            IMITATE_KEY: torch.as_tensor(flags.frames(frames.numpy())).reshape(len(index), -1),
        }
        return out

    def get_config(self) -> dict[str, Any]:
        return {
            "repo_id": self.repo_id,
            "root": self.root,
            "deltas": {k: list(v) for k, v in self.deltas.items()},
            "image_size": self.image_size,
            "from_memory": self.from_memory,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features  # the keys keep their per-frame shapes; windows add the time axis, as LeRobot's do

    # ------------------------------------------------------------------ the dataset
    @property
    def flags(self) -> ImitateFlags | None:
        """The dataset's stored imitate flags (None when it stores none)."""
        if self._flags is False:
            from limt_lerobot.data.readers import load_meta

            self._flags = ImitateFlags.of(load_meta(self.root, self.repo_id))
        return self._flags

    @property
    def memory(self):
        """The ``FrameMemory`` of the windowed keys (None until the first windowed batch)."""
        return self._memory

    def _open(self):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        from limt_lerobot.data.frame_memory import FrameMemory

        ds = LeRobotDataset(self.repo_id, root=self.root, video_backend="pyav")
        if ds.meta.video_keys:
            raise ValueError(
                f"cache_dataset reads image frames stored in the dataset; {ds.meta.video_keys} of {self.root} "
                "are videos (train without --policy.cache_dataset)"
            )
        keys = [k for k in self.deltas if k != IMITATE_KEY]
        missing = [k for k in keys if k not in ds.meta.features and k not in (REWARD_KEY, TASK_ID_KEY)]
        if missing:
            raise ValueError(
                f"cache_dataset reads the dataset's own feature names, and {self.root} has no {missing} "
                f"(its features: {sorted(ds.meta.features)}). A --rename_map renames the loader's batches, not "
                "the stored columns: name the dataset's own keys in the policy, or train without "
                "--policy.cache_dataset"
            )
        return FrameMemory(ds, [*keys, IMITATE_KEY], image_size=self.image_size)

    def _windows(self, transition: EnvTransition, index: torch.Tensor) -> EnvTransition:
        if self._memory is None:
            self._memory = self._open()
        memory = self._memory
        rows = memory.rows_of(index)
        deltas = {k: v for k, v in self.deltas.items() if k in memory.keys}
        if IMITATE_KEY in memory.keys and STATE_KEY in self.deltas:
            deltas[IMITATE_KEY] = self.deltas[STATE_KEY]
        win = memory.batch(rows, deltas)
        obs = dict(transition.get(TransitionKey.OBSERVATION) or {})
        given = obs.get(STATE_KEY)
        if given is not None and STATE_KEY in memory.keys:
            held = memory.data[STATE_KEY][torch.as_tensor(rows)]
            if not torch.allclose(given.reshape(held.shape).float(), held.float(), atol=1e-5):
                raise ValueError(
                    f"cache_dataset: the batch's frames are not those of {self.root}, which the preprocessor's "
                    f"{DATASET_WINDOWS_STEP} step holds (the state of frame {int(index[0])} differs). A "
                    "preprocessor saved by a run on another dataset reads that one: train without "
                    "--policy.cache_dataset, or let lerobot-train build a fresh preprocessor"
                )
        comp = dict(transition.get(TransitionKey.COMPLEMENTARY_DATA) or {})
        out = dict(transition)
        for key in deltas:
            value, pad = win[key], win[f"{key}_is_pad"]
            if key == IMITATE_KEY:
                comp[key] = value.reshape(len(rows), -1).bool()
                continue
            if key in _TRANSITION_KEYS:
                out[_TRANSITION_KEYS[key]] = value
            else:
                obs[key] = value
            comp[f"{key}_is_pad"] = pad
        if FRAME_ID_KEY in win:
            comp[FRAME_ID_KEY] = win[FRAME_ID_KEY]
        for key in ("task", "task_index", "episode_index"):  # a batch of bare indices gets them too
            comp.setdefault(key, win[key])
        out[TransitionKey.OBSERVATION] = obs
        out[TransitionKey.COMPLEMENTARY_DATA] = comp
        return out


def dataset_windows_step(config, dataset_meta=None) -> DatasetWindowsStep:
    """The step for a policy ``config`` (its ``inputs`` name the camera and scene key) trained on ``dataset_meta``
    (None: LeRobot's ``_runtime_dataset_meta`` on the config, else a step that passes batches unchanged). Its
    windows are the ones LeRobot's loader would give the config without ``cache_dataset`` (its own delta indices;
    single frames for a policy that asks for none), built from memory when the config asks for the cache."""
    meta = dataset_meta if dataset_meta is not None else getattr(config, "_runtime_dataset_meta", None)
    uncached = copy.copy(config)  # the delta indices without the cache (no __post_init__ on a shallow copy)
    uncached.cache_dataset = False
    observation = uncached.observation_delta_indices or [0]
    spec = config.inputs
    obs_keys = [spec.image_key, STATE_KEY, TASK_ID_KEY] + ([spec.scene_key] if spec.scene_key else [])
    deltas = {k: list(observation) for k in obs_keys}
    deltas[ACTION_KEY] = list(uncached.action_delta_indices or [0])
    deltas[REWARD_KEY] = list(uncached.reward_delta_indices or [0])
    root = getattr(meta, "root", None)
    return DatasetWindowsStep(
        repo_id=getattr(meta, "repo_id", None),
        root=None if root is None else str(root),
        deltas=deltas,
        image_size=int(config.image_size),
        from_memory=bool(getattr(config, "cache_dataset", False)),
    )


def check_windowed(batch: dict, who: str) -> None:
    """With ``cache_dataset`` the loader gives single frames and the preprocessor builds their windows: a batch
    that is still single frames did not pass that preprocessor (a ValueError says so)."""
    state = batch.get(STATE_KEY)
    if torch.is_tensor(state) and state.dim() == 2:
        raise ValueError(
            f"{who}: cache_dataset gives the policy single frames that the preprocessor's {DATASET_WINDOWS_STEP} "
            "step turns into windows, and this batch is still single frames: pass lerobot-train's batches "
            "through the policy's preprocessor (make_pre_post_processors(config, dataset_meta=...))"
        )


__all__ = ["DatasetWindowsStep", "check_windowed", "dataset_windows_step"]
