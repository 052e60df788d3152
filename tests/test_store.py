"""The persistent store, on a real SQLite file and on a real PostgreSQL server.

Most tests take ``db_url`` (tests/conftest.py): a fresh SQLite file and a fresh PostgreSQL
database. Expected values come from the inputs (trees built here, vectors drawn here) or from
the database read back with plain SQL, never from the store's own answers.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import shutil
import site
import subprocess
import sys
import time
import zipfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import sqlalchemy as sa

from taskkb.errors import TaskKBError
from taskkb.store import (
    SCHEMA_HEAD,
    SQLITE_BUSY_TIMEOUT_MS,
    AddOutcome,
    EmbeddingRow,
    Store,
    TaskRecord,
    UpgradeResult,
    alembic_config,
    metadata,
    migrations_dir,
    open_store,
    resolve_url,
    upgrade,
)
from taskkb.store.schema import tasks
from taskkb.tree import Kind, Node, Tree

ROOT = Path(__file__).resolve().parents[1]
TABLES = {"meta", "models", "tasks", "task_sources", "embeddings", "subtree_refs", "removals",
          "sources"}


@dataclass(frozen=True)
class Identity:
    """A model identity as taskkb.encoders.identity.ModelIdentity has it."""

    name: str
    dim: int
    checksum: str


GLOVE = Identity("glove-test", 4, "a" * 64)


def tree(tree_id: str, *actions: str, subtree: str | None = None) -> Tree:
    """A Sequence of actions (and optionally a sub-tree reference)."""
    kids = [Node(Kind.ACTION, a, ports={"target": a.lower()}) for a in actions]
    if subtree is not None:
        kids.append(Node(Kind.SUBTREE, subtree))
    return Tree(tree_id, Node(Kind.SEQUENCE, "Sequence", children=tuple(kids)))


def record(source: str, tree_id: str, *actions: str, **kw: object) -> TaskRecord:
    t = tree(tree_id, *actions)
    return TaskRecord.from_tree(t, source, source_xml=f"<root>{tree_id}</root>", **kw)  # type: ignore[arg-type]


def sql_count(store: Store, table: str, where: str = "") -> int:
    with store.engine.connect() as conn:
        return int(conn.exec_driver_sql(f"SELECT count(*) FROM {table} {where}").scalar_one())


@pytest.fixture
def store(db_url: str) -> Store:
    s = open_store(db_url)
    yield s
    s.close()


# -- URLs ---------------------------------------------------------------------------------


def test_resolve_url_order(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "xdg"))
    monkeypatch.delenv("TASKKB_DB", raising=False)
    assert resolve_url(None) == f"sqlite:///{tmp_path / 'xdg' / 'taskkb' / 'taskkb.sqlite'}"
    monkeypatch.setenv("TASKKB_DB", str(tmp_path / "env.sqlite"))
    assert resolve_url(None) == f"sqlite:///{tmp_path / 'env.sqlite'}"
    monkeypatch.chdir(tmp_path)
    assert resolve_url("rel/kb.db") == f"sqlite:///{tmp_path / 'rel' / 'kb.db'}"
    assert resolve_url("postgresql+psycopg://u@h/db") == "postgresql+psycopg://u@h/db"
    with pytest.raises(TaskKBError, match="not a database URL"):
        resolve_url("://kb")
    with pytest.raises(TaskKBError, match="no database driver"):
        open_store("nonsense://kb")


def test_a_missing_postgresql_driver_says_how_to_install_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Without psycopg, a PostgreSQL URL is one line that names the extra to install."""
    import sys

    monkeypatch.setitem(sys.modules, "psycopg", None)  # import psycopg fails
    with pytest.raises(TaskKBError) as info:
        open_store("postgresql+psycopg://someone@127.0.0.1:1/nothing")
    text = str(info.value)
    assert text.startswith("no database driver for postgresql+psycopg://someone@127.0.0.1:1")
    assert "pip install 'taskkb[postgresql]'" in text and "\n" not in text


def test_bad_server_is_one_clear_error() -> None:
    with pytest.raises(TaskKBError) as info:
        open_store("postgresql+psycopg://someone:secret@127.0.0.1:1/nothing")
    text = str(info.value)
    assert "cannot open database" in text and "\n" not in text
    assert "secret" not in text and "***" in text


def test_sqlite_connection_settings(tmp_path: Path) -> None:
    s = open_store(tmp_path / "kb.sqlite")
    with s.engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar_one() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar_one() == 1
        assert conn.exec_driver_sql("PRAGMA busy_timeout").scalar_one() == SQLITE_BUSY_TIMEOUT_MS
    s.close()


# -- migrations ---------------------------------------------------------------------------


def _checkpoint_threads() -> list[str]:
    import threading

    return [t.name for t in threading.enumerate() if t.name == "taskkb-checkpoint"]


def test_checkpoints_behind_copy_the_log_into_the_file_while_the_store_is_open(
        tmp_path: Path) -> None:
    """Asked after a commit, the block's thread copies the write-ahead log into the database
    file; without it the file stays as it was until the last connection closes (a second
    connection is held open here, so closing the store is not that). The thread ends with
    the block."""
    import sqlite3

    sizes = {}
    for behind in (False, True):
        path = tmp_path / f"kb #{behind}?.sqlite"  # characters a file: URI must quote
        s = open_store(path)
        holder = sqlite3.connect(path)
        holder.execute("SELECT count(*) FROM tasks").fetchall()  # no snapshot kept after it
        before = path.stat().st_size
        s.add_tasks([record(f"f{i}.xml", f"T{i}", f"Act{i}", "Go") for i in range(300)])
        if behind:
            with s.checkpoints_behind() as checkpoint:
                assert _checkpoint_threads() == ["taskkb-checkpoint"]
                checkpoint()
                deadline = time.monotonic() + 30
                while path.stat().st_size == before and time.monotonic() < deadline:
                    time.sleep(0.01)
            assert _checkpoint_threads() == []
        s.close()
        sizes[behind] = (before, path.stat().st_size)
        # Nothing is lost either way: every task is read back through the held connection.
        assert holder.execute("SELECT count(*) FROM tasks").fetchone()[0] == 300
        holder.close()
    assert sizes[False][1] == sizes[False][0]
    assert sizes[True][1] > sizes[True][0]
    assert sorted(p.name for p in tmp_path.iterdir() if p.suffix == ".sqlite") == [
        "kb #False?.sqlite", "kb #True?.sqlite"]  # no other file made by the thread


def test_checkpoints_behind_do_nothing_without_a_sqlite_file(db_url: str) -> None:
    s = open_store(db_url)
    with s.checkpoints_behind() as checkpoint:
        s.add_tasks([record("a.xml", "A", "Go")])
        checkpoint()
        assert len(_checkpoint_threads()) == (1 if db_url.startswith("sqlite") else 0)
    assert _checkpoint_threads() == []
    s.close()
    assert open_store(db_url).count() == 1
    memory = open_store("sqlite://")
    with memory.checkpoints_behind() as checkpoint:
        checkpoint()
        assert _checkpoint_threads() == []
    memory.close()


