"""Crash trials (issue 13, item 5): ``kill -9`` a real ``taskkb`` process inside its work.

Fifty seeded trials, seven kinds of work taken in turn (seed mod 7):

* ``ingest``: ``taskkb ingest`` of 100 new files (300 trees) in batches of 10 files into a
  knowledge base whose word and lexical indexes exist (an ingest merges into both at its end);
* ``reingest``: the same over 60 files that were stored and have been edited since (trees
  changed in place, trees dropped from a file, files rewritten with other trees, files
  unchanged);
* ``remove``: ``taskkb remove`` of 40 to 80 stored ids drawn by the seed;
* ``rebuild-word``, ``rebuild-lexical``: ``taskkb index rebuild --method word|lexical``;
* ``query``: ``taskkb similar --text ... --method hybrid``, whose index catch-up (word and
  lexical indexes behind an ingest and removals by another process) writes both indexes;
* ``upgrade``: ``taskkb db upgrade`` of a copy of the 0001 fixture grown as
  test_migration_0002.py grows it.

Each kind's command is first run once uninterrupted on a copy of its prepared base database
(module fixture): that run is the reference outcome, and it is timed from the moment the
process opened the database (its ``-wal`` file appears: the base files have none) to its
exit (the window), noting when it wrote (the ``-wal`` file or an index file changed: from
the first such change to the last, the write span). A trial copies the base, starts the
command, waits until it opened the database, sleeps a delay drawn by
``random.Random(seed)`` (odd seeds: anywhere in the first 90 % of the window; even seeds: in
the write span, give or take 20 ms) and sends SIGKILL; a run that ended first is tried
again, on a fresh copy, with half the delay. Then:

* ``PRAGMA integrity_check`` is ok and ``PRAGMA foreign_key_check`` empty (after the kill and
  after the re-run);
* what the kill left is a state the command may leave: the base, or whole batches added
  (ingest), all or none of the ids removed (remove), the database untouched (index writes),
  schema 0001 with every row as it was (upgrade, before its commit);
* the same command run again exits 0 (a remove whose removal had committed says, in one
  line, that the ids are unknown, and changes nothing);
* ``taskkb index check`` (word, lexical) passes, or ``taskkb index rebuild`` repairs the index
  and then it passes; the index files hold exactly the store's ids, the word index the
  store's vectors;
* nothing is lost or doubled: the store's tasks (ids, tree IDs, every file holding each,
  category, tags, metadata, canonical JSON, source text, content hash), their vectors per
  method (byte for byte) and sub-tree references equal those of the uninterrupted run (the
  base without the removed ids for a remove); a query prints what the reference printed.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import json
import os
import random
import re
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ROOT / "corpus" / "train"
FIXTURE_0001 = ROOT / "tests" / "fixtures" / "kb-0001.sqlite"
GENERATOR = ROOT / "bench" / "generate_trees.py"

KINDS = ("ingest", "reingest", "remove", "rebuild-word", "rebuild-lexical", "query", "upgrade")
SEEDS = range(50)
BATCH = 10  # files per ingest transaction
QUERY = "pick up the cup and pour water"
KILL_TRIES = 4  # a run that ended before its kill is tried again with half the delay

pytestmark = pytest.mark.slow


# -- processes ---------------------------------------------------------------------------------


def _argv(db: Path, *args: str) -> list[str]:
    return [sys.executable, "-m", "taskkb.cli", "--db", str(db), *args]


_ENV = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}


def _wal(db: Path) -> Path:
    return Path(f"{db}-wal")


def _opened(db: Path, proc: subprocess.Popen) -> float:
    """When the process opened the database (its -wal file appeared); waits for it."""
    wal = _wal(db)
    deadline = time.monotonic() + 120
    while not wal.exists():
        if proc.poll() is not None:
            raise AssertionError(f"{proc.args} ended ({proc.returncode}) before it opened "
                                 f"the database")
        assert time.monotonic() < deadline, "the process never opened the database"
        time.sleep(0.001)
    return time.monotonic()


def _files(db: Path) -> tuple:
    """The sizes and times of the database's -wal file and of its index files: what a
    write changes."""
    from taskkb.location import index_dir_of

    found = []
    for path in (_wal(db), *sorted(index_dir_of(db).glob("*"))):
        try:
            st = path.stat()
        except FileNotFoundError:
            continue
        found.append((path.name, st.st_size, st.st_mtime_ns))
    return tuple(found)


def _timed_run(db: Path, args: list[str]) -> tuple[float, tuple[float, float], str]:
    """One uninterrupted run: its time from opening the database to its exit, the span
    (from that moment) in which it wrote (the -wal file or an index file changed), and
    its stdout."""
    assert not _wal(db).exists()
    with (db.parent / "stdout.txt").open("w+", encoding="utf-8") as out:
        proc = subprocess.Popen(args, env=_ENV, stdout=out, stderr=subprocess.PIPE,
                                text=True, cwd=db.parent)
        started = _opened(db, proc)
        seen, changes = _files(db), []
        while proc.poll() is None:
            time.sleep(0.002)
            now = _files(db)
            if now != seen:
                seen = now
                changes.append(time.monotonic() - started)
        window = time.monotonic() - started
        err = proc.stderr.read() if proc.stderr else ""
        assert proc.returncode == 0, err
        out.seek(0)
        stdout = out.read()
    assert changes, "the run wrote nothing"
    return window, (changes[0], changes[-1]), stdout


def _run_and_kill(db: Path, args: list[str], delay: float) -> bool:
    """Start ``args``, SIGKILL it ``delay`` s after it opened the database; True when the
    kill landed (the process was still running)."""
    assert not _wal(db).exists(), "a base database must have no -wal file"
    proc = subprocess.Popen(args, env=_ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, cwd=db.parent)
    try:
        _opened(db, proc)
        time.sleep(delay)
        landed = proc.poll() is None
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=60)
    return landed and proc.returncode == -signal.SIGKILL


def _cli(db: Path, *args: str) -> Any:
    """``taskkb --db DB ARGS`` in this process (the same click command, models loaded once)."""
    from taskkb.cli import cli

    return CliRunner().invoke(cli, ["--db", str(db), *args], catch_exceptions=False)


# -- what a database holds ---------------------------------------------------------------------


def _sha(text: str | None) -> str | None:
    return None if text is None else hashlib.sha256(text.encode("utf-8")).hexdigest()


def _check_sqlite(db: Path) -> None:
    con = sqlite3.connect(db)
    try:
        assert con.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        assert con.execute("PRAGMA foreign_key_check").fetchall() == []
    finally:
        con.close()


def _schema(db: Path) -> str:
    con = sqlite3.connect(db)
    try:
        return con.execute("SELECT version_num FROM alembic_version").fetchone()[0]
    finally:
        con.close()


def _raw_rows(db: Path) -> dict[str, list[tuple]]:
    """Every row of every table, as SQLite holds it (for a 0001 file)."""
    con = sqlite3.connect(db)
    try:
        names = [r[0] for r in con.execute(
            "SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")]
        return {n: sorted(con.execute(f'SELECT * FROM "{n}"').fetchall(), key=repr)
                for n in names}
    finally:
        con.close()


def _snapshot(db: Path) -> dict[str, Any]:
    """What the store holds, through its public read API: every task with all it is,
    each method's vectors (digests of the float32 bytes) and the sub-tree references."""
    from taskkb.store import open_store

    store = open_store(str(db), migrate=False)
    try:
        with store.snapshot() as r:
            tasks = r.get_tasks(r.task_ids())
            rows = [(t.id, t.tree_id, t.source, tuple(r.sources_of(t.id)), t.category,
                     tuple(t.tags), json.dumps(t.meta, sort_keys=True),
                     _sha(t.canonical_json), _sha(t.source_xml), t.content_hash)
                    for t in tasks]
            vectors: dict[str, dict[int, str]] = {}
            for model in r.models():
                for method in ("word", "typed", "sentence"):
                    got: dict[int, str] = {}
                    for ids, chunk in r.iter_embeddings(method, model.id):
                        for i, v in zip(ids.tolist(), chunk, strict=True):
                            got[int(i)] = hashlib.sha256(
                                np.ascontiguousarray(v, dtype="<f4").tobytes()).hexdigest()
                    if got:
                        vectors[f"{method}/{model.name}/{model.checksum}"] = got
            refs = {t.id: r.refs_of(t.id) for t in tasks}
            unresolved = r.unresolved_refs()
    finally:
        store.close()
    return {"tasks": rows, "vectors": vectors, "refs": refs, "unresolved": unresolved}


