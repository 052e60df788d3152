"""The light and full forms of the store's query lookups give the same values, and the
values of the store's whole rows, on SQLite and PostgreSQL."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from taskkb.errors import TaskKBError
from taskkb.kb import KnowledgeBase
from taskkb.store.lookups import Lookups, _pyformat

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def kb(db_url: str) -> KnowledgeBase:
    kb = KnowledgeBase(db_url)
    kb.ingest([str(ROOT / "corpus" / "train")])
    return kb


def test_full_form_matches_whole_rows(kb: KnowledgeBase) -> None:
    ids = kb.store.task_ids()
    assert len(ids) > 5
    model = kb.store.get_or_create_model(kb.method("word").identity)
    whole = {t.id: t for t in kb.store.get_tasks(ids)}
    asked = [ids[3], 10**9, ids[0], ids[3]]  # an unknown id and a repeat
    with kb.store.snapshot() as reader:
        lookups = reader.lookups
        assert lookups.revision() == reader.revision() > 0
        assert lookups.model_id(model.name, model.dim, model.checksum) == model.id
        assert lookups.model_id(model.name, model.dim + 1, model.checksum) is None
        assert [s.id for s in reader.get_task_summaries(asked)] == [ids[3], ids[0]]
        for task_id in ids:
            t = whole[task_id]
            summary = lookups.summaries([task_id])[task_id]
            assert (summary.tree_id, summary.category, summary.source, summary.tags) == (
                t.tree_id, t.category, t.source, t.tags)
            row = lookups.terms_row(task_id)
            assert row is not None
            assert (row.tree_id, row.canonical_json, row.source_xml, row.is_main) == (
                t.tree_id, t.canonical_json, t.source_xml, bool(t.meta.get("main", False)))
            blob = lookups.vector(task_id, "word", model.id)
            _, vectors = kb.store.get_embeddings("word", model.id, [task_id])
            assert blob is not None
            assert np.array_equal(np.frombuffer(blob, "<f4"), vectors[0])
        assert lookups.terms_row(10**9) is None
        assert lookups.vector(ids[0], "typed", model.id) is None
        assert lookups.summaries([]) == {}


@pytest.mark.parametrize("backend", ["sqlite", "postgresql"])
def test_light_form_equals_full_form(tmp_path: Path, backend: str,
                                     request: pytest.FixtureRequest) -> None:
    """sqlite3 or psycopg itself, read-only, gives what the store's own connection does."""
    if backend == "sqlite":
        path = tmp_path / "kb.sqlite"
        url = str(path)
    else:
        url = request.getfixturevalue("pg_database_url")
    with KnowledgeBase(url, index_dir=tmp_path / "index") as kb:
        kb.ingest([str(ROOT / "corpus" / "train")])
        ids = kb.store.task_ids()
        model = kb.store.get_or_create_model(kb.method("word").identity)
        with kb.store.snapshot() as reader:
            full = reader.lookups
            expected = (full.schema_version(), full.revision(),
                        full.model_id(model.name, model.dim, model.checksum),
                        full.summaries(ids), [full.terms_row(i) for i in ids],
                        [full.vector(i, "word", model.id) for i in ids])
    if backend == "sqlite":
        light, con = Lookups.open_sqlite(path)
    else:
        light, con = Lookups.open_psycopg("postgresql://" + url.split("://", 1)[1])
    try:
        got = (light.schema_version(), light.revision(),
               light.model_id(model.name, model.dim, model.checksum),
               light.summaries(ids), [light.terms_row(i) for i in ids],
               [light.vector(i, "word", model.id) for i in ids])
    finally:
        con.close()
    assert got == expected
    assert expected[0] is not None and expected[2] is not None


def test_many_ids_span_several_statements(kb: KnowledgeBase) -> None:
    ids = kb.store.task_ids()
    asked = ids * 3  # repeats, then unknown ids across three statements
    asked += list(range(10**6, 10**6 + 1200))  # unknown ids across three chunks
    with kb.store.snapshot() as reader:
        found = reader.lookups.summaries(asked)
    assert sorted(found) == sorted(ids)


def test_pyformat_keeps_literals() -> None:
    assert _pyformat("SELECT 1 WHERE a = :a AND b LIKE '5%' AND c::text = :c") == (
        "SELECT 1 WHERE a = %(a)s AND b LIKE '5%%' AND c::text = %(c)s")



def test_is_empty(db_url: str) -> None:
    kb = KnowledgeBase(db_url)
    assert kb.store.is_empty() and kb.store.count() == 0
    kb.ingest([str(ROOT / "corpus" / "train" / "cooking")])
    assert not kb.store.is_empty() and kb.store.count() > 0
    kb.remove_many(kb.store.task_ids())
    assert kb.store.is_empty()


