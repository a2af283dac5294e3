"""How the project runs the libraries behind LeRobot's datasets (``datasets``, LeRobot, the Hub client):
quiet, with a scratch arrow cache, and with pyav for video."""

from __future__ import annotations

import contextlib
import logging
import shutil
import sys
import warnings
from pathlib import Path
from typing import Iterator

# Passing it explicitly keeps LeRobot from probing torchcodec (noisy when FFmpeg is absent).
VIDEO_BACKEND = "pyav"


def quiet_libraries(load: bool = True) -> None:
    """Silence per-episode progress bars and chatter of ``datasets``/LeRobot (our own tqdm bar reports).
    ``load=False`` leaves ``datasets`` alone unless it is already imported (its import takes seconds)."""
    if load or "datasets" in sys.modules:
        with contextlib.suppress(Exception):
            import datasets

            datasets.disable_progress_bars()
            datasets.logging.set_verbosity_error()
    for name in ("lerobot", "datasets", "huggingface_hub"):
        logging.getLogger(name).setLevel(logging.WARNING)
    # LeRobot logs a long traceback whenever it probes a torchcodec that cannot load (no system FFmpeg);
    # it then falls back to pyav, which is what these tools use anyway.
    logging.getLogger("lerobot.utils.import_utils").setLevel(logging.ERROR)
    warnings.filterwarnings("ignore", message="Cannot enable progress bars")
    warnings.filterwarnings("ignore", category=FutureWarning)
    warnings.filterwarnings("ignore", category=DeprecationWarning)


@contextlib.contextmanager
def scratch_hf_cache(path: Path) -> Iterator[Path]:
    """Point ``datasets``' arrow cache at ``path`` for the block (LeRobot reads parquet through it, which
    would otherwise leave a copy of the data under ~/.cache), then delete it."""
    quiet_libraries()
    import datasets

    path = Path(path)
    old = datasets.config.HF_DATASETS_CACHE
    datasets.config.HF_DATASETS_CACHE = path
    try:
        yield path
    finally:
        datasets.config.HF_DATASETS_CACHE = old
        shutil.rmtree(path, ignore_errors=True)
