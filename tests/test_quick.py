"""The fast read-only `similar --id` path gives exactly the full path's answers, or steps
aside (None) whenever it cannot."""

from __future__ import annotations

from pathlib import Path

import pytest

from taskkb import quick, store
from taskkb.kb import KnowledgeBase
from taskkb.quick import similar_by_id
from taskkb.tree import Kind, Node, Tree

ROOT = Path(__file__).resolve().parents[1]


def test_schema_head_is_the_store_s() -> None:
    assert quick.SCHEMA_HEAD == store.SCHEMA_HEAD


@pytest.fixture
def db(tmp_path: Path) -> Path:
    path = tmp_path / "kb.sqlite"
    with KnowledgeBase(path) as kb:
        kb.ingest([str(ROOT / "corpus" / "train"), str(ROOT / "corpus" / "test")])
    return path


@pytest.mark.parametrize("method", ["word", "hybrid"])
@pytest.mark.parametrize("measure", ["angular", "magnitude"])
def test_same_answers_as_the_knowledge_base(db: Path, measure: str, method: str) -> None:
    with KnowledgeBase(db) as kb:
        for task_id in (1, 17, 44):
            full = kb.similar(task_id, 7, measure=measure, method=method)
            fast = similar_by_id(str(db), task_id, 7, measure=measure, method=method)
            assert fast is not None
            assert [(r.id, r.tree, r.category, r.source) for r in fast] == \
                [(r.id, r.tree, r.category, r.source) for r in full]
            assert [r.score for r in fast] == pytest.approx([r.score for r in full], abs=1e-9)


def test_steps_aside_when_it_cannot_answer_exactly(db: Path, tmp_path: Path) -> None:
    assert similar_by_id(str(db), 99999, 5) is None  # unknown id: the full path says so
    assert similar_by_id(str(db), 1, 5, method="sentence") is None
    assert similar_by_id("postgresql+psycopg://u@127.0.0.1:1/x", 1, 5) is None
    assert similar_by_id(str(tmp_path / "absent.sqlite"), 1, 5) is None
    with KnowledgeBase(db) as kb:  # a write that no index has seen yet
        kb.store.add_tasks([store.TaskRecord.from_tree(
            Tree("New", Node(Kind.ACTION, "WeldSeam")), "-")])
    assert similar_by_id(str(db), 1, 5) is None
    with KnowledgeBase(db) as kb:
        kb.sync_index("word", save=True)
    assert similar_by_id(str(db), 1, 5) is not None
    for f in (db.parent / "kb.sqlite.index").glob("*.faiss"):
        f.write_bytes(b"broken")
    assert similar_by_id(str(db), 1, 5) is None


def test_hybrid_steps_aside_when_the_lexical_index_is_behind(db: Path) -> None:
    assert similar_by_id(str(db), 1, 5, method="hybrid") is None  # never built
    with KnowledgeBase(db) as kb:
        kb.similar(1, 5, method="hybrid")  # builds and saves it
    assert similar_by_id(str(db), 1, 5, method="hybrid") is not None
    with KnowledgeBase(db) as kb:
        kb.store.add_tasks([store.TaskRecord.from_tree(
            Tree("Newer", Node(Kind.ACTION, "GrindSeam")), "-")])
        kb.sync_index("word", save=True)  # the word index catches up, the lexical not
    assert similar_by_id(str(db), 1, 5, method="hybrid") is None
    assert similar_by_id(str(db), 1, 5, method="word") is not None


@pytest.mark.parametrize("name", ["exp#2", "run?2", "100%25", "a b"])
def test_a_path_with_url_characters_is_the_file_used(tmp_path: Path, name: str) -> None:
    """A directory whose name holds '#', '?' or '%' is part of the path: the store writes
    its file there, and the read-only fast path reads it without creating another."""
    folder = tmp_path / name
    folder.mkdir()
    db = folder / "kb.sqlite"
    with KnowledgeBase(db) as kb:
        kb.ingest([str(ROOT / "corpus" / "train")])
        full = kb.similar(1, 5, method="word")
    assert db.is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]  # nothing beside it
    fast = similar_by_id(str(db), 1, 5, method="word")
    assert fast is not None
    assert [r.id for r in fast] == [r.id for r in full]
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]
    assert store.resolve_url(str(db)).startswith("sqlite:////")
    from taskkb.location import sqlite_file

    assert sqlite_file(store.resolve_url(str(db))) == db.resolve()


# -- on PostgreSQL: psycopg itself, no SQLAlchemy ------------------------------------------


@pytest.fixture
def pg_db(pg_database_url: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """The bundled corpus in a PostgreSQL database, its index files in a cache of its own."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    with KnowledgeBase(pg_database_url) as kb:
        kb.ingest([str(ROOT / "corpus" / "train"), str(ROOT / "corpus" / "test")])
    return pg_database_url


@pytest.mark.parametrize("method", ["word", "hybrid"])
def test_same_answers_as_the_knowledge_base_on_postgresql(pg_db: str, method: str) -> None:
    with KnowledgeBase(pg_db) as kb:
        for task_id in (1, 17, 44):
            full = kb.similar(task_id, 7, method=method)  # (hybrid: builds the lexical index)
            fast = similar_by_id(pg_db, task_id, 7, method=method)
            assert fast is not None
            assert [(r.id, r.tree, r.category, r.source) for r in fast] == \
                [(r.id, r.tree, r.category, r.source) for r in full]
            assert [r.score for r in fast] == pytest.approx([r.score for r in full], abs=1e-9)


def test_on_postgresql_it_steps_aside_when_it_cannot_answer_exactly(pg_db: str) -> None:
    assert similar_by_id(pg_db, 99999, 5) is None  # unknown id
    assert similar_by_id(pg_db, 1, 5, method="hybrid") is None  # no lexical index yet
    assert similar_by_id(pg_db + "?connect_timeout=3", 1, 5) is None  # options: SQLAlchemy's
    with KnowledgeBase(pg_db) as kb:  # a write that no index has seen yet
        kb.store.add_tasks([store.TaskRecord.from_tree(
            Tree("New", Node(Kind.ACTION, "WeldSeam")), "-")])
    assert similar_by_id(pg_db, 1, 5) is None
    with KnowledgeBase(pg_db) as kb:
        kb.sync_index("word", save=True)
    assert similar_by_id(pg_db, 1, 5) is not None
    import sqlalchemy as sa

    wrong = sa.engine.make_url(pg_db).set(username="nobody", password="wrong") \
        .render_as_string(hide_password=False)
    assert similar_by_id(wrong, 1, 5) is None  # refused: the full path says why


def test_on_postgresql_the_launcher_answers_without_sqlalchemy(pg_db: str) -> None:
    import os
    import subprocess
    import sys

    code = ("import sys; from taskkb.launch import main; "
            f"sys.argv = ['taskkb', '--db', {pg_db!r}, 'similar', '--id', '5', "
            "'--method', 'word']; main(); "
            "print(sorted(m for m in ('click', 'sqlalchemy', 'faiss', 'taskkb.kb') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True, env=dict(os.environ)).stdout
    assert out.splitlines()[-1] == "[]"
    assert out.splitlines()[0].split()[:2] == ["rank", "id"]
