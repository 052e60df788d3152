"""SQL helpers shared by reads and writes: one-parameter IN lists, chunks, bulk inserts
(the driver's ``executemany`` on SQLite, binary ``COPY`` on PostgreSQL)."""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Iterator, Mapping, Sequence
from datetime import UTC, datetime
from typing import Any

import sqlalchemy as sa
from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    Integer,
    LargeBinary,
    String,
    Table,
)
from sqlalchemy.engine import Connection

from taskkb.store.schema import HexDigest

_CHUNK = 500  # ids per IN (...) list: far below SQLite's and PostgreSQL's parameter limits
_PG_CHUNK = 100
"""Values per ``= ANY(array)`` on PostgreSQL. With 500, the planner scanned the whole of
``tasks`` rather than probe its unique index once the table held 20,000 rows (a scan's cost
grows with the table, the probes' with the number of values), so every lookup of an ingest
batch read the table; with 100 (and 300) it probes the index there (docs/performance.md,
21 December; measured with the array as a bound array, before it was sent as text, which the
planner reads as a shorter list and so favours the index more)."""


def lookup_chunk(conn: Connection) -> int:
    """How many values one lookup by a list of keys takes on this connection's database."""
    return _PG_CHUNK if conn.dialect.name == "postgresql" else _CHUNK


def _utcnow() -> datetime:
    return datetime.now(UTC)


def _aware(value: datetime) -> datetime:
    """SQLite hands back naive datetimes; everything is stored in UTC."""
    return value if value.tzinfo is not None else value.replace(tzinfo=UTC)


def _in(conn: Connection, column: Any, values: Sequence[Any]) -> sa.ColumnElement[bool]:
    """``column IN values`` with the values in one bound parameter.

    SQLite reads them from a JSON array (``json_each``), PostgreSQL from an array
    (``= ANY``; ids, hashes and strings sent as the array's text, :func:`_pg_array_text`):
    the statement is then the same whatever the number of values, compiled and cached once,
    where ``IN (?, ?, ...)`` is rendered anew for every list (a fifth of the database time
    of an ingest). Other databases get the plain ``IN``.
    """
    name = conn.dialect.name
    if name == "sqlite":
        array = sa.bindparam(None, json.dumps(list(values)), type_=sa.String)
        return column.in_(sa.select(sa.literal_column("value")).select_from(
            sa.func.json_each(array)))
    if name == "postgresql":
        from sqlalchemy.dialects.postgresql import ARRAY

        literal = _pg_array_text(column.type, values)
        if literal is not None:
            array = sa.cast(sa.bindparam(None, literal, type_=sa.Text), ARRAY(column.type))
            return column == sa.any_(array)
        return column == sa.any_(sa.bindparam(None, list(values), type_=ARRAY(column.type)))
    return column.in_(values)


_HEX = frozenset("0123456789abcdef")


def _pg_array_text(kind: Any, values: Sequence[Any]) -> str | None:
    r"""PostgreSQL's text form of an array of ids, hashes or strings (``{1,2}``,
    ``{"\\x00ff",...}``, ``{"a \"b\"",...}``), which the server parses: the driver's array
    dumper took about 1 µs a value in Python, hashes converted to bytes first. A string is
    quoted, each backslash and double quote in it escaped by a backslash (the rules of
    array input). None for other types, for a hash that is not lower-case hex of whole
    bytes, and for a string holding NUL (which PostgreSQL's text cannot: the driver says
    so); those go through the driver, which refuses them as before."""
    if isinstance(kind, Integer):
        return "{" + ",".join(str(int(v)) for v in values) + "}"
    if isinstance(kind, HexDigest):
        if not all(len(v) % 2 == 0 and _HEX.issuperset(v) for v in values):
            return None
        return "{" + ",".join(f'"\\\\x{v}"' for v in values) + "}"
    if isinstance(kind, String):
        if any("\0" in v for v in values):
            return None
        quoted = ('"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"' for v in values)
        return "{" + ",".join(quoted) + "}"
    return None


