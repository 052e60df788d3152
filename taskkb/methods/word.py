"""The word-embedding method of the paper, Eq. (1)-(3).

Stage 1, Eq. (1): an action node's vector is the mean of its words' vectors,
``v_n = (1/|n|) * sum_w Enc(w)``.

Stage 2, Eqs. (2)-(3): bottom-up, a control node's vector aggregates its ordered children,
``AGG(h_0..h_{m-1}) = (1/m) * sum_i p(i) * h_i`` with ``p(i) = exp(-i / decay)``, decay 5.

Because AGG is linear, a tree's vector is a weighted sum of its leaves' vectors: the weight of
a leaf is the product, over the nodes on its path, of ``p(i) / m`` (``i`` its position among
``m`` siblings). :func:`leaf_terms` computes those weights with plain Python arithmetic; the
batch is then two weighted sums of rows (:func:`row_sums`: trees of phrases, phrases of
words), with no numpy call per node.

Node kinds, until the typed method gives each its own treatment:

* every control node (Sequence, Fallback, Parallel, unknown controls) aggregates as the
  paper's Sequence does;
* a decorator, and a resolved SubTree reference, pass their single child through (weight 1);
* actions, conditions and unresolved SubTree references are leaves with their words;
* a control node or decorator without children contributes nothing (a zero vector) but still
  counts as a sibling of its parent.

Out-of-vocabulary words are skipped (not counted in ``|n|``) and reported. A leaf none of whose
words is known gets the zero vector: it still counts as a sibling in ``m``, so the structure
is kept and nothing is ever NaN; a tree with no known word at all is the zero vector and is
flagged ``empty``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from typing import TYPE_CHECKING, Literal

from taskkb.methods.base import EmbeddingBatch, TreeLike, root_of
from taskkb.text import DEFAULT_RULE, TextRule
from taskkb.tree import LEAF_KINDS, Kind, Node, Path, parse_path

if TYPE_CHECKING:
    import numpy as np

    from taskkb.encoders.identity import ModelIdentity
    from taskkb.encoders.words import WordVectors

DEFAULT_DECAY = 5.0

TextQuery = Literal["sif", "flat"]
SIF_A = 1e-6  # SIF's a, chosen on btgenbot-dev (docs/embeddings.md, "Free-text queries")
ZIPF_C = 1.0  # the c of p(w) ∝ 1/(rank + c), rank 0-based


def decay_weight(position: int, decay: float = DEFAULT_DECAY) -> float:
    """``p(i) = exp(-i / decay)``, the paper's position decay."""
    return math.exp(-position / decay)


def is_word_leaf(node: Node) -> bool:
    """Nodes whose vector comes from their own words: actions, conditions, and unresolved
    SubTree references."""
    return node.kind.is_leaf_kind or (node.kind is Kind.SUBTREE and not node.children)


def child_factor(parent: Node, position: int, decay: float = DEFAULT_DECAY) -> float:
    """The factor by which child ``position`` of ``parent`` enters the parent's vector."""
    if parent.kind in (Kind.DECORATOR, Kind.SUBTREE):
        return 1.0
    return decay_weight(position, decay) / len(parent.children)


def leaf_terms(
    node: Node, decay: float = DEFAULT_DECAY, rule: TextRule = DEFAULT_RULE
) -> list[tuple[tuple[str, ...], float]]:
    """The tree's vector as a weighted sum of leaf phrases: ``[(words, weight), ...]``.

    The vector of ``node`` equals ``sum(weight * v(words))`` where ``v`` is Eq. (1).
    """
    # On the ingest hot path: is_word_leaf and child_factor inlined, one decay table.
    terms: list[tuple[tuple[str, ...], float]] = []
    stack: list[tuple[Node, float]] = [(node, 1.0)]
    words = rule.words
    try:
        factors = _decay_table(decay)
    except (ZeroDivisionError, OverflowError):  # a degenerate decay: as many as are needed
        factors = ()
    pass_through = _PASS_THROUGH
    while stack:
        current, weight = stack.pop()
        kids = current.children
        if not kids:
            if current.kind in _WORD_LEAF_KINDS:  # actions, conditions, unresolved SubTree
                terms.append((words(current), weight))
            continue
        if current.kind in pass_through:
            stack.append((kids[0], weight))
            continue
        share = weight / len(kids)
        if len(kids) <= len(factors):
            stack.extend([(child, share * f) for child, f in zip(kids, factors, strict=False)])
        else:
            stack.extend([(child, share * math.exp(-i / decay)) for i, child in enumerate(kids)])
    return terms


