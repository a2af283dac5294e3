"""Build policies, processors and env configs from checkpoints and LeRobot's registries: the third-party plugins
(``lerobot_policy_*``, ``lerobot_env_*``) imported once, a pretrained policy of any registered type with its
pre/post-processors, and an env config derived for an evaluation (tasks, instruction split, episode length)."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path

log = logging.getLogger(__name__)


def make_policy_processors(policy, dataset_stats: dict | None = None):
    """The policy's pre/post-processors: the checkpoint's (``policy_preprocessor.json``) when it has them,
    else fresh ones from the policy's registered factory."""
    from lerobot.policies.factory import make_pre_post_processors

    cfg = policy.config
    path = getattr(cfg, "pretrained_path", None)
    device = {"device_processor": {"device": str(cfg.device)}}
    if path and (Path(path) / "policy_preprocessor.json").is_file():
        return make_pre_post_processors(cfg, pretrained_path=str(path), preprocessor_overrides=device)
    return make_pre_post_processors(cfg, dataset_stats=dataset_stats)


def without_dataset_steps(preprocessor):
    """``preprocessor`` for batches that are not lerobot-train's (the online sampler's, which carry their own
    windows and flags): a copy without the steps that read the training dataset by the batch's ``index``
    (``DATASET_WINDOWS_STEP``; such a step sets ``reads_training_dataset``)."""
    import copy

    out = copy.copy(preprocessor)
    out.steps = [s for s in preprocessor.steps if not getattr(s, "reads_training_dataset", False)]
    return out


_PLUGINS_LOADED = False


def ensure_plugins() -> None:
    """Import LeRobot's third-party plugins once (``lerobot_policy_*``, ``lerobot_env_*``: LIMT, the play table)."""
    global _PLUGINS_LOADED
    if not _PLUGINS_LOADED:
        from lerobot.utils.import_utils import register_third_party_plugins

        register_third_party_plugins()
        _PLUGINS_LOADED = True


def load_policy_config(path: str | Path, cli_overrides: Sequence[str] | None = None):
    """A pretrained policy's ``PreTrainedConfig`` (any registered type) with ``--field=value`` overrides."""
    from lerobot.configs.policies import PreTrainedConfig

    ensure_plugins()
    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(
            f"{path} is not a pretrained policy directory (no config.json); pass a "
            "checkpoint's pretrained_model/ folder, e.g. outputs/train/.../checkpoints/last/pretrained_model"
        )
    cfg = PreTrainedConfig.from_pretrained(path, cli_overrides=list(cli_overrides or []))
    cfg.pretrained_path = path
    return cfg


def load_policy(
    path: str | Path, cli_overrides: Sequence[str] | None = None, config=None, device: str | None = None
):
    """A pretrained policy through LeRobot's registry (third-party plugins imported first), any type."""
    from lerobot.policies.factory import get_policy_class

    path = Path(path)
    cfg = config if config is not None else load_policy_config(path, cli_overrides)
    ensure_plugins()
    cfg.pretrained_path = path
    if device:
        cfg.device = device
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
    return policy


def no_split_note(env_cfg, split: str) -> str:
    return (
        f"env config {type(env_cfg).__name__} has no instruction_split: rollouts use the env's own instructions, "
        f"not the {split!r} (held-out) ones"
    )


def derive_env_config(
    env_cfg, tasks: Sequence[str], split: str, max_steps: int, terminate_on_success: bool = False
):
    """A copy of ``env_cfg`` for ``tasks`` (one vector env each) with ``split`` instructions and room for
    ``max_steps`` steps, setting only the fields the config has."""
    names = {f.name for f in dataclasses.fields(env_cfg)}
    changes = {"task": ",".join(tasks)} if "task" in names else {}
    if "instruction_split" in names:
        changes["instruction_split"] = split
    else:  # said, not silently ignored: the evaluation is not the held-out-instruction one it was asked for
        log.warning("%s", no_split_note(env_cfg, split))
    if "terminate_on_success" in names:
        changes["terminate_on_success"] = bool(terminate_on_success)
    if "episode_length" in names:
        changes["episode_length"] = int(max_steps) + 1
    return dataclasses.replace(env_cfg, **changes)
