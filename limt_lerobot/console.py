"""The ``limt`` console script: :func:`limt_lerobot.cli.main` in a process started with the malloc settings
of :data:`limt_lerobot.runs.phases.MALLOC_SETTINGS`.

glibc reads them only at start, and ``limt experiment`` / ``limt train-online`` run their online phases in
this process, so the script restarts itself once (before anything heavy is imported) when they are missing.
Setting ``GLIBC_TUNABLES`` yourself, even to an empty value, keeps your setting and skips the restart.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from limt_lerobot.runs.phases import with_malloc_settings


def main() -> int:
    env = with_malloc_settings(os.environ)
    if env.get("GLIBC_TUNABLES") != os.environ.get("GLIBC_TUNABLES") and Path(sys.argv[0]).is_file():
        os.execve(sys.executable, [sys.executable, sys.argv[0], *sys.argv[1:]], env)
    from limt_lerobot.cli import main as cli_main

    return cli_main()