_WORD_LEAF_KINDS = LEAF_KINDS | {Kind.SUBTREE}  # is_word_leaf for a node without children
_PASS_THROUGH = frozenset({Kind.DECORATOR, Kind.SUBTREE})


ROW_SUMS_BLOCK = 8192  # entries gathered at once by row_sums (bounds its temporary memory)


def row_sums(n_rows: int, rows: Sequence[int] | np.ndarray, cols: Sequence[int] | np.ndarray,
             vals: Sequence[float] | np.ndarray, dense: np.ndarray,
             block: int = ROW_SUMS_BLOCK) -> np.ndarray:
    """``(n_rows, dim)`` float64: row ``r`` is the sum of ``vals[k] * dense[cols[k]]`` over
    the entries ``k`` with ``rows[k] == r`` (``rows`` ascending), i.e. the sparse matrix
    ``(vals, (rows, cols))`` times ``dense``, with numpy alone (importing scipy's sparse
    module took 0.12-0.2 s of every process that embeds).

    A row's entries are added in their order and only with each other, so a tree's vector
    is bit for bit the same whatever else is in its batch. Entries are gathered ``block``
    at a time (whole rows), so the temporary is ``block x dim``, not ``entries x dim``.
    """
    import numpy as np

    out = np.zeros((n_rows, dense.shape[1]), dtype=np.float64)
    if not len(rows):
        return out
    r = np.asarray(rows, dtype=np.int64)
    c = np.asarray(cols, dtype=np.int64)
    v = np.asarray(vals, dtype=np.float64)
    starts = np.flatnonzero(np.concatenate(([True], r[1:] != r[:-1])))
    ends = np.append(starts[1:], len(r))
    g = 0
    while g < len(starts):
        h = max(g + 1, int(np.searchsorted(ends, starts[g] + block, side="right")))
        lo, hi = int(starts[g]), int(ends[h - 1])
        terms = np.asarray(dense[c[lo:hi]], dtype=np.float64) * v[lo:hi, None]
        out[r[starts[g:h]]] = np.add.reduceat(terms, starts[g:h] - lo, axis=0)
        g = h
    return out


@lru_cache(maxsize=8)
def _decay_table(decay: float, size: int = 64) -> tuple[float, ...]:
    """``p(i)`` for the first ``size`` positions (exactly ``math.exp(-i / decay)``)."""
    return tuple(math.exp(-i / decay) for i in range(size))


def phrase_vectors(
    wv: WordVectors, phrases: list[tuple[str, ...]]
) -> tuple[np.ndarray, list[tuple[str, ...]], list[bool]]:
    """Eq. (1) for each phrase at once, ``(P, dim)`` float64, with each phrase's unknown words
    and whether any of its words was known (else its row is zero).

    Each known word weighs ``1/|known words|`` (:func:`row_sums`) in the slice of the model
    those words use; the rows are read in ascending order, which is faster on the default
    model's memory map.
    """
    import numpy as np

    word_ids: dict[int, int] = {}  # model row -> local column, first seen first
    rows: list[int] = []
    cols: list[int] = []
    vals: list[float] = []
    oov: list[tuple[str, ...]] = []
    known_any: list[bool] = []
    # Every distinct word looked up once, in one call (the default model's table answers a
    # batch in one binary search: a call per phrase costs a numpy round each).
    unique = list(dict.fromkeys(w for words in phrases for w in words))
    row_of = dict(zip(unique, wv.indices(unique), strict=True))
    for pid, words in enumerate(phrases):
        idx = [row_of[w] for w in words]
        known = [i for i in idx if i is not None]
        oov.append(tuple(w for w, i in zip(words, idx, strict=True) if i is None))
        known_any.append(bool(known))
        for i in known:
            rows.append(pid)
            cols.append(word_ids.setdefault(i, len(word_ids)))
            vals.append(1.0 / len(known))
    used = np.fromiter(word_ids, dtype=np.int64, count=len(word_ids))
    order = np.argsort(used, kind="stable")
    rank = np.empty(len(used), dtype=np.int64)
    rank[order] = np.arange(len(used))
    word_matrix = (np.asarray(wv.vectors[used[order]], dtype=np.float64) if len(used)
                   else np.zeros((0, wv.dim)))
    local = rank[np.asarray(cols, dtype=np.int64)] if cols else []
    vectors = row_sums(len(phrases), rows, local, vals, word_matrix)
    return vectors.reshape(len(phrases), wv.dim), oov, known_any


