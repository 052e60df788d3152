"""Migration 0003 (no ``tasks(source, tree_id)`` index; binary hashes on PostgreSQL) on a
populated 0002 database, up and back down, on SQLite and PostgreSQL.

``fixtures/kb-0002.sqlite`` was written by taskkb before 0003 (``fixtures/make_kb_0002.py``
says how). Every row of every table is read with plain SQL before and after, and must be the
same (hashes compared as hex: PostgreSQL stores their bytes at 0003); the upgraded store must
also read, find by hash and add through its own API.
"""

from __future__ import annotations

import json
import shutil
import sqlite3
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import sqlalchemy as sa

from taskkb.store import SCHEMA_HEAD, TaskRecord, alembic_config, metadata, open_store, upgrade
from taskkb.tree import Kind, Node, Tree

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "kb-0002.sqlite"
_HASHES = {("tasks", "content_hash"), ("sources", "hash")}
_JSON = {("tasks", "tags"), ("tasks", "meta")}
_ORDER = ("models", "sources", "tasks", "task_sources", "embeddings", "subtree_refs",
          "removals", "meta")


def _norm(table: str, column: str, value: Any) -> Any:
    """One form for a value as either driver reads it at either revision."""
    if isinstance(value, memoryview | bytes):
        value = bytes(value)
        return value.hex() if (table, column) in _HASHES else value
    if (table, column) in _JSON:
        return json.dumps(json.loads(value) if isinstance(value, str) else value,
                          sort_keys=True)
    if isinstance(value, datetime):
        return (value if value.tzinfo else value.replace(tzinfo=UTC)).astimezone(UTC)
    if isinstance(value, bool):
        return int(value)
    return value


def _rows(conn: sa.Connection) -> dict[str, list[dict[str, Any]]]:
    """Every row of every taskkb table, normalized, in a fixed order."""
    out = {}
    for table in _ORDER:
        cols = [c["name"] for c in sa.inspect(conn).get_columns(table)
                if (table, c["name"]) != ("embeddings", "id")]  # 0004 drops it: nothing used it
        rows = conn.exec_driver_sql(f"SELECT {', '.join(cols)} FROM {table}").fetchall()
        out[table] = sorted(({c: _norm(table, c, v) for c, v in zip(cols, r, strict=True)}
                             for r in rows), key=repr)
    return out


def _indexes(conn: sa.Connection) -> set[str]:
    return {i["name"] for i in sa.inspect(conn).get_indexes("tasks")}


def _migrate(conn: sa.Connection, target: str, down: bool = False) -> None:
    from alembic import command

    cfg = alembic_config(conn)
    (command.downgrade if down else command.upgrade)(cfg, target)


def _check_store(url: str, before: dict[str, list[dict[str, Any]]]) -> None:
    """The upgraded store reads every task's hash, finds tasks by hash, and adds."""
    store = open_store(url, migrate=False)
    try:
        ids = [t["id"] for t in before["tasks"]]
        hashes = {t["id"]: t["content_hash"] for t in before["tasks"]}
        assert {t.id: t.content_hash for t in store.get_tasks(ids)} == hashes
        assert store.ids_by_content_hash(list(hashes.values())) == {
            h: i for i, h in hashes.items()}
        first = store.get_task(ids[0])
        assert first is not None
        [dup] = store.add_tasks([TaskRecord("Copy", "again.xml", first.canonical_json,
                                            first.content_hash)])
        assert (dup.status, dup.task_id) == ("duplicate", first.id)
        fresh = Tree("Fresh0003", Node(Kind.ACTION, "Fresh0003"))
        [out] = store.add_tasks([TaskRecord.from_tree(fresh, "fresh.xml", source_xml="<y/>")])
        assert out.status == "stored" and out.task_id > max(ids)
        assert store.get_task(out.task_id).content_hash == fresh.content_hash  # type: ignore[union-attr]
    finally:
        store.close()


def _no_drift(url: str) -> None:
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            ctx = MigrationContext.configure(conn, opts={"compare_type": True})
            assert compare_metadata(ctx, metadata) == []
    finally:
        engine.dispose()


