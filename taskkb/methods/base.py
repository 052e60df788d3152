"""What every embedding method returns, and the protocol it follows."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

from taskkb.tree import Node, Tree

if TYPE_CHECKING:
    import numpy as np

    from taskkb.encoders.identity import ModelIdentity

TreeLike = Tree | Node


def root_of(tree: TreeLike) -> Node:
    """The top node of a tree, or the node itself."""
    return tree.root if isinstance(tree, Tree) else tree


@dataclass(frozen=True)
class EmbeddingBatch:
    """Vectors for a batch of trees, in input order, with what made them.

    Attributes:
        method: the method's name (``"word"``, ``"sentence"``).
        model: identity of the model behind the vectors.
        vectors: ``(n, dim)`` float32 array, one row per input tree.
        oov: per tree, the words the model did not know (sorted, unique).
        empty: per tree, True when no word of it was known (its vector is all zeros).
        notes: per tree, free remarks (e.g. a tick budget hit by the sentence method).
    """

    method: str
    model: ModelIdentity
    vectors: np.ndarray
    oov: list[tuple[str, ...]]
    empty: list[bool]
    notes: list[tuple[str, ...]] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.vectors.shape[0])


class EmbeddingMethod(Protocol):
    """A way of turning behavior trees into vectors."""

    name: str
    linear: bool  # True when a tree's vector is a weighted sum of its leaves' vectors
    # Optional ``parallel = True``: embed() may run in forked ingest workers (no threads,
    # no TensorFlow); see taskkb.ingestion.

    @property
    def identity(self) -> ModelIdentity:
        """The model that makes this method's vectors."""
        ...

    @property
    def dim(self) -> int:
        """Length of the vectors."""
        ...

    def embed(self, trees: Sequence[TreeLike]) -> EmbeddingBatch:
        """Embed a batch of trees (or nodes)."""
        ...

    def embed_text(self, texts: Sequence[str]) -> np.ndarray:
        """Embed free text (a query), ``(n, dim)``."""
        ...