def _without(snap: dict[str, Any], gone: set[int]) -> dict[str, Any]:
    """A snapshot with some task ids removed (and their vectors and references)."""
    return {"tasks": [t for t in snap["tasks"] if t[0] not in gone],
            "vectors": {k: {i: d for i, d in v.items() if i not in gone}
                        for k, v in snap["vectors"].items()},
            "refs": {i: r for i, r in snap["refs"].items() if i not in gone},
            "unresolved": sorted({ref for i, refs in snap["refs"].items() if i not in gone
                                  for ref, resolved in refs.items() if not resolved})}


def _index_repaired(db: Path) -> dict[str, str]:
    """``taskkb index check`` of the word and lexical indexes, ``taskkb index rebuild`` when
    one fails (it must then pass); the files must hold the store's ids, the word index the
    store's vectors. Returns what each needed ("ok" or "rebuilt")."""
    from taskkb.index import VectorIndex
    from taskkb.kb import KnowledgeBase
    from taskkb.lexical import LexicalIndex

    needed: dict[str, str] = {}
    for method in ("word", "lexical"):
        check = _cli(db, "index", "check", "--method", method, "--json")
        needed[method] = "ok"
        if check.exit_code != 0:
            needed[method] = f"rebuilt ({json.loads(check.output)['status']})"
            rebuilt = _cli(db, "index", "rebuild", "--method", method)
            assert rebuilt.exit_code == 0, rebuilt.output
            check = _cli(db, "index", "check", "--method", method, "--json")
        assert check.exit_code == 0, check.output
        assert json.loads(check.output)["status"] == "ok"
    with KnowledgeBase(db) as kb:
        all_ids = np.array(kb.store.task_ids(), dtype=np.int64)
        ids, vectors = kb.vectors("word")
        index, _ = VectorIndex.load(Path(kb.check_index("word")["path"]))
        assert len(index) == len(ids) and index.contains(ids).all()  # none lost or doubled
        unit = vectors / np.linalg.norm(vectors.astype(np.float64), axis=1)[:, None]
        assert np.allclose(index.unit_vectors(ids), unit, atol=1e-6)
        for profile in kb.check_lexical()["profiles"].values():
            lexical = LexicalIndex.load(Path(profile["path"]))
            assert np.array_equal(np.sort(lexical.ids), all_ids)
            assert len(set(lexical.ids.tolist())) == len(lexical.ids)
    return needed


