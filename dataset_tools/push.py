"""``limt-dataset push --dir=DIR --repo_id=ID``: upload a dataset with LeRobot's own ``push_to_hub``.

Everything under DIR is uploaded the way LeRobot does it (``meta/`` including ``meta/limt.json``,
``data/``, ``videos/``), plus LeRobot's dataset card and the ``v3.0`` tag. Failures (no network, no
login, no permission) become one clear line, not a traceback.
"""

from __future__ import annotations

from pathlib import Path

from limt_lerobot.data import (
    VIDEO_BACKEND,
    DatasetToolError,
    quiet_libraries,
    scratch_hf_cache,
    validate_dataset,
)


class PushError(DatasetToolError):
    pass


def _explain(exc: BaseException) -> str:
    name = type(exc).__name__
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else name
    low = (name + " " + text).lower()
    if "offline" in low:
        hint = "the Hub is switched off here (HF_HUB_OFFLINE=1); unset it on a machine with network"
    elif "token" in low or "401" in low or "unauthorized" in low or "login" in low:
        hint = "not logged in to the Hub: run `huggingface-cli login` (or set HF_TOKEN) with a write token"
    elif "403" in low or "forbidden" in low:
        hint = "the token may not write to this repository or organisation"
    elif any(
        k in low
        for k in ("connect", "resolve", "timeout", "timed out", "network", "unreachable", "name or service")
    ):
        hint = "cannot reach huggingface.co: check the network or proxy settings"
    else:
        hint = "see the message above"
    return f"{name}: {text[:300]} ({hint})"


def push_dataset(
    root: str | Path,
    repo_id: str,
    private: bool = False,
    branch: str | None = None,
    tags: list[str] | None = None,
) -> str:
    """Push the dataset at ``root`` to the Hub as ``repo_id``; returns its URL. Raises PushError."""
    root = Path(root).absolute()
    if "/" not in repo_id or repo_id.count("/") != 1 or not all(repo_id.split("/")):
        raise PushError(f"--repo_id must look like 'user/name', got {repo_id!r}")
    validate_dataset(root, require_limt=False)
    quiet_libraries()
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    with scratch_hf_cache(root.parent / f".{root.name}.push_cache"):
        ds = LeRobotDataset(repo_id, root=root, video_backend=VIDEO_BACKEND)
        try:
            ds.push_to_hub(branch=branch, tags=["LeRobot", "limt", *(tags or [])], private=private)
        except Exception as exc:  # noqa: BLE001 - every Hub failure becomes one line
            raise PushError(f"push of {root} to {repo_id} failed: {_explain(exc)}") from exc
    return f"https://huggingface.co/datasets/{repo_id}"
