"""Test factories, one place for every test module: policy configs from field names (flat pre-nesting LIMT names
or dotted ``tokenizer.vocab_size``), tiny policies, random rollouts, commands."""

from __future__ import annotations

import dataclasses
import os
import subprocess

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature


def play_features(size: int = 64) -> dict[str, PolicyFeature]:
    """The input features of the project's own datasets."""
    return {
        "observation.images.static": PolicyFeature(FeatureType.VISUAL, (3, size, size)),
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
        "observation.scene_state": PolicyFeature(FeatureType.STATE, (24,)),
        "observation.task_id": PolicyFeature(FeatureType.STATE, (1,)),
    }


ACTION_FEATURES = {"action": PolicyFeature(FeatureType.ACTION, (7,))}


def make_config(policy_type: str, **fields):
    """``policy_type``'s config with ``fields``; for LIMT-style configs, flat legacy names and dotted names are put
    into their nested part (``vocab_size`` / ``tokenizer.vocab_size`` -> ``tokenizer=TokenizerConfig(vocab_size=..)``)."""
    from limt_lerobot.factory import ensure_plugins

    ensure_plugins()
    cls = PreTrainedConfig.get_choice_class(policy_type)
    from lerobot_policy_limt.config_migration import LEGACY_FIELDS
    from lerobot_policy_limt.configuration_limt import LIMTConfig

    if not issubclass(cls, LIMTConfig):
        return cls(**fields)
    top, parts = {}, {}
    for key, value in fields.items():
        key = LEGACY_FIELDS.get(key, key) if key in LEGACY_FIELDS else key
        if key is None:
            continue
        if "." in key:
            part, name = key.split(".", 1)
            parts.setdefault(part, {})[name] = value
        else:
            top[key] = value
    defaults = {f.name: f.default_factory() for f in dataclasses.fields(cls) if f.name in parts}
    return cls(**top, **{p: dataclasses.replace(defaults[p], **vals) for p, vals in parts.items()})


def policy_on_dataset(policy_type: str, meta, cache: bool, **fields):
    """A ``policy_type`` policy on a LeRobot dataset's features and statistics (``meta``), ``cache_dataset`` set to
    ``cache``, its weights drawn after ``torch.manual_seed(0)``."""
    import torch
    from lerobot.policies.factory import get_policy_class
    from lerobot.utils.feature_utils import dataset_to_policy_features

    feats = dataset_to_policy_features(meta.features)
    cfg = make_config(
        policy_type,
        device="cpu",
        push_to_hub=False,
        cache_dataset=cache,
        output_features={k: f for k, f in feats.items() if f.type is FeatureType.ACTION},
        input_features={k: f for k, f in feats.items() if f.type is not FeatureType.ACTION},
        **fields,
    )
    torch.manual_seed(0)
    return get_policy_class(policy_type)(cfg, dataset_stats=meta.stats, dataset_meta=meta)


def lerobot_batch(policy, meta, indices: list[int]) -> dict:
    """The batch lerobot-train gives ``policy`` for the samples ``indices`` of ``meta``'s dataset: LeRobot's loader
    with the policy's delta timestamps, collated, then the policy's own preprocessor, built as lerobot-train builds
    it (by the registered factory, the training dataset known from LeRobot's ``_runtime_dataset_meta``)."""
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors
    from torch.utils.data import default_collate

    policy.config._runtime_dataset_meta = meta  # what LeRobot's make_policy leaves on the config
    delta = resolve_delta_timestamps(policy.config, meta)
    ds = LeRobotDataset(meta.repo_id, root=meta.root, video_backend="pyav", delta_timestamps=delta)
    pre, _ = make_pre_post_processors(policy.config, dataset_stats=meta.stats)
    return pre(default_collate([ds[i] for i in indices]))


# a LIMT small enough for CPU seconds; integer task ids (no MiniLM), no LPIPS
TINY_LIMT = {
    "horizon": 2,
    "tokenizer.vocab_size": 16,
    "tokenizer.embed_dim": 8,
    "tokenizer.channels": 4,
    "tokenizer.num_res_blocks": 1,
    "tokenizer.attn_resolutions": (),
    "tokenizer.batch_size": 8,
    "tokenizer.perceptual_weight": 0.0,
    "world_model.embed_dim": 16,
    "world_model.num_layers": 1,
    "world_model.num_heads": 2,
    "actor_critic.hidden_layers": 1,
    "actor_critic.hidden_dim": 16,
    "language.encoder": "task_id",
    "language.actor_critic_encoder": "task_id",
    "tokenizer_steps": 0,
    "world_model_steps": 0,
    "filtered_steps": 0,
}


