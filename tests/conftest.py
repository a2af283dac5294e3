"""Shared fixtures: one small play-table dataset recorded per test session (real PyBullet, scripted expert)."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op thread (TrainOnlineConfig.torch_threads) for a module: on a shared 2-core machine the tiny
    updates run far faster than with two threads fighting the other processes."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def play_dataset(tmp_path_factory):
    """Annotated play windows (LeRobot v3 dataset root) of 16 episodes; its unsegmented play sits beside it."""
    from dataset_tools.record_play import record_play

    root = tmp_path_factory.mktemp("data") / "play"
    record_play(root, episodes=16, workers=1, seed=3, sequence_length=150, progress=False)
    return root


@pytest.fixture(scope="session")
def tiny_ckpt(tmp_path_factory):
    """A saved tiny LIMT checkpoint (weights, config, processors) for the online and evaluation tests."""
    from factories import make_tiny_policy

    from limt_lerobot.factory import make_policy_processors

    policy = make_tiny_policy()
    path = tmp_path_factory.mktemp("ckpt") / "pretrained_model"
    policy.save_pretrained(path)
    for proc in make_policy_processors(policy):
        proc.save_pretrained(path)
    return path
