"""Play with random-action segments (``record-play --random_segments``): the world model sees what random actions
really do, and behaviour cloning never copies them, whichever path the batch takes (lerobot-train with or
without ``cache_dataset``, the baselines, the online sampler)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from dataset_helpers import data_columns
from factories import lerobot_batch, tiny_config

from dataset_tools.record_play import record_play
from dataset_tools.scripted_play import play_backend, play_sequence
from limt_lerobot.data import IMITATE_KEY, ImitateFlags, read_columns, validate_dataset
from limt_lerobot.evaluation.diagnostics import collate, window_dataset

ROT = slice(3, 6)


@pytest.fixture(scope="module")
def flagged(tmp_path_factory):
    root = tmp_path_factory.mktemp("random_segments") / "play"
    record_play(
        root,
        episodes=6,
        seed=3,
        sequence_length=150,
        random_segments=0.5,
        random_segment_steps=12,
        progress=False,
    )
    return root


def test_random_frames_are_stored_flagged(flagged):
    for root in (flagged, flagged.parent / "play-play"):
        validate_dataset(root)
        cols = read_columns(root, ["index", IMITATE_KEY, "action"])
        flags, actions = cols[IMITATE_KEY].reshape(-1).astype(bool), cols["action"]
        assert 0 < (~flags).sum() < len(flags), root
        # the flagged frames are the uniform random actions, the others the expert's small noisy ones
        assert np.abs(actions[~flags, ROT]).mean() > 0.35 and np.abs(actions[flags, ROT]).mean() < 0.2, root
    play = data_columns(flagged.parent / "play-play", [IMITATE_KEY, "episode_index"])
    flags, episode = play[IMITATE_KEY].reshape(-1).astype(bool), play["episode_index"].reshape(-1)
    for e in np.unique(episode):
        f = flags[episode == e]
        runs, n = [], 0
        for ok in f:
            if not ok:
                n += 1
            elif n:
                runs, n = runs + [n], 0
        # every random segment is random_segment_steps long (one the sequence's end cuts short excepted)
        assert set(runs) <= {12} and n <= 12, (e, runs, n)


def test_without_random_segments_the_recording_is_unchanged():
    backend = play_backend("playtable")
    env = backend.make_env(32)
    try:
        runs = []
        for kw in ({}, {"random_segments": 0.0}):
            ctrl = backend.make_controller(0.1, 5)
            runs.append(play_sequence(env, ctrl, np.random.default_rng(7), 80, backend=backend, **kw))
    finally:
        env.close()
    assert runs[0].imitate is None and runs[1].imitate is None
    np.testing.assert_array_equal(runs[0].actions, runs[1].actions)
    np.testing.assert_array_equal(runs[0].scene_obs, runs[1].scene_obs)


def test_lerobot_preprocessing_keeps_the_index_and_drops_the_flags():
    """Why the preprocessor's first step reads the flags by frame index: LeRobot's converters drop keys they do not
    know."""
    from lerobot.processor.converters import batch_to_transition, transition_to_batch

    out = transition_to_batch(
        batch_to_transition({"index": torch.arange(3), IMITATE_KEY: torch.ones(3, dtype=torch.bool)})
    )
    assert "index" in out and IMITATE_KEY not in out


def _bc_frames_expected(batch, flags: np.ndarray, k: int) -> int:
    valid = ~batch["observation.state_is_pad"][:, :k] & ~batch["action_is_pad"][:, :k]
    idx = batch["index"].reshape(-1, 1).numpy() + np.arange(k)[None]
    return int((valid.numpy() & flags[np.clip(idx, 0, len(flags) - 1)]).sum())


@pytest.mark.parametrize("cached", [False, True])
def test_limt_behaviour_cloning_skips_the_random_frames(flagged, cached):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    import lerobot_policy_limt  # noqa: F401
    from lerobot_policy_limt import LIMTPolicy

    meta = LeRobotDatasetMetadata("local/flagged", root=flagged)
    torch.manual_seed(0)
    cfg = tiny_config(tokenizer_steps=0, world_model_steps=0, filtered_steps=0, cache_dataset=cached)
    policy = LIMTPolicy(cfg, dataset_stats=meta.stats, dataset_meta=meta)
    flags = ImitateFlags(flagged).frames(np.arange(meta.total_frames))
    ds = window_dataset(flagged, cfg.horizon)
    # windows that start just before a random segment, plus the first ones
    starts = np.flatnonzero(np.diff(flags.astype(int)) == -1)[:6].tolist() + [0, 1]
    batch = lerobot_batch(
        policy, meta, starts
    )  # the flags (and with the cache the windows) from its preprocessor
    mb = policy.model_batch(batch)
    k = mb.valid.shape[1]
    assert mb.imitate is not None and not bool(mb.imitate.all())
    metrics = {}
    with torch.no_grad():
        tokens = policy.model.tokenize(mb.images, policy.model.normalize_proprio(mb.state))
        policy.model._bc_batch(mb, tokens, policy.model.normalize_proprio(mb.state), metrics)
    assert metrics["bc_frames"] == _bc_frames_expected(collate(ds, starts), flags, k)


def test_the_baselines_and_the_sampler_read_the_same_flags(flagged):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_policy_limt.dataset_windows import DatasetWindowsStep
    from limt_lerobot.online.sampling import MixtureSampler, open_offline_dataset

    meta = LeRobotDatasetMetadata("local/flagged", root=flagged)
    flags = ImitateFlags.of(meta)
    want = flags.frames(np.arange(meta.total_frames))
    index = torch.arange(meta.total_frames)
    pre, _ = make_pre_post_processors(tiny_config(), dataset_stats=meta.stats, dataset_meta=meta)
    assert isinstance(pre.steps[0], DatasetWindowsStep)
    state = torch.zeros(len(index), meta.features["observation.state"]["shape"][0])
    frames = {"index": index, "observation.state": state, "task": ["open the drawer"] * len(index)}
    got = pre(frames)[IMITATE_KEY]
    assert torch.equal(got.reshape(-1), torch.as_tensor(want))  # single frames: each frame's own flag
    # a preprocessor that knows no training dataset (an env's, the online sampler's) adds none
    bare, _ = make_pre_post_processors(tiny_config(), dataset_stats=meta.stats)
    assert IMITATE_KEY not in bare(frames)

    cfg = tiny_config()
    for in_memory in (False, True):
        sampler = MixtureSampler(
            open_offline_dataset(flagged, cfg), None, cfg, p_max=0.5, seed=1, in_memory=in_memory
        )
        b = sampler.sample(64)
        idx = b["index"].reshape(-1, 1).numpy() + np.arange(b[IMITATE_KEY].shape[1])[None]
        pad = b["observation.state_is_pad"].numpy()
        got, expect = b[IMITATE_KEY].numpy(), want[np.clip(idx, 0, len(want) - 1)]
        assert (got[~pad] == expect[~pad]).all() and not got[~pad].all(), in_memory


@pytest.mark.parametrize("policy_type", ["lcbc", "mtsac"])
def test_the_baselines_clone_no_random_frame_under_lerobot_train(flagged, policy_type):
    """A lerobot-train batch (single frames for LC-BC, pairs for MT-SAC) through the policy's preprocessor:
    behaviour cloning reads the frames' stored flags, which its first step looked up by index."""
    from factories import make_config
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    from limt_lerobot.factory import ensure_plugins
    from limt_lerobot.tasks.registry import PLAY_TASKS

    ensure_plugins()
    feats = {
        "observation.images.static": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
    }
    kw = dict(conv_channels=(4, 4, 4, 8), hidden_layers=1, hidden_dim=16, instruction_encoder="task_id")
    if (
        policy_type == "mtsac"
    ):  # every play task a target: no relabeled sample, so BC sees each sample's own frame
        kw.update(bc_weight=1.0, target_tasks=PLAY_TASKS, task_weights=(1.0,) * len(PLAY_TASKS))
    cfg = make_config(
        policy_type,
        input_features=feats,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
        device="cpu",
        push_to_hub=False,
        **kw,
    )
    delta = (
        {k: [i / 30 for i in cfg.observation_delta_indices] for k in feats}
        if policy_type == "mtsac"
        else None
    )
    ds = LeRobotDataset("local/flagged", root=flagged, delta_timestamps=delta)
    policy = get_policy_class(policy_type)(cfg, dataset_stats=ds.meta.stats, dataset_meta=ds.meta)
    flags = ImitateFlags(flagged).frames(np.arange(ds.meta.total_frames))
    index = np.r_[np.flatnonzero(~flags)[:8], np.flatnonzero(flags)[:8]]
    pre, _ = make_pre_post_processors(cfg, dataset_stats=ds.meta.stats, dataset_meta=ds.meta)
    batch = pre(
        collate(ds, index.tolist())
    )  # LeRobot's converters drop the stored flags; the first step adds them
    _, metrics = policy.forward(batch)
    if policy_type == "lcbc":
        assert metrics["bc_frames"] == 8
    else:
        valid = ~batch["observation.state_is_pad"][:, 1]
        assert metrics["bc_frac"] == pytest.approx(
            float((valid & torch.as_tensor(flags[index])).float().mean())
        )
