"""The knowledge base end to end: ingest, dedup, updates, sub-trees across files, the index
derived from the store, and several processes at once. Runs on SQLite and PostgreSQL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from taskkb.errors import TaskKBError
from taskkb.kb import KnowledgeBase
from taskkb.methods.word import WordMethod
from taskkb.similarity import angular_similarity
from taskkb.tree import Kind, Node, Tree

WORDS = ["pick", "place", "weld", "seam", "cut", "onion", "wrap", "film", "grasp", "cup",
         "pour", "water", "stir", "soup", "seal", "box", "label", "package", "open", "door"]


def tree_xml(tree_id: str, actions: list[str], extra: str = "") -> str:
    body = "".join(f"<{a}/>" for a in actions)
    return (f'<root BTCPP_format="4" main_tree_to_execute="{tree_id}">'
            f'<BehaviorTree ID="{tree_id}"><Sequence>{body}</Sequence></BehaviorTree>'
            f"{extra}</root>")


def write_library(folder: Path, n: int, seed: int = 0) -> list[Path]:
    rng = np.random.default_rng(seed)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i in range(n):
        actions = ["".join(w.title() for w in rng.choice(WORDS, 2, replace=False))
                   for _ in range(int(rng.integers(2, 6)))]
        p = folder / f"t{seed}_{i:04d}.xml"
        p.write_text(tree_xml(f"T{seed}_{i}", actions))
        paths.append(p)
    return paths


@pytest.fixture
def kb(db_url: str, tmp_path: Path):
    with KnowledgeBase(db_url, index_dir=tmp_path / "index") as base:
        yield base


def word_vector(tree: Tree) -> np.ndarray:
    return WordMethod().embed([tree]).vectors[0]


def stored_vector(kb: KnowledgeBase, task_id: int) -> np.ndarray:
    model = kb.store.get_or_create_model(kb.method("word").identity)
    ids, vectors = kb.store.get_embeddings("word", model.id, [task_id])
    assert ids.tolist() == [task_id]
    return vectors[0]


def test_a_lazy_knowledge_base_opens_its_database_on_first_use(tmp_path: Path):
    db = tmp_path / "kb.sqlite"
    KnowledgeBase(db, lazy=True).close()  # never used: nothing opened, nothing made
    assert not db.exists()
    write_library(tmp_path / "lib", 5)
    with KnowledgeBase(db, lazy=True, index_dir=tmp_path / "index") as kb:
        assert kb.ingest([str(tmp_path / "lib")]).stored == 5
    with KnowledgeBase(db, index_dir=tmp_path / "index") as kb:
        assert kb.count() == 5


def test_the_cli_ingest_forks_its_workers_before_it_opens_the_database(tmp_path: Path):
    """`taskkb ingest` (its knowledge base is lazy): the worker processes start before this
    process imports SQLAlchemy; they read files while it imports and opens the store."""
    write_library(tmp_path / "lib", 30)
    seen = tmp_path / "seen.txt"
    script = textwrap.dedent(f"""
        import sys
        import taskkb.ingestion as ingestion
        from taskkb.cli import main

        init = ingestion._init_worker
        def noted(*args):
            with open({str(seen)!r}, "a") as f:
                f.write(str("sqlalchemy" in sys.modules) + "\\n")
            init(*args)
        ingestion._init_worker = noted
        sys.argv = ["taskkb", "--db", {str(tmp_path / "kb.sqlite")!r}, "ingest",
                    {str(tmp_path / "lib")!r}, "--jobs", "1", "--json"]
        try:
            main()
        except SystemExit as exc:
            assert not exc.code, exc.code
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=300, check=True)
    assert json.loads(out.stdout)["stored"] == 30
    assert seen.read_text().split() == ["False"]