# ------------------------------------------------------------------------------------------------ online tests
ONLINE_TASKS = ("open_drawer", "turn_on_led")
ONLINE_T = 6  # rollout length
ONLINE_HORIZON = 2


def tiny_limt_fields(**kw) -> dict:
    """A few-thousand-parameter LIMT in the flat (pre-nesting) field names, integer task ids, no LPIPS, no
    offline stages; ``kw`` overrides."""
    return {
        "horizon": ONLINE_HORIZON,
        "vocab_size": 16,
        "tokenizer_embed_dim": 8,
        "tokenizer_channels": 4,
        "tokenizer_res_blocks": 1,
        "tokenizer_attn_resolutions": (),
        "tokenizer_batch_size": 8,
        "wm_embed_dim": 16,
        "wm_layers": 1,
        "wm_heads": 2,
        "ac_hidden_layers": 1,
        "ac_width": 16,
        "perceptual_weight": 0.0,
        "instruction_encoder": "task_id",
        "actor_critic_instruction": "task_id",
        "tokenizer_steps": 0,
        "world_model_steps": 0,
        "filtered_steps": 0,
        **kw,
    }


def make_tiny_policy(horizon: int = ONLINE_HORIZON, **overrides):
    """A tiny LIMT through LeRobot's registry (integer task ids: no MiniLM; no LPIPS)."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.factory import get_policy_class

    from limt_lerobot.factory import ensure_plugins

    ensure_plugins()
    feats = {
        "observation.images.static": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
        "observation.scene_state": PolicyFeature(FeatureType.STATE, (24,)),
        "observation.task_id": PolicyFeature(FeatureType.STATE, (1,)),
    }
    kw = dict(
        input_features=feats,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
        device="cpu",
        push_to_hub=False,
        **tiny_limt_fields(horizon=horizon),
    )
    kw.update(overrides)
    cfg = make_config("limt", **kw)
    import torch

    torch.manual_seed(0)
    return get_policy_class("limt")(cfg)


def random_rollouts(counts=(2, 2), steps=ONLINE_T, seed=0, split="train", tasks=ONLINE_TASKS):
    from lerobot.envs.configs import EnvConfig

    from limt_lerobot.evaluation.rollouts import RandomActor, TaskEnvs, run_rollouts
    from limt_lerobot.factory import ensure_plugins

    ensure_plugins()
    env_cfg = EnvConfig.get_choice_class("limt_playtable")()
    with TaskEnvs(env_cfg, tasks, 2, split=split, max_steps=steps) as envs:
        return run_rollouts(envs, RandomActor(seed), list(counts), steps, seed=seed, record=True)


def as_episodes(rollouts, **info):
    """Rollouts as online-buffer episodes."""
    from limt_lerobot.online.buffer_chunk import OnlineEpisode

    return [OnlineEpisode.from_rollout(r, **info) for r in rollouts]


# ------------------------------------------------------------------------------------------------ lerobot-train tests
# tiny model sizes for lerobot-train runs in the tests
TINY = [
    "--policy.tokenizer.vocab_size=32",
    "--policy.tokenizer.embed_dim=16",
    "--policy.tokenizer.channels=8",
    "--policy.tokenizer.num_res_blocks=1",
    "--policy.tokenizer.batch_size=16",
    "--policy.tokenizer.perceptual_every=2",
    "--policy.world_model.embed_dim=32",
    "--policy.world_model.num_layers=1",
    "--policy.world_model.num_heads=2",
    "--policy.actor_critic.hidden_layers=2",
    "--policy.actor_critic.hidden_dim=32",
    "--policy.horizon=3",
    "--policy.actor_critic.bc_weight=1",
    "--policy.world_model.proprio_head_weight=10",
]
TINY_KW = {a.split("=")[0].removeprefix("--policy."): a.split("=")[1] for a in TINY}


def tiny_config(**kw):
    """The tiny LIMT config of the lerobot-train tests (``TINY``), on the project's features."""
    conv = {k: (float(v) if "." in v or "weight" in k else int(v)) for k, v in TINY_KW.items()}
    feats = {
        "observation.images.static": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
        "observation.scene_state": PolicyFeature(FeatureType.STATE, (24,)),
        "observation.task_id": PolicyFeature(FeatureType.STATE, (1,)),
    }
    return make_config(
        "limt",
        input_features=feats,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
        device="cpu",
        push_to_hub=False,
        **{**conv, **kw},
    )


def run(cmd: list[str], timeout=900) -> subprocess.CompletedProcess:
    """Run a command offline; fail the test with its output's tail when it fails."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1"}
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env)
    assert p.returncode == 0, f"{cmd[0]} failed:\n{p.stdout[-3000:]}\n{p.stderr[-5000:]}"
    return p