def test_head_constant_matches_the_scripts() -> None:
    from alembic.script import ScriptDirectory

    from taskkb.store import alembic_config

    assert ScriptDirectory.from_config(alembic_config()).get_current_head() == SCHEMA_HEAD
    assert migrations_dir() == ROOT / "migrations"


def test_first_use_creates_the_schema(db_url: str) -> None:
    s = open_store(db_url)
    insp = sa.inspect(s.engine)
    assert TABLES | {"alembic_version"} <= set(insp.get_table_names())
    with s.engine.connect() as conn:
        version = conn.exec_driver_sql("SELECT version_num FROM alembic_version").scalar_one()
        assert version == SCHEMA_HEAD
        assert conn.exec_driver_sql("SELECT id, revision FROM meta").all() == [(1, 0)]
    assert s.count() == 0 and s.revision() == 0
    s.close()


def _migrate_with_alembic(url: str) -> None:
    """Every migration in turn, from an empty database (what a new database skips)."""
    from alembic import command

    engine = sa.create_engine(url)
    try:
        with engine.begin() as conn:
            command.upgrade(alembic_config(conn), "head")
    finally:
        engine.dispose()


def _schema_of(url: str) -> dict[str, Any]:
    """Everything the inspector says of each table, and the seed rows."""
    engine = sa.create_engine(url)
    try:
        insp = sa.inspect(engine)
        out: dict[str, Any] = {}
        for table in sorted(insp.get_table_names()):
            out[table] = {
                "columns": [(c["name"], str(c["type"]), c["nullable"], c.get("default"))
                            for c in insp.get_columns(table)],
                "pk": insp.get_pk_constraint(table),
                "fks": sorted(insp.get_foreign_keys(table), key=repr),
                "indexes": sorted(insp.get_indexes(table), key=lambda i: i["name"] or ""),
                "unique": sorted(insp.get_unique_constraints(table), key=repr),
                "checks": sorted((c["name"], " ".join(c["sqltext"].split()))
                                 for c in insp.get_check_constraints(table)),
            }
        with engine.connect() as conn:
            out["rows"] = (conn.exec_driver_sql("SELECT id, revision FROM meta").all(),
                           conn.exec_driver_sql("SELECT version_num FROM alembic_version").all())
            if engine.dialect.name == "sqlite":  # ids never reused: AUTOINCREMENT tables
                out["autoincrement"] = sorted(
                    name for name, sql in conn.exec_driver_sql(
                        "SELECT name, sql FROM sqlite_master WHERE type = 'table'")
                    if "AUTOINCREMENT" in sql.upper())
        return out
    finally:
        engine.dispose()


def test_migrations_build_exactly_the_models(db_url: str) -> None:
    """Alembic's autogenerate finds nothing to change: migration == taskkb.store.metadata."""
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    _migrate_with_alembic(db_url)
    engine = sa.create_engine(db_url)
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True})
        assert compare_metadata(ctx, metadata) == []
    engine.dispose()


def test_a_new_database_gets_the_schema_the_migrations_build(db_url: str) -> None:
    """A database with no tables is made from the models at once (no Alembic run); what
    that makes is what running every migration from 0001 makes, constraint by constraint."""
    assert upgrade(db_url) == UpgradeResult(None, SCHEMA_HEAD)
    made = _schema_of(db_url)
    assert made["autoincrement" if "autoincrement" in made else "rows"]
    engine = sa.create_engine(db_url)
    with engine.begin() as conn:
        metadata.drop_all(conn)
        conn.exec_driver_sql("DROP TABLE alembic_version")
        assert sa.inspect(conn).get_table_names() == []
    engine.dispose()
    _migrate_with_alembic(db_url)
    migrated = _schema_of(db_url)
    assert set(made) - {"rows", "autoincrement"} == TABLES | {"alembic_version"}
    assert made == migrated


def test_a_database_with_other_tables_is_not_taken_for_a_new_one(db_url: str) -> None:
    """Tables but no schema version: not ours, so not silently filled in (Alembic's first
    migration runs, and fails on the table it finds there)."""
    engine = sa.create_engine(db_url)
    with engine.begin() as conn:
        conn.exec_driver_sql("CREATE TABLE tasks (x INTEGER)")
    engine.dispose()
    with pytest.raises(TaskKBError):
        open_store(db_url)
    engine = sa.create_engine(db_url)
    assert sa.inspect(engine).get_table_names() == ["tasks"]
    engine.dispose()


def test_upgrade_is_idempotent(db_url: str) -> None:
    with pytest.raises(TaskKBError, match="taskkb db upgrade"):
        open_store(db_url, migrate=False)
    first = upgrade(db_url)
    assert (first.before, first.after) == (None, SCHEMA_HEAD)
    again = upgrade(db_url)
    assert (again.before, again.after) == (SCHEMA_HEAD, SCHEMA_HEAD)
    s = open_store(db_url, migrate=False)
    assert s.count() == 0
    assert sql_count(s, "meta") == 1  # the seed row was not inserted twice
    s.close()


