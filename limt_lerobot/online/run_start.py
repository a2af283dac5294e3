"""Where a ``limt train-online`` run starts: its config checked, a fresh run or the last complete checkpoint
in ``--output_dir`` (``--resume``), and the policy config it trains, with the online settings applied."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from limt_lerobot.online.checkpoints import CONFIG_FILE, find_last_checkpoint
from limt_lerobot.online.config import Resolved, TrainOnlineConfig, dump_config, log, parser, resolve

BUFFER_DIR = "online_buffer"


@dataclass
class RunStart:
    """``out``: the run's directory; ``checkpoint``: its last complete checkpoint (None: a fresh run);
    ``policy_cfg`` / ``policy_path``: the policy to load; ``res``: the run's resolved settings; ``in_memory``:
    the sampler holds the data in memory (the policy config asked for ``cache_dataset``)."""

    out: Path
    checkpoint: Path | None
    policy_cfg: Any
    policy_path: Path
    res: Resolved
    in_memory: bool


def find_run_start(cfg: TrainOnlineConfig) -> RunStart:
    """Check ``cfg``, find where the run starts (a fresh run or the last complete checkpoint), resolve its
    settings into the policy config and write the run's config file."""
    from limt_lerobot.factory import ensure_plugins, load_policy_config

    ensure_plugins()
    if cfg.env is None:
        raise ValueError(
            "train-online needs an env: --env.type=limt_playtable (or another registered EnvConfig)"
        )
    if not cfg.dataset.root:
        raise ValueError(
            "train-online needs the offline (filtered) dataset: --dataset.root=DIR "
            "(make it with `limt-dataset filter`)"
        )
    if cfg.output_dir is None:
        cfg.output_dir = Path("outputs/train_online") / time.strftime("%Y-%m-%d/%H-%M-%S")
    out = Path(cfg.output_dir).absolute()

    ckpt = find_last_checkpoint(out)
    if ckpt is not None and not cfg.resume:
        raise FileExistsError(
            f"{out} already holds a train-online run (checkpoint {ckpt.name}); pass --resume "
            "true to continue it or choose another --output_dir"
        )
    if ckpt is None and any((out / BUFFER_DIR / "chunks").glob("[0-9]*")):
        raise FileExistsError(
            f"{out / BUFFER_DIR} holds rollouts but {out}/checkpoints no complete checkpoint: "
            "they belong to another run; choose another --output_dir (or remove that folder)"
        )
    if ckpt is None and cfg.resume:
        log.warning("--resume: no complete checkpoint in %s; starting from --policy.path", out)
    if ckpt is not None:
        overrides = (parser.get_cli_overrides("policy") or []) if parser is not None else []
        policy_path = ckpt / "pretrained_model"
        policy_cfg = load_policy_config(policy_path, overrides)
    else:
        if cfg.policy is None or not getattr(cfg.policy, "pretrained_path", None):
            raise ValueError(
                "train-online fine-tunes a pretrained policy: pass --policy.path=CHECKPOINT/pretrained_model"
            )
        policy_cfg, policy_path = cfg.policy, Path(cfg.policy.pretrained_path)
    res = resolve(cfg, policy_cfg)
    if ckpt is not None:
        check_same_loop(cfg, out / CONFIG_FILE)
    if hasattr(policy_cfg, "online"):
        policy_cfg.online = True
    in_memory = bool(getattr(policy_cfg, "cache_dataset", False))
    if in_memory:
        # the sampler holds the offline data and the buffer's chunks in memory and builds the windows itself
        policy_cfg.cache_dataset = False
    out.mkdir(parents=True, exist_ok=True)
    dump_config(cfg, out / CONFIG_FILE)
    return RunStart(out, ckpt, policy_cfg, policy_path, res, in_memory)


# what a resumed run must keep: the rollouts in its buffer and the mixture they are drawn in are the run's so
# far (``epochs`` and the updates per epoch may change)
LOOP_FIELDS = ("n_rollout", "episode_steps", "batch_size", "n_max", "p_max", "seed")


def check_same_loop(cfg: TrainOnlineConfig, saved: Path) -> None:
    """A resumed run takes the loop settings it was started with; other values on the command line are an
    error that names them (the checkpoint holds the policy, the run's config file the loop)."""
    try:
        before = json.loads(saved.read_text())
    except (OSError, ValueError):
        return  # a run started before the config file was written: nothing to compare with
    differ = {
        k: (before[k], getattr(cfg, k)) for k in LOOP_FIELDS if k in before and before[k] != getattr(cfg, k)
    }
    if differ:
        was = ", ".join(f"--{k}={a}" for k, (a, _) in differ.items())
        now = ", ".join(f"{k}={b}" for k, (_, b) in differ.items())
        raise ValueError(
            f"{saved.parent} was started with {was}; this --resume asks for {now}. Resume with the run's own "
            "settings, or start another --output_dir"
        )