# -- corpora and base databases ----------------------------------------------------------------


@functools.cache
def _generator() -> Any:
    """bench/generate_trees.py as a module (loaded once)."""
    spec = importlib.util.spec_from_file_location("generate_trees", GENERATOR)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("generate_trees", module)
    spec.loader.exec_module(module)
    return module


def _generate(out: Path, n: int, seed: int, first: int = 0) -> list[Path]:
    """``n`` generated trees, 3 per file (bench/generate_trees.py, its built-in vocabulary);
    ``first`` offsets the tree numbers (so that their IDs differ from another run's)."""
    gen = _generator()
    vocab = gen.builtin_vocabulary()
    paths = []
    for f, start in enumerate(range(first, first + n, 3)):
        text, _ = gen.file_xml(start, min(3, first + n - start), seed, vocab, 0.5)
        path = out / f"t{f:04d}.xml"
        out.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
        paths.append(path)
    return paths


_TREE = re.compile(r"\s*<BehaviorTree ID=\"[^\"]+\">.*?</BehaviorTree>", re.S)


def _edit(paths: list[Path], seed: int) -> None:
    """Edit stored files: of every four, one unchanged, one with its first tree changed in
    place (wrapped in a Sequence with one more action), one with its last tree dropped, one
    rewritten with other trees."""
    for k, path in enumerate(paths):
        text = path.read_text(encoding="utf-8")
        if k % 4 == 1:
            head = _TREE.search(text)
            assert head is not None
            block = head.group(0)
            opened = block.index(">") + 1
            changed = (block[:opened] + "<Sequence><AlwaysSuccess/>"
                       + block[opened:-len("</BehaviorTree>")] + "</Sequence></BehaviorTree>")
            text = text.replace(block, changed, 1)
        elif k % 4 == 2:
            blocks = _TREE.findall(text)
            assert len(blocks) >= 2
            text = text.replace(blocks[-1], "", 1)
        elif k % 4 == 3:
            gen = _generator()
            text, _ = gen.file_xml(10_000 + 3 * k, 3, seed, gen.builtin_vocabulary(), 0.5)
        path.write_text(text, encoding="utf-8")


