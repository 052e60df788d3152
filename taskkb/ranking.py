"""Answers from index hits: the :class:`Result` of a query, the best ``k`` by a measure,
and fused answers as results.

Shared by the knowledge base (:mod:`taskkb.kb.queries`) and the one-shot path of
:mod:`taskkb.quick`, which imports this module without the knowledge base's.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    import numpy as np

    from taskkb.hybrid import Fused
    from taskkb.index import VectorIndex

Measure = Literal["angular", "magnitude"]

RERANK_POOL = 5
"""How many angular neighbours the magnitude measure re-ranks, per answer wanted."""


@dataclass(frozen=True)
class Result:
    """One answer of :meth:`KnowledgeBase.similar`.

    ``score`` is the measure asked for: angular similarity (Eq. 4) by default, magnitude
    similarity (Eq. 5) with ``measure="magnitude"``; for ``method="hybrid"`` the fused score
    (:mod:`taskkb.hybrid`), for ``"lexical"`` the TF-IDF cosine. ``angular`` and
    ``magnitude`` are the dense method's (``magnitude`` is None for ``"lexical"``, which has
    no dense vector). ``explain`` (with ``explain=True``) says why the task came back: the
    terms, actions and sub-trees query and task share, and each signal's score and rank.
    """

    rank: int
    id: int
    tree: str
    category: str | None
    score: float
    angular: float
    magnitude: float | None
    source: str
    explain: dict[str, Any] | None = None

    @property
    def name(self) -> str:
        """The task's name: its tree ID."""
        return self.tree

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: ``rank, id, tree, category, score`` (and the rest)."""
        return asdict(self)


def _magnitudes(ids: Sequence[int], index: VectorIndex | None, vector: np.ndarray | None
                ) -> dict[int, float | None]:
    """Eq. (5) of the dense vectors of ``ids`` against the query's (None without one)."""
    import numpy as np

    from taskkb.similarity import magnitude_from_norms

    if index is None or vector is None:
        return dict.fromkeys(ids)
    norms = index.norm_of(np.array(ids, dtype=np.int64))
    magnitude = magnitude_from_norms(norms, float(np.linalg.norm(vector)))
    return dict(zip(ids, magnitude.tolist(), strict=True))


def order_fused(fused: list[Fused], k: int, measure: Measure, index: VectorIndex | None,
                vector: np.ndarray | None) -> list[Fused]:
    """The best ``k`` of a fused pool: as ranked, or re-ranked by Eq. (5) (ties: as
    ranked)."""
    if measure == "magnitude":
        magnitude = _magnitudes([f.task_id for f in fused], index, vector)
        order = sorted(range(len(fused)),
                       key=lambda i: (-(magnitude[fused[i].task_id] or 0.0), i))
        fused = [fused[i] for i in order]
    return fused[:k]


def fused_results(fused: list[Fused], rows: Mapping[int, tuple[str, str | None, str]],
                  method: str, measure: Measure, index: VectorIndex | None,
                  vector: np.ndarray | None) -> list[Result]:
    """Results of fused answers; ``rows`` gives each task's (tree ID, category, source); a
    task missing there (removed since) is left out."""
    import numpy as np

    from taskkb.similarity import angular_from_cosine

    magnitude = _magnitudes([f.task_id for f in fused], index, vector)
    angular = angular_from_cosine(np.array(  # Eq. (4) of all at once (the same values)
        [f.dense if method == "hybrid" else f.lexical for f in fused], dtype=np.float64)
    ).tolist()
    results = []
    for f, ang in zip(fused, angular, strict=True):
        row = rows.get(f.task_id)
        if row is None:
            continue  # removed by another process since the index was caught up
        score = magnitude[f.task_id] if measure == "magnitude" else f.score
        results.append(Result(len(results) + 1, f.task_id, row[0], row[1], float(score),
                              float(ang), magnitude[f.task_id], row[2]))
    return results


def rank_hits(
    index: VectorIndex,
    vector: np.ndarray,
    k: int,
    measure: Measure,
    *,
    exclude: Iterable[int] = (),
    allow: np.ndarray | None = None,
) -> list[tuple[int, float, float, float]]:
    """``(task id, score, angular, magnitude)`` of the best ``k`` by a measure (see
    :meth:`KnowledgeBase.similar` for how magnitude re-ranks the angular neighbours)."""
    import numpy as np

    from taskkb.similarity import angular_from_cosine, magnitude_from_norms

    pool = k * RERANK_POOL if measure == "magnitude" else k
    hits = index.search(vector[None, :], pool, exclude=exclude, allow=allow)[0]
    magnitude = magnitude_from_norms(index.norm_of(hits.ids), float(np.linalg.norm(vector)))
    angular = angular_from_cosine(hits.cosine)
    order = np.arange(len(hits.ids))
    if measure == "magnitude":
        order = np.lexsort((-angular, -magnitude))[:k]
    return [
        (int(hits.ids[i]),
         float(magnitude[i] if measure == "magnitude" else angular[i]),
         float(angular[i]), float(magnitude[i]))
        for i in order
    ]
