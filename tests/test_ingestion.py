"""Ingest preparation in worker processes: it must store exactly what an ingest in one
process stores (same rows, same vectors to the bit), stop cleanly, and never leave a worker
behind. Runs on SQLite and PostgreSQL."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_kb import tree_xml, write_library

from taskkb.errors import TaskKBError
from taskkb.formats import read_text, write_json
from taskkb.ingestion import prepare_sources, prepared_chunks, worker_count
from taskkb.kb import KnowledgeBase
from taskkb.methods import get_method
from taskkb.sources import Source, expand

CORPORA = Path(__file__).resolve().parents[1].parent / "shared" / "corpora"
BUNDLED = Path(__file__).resolve().parents[1] / "corpus"


def mixed_library(folder: Path) -> Path:
    """Trees of every kind of ingest outcome: plain ones, a duplicate file, a bad file,
    sub-trees defined in another file (before and after their user), one never defined."""
    write_library(folder / "lib", 90, seed=11)
    shutil.copy(folder / "lib" / "t11_0003.xml", folder / "lib" / "copy_of_3.xml")
    (folder / "lib" / "broken.xml").write_text("<root><BehaviorTree ID='x'><Sequence>")
    sub = '<SubTree ID="{}"/>'
    (folder / "a_user.xml").write_text(tree_xml("UsesLater", ["OpenDoor"]).replace(
        "<OpenDoor/>", "<OpenDoor/>" + sub.format("DefinedLater") + sub.format("Nowhere")))
    # Read after lib/ (directories in name order, files first): in later batches.
    (folder / "zz").mkdir()
    (folder / "zz" / "defs.xml").write_text(tree_xml("DefinedLater", ["GraspCup", "PourWater"]))
    (folder / "zz" / "user.xml").write_text(tree_xml("UsesEarlier", ["CloseDoor"]).replace(
        "<CloseDoor/>", "<CloseDoor/>" + sub.format("DefinedLater")))
    return folder


def snapshot(kb: KnowledgeBase, methods: tuple[str, ...] = ("word",)) -> dict[Any, Any]:
    """Every task by (source, tree ID): its stored fields and its vector bytes per method."""
    tasks = kb.store.find_tasks()
    out: dict[Any, Any] = {}
    by_id = {t.id: (t.source, t.tree_id) for t in tasks}
    for t in tasks:
        out[by_id[t.id]] = {"hash": t.content_hash, "json": t.canonical_json,
                            "xml": t.source_xml, "category": t.category, "tags": t.tags,
                            "meta": t.meta, "sources": kb.store.sources_of(t.id)}
    for name in methods:
        model = kb.store.get_or_create_model(kb.method(name).identity)
        ids, vectors = kb.store.get_embeddings(name, model.id, list(by_id))
        for task_id, vector in zip(ids, vectors, strict=True):
            out[by_id[int(task_id)]][name] = np.asarray(vector, dtype="<f4").tobytes()
    return out


def report_fields(report: Any) -> dict[str, Any]:
    d = report.as_dict()
    d["rejected"] = sorted((r["file"], r["reason"]) for r in d["rejected"])
    return d


def test_workers_store_exactly_what_one_process_stores(db_url: str, tmp_path: Path):
    lib = mixed_library(tmp_path / "in")
    methods = ("word", "typed")
    with KnowledgeBase(tmp_path / "serial.sqlite", index_dir=tmp_path / "i1") as serial:
        r1 = serial.ingest([str(lib)], methods=methods, batch_size=7, jobs=0)
        want = snapshot(serial, methods)
    with KnowledgeBase(db_url, index_dir=tmp_path / "i2") as kb:
        r2 = kb.ingest([str(lib)], methods=methods, batch_size=7, jobs=2)
        got = snapshot(kb, methods)
        assert len(kb.sync_index("word")) == len(got)
    assert report_fields(r2) == report_fields(r1)
    assert r1.stored == 93 and r1.duplicates == 1 and len(r1.rejected) == 1
    assert r1.unresolved == ["Nowhere"] and r1.reembedded == 1  # UsesLater, once linked
    assert got.keys() == want.keys()
    for key in want:
        assert got[key] == want[key], key
    # The linked trees really hold the definition that arrived in another file.
    assert '"id":"DefinedLater"' in want[(str(lib / "a_user.xml"), "UsesLater")]["json"]
    assert "GraspCup" in want[(str(lib / "zz" / "user.xml"), "UsesEarlier")]["json"]


@pytest.mark.shared
def test_workers_on_the_real_corpora_match_one_process(tmp_path: Path):
    if not CORPORA.is_dir():
        pytest.skip(f"corpora not found at {CORPORA}")
    with KnowledgeBase(tmp_path / "a.sqlite", index_dir=tmp_path / "i1") as serial:
        r1 = serial.ingest([str(CORPORA)], jobs=0, batch_size=50)
        want = snapshot(serial)
    with KnowledgeBase(tmp_path / "b.sqlite", index_dir=tmp_path / "i2") as kb:
        r2 = kb.ingest([str(CORPORA)], jobs=2, batch_size=50)
        got = snapshot(kb)
    assert r1.stored + r1.duplicates > 900 and r1.stored > 600
    assert report_fields(r2) == report_fields(r1)
    assert got == want


def test_chunks_come_back_in_input_order_with_the_same_content(tmp_path: Path):
    write_library(tmp_path, 40, seed=12)
    sources = list(expand([str(tmp_path)]))
    methods = {"word": get_method("word")}
    one = [f for c in prepared_chunks(sources, methods, jobs=0, chunk_size=6) for f in c.files]
    two = [f for c in prepared_chunks(sources, methods, jobs=2, chunk_size=6) for f in c.files]
    assert [f.name for f in two] == [s.name for s in sources] == [f.name for f in one]
    for a, b in zip(one, two, strict=True):
        assert [(t.canonical_json, t.content_hash, t.refs, t.vectors) for t in a.trees] == [
            (t.canonical_json, t.content_hash, t.refs, t.vectors) for t in b.trees]
        assert b.trees[0].get_tree() == a.trees[0].tree


def test_a_worker_sends_no_tree_and_the_tree_is_rebuilt_from_its_json(tmp_path: Path):
    write_library(tmp_path, 3, seed=15)
    sources = list(expand([str(tmp_path)]))
    methods = {"word": get_method("word")}
    kept = prepare_sources(sources, methods).files
    sent = prepare_sources(sources, methods, keep_trees=False).files  # as a worker does
    for a, b in zip(kept, sent, strict=True):
        assert a.trees[0].tree is not None and b.trees[0].tree is None
        assert b.trees[0].get_tree() == a.trees[0].tree
        assert b.trees[0].get_tree().content_hash == a.trees[0].content_hash


def test_when_workers_are_used(tmp_path: Path):
    word = {"word": get_method("word")}
    files = [Source(f"f{i}.xml", f"f{i}.xml") for i in range(10)]
    assert worker_count(0, 10, word, files) == 0
    assert worker_count(3, 10, word, files) == 3  # asked for: used, however few the files
    assert worker_count(None, 10, word, files) == 0  # by default only for large ingests
    assert worker_count(None, 10**6, word, files) == (os.cpu_count() or 1)
    assert worker_count(2, 10, word, [*files, Source("-", None)]) == 0  # stdin: this process

    class Threaded:  # a method that does not say it may run in a forked process
        name = "threaded"

    assert worker_count(2, 10, {**word, "threaded": Threaded()}, files) == 0


def _children(pid: int) -> list[int]:
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers are Linux-only")
def test_killed_parallel_ingest_leaves_no_worker_and_reruns(db_url: str, tmp_path: Path):
    write_library(tmp_path / "lib", 400, seed=13)
    index_dir = tmp_path / "index"
    code = textwrap.dedent(f"""
        from taskkb.kb import KnowledgeBase
        KnowledgeBase({db_url!r}, index_dir={str(index_dir)!r}).ingest(
            [{str(tmp_path / "lib")!r}], batch_size=2, jobs=2)
    """)
    proc = subprocess.Popen([sys.executable, "-c", code])
    with KnowledgeBase(db_url, index_dir=index_dir) as kb:
        deadline = time.monotonic() + 120
        while kb.count() < 20 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.05)
        workers = _children(proc.pid)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert len(workers) == 2, "the ingest did not run two workers"
        deadline = time.monotonic() + 30
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not [w for w in workers if _alive(w)], "a worker outlived its ingest"
        partial = kb.count()
        assert 0 < partial < 400, "the ingest was not interrupted mid-way"
        report = kb.ingest([str(tmp_path / "lib")], jobs=2)
        assert report.duplicates == partial and report.stored == 400 - partial
        assert kb.count() == 400 and len(kb.sync_index("word")) == 400


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers are Linux-only")
def test_ctrl_c_stops_a_parallel_cli_ingest_in_one_line(tmp_path: Path):
    write_library(tmp_path / "lib", 400, seed=14)
    db = tmp_path / "kb.sqlite"
    proc = subprocess.Popen(
        [sys.executable, "-m", "taskkb.cli", "--db", str(db), "ingest", str(tmp_path / "lib"),
         "--batch-size", "2", "--jobs", "2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    workers: list[int] = []
    while len(workers) < 2 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
        workers = _children(proc.pid)
    time.sleep(0.5)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert err.strip().count("\n") == 0 and "interrupted" in err and "Traceback" not in err
    assert len(workers) == 2
    deadline = time.monotonic() + 30
    while any(_alive(w) for w in workers) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [w for w in workers if _alive(w)]
    with KnowledgeBase(db, index_dir=tmp_path / "index") as kb:  # what was committed is whole
        model = kb.store.get_or_create_model(kb.method("word").identity)
        assert kb.store.embedding_stats("word", model.id).count == kb.count()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers are Linux-only")
def test_a_worker_that_dies_fails_the_ingest_in_one_line_and_a_rerun_finishes(tmp_path: Path):
    write_library(tmp_path / "lib", 800, seed=16)
    db = tmp_path / "kb.sqlite"
    args = [sys.executable, "-m", "taskkb.cli", "--db", str(db), "ingest", str(tmp_path / "lib"),
            "--batch-size", "2", "--jobs", "2"]
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    workers: list[int] = []
    while len(workers) < 2 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
        workers = _children(proc.pid)
    assert len(workers) == 2
    os.kill(workers[0], signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 1, err
    assert err.strip().count("\n") == 0 and "worker process died" in err, err
    assert "Traceback" not in err
    done = subprocess.run([*args[:-2], "--jobs", "0", "--json"], capture_output=True,
                          text=True, timeout=300, check=True)
    with KnowledgeBase(db, index_dir=tmp_path / "index") as kb:
        assert kb.count() == 800, done.stdout


def test_a_file_named_only_by_its_suffix_is_sniffed_as_before(tmp_path: Path):
    """``.xml`` is a hidden name with no suffix (as Path.suffix says), so its content decides;
    ``x.XML`` is XML whatever its case."""
    (tmp_path / "lib").mkdir()
    tree = read_text(tree_xml("Hidden", ["OpenDoor"]), fmt="xml").trees[0]
    (tmp_path / "lib" / ".xml").write_text(write_json(tree))
    (tmp_path / "lib" / "x.XML").write_text(tree_xml("Loud", ["CloseDoor"]))
    sources = [Source(str(p), str(p)) for p in sorted((tmp_path / "lib").iterdir())]
    got = prepare_sources(sources, {"word": get_method("word")}).files
    assert [(f.error, f.format, [t.tree_id for t in f.trees]) for f in got] == [
        (None, "json", ["Hidden"]), (None, "btcpp-xml", ["Loud"])]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="byte file names")
def test_a_non_utf8_file_name_and_a_lone_surrogate_are_rejected_files(tmp_path: Path):
    """Neither can be hashed or stored; each is one rejected file, and the rest goes in."""
    lib = tmp_path / "lib"
    lib.mkdir()
    tree = read_text(tree_xml("Fine", ["OpenDoor", "CloseDoor"]), fmt="xml").trees[0]
    (lib / "surrogate.json").write_text(write_json(tree).replace('"OpenDoor"', '"Op\\ud800en"'))
    with open(os.path.join(os.fsencode(lib), b"bad\xffname.xml"), "wb") as fh:
        fh.write(tree_xml("Bytes", ["GraspCup"]).encode())
    (lib / "good.xml").write_text(tree_xml("Good", ["PourWater"]))
    with KnowledgeBase(tmp_path / "kb.sqlite", index_dir=tmp_path / "index") as kb:
        report = kb.ingest([str(lib)], jobs=0)
        assert report.stored == 1 and kb.count() == 1
    reasons = sorted(r["reason"] for r in report.rejected)
    assert len(reasons) == 2
    assert "bad\\xffname.xml: the file name is not valid UTF-8" in reasons[0]
    assert "surrogate.json: a lone surrogate (\\ud800)" in reasons[1]
    for r in report.rejected:  # printable: what the command line shows
        r["file"].encode("utf-8")
        r["reason"].encode("utf-8")


def test_an_ingest_longer_than_its_look_ahead_stores_the_same(monkeypatch: pytest.MonkeyPatch,
                                                               tmp_path: Path):
    """Past the look-ahead the files are streamed to the workers, and the workers start
    whatever the count: the same knowledge base as one process with every file listed."""
    import taskkb.kb as kb_module

    lib = mixed_library(tmp_path / "in")
    with KnowledgeBase(tmp_path / "serial.sqlite", index_dir=tmp_path / "i1") as serial:
        r1 = serial.ingest([str(lib)], batch_size=7, jobs=0)
        want = snapshot(serial)
    monkeypatch.setattr(kb_module, "LOOKAHEAD_FILES", 5)
    with KnowledgeBase(tmp_path / "streamed.sqlite", index_dir=tmp_path / "i2") as kb:
        r2 = kb.ingest([str(lib)], batch_size=7)  # default jobs: workers, streamed
        got = snapshot(kb)
    assert r1.files > 5 * 3
    assert report_fields(r2) == report_fields(r1)
    assert got == want


def test_chunks_from_an_iterator_and_standard_input_prepared_here(
        monkeypatch: pytest.MonkeyPatch, tmp_path: Path):
    import io
    import sys

    write_library(tmp_path, 20, seed=21)
    sources = list(expand([str(tmp_path)]))
    stdin_text = (tmp_path / sorted(p.name for p in tmp_path.glob("*.xml"))[0]).read_bytes()
    monkeypatch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(stdin_text)))
    mixed = [*sources[:9], Source("-", None), *sources[9:]]
    methods = {"word": get_method("word")}
    got = [f for c in prepared_chunks(iter(mixed), methods, jobs=2, chunk_size=4)
           for f in c.files]
    assert [f.name for f in got] == [s.name for s in mixed]
    assert got[9].error is None and got[9].trees
    assert got[9].trees[0].content_hash == got[0].trees[0].content_hash


def test_expand_names_a_missing_input_before_any_file(tmp_path: Path):
    write_library(tmp_path / "ok", 3, seed=22)
    with pytest.raises(TaskKBError, match="no such file"):
        expand([str(tmp_path / "ok"), str(tmp_path / "missing.xml")])  # not iterated yet
    with pytest.raises(TaskKBError, match="no file matches"):
        expand([str(tmp_path / "ok"), str(tmp_path / "*.nothing")])
    once = list(expand([str(tmp_path / "ok"), str(tmp_path / "ok"), str(tmp_path / "ok/*")]))
    assert len(once) == 3  # overlapping inputs: each file once
