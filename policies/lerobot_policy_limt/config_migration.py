"""LIMT configs written by older versions, and their migration: the flat fields of configs written before the
nested layout, the options since removed (with the values they must have had), and the error that names
``limt migrate-checkpoint`` for a config.json that still holds them."""

from __future__ import annotations

import dataclasses
import shlex
from pathlib import Path

from limt_lerobot.models.actor_critic import ActorCriticConfig, ActorCriticOptions
from limt_lerobot.models.tokenizer import TokenizerConfig, TokenizerOptions
from limt_lerobot.models.world_model import WorldModelConfig, WorldModelOptions

# The flat fields of configs written before the nested layout -> their nested path (None: dropped / derived).
LEGACY_FIELDS: dict[str, str | None] = {
    "vocab_size": "tokenizer.vocab_size",
    "tokenizer_embed_dim": "tokenizer.embed_dim",
    "tokenizer_channels": "tokenizer.channels",
    "tokenizer_ch_mult": "tokenizer.ch_mult",
    "tokenizer_res_blocks": "tokenizer.num_res_blocks",
    "tokenizer_attn_resolutions": "tokenizer.attn_resolutions",
    "tokenizer_lr": "tokenizer.learning_rate",
    "tokenizer_batch_size": "tokenizer.batch_size",
    "perceptual_weight": "tokenizer.perceptual_weight",
    "perceptual_every": "tokenizer.perceptual_every",
    "dead_code_reinit": "tokenizer.dead_code_reinit",
    "foreground_weight": "tokenizer.foreground_weight",
    "tokenizer_background_residual": "tokenizer.background_residual",
    "instruction_encoder": "language.encoder",
    "actor_critic_instruction": "language.actor_critic_encoder",
    "lang_dim": "language.dim",
    "ac_standardize_instructions": "language.standardize",
    "instruction_snap": "language.snap",
    "instruction_snap_by": "language.snap_by",
    "ac_instruction_prototype": "language.prototype",
    "wm_embed_dim": "world_model.embed_dim",
    "wm_layers": "world_model.num_layers",
    "wm_heads": "world_model.num_heads",
    "wm_embed_dropout": "world_model.embed_dropout",
    "wm_resid_dropout": "world_model.resid_dropout",
    "wm_attn_dropout": "world_model.attn_dropout",
    "wm_weight_decay": "world_model.weight_decay",
    "wm_lr": "world_model.learning_rate",
    "wm_head_layers": "world_model.head_layers",
    "reward_loss_weight": "world_model.reward_loss_weight",
    "proprio_head_weight": "world_model.proprio_head_weight",
    "scene_head_weight": "world_model.scene_head_weight",
    "proprio_head_position_only": "world_model.proprio_head_position_only",
    "wm_slot_embedding": "world_model.slot_embedding",
    "wm_copy_hint": "world_model.copy_hint",
    "ac_hidden_layers": "actor_critic.hidden_layers",
    "ac_width": "actor_critic.hidden_dim",
    "lam": "actor_critic.lam",
    "gamma": "actor_critic.gamma",
    "ac_lr": "actor_critic.learning_rate",
    "critic_update_interval": "actor_critic.target_update_interval",
    "proprio_repeats": "actor_critic.proprio_repeats",
    "entropy_weight": "actor_critic.entropy_weight",
    "return_normalization": "actor_critic.return_normalization",
    "bc_weight": "actor_critic.bc_weight",
    "ac_batch_size": "actor_critic.batch_size",
    "plan_samples": "planning.samples",
    "plan_iterations": "planning.iterations",
    "plan_elites": "planning.elites",
    "plan_std": "planning.std",
    "plan_execute_steps": "planning.execute_steps",
    "image_tokens": None,
    "proprio_tokens": None,
    "wm_batch_size": None,
}


# Fields of configs written before issue #38 (item 4) that are no longer LIMT options -> the value they must have
# had for the config to load unchanged (``_ANY``: any value, dropped: a shape the config sets from its features,
# or an online-loop setting, which ``limt train-online`` owns now: ``--n_rollout``, ``--n_max``, ...). Each one
# ``migrate_fields`` drops; a removed option set to another value is refused (it would change what trains).
class _Any:
    def __repr__(self) -> str:
        return "any value"


_ANY = _Any()  # a removed field dropped whatever its value


def _fixed_internals() -> dict[str, object]:
    """``part.field`` -> default of each module-spec field that is neither an option nor a shape."""
    shapes = {
        "image_size",
        "proprio_dim",
        "obs_tokens",
        "token_dim",
        "lang_dim",
        "action_dim",
        "max_grad_norm",
    }
    shapes |= {
        "vocab_size",
        "proprio_vocab_size",
        "image_tokens",
        "proprio_tokens",
        "horizon",
        "context_steps",
    }
    shapes |= {"scene_head_dim", "scene_head_weight", "proprio_loss_dim_weights"}
    out = {}
    for part, spec, options in (
        ("tokenizer", TokenizerConfig, TokenizerOptions),
        ("world_model", WorldModelConfig, WorldModelOptions),
        ("actor_critic", ActorCriticConfig, ActorCriticOptions),
    ):
        mine = {f.name for f in dataclasses.fields(options)} | shapes
        out.update({f"{part}.{f.name}": f.default for f in dataclasses.fields(spec) if f.name not in mine})
    return out