def _chunks(items: Sequence[Any], size: int = _CHUNK) -> Iterator[Sequence[Any]]:
    for start in range(0, len(items), size):
        yield items[start : start + size]


@functools.lru_cache(maxsize=16)  # a batch's rows share one timestamp
def _sqlite_datetime(value: datetime) -> str:
    """What SQLAlchemy's SQLite ``DateTime`` stores (naive UTC, microseconds always)."""
    return value.astimezone(UTC).strftime("%Y-%m-%d %H:%M:%S.%f")


_SQLITE_BIND: dict[type, Any] = {JSON: json.dumps, DateTime: _sqlite_datetime, Boolean: int}


def _memoized(convert: Callable[[Any], Any]) -> Callable[[Any], Any]:
    """``convert`` with its results kept for the values of one bulk insert, which repeat
    (the batch's time stamps, a file's tags, the same small metadata object).

    The key keeps the type of every value, at every depth, beside it, and floats by their
    exact bits: ``True``, ``1``, ``1.0`` and ``0.0``, ``-0.0`` (equal, and hashing alike)
    are not mixed up. A value that cannot be hashed is converted each time.
    """
    seen: dict[Any, Any] = {}

    def key_of(value: Any) -> Any:
        kind = type(value)
        if kind is dict:
            return (dict, tuple((type(k), k, key_of(v)) for k, v in value.items()))
        if kind is list or kind is tuple:
            return (kind, tuple(key_of(v) for v in value))
        if kind is float:
            return (float, value.hex())
        return (kind, value)

    def converted(value: Any) -> Any:
        try:
            key = key_of(value)
            return seen[key]
        except KeyError:
            seen[key] = out = convert(value)
            return out
        except TypeError:  # unhashable inside
            return convert(value)

    return converted


def _json_text(value: Any) -> str:
    return json.dumps(value)  # what SQLAlchemy's JSON type (and psycopg's Json) would send


# PostgreSQL's binary COPY: the type each column's values are sent as, and how a value is
# converted first. A ``json`` column is sent as text: the binary form of json *is* its text.
_COPY_TYPE: dict[type, str] = {
    Integer: "int4", BigInteger: "int8", Float: "float8", Boolean: "bool", String: "text",
    LargeBinary: "bytea", JSON: "text", HexDigest: "bytea",
}
_COPY_BIND: dict[type, Callable[[Any], Any]] = {
    JSON: _json_text, HexDigest: bytes.fromhex, Boolean: bool,
}


def _copy_type(column: sa.Column[Any]) -> str | None:
    kind = type(column.type)
    if kind is DateTime:
        return "timestamptz" if column.type.timezone else "timestamp"  # type: ignore[attr-defined]
    return _COPY_TYPE.get(kind)


def _copy_rows(conn: Connection, table: Table, rows: Sequence[Mapping[str, Any]]) -> bool:
    """The rows through PostgreSQL's ``COPY ... FROM STDIN (FORMAT binary)`` with psycopg 3,
    in the connection's transaction; False (nothing written) when that is not possible here
    (another driver, or a column type without a mapping)."""
    raw = conn.connection.driver_connection
    if conn.dialect.driver != "psycopg" or not hasattr(raw, "cursor"):
        return False
    cols = list(rows[0])
    types = [_copy_type(table.c[c]) for c in cols]
    if None in types:
        return False
    convert = [
        (i, _memoized(f) if f is _json_text else f) for i, c in enumerate(cols)
        if (f := _COPY_BIND.get(type(table.c[c].type)))
    ]
    import psycopg

    names = ", ".join(f'"{c}"' for c in cols)
    sql = f'COPY "{table.name}" ({names}) FROM STDIN (FORMAT binary)'
    try:
        with raw.cursor() as cur, cur.copy(sql) as copy:
            copy.set_types(types)
            for row in rows:
                values = [row[c] for c in cols]
                for i, f in convert:
                    if values[i] is not None:
                        values[i] = f(values[i])
                copy.write_row(values)
    except psycopg.Error as exc:  # as SQLAlchemy would raise it (IntegrityError, ...)
        raise sa.exc.DBAPIError.instance(sql, None, exc, psycopg.Error) from exc
    return True


