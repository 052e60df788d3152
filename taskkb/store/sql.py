"""SQL helpers shared by reads and writes: one-parameter IN lists, chunks, bulk inserts."""

from __future__ import annotations

import functools
import json
from collections.abc import Callable, Iterator, Mapping, Sequence
from datetime import UTC, datetime
from typing import Any

import sqlalchemy as sa
from sqlalchemy import JSON, Boolean, DateTime, Table
from sqlalchemy.engine import Connection

_CHUNK = 500  # ids per IN (...) list: far below SQLite's and PostgreSQL's parameter limits


def _utcnow() -> datetime:
    return datetime.now(UTC)


def _aware(value: datetime) -> datetime:
    """SQLite hands back naive datetimes; everything is stored in UTC."""
    return value if value.tzinfo is not None else value.replace(tzinfo=UTC)


def _in(conn: Connection, column: Any, values: Sequence[Any]) -> sa.ColumnElement[bool]:
    """``column IN values`` with the values in one bound parameter.

    SQLite reads them from a JSON array (``json_each``), PostgreSQL from an array
    (``= ANY``): the statement is then the same whatever the number of values, compiled and
    cached once, where ``IN (?, ?, ...)`` is rendered anew for every list (a fifth of the
    database time of an ingest). Other databases get the plain ``IN``.
    """
    name = conn.dialect.name
    if name == "sqlite":
        array = sa.bindparam(None, json.dumps(list(values)), type_=sa.String)
        return column.in_(sa.select(sa.literal_column("value")).select_from(
            sa.func.json_each(array)))
    if name == "postgresql":
        from sqlalchemy.dialects.postgresql import ARRAY

        return column == sa.any_(sa.bindparam(None, list(values), type_=ARRAY(column.type)))
    return column.in_(values)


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


def _insert_rows(conn: Connection, table: Table, rows: Sequence[Mapping[str, Any]]) -> None:
    """A bulk INSERT. On SQLite it goes straight to the driver's ``executemany`` (values
    converted as SQLAlchemy's types would), which is about three times faster for the
    thousand-row batches of an ingest; elsewhere it is SQLAlchemy's own executemany."""
    if not rows:
        return
    if conn.dialect.name != "sqlite":
        conn.execute(sa.insert(table), list(rows))
        return
    cols = list(rows[0])
    convert = [
        (i, _memoized(f)) for i, c in enumerate(cols)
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