def test_no_ingest_forks_beside_a_checkpoint_thread(tmp_path: Path):
    """The thread that copies SQLite's log lives for one ingest: a second ingest in the same
    process forks its workers with no other thread running."""
    write_library(tmp_path / "a", 10, seed=1)
    write_library(tmp_path / "b", 10, seed=2)
    script = textwrap.dedent(f"""
        import json, os, threading
        from taskkb.kb import KnowledgeBase

        at_fork = []
        os.register_at_fork(before=lambda: at_fork.append(
            sorted(t.name for t in threading.enumerate())))
        with KnowledgeBase({str(tmp_path / "kb.sqlite")!r},
                           index_dir={str(tmp_path / "index")!r}) as kb:
            for lib in ("a", "b"):
                kb.ingest([os.path.join({str(tmp_path)!r}, lib)], jobs=1, batch_size=3)
            print(kb.count(), json.dumps(at_fork))
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=300, check=True).stdout.split(" ", 1)
    assert out[0] == "20"
    forks = json.loads(out[1])
    assert len(forks) >= 2 and all(names == ["MainThread"] for names in forks), forks


def test_an_ingest_copies_the_log_into_the_database_file_as_it_goes(tmp_path: Path):
    """With a second connection open (so that no close copies it), the database file holds
    the ingest's batches once it returns: its thread copied the write-ahead log."""
    import sqlite3

    write_library(tmp_path / "lib", 40)
    db = tmp_path / "kb.sqlite"
    with KnowledgeBase(db, index_dir=tmp_path / "index") as kb:
        assert kb.count() == 0
        holder = sqlite3.connect(db)
        holder.execute("SELECT count(*) FROM tasks").fetchall()
        before = db.stat().st_size
        assert kb.ingest([str(tmp_path / "lib")], batch_size=5).stored == 40
        grown = db.stat().st_size
    assert grown > before
    assert holder.execute("SELECT count(*) FROM tasks").fetchone()[0] == 40
    holder.close()


def test_ingest_dedup_and_similar(kb: KnowledgeBase, tmp_path: Path):
    write_library(tmp_path / "lib", 12)
    first = kb.ingest([str(tmp_path / "lib")])
    assert (first.files, first.stored, first.duplicates, first.rejected) == (12, 12, 0, [])
    again = kb.ingest([str(tmp_path / "lib")])
    assert (again.stored, again.duplicates, again.updated) == (0, 12, 0)
    assert kb.count() == 12
    # A stored task queried by id: itself excluded, the rest ranked by Eq. (4).
    results = kb.similar(1, k=5, method="word")
    assert len(results) == 5 and all(r.id != 1 for r in results)
    query = stored_vector(kb, 1)
    scores = [angular_similarity(query, stored_vector(kb, r.id)) for r in results]
    assert [r.score for r in results] == pytest.approx(scores, abs=1e-5)
    assert scores == sorted(scores, reverse=True)


def test_query_tree_that_is_stored_is_not_its_own_answer(kb: KnowledgeBase, tmp_path: Path):
    paths = write_library(tmp_path / "lib", 5)
    kb.ingest([str(tmp_path / "lib")])
    from taskkb.api import pick_tree

    tree = pick_tree(paths[2])
    own = kb.store.ids_by_content_hash([tree.content_hash])[tree.content_hash]
    assert own not in [r.id for r in kb.similar(tree, k=4)]


def test_changed_file_replaces_old_version(kb: KnowledgeBase, tmp_path: Path):
    lib = tmp_path / "lib"
    lib.mkdir()
    f = lib / "task.xml"
    f.write_text(tree_xml("Main", ["PickCup", "PourWater"]))
    kb.ingest([str(lib)])
    (task,) = kb.store.find_tasks(tree_id="Main")
    f.write_text(tree_xml("Main", ["WeldSeam", "SealBox", "WrapFilm"]))
    report = kb.ingest([str(lib)])
    assert (report.stored, report.updated, report.duplicates) == (0, 1, 0)
    (after,) = kb.store.find_tasks(tree_id="Main")
    assert after.id == task.id and after.content_hash != task.content_hash
    expected = word_vector(after.tree())
    np.testing.assert_allclose(stored_vector(kb, after.id), expected, atol=1e-6)
    # The index serves the new vector, not the stale one.
    hits = kb.search_vector(expected, k=1)
    assert hits[0].id == after.id and hits[0].score == pytest.approx(1.0, abs=1e-5)


def test_tree_that_left_a_file_is_removed(kb: KnowledgeBase, tmp_path: Path):
    lib = tmp_path / "lib"
    lib.mkdir()
    f = lib / "two.xml"
    f.write_text('<root BTCPP_format="4" main_tree_to_execute="A">'
                 "<BehaviorTree ID=\"A\"><Sequence><PickCup/></Sequence></BehaviorTree>"
                 "<BehaviorTree ID=\"B\"><Sequence><SealBox/></Sequence></BehaviorTree></root>")
    kb.ingest([str(lib)])
    assert kb.count() == 2
    f.write_text(tree_xml("A", ["PickCup"]))
    report = kb.ingest([str(lib)])
    assert report.removed == 1 and kb.count() == 1


SUB_USER = ('<root BTCPP_format="4" main_tree_to_execute="Serve"><BehaviorTree ID="Serve">'
            '<Sequence><PickCup/><SubTree ID="PourDrink"/><PlaceCup/></Sequence>'
            "</BehaviorTree></root>")
SUB_DEF = tree_xml("PourDrink", ["GraspBottle", "PourWater"])


@pytest.mark.parametrize("order", ["user-first", "definition-first"])
def test_subtrees_resolve_across_files_in_any_order(kb, tmp_path: Path, order: str):
    user, definition = tmp_path / "serve.xml", tmp_path / "pour.xml"
    user.write_text(SUB_USER)
    definition.write_text(SUB_DEF)
    files = [user, definition] if order == "user-first" else [definition, user]
    first = kb.ingest([str(files[0])])
    if order == "user-first":
        assert first.unresolved == ["PourDrink"]
    second = kb.ingest([str(files[1])])
    assert second.unresolved == []
    if order == "user-first":
        assert second.reembedded == 1
    (serve,) = kb.store.find_tasks(tree_id="Serve")
    tree = serve.tree()
    (path,) = tree.find_subtree("PourDrink")
    linked = tree.node_at(path)
    assert [c.id for c in linked.children[0].children] == ["GraspBottle", "PourWater"]
    # The stored vector is that of the fully resolved tree, built by hand here.
    by_hand = Tree("Serve", Node(Kind.SEQUENCE, "Sequence", children=(
        Node(Kind.ACTION, "PickCup"),
        Node(Kind.SEQUENCE, "Sequence", children=(Node(Kind.ACTION, "GraspBottle"),
                                                  Node(Kind.ACTION, "PourWater"))),
        Node(Kind.ACTION, "PlaceCup"))))
    np.testing.assert_allclose(stored_vector(kb, serve.id), word_vector(by_hand), atol=1e-6)
    assert kb.store.unresolved_refs() == []


def test_rejected_file_among_good_ones(kb: KnowledgeBase, tmp_path: Path):
    write_library(tmp_path / "lib", 4)
    (tmp_path / "lib" / "broken.xml").write_text("<root><BehaviorTree ID='x'><A/>")
    (tmp_path / "lib" / "bomb.xml").write_text(
        '<!DOCTYPE r [<!ENTITY a "aaaa">]><root><BehaviorTree ID="y"><B/></BehaviorTree></root>')
    report = kb.ingest([str(tmp_path / "lib")])
    assert report.stored == 4 and report.files == 6
    assert sorted(Path(r["file"]).name for r in report.rejected) == ["bomb.xml", "broken.xml"]
    assert all(r["reason"] for r in report.rejected)


def test_index_rebuilt_after_deletion_or_truncation(db_url: str, tmp_path: Path):
    write_library(tmp_path / "lib", 20)
    index_dir = tmp_path / "index"
    with KnowledgeBase(db_url, index_dir=index_dir) as kb:
        kb.ingest([str(tmp_path / "lib")])
        expected = [(r.id, round(r.score, 5)) for r in kb.similar(3, k=5)]
    (index_file,) = index_dir.glob("*.faiss")
    for damage in ("truncate", "delete"):
        if damage == "truncate":
            index_file.write_bytes(index_file.read_bytes()[:100])
        else:
            index_file.unlink()
        with KnowledgeBase(db_url, index_dir=index_dir) as kb:
            assert [(r.id, round(r.score, 5)) for r in kb.similar(3, k=5)] == expected
        assert index_file.exists()


def run_cli(db_url: str, index_dir: Path, *args: str, check: bool = True):
    code = textwrap.dedent(f"""
        import sys
        from taskkb.kb import KnowledgeBase
        kb = KnowledgeBase({db_url!r}, index_dir={str(index_dir)!r})
        report = kb.ingest(sys.argv[1:], batch_size=1)
        print(report.stored, report.duplicates)
    """)
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True,
                          check=check, timeout=300)


