"""Instruction sets of an evaluation: the envs' own split, a JSON file of ``{task: [instruction, ...]}``, and the
check that a held-out set shares no instruction with the ones the policy was trained on."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path


def split_instructions(envs) -> dict[str, list[str]] | None:
    """``{task: [instruction, ...]}`` of the instruction split of ``envs`` (a ``rollouts.TaskEnvs``; None: an env
    without splits)."""
    out = {}
    for task, vec in zip(envs.tasks, envs.vecs):
        try:
            out[task] = list(vec.call("split_instructions")[0])
        except (AttributeError, NotImplementedError):
            return None
    return out


def check_held_out(
    actor, envs, instructions: Mapping[str, Sequence[str]] | None, allow_seen: bool
) -> list[str]:
    """The instructions of a held-out evaluation that the actor's policy was trained on (``check_unseen``: a
    ValueError unless ``allow_seen``). The ``train`` split, an env without splits and an actor without a policy
    are not checked."""
    from limt_lerobot.data.instructions import check_unseen
    from limt_lerobot.models.instructions import config_bank

    policy = getattr(actor, "policy", None)
    split = envs.split if instructions is None else "given"
    if policy is None or split in ("train", "env"):
        return []
    texts = instructions if instructions is not None else split_instructions(envs)
    if not texts:
        return []
    what = f"the {split!r} instructions of {', '.join(envs.tasks)}"
    return check_unseen(texts, config_bank(policy.config), what, allow_seen)


def load_instructions(path) -> dict[str, list[str]]:
    """A JSON file of ``{task: [instruction, ...]}`` -> that dict; a clear error names what is wrong where."""
    import json

    from limt_lerobot.tasks.registry import ALL_TASKS

    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"instructions file {path}: {exc}") from None
    if not isinstance(doc, dict) or not doc:
        raise ValueError(f"instructions file {path}: expected an object {{task: [instruction, ...]}}")
    for task, texts in doc.items():
        if task not in ALL_TASKS:
            raise ValueError(
                f"instructions file {path}: unknown task {task!r}; known: {', '.join(ALL_TASKS)}"
            )
        if isinstance(texts, str):
            texts = doc[task] = [texts]
        if (
            not isinstance(texts, list)
            or not texts
            or not all(isinstance(t, str) and t.strip() for t in texts)
        ):
            raise ValueError(
                f"instructions file {path}: {task!r} needs a non-empty list of non-empty strings"
            )
    return doc
