"""Files written whole or not at all: the content goes to a hidden sibling, which a rename puts in place, so a
reader (or a rerun after a crash) finds the old file or the new one, never half of one."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any


def json_default(x: Any):
    """``json.dumps``' fallback for the numpy scalars and arrays and the paths the project's records hold."""
    import numpy as np  # here, so that writing a file needs no numpy

    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.floating,)):
        return float(x)
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, Path):
        return str(x)
    raise TypeError(f"not JSON serialisable: {type(x)}")


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` (its directory created if needed) through ``.NAME.PID.tmp`` and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    """``obj`` as JSON (numpy values and paths as ``json_default`` turns them), one trailing newline."""
    atomic_write_text(path, json.dumps(obj, indent=indent, default=json_default) + "\n")