@lru_cache(maxsize=8)
def _zipf_norm(size: int, c: float) -> float:
    """``sum_{r < size} 1/(r + c)``: the normaliser of the Zipf estimate of ``p(w)``."""
    import numpy as np

    return float(np.sum(1.0 / (np.arange(size, dtype=np.float64) + c)))


def sif_weight(rank: int, size: int, a: float = SIF_A, c: float = ZIPF_C) -> float:
    """SIF's ``a / (a + p(w))`` (Arora et al. 2017) for the word of frequency rank ``rank``
    (0-based) in a vocabulary of ``size`` words, ``p(w) = (1/(rank + c)) / sum_r 1/(r + c)``
    (Zipf; GloVe 6B's vocabulary is stored most frequent first, so a row is a rank)."""
    p = 1.0 / ((rank + c) * _zipf_norm(size, c))
    return a / (a + p)


def sif_text_vectors(
    wv: WordVectors, texts: Sequence[str], a: float = SIF_A, c: float = ZIPF_C
) -> np.ndarray:
    """Free-text queries, ``(n, dim)`` float64: per text, the SIF-weighted mean of the
    vectors of its known :func:`taskkb.text.query_words` (zeros when none is known)."""
    import numpy as np

    from taskkb.text import query_words

    out = np.zeros((len(texts), wv.dim), dtype=np.float64)
    size = len(wv)
    for t, text in enumerate(texts):
        rows = [i for i in wv.indices(query_words(text)) if i is not None]
        if not rows:
            continue
        weights = np.array([sif_weight(i, size, a, c) for i in rows], dtype=np.float64)
        vecs = np.asarray(wv.vectors[np.asarray(rows, dtype=np.int64)], dtype=np.float64)
        out[t] = weights @ vecs / weights.sum()
    return out


def text_vectors(wv: WordVectors, texts: Sequence[str], text_query: TextQuery) -> np.ndarray:
    """Free text under ``text_query``: ``"sif"`` (:func:`sif_text_vectors`) or ``"flat"``
    (one action node: Eq. (1) over all its words, stop words included), ``(n, dim)``."""
    if text_query == "sif":
        return sif_text_vectors(wv, texts)
    if text_query == "flat":
        from taskkb.text import split_identifier

        return phrase_vectors(wv, [tuple(split_identifier(t)) for t in texts])[0]
    raise ValueError(f"text_query must be 'sif' or 'flat', not {text_query!r}")


def tree_oov(
    tree_phrases: Sequence[set[int]],
    phrase_oov: Sequence[tuple[str, ...]],
    phrase_known: Sequence[bool],
) -> tuple[list[tuple[str, ...]], list[bool]]:
    """Per tree, from its phrases: the unknown words (sorted, unique) and whether no word of
    it was known at all."""
    oov: list[tuple[str, ...]] = []
    empty: list[bool] = []
    for seen in tree_phrases:
        oov.append(tuple(sorted({w for pid in seen for w in phrase_oov[pid]})))
        empty.append(not any(phrase_known[pid] for pid in seen))
    return oov, empty


def path_weight(tree: TreeLike, path: str | Path, decay: float = DEFAULT_DECAY) -> float:
    """The factor by which the sub-tree at ``path`` enters the tree's vector.

    ``h_tree = path_weight * h_sub + (terms of the other leaves)``, so ``1 / path_weight`` is
    the exact ``k`` of the paper's transfer ``h_src - h_src_sub / k + h_tgt_sub / k``.
    """
    node = root_of(tree)
    weight = 1.0
    for i in parse_path(path):
        if i >= len(node.children):
            raise IndexError(f"no child {i} under {node.id!r}")
        weight *= child_factor(node, i, decay)
        node = node.children[i]
    return weight


