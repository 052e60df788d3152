"""The light form of a stored task, in a module of its own: the one-shot ``similar --id``
path (:mod:`taskkb.store.lookups`) needs it without the other records' dataclasses, whose
creation costs several milliseconds of a process that lives a fifth of a second."""

from __future__ import annotations

from dataclasses import dataclass

MAX_TASK_ID = 2**63 - 1
"""The largest id a task can have (SQLite's largest integer): a larger one names no task,
and the CLI and the server refuse it as such rather than pass it to the driver."""


def max_task_id(dialect: str) -> int:
    """The largest id a task can have in a database of ``dialect``: 32-bit on PostgreSQL
    (``SERIAL``), 64-bit on SQLite."""
    return 2**31 - 1 if dialect == "postgresql" else MAX_TASK_ID


@dataclass(frozen=True, slots=True)
class TaskSummary:
    """The light form of a stored task: what a result or a listing shows (no tree, no
    source text)."""

    id: int
    tree_id: str
    category: str | None
    source: str
    tags: tuple[str, ...] = ()