def test_the_fixture_is_a_populated_0002_database() -> None:
    con = sqlite3.connect(f"file:{FIXTURE}?mode=ro", uri=True)
    try:
        assert con.execute("SELECT version_num FROM alembic_version").fetchone() == ("0002",)
        n_tasks, n_texts = con.execute(
            "SELECT COUNT(*), COUNT(DISTINCT source_id) FROM tasks").fetchone()
        assert n_tasks >= 40 and n_texts < n_tasks  # trees of one file share its text
        assert con.execute("SELECT COUNT(DISTINCT method) FROM embeddings").fetchone()[0] == 3
        assert con.execute("SELECT COUNT(*) FROM removals").fetchone()[0] > 0
        assert con.execute("SELECT COUNT(*) FROM subtree_refs WHERE resolved").fetchone()[0]
        names = {r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type='index'")}
        assert "ix_tasks_source_tree_id" in names
    finally:
        con.close()


def test_upgrade_of_the_0002_sqlite_fixture_is_lossless_and_goes_back(tmp_path: Path) -> None:
    db = tmp_path / "kb.sqlite"
    shutil.copy(FIXTURE, db)
    url = f"sqlite:///{db}"
    engine = sa.create_engine(url)
    try:
        with engine.connect() as conn:
            before = _rows(conn)
        result = upgrade(str(db))
        assert (result.before, result.after) == ("0002", SCHEMA_HEAD)
        con = sqlite3.connect(db)
        assert con.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        con.close()
        with engine.connect() as conn:
            assert _rows(conn) == before
            assert "ix_tasks_source_tree_id" not in _indexes(conn)
            types = {c["name"]: c["type"] for c in sa.inspect(conn).get_columns("tasks")}
            assert isinstance(types["content_hash"], sa.String)  # SQLite keeps the hex text
        _no_drift(url)
        with engine.begin() as conn:
            _migrate(conn, "0002", down=True)
        with engine.connect() as conn:
            assert _rows(conn) == before
            assert "ix_tasks_source_tree_id" in _indexes(conn)
        assert upgrade(str(db)).after == SCHEMA_HEAD
        _check_store(url, before)
    finally:
        engine.dispose()


def _load_0002_into(url: str, rows: dict[str, list[tuple]], columns: dict[str, list[str]]
                    ) -> None:
    """A 0002 schema on ``url`` (Alembic, to revision 0002) holding the fixture's rows."""
    engine = sa.create_engine(url)
    try:
        with engine.begin() as conn:
            _migrate(conn, "0002")
            md = sa.MetaData()
            md.reflect(conn)
            conn.execute(md.tables["meta"].delete())
            for name in _ORDER:
                table = md.tables[name]
                values = []
                for r in rows[name]:
                    row = dict(zip(columns[name], r, strict=True))
                    for c in table.columns:
                        v = row[c.name]
                        if v is None:
                            continue
                        if isinstance(c.type, sa.JSON):
                            row[c.name] = json.loads(v)
                        elif isinstance(c.type, sa.DateTime):
                            row[c.name] = v.replace(tzinfo=UTC) if isinstance(
                                v, datetime) else datetime.fromisoformat(v).replace(tzinfo=UTC)
                        elif isinstance(c.type, sa.Boolean):
                            row[c.name] = bool(v)
                    values.append(row)
                if values:
                    conn.execute(table.insert(), values)
            for table in ("tasks", "models", "embeddings", "removals", "sources"):
                conn.exec_driver_sql(
                    f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), "
                    f"(SELECT COALESCE(MAX(id), 0) + 1 FROM {table}))")
    finally:
        engine.dispose()


def _fixture_rows() -> tuple[dict[str, list[tuple]], dict[str, list[str]]]:
    """Every row of the fixture's tables, and their columns, as stored."""
    con = sqlite3.connect(f"file:{FIXTURE}?mode=ro", uri=True)
    raw, columns = {}, {}
    try:
        for name in _ORDER:
            columns[name] = [r[1] for r in con.execute(f"PRAGMA table_info({name})")]
            raw[name] = con.execute(f"SELECT {', '.join(columns[name])} FROM {name}").fetchall()
    finally:
        con.close()
    return raw, columns


def test_upgrade_of_the_0002_fixture_on_postgresql_is_lossless_and_goes_back(
        pg_database_url: str) -> None:
    raw, columns = _fixture_rows()
    _load_0002_into(pg_database_url, raw, columns)
    engine = sa.create_engine(pg_database_url)
    try:
        with engine.connect() as conn:
            before = _rows(conn)
        assert {k: len(v) for k, v in before.items()} == {k: len(v) for k, v in raw.items()}
        assert len({t["content_hash"] for t in before["tasks"]}) == len(before["tasks"]) > 40
        result = upgrade(pg_database_url)
        assert (result.before, result.after) == ("0002", SCHEMA_HEAD)
        with engine.connect() as conn:
            assert _rows(conn) == before
            assert "ix_tasks_source_tree_id" not in _indexes(conn)
            kinds = dict(conn.exec_driver_sql(
                "SELECT table_name || '.' || column_name, data_type FROM "
                "information_schema.columns WHERE column_name IN ('content_hash', 'hash') "
                "AND table_schema = current_schema()").all())
            assert kinds == {"tasks.content_hash": "bytea", "sources.hash": "bytea"}
            assert conn.exec_driver_sql(
                "SELECT MIN(octet_length(content_hash)), MAX(octet_length(content_hash)) "
                "FROM tasks").one() == (32, 32)
            uniques = {r[0] for r in conn.exec_driver_sql(
                "SELECT conname FROM pg_constraint WHERE contype = 'u'")}
            assert {"uq_tasks_content_hash", "uq_sources_hash"} <= uniques
        _no_drift(pg_database_url)
        with engine.begin() as conn:
            _migrate(conn, "0002", down=True)
        with engine.connect() as conn:
            assert _rows(conn) == before
            assert "ix_tasks_source_tree_id" in _indexes(conn)
            assert conn.exec_driver_sql(
                "SELECT data_type FROM information_schema.columns WHERE table_name = 'tasks' "
                "AND column_name = 'content_hash'").scalar() == "character varying"
        assert upgrade(pg_database_url).after == SCHEMA_HEAD
        _check_store(pg_database_url, before)
    finally:
        engine.dispose()