@dataclass
class WordMethod:
    """Eq. (1)-(3) over a word-vector model.

    Args:
        vectors: the word vectors (default: the model ``model`` names, loaded on first use).
        decay: the ``5`` of ``p(i) = exp(-i/5)``.
        rule: how node words are made.
        model: a word-vector spec (see :func:`taskkb.encoders.load_word_vectors`); ``None`` is
            GloVe 6B 50d.
        text_query: how :meth:`embed_text` embeds free text: ``"sif"`` (default, see
            :func:`sif_text_vectors`) or ``"flat"`` (as one action node). Queries only: tree
            vectors and the model identity do not depend on it.
    """

    vectors: WordVectors | None = None
    decay: float = DEFAULT_DECAY
    rule: TextRule = DEFAULT_RULE
    model: str | None = None
    name: str = "word"
    text_query: TextQuery = "sif"
    _identity: ModelIdentity | None = field(default=None, init=False, repr=False)

    def _wv(self) -> WordVectors:
        if self.vectors is None:
            from taskkb.encoders import load_word_vectors

            self.vectors = load_word_vectors(self.model)
        return self.vectors

    @property
    def identity(self) -> ModelIdentity:
        """The word-vector model's identity (without loading the default model's vocabulary:
        a query by stored id needs no word vectors)."""
        if self.vectors is not None:
            return self.vectors.identity
        if self._identity is None:
            from taskkb.encoders.words import word_model_identity

            self._identity = word_model_identity(self.model)
        return self._identity

    @property
    def dim(self) -> int:
        """The word vectors' dimension."""
        return self.identity.dim

    def embed(self, trees: Sequence[TreeLike]) -> EmbeddingBatch:
        """Embed a batch: one Python pass over the nodes, then weighted sums of rows."""
        import numpy as np

        wv = self._wv()
        phrase_ids: dict[tuple[str, ...], int] = {}
        rows: list[int] = []
        cols: list[int] = []
        vals: list[float] = []
        tree_phrases: list[set[int]] = []
        for t, tree in enumerate(trees):
            seen: set[int] = set()
            for words, weight in leaf_terms(root_of(tree), self.decay, self.rule):
                pid = phrase_ids.setdefault(words, len(phrase_ids))
                rows.append(t)
                cols.append(pid)
                vals.append(weight)
                seen.add(pid)
            tree_phrases.append(seen)

        n = len(trees)
        phrase_vecs, phrase_oov, phrase_known = phrase_vectors(wv, list(phrase_ids))
        vectors = row_sums(n, rows, cols, vals, phrase_vecs).astype(np.float32)
        vectors = vectors.reshape(n, wv.dim)

        oov, empty = tree_oov(tree_phrases, phrase_oov, phrase_known)
        return EmbeddingBatch(self.name, wv.identity, vectors, oov, empty, [() for _ in trees])

    linear = True  # a tree is a weighted sum of its leaves: transfer arithmetic is exact
    parallel = True  # numpy only: safe to run in forked ingest workers

    def path_weight(self, tree: TreeLike, path: str | Path) -> float:
        """The factor of the sub-tree at ``path`` in the tree's vector (see :func:`path_weight`)."""
        return path_weight(tree, path, self.decay)

    def embed_one(self, tree: TreeLike) -> EmbeddingBatch:
        """Embed a single tree (a batch of one)."""
        return self.embed([tree])

    def embed_text(self, texts: Sequence[str]):
        """Free-text queries, ``(n, dim)``, under :attr:`text_query` (see :func:`text_vectors`)."""
        import numpy as np

        return text_vectors(self._wv(), texts, self.text_query).astype(np.float32)

    def phrase_vector(self, words: Sequence[str]):
        """Eq. (1) for one phrase: the mean of its known words' vectors (zeros if none)."""
        return phrase_vectors(self._wv(), [tuple(words)])[0][0]


__all__ = [
    "DEFAULT_DECAY",
    "SIF_A",
    "ZIPF_C",
    "TextQuery",
    "WordMethod",
    "child_factor",
    "decay_weight",
    "is_word_leaf",
    "leaf_terms",
    "path_weight",
    "phrase_vectors",
    "sif_text_vectors",
    "sif_weight",
    "text_vectors",
    "tree_oov",
]
