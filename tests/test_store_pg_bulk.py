"""The bulk write path (issue 11): binary ``COPY`` on PostgreSQL, the driver's executemany on
SQLite, binary hashes on PostgreSQL (schema 0003), and a put of vectors that skips the DELETE
for tasks that have none. Every test runs on both backends (``db_url``)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np
import pytest
import sqlalchemy as sa

from taskkb.store import Store, TaskRecord, metadata, open_store
from taskkb.store.sql import _copy_rows, _copy_type
from taskkb.tree import Kind, Node, Tree


@dataclass(frozen=True)
class Identity:
    name: str
    dim: int
    checksum: str


MODEL = Identity("bulk-test", 3, "b" * 64)


def _tree(tree_id: str, action: str) -> Tree:
    return Tree(tree_id, Node(Kind.SEQUENCE, "Sequence", children=(Node(Kind.ACTION, action),)))


@pytest.fixture
def store(db_url: str) -> Store:
    s = open_store(db_url)
    yield s
    s.close()


def _vector_rows(store: Store) -> list[tuple[int, str, int, bytes, int]]:
    with store.engine.connect() as conn:
        return sorted((int(t), m, int(mo), bytes(v), int(s)) for t, m, mo, v, s in
                      conn.exec_driver_sql(
                          "SELECT task_id, method, model_id, vector, seq FROM embeddings"))


def test_every_column_of_the_schema_has_a_copy_type() -> None:
    """No table falls back to a row-by-row INSERT on PostgreSQL for want of a type."""
    for table in metadata.sorted_tables:
        for column in table.columns:
            assert _copy_type(column) is not None, f"{table.name}.{column.name}"


def test_awkward_values_go_through_the_bulk_path_unchanged(store: Store) -> None:
    """Tabs, newlines, backslashes, quotes, non-ASCII and NUL-free control characters in
    text; nested JSON with unicode; None; booleans; time stamps: read back as written."""
    odd = 'a\tb\nc\\d"e\'f\r\x01 é ☃ 𝄞'
    recs = [
        TaskRecord.from_tree(_tree(f"T{i}{odd}", f"Act{i}"), f"dir {odd}/f{i}.xml",
                             source_xml=f"<root>{odd}{i}</root>",
                             category=None if i % 2 else f"cat{odd}",
                             tags=(odd, "plain") if i % 2 else (),
                             meta={"n": i, "nested": {"list": [1, 2.5, None, True, odd]},
                                   "text": odd})
        for i in range(7)
    ]
    outs = store.add_tasks(recs)
    assert [o.status for o in outs] == ["stored"] * 7
    got = store.get_tasks([o.task_id for o in outs])
    for rec, task in zip(recs, got, strict=True):
        assert (task.tree_id, task.source, task.category, task.tags, task.meta,
                task.canonical_json, task.source_xml, task.content_hash) == (
            rec.tree_id, rec.source, rec.category, tuple(rec.tags),
            json.loads(json.dumps(dict(rec.meta))), rec.canonical_json, rec.source_xml,
            rec.content_hash)
        assert task.created_at.tzinfo is not None
        assert abs((task.created_at - datetime.now(UTC)).total_seconds()) < 3600
    assert sorted(store.sources_of(outs[0].task_id)) == [recs[0].source]
    assert store.ids_by_content_hash([r.content_hash for r in recs]) == {
        r.content_hash: o.task_id for r, o in zip(recs, outs, strict=True)}


def test_a_second_put_in_one_transaction_replaces_the_first(store: Store) -> None:
    """The DELETE skipped for fresh tasks is not skipped for a task given vectors already."""
    a, b = (np.arange(6, dtype=np.float32).reshape(2, 3) + k for k in (1, 10))
    with store.transaction() as tx:
        model = tx.get_or_create_model(MODEL)
        ids = [o.task_id for o in tx.add_tasks(
            [TaskRecord.from_tree(_tree(t, f"A{t}"), f"{t}.xml") for t in "PQ"])]
        assert tx.put_vectors("word", model.id, ids, a) == 2
        assert tx.put_vectors("word", model.id, ids[:1], b[:1]) == 1  # P again: replaced
        assert tx.put_vectors("typed", model.id, ids, b) == 2  # another method: its own rows
        seq = tx.seq
    rows = _vector_rows(store)
    assert [(t, m) for t, m, _, _, _ in rows] == [
        (ids[0], "typed"), (ids[0], "word"), (ids[1], "typed"), (ids[1], "word")]
    by = {(t, m): v for t, m, _, v, _ in rows}
    assert by[(ids[0], "word")] == b[0].astype("<f4").tobytes()
    assert by[(ids[1], "word")] == a[1].astype("<f4").tobytes()
    assert by[(ids[0], "typed")] == b[0].astype("<f4").tobytes()
    assert {s for *_, s in rows} == {seq}


def test_a_put_after_an_update_in_place_replaces_and_later_puts_still_replace(
        store: Store) -> None:
    """An updated task's vectors were deleted by the update (so its first put skips the
    DELETE); its old vectors are gone, and a put in a later transaction still replaces."""
    with store.transaction() as tx:
        model = tx.get_or_create_model(MODEL)
        [w] = tx.add_tasks([TaskRecord.from_tree(_tree("W", "Old"), "w.xml")])
        tx.put_vectors("word", model.id, [w.task_id], np.ones((1, 3), np.float32))
    with store.transaction() as tx:
        [u] = tx.add_tasks([TaskRecord.from_tree(_tree("W", "New"), "w.xml")])
        assert (u.status, u.task_id) == ("updated", w.task_id)
        tx.put_vectors("word", model.id, [u.task_id], np.full((1, 3), 2, np.float32))
        tx.put_vectors("word", model.id, [u.task_id], np.full((1, 3), 3, np.float32))
    with store.transaction() as tx:  # a new transaction knows nothing: it deletes first
        tx.put_vectors("word", model.id, [u.task_id], np.full((1, 3), 4, np.float32))
    assert [(t, v) for t, _, _, v, _ in _vector_rows(store)] == [
        (w.task_id, np.full(3, 4, "<f4").tobytes())]
    with store.transaction() as tx:  # replace_content drops the vectors too
        t = _tree("W", "Newer")
        assert tx.replace_content(w.task_id, t.canonical_json(), t.content_hash).status == (
            "updated")
        tx.put_vectors("word", model.id, [w.task_id], np.full((1, 3), 5, np.float32))
    assert [v for _, _, _, v, _ in _vector_rows(store)] == [np.full(3, 5, "<f4").tobytes()]


def _ref_rows(store: Store) -> list[tuple[int, str, bool]]:
    with store.engine.connect() as conn:
        return sorted((int(t), r, bool(v)) for t, r, v in conn.exec_driver_sql(
            "SELECT task_id, ref_id, resolved FROM subtree_refs"))


def test_sub_tree_references_of_fresh_and_updated_tasks_are_replaced_not_added(
        store: Store) -> None:
    """The DELETE that set_refs skips for a task inserted (or updated in place) by the same
    transaction is not skipped once the task has references: a second set in the
    transaction, one in a later transaction, after an update in place and after
    replace_content each leave only the last references."""
    with store.transaction() as tx:
        [p, q] = [o.task_id for o in tx.add_tasks(
            [TaskRecord.from_tree(_tree(t, f"A{t}"), f"{t}.xml") for t in "PQ"])]
        tx.set_refs_many({p: {"X": False, "Y": True}, q: ["Z"]})
        tx.set_refs(p, {"Y": False})  # P again in the same transaction: replaced
    assert _ref_rows(store) == [(p, "Y", False), (q, "Z", False)]
    with store.transaction() as tx:  # a new transaction deletes first
        tx.set_refs(q, ["W"])
    assert _ref_rows(store) == [(p, "Y", False), (q, "W", False)]
    with store.transaction() as tx:
        [u] = tx.add_tasks([TaskRecord.from_tree(_tree("P", "Other"), "P.xml")])
        assert (u.status, u.task_id) == ("updated", p)
        assert tx.refs_of(p) == {}
        tx.set_refs(p, ["V"])
        tx.set_refs(p, ["U"])
    assert _ref_rows(store) == [(p, "U", False), (q, "W", False)]
    with store.transaction() as tx:
        t = _tree("P", "Newer")
        assert tx.replace_content(p, t.canonical_json(), t.content_hash).status == "updated"
        assert tx.refs_of(p) == {}
        tx.set_refs(p, ["T"])
        tx.set_refs(p, ["S"])
    assert _ref_rows(store) == [(p, "S", False), (q, "W", False)]


def test_a_failing_bulk_write_raises_integrity_error_and_writes_nothing(store: Store) -> None:
    with store.transaction() as tx:
        [ok] = tx.add_tasks([TaskRecord.from_tree(_tree("A", "A"), "a.xml")])
    with pytest.raises(sa.exc.IntegrityError), store.transaction() as tx:
        tx.put_vectors("word", 999, [ok.task_id], np.ones((1, 3), np.float32))  # no model 999
    assert _vector_rows(store) == []


def test_hashes_are_32_bytes_on_postgresql_and_hex_text_on_sqlite(store: Store) -> None:
    text = "<root>shared</root>"
    [out] = store.add_tasks([TaskRecord.from_tree(_tree("H", "H"), "h.xml", source_xml=text)])
    with store.engine.connect() as conn:
        raw = conn.exec_driver_sql("SELECT t.content_hash, s.hash FROM tasks t "
                                   "JOIN sources s ON s.id = t.source_id").one()
    task = store.get_task(out.task_id)
    assert task is not None
    if store.engine.dialect.name == "postgresql":
        assert [bytes(v).hex() for v in raw] == [task.content_hash,
                                                  _sha256(text)]
        assert [len(bytes(v)) for v in raw] == [32, 32]
    else:
        assert list(raw) == [task.content_hash, _sha256(text)]


def _sha256(text: str) -> str:
    import hashlib

    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def test_copy_is_what_postgresql_uses(db_url: str) -> None:
    """On PostgreSQL with psycopg the bulk path is COPY (``_copy_rows`` takes the rows);
    elsewhere it declines and the plain INSERT runs."""
    s = open_store(db_url)
    try:
        removals = metadata.tables["removals"]
        with s.engine.begin() as conn:
            took = _copy_rows(conn, removals, [{"task_id": 7, "seq": 3}, {"task_id": 8, "seq": 3}])
            rows = sorted(conn.execute(sa.select(removals.c.task_id, removals.c.seq)).all())
        assert took == (s.engine.dialect.name == "postgresql")
        assert rows == ([(7, 3), (8, 3)] if took else [])
    finally:
        s.close()


def test_lookups_by_lists_of_ids_and_hashes_find_exactly_those(store: Store) -> None:
    """``_in`` (on PostgreSQL an array sent as its text, for ids and hashes): every value of
    a list finds its row, values not stored find none, an empty list finds nothing, and a
    value that is no hex digest falls back to the driver's array."""
    from taskkb.store.schema import tasks
    from taskkb.store.sql import _in, _pg_array_text

    recs = [TaskRecord.from_tree(_tree(f"L{i}", f"Look{i}"), f"l{i}.xml") for i in range(7)]
    outs = store.add_tasks(recs)
    by_hash = {r.content_hash: o.task_id for r, o in zip(recs, outs, strict=True)}
    hashes = [*by_hash, "0" * 64, "f" * 64]
    ids = [*by_hash.values(), 10**9]
    with store.engine.connect() as conn:
        def ids_where(clause: sa.ColumnElement[bool]) -> set[int]:
            return set(conn.execute(sa.select(tasks.c.id).where(clause)).scalars())

        assert ids_where(_in(conn, tasks.c.content_hash, hashes)) == set(by_hash.values())
        assert ids_where(_in(conn, tasks.c.id, ids)) == set(by_hash.values())
        assert ids_where(_in(conn, tasks.c.id, [])) == set()
        assert ids_where(_in(conn, tasks.c.content_hash, ["F" * 64, hashes[0]])) == {
            by_hash[hashes[0]]}
    assert _pg_array_text(tasks.c.content_hash.type, ["F" * 64]) is None
    assert _pg_array_text(tasks.c.content_hash.type, ["abc"]) is None  # not whole bytes
    assert _pg_array_text(tasks.c.id.type, [3, 1]) == "{3,1}"
    assert _pg_array_text(tasks.c.content_hash.type, ["0a"]) == '{"\\\\x0a"}'


