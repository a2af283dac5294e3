"""LIMTModel under the policy: one loss path, the in-memory dataset path, the paper's defaults, old checkpoints.

* ``cache_dataset`` (windows rebuilt from memory by frame index, tokens cached) gives the loss LeRobot's own
  windowed batches give, in every stage (the four offline ones and the online one), on the same samples and random draws;
* ``configs/paper.json`` is the defaults, and the defaults are the paper's appendix tables;
* a checkpoint written by the flat-config policy (``tests/artifacts/limt_v1_flat``) refuses to load as is,
  naming the file, its old fields and ``limt migrate-checkpoint``; once migrated by that command (in place,
  or as a copy with ``--out``) it loads with plain ``from_pretrained``, config and weights, and gives the
  tokens and actions it gave when it was written.
"""

from __future__ import annotations

import json
import random
import shutil
from pathlib import Path

import pytest
import torch
from factories import TINY_LIMT, lerobot_batch, policy_on_dataset

import lerobot_policy_limt  # noqa: F401  (registers the plugin)
from lerobot_policy_limt import LIMTConfig, LIMTPolicy
from limt_lerobot.data.keys import FRAME_ID_KEY

ROOT = Path(__file__).resolve().parents[1]
ARTIFACT = ROOT / "tests" / "artifacts" / "limt_v1_flat"


def _policy(meta, cache: bool) -> LIMTPolicy:
    fields = {
        **TINY_LIMT,
        "tokenizer_steps": 1,
        "world_model_steps": 1,
        "filtered_steps": 1,
        "actor_critic.bc_weight": 1.0,
        "actor_critic.batch_size": 6,
        "ac_scene_input": True,
        "world_model.proprio_head_weight": 10.0,
        "train_tokenizer_with_world_model": False,
        "tokenizer.foreground_weight": 5.0,
    }
    return policy_on_dataset("limt", meta, cache, **fields)


def test_cached_dataset_gives_lerobots_loss_in_every_stage(play_dataset):
    """The same samples through lerobot-train's two paths: LeRobot's windows, and single frames whose windows the
    preprocessor's ``dataset_windows`` step reads from memory; each policy's own preprocessor, so LeRobot's
    normalisation applies on both."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/play", root=play_dataset)
    plain, cached = _policy(meta, cache=False), _policy(meta, cache=True)
    cached.load_state_dict(plain.state_dict())
    assert (
        plain.config.observation_delta_indices == [0, 1, 2]
        and cached.config.observation_delta_indices is None
    )
    # windows that run past their episode's end (padding) are among them
    ends = (
        torch.as_tensor(LeRobotDataset("local/play", root=play_dataset).hf_dataset["episode_index"])
        .diff()
        .nonzero()
        .flatten()
        .tolist()
    )
    indices = [0, 5, ends[0], ends[1] - 1, 40, 77]
    a, b = lerobot_batch(plain, meta, indices), lerobot_batch(cached, meta, indices)
    assert bool(a["observation.state_is_pad"].any()), "the chosen windows include padding"
    assert FRAME_ID_KEY in b and FRAME_ID_KEY not in a  # the windows from memory name their frames
    for key in ("observation.state", "action", "next.reward", "observation.images.static"):
        assert torch.equal(a[f"{key}_is_pad"], b[f"{key}_is_pad"]), key
        assert torch.allclose(a[key], b[key], atol=1e-6), key
    for step, stage in enumerate(("tokenizer", "world_model", "filtered", "actor_critic", "online")):
        for p in (plain, cached):
            p.train_step.fill_(min(step, 3))
            p.config.online = stage == "online"  # the online phase: every part at once
            p.train()
        losses = []
        for p, batch in ((plain, a), (cached, b), (cached, b)):  # the second cached call reads cached tokens
            torch.manual_seed(step)
            random.seed(step)
            loss, metrics = p.forward(batch)
            assert metrics["stage"] == float(step) and p.stage == stage
            losses.append(loss.item())
        assert losses[0] == pytest.approx(losses[1], rel=1e-5, abs=1e-6), (stage, losses)
        assert losses[1] == pytest.approx(losses[2], rel=1e-5, abs=1e-6), (stage, losses)
    assert cached.token_cache.tokens is not None  # frozen-tokenizer stages cached tokens
    # relabeling and D_filtered ran on these batches
    cached.config.online = False
    torch.manual_seed(1)
    cached.train_step.fill_(1)
    assert "relabeled_frac" in cached.forward(b)[1]


def _preprocessor(policy, meta):
    from lerobot.policies.factory import make_pre_post_processors

    return make_pre_post_processors(policy.config, dataset_stats=meta.stats, dataset_meta=meta)[0]


def test_a_training_batch_of_the_wrong_dataset_is_refused(play_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/play", root=play_dataset)
    p = _policy(meta, cache=True)
    pre = _preprocessor(p, meta)
    with pytest.raises(KeyError, match="not in the dataset held in memory"):
        pre({"index": torch.tensor([10**7]), "task": ["open the drawer"]})
    # a frame of another dataset at an index this one has (a preprocessor saved by a run on other data)
    state = torch.full((1, meta.features["observation.state"]["shape"][0]), 9.0)
    with pytest.raises(ValueError, match="are not those of"):
        pre({"index": torch.tensor([3]), "observation.state": state, "task": ["open the drawer"]})
    # single frames that skipped the preprocessor: the policy says where the windows come from
    frame = {"index": torch.tensor([3]), "observation.state": state, "action": torch.zeros(1, 7)}
    with pytest.raises(ValueError, match="limt_dataset_windows"):
        p.forward(
            {**frame, "observation.images.static": torch.zeros(1, 3, 32, 32), "task": ["open the drawer"]}
        )


def test_cache_dataset_names_a_camera_the_dataset_does_not_store(play_dataset):
    """A policy whose camera is renamed (lerobot-train --rename_map) reads stored columns under their own names with
    the cache: a clear error names the key and the dataset's features instead of a KeyError mid-batch."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/play", root=play_dataset)
    p = _policy(meta, cache=True)
    feats = dict(p.config.input_features)
    feats["observation.images.top"] = feats.pop("observation.images.static")
    p.config.input_features = feats
    renamed = LIMTPolicy(p.config, dataset_stats=meta.stats, dataset_meta=meta)
    with pytest.raises(ValueError) as err:
        _preprocessor(renamed, meta)({"index": torch.tensor([0, 1]), "task": ["open the drawer"] * 2})
    msg = str(err.value)
    assert "['observation.images.top']" in msg and "observation.images.static" in msg and "rename_map" in msg


