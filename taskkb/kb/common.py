"""What the knowledge base answers with: results, ingest reports, tree helpers."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any

from taskkb.tree import Kind, Node, Tree

if TYPE_CHECKING:

    from taskkb.encoders.identity import ModelIdentity
    from taskkb.ingestion import PreparedTree
    from taskkb.store.packing import PackedText

SEARCH_METHODS = ("hybrid", "lexical", "word", "sentence", "typed")
"""What ``similar`` accepts: the paper's dense methods, the lexical index, or both fused."""
DEFAULT_SEARCH = "hybrid"
DENSE_FOR_HYBRID = "word"
MANIFEST_NAME = "manifest.json"
DEFAULT_BATCH = 1000  # files per transaction, at most, by default
BATCH_BYTES = 1_500_000  # ... and about this much XML: a batch of 100-tree files is short
TYPICAL_FILE_BYTES = 1_300  # the one-tree files the worker threshold was measured on
LOOKAHEAD_FILES = 4_096  # files an ingest holds to size its batches and workers
MAX_RESOLVE_ROUNDS = 16
COLLECT_EVERY = 16  # batches between two young garbage collections during an ingest


@dataclass
class IngestReport:
    """What an ingest did (see ``taskkb ingest --json``)."""

    files: int = 0
    stored: int = 0
    duplicates: int = 0
    updated: int = 0
    rejected: list[dict[str, str]] = field(default_factory=list)
    unresolved: list[str] = field(default_factory=list)
    reembedded: int = 0
    removed: int = 0

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary."""
        return asdict(self)


@dataclass
class _Pending:
    """A tree read in this batch, on its way to the store."""

    prepared: PreparedTree
    models: Mapping[str, ModelIdentity]  # the model of each of ``prepared``'s vectors
    source: str
    source_xml: str | None
    packed_source: PackedText | None  # source_xml as the store keeps it
    category: str | None
    tags: tuple[str, ...]
    meta: dict[str, Any]


def unresolved_ids(tree: Tree) -> set[str]:
    """IDs of the tree's ``SubTree`` leaves that no definition was linked to."""
    return {n.id for _, n in tree.walk() if n.kind is Kind.SUBTREE and not n.children}


def subtree_ids(tree: Tree) -> set[str]:
    """IDs of every ``SubTree`` reference in the tree, linked or not."""
    return {n.id for _, n in tree.walk() if n.kind is Kind.SUBTREE}


def unlink(node: Node, ids: set[str]) -> Node:
    """The node with the ``SubTree`` references to ``ids`` turned back into leaves."""
    if node.kind is Kind.SUBTREE and node.id in ids:
        return node.with_children(())
    if not node.children:
        return node
    kids = tuple(unlink(c, ids) for c in node.children)
    if all(a is b for a, b in zip(kids, node.children, strict=True)):
        return node
    return node.with_children(kids)