def _copy_db(src: Path, dst_dir: Path) -> Path:
    """A copy of a base database and its index files (the base has no -wal file)."""
    from taskkb.location import index_dir_of

    assert not _wal(src).exists() and not Path(f"{src}-shm").exists()
    dst_dir.mkdir(parents=True, exist_ok=True)
    dst = dst_dir / "kb.sqlite"
    shutil.copy(src, dst)
    if index_dir_of(src).exists():
        shutil.copytree(index_dir_of(src), index_dir_of(dst))
    return dst


def _in_process(db: Path, *args: str) -> None:
    result = _cli(db, *args)
    assert result.exit_code == 0, result.output


_TASK_COLS = ("id", "tree_id", "source", "category", "tags", "meta", "canonical_json",
              "source_xml", "content_hash", "from_stdin", "created_at", "updated_at")


def _grow_0001(db: Path, n: int, seed: int) -> None:
    """Add ``n`` tasks with large, distinct source texts (every third without one) to a 0001
    file, as test_migration_0002.py grows it, so that its upgrade has work to be killed in
    (words of a 600-word vocabulary here, so that rebuilding the lexical index stays cheap).
    Plain SQL on the frozen 0001 schema."""
    rng = random.Random(seed)
    con = sqlite3.connect(db)
    try:
        tpl = con.execute(
            f"SELECT {', '.join(_TASK_COLS)} FROM tasks ORDER BY id LIMIT 1").fetchone()
        base = dict(zip(_TASK_COLS, tpl, strict=True))
        start = con.execute(
            "SELECT seq FROM sqlite_sequence WHERE name = 'tasks'").fetchone()[0]
        rows = []
        for i in range(n):
            words = " ".join(rng.choice(("pick", "place", "weld", "cut", "move", "scan"))
                             + str(rng.randrange(100)) for _ in range(3000))
            xml = f'<root><BehaviorTree ID="T{i}"><!-- {words} --><A/></BehaviorTree></root>'
            rows.append({**base, "id": start + 1 + i, "tree_id": f"T{i}",
                         "source": f"g{i}.xml", "source_xml": xml if i % 3 else None,
                         "content_hash": f"{i:064x}"})
        cols = ", ".join(_TASK_COLS)
        marks = ", ".join(f":{c}" for c in _TASK_COLS)
        con.executemany(f"INSERT INTO tasks ({cols}) VALUES ({marks})", rows)
        con.commit()
    finally:
        con.close()


@dataclass
class Kind:
    """One kind of trial: its base database, its command and the uninterrupted reference."""

    base: Path
    args: Callable[[Path, random.Random], list[str]]
    window: float = 0.0
    writes: tuple[float, float] = (0.0, 0.0)
    reference: dict[str, Any] = field(default_factory=dict)
    stdout: str = ""
    base_snapshot: dict[str, Any] = field(default_factory=dict)
    batches: list[set[str]] = field(default_factory=list)


