"""Atomic publishing of a dataset directory: it is written at a hidden temporary sibling and renamed into
place once complete, so a reader never finds a half-written dataset at the output path (and a crashed run
leaves only a temporary sibling, which the next run removes once its process is gone)."""

from __future__ import annotations

import contextlib
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from limt_lerobot.data.errors import BadInputError, OutputExistsError


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def temp_sibling(out: Path, tag: str) -> Path:
    """A fresh hidden sibling of ``out`` (``.NAME.TAG-PID``); stale ones of dead processes are removed."""
    out = Path(out).absolute()
    out.parent.mkdir(parents=True, exist_ok=True)
    for stale in out.parent.glob(f".{out.name}.{tag}-*"):
        with contextlib.suppress(ValueError):
            if not pid_alive(int(stale.name.rsplit("-", 1)[1])):
                shutil.rmtree(stale, ignore_errors=True)
    tmp = out.parent / f".{out.name}.{tag}-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    return tmp


def check_output(out: Path, overwrite: bool, src: Path | None = None) -> Path:
    out = Path(out).absolute()
    if src is not None and Path(src).absolute() == out:
        raise BadInputError(f"--out {out} is the source itself; write to another directory")
    if out.exists() and not overwrite:
        raise OutputExistsError(f"{out} already exists; pass --overwrite=true to replace it (it is replaced only "
                                "once the new dataset is complete)")
    if out.exists() and not out.is_dir():
        raise OutputExistsError(f"{out} exists and is not a directory")
    return out


def publish(tmp: Path, out: Path, overwrite: bool) -> None:
    """Move a complete, validated dataset ``tmp`` to ``out`` (replacing it only with ``overwrite``)."""
    out = Path(out).absolute()
    if out.exists():
        if not overwrite:
            raise OutputExistsError(f"{out} appeared while writing; the new dataset is kept at {tmp}")
        trash = temp_sibling(out, "old")
        os.rename(out, trash)
        os.rename(tmp, out)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.rename(tmp, out)


@contextlib.contextmanager
def atomic_dataset(out: Path, overwrite: bool, src: Path | None = None) -> Iterator[Path]:
    """``with atomic_dataset(out, overwrite) as tmp:`` write a dataset at ``tmp`` (not yet existing);
    it is renamed to ``out`` when the block ends without error and removed otherwise."""
    out = check_output(out, overwrite, src)
    tmp = temp_sibling(out, "tmp")
    try:
        yield tmp
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    publish(tmp, out, overwrite)


def default_repo_id(out: Path) -> str:
    return f"local/{Path(out).name}"


@dataclass
class Summary:
    """What a command produced (returned by every tool function, printed by the CLI)."""

    out: str
    episodes: int
    frames: int
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"out": self.out, "episodes": self.episodes, "frames": self.frames, **self.extra}
