"""Migration 0004 (``embeddings`` keyed by (method, model_id, task_id), without its surrogate
``id``) on a populated 0003 database, up and back down, on SQLite and PostgreSQL.

The 0003 database is ``fixtures/kb-0002.sqlite`` (written by taskkb before 0003) brought to
0003 by its migration. Every row of every table is read with plain SQL before and after:
all must be the same, but for the ``id`` numbers of ``embeddings``, which the upgrade drops
and the downgrade makes again (1..n). The upgraded store must read, replace and remove
vectors through its own API. A kill -9 in the middle of an upgrade through 0004 is
``test_migration_0002``'s test (0001 to the head is one transaction).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import sqlalchemy as sa
from test_migration_0002 import _check_sqlite_file
from test_migration_0003 import (
    _ORDER,
    FIXTURE,
    _fixture_rows,
    _load_0002_into,
    _migrate,
    _no_drift,
    _norm,
)

from taskkb.store import SCHEMA_HEAD, open_store, upgrade

_KEY = ["method", "model_id", "task_id"]


def _rows(conn: sa.Connection) -> tuple[dict[str, list[tuple]], list[int] | None]:
    """Every row of every table but the embeddings' ids, normalized and sorted; and those
    ids (None when the column is gone)."""
    out = {}
    ids = None
    for table in _ORDER:
        cols = [c["name"] for c in sa.inspect(conn).get_columns(table)]
        if table == "embeddings" and "id" in cols:
            ids = sorted(int(i) for (i,) in conn.exec_driver_sql("SELECT id FROM embeddings"))
        cols = [c for c in cols if (table, c) != ("embeddings", "id")]
        out[table] = sorted(
            tuple(_norm(table, c, v) for c, v in zip(cols, r, strict=True))
            for r in conn.exec_driver_sql(f"SELECT {', '.join(cols)} FROM {table}"))
    return out, ids


def _key_of(conn: sa.Connection) -> tuple[list[str], list[str], set[str]]:
    """The embeddings' primary key, columns and index names."""
    inspector = sa.inspect(conn)
    pk = inspector.get_pk_constraint("embeddings")["constrained_columns"]
    cols = [c["name"] for c in inspector.get_columns("embeddings")]
    return pk, cols, {i["name"] for i in inspector.get_indexes("embeddings")}


def _check(url: str) -> None:
    """Upgrade a 0003 database at ``url``: lossless, keyed by the triple, no drift; the store
    reads, replaces and removes vectors; then down to 0003 and up again."""
    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            before, old_ids = _rows(conn)
            assert _key_of(conn)[0] == ["id"]
        assert old_ids is not None and len(old_ids) == len(before["embeddings"]) > 100
        result = upgrade(url)
        assert (result.before, result.after) == ("0003", SCHEMA_HEAD) == ("0003", "0004")
        with engine.connect() as conn:
            after, ids = _rows(conn)
            pk, cols, indexes = _key_of(conn)
        assert after == before and ids is None
        assert pk == _KEY and "id" not in cols
        assert {"ix_embeddings_task_id", "ix_embeddings_method_model_id_seq"} <= indexes
        _no_drift(url)
        _use_store(url, before)
        with engine.connect() as conn:
            changed, _ = _rows(conn)
        with engine.begin() as conn:
            _migrate(conn, "0003", down=True)
        with engine.connect() as conn:
            down, ids = _rows(conn)
            assert _key_of(conn)[0] == ["id"]
        assert down == changed
        assert ids == list(range(1, len(changed["embeddings"]) + 1))
        if engine.dialect.name == "postgresql":  # the column's default goes on after them
            with engine.begin() as conn:
                nxt = conn.exec_driver_sql(
                    "SELECT nextval(pg_get_serial_sequence('embeddings', 'id'))").scalar()
            assert nxt == len(ids) + 1
        assert upgrade(url).after == SCHEMA_HEAD
        with engine.connect() as conn:
            assert _rows(conn)[0] == changed
    finally:
        engine.dispose()


def _use_store(url: str, before: dict[str, list[tuple]]) -> None:
    """The upgraded store's vectors are the old rows' bytes; a put replaces, a removal
    cascades; a second vector for one (method, model, task) is refused by the key."""
    store = open_store(url, migrate=False)
    try:
        rows = before["embeddings"]  # (task_id, method, model_id, dim, vector, norm, seq)
        task, method, model = rows[0][0], rows[0][1], rows[0][2]
        mine = sorted((r[0], r[4]) for r in rows if (r[1], r[2]) == (method, model))
        ids, vectors = store.get_embeddings(method, model, [t for t, _ in mine])
        assert list(ids) == [t for t, _ in mine]
        assert [v.astype("<f4").tobytes() for v in vectors] == [b for _, b in mine]
        dim = rows[0][3]
        with store.transaction() as tx:
            tx.put_vectors(method, model, [task], np.full((1, dim), 0.5, np.float32))
        _, got = store.get_embeddings(method, model, [task])
        assert np.array_equal(got, np.full((1, dim), 0.5, np.float32))
        with store.engine.connect() as conn:
            n = conn.exec_driver_sql(
                f"SELECT COUNT(*) FROM embeddings WHERE task_id = {int(task)}").scalar()
        assert n == sum(1 for r in rows if r[0] == task)
        with store.transaction() as tx:
            tx.remove_tasks([task])
        with store.engine.connect() as conn:
            assert conn.exec_driver_sql(
                f"SELECT COUNT(*) FROM embeddings WHERE task_id = {int(task)}").scalar() == 0
            other = next(r for r in rows if r[0] != task)
        try:
            with store.engine.begin() as conn:
                conn.execute(sa.text(
                    "INSERT INTO embeddings (task_id, method, model_id, dim, vector, norm, seq) "
                    "VALUES (:t, :m, :mo, 1, :v, 1.0, 1)"),
                    {"t": other[0], "m": other[1], "mo": other[2], "v": b"\0\0\0\0"})
        except sa.exc.IntegrityError:
            pass
        else:
            raise AssertionError("a second vector for one (method, model, task) was stored")
    finally:
        store.close()


def test_upgrade_of_a_populated_0003_sqlite_database_is_lossless_and_goes_back(
        tmp_path: Path) -> None:
    db = tmp_path / "kb.sqlite"
    shutil.copy(FIXTURE, db)
    engine = sa.create_engine(f"sqlite:///{db}")
    try:
        with engine.begin() as conn:
            _migrate(conn, "0003")
    finally:
        engine.dispose()
    _check(f"sqlite:///{db}")
    _check_sqlite_file(db)


def test_upgrade_of_a_populated_0003_postgresql_database_is_lossless_and_goes_back(
        pg_database_url: str) -> None:
    _load_0002_into(pg_database_url, *_fixture_rows())
    engine = sa.create_engine(pg_database_url)
    try:
        with engine.begin() as conn:
            _migrate(conn, "0003")
    finally:
        engine.dispose()
    _check(pg_database_url)