def test_light_form_reads_one_snapshot(tmp_path: Path) -> None:
    """A commit by another connection between two lookups is not seen by the second: the
    light form's lookups share one read transaction, as a query's reads must."""
    import sqlite3

    path = tmp_path / "kb.sqlite"
    with KnowledgeBase(path) as kb:
        kb.ingest([str(ROOT / "corpus" / "train")])
        ids = kb.store.task_ids()[:3]
    light, con = Lookups.open_sqlite(path)
    try:
        before = light.summaries(ids)
        revision = light.revision()
        other = sqlite3.connect(path)
        with other:
            other.execute("UPDATE tasks SET category = 'changed' WHERE id = ?", (ids[0],))
            other.execute("UPDATE meta SET revision = revision + 1 WHERE id = 1")
        other.close()
        assert light.summaries(ids) == before
        assert light.revision() == revision
    finally:
        con.close()
    fresh, con = Lookups.open_sqlite(path)
    try:
        assert fresh.summaries(ids)[ids[0]].category == "changed"
    finally:
        con.close()


def test_a_pinned_snapshot_is_one_read_transaction(kb: KnowledgeBase) -> None:
    """Inside ``Store.pinned`` every read shortcut and snapshot is one transaction: a commit
    made meanwhile (by another connection) is seen by none of them, and by the next read
    after the block."""
    store = kb.store
    ids = store.task_ids()[:3]
    with store.pinned() as pinned:
        revision = store.revision()
        before = store.get_task_summaries(ids)
        with store.snapshot() as inner:
            assert inner is pinned
        kb.remove_many([ids[0]])  # a write of its own: committed, another connection
        assert store.revision() == revision
        assert [t.id for t in store.get_task_summaries(ids)] == [t.id for t in before]
        with store.snapshot() as inner:
            assert inner.lookups.summaries([ids[0]])  # still there in this snapshot
    assert store.revision() > revision
    assert [t.id for t in store.get_task_summaries(ids)] == ids[1:]


def test_a_lookup_error_is_raised_as_sqlalchemys(kb: KnowledgeBase) -> None:
    """The lookups run on the driver's own cursor; its errors still come out as SQLAlchemy
    errors, which the CLI and the server turn into one clear line."""
    import sqlalchemy as sa

    with kb.store.snapshot() as reader, pytest.raises(sa.exc.DBAPIError) as info:
        reader.lookups._run("SELECT no_such_column FROM tasks", {})
    assert "no_such_column" in str(info.value)


@pytest.mark.parametrize("where", ["memory", "file"])
def test_a_query_writes_nothing(tmp_path: Path, where: str) -> None:
    """A query runs in one pinned read transaction and writes nothing, not even a model row
    for a method nothing was embedded with: on an in-memory store (one connection) a write
    inside the pinned read would fail; on any store it would take the writer's lock."""
    url = "sqlite:///:memory:" if where == "memory" else f"sqlite:///{tmp_path / 'kb.sqlite'}"
    kb = KnowledgeBase(url)
    kb.ingest([str(ROOT / "corpus" / "train" / "cooking")])
    kb._model_ids.clear()
    kb._indexes.clear()
    revision, models = kb.store.revision(), kb.store.models()
    task = kb.store.task_ids()[0]
    assert kb.similar(task, 3, method="hybrid")
    assert kb.similar(task, 3, method="word")
    for method, dense in (("typed", "word"), ("hybrid", "typed")):
        with pytest.raises(TaskKBError, match="no 'typed' embedding"):
            kb.similar(task, 3, method=method, dense=dense)
    with pytest.raises(TaskKBError, match="no stored task has a 'typed' vector"):
        kb.search_vector(np.ones(kb.method("typed").identity.dim, np.float32), method="typed")
    assert kb.store.revision() == revision and kb.store.models() == models


def test_an_id_no_task_can_have_is_an_unknown_id(kb: KnowledgeBase) -> None:
    """Ids below 1 or beyond the store's id type (32-bit on PostgreSQL, 64-bit on SQLite)
    are unknown ids, one clear error, not the driver's overflow from the database."""
    store = kb.store
    assert store.max_task_id == (2**31 - 1 if store.dialect == "postgresql" else 2**63 - 1)
    for bad in (0, -1, store.max_task_id + 1, 2**70):
        assert not store.holds_id(bad)
        with pytest.raises(TaskKBError, match=f"no task with id {bad}"):
            kb.get(bad)
        for method in ("hybrid", "word", "lexical"):
            with pytest.raises(TaskKBError, match=f"no task with id {bad}"):
                kb.similar(bad, 3, method=method)
        assert kb.remove(bad) is False
        assert kb.remove_many([bad]) == []
        # The store itself leaves such an id out of its reads and removals by id.
        good = store.task_ids()[0]
        assert store.get_task(bad) is None
        assert [t.id for t in store.get_tasks([bad, good])] == [good]
        assert [t.id for t in store.get_task_summaries([bad, good])] == [good]
        assert store.remove_tasks([bad]) == []
    assert store.holds_id(store.task_ids()[0])