REMOVED_FIELDS: dict[str, object] = {
    # the online loop's settings: TrainOnlineConfig (limt_lerobot/online/config.py)
    "steps_per_epoch": _ANY,
    "p_max": _ANY,
    "n_rollout": _ANY,
    "episode_steps": _ANY,
    "n_max": _ANY,
    # measured and not adopted (docs/departures.md, "Removed options")
    "reward_from_state": False,
    "world_model.scene_head_weight": 0.0,
    "world_model.scene_head_dim": _ANY,
    # fixed at their only value
    "scene_probe_weight": 1.0,
    "bc_online_successes_only": True,
    # shapes the config sets from its features and parts
    "tokenizer.image_size": _ANY,
    "tokenizer.proprio_dim": _ANY,
    "world_model.vocab_size": _ANY,
    "world_model.proprio_vocab_size": _ANY,
    "world_model.image_tokens": _ANY,
    "world_model.proprio_tokens": _ANY,
    "world_model.action_dim": _ANY,
    "world_model.lang_dim": _ANY,
    "world_model.horizon": _ANY,
    "world_model.context_steps": _ANY,
    "world_model.proprio_dim": _ANY,
    "world_model.proprio_loss_dim_weights": _ANY,
    "world_model.max_grad_norm": _ANY,
    "actor_critic.obs_tokens": _ANY,
    "actor_critic.token_dim": _ANY,
    "actor_critic.lang_dim": _ANY,
    "actor_critic.proprio_dim": _ANY,
    "actor_critic.action_dim": _ANY,
    "actor_critic.max_grad_norm": _ANY,
    # the parts' fixed internals (fields of the modules' specs at the values every config used)
    **_fixed_internals(),
}


def _same(a, b) -> bool:
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def removed_fields(d: dict) -> list[str]:
    """The (dotted) fields of a nested config dict that are no longer LIMT options (``REMOVED_FIELDS``)."""
    out = []
    for name in REMOVED_FIELDS:
        group, _, leaf = name.rpartition(".")
        holder = d.get(group) if group else d
        if isinstance(holder, dict) and leaf in holder:
            out.append(name)
    return out


def drop_removed_fields(d: dict) -> dict:
    """``d`` (nested layout) without ``REMOVED_FIELDS``; a removed option at another value than the one it is
    fixed at raises a ValueError naming it (dropping it would change what the config trains)."""
    names = removed_fields(d)
    if not names:
        return d
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items()}
    bad = []
    for name in names:
        group, _, leaf = name.rpartition(".")
        holder = out[group] if group else out
        value, fixed = holder.pop(leaf), REMOVED_FIELDS[name]
        if fixed is not _ANY and not _same(value, fixed):
            bad.append(f"{name}={value!r} (only {fixed!r} is left)")
    if bad:
        raise ValueError(
            "LIMT config: options removed in issue #38 are set to other values than the one the code keeps: "
            + "; ".join(bad)
            + " (docs/departures.md, 'Removed options')"
        )
    return out


def flat_fields(d: dict) -> list[str]:
    """The flat (pre-nesting) field names a config dict still uses, in its order."""
    return [k for k in d if k in LEGACY_FIELDS]


class FlatConfigError(ValueError):
    """A LIMT config.json written by an older version (the flat layout, or options since removed): it no longer
    loads as is; ``limt migrate-checkpoint`` rewrites it once."""

    def __init__(self, file: str | Path, fields: list[str]):
        self.file, self.fields = Path(file), list(fields)
        shown = ", ".join(self.fields[:8]) + (
            f" and {len(self.fields) - 8} more" if len(self.fields) > 8 else ""
        )
        super().__init__(
            f"{self.file} is a LIMT config written by an older version (old or removed fields: {shown}), which "
            "no longer loads as is. Migrate the checkpoint once with\n"
            f"    limt migrate-checkpoint {shlex.quote(str(self.file.parent))}\n"
            f"(it rewrites {self.file.name} in place and keeps the original as {self.file.name}.orig; "
            "--out=DIR writes a migrated copy instead)"
        )


def migrate_flat_config(d: dict) -> dict:
    """A config dict in the flat layout -> the nested one (a nested value already present wins)."""
    if not any(k in LEGACY_FIELDS for k in d):
        return drop_removed_fields(d)
    out = {k: v for k, v in d.items() if k not in LEGACY_FIELDS}
    for old, new in LEGACY_FIELDS.items():
        if old not in d or new is None:
            continue
        group, name = new.split(".")
        out.setdefault(group, {})
        if isinstance(out[group], dict):
            out[group].setdefault(name, d[old])
    return drop_removed_fields(out)
