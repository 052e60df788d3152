"""The reads a query's answer needs, written once for two kinds of connection.

A query by id needs a handful of small reads: the store's revision and schema, the word
model's row, the task's vector, its terms' row, and what each answer prints. They are kept
here as SQL text with named parameters (``:name``), run through one :class:`Lookups` over

- the **full** form: the store's SQLAlchemy connection (:class:`taskkb.store.Reader` has
  one, as ``reader.lookups``), the driver's own paramstyle, no statement compilation;
- the **light** form: a read-only standard-library ``sqlite3`` connection
  (:meth:`Lookups.open_sqlite`), or a read-only ``psycopg`` one on PostgreSQL
  (:meth:`Lookups.open_psycopg`), for a one-shot ``taskkb similar --id`` that should not
  pay SQLAlchemy's import (:mod:`taskkb.quick`).

Both return the same values: JSON columns are decoded here whether the driver decodes them
(psycopg) or not (sqlite3). This module imports neither SQLAlchemy nor numpy.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from taskkb.store.packing import unpack
from taskkb.store.summary import TaskSummary

Run = Callable[[str, Mapping[str, Any]], list[tuple]]
"""Runs one statement (SQL with ``:name`` parameters) and returns its rows as tuples."""

SCHEMA_VERSION = "SELECT version_num FROM alembic_version"
REVISION = "SELECT revision FROM meta WHERE id = 1"
ANY_TASK = "SELECT 1 FROM tasks LIMIT 1"
MODEL_ID = "SELECT id FROM models WHERE name = :name AND dim = :dim AND checksum = :checksum"
VECTOR = ("SELECT vector FROM embeddings "
          "WHERE task_id = :task_id AND method = :method AND model_id = :model_id")
VECTOR_PAGE = ("SELECT task_id, vector FROM embeddings "
               "WHERE method = :method AND model_id = :model_id AND task_id > :after{since} "
               "ORDER BY task_id LIMIT :limit")
TERMS_ROW = ("SELECT t.tree_id, t.tree_json, s.data, t.meta FROM tasks AS t "
             "LEFT JOIN sources AS s ON s.id = t.source_id WHERE t.id = :task_id")
_SUMMARIES = "SELECT id, tree_id, category, source, tags FROM tasks WHERE id IN ({marks})"

CHUNK = 500
"""Ids per ``IN (...)`` list: far below SQLite's and PostgreSQL's parameter limits."""


@dataclass(frozen=True, slots=True)
class TermsRow:
    """What a task's lexical terms are read from (see :func:`taskkb.fields.stored_terms`)."""

    tree_id: str
    canonical_json: str
    source_xml: str | None
    is_main: bool


def _json(value: Any) -> Any:
    """A JSON column's value: decoded by psycopg already, a string from sqlite3."""
    if value == "[]":  # most tasks' tags: no parse
        return []
    return json.loads(value) if isinstance(value, str | bytes) else value


_NAMED = re.compile(r"(?<!:):(\w+)")


def _pyformat(sql: str) -> str:
    """``:name`` parameters written as ``%(name)s`` (psycopg's paramstyle)."""
    return _NAMED.sub(r"%(\1)s", sql.replace("%", "%%"))


def _cursor_run(dbapi: Any, translate: Callable[[str], str]) -> Run:
    """A :data:`Run` on a DB-API connection's own cursors, each statement's SQL translated
    to the driver's paramstyle once."""
    cache: dict[str, str] = {}

    def run(sql: str, params: Mapping[str, Any]) -> list[tuple]:
        text = cache.get(sql)
        if text is None:
            text = cache[sql] = translate(sql)
        cur = dbapi.cursor()
        try:
            cur.execute(text, dict(params))
            return [tuple(r) for r in cur.fetchall()]
        finally:
            cur.close()

    return run


