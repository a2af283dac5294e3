"""The online phase's checkpoints: ``checkpoints/<step>/{pretrained_model, training_state}`` in LeRobot's layout
plus ``training_state/loop_state.json``, renamed into place whole, then the ``last`` link."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path

from limt_lerobot.io import atomic_write_json
from limt_lerobot.online.config import dump_config

LOOP_STATE = "loop_state.json"
CONFIG_FILE = "train_online_config.json"


def checkpoint_complete(ckpt: Path) -> bool:
    """Policy config, weights and the loop state: all a resume needs."""
    return (
        (ckpt / "pretrained_model" / "config.json").is_file()
        and (ckpt / "pretrained_model" / "model.safetensors").is_file()
        and (ckpt / "training_state" / LOOP_STATE).is_file()
    )


def find_last_checkpoint(output_dir: Path) -> Path | None:
    """The newest complete checkpoint of a run: the highest step whose directory is complete (a checkpoint
    is renamed into place whole, so the ``last`` link, updated just after, can only lag behind it)."""
    ckdir = Path(output_dir) / "checkpoints"
    if not ckdir.is_dir():
        return None
    cands = [d for d in ckdir.iterdir() if d.name.isdigit() and not d.is_symlink() and checkpoint_complete(d)]
    return max(cands, key=lambda d: int(d.name)) if cands else None


def read_loop_state(ckpt: Path) -> dict:
    return json.loads((Path(ckpt) / "training_state" / LOOP_STATE).read_text())


def save_checkpoint(
    output_dir: Path,
    step: int,
    policy,
    optimizer,
    preprocessor,
    postprocessor,
    loop_state: dict,
    train_config=None,
    learner=None,
) -> Path:
    """Write ``checkpoints/<step>`` (LeRobot layout + loop_state.json) atomically and point ``last`` at it.
    With ``learner`` its ``save`` writes the policy and training state (``policy`` / ``optimizer`` unused)."""
    from lerobot.common.train_utils import save_training_state

    ckdir = Path(output_dir) / "checkpoints"
    ckdir.mkdir(parents=True, exist_ok=True)
    name = f"{int(step):06d}"
    for stale in ckdir.glob(".tmp-*"):
        with contextlib.suppress(ValueError, ProcessLookupError, PermissionError):
            pid = int(stale.name.rsplit("-", 1)[1])
            if pid != os.getpid():
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    shutil.rmtree(stale, ignore_errors=True)
    tmp = ckdir / f".tmp-{name}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    pm = tmp / "pretrained_model"
    if learner is not None:
        learner.save(tmp, int(step))
    else:
        policy.save_pretrained(pm)
        save_training_state(tmp, int(step), optimizer)
    if preprocessor is not None:
        preprocessor.save_pretrained(pm)
    if postprocessor is not None:
        postprocessor.save_pretrained(pm)
    if train_config is not None:
        dump_config(train_config, pm / CONFIG_FILE)
    atomic_write_json(tmp / "training_state" / LOOP_STATE, loop_state)
    final = ckdir / name
    if final.exists():
        shutil.rmtree(final)
    os.rename(tmp, final)
    link = ckdir / f".last-{os.getpid()}"
    with contextlib.suppress(FileNotFoundError):
        link.unlink()
    link.symlink_to(name)
    os.replace(link, ckdir / "last")
    return final


def prune_checkpoints(output_dir: Path, keep: int) -> None:
    if keep <= 0:
        return
    ckdir = Path(output_dir) / "checkpoints"
    last = (ckdir / "last").resolve()
    steps = sorted((d for d in ckdir.iterdir() if d.name.isdigit() and d.is_dir()), key=lambda d: int(d.name))
    for d in steps[:-keep]:
        if d.resolve() != last:
            shutil.rmtree(d, ignore_errors=True)