def test_up_to_date_store_opens_without_alembic(db_url: str, tmp_path: Path) -> None:
    open_store(db_url).close()
    code = (
        "import sys; from taskkb.store import open_store; s = open_store(sys.argv[1]);"
        "print(s.count(), 'alembic' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, db_url],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    ).stdout.split()
    assert out == ["0", "False"]


def test_newer_schema_is_refused(db_url: str) -> None:
    s = open_store(db_url)
    with s.engine.begin() as conn:
        conn.exec_driver_sql("UPDATE alembic_version SET version_num = '9999'")
    s.close()
    with pytest.raises(TaskKBError, match="newer than this taskkb"):
        open_store(db_url)
    with pytest.raises(TaskKBError, match="newer than this taskkb"):
        upgrade(db_url)


# -- tasks --------------------------------------------------------------------------------


def test_record_from_tree_round_trips(store: Store) -> None:
    t = tree("Weld", "Pick", "Weld", subtree="Inspect")
    rec = TaskRecord.from_tree(
        t, "a.xml", source_xml="<root/>", category="welding", tags=["x", "y"], meta={"k": [1]}
    )
    assert rec.content_hash == t.content_hash and rec.canonical_json == t.canonical_json()
    before = datetime.now(UTC)
    [out] = store.add_tasks([rec])
    after = datetime.now(UTC)
    got = store.get_task(out.task_id)
    assert got is not None
    assert got.tree() == t
    assert before <= got.created_at <= after
    assert (got.tree_id, got.source, got.category, got.tags, got.meta, got.source_xml) == (
        "Weld", "a.xml", "welding", ("x", "y"), {"k": [1]}, "<root/>",
    )
    assert got.created_at.tzinfo is not None and got.created_at == got.updated_at


def test_records_packed_by_the_caller_store_what_plain_ones_do(db_url: str) -> None:
    """An ingest's workers hash and compress the texts (``packed_json``, ``packed_source``);
    the rows are byte for byte those the store makes from the plain texts, on both backends:
    the same compressed JSON, one shared source row per text, the same hashes and sizes."""
    import dataclasses
    import hashlib

    from taskkb.store.packing import PackedText, pack, unpack

    text = "<root>\u00e9 the file's text, shared by its two trees</root>"
    shared = PackedText.of(text)
    assert shared.hash == hashlib.sha256(text.encode("utf-8")).hexdigest()
    assert shared.size == len(text.encode("utf-8")) and unpack(shared.data) == text
    plain = [TaskRecord.from_tree(tree(n, "Pick", n), "f.xml", source_xml=text)
             for n in ("A", "B")]
    packed = [dataclasses.replace(r, packed_json=pack(r.canonical_json), packed_source=shared)
              for r in plain]
    query = ("SELECT t.tree_id, t.tree_json, t.content_hash, s.hash, s.size, s.data "
             "FROM tasks t JOIN sources s ON s.id = t.source_id ORDER BY t.id")
    rows = []
    for recs in (plain, packed):
        s = open_store(db_url)
        with s.transaction() as tx:
            tx.remove_tasks(s.task_ids())
            tx.add_tasks(recs)
        with s.engine.connect() as conn:
            rows.append([tuple(bytes(v) if isinstance(v, memoryview) else v for v in r)
                         for r in conn.exec_driver_sql(query)])
            assert conn.exec_driver_sql("SELECT count(*) FROM sources").scalar_one() == 1
        s.close()
    assert len(rows[0]) == 2 and rows[0] == rows[1]
    assert unpack(rows[1][0][1]) == plain[0].canonical_json
    # A packed text that is not of the record's own text is not trusted: the store packs
    # the record's text itself.
    s = open_store(db_url)
    other = dataclasses.replace(plain[0], tree_id="C", source="g.xml",
                                content_hash="c" * 64, packed_source=PackedText.of("<x/>"))
    [out] = s.add_tasks([other])
    assert s.get_task(out.task_id).source_xml == text
    s.close()


def test_new_ids_are_the_rows_ids_after_removals_and_a_tampered_sequence(db_url: str) -> None:
    """The ids add_tasks returns (on SQLite read from the AUTOINCREMENT sequence, on
    PostgreSQL drawn from the column's sequence before the COPY: without a lookup either
    way) are the ids the rows got, by content hash: after removals, and when the sequence
    was set by hand (on SQLite set back: then they are looked up)."""
    s = open_store(db_url)

    def check(recs: list[TaskRecord]) -> None:
        outs = s.add_tasks(recs)
        with s.engine.connect() as conn:
            by_hash = dict(conn.execute(sa.select(tasks.c.content_hash, tasks.c.id)).all())
        assert [o.task_id for o in outs] == [by_hash[r.content_hash] for r in recs]
        assert {o.status for o in outs} == {"stored"}

    check([record("a.xml", f"T{i}", "Pick", f"P{i}") for i in range(3)])
    with s.transaction() as tx:
        tx.remove_tasks(s.task_ids()[1:])
    check([record("b.xml", f"U{i}", "Place", f"Q{i}") for i in range(3)])
    assert s.task_ids()[1] == 4  # ids are never reused
    from taskkb.store.schema import sources
    from taskkb.store.sql import _insert_rows_with_ids

    with s.engine.begin() as conn:  # the ids come without a lookup on both backends
        made = _insert_rows_with_ids(conn, sources, [
            {"hash": f"{i:064x}", "size": 1, "data": b"x"} for i in (7, 8, 9)])
        got = dict(conn.execute(sa.select(sources.c.hash, sources.c.id).where(
            sources.c.size == 1)).all())
    assert made is not None and list(made) == [got[f"{i:064x}"] for i in (7, 8, 9)]
    if s.engine.dialect.name == "sqlite":
        with s.engine.begin() as conn:
            conn.exec_driver_sql("UPDATE sqlite_sequence SET seq = 1 WHERE name = 'tasks'")
        check([record("c.xml", f"V{i}", "Weld", f"R{i}") for i in range(3)])
    else:  # the ids come from the sequence, reserved before the COPY: it stays the source
        with s.engine.begin() as conn:
            conn.exec_driver_sql("SELECT setval(pg_get_serial_sequence('tasks', 'id'), 40)")
        check([record("c.xml", f"V{i}", "Weld", f"R{i}") for i in range(3)])
        assert s.task_ids()[-3:] == [41, 42, 43]
        with s.engine.begin() as conn:  # and the column's own default goes on after them
            made = conn.exec_driver_sql(
                "INSERT INTO tasks (tree_id, source, tags, meta, tree_json, content_hash, "
                "updated_at, created_at, from_stdin) SELECT tree_id, 'd.xml', tags, meta, "
                "tree_json, sha256(content_hash), updated_at, created_at, from_stdin "
                "FROM tasks WHERE id = 41 RETURNING id").scalar_one()
        assert made == 44
    s.close()


def test_batches_larger_than_one_lookup(store: Store) -> None:
    """Lookups by lists of keys go in chunks (100 values on PostgreSQL, 500 on SQLite):
    a batch over several chunks finds every stored task again, by content and by key."""
    from taskkb.store.sql import lookup_chunk

    with store.engine.connect() as conn:
        n = 2 * lookup_chunk(conn) + 7
    recs = [record(f"f{i % 3}.xml", f"T{i}", "Pick", f"P{i}") for i in range(n)]
    first = store.add_tasks(recs)
    assert {o.status for o in first} == {"stored"} and len({o.task_id for o in first}) == n
    again = store.add_tasks(recs)
    assert [o.status for o in again] == ["duplicate"] * n
    assert [o.task_id for o in again] == [o.task_id for o in first]
    got = store.get_tasks([o.task_id for o in first])
    assert [t.tree_id for t in got] == [r.tree_id for r in recs]


def test_dedup_by_content(store: Store) -> None:
    a = record("a.xml", "T", "Pick", "Place")
    same_elsewhere = TaskRecord.from_tree(tree("T", "Pick", "Place"), "b.xml")
    other = record("a.xml", "U", "Pick")
    first = store.add_tasks([a, other, a])  # in-batch duplicate too
    assert [o.status for o in first] == ["stored", "stored", "duplicate"]
    assert first[2].task_id == first[0].task_id != first[1].task_id
    second = store.add_tasks([same_elsewhere, other])
    assert [(o.status, o.task_id) for o in second] == [
        ("duplicate", first[0].task_id), ("duplicate", first[1].task_id),
    ]
    assert sql_count(store, "tasks") == 2 == store.count()
    found = store.ids_by_content_hash([a.content_hash, "0" * 64])
    assert found == {a.content_hash: first[0].task_id}


def test_changed_content_updates_in_place(store: Store) -> None:
    model = store.get_or_create_model(GLOVE)
    [old] = store.add_tasks([record("a.xml", "T", "Pick", "Place")])
    with store.transaction() as tx:
        tx.put_vectors("word", model.id, [old.task_id], np.ones((1, 4), np.float32))
        tx.put_vectors("sentence", model.id, [old.task_id], np.ones((1, 4), np.float32))
        tx.set_refs(old.task_id, {"Inspect": False})
    before = store.get_task(old.task_id)
    rev = store.revision()

    changed = record("a.xml", "T", "Pick", "Place", "Inspect")
    [out] = store.add_tasks([changed])
    assert (out.status, out.task_id) == ("updated", old.task_id)
    got = store.get_task(old.task_id)
    assert got is not None and before is not None
    assert got.content_hash == changed.content_hash != before.content_hash
    assert got.canonical_json == changed.canonical_json
    assert got.created_at == before.created_at and got.updated_at >= before.updated_at
    # no stale rows, no stale vectors, no stale references
    assert sql_count(store, "tasks") == 1
    assert sql_count(store, "embeddings") == 0
    assert sql_count(store, "subtree_refs") == 0
    assert store.removed_since(rev).tolist() == [old.task_id]
    # the old content is free again: storing it elsewhere is new, not a duplicate
    [back] = store.add_tasks([TaskRecord.from_tree(tree("T", "Pick", "Place"), "b.xml")])
    assert back.status == "stored"


def test_changed_content_that_exists_elsewhere_drops_the_old_row(store: Store) -> None:
    a1, b = store.add_tasks([record("a.xml", "T", "One"), record("b.xml", "T", "Two")])
    [out] = store.add_tasks([TaskRecord.from_tree(tree("T", "Two"), "a.xml")])
    assert (out.status, out.task_id, out.replaced) == ("duplicate", b.task_id, a1.task_id)
    assert store.get_task(a1.task_id) is None
    assert sql_count(store, "tasks") == 1
    assert store.sources_of(b.task_id) == ["a.xml", "b.xml"]


def test_content_shared_by_files_outlives_a_change_in_one(store: Store) -> None:
    model = store.get_or_create_model(GLOVE)
    [w, w2] = store.add_tasks([record("a.xml", "T", "Old"), record("b.xml", "T", "Old")])
    assert w2 == AddOutcome("duplicate", w.task_id)
    assert store.sources_of(w.task_id) == ["a.xml", "b.xml"]
    store.put_vectors("word", model.id, [w.task_id], np.ones((1, 4)))

    [new] = store.add_tasks([record("a.xml", "T", "New")])  # b.xml still holds "Old"
    assert new.status == "stored" and new.task_id != w.task_id
    kept = store.get_task(w.task_id)
    assert kept is not None and kept.content_hash == record("x", "T", "Old").content_hash
    assert kept.source == "b.xml"  # its primary source moved to a file that still holds it
    assert store.sources_of(w.task_id) == ["b.xml"]
    assert store.sources_of(new.task_id) == ["a.xml"]
    assert store.get_embeddings("word", model.id, [w.task_id])[0].tolist() == [w.task_id]
    assert [t.id for t in store.find_tasks(source="a.xml")] == [new.task_id]

    [last] = store.add_tasks([record("b.xml", "T", "Newer")])  # now nothing else holds it
    assert (last.status, last.task_id) == ("updated", w.task_id)
    assert sql_count(store, "embeddings") == 0


def test_replace_content_changes_the_task_for_every_file(store: Store) -> None:
    model = store.get_or_create_model(GLOVE)
    w, _ = store.add_tasks([record("a.xml", "T", "Old"), record("b.xml", "T", "Old")])
    other = store.add_tasks([record("c.xml", "T", "Other")])[0]
    store.put_vectors("word", model.id, [w.task_id], np.ones((1, 4)))
    new = tree("T", "Resolved")
    with store.transaction() as tx:
        out = tx.replace_content(w.task_id, new.canonical_json(), new.content_hash)
        assert out == AddOutcome("updated", w.task_id)
        same = tx.replace_content(w.task_id, new.canonical_json(), new.content_hash)
        assert same == AddOutcome("duplicate", w.task_id)
    got = store.get_task(w.task_id)
    assert got is not None and got.tree() == new
    assert store.sources_of(w.task_id) == ["a.xml", "b.xml"]
    assert sql_count(store, "embeddings") == 0
    # becoming a copy of another task merges the two
    o = store.get_task(other.task_id)
    assert o is not None
    with store.transaction() as tx:
        merged = tx.replace_content(w.task_id, o.canonical_json, o.content_hash)
    assert merged == AddOutcome("duplicate", other.task_id, w.task_id)
    assert store.get_task(w.task_id) is None
    assert store.sources_of(other.task_id) == ["a.xml", "b.xml", "c.xml"]
    with pytest.raises(ValueError), store.transaction() as tx:
        tx.replace_content(10**6, "{}", "0" * 64)


def test_a_key_moving_in_one_batch_keeps_what_another_key_holds(store: Store) -> None:
    w, x = store.add_tasks([record("a.xml", "T", "W"), record("c.xml", "T", "X")])
    out = store.add_tasks([record("b.xml", "T", "W"), record("a.xml", "T", "X")])
    assert out[0] == AddOutcome("duplicate", w.task_id)
    assert out[1] == AddOutcome("duplicate", x.task_id)  # nothing replaced: b.xml holds W
    assert store.sources_of(w.task_id) == ["b.xml"]
    assert store.sources_of(x.task_id) == ["a.xml", "c.xml"]
    assert sql_count(store, "tasks") == 2


def _hashes_by_id(conn: sa.Connection) -> dict[int, str]:
    """``tasks.content_hash`` by id, as hex (PostgreSQL stores the bytes: schema 0003)."""
    t = metadata.tables["tasks"]
    return dict(conn.execute(sa.select(t.c.id, t.c.content_hash)).all())


def test_random_batches_agree_with_a_plain_model(store: Store) -> None:
    """Whatever the order: every file's current tree and every tree read from stdin is
    stored, once, and nothing else is."""
    import random

    rng = random.Random(3)
    files: dict[tuple[str, str], str] = {}  # (file, tree ID) -> content hash, as last read
    stdin: set[str] = set()
    for _ in range(40):
        batch = []
        for _ in range(rng.randint(1, 6)):
            src = rng.choice(["a.xml", "b.xml", "c.xml", "-"])
            rec = record(src, rng.choice("TU"), rng.choice("PQR"))
            batch.append(rec)
            if src == "-":
                stdin.add(rec.content_hash)
            else:
                files[(src, rec.tree_id)] = rec.content_hash
        out = store.add_tasks(batch)
        with store.engine.connect() as conn:
            stored = _hashes_by_id(conn)
            keys = {
                (src, tid): stored[i]
                for src, tid, i in conn.exec_driver_sql(
                    "SELECT source, tree_id, task_id FROM task_sources"
                )
            }
            primary = dict(conn.exec_driver_sql("SELECT id, source FROM tasks").all())
        holders = {i: store.sources_of(i) for i in stored}
        pinned = {h for i, h in stored.items() if holders[i][:1] == ["-"]}
        assert all(primary[i] in holders[i] for i in stored)  # tasks.source still holds it
        assert keys == files
        assert pinned == stdin
        assert set(stored.values()) == set(files.values()) | stdin
        assert len(stored) == len(set(stored.values()))
        for rec, o in zip(batch, out, strict=True):  # each outcome names the record's content
            if rec.source == "-" or files[(rec.source, rec.tree_id)] == rec.content_hash:
                assert stored[o.task_id] == rec.content_hash


def test_content_read_from_stdin_is_kept(store: Store) -> None:
    [w] = store.add_tasks([record("a.xml", "T", "Old")])
    [dup] = store.add_tasks([record("-", "T", "Old")])
    assert (dup.status, dup.task_id) == ("duplicate", w.task_id)
    assert store.sources_of(w.task_id) == ["-", "a.xml"]
    [new] = store.add_tasks([record("a.xml", "T", "New")])
    assert new.status == "stored"
    assert store.get_task(w.task_id) is not None
    assert [t.id for t in store.find_tasks(source="-")] == [w.task_id]
    assert store.prune_source("a.xml") == [new.task_id]
    assert [t.id for t in store.find_tasks()] == [w.task_id]


def test_hashes_moving_between_rows_in_one_batch(store: Store) -> None:
    w, u = store.add_tasks([record("w.xml", "W", "H1"), record("u.xml", "U", "H2")])
    h1 = tree("W", "H1")  # W's content now
    batch = [
        record("w.xml", "W", "H5"),  # W gives up H1's content...
        TaskRecord("U", "u.xml", h1.canonical_json(), h1.content_hash),  # ...U takes it...
        record("w.xml", "W", "H6"),  # ...and W changes again
    ]
    out = store.add_tasks(batch)
    assert [o.status for o in out] == ["updated", "updated", "updated"]
    assert [o.task_id for o in out] == [w.task_id, u.task_id, w.task_id]
    with store.engine.connect() as conn:
        rows = _hashes_by_id(conn)
    assert rows == {w.task_id: batch[2].content_hash, u.task_id: h1.content_hash}


def test_stdin_trees_are_never_updated_by_id(store: Store) -> None:
    out = store.add_tasks([record("-", "Main", "A")])
    out += store.add_tasks([record("-", "Main", "B")])
    assert [o.status for o in out] == ["stored", "stored"]
    assert store.count() == 2


def test_find_and_get(store: Store) -> None:
    out = store.add_tasks(
        [
            record("a.xml", "T", "A", category="cooking"),
            record("b.xml", "T", "B", category="welding"),
            record("b.xml", "U", "C", category="welding"),
        ]
    )
    ids = [o.task_id for o in out]
    assert [t.id for t in store.tasks_by_tree_id("T")] == ids[:2]
    assert [t.id for t in store.find_tasks(category="welding")] == ids[1:]
    assert [t.id for t in store.find_tasks(source="b.xml", tree_id="U")] == [ids[2]]
    assert [t.id for t in store.get_tasks([ids[2], 10**6, ids[0]])] == [ids[2], ids[0]]
    assert store.get_task(10**6) is None


def test_prune_source(store: Store) -> None:
    t, u, v = store.add_tasks(
        [record("a.xml", "T", "A"), record("a.xml", "U", "B"), record("a.xml", "V", "C")]
    )
    store.add_tasks([record("b.xml", "V", "C")])  # b.xml holds V too
    assert store.prune_source("a.xml", {"T"}) == [u.task_id]
    assert [x.tree_id for x in store.find_tasks(source="a.xml")] == ["T"]
    kept = store.get_task(v.task_id)
    assert kept is not None and kept.source == "b.xml"
    assert store.prune_source("a.xml") == [t.task_id]  # the file is gone
    assert store.prune_source("a.xml") == []
    with pytest.raises(ValueError):
        store.prune_source("-", set())


def test_add_files_is_add_tasks_then_prune_sources(store: Store) -> None:
    """add_files (the prune without reading the files' keys again) leaves what add_tasks
    followed by prune_sources leaves, step by step: trees that left a file, a file of the
    prune that the batch does not give (emptied), a tree given but not kept, a tree another
    file holds too. Both ways run on one store, on files and contents of their own."""

    def batches(p: str) -> list[tuple[list[TaskRecord], dict[str, set[str]]]]:
        def r(src: str, tid: str) -> TaskRecord:
            return record(f"{p}{src}", tid, f"{p}{tid}Act")  # a tree ID, one content

        return [
            ([r("f1", "T"), r("f1", "U"), r("f1", "V"), r("f2", "W"), r("f3", "Z")],
             {f"{p}f1": {"T", "U", "V"}, f"{p}f2": {"W"}, f"{p}f3": {"Z"}}),
            ([r("f1", "T"), r("f2", "W"), r("f2", "X"), r("f4", "U")],
             {f"{p}f1": {"T"}, f"{p}f2": {"W", "X"}, f"{p}f3": set(), f"{p}f4": {"U"}}),
            ([r("f1", "T"), r("f1", "Q"), r("f2", "X")],
             {f"{p}f1": {"T"}, f"{p}f2": {"X"}}),
        ]

    def state(p: str) -> list[tuple[str, str, str]]:
        with store.engine.connect() as conn:
            rows = conn.exec_driver_sql(
                "SELECT o.source, o.tree_id, t.tree_id FROM task_sources o "
                "JOIN tasks t ON t.id = o.task_id").all()
        return sorted((src[len(p):], tid, own) for src, tid, own in rows if src.startswith(p))

    seen = {}
    for p, together in (("a/", True), ("b/", False)):
        steps = []
        for recs, keep in batches(p):
            with store.transaction() as tx:
                if together:
                    outs, removed = tx.add_files(recs, keep)
                else:
                    outs = tx.add_tasks(recs)
                    removed = tx.prune_sources(keep)
            steps.append(([o.status for o in outs], len(removed), state(p)))
        seen[together] = steps
    assert seen[True] == seen[False]
    # V and Z go (U stays: f4 holds it now), then W and Q (given, but not kept)
    assert [n for _, n, _ in seen[True]] == [0, 2, 2]
    assert [k[:2] for k in seen[True][-1][2]] == [("f1", "T"), ("f2", "X"), ("f4", "U")]
    with pytest.raises(ValueError), store.transaction() as tx:
        tx.add_files([], {"-": set()})


def test_add_files_equals_add_tasks_then_prune_sources_on_random_batches(
        tmp_path: Path) -> None:
    """Twin stores, the same seeded random batches (files, standard input, repeated and
    moving trees, files kept but not given, trees given but not kept, lookups in chunks of
    1, 2 and 500): add_files on one, add_tasks then prune_sources on the other. Outcomes,
    removed ids and every task, holding and removal row agree after every batch."""
    import random

    def rows(s: Store) -> tuple[list[Any], ...]:
        with s.engine.connect() as conn:
            return tuple(sorted(conn.exec_driver_sql(q).all()) for q in (
                "SELECT id, tree_id, source, content_hash, from_stdin, source_id FROM tasks",
                "SELECT source, tree_id, task_id FROM task_sources",
                "SELECT task_id, seq FROM removals"))

    files, tids, acts = [f"f{i}" for i in range(5)], list("ABCDEF"), list("PQRSTU")
    for seed in range(12):
        rnd = random.Random(seed)
        a = open_store(f"sqlite:///{tmp_path / f'a{seed}.sqlite'}")
        b = open_store(f"sqlite:///{tmp_path / f'b{seed}.sqlite'}")
        try:
            for _ in range(10):
                recs = [record(rnd.choice([*files, "-"]), rnd.choice(tids), rnd.choice(acts))
                        for _ in range(rnd.randint(0, 9))]
                keep: dict[str, set[str]] = {}
                for f in rnd.sample(files, rnd.randint(0, 5)):
                    given = {r.tree_id for r in recs if r.source == f}
                    ids = given | set(rnd.sample(tids, rnd.randint(0, 2)))
                    if given and rnd.random() < 0.3:
                        ids.discard(rnd.choice(sorted(given)))
                    keep[f] = ids if rnd.random() < 0.7 else set(rnd.sample(tids, 2))
                chunk = rnd.choice([1, 2, 500])
                with a.transaction() as tx:
                    tx._chunk = chunk
                    got, removed = tx.add_files(recs, keep)
                with b.transaction() as tx:
                    tx._chunk = chunk
                    want, removed_b = tx.add_tasks(recs), tx.prune_sources(keep)
                assert (got, sorted(removed)) == (want, sorted(removed_b)), seed
                assert rows(a) == rows(b), seed
        finally:
            a.close()
            b.close()


def test_remove_cascades(store: Store) -> None:
    model = store.get_or_create_model(GLOVE)
    keep, gone = store.add_tasks([record("a.xml", "K", "A"), record("a.xml", "G", "B")])
    with store.transaction() as tx:
        tx.put_vectors("word", model.id, [keep.task_id, gone.task_id], np.eye(2, 4))
        tx.set_refs_many({keep.task_id: ["X"], gone.task_id: {"X": False, "Y": True}})
    rev = store.revision()
    assert store.remove_task(gone.task_id) is True
    assert store.remove_task(gone.task_id) is False
    assert store.get_task(gone.task_id) is None
    assert sql_count(store, "embeddings", f"WHERE task_id = {gone.task_id}") == 0
    assert sql_count(store, "subtree_refs", f"WHERE task_id = {gone.task_id}") == 0
    assert sql_count(store, "embeddings") == 1 and sql_count(store, "subtree_refs") == 1
    assert store.removed_since(rev).tolist() == [gone.task_id]
    # ids are never reused, even after deleting the highest one
    [new] = store.add_tasks([record("a.xml", "N", "C")])
    assert new.task_id > gone.task_id


# -- transactions -------------------------------------------------------------------------


def test_batch_fails_as_a_whole(store: Store) -> None:
    good = [record("a.xml", f"T{i}", f"A{i}") for i in range(5)]
    broken = TaskRecord(None, "a.xml", "{}", "f" * 64)  # type: ignore[arg-type]  # NOT NULL
    rev = store.revision()
    with pytest.raises(sa.exc.IntegrityError):
        store.add_tasks([*good, broken])
    assert sql_count(store, "tasks") == 0 and store.revision() == rev

    # tasks + vectors of one batch: a bad vector row (unknown model) undoes the tasks too
    model = store.get_or_create_model(GLOVE)
    rev = store.revision()
    with pytest.raises(sa.exc.IntegrityError), store.transaction() as tx:
        out = tx.add_tasks(good)
        ids = [o.task_id for o in out]
        tx.put_vectors("word", model.id, ids, np.ones((5, 4)))
        tx.put_vectors("word", model.id + 999, ids[-1:], np.ones((1, 4)))
    assert sql_count(store, "tasks") == 0 and sql_count(store, "embeddings") == 0
    assert store.revision() == rev

    with pytest.raises(KeyboardInterrupt), store.transaction() as tx:
        tx.add_tasks(good)
        raise KeyboardInterrupt  # Ctrl-C mid-batch
    assert sql_count(store, "tasks") == 0

    assert [o.status for o in store.add_tasks(good)] == ["stored"] * 5  # the re-run


def test_revision_counts_committed_changes(store: Store) -> None:
    r0 = store.revision()
    model = store.get_or_create_model(GLOVE)
    r1 = store.revision()
    assert r1 == r0 + 1
    assert store.get_or_create_model(GLOVE) == model and store.revision() == r1
    [a] = store.add_tasks([record("a.xml", "T", "A")])
    r2 = store.revision()
    assert r2 == r1 + 1
    store.add_tasks([record("a.xml", "T", "A")])  # the same file again: nothing changed
    with store.transaction():
        pass
    assert store.revision() == r2
    store.put_vectors("word", model.id, [a.task_id], np.ones((1, 4)))
    assert store.revision() == r2 + 1
    assert store.embedding_stats("word", model.id).max_seq == r2 + 1
    store.remove_task(a.task_id)
    assert store.revision() == r2 + 2


# -- models and vectors -------------------------------------------------------------------


def test_models(store: Store) -> None:
    a = store.get_or_create_model(GLOVE)
    b = store.get_or_create_model(Identity(GLOVE.name, GLOVE.dim, "b" * 64))
    assert a.id != b.id and (a.name, a.dim, a.checksum) == (GLOVE.name, 4, GLOVE.checksum)
    assert store.models() == [a, b]
    [t] = store.add_tasks([record("a.xml", "T", "A")])
    with pytest.raises(ValueError, match="dim"):
        store.put_vectors("word", a.id, [t.task_id], np.ones((1, 3)))


def test_vectors_round_trip_bit_exactly(store: Store) -> None:
    rng = np.random.default_rng(7)
    n, d = 40, 4
    model = store.get_or_create_model(GLOVE)
    out = store.add_tasks([record("v.xml", f"T{i}", f"A{i}") for i in range(n)])
    ids = [o.task_id for o in out]
    x = rng.standard_normal((n, d)).astype(np.float32) * 1e3
    x[0] = [np.float32(1e-45), -0.0, np.finfo(np.float32).max, np.finfo(np.float32).tiny]
    x[1] = 0.0
    store.put_embeddings(EmbeddingRow(i, "word", model.id, v) for i, v in zip(ids, x, strict=True))
    got_ids, got = store.get_embeddings("word", model.id, ids[::-1])
    assert got_ids.tolist() == ids and got.dtype == np.float32
    assert np.array_equal(got.view(np.uint32), x.view(np.uint32))
    [(it_ids, it_x)] = list(store.iter_embeddings("word", model.id))
    assert it_ids.tolist() == ids and np.array_equal(it_x.view(np.uint32), x.view(np.uint32))
    with store.engine.connect() as conn:
        norms = dict(conn.exec_driver_sql("SELECT task_id, norm FROM embeddings").all())
        blob = conn.exec_driver_sql(f"SELECT vector FROM embeddings WHERE task_id = {ids[2]}")
        raw = bytes(blob.scalar_one())
    expected = np.sqrt((x.astype(np.float64) ** 2).sum(axis=1))
    assert [norms[i] for i in ids] == pytest.approx(expected.tolist(), rel=1e-12)
    assert raw == x[2].astype("<f4").tobytes()  # float32, little-endian


def test_put_replaces_the_vector_of_the_same_method_and_model(store: Store) -> None:
    model = store.get_or_create_model(GLOVE)
    [t] = store.add_tasks([record("a.xml", "T", "A")])
    store.put_vectors("word", model.id, [t.task_id], np.full((1, 4), 1.0))
    store.put_vectors("sentence", model.id, [t.task_id], np.full((1, 4), 3.0))
    rev = store.revision()
    store.put_vectors("word", model.id, [t.task_id], np.full((1, 4), 2.0))
    assert sql_count(store, "embeddings") == 2
    assert store.get_embeddings("word", model.id, [t.task_id])[1].tolist() == [[2.0] * 4]
    assert store.get_embeddings("sentence", model.id, [t.task_id])[1].tolist() == [[3.0] * 4]
    [(new_ids, _)] = list(store.iter_embeddings("word", model.id, since=rev))
    assert new_ids.tolist() == [t.task_id]
    assert list(store.iter_embeddings("sentence", model.id, since=rev)) == []


def test_iter_embeddings_in_chunks(store: Store) -> None:
    model = store.get_or_create_model(GLOVE)
    out = store.add_tasks([record("c.xml", f"T{i}", f"A{i}") for i in range(25)])
    ids = [o.task_id for o in out]
    x = np.arange(100, dtype=np.float32).reshape(25, 4)
    store.put_vectors("word", model.id, ids, x)
    chunks = list(store.iter_embeddings("word", model.id, batch=7))
    assert [len(c[0]) for c in chunks] == [7, 7, 7, 4]
    assert np.concatenate([c[0] for c in chunks]).tolist() == ids
    assert np.array_equal(np.concatenate([c[1] for c in chunks]), x)
    tail = list(store.iter_embeddings("word", model.id, after_id=ids[19], batch=100))
    assert [c[0].tolist() for c in tail] == [ids[20:]]
    assert np.array_equal(tail[0][1], x[20:])
    stats = store.embedding_stats("word", model.id)
    assert (stats.count, stats.max_task_id) == (25, ids[-1])
    assert store.max_embedding_id("word", model.id) == ids[-1]
    assert list(store.iter_embeddings("sentence", model.id)) == []


# -- sub-tree references ------------------------------------------------------------------


def test_subtree_refs(store: Store) -> None:
    a, b, c = store.add_tasks([record("a.xml", n, n) for n in ("A", "B", "C")])
    with store.transaction() as tx:
        tx.set_refs(a.task_id, ["Grasp", "Inspect"])
        tx.set_refs(b.task_id, {"Grasp": True})
    assert store.tasks_referring_to("Grasp") == [a.task_id, b.task_id]
    assert store.tasks_referring_to("Grasp", unresolved_only=True) == [a.task_id]
    assert store.unresolved_refs() == ["Grasp", "Inspect"]
    store.set_refs(a.task_id, {"Grasp": True, "Inspect": True})  # "Grasp" arrived
    assert store.unresolved_refs() == []
    assert store.refs_of(a.task_id) == {"Grasp": True, "Inspect": True}
    assert store.tasks_referring_to("Nothing") == [] and store.refs_of(c.task_id) == {}


# -- concurrency --------------------------------------------------------------------------

N_BATCHES, PER_BATCH = 20, 10


def _writer(url: str, worker: int, barrier: Any) -> tuple[list[str], float, float]:
    """One of two processes: batches half of its own trees, half shared with the other."""
    barrier.wait(timeout=60)
    started = time.time()
    s = open_store(url)  # both may find a brand-new database: migrations race too
    model = s.get_or_create_model(GLOVE)
    statuses: list[str] = []
    for b in range(N_BATCHES):
        batch = []
        for i in range(PER_BATCH):
            owner = worker if i % 2 else "shared"
            batch.append(record(f"{owner}-{b}.xml", f"T{i}", f"{owner}", f"B{b}", f"I{i}"))
        with s.transaction() as tx:
            out = tx.add_tasks(batch)
            fresh = [o.task_id for o in out if o.status != "duplicate"]
            tx.put_vectors("word", model.id, fresh, np.ones((len(fresh), 4)))
        statuses += [o.status for o in out]
    s.close()
    return statuses, started, time.time()


def test_two_processes_write_at_once(db_url: str) -> None:
    ctx = multiprocessing.get_context("spawn")
    with ctx.Manager() as manager, ctx.Pool(2) as pool:
        barrier = manager.Barrier(2)
        runs = pool.starmap(_writer, [(db_url, 0, barrier), (db_url, 1, barrier)], 1)
    results = [statuses for statuses, _, _ in runs]
    assert max(start for _, start, _ in runs) < min(end for _, _, end in runs)  # overlapped
    shared = N_BATCHES * PER_BATCH // 2
    own = N_BATCHES * (PER_BATCH - PER_BATCH // 2)
    expected = shared + 2 * own
    stored = sum(r.count("stored") for r in results)
    duplicates = sum(r.count("duplicate") for r in results)
    assert (stored, duplicates) == (expected, shared)  # each shared tree stored exactly once
    s = open_store(db_url)
    assert sql_count(s, "tasks") == expected
    assert sql_count(s, "embeddings") == expected
    assert sql_count(s, "models") == 1
    s.close()


# -- an installed wheel -------------------------------------------------------------------


def test_installed_wheel_migrates_a_new_store(tmp_path: Path) -> None:
    """Build the wheel, install it in a fresh venv and open a store from elsewhere."""
    src = tmp_path / "src"
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("taskkb", "migrations"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    shutil.copy2(ROOT / "pyproject.toml", src)
    for name in ("README.md", "LICENSE"):
        if (ROOT / name).exists():
            shutil.copy2(ROOT / name, src)
    if not (src / "README.md").exists():  # pyproject.toml names one
        (src / "README.md").write_text("taskkb\n")
    dist = tmp_path / "dist"
    pip = [sys.executable, "-m", "pip", "-q", "--disable-pip-version-check"]
    subprocess.run(
        [*pip, "wheel", str(src), "--no-deps", "--no-build-isolation", "-w", str(dist)],
        check=True,
        cwd=tmp_path,
        capture_output=True,
    )
    [wheel] = dist.glob("taskkb-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = {f"taskkb/{p.relative_to(ROOT / 'taskkb').as_posix()}" for p in
                (ROOT / "taskkb").rglob("*.py") if "__pycache__" not in p.parts}
    expected |= {f"taskkb/migrations/{p.relative_to(ROOT / 'migrations').as_posix()}" for p in
                 (ROOT / "migrations").rglob("*") if p.suffix in (".py", ".mako")
                 and "__pycache__" not in p.parts}
    missing = sorted(expected - names)
    assert not missing, f"not in the wheel (list the package in pyproject.toml): {missing}"

    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    subprocess.run(
        [*pip, "--python", str(python), "install", "--no-deps", "--no-index", str(wheel)],
        check=True,
        capture_output=True,
    )
    # The dependencies come from the environment running this test, whatever it is (a
    # virtualenv, a system interpreter): its site directories, listed after the new venv's
    # own in a .pth file (plain paths: .pth files there, such as an editable install of
    # taskkb, are not run, so only the wheel provides taskkb).
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True, capture_output=True, text=True,
    ).stdout.strip()
    parent_sites = [*site.getsitepackages()]
    if site.ENABLE_USER_SITE and site.getusersitepackages() in sys.path:
        parent_sites.append(site.getusersitepackages())
    (Path(purelib) / "parent-env.pth").write_text(
        "".join(f"{p}\n" for p in parent_sites if Path(p).is_dir()))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    code = (
        "import json, sys, sqlalchemy as sa, taskkb\n"
        "from taskkb.store import open_store, migrations_dir, TaskRecord\n"
        "s = open_store(sys.argv[1])\n"
        "out = s.add_tasks([TaskRecord('T', 'a.xml', '{}', 'ab' * 32)])\n"
        "print(json.dumps({'pkg': taskkb.__file__, 'mig': str(migrations_dir()),\n"
        "  'tables': sa.inspect(s.engine).get_table_names(), 'status': out[0].status}))\n"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "TASKKB_DB")}
    proc = subprocess.run(
        [str(python), "-c", code, "kb.sqlite"],
        cwd=elsewhere,
        env=env,
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    assert Path(got["pkg"]).is_relative_to(venv) and Path(got["mig"]).is_relative_to(venv)
    assert TABLES | {"alembic_version"} <= set(got["tables"])
    assert got["status"] == "stored" and (elsewhere / "kb.sqlite").is_file()


def test_bulk_insert_memo_keeps_values_of_equal_hash_apart() -> None:
    """The bulk insert converts repeated values once; True, 1, 1.0 and 0.0, -0.0 (equal, and
    hashing alike) must stay themselves, at any depth."""
    import json as _json

    from taskkb.store.sql import _memoized

    calls: list[object] = []

    def dumps(value: object) -> str:
        calls.append(value)
        return _json.dumps(value)

    convert = _memoized(dumps)
    values = [{"main": True}, {"main": 1}, {"main": 1.0}, {"main": True}, ["a"], ("a",),
              {"n": [1, 2]}, {"n": [1, 2]}, {"a": 1, "b": 2}, {"b": 2, "a": 1},
              {"x": 0.0}, {"x": -0.0}, [(1,)], [(True,)], {True: 1}, {1: 1}]
    assert [convert(v) for v in values] == [_json.dumps(v) for v in values]
    # The second {"main": True} and the second {"n": [1, 2]} came from the memo.
    assert len(calls) == len(values) - 2
    calls.clear()
    with pytest.raises(TypeError):  # unhashable inside: handed on (json refuses a set)
        convert({"s": {1, 2}})
    assert len(calls) == 1


def test_light_reads_agree_with_the_full_rows(store: Store) -> None:
    """The light forms (summaries, ids) give exactly the fields of the full rows, by
    category and limit, on SQLite and PostgreSQL."""
    records = [record("a.xml", f"T{i}", f"A{i}", category="welding" if i % 2 else "cooking",
                      tags=[f"t{i}", "x"]) for i in range(9)]
    store.add_tasks(records)
    for category in (None, "welding", "cooking", "none"):
        for limit in (None, 3):
            full = store.find_tasks(category=category, limit=limit)
            light = store.find_summaries(category=category, limit=limit)
            assert [(t.id, t.tree_id, t.category, t.source, t.tags) for t in full] == \
                [(t.id, t.tree_id, t.category, t.source, t.tags) for t in light]
        assert store.task_ids(category=category) == [
            t.id for t in store.find_tasks(category=category)]
    ids = [t.id for t in store.find_tasks()]
    picked = [ids[4], ids[0], 99_999, ids[4]]
    summaries = store.get_task_summaries(picked)
    assert [s.id for s in summaries] == [ids[4], ids[0]]  # asked order, unknown left out
    assert [(s.tree_id, s.tags) for s in summaries] == [
        (t.tree_id, t.tags) for t in store.get_tasks([ids[4], ids[0]])]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the XDG rules are Linux's")
@pytest.mark.parametrize("xdg", [None, "", "   ", "/srv/xdg-here"])
def test_user_dirs_are_platformdirs_own(monkeypatch: pytest.MonkeyPatch, xdg: str | None
                                         ) -> None:
    """``location.user_dir`` computes on Linux what platformdirs gives (without its
    import), for the cache and the data directory, with the XDG variables unset, blank or
    set."""
    import platformdirs

    from taskkb.location import user_dir

    for var in ("XDG_CACHE_HOME", "XDG_DATA_HOME"):
        if xdg is None:
            monkeypatch.delenv(var, raising=False)
        else:
            monkeypatch.setenv(var, xdg)
    monkeypatch.delenv("ANDROID_DATA", raising=False)
    assert user_dir("cache") == Path(platformdirs.user_cache_dir("taskkb"))
    assert user_dir("data") == Path(platformdirs.user_data_dir("taskkb"))
