"""The errors a user can cause. The CLI prints each as one line and exits non-zero."""

from __future__ import annotations


class TaskKBError(Exception):
    """Base of every error that is the user's input, not a bug: printed as one line."""


class FormatError(TaskKBError):
    """A file that cannot be read as a behavior tree: names the file, the line and why."""

    def __init__(self, reason: str, source: str | None = None, line: int | None = None) -> None:
        self.reason = reason
        self.source = source
        self.line = line
        super().__init__(str(self))

    def __str__(self) -> str:
        where = self.source or "<input>"
        if self.line is not None:
            where = f"{where}:{self.line}"
        return f"{where}: {self.reason}"


class ModelError(TaskKBError):
    """A word-vector or sentence-encoder model that cannot be found or loaded."""
