"""A fast, read-only answer to ``similar --id`` on a SQLite knowledge base.

Most of a short query's time is start-up: importing SQLAlchemy alone takes longer than the
search. When the knowledge base is a SQLite file whose schema is current and whose index
file is up to date, this module answers with the standard library's ``sqlite3`` (read-only)
and the saved flat index, memory-mapped and scanned with numpy
(:class:`taskkb.index.FlatVectors`: no FAISS import, no copy of the index). In every other
case it returns ``None`` and the caller takes the full path through
:class:`taskkb.kb.KnowledgeBase`, which also repairs the index; so the two paths always
agree (a test compares them).
"""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import TYPE_CHECKING

from taskkb.location import index_dir_of, index_file, lexical_file, sqlite_file

if TYPE_CHECKING:
    from taskkb.kb import Result

SCHEMA_HEAD = "0002"  # taskkb.store.SCHEMA_HEAD (a test keeps the two equal)


def similar_by_id(
    db: str | None, task_id: int, k: int, *, method: str = "word",
    measure: str = "angular", index_kind: str = "flat",
) -> list[Result] | None:
    """The answers of ``KnowledgeBase.similar(task_id, k)``, or None when this path cannot
    give them exactly (not SQLite, schema or index not current, unknown id, ...)."""
    if method not in ("word", "hybrid") or measure not in ("angular", "magnitude"):
        return None
    path = sqlite_file(db)
    if path is None or not path.is_file():
        return None
    try:
        con = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=1.0)
    except sqlite3.Error:
        return None
    try:
        return _answer(con, path, task_id, k, measure, index_kind, method)
    except (sqlite3.Error, ValueError, OSError):
        return None
    finally:
        con.close()


def _answer(con: sqlite3.Connection, path: Path, task_id: int, k: int, measure: str,
            index_kind: str, method: str) -> list[Result] | None:
    import numpy as np

    from taskkb.encoders.words import word_model_identity
    from taskkb.index import FlatVectors
    from taskkb.kb import Result, rank_hits

    version = con.execute("SELECT version_num FROM alembic_version").fetchone()
    if version is None or version[0] != SCHEMA_HEAD:
        return None
    (revision,) = con.execute("SELECT revision FROM meta WHERE id = 1").fetchone()
    identity = word_model_identity(None)
    row = con.execute("SELECT id FROM models WHERE name = ? AND dim = ? AND checksum = ?",
                      (identity.name, identity.dim, identity.checksum)).fetchone()
    if row is None:
        return None
    model_id = row[0]
    found = con.execute("SELECT vector FROM embeddings WHERE task_id = ? AND method = ? AND "
                        "model_id = ?", (task_id, "word", model_id)).fetchone()
    if found is None:
        return None  # unknown id or no vector: the full path says which, in one line
    if index_kind != "flat":
        return None  # an HNSW index needs FAISS: the full path
    file = index_file(index_dir_of(path), "word", identity.name, identity.checksum, index_kind)
    if not file.exists():
        return None
    index, manifest = FlatVectors.open(file)
    model_key = f"{identity.name}:{identity.dim}:{identity.checksum}"
    if (manifest.revision, manifest.model, manifest.kind) != (revision, model_key, index_kind):
        return None
    vector = np.frombuffer(found[0], dtype="<f4").astype(np.float32)
    if method == "hybrid":
        return _hybrid(con, path, task_id, k, measure, revision, index, vector)
    ranked = rank_hits(index, vector, k, measure, exclude=(task_id,))  # type: ignore[arg-type]
    if not ranked:
        return None
    rows = _rows(con, [r[0] for r in ranked])
    if rows is None:
        return None
    return [
        Result(rank, tid, rows[tid][0], rows[tid][1], score, angular, magnitude, rows[tid][2])
        for rank, (tid, score, angular, magnitude) in enumerate(ranked, start=1)
    ]


def _rows(con: sqlite3.Connection, ids: list[int]) -> dict[int, tuple] | None:
    """(tree ID, category, source) of each id; None when one is missing."""
    if not ids:
        return {}
    marks = ",".join("?" * len(ids))
    rows = {r[0]: r[1:] for r in con.execute(
        f"SELECT id, tree_id, category, source FROM tasks WHERE id IN ({marks})", ids)}
    return rows if len(rows) == len(ids) else None


def _hybrid(con: sqlite3.Connection, path: Path, task_id: int, k: int, measure: str,
            revision: int, index, vector) -> list[Result] | None:
    """``similar(task_id, method="hybrid")`` from the saved lexical (tree profile) and word
    indexes, when both reflect the store's revision."""
    import json

    from taskkb import hybrid
    from taskkb.fields import FIELDS_VERSION, stored_terms
    from taskkb.kb.common import RERANK_POOL
    from taskkb.kb.queries import fused_results, order_fused
    from taskkb.lexical import LexicalIndex
    from taskkb.store.packing import unpack

    file = lexical_file(index_dir_of(path), "tree", FIELDS_VERSION)
    if not file.exists():
        return None
    lexical = LexicalIndex.load(file)
    if lexical.revision != revision:  # its count was checked when it was caught up
        return None
    row = con.execute("SELECT t.tree_id, t.tree_json, s.data, t.meta FROM tasks AS t "
                      "LEFT JOIN sources AS s ON s.id = t.source_id WHERE t.id = ?",
                      (task_id,)).fetchone()
    if row is None:
        return None
    is_main = bool(json.loads(row[3] or "{}").get("main", False))
    source = None if row[2] is None else unpack(row[2])
    q = lexical.query(stored_terms(row[0], unpack(row[1]), source, is_main, "tree"))
    pool = k * RERANK_POOL if measure == "magnitude" else k
    fused = hybrid.fuse(lexical, q, index, vector, pool, hybrid.ALPHA_TREE,
                        exclude=(task_id,), pool=max(hybrid.POOL, pool))
    fused = order_fused(fused, k, measure, index, vector)  # type: ignore[arg-type]
    rows = _rows(con, [f.task_id for f in fused])
    if rows is None or not fused:
        return None
    return fused_results(fused, rows, "hybrid", measure, index, vector)  # type: ignore[arg-type]
