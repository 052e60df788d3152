"""The sentence-embedding method of the paper, Algorithm 2.

Run the tree (actions and conditions succeed unless an outcome map says otherwise), collect
the executed Action nodes in tick order, join their phrases into one sentence and encode it
with a sentence encoder (default: the Universal Sentence Encoder, multilingual v3).

A tree that executes no action has no sentence: its vector is all zeros and it is flagged
``empty`` (never NaN). The method keeps no structure beyond the order of execution, as the
paper says.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

from taskkb.methods.base import EmbeddingBatch, TreeLike, root_of
from taskkb.text import DEFAULT_RULE, TextRule

if TYPE_CHECKING:
    from taskkb.encoders import SentenceEncoder
    from taskkb.encoders.identity import ModelIdentity


@dataclass
class SentenceMethod:
    """Alg. 2 over a sentence encoder.

    Args:
        encoder: the sentence encoder (default: USE multilingual v3, loaded on first use).
        rule: how an action's phrase is made.
        outcomes: per-leaf outcomes for the run (see :func:`taskkb.ticking.run`).
        separator: what joins the phrases ("pick knife cut cucumber ...").
        include_conditions: also put executed conditions into the sentence (the paper: no).
        max_leaf_ticks: the run's bound; a tree that loops forever (``KeepRunningUntilFailure``
            over succeeding actions) stops there and its sentence is marked as cut.
    """

    encoder: SentenceEncoder | None = None
    rule: TextRule = DEFAULT_RULE
    outcomes: Mapping[str, bool | Sequence[bool]] | None = None
    separator: str = " "
    include_conditions: bool = False
    max_leaf_ticks: int = 1000
    name: str = "sentence"

    def _enc(self) -> SentenceEncoder:
        if self.encoder is None:
            from taskkb.encoders import load_sentence_encoder

            self.encoder = load_sentence_encoder()
        return self.encoder

    @property
    def identity(self) -> ModelIdentity:
        """The sentence encoder's identity."""
        return self._enc().identity

    @property
    def dim(self) -> int:
        """The sentence encoder's dimension."""
        return self._enc().dim

    def sentence(self, tree: TreeLike) -> tuple[str, tuple[str, ...]]:
        """The sentence Alg. 2 builds for a tree, and remarks on the run."""
        from taskkb.ticking import run
        from taskkb.tree import Kind

        root = root_of(tree)
        execution = run(root, self.outcomes, max_leaf_ticks=self.max_leaf_ticks)
        phrases = []
        for path in execution.executed:
            node = root
            for i in path:
                node = node.children[i]
            if node.kind is Kind.ACTION or (
                self.include_conditions and node.kind is Kind.CONDITION
            ):
                phrase = self.rule.phrase(node)
                if phrase:
                    phrases.append(phrase)
        notes = ("tick budget reached; sentence cut",) if execution.truncated else ()
        return self.separator.join(phrases), notes

    linear = False  # no vector arithmetic holds: transfer embeds the replaced tree instead

    def embed_text(self, texts: Sequence[str]):
        """Free text encoded as a sentence, ``(n, dim)``."""
        return self._enc().encode(list(texts))

    def embed(self, trees: Sequence[TreeLike]) -> EmbeddingBatch:
        """Embed a batch: one encoder call for all non-empty sentences."""
        import numpy as np

        enc = self._enc()
        built = [self.sentence(t) for t in trees]
        vectors = np.zeros((len(built), enc.dim), dtype=np.float32)
        todo = [i for i, (s, _) in enumerate(built) if s]
        if todo:
            vectors[todo] = enc.encode([built[i][0] for i in todo])
        empty = [not s for s, _ in built]
        return EmbeddingBatch(
            self.name, enc.identity, vectors, [() for _ in built], empty, [n for _, n in built]
        )
