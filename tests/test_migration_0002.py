"""Migration 0002 (one copy of each source, compressed trees) on a populated 0001 database.

``fixtures/kb-0001.sqlite`` was written by taskkb before 0002 (``fixtures/make_kb_0001.py``
says how). Every row of it is read here with plain ``sqlite3`` as 0001 stored it; after the
upgrade the same rows are rebuilt from the 0002 tables (sources joined, texts unpacked with
``zstandard`` directly) and through the store's own API, and must be identical.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import sqlalchemy as sa
import zstandard

from taskkb.store import SCHEMA_HEAD, alembic_config, open_store, upgrade

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "kb-0001.sqlite"

_TASK_COLS = ("id", "tree_id", "source", "category", "tags", "meta", "canonical_json",
              "source_xml", "content_hash", "from_stdin", "created_at", "updated_at")
_OTHER = {
    "task_sources": "SELECT source, tree_id, task_id FROM task_sources",
    # Without the surrogate id, which migration 0004 drops (nothing refers to it).
    "embeddings": "SELECT task_id, method, model_id, dim, vector, norm, seq FROM embeddings",
    "subtree_refs": "SELECT task_id, ref_id, resolved FROM subtree_refs",
    "removals": "SELECT id, task_id, seq FROM removals",
    "models": "SELECT id, name, dim, checksum, created_at FROM models",
    "meta": "SELECT id, revision FROM meta",
}


def _norm(value: Any) -> Any:
    """One form for a value read by either driver (JSON text, dates, bools, blobs)."""
    if isinstance(value, memoryview):
        return bytes(value)
    if isinstance(value, datetime):
        value = value if value.tzinfo else value.replace(tzinfo=UTC)
        return value.astimezone(UTC).isoformat()
    if isinstance(value, bool):
        return int(value)
    return value


def _rows_0001(con: sqlite3.Connection) -> dict[str, list[tuple]]:
    """Every row of a 0001 SQLite file, as stored."""
    out = {name: sorted(con.execute(sql).fetchall()) for name, sql in _OTHER.items()}
    tasks = con.execute(f"SELECT {', '.join(_TASK_COLS)} FROM tasks ORDER BY id").fetchall()
    out["tasks"] = [_task_row(r) for r in tasks]
    return out


def _task_row(r: tuple) -> tuple:
    values = dict(zip(_TASK_COLS, r, strict=True))
    for key in ("tags", "meta"):
        if isinstance(values[key], str):
            values[key] = json.loads(values[key])
        values[key] = json.dumps(values[key], sort_keys=True)
    for key in ("created_at", "updated_at"):
        v = values[key]
        values[key] = _norm(datetime.fromisoformat(v) if isinstance(v, str) else v)
    values["from_stdin"] = int(bool(values["from_stdin"]))
    return tuple(values[c] for c in _TASK_COLS)


def _unpack(data: Any) -> str | None:
    if data is None:
        return None
    return zstandard.ZstdDecompressor().decompress(bytes(data)).decode("utf-8")


def _rows_0002(engine: sa.Engine) -> dict[str, list[tuple]]:
    """The 0001 rows rebuilt from a 0002 database: sources joined, texts unpacked."""
    with engine.connect() as conn:
        out = {name: sorted(tuple(_norm(v) for v in r) for r in conn.exec_driver_sql(sql))
               for name, sql in _OTHER.items()}
        if engine.dialect.name == "sqlite":  # timestamps: as text, like 0001 read them
            out["models"] = sorted(conn.exec_driver_sql(_OTHER["models"]).fetchall())
        rows = conn.exec_driver_sql(
            "SELECT t.id, t.tree_id, t.source, t.category, t.tags, t.meta, t.tree_json, "
            "s.data, t.content_hash, t.from_stdin, t.created_at, t.updated_at "
            "FROM tasks t LEFT JOIN sources s ON s.id = t.source_id ORDER BY t.id").fetchall()
    tasks = []
    for r in rows:
        r = list(r)
        r[6], r[7] = _unpack(r[6]), _unpack(r[7])
        if isinstance(r[8], bytes | memoryview):  # PostgreSQL at 0003 stores the hash's bytes
            r[8] = bytes(r[8]).hex()
        tasks.append(_task_row(tuple(r)))
    out["tasks"] = tasks
    return out


def _copy_fixture(tmp_path: Path) -> Path:
    db = tmp_path / "kb.sqlite"
    shutil.copy(FIXTURE, db)
    return db


def _check_sqlite_file(db: Path) -> None:
    con = sqlite3.connect(db)
    try:
        assert con.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        assert con.execute("PRAGMA foreign_key_check").fetchall() == []
    finally:
        con.close()


def test_the_fixture_is_a_populated_0001_database() -> None:
    con = sqlite3.connect(f"file:{FIXTURE}?mode=ro", uri=True)
    try:
        assert con.execute("SELECT version_num FROM alembic_version").fetchone() == ("0001",)
        rows = _rows_0001(con)
        seq = con.execute("SELECT seq FROM sqlite_sequence WHERE name = 'tasks'").fetchone()[0]
    finally:
        con.close()
    tasks = rows["tasks"]
    ids = [t[0] for t in tasks]
    assert len(tasks) >= 30 and seq > max(ids)  # the newest task was removed
    assert {r[1] for r in rows["embeddings"]} == {"word", "typed", "sentence"}
    assert any(t[9] for t in tasks)  # from standard input
    assert any(r[2] for r in rows["subtree_refs"])  # a resolved sub-tree link
    assert rows["removals"]
    per_task: dict[int, int] = {}
    for _, _, task_id in rows["task_sources"]:
        per_task[task_id] = per_task.get(task_id, 0) + 1
    assert max(per_task.values()) >= 2  # one task, two files
    texts = [t[7] for t in tasks if t[7] is not None]
    assert len(set(texts)) < len(texts)  # several trees of one file share its text


def test_upgrade_of_the_0001_sqlite_fixture_is_lossless(tmp_path: Path) -> None:
    db = _copy_fixture(tmp_path)
    con = sqlite3.connect(db)
    before = _rows_0001(con)
    seq = con.execute("SELECT seq FROM sqlite_sequence WHERE name = 'tasks'").fetchone()[0]
    distinct = len({t[7] for t in before["tasks"] if t[7] is not None})
    con.close()
    result = upgrade(str(db))
    assert (result.before, result.after) == ("0001", SCHEMA_HEAD)
    _check_sqlite_file(db)
    # One copy per file, compressed, and the copied table's old pages given back (VACUUM).
    assert db.stat().st_size < FIXTURE.stat().st_size
    engine = sa.create_engine(f"sqlite:///{db}")
    try:
        assert _rows_0002(engine) == before
        with engine.connect() as conn:
            assert conn.exec_driver_sql("SELECT COUNT(*) FROM sources").scalar() == distinct
            assert conn.exec_driver_sql(
                "SELECT seq FROM sqlite_sequence WHERE name = 'tasks'").scalar() == seq
            cols = {c["name"] for c in sa.inspect(conn).get_columns("tasks")}
            assert not cols & {"canonical_json", "source_xml"}
    finally:
        engine.dispose()
    # The store reads the same tasks back, and never reuses a removed task's id.
    store = open_store(str(db))
    tasks = store.get_tasks([t[0] for t in before["tasks"]])
    assert [(t.canonical_json, t.source_xml, t.content_hash) for t in tasks] == [
        (t[6], t[7], t[8]) for t in before["tasks"]]
    from taskkb.store import TaskRecord
    from taskkb.tree import Kind, Node, Tree

    new = Tree("Fresh", Node(Kind.ACTION, "Fresh"))
    [out] = store.add_tasks([TaskRecord.from_tree(new, "fresh.xml", source_xml="<x/>")])
    assert out.task_id == seq + 1


def _load_0001_into(url: str, rows: dict[str, list[tuple]]) -> None:
    """A 0001 schema on ``url`` (Alembic, to revision 0001) holding the fixture's rows."""
    from alembic import command

    engine = sa.create_engine(url)
    try:
        with engine.begin() as conn:
            cfg = alembic_config(conn)
            command.upgrade(cfg, "0001")
            md = sa.MetaData()
            md.reflect(conn)
            conn.execute(md.tables["meta"].update().values(revision=rows["meta"][0][1]))
            models = md.tables["models"]
            conn.execute(models.insert(), [
                {"id": i, "name": n, "dim": d, "checksum": c,
                 "created_at": datetime.fromisoformat(t).replace(tzinfo=UTC)}
                for i, n, d, c, t in rows["models"]])
            conn.execute(md.tables["tasks"].insert(), [
                {**dict(zip(_TASK_COLS, t, strict=True)),
                 "tags": json.loads(t[4]), "meta": json.loads(t[5]), "from_stdin": bool(t[9]),
                 "created_at": datetime.fromisoformat(t[10]),
                 "updated_at": datetime.fromisoformat(t[11])}
                for t in rows["tasks"]])
            for name in ("task_sources", "embeddings", "subtree_refs", "removals"):
                table = md.tables[name]
                cols = _OTHER[name].split("SELECT ")[1].split(" FROM")[0].split(", ")
                values = [dict(zip(cols, r, strict=True)) for r in rows[name]]
                if name == "subtree_refs":
                    values = [{**v, "resolved": bool(v["resolved"])} for v in values]
                conn.execute(table.insert(), values)
            for table in ("tasks", "models", "embeddings", "removals"):
                conn.exec_driver_sql(
                    f"SELECT setval(pg_get_serial_sequence('{table}', 'id'), "
                    f"(SELECT COALESCE(MAX(id), 0) + 1 FROM {table}))")
    finally:
        engine.dispose()