# ------------------------------------------------------------------------------------------------ config
# The paper's appendix tables (tokenizer, world model, actor-critic, general).
PAPER = {
    "tokenizer.vocab_size": 512,
    "image_tokens": 16,
    "tokenizer.embed_dim": 512,
    "image_size": 64,
    "tokenizer.num_res_blocks": 2,
    "tokenizer.channels": 64,
    "tokenizer.attn_resolutions": (8, 16),
    "tokenizer.learning_rate": 1e-4,
    "tokenizer.batch_size": 64,
    "horizon": 8,
    "world_model.embed_dim": 512,
    "world_model.num_layers": 10,
    "world_model.num_heads": 4,
    "world_model.embed_dropout": 0.1,
    "world_model.resid_dropout": 0.1,
    "world_model.attn_dropout": 0.1,
    "world_model.weight_decay": 1e-4,
    "world_model.learning_rate": 2e-5,
    "world_model.head_layers": 3,
    "world_model.reward_loss_weight": 10.0,
    "world_model.batch_size": 128,
    "actor_critic.hidden_layers": 9,
    "actor_critic.hidden_dim": 2048,
    "actor_critic.lam": 0.9,
    "actor_critic.gamma": 0.65,
    "actor_critic.learning_rate": 4e-5,
    "actor_critic.target_update_interval": 200,
    "actor_critic.proprio_repeats": 10,
    "actor_critic.entropy_weight": 1e-4,
    "actor_critic.batch_size": 120,
    "adam_betas": (0.9, 0.999),
    "max_grad_norm": 10.0,
    "task_weights": (1.0, 1.0, 1.0, 1.0, 2 / 3, 2 / 3),
    "tokenizer_steps": 200 * 200,
    "world_model_steps": 100 * 200,
    "filtered_steps": 50 * 200,
    "relabel_probability": 0.15,
}
# the online loop's (TrainOnlineConfig's defaults, the one home of these settings)
PAPER_ONLINE = {"steps_per_epoch": 200, "p_max": 0.5, "n_rollout": 120, "episode_steps": 50, "n_max": 5000}
# and what the paper does not change: every departure off
PAPER_OFF = {
    "tokenizer.dead_code_reinit": False,
    "tokenizer.foreground_weight": 1.0,
    "tokenizer.background_residual": False,
    "tokenizer.perceptual_every": 1,
    "world_model.proprio_head_weight": 0.0,
    "world_model.slot_embedding": False,
    "world_model.copy_hint": False,
    "world_model.reward_target": "raw",
    "actor_critic.bc_weight": 0.0,
    "actor_critic.return_normalization": "none",
    "language.encoder": "minilm",
    "language.actor_critic_encoder": "minilm",
    "language.standardize": False,
    "language.snap": False,
    "language.prototype": False,
    "planning.samples": 0,
    "ac_scene_input": False,
    "online_frozen": (),
    "train_tokenizer_with_world_model": True,
    "cache_dataset": False,
}