AWKWARD = ['a\tb\nc\\d"e\'f\r\x01 é ☃ 𝄞', "NULL", "", " padded ", "{a,b}", '\\"', "x,y"]


def test_lookups_by_lists_of_awkward_strings_find_exactly_those(store: Store) -> None:
    """Strings with quotes, backslashes, braces, commas, spaces, the word NULL, the empty
    string and non-ASCII, as files and tree IDs: each list lookup finds their rows only."""
    from taskkb.store.schema import task_sources
    from taskkb.store.sql import _in

    recs = [TaskRecord.from_tree(_tree(f"T{i}{v}", f"Odd{i}"), f"{v}") for i, v in
            enumerate(AWKWARD)]
    recs.append(TaskRecord.from_tree(_tree("Plain", "Plain"), "plain.xml"))
    store.add_tasks(recs)
    o = task_sources.c
    with store.engine.connect() as conn:
        got = conn.execute(sa.select(o.source, o.tree_id).where(
            _in(conn, o.source, [*AWKWARD, "absent"]))).all()
        assert sorted(got) == sorted((r.source, r.tree_id) for r in recs[:-1])
        ids = [r.tree_id for r in recs[:3]]
        got = conn.execute(sa.select(o.tree_id).where(_in(conn, o.tree_id, ids))).scalars()
        assert sorted(got) == sorted(ids)