def test_upgrade_of_the_0001_fixture_on_postgresql_is_lossless(pg_database_url: str) -> None:
    con = sqlite3.connect(f"file:{FIXTURE}?mode=ro", uri=True)
    before = _rows_0001(con)
    con.close()
    before["models"] = [(i, n, d, c, t) for i, n, d, c, t in before["models"]]
    _load_0001_into(pg_database_url, before)
    result = upgrade(pg_database_url)
    assert (result.before, result.after) == ("0001", SCHEMA_HEAD)
    engine = sa.create_engine(pg_database_url)
    try:
        after = _rows_0002(engine)
        with engine.connect() as conn:
            n_sources = conn.exec_driver_sql("SELECT COUNT(*) FROM sources").scalar()
    finally:
        engine.dispose()
    models_before = [(i, n, d, c, _norm(datetime.fromisoformat(t).replace(tzinfo=UTC)))
                     for i, n, d, c, t in before["models"]]
    assert after.pop("models") == models_before
    before.pop("models")
    assert after == before
    assert n_sources == len({t[7] for t in before["tasks"] if t[7] is not None})


def _grow(db: Path, n: int, seed: int) -> None:
    """Add ``n`` tasks with large, distinct source texts to a 0001 file, so that its upgrade
    takes long enough to be killed in the middle."""
    rng = random.Random(seed)
    con = sqlite3.connect(db)
    tpl = con.execute(f"SELECT {', '.join(_TASK_COLS)} FROM tasks ORDER BY id LIMIT 1").fetchone()
    base = dict(zip(_TASK_COLS, tpl, strict=True))
    start = con.execute("SELECT seq FROM sqlite_sequence WHERE name = 'tasks'").fetchone()[0]
    rows = []
    for i in range(n):
        words = " ".join(rng.choice(("pick", "place", "weld", "cut", "move", "scan"))
                         + str(rng.randrange(10**6)) for _ in range(3000))
        xml = f'<root><BehaviorTree ID="T{i}"><!-- {words} --><A/></BehaviorTree></root>'
        rows.append({**base, "id": start + 1 + i, "tree_id": f"T{i}", "source": f"g{i}.xml",
                     "source_xml": xml if i % 3 else None,
                     "content_hash": f"{i:064x}"})
    cols = ", ".join(_TASK_COLS)
    marks = ", ".join(f":{c}" for c in _TASK_COLS)
    con.executemany(f"INSERT INTO tasks ({cols}) VALUES ({marks})", rows)
    con.commit()
    con.close()