class Lab:
    """The prepared bases (built once per module) and each kind's reference, measured on
    first use."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.kinds: dict[str, Kind] = {}
        fresh = _generate(root / "new", 300, seed=1)
        edited = _generate(root / "edited", 180, seed=2, first=1_000)
        extra = _generate(root / "extra", 30, seed=3, first=2_000)
        self.fresh_dir, self.edited_dir = root / "new", root / "edited"
        assert len(fresh) == 100 and len(edited) == 60 and len(extra) == 10

        # With word and lexical indexes: the bundled corpus; that plus 60 files (edited later).
        small = root / "base-small" / "kb.sqlite"
        _in_process(small, "ingest", str(TRAIN))
        _in_process(small, "index", "rebuild", "--method", "lexical")
        full = _copy_db(small, root / "base-full")
        _in_process(full, "ingest", str(self.edited_dir))
        _edit(edited, seed=4)
        # Indexes behind the database: another process ingested and removed since.
        behind = _copy_db(full, root / "base-behind")
        from taskkb.location import index_dir_of

        saved = root / "behind-index"
        shutil.copytree(index_dir_of(behind), saved)
        _in_process(behind, "ingest", str(root / "extra"))
        _in_process(behind, "remove", "3", "17", "40", "41", "77")
        shutil.rmtree(index_dir_of(behind))
        shutil.copytree(saved, index_dir_of(behind))
        assert _cli(behind, "index", "check", "--json").exit_code == 1  # behind indeed
        # A 0001 knowledge base with work for its upgrade.
        old = root / "base-0001" / "kb.sqlite"
        old.parent.mkdir()
        shutil.copy(FIXTURE_0001, old)
        _grow_0001(old, 400, seed=11)
        for db in (small, full, behind, old):
            assert not _wal(db).exists()

        def remove_args(db: Path, rng: random.Random) -> list[str]:
            ids = self.kinds["remove"].base_snapshot["tasks"]
            chosen = rng.sample([t[0] for t in ids], rng.randint(40, 80))
            return _argv(db, "remove", *map(str, chosen))

        self.kinds = {
            "ingest": Kind(small, lambda db, _: _argv(db, "ingest", str(self.fresh_dir),
                                                      "--batch-size", str(BATCH))),
            "reingest": Kind(full, lambda db, _: _argv(db, "ingest", str(self.edited_dir),
                                                       "--batch-size", str(BATCH))),
            "remove": Kind(full, remove_args),
            "rebuild-word": Kind(full, lambda db, _: _argv(db, "index", "rebuild",
                                                           "--method", "word")),
            "rebuild-lexical": Kind(full, lambda db, _: _argv(db, "index", "rebuild",
                                                              "--method", "lexical")),
            "query": Kind(behind, lambda db, _: _argv(db, "similar", "--text", QUERY,
                                                      "--method", "hybrid", "-k", "10",
                                                      "--json")),
            "upgrade": Kind(old, lambda db, _: _argv(db, "db", "upgrade")),
        }
        self._measured: set[str] = set()

    def kind(self, name: str) -> Kind:
        """The kind, its reference run done (once)."""
        kind = self.kinds[name]
        if name in self._measured:
            return kind
        kind.base_snapshot = ({"raw": _raw_rows(kind.base)} if name == "upgrade"
                              else _snapshot(kind.base))
        ref = _copy_db(kind.base, self.root / f"reference-{name}")
        kind.window, kind.writes, kind.stdout = _timed_run(ref, kind.args(ref,
                                                                         random.Random(-1)))
        _check_sqlite(ref)
        if name == "remove":  # the reference is the base without the ids
            kind.reference = {}
        else:
            kind.reference = _snapshot(ref)
        if name == "ingest":
            kind.batches = _batches(kind.base_snapshot, kind.reference)
        self._measured.add(name)
        return kind


def _batches(base: dict[str, Any], after: dict[str, Any]) -> list[set[str]]:
    """The files of each ingest transaction, in order (from the uninterrupted run's ids)."""
    old = {t[0] for t in base["tasks"]}
    order: list[str] = []
    for t in sorted(after["tasks"]):
        if t[0] not in old and t[2] not in order:
            order.append(t[2])
    return [set(order[i : i + BATCH]) for i in range(0, len(order), BATCH)]


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Lab:
    return Lab(tmp_path_factory.mktemp("crash-trials"))


# -- the trials --------------------------------------------------------------------------------


def _check_killed_state(name: str, kind: Kind, db: Path, args: list[str]) -> dict[str, Any]:
    """What the kill left must be a state the command may leave."""
    info: dict[str, Any] = {}
    if name == "upgrade":
        schema = _schema(db)
        info["schema"] = schema
        if schema == "0001":
            assert _raw_rows(db) == kind.base_snapshot["raw"]
        return info
    snap = _snapshot(db)
    if name == "ingest":
        base_ids = {t[0] for t in kind.base_snapshot["tasks"]}
        assert [t for t in snap["tasks"] if t[0] in base_ids] == kind.base_snapshot["tasks"]
        new = [t for t in snap["tasks"] if t[0] not in base_ids]
        sources = {t[2] for t in new}
        whole = 0
        while whole < len(kind.batches) and kind.batches[whole] <= sources:
            whole += 1
        assert sources == set().union(*kind.batches[:whole]), "a batch was half written"
        assert new == [t for t in kind.reference["tasks"] if t[0] not in base_ids][:len(new)]
        info["batches"] = whole
    elif name == "remove":
        chosen = {int(a) for a in args[args.index("remove") + 1:]}
        left = {t[0] for t in snap["tasks"]}
        removed = chosen - left
        info["removed"] = len(removed)
        assert snap == _without(kind.base_snapshot, removed)
        assert removed in (set(), chosen), (
            f"{len(removed)} of {len(chosen)} ids removed: a remove is all or nothing")
    elif name != "reingest":  # index writes: the database is untouched
        assert snap == kind.base_snapshot
    return info


@pytest.mark.parametrize("seed", SEEDS, ids=[f"{s}-{KINDS[s % len(KINDS)]}" for s in SEEDS])
def test_kill_9(seed: int, lab: Lab, tmp_path: Path) -> None:
    name = KINDS[seed % len(KINDS)]
    kind = lab.kind(name)
    rng = random.Random(seed)
    if seed % 2:  # anywhere in the work
        delay = rng.uniform(0.0, 0.9) * kind.window
    else:  # while it writes (as the reference run did), give or take 20 ms
        delay = rng.uniform(max(0.0, kind.writes[0] - 0.02), kind.writes[1] + 0.02)
    for attempt in range(KILL_TRIES):
        work = tmp_path / f"try{attempt}"
        db = _copy_db(kind.base, work)
        args = kind.args(db, random.Random(seed))
        if _run_and_kill(db, args, delay):
            break
        delay /= 2
    else:
        pytest.fail(f"no kill landed inside the work (window {kind.window:.2f} s)")

    _check_sqlite(db)
    info = _check_killed_state(name, kind, db, args)

    again = subprocess.run(args, env=_ENV, capture_output=True, text=True, cwd=db.parent,
                           timeout=300)
    if name == "remove" and info["removed"]:
        # The removal had committed: the ids are unknown now, said in one line; nothing moves.
        assert again.returncode == 1
        assert again.stderr.startswith("Error: no task with id "), again.stderr
        assert len(again.stderr.strip().splitlines()) == 1
    else:
        assert again.returncode == 0, again.stderr
    if name == "query":
        assert again.stdout == kind.stdout
    _check_sqlite(db)
    info["index"] = _index_repaired(db)

    after = _snapshot(db)
    if name == "remove":
        chosen = {int(a) for a in args[args.index("remove") + 1:]}
        assert after == _without(kind.base_snapshot, chosen)
    elif name in ("rebuild-word", "rebuild-lexical", "query"):
        assert after == kind.base_snapshot == kind.reference
    else:
        assert after == kind.reference
    # A kill during an index save leaves its temporary file (nothing reads it): counted.
    from taskkb.location import index_dir_of

    info["stray_tmp"] = len(list(index_dir_of(db).glob("*.tmp")))
    log = os.environ.get("TASKKB_CRASH_LOG")
    if log:
        with open(log, "a", encoding="utf-8") as fh:
            fh.write(json.dumps({"seed": seed, "kind": name, "delay": round(delay, 3),
                                 "window": round(kind.window, 3),
                                 "writes": [round(w, 3) for w in kind.writes],
                                 "tries": attempt + 1,
                                 **info}) + "\n")


def test_a_remove_of_many_ids_is_one_transaction(lab: Lab, tmp_path: Path) -> None:
    """The fix the remove trials found: ``taskkb remove`` deleted its ids one transaction
    each, so a kill in the middle left some removed (and the same command then failed on
    the first of them). Now one transaction: the store's revision moves by one."""
    from taskkb.store import open_store

    db = _copy_db(lab.kinds["remove"].base, tmp_path)
    store = open_store(str(db), migrate=False)
    try:
        before, ids = store.revision(), store.task_ids()[5:45]
    finally:
        store.close()
    result = _cli(db, "remove", *map(str, ids))
    assert result.exit_code == 0, result.output
    store = open_store(str(db), migrate=False)
    try:
        assert store.revision() == before + 1
        assert not set(store.task_ids()) & set(ids)
    finally:
        store.close()
