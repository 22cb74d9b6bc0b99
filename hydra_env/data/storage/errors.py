"""The errors of dataset storage: a bad or missing file, and a folder another process is writing."""

from __future__ import annotations

__all__ = ["DatasetBusyError", "DatasetFileError"]


class DatasetFileError(RuntimeError):
    """A dataset file is missing, corrupt or inconsistent with its index; the message names it."""


class DatasetBusyError(DatasetFileError):
    """Another process holds the dataset folder's write lock (a write is in progress)."""