def _get(cfg, key):
    part, _, leaf = key.rpartition(".")
    if part:  # the part's whole spec: its options, shapes and fixed internals
        cfg = getattr(cfg, f"{part}_config", None) or getattr(cfg, part)
    return getattr(cfg, leaf)


def test_defaults_are_the_papers_tables():
    cfg = LIMTConfig()
    wrong = {
        k: (_get(cfg, k), v)
        for k, v in {**PAPER, **PAPER_OFF}.items()
        if (tuple(_get(cfg, k)) if isinstance(v, tuple) else _get(cfg, k)) != pytest.approx(v)
    }
    assert not wrong, f"default != paper: {wrong}"
    from limt_lerobot.online.config import TrainOnlineConfig

    online = TrainOnlineConfig()
    assert {k: getattr(online, k) for k in PAPER_ONLINE} == PAPER_ONLINE
    assert len(cfg.tokenizer.ch_mult) == 5  # encoder / decoder layers


def test_paper_json_is_the_defaults_and_cpu_json_only_what_differs():
    import draccus
    from lerobot.configs.policies import PreTrainedConfig

    paper = json.loads((ROOT / "configs" / "paper.json").read_text())
    assert paper["batch_size"] == 128  # the paper's world-model batch
    decoded = draccus.decode(PreTrainedConfig, paper["policy"])
    assert draccus.encode(decoded) == draccus.encode(LIMTConfig(push_to_hub=False))
    cpu = json.loads((ROOT / "configs" / "cpu.json").read_text())["policy"]
    defaults = draccus.encode(LIMTConfig(push_to_hub=False))
    same = []
    for k, v in cpu.items():
        if isinstance(v, dict):
            same += [f"{k}.{n}" for n, x in v.items() if defaults[k][n] == x]
        elif k not in ("type", "push_to_hub") and defaults.get(k) == v:
            same.append(k)
    assert not same, f"configs/cpu.json repeats defaults: {same}"


# ------------------------------------------------------------------------------------------------ migration
def _old_checkpoint(tmp_path) -> Path:
    ckpt = tmp_path / "pretrained_model"
    shutil.copytree(ARTIFACT, ckpt)
    return ckpt


def test_a_checkpoint_of_the_flat_config_loads_and_acts_as_before_once_migrated(tmp_path, capsys):
    from lerobot.configs.policies import PreTrainedConfig

    from limt_lerobot.cli import main

    ckpt = _old_checkpoint(tmp_path)
    original = (ckpt / "config.json").read_text()
    flat = json.loads(original)
    assert "vocab_size" in flat and "tokenizer" not in flat  # written by the old layout
    assert main(["migrate-checkpoint", str(ckpt)]) == 0
    assert "migrated" in capsys.readouterr().out
    assert (ckpt / "config.json.orig").read_text() == original  # the backup
    migrated = json.loads((ckpt / "config.json").read_text())
    assert not LIMTConfig.flat_fields(migrated)
    assert migrated["tokenizer"]["vocab_size"] == flat["vocab_size"]
    assert not list(ckpt.glob(".*.tmp"))  # the atomic write left no temporary file
    cfg = PreTrainedConfig.from_pretrained(ckpt)  # the --policy.path route, no migration on load
    assert cfg.tokenizer.vocab_size == flat["vocab_size"] and cfg.world_model.num_layers == flat["wm_layers"]
    assert cfg.language.snap == flat["instruction_snap"] and cfg.actor_critic.hidden_dim == flat["ac_width"]
    policy = LIMTPolicy.from_pretrained(ckpt)
    policy.eval()
    expected = json.loads((ckpt / "expected.json").read_text())
    g = torch.Generator().manual_seed(0)
    images, state = torch.rand(2, 3, 64, 64, generator=g), torch.rand(2, 7, generator=g)
    tokens = policy.model.tokenize(images, policy.model.normalize_proprio(state))
    assert tokens.tolist() == expected["tokens"]
    action = policy.predict_action_chunk(
        {"observation.images.static": images, "observation.state": state, "task": expected["tasks"]}
    )[:, 0]
    assert torch.allclose(action, torch.tensor(expected["action"]), atol=1e-5)
    # a second run finds nothing to do and keeps the first original
    assert main(["migrate-checkpoint", str(ckpt)]) == 0
    assert "nothing to migrate" in capsys.readouterr().out
    assert (ckpt / "config.json.orig").read_text() == original


