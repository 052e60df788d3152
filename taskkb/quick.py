"""A fast, read-only answer to ``similar --id`` on a SQLite or PostgreSQL knowledge base.

Most of a short query's time is start-up: importing SQLAlchemy alone takes longer than the
search. When the knowledge base is a SQLite file (or a PostgreSQL database named by a plain
``postgresql[+psycopg]://`` URL) whose schema is current and whose index file is up to date,
this module answers through the store's light lookups
(:meth:`taskkb.store.lookups.Lookups.open_sqlite`: the standard library's ``sqlite3``,
read-only; :meth:`~taskkb.store.lookups.Lookups.open_psycopg`: psycopg itself, read-only;
both running the same SQL as the store's :class:`~taskkb.store.Reader`) and the saved
flat index, memory-mapped and scanned with numpy
(:class:`taskkb.index.FlatVectors`: no FAISS import, no copy of the index). In every other
case it returns ``None`` and the caller takes the full path through
:class:`taskkb.kb.KnowledgeBase`, which also repairs the index; so the two paths always
agree (a test compares them).
"""

from __future__ import annotations

import re
import sqlite3
from pathlib import Path
from typing import TYPE_CHECKING, Any

from taskkb.location import (
    db_spec,
    index_dir_of,
    index_file,
    lexical_file,
    server_index_dir,
    sqlite_file,
)
from taskkb.store.lookups import Lookups

if TYPE_CHECKING:
    from collections.abc import Callable

    from taskkb.ranking import Result

SCHEMA_HEAD = "0004"  # taskkb.store.SCHEMA_HEAD (a test keeps the two equal)


def similar_by_id(
    db: str | None, task_id: int, k: int, *, method: str = "word",
    measure: str = "angular", index_kind: str = "flat",
) -> list[Result] | None:
    """The answers of ``KnowledgeBase.similar(task_id, k)``, or None when this path cannot
    give them exactly (not SQLite, schema or index not current, unknown id, ...)."""
    if method not in ("word", "hybrid") or measure not in ("angular", "magnitude"):
        return None
    if index_kind != "flat":
        return None  # an HNSW index needs FAISS: the full path
    spec = db_spec(db)
    if _PLAIN_POSTGRESQL.fullmatch(spec):
        return _on_postgresql(spec, task_id, k, measure, method)
    path = sqlite_file(db)
    if path is None or not path.is_file():
        return None
    return _over(lambda: Lookups.open_sqlite(path), sqlite3.Error, index_dir_of(path),
                 task_id, k, measure, method)


def _over(open_lookups: Callable[[], tuple[Lookups, Any]], error: type[Exception],
          base: Path, task_id: int, k: int, measure: str, method: str
          ) -> list[Result] | None:
    """:func:`_answer` over the connection ``open_lookups`` makes (closed after); None when
    it cannot be opened or a read fails with the driver's ``error`` (the full path reports
    it in one line), or a value does not fit (an id beyond the database's integers)."""
    try:
        lookups, con = open_lookups()
    except error:
        return None
    try:
        return _answer(lookups, base, task_id, k, measure, method)
    except (error, ValueError, OSError, OverflowError):
        return None
    finally:
        con.close()


# A PostgreSQL URL that libpq reads as SQLAlchemy does: psycopg's driver (or the default),
# no query options (SQLAlchemy's and libpq's differ), a host and a database.
_PLAIN_POSTGRESQL = re.compile(r"postgresql(\+psycopg)?://[^?#/\s]+/[^?#/\s]+")


def _on_postgresql(url: str, task_id: int, k: int, measure: str, method: str
                   ) -> list[Result] | None:
    """:func:`similar_by_id` over psycopg (its index files are where the store keeps a
    server database's: :func:`taskkb.location.server_index_dir` of the URL)."""
    try:
        import psycopg
    except ImportError:
        return None
    conninfo = "postgresql://" + url.split("://", 1)[1]
    return _over(lambda: Lookups.open_psycopg(conninfo), psycopg.Error,
                 server_index_dir(url), task_id, k, measure, method)


def _answer(lookups: Lookups, base: Path, task_id: int, k: int, measure: str,
            method: str) -> list[Result] | None:
    import numpy as np

    from taskkb.encoders.words import word_model_identity
    from taskkb.index import FlatVectors
    from taskkb.ranking import Result, rank_hits

    if lookups.schema_version() != SCHEMA_HEAD:
        return None
    revision = lookups.revision()
    identity = word_model_identity(None)
    model_id = lookups.model_id(identity.name, identity.dim, identity.checksum)
    if model_id is None:
        return None
    found = lookups.vector(task_id, "word", model_id)
    if found is None:
        return None  # unknown id or no vector: the full path says which, in one line
    file = index_file(base, "word", identity.name, identity.checksum, "flat")
    if not file.exists():
        return None
    index, manifest = FlatVectors.open(file, populate=method != "hybrid")
    model_key = f"{identity.name}:{identity.dim}:{identity.checksum}"
    if (manifest.revision, manifest.model, manifest.kind) != (revision, model_key, "flat"):
        return None
    vector = np.frombuffer(found, dtype="<f4").astype(np.float32)
    if method == "hybrid":
        return _hybrid(lookups, base, task_id, k, measure, revision, index, vector)
    ranked = rank_hits(index, vector, k, measure, exclude=(task_id,))  # type: ignore[arg-type]
    if not ranked:
        return None
    rows = _rows(lookups, [r[0] for r in ranked])
    if rows is None:
        return None
    return [
        Result(rank, tid, rows[tid][0], rows[tid][1], score, angular, magnitude, rows[tid][2])
        for rank, (tid, score, angular, magnitude) in enumerate(ranked, start=1)
    ]


def _rows(lookups: Lookups, ids: list[int]) -> dict[int, tuple] | None:
    """(tree ID, category, source) of each id; None when one is missing."""
    found = lookups.summaries(ids)
    if len(found) != len(set(ids)):
        return None
    return {i: (t.tree_id, t.category, t.source) for i, t in found.items()}


def _hybrid(lookups: Lookups, base: Path, task_id: int, k: int, measure: str,
            revision: int, index, vector) -> list[Result] | None:
    """``similar(task_id, method="hybrid")`` from the saved lexical (tree profile) and word
    indexes, when both reflect the store's revision."""
    from taskkb import hybrid
    from taskkb.lexical import LexicalIndex
    from taskkb.ranking import RERANK_POOL, fused_results, order_fused
    from taskkb.versions import FIELDS_VERSION

    file = lexical_file(base, "tree", FIELDS_VERSION)
    if not file.exists():
        return None
    lexical = LexicalIndex.load(file)
    if lexical.revision != revision:  # its count was checked when it was caught up
        return None
    q = lexical.task_query(task_id)
    if q is None:
        return None  # not indexed (or its row does not check out): the full path
    pool = k * RERANK_POOL if measure == "magnitude" else k
    fused = hybrid.fuse(lexical, q, index, vector, pool, hybrid.ALPHA_TREE,
                        exclude=(task_id,), pool=max(hybrid.POOL, pool))
    fused = order_fused(fused, k, measure, index, vector)  # type: ignore[arg-type]
    rows = _rows(lookups, [f.task_id for f in fused])
    if rows is None or not fused:
        return None
    return fused_results(fused, rows, "hybrid", measure, index, vector)  # type: ignore[arg-type]