def _connected(db: Path, proc: subprocess.Popen) -> float:
    """When the process opened the database (its -wal file exists); waits for it."""
    wal = Path(f"{db}-wal")
    deadline = time.monotonic() + 60
    while not wal.exists():
        assert proc.poll() is None, "the upgrade ended before it opened the database"
        assert time.monotonic() < deadline
        time.sleep(0.002)
    return time.monotonic()


def test_kill_9_in_the_middle_of_an_upgrade_leaves_a_database_that_upgrades(
        tmp_path: Path) -> None:
    db = _copy_fixture(tmp_path)
    _grow(db, 1500, seed=11)
    con = sqlite3.connect(db)
    before = _rows_0001(con)
    con.close()
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    cmd = [sys.executable, "-m", "taskkb.cli", "--db", str(db), "db", "upgrade"]
    clean = tmp_path / "timing.sqlite"
    shutil.copy(db, clean)
    # One whole `taskkb db upgrade` here, timed from its first connection (the file turns
    # to WAL mode: a -wal file appears) to its end: the migration itself.
    proc = subprocess.Popen([*cmd[:4], str(clean), *cmd[5:]], env=env,
                            stdout=subprocess.DEVNULL)
    started = _connected(clean, proc)
    assert proc.wait() == 0
    migration = time.monotonic() - started
    pristine = tmp_path / "pristine.sqlite"
    shutil.copy(db, pristine)
    killed_midway = 0
    # Kills at several points of the measured time; a kill that came too late (the machine
    # ran this upgrade faster than the timed one) found it committed: that file is put back
    # as it was, and the next, earlier kill tries again.
    for fraction in (0.5, 0.3, 0.7, 0.15, 0.9, 0.05, 0.6, 0.02):
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        _connected(db, proc)
        time.sleep(fraction * migration)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        _check_sqlite_file(db)
        con = sqlite3.connect(db)
        version = con.execute("SELECT version_num FROM alembic_version").fetchone()[0]
        if version == "0001":
            assert _rows_0001(con) == before  # untouched
            killed_midway += int(proc.returncode == -signal.SIGKILL)
        con.close()
        if version != "0001":
            engine = sa.create_engine(f"sqlite:///{db}")
            try:
                assert _rows_0002(engine) == before  # committed whole
            finally:
                engine.dispose()
            for suffix in ("-wal", "-shm"):
                Path(f"{db}{suffix}").unlink(missing_ok=True)
            shutil.copy(pristine, db)
    assert killed_midway >= 1, "no kill landed before the upgrade committed"
    done = subprocess.run(cmd, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    _check_sqlite_file(db)
    engine = sa.create_engine(f"sqlite:///{db}")
    try:
        assert _rows_0002(engine) == before
    finally:
        engine.dispose()


def test_alembic_run_by_hand_upgrades_without_cascading_deletes(tmp_path: Path) -> None:
    """A developer's own `alembic upgrade head` (env.py with its own connection): the batch
    copy of `tasks` must not cascade into task_sources, embeddings and subtree_refs."""
    from alembic import command

    db = _copy_fixture(tmp_path)
    con = sqlite3.connect(db)
    before = _rows_0001(con)
    con.close()
    cfg = alembic_config()
    cfg.set_main_option("sqlalchemy.url", f"sqlite:///{db}")
    command.upgrade(cfg, "head")
    _check_sqlite_file(db)
    engine = sa.create_engine(f"sqlite:///{db}")
    try:
        assert _rows_0002(engine) == before
    finally:
        engine.dispose()