class Lookups:
    """The small reads of a query, over one connection (see the module's docstring)."""

    def __init__(self, run: Run) -> None:
        self._run = run

    @classmethod
    def over(cls, conn: Any) -> Lookups:
        """The full form: over a SQLAlchemy ``Connection`` (inside its transaction)."""
        style = conn.dialect.paramstyle
        if style in ("named", "qmark", "numeric", "pyformat"):
            # The driver's own cursor on the connection, inside its transaction: a small
            # read costs a tenth of one through SQLAlchemy's result machinery. Its errors
            # are raised as SQLAlchemy's, as every other read's are.
            import sqlalchemy as sa

            error = conn.dialect.loaded_dbapi.Error
            # sqlite3 takes :name whatever it says; psycopg wants %(name)s.
            translate = _pyformat if style == "pyformat" else str
            driver_run = _cursor_run(conn.connection.dbapi_connection, translate)

            def run(sql: str, params: Mapping[str, Any]) -> list[tuple]:
                try:
                    return driver_run(sql, params)
                except error as exc:
                    raise sa.exc.DBAPIError.instance(translate(sql), params, exc,
                                                     error) from exc
        else:
            import sqlalchemy as sa

            def run(sql: str, params: Mapping[str, Any]) -> list[tuple]:
                return [tuple(r) for r in conn.execute(sa.text(sql), dict(params))]
        return cls(run)

    @classmethod
    def open_sqlite(cls, path: Path, timeout: float = 1.0) -> tuple[Lookups, Any]:
        """The light form: a read-only ``sqlite3`` connection to ``path`` and its lookups
        (close the connection when done). Raises ``sqlite3.Error``."""
        import sqlite3

        # A URI with the path percent-quoted: a '#', '?' or '%' in it would otherwise end
        # the path there (and SQLite open another file, read-write).
        uri = Path(path).absolute().as_uri() + "?mode=ro"
        con = sqlite3.connect(uri, uri=True, timeout=timeout)
        # One read transaction for every lookup: what a query reads comes from one
        # snapshot, as the full form's (else a commit between two lookups would mix two).
        con.execute("BEGIN")

        def run(sql: str, params: Mapping[str, Any]) -> list[tuple]:
            return con.execute(sql, dict(params)).fetchall()

        return cls(run), con

    @classmethod
    def open_psycopg(cls, conninfo: str, timeout: float = 2.0) -> tuple[Lookups, Any]:
        """The light form on PostgreSQL: a read-only ``psycopg`` connection (``conninfo``, a
        libpq URI) in one repeatable-read transaction, and its lookups (close the connection
        when done). Raises ``psycopg.Error`` (and ImportError without psycopg)."""
        import psycopg

        con = psycopg.connect(conninfo, connect_timeout=max(1, round(timeout)))
        con.isolation_level = psycopg.IsolationLevel.REPEATABLE_READ  # as the store reads
        con.read_only = True
        return cls(_cursor_run(con, _pyformat)), con

    def _one(self, sql: str, params: Mapping[str, Any] | None = None) -> tuple | None:
        rows = self._run(sql, params or {})
        return rows[0] if rows else None

    def schema_version(self) -> str | None:
        """The Alembic revision of the schema, or None."""
        row = self._one(SCHEMA_VERSION)
        return None if row is None else str(row[0])

    def revision(self) -> int:
        """The store's revision (see :meth:`taskkb.store.Reader.revision`)."""
        row = self._one(REVISION)
        if row is None:
            raise ValueError("the store has no meta row")
        return int(row[0])

    def is_empty(self) -> bool:
        """Whether the store has no task (one row looked for, not a count)."""
        return self._one(ANY_TASK) is None

    def model_id(self, name: str, dim: int, checksum: str) -> int | None:
        """The id of a stored model, or None."""
        row = self._one(MODEL_ID, {"name": name, "dim": dim, "checksum": checksum})
        return None if row is None else int(row[0])

    def vector(self, task_id: int, method: str, model_id: int) -> bytes | None:
        """One task's stored vector (little-endian float32 bytes), or None."""
        row = self._one(VECTOR, {"task_id": int(task_id), "method": method,
                                 "model_id": int(model_id)})
        return None if row is None else bytes(row[0])

    def vector_page(self, method: str, model_id: int, after: int, limit: int,
                    since: int = 0) -> list[tuple]:
        """``(task_id, vector bytes)`` of the next ``limit`` vectors of a (method, model)
        with task ids above ``after``, in id order; only those written after revision
        ``since`` when it is set (see :meth:`taskkb.store.Reader.iter_embeddings`)."""
        params = {"method": method, "model_id": int(model_id), "after": int(after),
                  "limit": int(limit)}
        if since:
            params["since"] = int(since)
        return self._run(VECTOR_PAGE.format(since=" AND seq > :since" if since else ""),
                         params)

    def terms_row(self, task_id: int) -> TermsRow | None:
        """What a task's lexical terms are read from, or None for an unknown id."""
        row = self._one(TERMS_ROW, {"task_id": int(task_id)})
        if row is None:
            return None
        meta = _json(row[3]) or {}
        return TermsRow(row[0], unpack(row[1]), None if row[2] is None else unpack(row[2]),
                        bool(meta.get("main", False)))

    def summaries(self, task_ids: Iterable[int]) -> dict[int, TaskSummary]:
        """What each answer prints (id, tree ID, category, source, tags), by id; unknown
        ids are left out. No tree or source text is read."""
        unique = list(dict.fromkeys(int(i) for i in task_ids))
        found: dict[int, TaskSummary] = {}
        for at in range(0, len(unique), CHUNK):
            chunk = unique[at : at + CHUNK]
            params = {f"i{n}": v for n, v in enumerate(chunk)}
            sql = _SUMMARIES.format(marks=", ".join(f":i{n}" for n in range(len(chunk))))
            for row in self._run(sql, params):
                found[int(row[0])] = TaskSummary(int(row[0]), row[1], row[2], row[3],
                                                 tuple(_json(row[4]) or ()))
        return found

    def summaries_in_order(self, task_ids: Sequence[int]) -> list[TaskSummary]:
        """:meth:`summaries` in the order asked (first occurrence), unknown ids left out."""
        found = self.summaries(task_ids)
        return [found[i] for i in dict.fromkeys(int(t) for t in task_ids) if i in found]
