"""Instruction strings compared as text: one normal form for the registry's lookups, CALVIN's directives and the
check that a held-out set is held out."""

from __future__ import annotations

import re
import string

_PUNCTUATION = str.maketrans({c: " " for c in string.punctuation})


def normalize_instruction(text: str) -> str:
    """Case, punctuation and runs of spaces removed: "Open  the drawer." and "open the drawer" are one text."""
    return re.sub(r"\s+", " ", str(text).lower().translate(_PUNCTUATION)).strip()
