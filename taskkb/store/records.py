"""What the store takes and gives back: frozen dataclasses, no SQL."""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from datetime import datetime
from typing import TYPE_CHECKING, Any, Literal, Protocol

from taskkb.store.packing import PackedText
from taskkb.store.summary import TaskSummary as TaskSummary  # re-exported with the others

if TYPE_CHECKING:
    import numpy as np

    from taskkb.tree import Tree

STDIN_SOURCE = "-"
"""The ``source`` of trees read from standard input: never matched for in-place updates."""

Status = Literal["stored", "duplicate", "updated"]


class ModelLike(Protocol):
    """What identifies a model (``taskkb.encoders.identity.ModelIdentity`` is one)."""

    @property
    def name(self) -> str: ...

    @property
    def dim(self) -> int: ...

    @property
    def checksum(self) -> str: ...


@dataclass(frozen=True, slots=True)
class TaskRecord:
    """One tree to store, as the knowledge base computed it.

    Attributes:
        tree_id: the ``<BehaviorTree ID>``.
        source: the file it came from (as given), or ``"-"`` for standard input.
        canonical_json: :meth:`taskkb.tree.Tree.canonical_json`.
        content_hash: :attr:`taskkb.tree.Tree.content_hash`; the same hash is stored once.
        source_xml: the source text as given (``None`` when there is none).
        category, tags, meta: the user's labels and free metadata (JSON-ready).
        packed_json: ``pack(canonical_json)``, when the caller made it already (else the
            store does); it is stored as given, so it must be exactly that.
        packed_source: ``PackedText.of(source_xml)``, likewise; used only when its ``text``
            is the very ``source_xml`` object (else the store packs ``source_xml`` itself).
    """

    tree_id: str
    source: str
    canonical_json: str
    content_hash: str
    source_xml: str | None = None
    category: str | None = None
    tags: tuple[str, ...] = ()
    meta: Mapping[str, Any] = field(default_factory=dict)
    packed_json: bytes | None = None
    packed_source: PackedText | None = None

    @classmethod
    def from_tree(
        cls,
        tree: Tree,
        source: str,
        *,
        source_xml: str | None = None,
        category: str | None = None,
        tags: Iterable[str] = (),
        meta: Mapping[str, Any] | None = None,
    ) -> TaskRecord:
        """The record of a tree read from ``source``."""
        import hashlib

        canonical = tree.canonical_json()  # once: the hash is of this very text
        return cls(
            tree.id,
            source,
            canonical,
            hashlib.sha256(canonical.encode("utf-8")).hexdigest(),
            source_xml,
            category,
            tuple(tags),
            dict(meta or {}),
        )


@dataclass(frozen=True, slots=True)
class AddOutcome:
    """What :meth:`Transaction.add_tasks` did with one record.

    ``status`` is ``"stored"`` (a new row), ``"updated"`` (the row of the same file and tree
    ID got the new content, same id, its old vectors and references dropped) or
    ``"duplicate"`` (this content is already stored as ``task_id``). ``replaced`` is the id of
    the task that the same file and tree ID held before, deleted because the new content was
    stored already and nothing else held the old one (so nothing stale is left).
    """

    status: Status
    task_id: int
    replaced: int | None = None


@dataclass(frozen=True, slots=True)
class StoredTask:
    """A task as stored."""

    id: int
    tree_id: str
    source: str
    category: str | None
    tags: tuple[str, ...]
    meta: dict[str, Any]
    canonical_json: str
    source_xml: str | None
    content_hash: str
    created_at: datetime
    updated_at: datetime

    def tree(self) -> Tree:
        """The tree, parsed back from its canonical JSON."""
        from taskkb.tree import Tree

        return Tree.from_dict(json.loads(self.canonical_json))


@dataclass(frozen=True, slots=True)
class StoredModel:
    """A model that made stored vectors."""

    id: int
    name: str
    dim: int
    checksum: str


@dataclass(frozen=True, slots=True)
class EmbeddingRow:
    """One vector to store for a task (replaces the task's vector of the same method/model)."""

    task_id: int
    method: str
    model_id: int
    vector: np.ndarray


@dataclass(frozen=True, slots=True)
class EmbeddingStats:
    """Aggregates of one (method, model): how many vectors, highest task id, newest ``seq``."""

    count: int
    max_task_id: int
    max_seq: int


@dataclass(frozen=True, slots=True)
class UpgradeResult:
    """Schema revisions before and after :func:`upgrade` (``before`` is None on a new store)."""

    before: str | None
    after: str