def test_second_process_additions_are_seen(db_url: str, tmp_path: Path):
    write_library(tmp_path / "a", 5, seed=1)
    write_library(tmp_path / "b", 5, seed=2)
    index_dir = tmp_path / "index"
    with KnowledgeBase(db_url, index_dir=index_dir) as kb:
        kb.ingest([str(tmp_path / "a")])
        assert len(kb.sync_index("word")) == 5
        run_cli(db_url, index_dir, str(tmp_path / "b"))
        # The next query of this process sees the other process's tasks.
        assert len(kb.sync_index("word")) == 10
        ids = {r.id for r in kb.similar(1, k=9)}
        assert ids == set(range(2, 11))


def test_killed_ingest_rerun_loses_and_doubles_nothing(db_url: str, tmp_path: Path):
    write_library(tmp_path / "lib", 300, seed=3)
    index_dir = tmp_path / "index"
    code = textwrap.dedent(f"""
        import sys
        from taskkb.kb import KnowledgeBase
        KnowledgeBase({db_url!r}, index_dir={str(index_dir)!r}).ingest(
            [{str(tmp_path / "lib")!r}], batch_size=1)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code])
    with KnowledgeBase(db_url, index_dir=index_dir) as kb:
        deadline = time.monotonic() + 120
        while kb.count() < 20 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        partial = kb.count()
        assert 0 < partial < 300, "the ingest was not interrupted mid-way"
        # Everything committed is whole: every stored task has its vector.
        model = kb.store.get_or_create_model(kb.method("word").identity)
        assert kb.store.embedding_stats("word", model.id).count == partial
        report = kb.ingest([str(tmp_path / "lib")])
        assert report.duplicates == partial and report.stored == 300 - partial
        assert kb.count() == 300
        assert len(kb.sync_index("word")) == 300


def test_two_concurrent_ingests(db_url: str, tmp_path: Path):
    write_library(tmp_path / "a", 60, seed=4)
    write_library(tmp_path / "b", 60, seed=5)
    write_library(tmp_path / "both", 10, seed=6)
    index_dir = tmp_path / "index"
    KnowledgeBase(db_url, index_dir=index_dir).close()  # schema first, as a user's init would
    code = textwrap.dedent(f"""
        import sys
        from taskkb.kb import KnowledgeBase
        r = KnowledgeBase({db_url!r}, index_dir={str(index_dir)!r}).ingest(
            sys.argv[1:], batch_size=2)
        print(r.stored, r.duplicates)
    """)
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path / d),
                               str(tmp_path / "both")], stdout=subprocess.PIPE, text=True)
             for d in ("a", "b")]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0]
    stored = sum(int(o.split()[0]) for o in outs)
    assert stored == 130
    with KnowledgeBase(db_url, index_dir=index_dir) as kb:
        assert kb.count() == 130
        assert len(kb.sync_index("word")) == 130


def test_user_mistakes_are_clear(kb: KnowledgeBase, tmp_path: Path):
    with pytest.raises(TaskKBError, match="no tasks yet"):
        kb.similar("pick up the cup", k=3)
    with pytest.raises(TaskKBError, match="no such file"):
        kb.ingest([str(tmp_path / "missing.xml")])
    write_library(tmp_path / "lib", 2)
    kb.ingest([str(tmp_path / "lib")])
    with pytest.raises(TaskKBError, match="no task with id 999"):
        kb.similar(999)
    with pytest.raises(TaskKBError, match="category"):
        kb.similar(1, category="nope")


def test_bundled_corpus_manifest_gives_categories(tmp_path: Path):
    corpus = Path(__file__).resolve().parents[1] / "corpus" / "train"
    with KnowledgeBase(tmp_path / "kb.sqlite") as kb:
        report = kb.ingest([str(corpus)])
        assert report.stored == 30
        cats = {t.category for t in kb.store.find_tasks()}
        assert cats == {"welding", "cooking", "packaging"}
        (c02,) = kb.store.find_tasks(tree_id="c02_cucumber_and_water")
        assert c02.tags == ("train",)
        answers = kb.similar(c02.id, k=3, category="cooking")
        assert {a.category for a in answers} == {"cooking"}


def test_manifest_labels_files_and_globs_given_one_by_one(tmp_path: Path):
    corpus = Path(__file__).resolve().parents[1] / "corpus"
    files = sorted((corpus / "test").rglob("*.xml"))[:4]
    with KnowledgeBase(tmp_path / "kb.sqlite") as kb:
        kb.ingest([*map(str, files), str(corpus / "train" / "welding" / "w0[12]*.xml")])
        got = {t.tree_id: (t.category, t.tags) for t in kb.store.find_tasks()}
    entries = json.loads((corpus / "manifest.json").read_text())["files"]
    want = {e["tree_id"]: (e["category"], (e["split"],)) for e in entries
            if corpus / e["path"] in files or (e["path"].startswith("train/welding/w0")
            and e["path"][15:17] in ("01", "02"))}
    assert len(want) == 6 and got == want


def test_json_summary_shape_via_cli(tmp_path: Path):
    write_library(tmp_path / "lib", 3)
    (tmp_path / "lib" / "bad.xml").write_text("nope")
    env = {**os.environ, "TASKKB_DB": str(tmp_path / "kb.sqlite")}
    out = subprocess.run([sys.executable, "-m", "taskkb.cli", "ingest", str(tmp_path / "lib"),
                          "--json"], capture_output=True, text=True, env=env, check=True)
    data = json.loads(out.stdout)
    assert set(data) == {"files", "stored", "duplicates", "updated", "rejected", "unresolved"}
    assert data["stored"] == 3 and data["rejected"][0]["file"].endswith("bad.xml")
    assert set(data["rejected"][0]) == {"file", "reason"}


def test_hnsw_index_agrees_with_exact_and_survives_updates(tmp_path: Path):
    write_library(tmp_path / "lib", 150, seed=8)
    db = tmp_path / "kb.sqlite"
    with KnowledgeBase(db, index_kind="flat") as flat:
        flat.ingest([str(tmp_path / "lib")])
        exact = [r.id for r in flat.similar(5, k=10)]
    with KnowledgeBase(db, index_kind="hnsw") as hnsw:
        approx = [r.id for r in hnsw.similar(5, k=10)]
        recall = len(set(exact) & set(approx)) / 10
        assert recall >= 0.9
        # An update removes a vector: HNSW cannot remove ids, so the index is rebuilt.
        (tmp_path / "lib" / "t8_0000.xml").write_text(tree_xml("T8_0", ["WeldSeam", "SealBox"]))
        assert hnsw.ingest([str(tmp_path / "lib")]).updated == 1
        target = word_vector(hnsw.store.find_tasks(tree_id="T8_0")[0].tree())
        top = hnsw.search_vector(target, k=1)[0]
        assert top.tree == "T8_0" and top.score == pytest.approx(1.0, abs=1e-5)
        assert len(hnsw.sync_index("word")) == 150


def test_add_many_stores_an_upload_in_one_revision(tmp_path: Path):
    """What the server does with an upload: every tree in one transaction (one revision),
    sub-trees linked across the upload's files, outcomes in order."""
    from taskkb.formats import read_text

    main = read_text('<root BTCPP_format="4"><BehaviorTree ID="M"><Sequence>'
                     '<SubTree ID="S"/><Act1/></Sequence></BehaviorTree></root>', "m.xml")
    sub = read_text('<root BTCPP_format="4"><BehaviorTree ID="S"><Act2/></BehaviorTree>'
                    '</root>', "s.xml")
    with KnowledgeBase(tmp_path / "kb.sqlite") as kb:
        before = kb.store.revision()
        items = [(t, name, None) for doc, name in ((main, "m.xml"), (sub, "s.xml"))
                 for t in doc.trees]
        outs = kb.add_many(items, category="up", metas=[{"main": True}, {}])
        assert [o.status for o in outs] == ["stored", "stored"]
        assert kb.store.revision() == before + 1
        again = kb.add_many(items, category="up")
        assert [o.status for o in again] == ["duplicate", "duplicate"]
        m = kb.get(outs[0].task_id)
        assert m.category == "up" and m.meta == {"main": True}
        assert kb.store.refs_of(m.id) == {"S": True}  # linked to the other file's tree


def test_default_batches_hold_about_batch_bytes_of_input(tmp_path: Path, monkeypatch):
    """Large files make short batches by default (memory is bounded by the trees of a
    batch, whatever the number of trees per file); an explicit --batch-size is kept."""
    import taskkb.kb as kbmod

    write_library(tmp_path / "lib", 6)
    size = sum(f.stat().st_size for f in (tmp_path / "lib").glob("*.xml")) / 6
    monkeypatch.setattr(kbmod, "BATCH_BYTES", int(2.5 * size))  # two files per batch
    with KnowledgeBase(tmp_path / "a.sqlite") as kb:
        before = kb.store.revision()
        assert kb.ingest([str(tmp_path / "lib")], jobs=0).stored == 6
        assert kb.store.revision() - before == 3
    with KnowledgeBase(tmp_path / "b.sqlite") as kb:
        before = kb.store.revision()
        assert kb.ingest([str(tmp_path / "lib")], jobs=0, batch_size=6).stored == 6
        assert kb.store.revision() - before == 1
