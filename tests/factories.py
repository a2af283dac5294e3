"""Test factories: policy configs from field names, flat (the pre-nesting LIMT names) or dotted (``tokenizer.vocab_size``)."""

from __future__ import annotations

import dataclasses

from lerobot.configs.policies import PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature


def play_features(size: int = 64) -> dict[str, PolicyFeature]:
    """The input features of the project's own datasets."""
    return {"observation.images.static": PolicyFeature(FeatureType.VISUAL, (3, size, size)),
            "observation.state": PolicyFeature(FeatureType.STATE, (7,)),
            "observation.scene_state": PolicyFeature(FeatureType.STATE, (24,)),
            "observation.task_id": PolicyFeature(FeatureType.STATE, (1,))}


ACTION_FEATURES = {"action": PolicyFeature(FeatureType.ACTION, (7,))}


def make_config(policy_type: str, **fields):
    """``policy_type``'s config with ``fields``; for LIMT-style configs, flat legacy names and dotted names are put
    into their nested part (``vocab_size`` / ``tokenizer.vocab_size`` -> ``tokenizer=TokenizerConfig(vocab_size=..)``)."""
    from limt_lerobot.evaluation import ensure_plugins

    ensure_plugins()
    cls = PreTrainedConfig.get_choice_class(policy_type)
    from lerobot_policy_limt.configuration_limt import LEGACY_FIELDS, LIMTConfig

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


# a LIMT small enough for CPU seconds; integer task ids (no MiniLM), no LPIPS
TINY_LIMT = {"horizon": 2, "tokenizer.vocab_size": 16, "tokenizer.embed_dim": 8, "tokenizer.channels": 4,
             "tokenizer.num_res_blocks": 1, "tokenizer.attn_resolutions": (), "tokenizer.batch_size": 8,
             "tokenizer.perceptual_weight": 0.0, "world_model.embed_dim": 16, "world_model.num_layers": 1,
             "world_model.num_heads": 2, "actor_critic.hidden_layers": 1, "actor_critic.hidden_dim": 16,
             "language.encoder": "task_id", "language.actor_critic_encoder": "task_id",
             "tokenizer_steps": 0, "world_model_steps": 0, "filtered_steps": 0}
