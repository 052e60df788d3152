"""The JSON forms of answers, tasks and reports, shared by the CLI (``--json``) and the HTTP
server, so that both print the same objects for the same question.

Plain functions over the library's result objects; nothing heavy is imported here (the CLI
imports this module on every ``--json`` call).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import numpy as np

    from taskkb.kb import IngestReport, Result
    from taskkb.methods import EmbeddingBatch
    from taskkb.store import StoredTask, TaskSummary
    from taskkb.tree import Tree

INGEST_KEYS = ("files", "stored", "duplicates", "updated", "rejected", "unresolved")
"""What ``taskkb ingest --json`` prints of an :class:`~taskkb.kb.IngestReport`."""


def result_json(r: Result, explain: bool = False) -> dict[str, Any]:
    """One answer of ``similar`` as ``taskkb similar --json`` prints it."""
    return {"rank": r.rank, "id": r.id, "tree": r.tree, "category": r.category,
            "score": r.score, "angular": r.angular, "magnitude": r.magnitude,
            **({"explain": r.explain} if explain else {})}


def results_json(results: Iterable[Result], explain: bool = False) -> list[dict[str, Any]]:
    """Every answer of ``similar``, best first (``taskkb similar --json``)."""
    return [result_json(r, explain) for r in results]


def table_lines(rows: Sequence[Sequence[str]], header: Sequence[str]) -> list[str]:
    """A plain-text table: columns padded to their widest cell, trailing blanks cut."""
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows, strict=True)]
    return ["  ".join(str(x).ljust(w) for x, w in zip(row, widths, strict=True)).rstrip()
            for row in [header, *rows]]


def results_table(results: Iterable[Result], method: str, measure: str) -> list[str]:
    """The answers of ``similar`` as ``taskkb similar`` prints them: rank, id, tree,
    category, the fused score (hybrid, lexical) or Eq. (4), and Eq. (5) when asked."""
    fused = method in ("hybrid", "lexical") and measure != "magnitude"
    header = ["rank", "id", "tree", "category", "score" if fused else "angular"]
    if measure == "magnitude":
        header.append("magnitude")
    rows = []
    for r in results:
        row = [str(r.rank), str(r.id), r.tree, r.category or "-",
               f"{r.score if fused else r.angular:.4f}"]
        if measure == "magnitude":
            row.append(f"{r.magnitude:.4f}" if r.magnitude is not None else "-")
        rows.append(row)
    return table_lines(rows, header)


def task_json(task: StoredTask, tree: Tree) -> dict[str, Any]:
    """A stored task with its tree (``taskkb show --json``)."""
    return {"id": task.id, "tree": task.tree_id, "source": task.source,
            "category": task.category, "tags": list(task.tags), "meta": task.meta,
            "content_hash": task.content_hash, "nodes": tree.root.size(),
            "root": tree.root.to_dict()}


def summary_json(t: TaskSummary) -> dict[str, Any]:
    """One line of ``taskkb list --json``."""
    return {"id": t.id, "tree": t.tree_id, "category": t.category, "tags": list(t.tags),
            "source": t.source}


def embed_json(tree: Tree, batch: EmbeddingBatch) -> dict[str, Any]:
    """One tree's embedding (``taskkb embed --json``)."""
    import numpy as np

    vector = batch.vectors[0]
    return {"tree": tree.id, "method": batch.method, "model": batch.model.as_dict(),
            "dim": int(vector.shape[0]), "norm": float(np.linalg.norm(vector)),
            "vector": [float(x) for x in vector], "oov": list(batch.oov[0])}


def compare_json(labels: Sequence[str], method: str, angular: np.ndarray,
                 magnitude: np.ndarray) -> dict[str, Any]:
    """Both similarity matrices of trees (``taskkb compare --json``)."""
    return {"trees": list(labels), "method": method, "angular": angular.tolist(),
            "magnitude": magnitude.tolist()}


def ingest_json(report: IngestReport) -> dict[str, Any]:
    """What ``taskkb ingest --json`` prints of an ingest."""
    out = report.as_dict()
    return {k: out[k] for k in INGEST_KEYS}
