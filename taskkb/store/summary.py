"""The light form of a stored task, in a module of its own: the one-shot ``similar --id``
path (:mod:`taskkb.store.lookups`) needs it without the other records' dataclasses, whose
creation costs several milliseconds of a process that lives a fifth of a second."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class TaskSummary:
    """The light form of a stored task: what a result or a listing shows (no tree, no
    source text)."""

    id: int
    tree_id: str
    category: str | None
    source: str
    tags: tuple[str, ...] = ()
