"""The instructions a policy has seen: a dataset's training instructions per task, and overlap with them.

Everything a policy fits on instructions (the front-end's bank, classifier, prototypes and standardisation,
the relabeling texts) comes from the dataset it trains on, through :func:`dataset_instructions`, and is saved in
the policy's config, so that a loaded checkpoint knows what it has seen without the task registry. An evaluation
set that shares an instruction with that bank (after :func:`normalize_instruction`) is not held out:
:func:`check_unseen` refuses it unless asked.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Mapping
from pathlib import Path

from limt_lerobot.data.contract import task_names_of
from limt_lerobot.data.keys import TASK_ID_KEY
from limt_lerobot.data.readers import data_files, read_columns
from limt_lerobot.tasks.instruction_text import normalize_instruction
from limt_lerobot.tasks.registry import task_of_instruction

__all__ = [
    "SeenInstructionsError",
    "bank_texts",
    "check_unseen",
    "dataset_instructions",
    "normalize_instruction",
    "seen_overlap",
]


def seen_overlap(texts: Iterable[str], seen: Iterable[str]) -> list[str]:
    """The ``texts`` that equal one of ``seen`` after normalisation, in order, without repeats."""
    known = {normalize_instruction(t) for t in seen}
    return list(dict.fromkeys(t for t in texts if normalize_instruction(t) in known))


def bank_texts(bank: Mapping[str, Iterable[str]]) -> list[str]:
    """Every instruction of a bank ``{task: [instruction, ...]}``."""
    return [t for texts in bank.values() for t in texts]


class SeenInstructionsError(ValueError):
    """A held-out evaluation set shares instructions with the policy's training instructions."""


def check_unseen(
    instructions: Mapping[str, Iterable[str]], bank: Mapping[str, Iterable[str]], what: str, allow_seen: bool
) -> list[str]:
    """The instructions of an evaluation set (``{task: [instruction, ...]}``) that the policy's training ``bank``
    contains. A ``SeenInstructionsError`` names them (and ``what``: the set) unless ``allow_seen``."""
    overlap = seen_overlap([t for texts in instructions.values() for t in texts], bank_texts(bank))
    if overlap and not allow_seen:
        shown = ", ".join(repr(t) for t in overlap[:6]) + (" ..." if len(overlap) > 6 else "")
        raise SeenInstructionsError(
            f"{what}: {len(overlap)} instruction(s) of this set are in the policy's training instructions "
            f"(after normalising case, spaces and punctuation): {shown}. It is not a held-out set; pass "
            "--allow_seen=true to evaluate on it anyway."
        )
    return overlap


def dataset_instructions(meta) -> dict[str, list[str]]:
    """``{task: [instruction, ...]}`` of a LeRobot dataset (its metadata, with ``tasks`` and ``root``): the task
    strings of ``meta/tasks``, grouped by the task each names. The task of a string is the registry name of its
    frames' ``observation.task_id`` where the dataset stores one, else the registry task of the instruction, else
    the string itself (a dataset-local task). Tasks and instructions keep the dataset's order."""
    tasks = getattr(meta, "tasks", None)
    if tasks is None or len(tasks) == 0:
        return {}
    texts = [str(t) for t in tasks.index]
    index_of = {str(t): int(i) for t, i in zip(tasks.index, tasks["task_index"])}
    root = getattr(meta, "root", None)
    by_id: dict[int, str] = {}
    features = getattr(meta, "features", None) or {}
    if root is not None and TASK_ID_KEY in features and data_files(Path(root)):
        names = task_names_of(Path(root))
        cols = read_columns(Path(root), ["task_index", TASK_ID_KEY])
        pairs = Counter(zip(cols["task_index"].astype(int).tolist(), cols[TASK_ID_KEY].reshape(-1).astype(int)))
        for (tix, tid), _ in sorted(pairs.items(), key=lambda kv: -kv[1]):  # the most frequent id of a string
            if tix not in by_id and 0 <= tid < len(names):
                by_id[tix] = names[tid]
    bank: dict[str, list[str]] = {}
    for text in texts:
        task = by_id.get(index_of[text]) or task_of_instruction(text) or text
        bank.setdefault(task, [])
        if text not in bank[task]:
            bank[task].append(text)
    return bank
