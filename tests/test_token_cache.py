"""Cached offline training (token_cache.py): the tokenizer on decoded frames, then the world model and the
actor-critic on the frozen tokenizer's tokens, each with the policy's own loss, each shown to learn."""

from __future__ import annotations

import numpy as np
import torch

from lerobot_policy_limt import LIMTPolicy
from lerobot_policy_limt.diagnostics import action_by_instruction, collate, tokenizer_report, window_dataset
from lerobot_policy_limt.token_cache import FrameCache, TokenCache, train_actor_critic, train_tokenizer, train_world_model
from test_policy import tiny_config


def test_cached_stages_learn(play_dataset):
    torch.manual_seed(0)
    cfg = tiny_config(tokenizer_lr=2e-3, perceptual_weight=0.0, foreground_weight=3.0, tokenizer_channels=16,
                      tokenizer_ch_mult=(1, 1, 2, 2, 4), ac_lr=1e-3, ac_standardize_instructions=True)
    policy = LIMTPolicy(cfg)
    frames = FrameCache.build(play_dataset.with_name(play_dataset.name + "-play"))
    assert frames.images.dtype == torch.uint8 and frames.images.shape[1:] == (3, 64, 64)
    assert frames.state.shape == (frames.images.shape[0], 7)

    ds = window_dataset(play_dataset, cfg.horizon)
    held = collate(ds, np.random.default_rng(0).choice(len(ds), 12, replace=False))
    policy.tokenizer.set_background(frames.images[::7].float() / 255)
    before = tokenizer_report(policy.eval(), held)
    train_tokenizer(policy, frames, 120, batch_size=16, log_every=40)
    after = tokenizer_report(policy, held)
    assert after["image_l1"] < 0.5 * before["image_l1"], (before, after)

    cache = TokenCache.build(policy, play_dataset)
    assert cache.texts is not None and len(cache.texts) == cache.tokens.shape[0]
    assert cache.task_ids is not None
    wm_log = train_world_model(policy, cache, 60, batch_size=16, lr=1e-3, log_every=10)
    assert wm_log[-1]["loss"] < 0.8 * wm_log[0]["loss"], wm_log

    state = collate(ds, [0])
    before = action_by_instruction(policy, state)["mean_pairwise_max_abs_diff"]
    ac_log = train_actor_critic(policy, cache, 60, batch_size=16, log_every=10)
    assert all(np.isfinite(r["ac_loss"]) for r in ac_log if "ac_loss" in r)
    assert ac_log[-1]["ac_bc_nll"] < ac_log[0]["ac_bc_nll"], ac_log
    after = action_by_instruction(policy, state)["mean_pairwise_max_abs_diff"]
    assert after > max(10 * before, 3e-3), (before, after)


def test_train_from_caches_writes_a_checkpoint_and_resumes_by_stage(play_dataset, tmp_path, capsys):
    """limt-cached-train: stages in order, each saved; a rerun with a new stage skips the finished ones."""
    import json

    from limt_lerobot.evaluation import make_policy_processors
    from lerobot_policy_limt.token_cache import main

    policy = LIMTPolicy(tiny_config(perceptual_weight=0.0))
    src = tmp_path / "src"
    policy.save_pretrained(src)
    for proc in make_policy_processors(policy):
        proc.save_pretrained(src)
    out = tmp_path / "cached"
    base = ["--policy-path", str(src), "--dataset", str(play_dataset), "--out", str(out),
            "--tokenizer-steps", "3", "--world-model-steps", "3", "--world-model-batch-size", "4"]
    assert main(base) == 0
    rec = json.loads((out / "cached_train.json").read_text())
    assert list(rec["stages"]) == ["tokenizer", "world_model"]
    wm_mtime = (out / "stages" / "world_model" / "model.safetensors").stat().st_mtime
    capsys.readouterr()
    assert main(base + ["--actor-critic-steps", "2", "--actor-critic-batch-size", "4"]) == 0
    said = capsys.readouterr().out
    assert "tokenizer: done earlier, skipped" in said and "world_model: done earlier, skipped" in said
    assert (out / "stages" / "world_model" / "model.safetensors").stat().st_mtime == wm_mtime
    assert list(json.loads((out / "cached_train.json").read_text())["stages"]) == ["tokenizer", "world_model", "actor_critic"]
    final = LIMTPolicy.from_pretrained(out / "pretrained_model")  # a complete LeRobot checkpoint, processors kept
    assert (out / "pretrained_model" / "policy_preprocessor.json").is_file()
    trained = LIMTPolicy.from_pretrained(out / "stages" / "actor_critic")
    for a, b in zip(final.state_dict().values(), trained.state_dict().values()):
        assert torch.equal(a, b)
    assert not list(out.glob(".*.tmp"))  # no half-written checkpoint left behind