def test_a_write_on_postgresql_looks_batches_up_by_index_without_statistics(
        pg_database_url: str) -> None:
    """A new knowledge base has no planner statistics (autovacuum off here, as in the first
    minute of a real one): outside a write PostgreSQL scans ``tasks`` to look up a hundred
    content hashes, and inside the store's write transaction it uses the unique index (the
    sequential scan is off there). Before, each batch of an ingest into a new database
    scanned whole tables so, until autovacuum analyzed them."""
    s = open_store(pg_database_url)
    try:
        with s.engine.begin() as conn:
            for table in ("tasks", "sources", "task_sources", "embeddings"):
                conn.exec_driver_sql(f"ALTER TABLE {table} SET (autovacuum_enabled = false)")
        with s.transaction() as tx:
            tx.add_tasks([TaskRecord.from_tree(_tree(f"T{i}", f"Act{i}"), f"f{i}.xml",
                                               source_xml=f"<root>{i}</root>")
                          for i in range(3000)])
        hashes = "{" + ",".join(f"\\\\x{i:064x}" for i in range(100)) + "}"
        lookup = f"EXPLAIN SELECT id FROM tasks WHERE content_hash = ANY('{hashes}'::bytea[])"

        def plan(conn: sa.Connection) -> str:
            return "\n".join(r[0] for r in conn.exec_driver_sql(lookup))

        with s.engine.connect() as conn:
            assert float(conn.exec_driver_sql(
                "SELECT reltuples FROM pg_class WHERE oid = to_regclass('tasks')").scalar()) == -1
            outside = plan(conn)
        with s.transaction() as tx:
            inside = plan(tx._conn)
        assert "Seq Scan on tasks" in outside
        assert "uq_tasks_content_hash" in inside and "Seq Scan" not in inside
        assert s.count() == 3000
    finally:
        s.close()


def test_a_server_database_keeps_its_index_files_where_the_test_fixture_removes_them(
        pg_database_url: str, monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    """A knowledge base on PostgreSQL saves its index files in the user's cache directory,
    in the folder :func:`taskkb.location.server_index_dir` names (the one the
    ``pg_database_url`` fixture removes with the database, so tests leave none behind)."""
    from taskkb.kb import KnowledgeBase
    from taskkb.location import server_index_dir
    from taskkb.store.engine import resolve_url

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    kb = KnowledgeBase(pg_database_url)
    try:
        kb.add(Tree("t", Node(Kind.SEQUENCE, "Sequence", children=(
            Node(Kind.ACTION, "OpenGripper"), Node(Kind.ACTION, "MoveArm")))))
        kb.sync_index("word", save=True)
    finally:
        kb.close()
    where = server_index_dir(resolve_url(pg_database_url))
    assert where.parent.parent == tmp_path / "cache" / "taskkb"
    assert [p.suffix for p in where.iterdir()] == [".faiss"]
