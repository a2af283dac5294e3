"""The errors the dataset tools report to a user (the CLI prints their message, without a traceback)."""

from __future__ import annotations


class DatasetToolError(RuntimeError):
    """A user-facing error: the message says what was wrong, where, and what to do."""


class BadInputError(DatasetToolError):
    """The input (CALVIN files, a source dataset, arguments) is unusable."""


class OutputExistsError(DatasetToolError):
    pass
