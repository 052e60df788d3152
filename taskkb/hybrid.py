"""Hybrid retrieval: the lexical index and a dense method, fused by a convex combination.

For a query with TF-IDF vector ``q`` and dense vector ``v``, a task with TF-IDF row ``d``
and dense vector ``u`` scores

    score = (1 - alpha) * cos(q, d) + alpha * cos(v, u)

which is exactly the cosine of the two concatenations ``[sqrt(1-alpha) q̂ ; sqrt(alpha) v̂]``,
so the hybrid is itself a vector space (the evaluation uses that form). ``alpha`` differs for
tree queries and text queries; both were chosen on the dev corpora (docs/methods.md has the
sweep). The candidates are the union of each signal's ``pool`` best; every candidate gets
both scores exactly, so a task the lexical side misses can still win on the dense side (a
query with no lexical match gets the dense answers).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np

if TYPE_CHECKING:
    from taskkb.index import VectorIndex
    from taskkb.lexical import LexicalIndex, QueryVector

ALPHA_TREE = 0.03
"""The dense signal's weight for tree queries (FILE, ``--id``)."""
ALPHA_TEXT = 0.001
"""The dense signal's weight for text queries (``--text``)."""
POOL = 100
"""Candidates taken from each signal (at least; ``RERANK_POOL * k`` when larger)."""


class Fused(NamedTuple):
    """One answer of the fusion, with each signal's part."""

    task_id: int
    score: float
    lexical: float
    dense: float


def dense_cosines(index: VectorIndex, vector: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """The cosine of ``vector`` with the stored vectors of ``ids``, in their order (0 for an
    id the index does not hold, and for a zero vector)."""
    ids = np.asarray(ids, dtype=np.int64)
    out = np.zeros(len(ids))
    norm = float(np.linalg.norm(vector))
    held = index.contains(ids)
    if norm == 0 or not held.any():
        return out
    unit = index.unit_vectors(ids[held])
    # Row by row (a product and a sum per row), not a matrix product: BLAS may round a
    # row's dot product differently with the number of rows, and a task's cosine must not
    # depend on which other tasks are candidates.
    products = unit * (np.asarray(vector, dtype=np.float64) / norm)
    out[held] = np.clip(products.sum(axis=1), -1, 1)
    return out


def fuse(
    lexical: LexicalIndex,
    q: QueryVector,
    index: VectorIndex,
    vector: np.ndarray,
    k: int,
    alpha: float,
    *,
    exclude: Iterable[int] = (),
    allow: np.ndarray | None = None,
    pool: int = POOL,
) -> list[Fused]:
    """The ``k`` best tasks by the fused score, best first (ties: lower id first)."""
    exclude = [int(i) for i in exclude]
    want = max(pool, k)
    all_lex = lexical.scores(q)
    lex_ids, lex_best = lexical.top(all_lex, want, exclude=exclude, allow=allow)
    ids, lex, dense, score = _scored(lexical, all_lex, index, vector, alpha, lex_ids)
    if float(np.linalg.norm(vector)) > 0 and len(index) and not _settled(
            score, k, lex_best, want, alpha):
        hits = index.search(np.asarray(vector)[None, :], want, exclude=exclude, allow=allow)[0]
        more = np.array(sorted({*lex_ids.tolist(), *hits.ids.tolist()}), dtype=np.int64)
        if len(more) > len(ids):
            ids, lex, dense, score = _scored(lexical, all_lex, index, vector, alpha, more)
    if not len(ids):
        return []
    order = np.lexsort((ids, -score))[:k]
    return [Fused(int(ids[i]), float(score[i]), float(lex[i]), float(dense[i])) for i in order]


def _scored(lexical: LexicalIndex, all_lex: np.ndarray, index: VectorIndex,
            vector: np.ndarray, alpha: float, candidates: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The candidates (ascending ids) with their lexical, dense and fused scores."""
    # A Python sort of a few hundred ids: np.unique's first call in a process costs 10 ms.
    ids = np.array(sorted(set(np.asarray(candidates).tolist())), dtype=np.int64)
    lex = np.zeros(len(ids))
    if len(lexical.ids) and len(ids):
        rows = np.minimum(np.searchsorted(lexical.ids, ids), len(lexical.ids) - 1)
        hit = lexical.ids[rows] == ids
        lex[hit] = all_lex[rows[hit]]
    dense = dense_cosines(index, vector, ids)
    return ids, lex, dense, (1 - alpha) * lex + alpha * dense


def _settled(score: np.ndarray, k: int, lex_best: np.ndarray, want: int, alpha: float
             ) -> bool:
    """Whether the ``k`` best of the lexical candidates are the ``k`` best of all tasks,
    without the dense search: a task that is not a candidate has a lexical score of at
    most the ``want``-th best (0 when fewer tasks share a term) and a cosine of at most
    1, so a fused score of at most ``(1 - alpha) * floor + alpha``; when the k-th best
    candidate scores above that (the same float operations, which are monotonic), no
    other task can be among the ``k`` best, nor tie with them. With the small dense
    weights of :data:`ALPHA_TREE` and :data:`ALPHA_TEXT` that is most queries."""
    if len(score) < k:
        return False
    floor = float(lex_best[-1]) if len(lex_best) >= want else 0.0
    kth = float(-np.partition(-score, k - 1)[k - 1])
    return kth > (1 - alpha) * floor + alpha * 1.0


def explanation(
    *,
    signals: dict[str, dict[str, Any]],
    shared_terms: list[tuple[str, float]],
    shared_actions: list[str],
    shared_subtrees: list[str],
) -> dict[str, Any]:
    """The ``explain`` field of a result: what query and answer share, and each signal's
    score and rank."""
    return {
        "signals": signals,
        "shared_terms": [{"term": t, "weight": round(w, 6)} for t, w in shared_terms],
        "shared_actions": shared_actions,
        "shared_subtrees": shared_subtrees,
    }