def test_an_unmigrated_flat_checkpoint_names_the_file_the_fields_and_the_command(tmp_path):
    from draccus.utils import DecodingError
    from lerobot.configs.policies import PreTrainedConfig

    from lerobot_policy_limt.config_migration import FlatConfigError

    ckpt = _old_checkpoint(tmp_path)
    with pytest.raises(FlatConfigError) as err:
        LIMTConfig.from_pretrained(ckpt)
    msg = str(err.value)
    assert str(ckpt / "config.json") in msg
    assert "vocab_size" in msg and "tokenizer_embed_dim" in msg
    assert f"limt migrate-checkpoint {ckpt}" in msg
    assert err.value.file == ckpt / "config.json" and "wm_layers" in err.value.fields
    # LeRobot's own route (PreTrainedConfig / LIMTPolicy.from_pretrained) migrates nothing either: draccus
    # refuses the old fields, naming them
    with pytest.raises(DecodingError, match="vocab_size"):
        PreTrainedConfig.from_pretrained(ckpt)
    assert "tokenizer" not in json.loads((ckpt / "config.json").read_text())  # loading rewrote nothing


def test_migrate_checkpoint_with_out_writes_a_migrated_copy_and_its_train_config(tmp_path, capsys):
    from lerobot.configs.policies import PreTrainedConfig

    from limt_lerobot.cli import main

    run = tmp_path / "checkpoints" / "last"
    ckpt = _old_checkpoint(run)
    flat = json.loads((ckpt / "config.json").read_text())
    (ckpt / "train_config.json").write_text(json.dumps({"policy": flat, "steps": 3}))
    (run / "training_state").mkdir()
    (run / "training_state" / "training_step.json").write_text('{"step": 3}')
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    out = tmp_path / "migrated"
    assert main(["migrate-checkpoint", str(run), "--out", str(out)]) == 0
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before  # the original is untouched
    assert (out / "training_state" / "training_step.json").is_file()
    assert not list(out.rglob("*.orig"))
    train = json.loads((out / "pretrained_model" / "train_config.json").read_text())
    assert train["steps"] == 3 and train["policy"]["tokenizer"]["vocab_size"] == flat["vocab_size"]
    assert "vocab_size" not in train["policy"]
    cfg = PreTrainedConfig.from_pretrained(out / "pretrained_model")
    assert cfg.world_model.num_layers == flat["wm_layers"]
    capsys.readouterr()
    assert main(["migrate-checkpoint", str(run), "--out", str(out)]) == 2  # --out must be a new directory
    assert "exists" in capsys.readouterr().err
    assert main(["migrate-checkpoint", str(tmp_path / "nowhere")]) == 2
    assert "no config.json" in capsys.readouterr().err


def test_a_batch_with_nothing_to_learn_is_a_zero_loss_the_trainer_can_step(play_dataset):
    """A filtered-stage batch without a target-task window teaches the world model nothing: its loss is zero,
    and still connected to the parameters, so LeRobot's trainer (which calls backward) takes the step."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    meta = LeRobotDatasetMetadata("local/play", root=play_dataset)
    p = _policy(meta, cache=False)
    batch = lerobot_batch(p, meta, [0, 5, 40])
    p.model.target_ids = torch.full_like(p.model.target_ids, 10_000)  # no sample is of a target task
    p.train_step.fill_(2)  # the filtered stage
    p.train()
    loss, metrics = p.forward(batch)
    assert p.stage == "filtered" and metrics["filtered_frac"] == 0.0
    assert loss.item() == 0.0 and loss.requires_grad
    loss.backward()
    assert all(q.grad is None or not q.grad.any() for q in p.parameters())