def _autoincrement_seq(conn: Connection, table: Table) -> int | None:
    """SQLite's ``sqlite_sequence`` entry of an ``AUTOINCREMENT`` table (0 before its first
    row), or None elsewhere."""
    if conn.dialect.name != "sqlite" or not table.dialect_options["sqlite"]["autoincrement"]:
        return None
    import sqlite3

    try:
        cur = conn.connection.driver_connection.execute(
            "SELECT seq FROM sqlite_sequence WHERE name = ?", (table.name,))
    except sqlite3.OperationalError:  # a schema made by hand without AUTOINCREMENT
        return None
    got = cur.fetchone()
    return int(got[0]) if got else 0


def _insert_rows_with_ids(conn: Connection, table: Table, rows: Sequence[Mapping[str, Any]]
                          ) -> Sequence[int] | None:
    """:func:`_insert_rows`, and the new rows' ids in row order when they are known without
    a lookup afterwards. None: look them up.

    On PostgreSQL the ids are taken from the column's sequence first, in one query, and
    written with the rows (:func:`_reserve_ids`). On SQLite, for an ``AUTOINCREMENT`` table,
    each row inserted gets an id larger than any the table ever had, so when its
    ``sqlite_sequence`` grew by exactly the number of rows (the writer holds the lock), the
    ids are the numbers in between."""
    if not rows:
        return []
    if conn.dialect.name == "postgresql":
        ids = _reserve_ids(conn, table, len(rows))
        if ids is not None:
            _insert_rows(conn, table, [{"id": i, **row} for i, row in zip(ids, rows, strict=True)])
            return ids
    before = _autoincrement_seq(conn, table)
    _insert_rows(conn, table, rows)
    if before is None:
        return None
    after = _autoincrement_seq(conn, table)
    if after is None or after - before != len(rows):
        return None
    return range(before + 1, after + 1)


def _reserve_ids(conn: Connection, table: Table, n: int) -> list[int] | None:
    """``n`` new values of the sequence behind ``table.id`` on PostgreSQL, in one query
    (None when the column has none). Each is handed out once, whatever other writers do at
    the same time, as the column's default would; a rolled-back transaction leaves a gap, as
    it would."""
    if "id" not in table.c:
        return None
    got = conn.execute(
        sa.text("SELECT nextval(pg_get_serial_sequence(:t, 'id')) FROM generate_series(1, :n)"),
        {"t": table.name, "n": n}).scalars().all()
    if not got or got[0] is None:  # no sequence: nextval(NULL) is NULL
        return None
    return [int(i) for i in got]


def _insert_rows(conn: Connection, table: Table, rows: Sequence[Mapping[str, Any]]) -> None:
    """A bulk INSERT (every row with the same keys). On SQLite it goes straight to the
    driver's ``executemany`` (values converted as SQLAlchemy's types would), about three
    times faster than SQLAlchemy's for the thousand-row batches of an ingest; on PostgreSQL
    with psycopg 3 it is a binary ``COPY`` (:func:`_copy_rows`); elsewhere SQLAlchemy's own
    executemany."""
    if not rows:
        return
    if conn.dialect.name == "postgresql" and _copy_rows(conn, table, rows):
        return
    if conn.dialect.name != "sqlite":
        conn.execute(sa.insert(table), list(rows))
        return
    cols = list(rows[0])
    convert = [  # JSON values repeat (a file's tags); time stamps are cached already
        (i, _memoized(f) if f is json.dumps else f) for i, c in enumerate(cols)
        if (f := _SQLITE_BIND.get(type(table.c[c].type)))
    ]
    params = []
    for row in rows:
        values = [row[c] for c in cols]
        for i, f in convert:
            if values[i] is not None:
                values[i] = f(values[i])
        params.append(tuple(values))
    sql = f"INSERT INTO {table.name} ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))})"
    conn.exec_driver_sql(sql, params)
