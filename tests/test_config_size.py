"""Issue #38 item 4: one home per setting, no dead options. LIMT's config has at most 70 user-visible fields,
each set by a config in configs/ or named in a test; the online loop's settings live in TrainOnlineConfig only."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import draccus
import pytest

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("tokenizer", "world_model", "actor_critic", "language", "planning")
ONLINE_LOOP = ("n_rollout", "episode_steps", "steps_per_epoch", "n_max", "p_max")


def user_fields(cfg) -> list[str]:
    """The fields a user sees: every leaf of ``draccus.encode(cfg)`` (the parts' fields dotted), without the
    input / output features and LeRobot's ``PreTrainedConfig`` base fields."""
    from lerobot.configs.policies import PreTrainedConfig

    base = {f.name for f in dataclasses.fields(PreTrainedConfig)}
    out = []
    for k, v in draccus.encode(cfg).items():
        if k in base or k == "type":
            continue
        if k in PARTS and isinstance(v, dict):
            out += [f"{k}.{leaf}" for leaf in v]
        else:
            out.append(k)
    return out


def _limt():
    import lerobot_policy_limt  # noqa: F401
    from lerobot_policy_limt.configuration_limt import LIMTConfig

    return LIMTConfig()


def test_limt_has_at_most_70_fields():
    names = user_fields(_limt())
    assert len(names) == len(set(names))
    assert len(names) <= 70, (len(names), names)


def _set_by_configs() -> set[str]:
    """Dotted LIMT fields that a config in configs/ sets (paper.json, which lists every field at its default,
    aside): lerobot-train configs' ``policy``, experiments' methods' ``policy`` / ``overrides`` (flat legacy names
    migrated), demo presets' ``--policy.X=`` flags."""
    from lerobot_policy_limt.config_migration import LEGACY_FIELDS

    names: set[str] = set()

    def walk(d: dict, prefix: str = "") -> None:
        for k, v in d.items():
            k = LEGACY_FIELDS.get(k) or k if not prefix else k
            if not prefix and k in PARTS and isinstance(v, dict):
                walk(v, f"{k}.")
            else:
                names.add(prefix + k)

    for f in sorted((ROOT / "configs").rglob("*.json")):
        if f.name == "paper.json" and f.parent.name == "configs":
            continue
        text = f.read_text()
        names.update(re.findall(r"--policy\.([a-z_.]+)=", text))
        d = json.loads(text)
        if isinstance(d.get("policy"), dict):
            walk(d["policy"])
        for m in d.get("methods", []):
            for key in ("policy", "overrides"):
                if isinstance(m.get(key), dict):
                    walk(m[key])
    return names


def test_every_limt_field_is_set_by_a_config_or_named_in_a_test():
    from lerobot_policy_limt.config_migration import LEGACY_FIELDS

    configs = _set_by_configs()
    tests = "\n".join(p.read_text() for p in sorted((ROOT / "tests").glob("*.py")))
    legacy = {new: old for old, new in LEGACY_FIELDS.items() if new}  # tests may use the flat names

    def named(n: str) -> bool:
        return any(re.search(rf"\b{w}\b", tests) for w in (n.split(".")[-1], legacy.get(n, n)))

    unused = [n for n in user_fields(_limt()) if n not in configs and not named(n)]
    assert not unused, f"LIMT fields no config in configs/ sets and no test names: {unused}"


def test_online_loop_settings_live_in_train_online_config_only():
    from lerobot_policy_limt.configuration_lcbc import LCBCConfig
    from lerobot_policy_limt.configuration_mbrl_st import MBRLSTConfig
    from lerobot_policy_limt.configuration_mtsac import MTSACConfig
    from limt_lerobot.online.config import PAPER_DEFAULTS, TrainOnlineConfig

    for cls in (type(_limt()), MBRLSTConfig, MTSACConfig, LCBCConfig):
        fields = {f.name for f in dataclasses.fields(cls)}
        assert not fields & set(ONLINE_LOOP), (cls.__name__, fields & set(ONLINE_LOOP))
    cfg = TrainOnlineConfig()
    assert {k: getattr(cfg, k) for k in PAPER_DEFAULTS} == {
        "n_rollout": 120,
        "episode_steps": 50,
        "steps_per_epoch": 200,
        "batch_size": 120,
        "n_max": 5000,
        "p_max": 0.5,
    }


def test_removed_fields_migrate_and_refuse_other_values():
    """An old config.json's online-loop settings, shapes and removed options at their kept value are dropped by
    ``migrate_fields``; a removed option at another value is refused (it would change what trains)."""
    from lerobot_policy_limt.configuration_limt import LIMTConfig

    old = draccus.encode(LIMTConfig())
    old.update(
        n_rollout=12, episode_steps=50, steps_per_epoch=10, n_max=150, p_max=0.5, reward_from_state=False
    )
    old.update(scene_probe_weight=1.0, bc_online_successes_only=True)
    old["world_model"] = {
        **old["world_model"],
        "vocab_size": 256,
        "scene_head_weight": 0.0,
        "embed_dropout": 0.1,
    }
    old["actor_critic"] = {**old["actor_critic"], "obs_tokens": 17, "lam": 0.9}
    assert set(LIMTConfig.flat_fields(old)) >= {"n_max", "world_model.vocab_size", "actor_critic.lam"}
    new = LIMTConfig.migrate_fields(old)
    assert not LIMTConfig.flat_fields(new)
    assert draccus.encode(draccus.decode(LIMTConfig, {k: v for k, v in new.items() if k != "type"})) == new
    with pytest.raises(ValueError, match="reward_from_state=True"):
        LIMTConfig.migrate_fields({**old, "reward_from_state": True})
    with pytest.raises(ValueError, match="world_model.scene_head_weight"):
        LIMTConfig.migrate_fields({**old, "world_model": {**old["world_model"], "scene_head_weight": 1.0}})


def test_scene_state_key_picks_the_scene_feature():
    from lerobot.configs.types import FeatureType, PolicyFeature

    from lerobot_policy_limt.configuration_limt import LIMTConfig

    feats = {
        "observation.images.static": PolicyFeature(FeatureType.VISUAL, (3, 64, 64)),
        "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (24,)),
    }
    cfg = LIMTConfig(
        scene_state_key="observation.environment_state",
        input_features=feats,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (7,))},
    )
    assert cfg.inputs.scene_key == "observation.environment_state"
