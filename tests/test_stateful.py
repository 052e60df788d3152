"""A stateful test of the KnowledgeBase (hypothesis.stateful): random sequences of writing a
file, ingesting it (or the whole folder), editing it and ingesting it again, corrupting it,
removing tasks, similar (by id and by tree, both measures), rebuilding the index and
reopening the knowledge base, each checked against a plain in-memory model: a dict of
tasks by content hash with the (file, tree ID) keys that hold each one, and brute-force
cosines in numpy over the vectors the model computes itself with the same embedding
method. Answers (ids and scores, tie-aware), counts, ids, sources and vectors must agree.

Runs on a SQLite file and on PostgreSQL (a fresh database per example; skipped cleanly
when no server can be had, as the store tests are). The model follows the store's
documented rules (docs/store.md, ``Transaction.add_tasks``): same content is one task,
a changed key moves to the new content (the old task updated in place when nothing else
holds it), trees that left a file are dropped, a task's primary source is the first file
that stored it until that file lets it go (then the smallest holder). Sub-tree IDs are
private to their file here: re-linking across files (see test_properties.py) is not what
this test is about.
"""

from __future__ import annotations

import math
import shutil
import tempfile
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from hypothesis import event, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
    run_state_machine_as_test,
)

from taskkb.formats import write_json, write_xml
from taskkb.kb import KnowledgeBase
from taskkb.methods.word import WordMethod
from taskkb.tree import Kind, Node, Tree

A, C, SEQ, FB, DEC, SUB = (Kind.ACTION, Kind.CONDITION, Kind.SEQUENCE, Kind.FALLBACK,
                           Kind.DECORATOR, Kind.SUBTREE)
SLOTS = ("f0.xml", "f1.xml", "f2.json", "f3.xml")
TOP_IDS = ("Pick", "Wäge", "取る")
WORDS = ("Pick", "PlaceCup", "OpenGripper", "IsDoorOpen", "MoveBase", "pour_water", "Weld",
         "CutApple", "Wait", "IsBatteryLow", "Überprüfen", "zzqx")
COS_TOL = 2e-5  # float32 vectors, FAISS inner products in float32
MAG_TOL = 1e-5

# A few fixed bodies, so that two files often hold the very same tree (one task, two keys).
POOL = (
    Node(SEQ, "Sequence", children=(Node(A, "Pick"), Node(A, "PlaceCup"))),
    Node(FB, "Fallback", children=(Node(C, "IsDoorOpen"), Node(A, "OpenGripper"))),
    Node(A, "MoveBase", "to kitchen", {"goal": "{goal}"}),
    Node(SEQ, "Sequence", children=(Node(A, "Pick"), Node(A, "Pick"))),
)

names = st.one_of(st.none(), st.sampled_from(["left arm", "Ünïcødé", "取る", "x"]))
ports = st.dictionaries(st.sampled_from(["goal", "speed", "target"]),
                        st.sampled_from(["{goal}", "1.5", "ä<&>\"", ""]), max_size=2)


def bodies(sub_id: str | None, sub: Node | None, ext: str, depth: int = 3
           ) -> st.SearchStrategy[Node]:
    """A tree body: leaves of known words, sequences, fallbacks, decorators, a linked
    reference to the file's own sub-tree (with ports) and unresolved references."""
    leaf = st.builds(Node, st.sampled_from([A, C]), st.sampled_from(WORDS), names, ports)
    base = [leaf, st.builds(Node, st.just(SUB), st.just(ext), names, ports)]
    if sub_id is not None and sub is not None:
        base.append(st.builds(Node, st.just(SUB), st.just(sub_id), names, ports,
                              st.just((sub,))))
    if depth <= 1:
        return st.one_of(base)
    child = bodies(sub_id, sub, ext, depth - 1)
    kids = st.lists(child, min_size=1, max_size=3).map(tuple)
    return st.one_of(
        *base,
        st.sampled_from(POOL),
        st.builds(Node, st.sampled_from([SEQ, FB]),
                  st.sampled_from(["Sequence", "ReactiveSequence", "Fallback"]), names, ports,
                  kids).map(_kind_fixed),
        st.builds(Node, st.just(DEC), st.sampled_from(["Inverter", "Retry", "Repeat"]), names,
                  ports, child.map(lambda c: (c,))),
    )


def _kind_fixed(node: Node) -> Node:
    """Sequence IDs with the sequence kind, fallbacks with the fallback kind."""
    kind = FB if node.id == "Fallback" else SEQ
    return Node(kind, node.id, node.name, node.ports, node.children)


@st.composite
def file_contents(draw: st.DrawFn, slot: int) -> list[Tree]:
    """The trees of file ``slot``: maybe its own sub-tree ``Sub<slot>``, then 1-3 top trees
    with IDs shared across files (so that files can hold the same tree)."""
    sub_id, sub = None, None
    trees: list[Tree] = []
    if draw(st.booleans()):
        sub_id = f"Sub{slot}"
        sub = draw(bodies(None, None, f"Ext{slot}", depth=2))
        trees.append(Tree(sub_id, sub))
    top = draw(st.lists(st.sampled_from(TOP_IDS), min_size=1, max_size=3, unique=True))
    for tid in top:
        # Mostly one of two pool bodies: the same tree in two files is common.
        body = draw(st.one_of(st.sampled_from(POOL[:2]), st.sampled_from(POOL[:2]),
                              bodies(sub_id, sub, f"Ext{slot}")))
        trees.append(Tree(tid, body))
    return draw(st.permutations(trees))


@dataclass
class MTask:
    """A task of the model."""

    id: int | None  # None until the ingest that creates it has told us
    tree: Tree
    source: str  # primary source
    keys: set[tuple[str, str]] = field(default_factory=set)


class Model:
    """The knowledge base as plain data."""

    def __init__(self) -> None:
        self.tasks: dict[str, MTask] = {}  # by content hash
        self.key_owner: dict[tuple[str, str], MTask] = {}

    def by_id(self) -> dict[int, MTask]:
        return {t.id: t for t in self.tasks.values() if t.id is not None}

    def _drop(self, task: MTask) -> None:
        for key in task.keys:
            self.key_owner.pop(key, None)
        del self.tasks[task.tree.content_hash]

    def ingest(self, files: list[tuple[str, list[Tree]]]) -> dict[str, int]:
        """One batch (one transaction): every file's trees in order, then the trees that
        left the files are dropped. Returns the report's counts."""
        counts = {"stored": 0, "updated": 0, "duplicates": 0, "removed": 0}
        touched: list[MTask] = []
        for source, trees in files:
            for tree in trees:
                key = (source, tree.id)
                h = tree.content_hash
                dup = self.tasks.get(h)
                old = self.key_owner.get(key)
                if old is not None and old is dup:
                    counts["duplicates"] += 1
                    continue
                if old is not None:
                    old.keys.discard(key)
                    del self.key_owner[key]
                    if not old.keys:
                        if dup is None:  # updated in place: same id, new content
                            del self.tasks[old.tree.content_hash]
                            old.tree, old.source = tree, source
                            old.keys.add(key)
                            self.key_owner[key] = old
                            self.tasks[h] = old
                            counts["updated" if old.id is not None else "stored"] += 1
                            continue
                        self._drop(old)  # its new content is stored already
                    else:
                        touched.append(old)
                if dup is not None:
                    dup.keys.add(key)
                    self.key_owner[key] = dup
                    counts["duplicates"] += 1
                else:
                    new = MTask(None, tree, source, {key})
                    self.tasks[h] = new
                    self.key_owner[key] = new
                    counts["stored"] += 1
        for task in touched:  # a task that lost its primary file names another holder
            if task.tree.content_hash in self.tasks:
                self._renamed(task)
        for source, trees in files:
            keep = {t.id for t in trees}
            for key in [k for k in self.key_owner if k[0] == source and k[1] not in keep]:
                task = self.key_owner.pop(key)
                task.keys.discard(key)
                if not task.keys:
                    self._drop(task)
                    if task.id is not None:
                        counts["removed"] += 1
                else:
                    self._renamed(task)
        return counts

    @staticmethod
    def _renamed(task: MTask) -> None:
        holders = {src for src, _ in task.keys}
        if task.source not in holders and holders:
            task.source = min(holders)

    def remove(self, task_id: int) -> bool:
        task = self.by_id().get(task_id)
        if task is None:
            return False
        self._drop(task)
        return True


# ---------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def word() -> WordMethod:
    return WordMethod()  # GloVe 6B 50d, in-package: loaded once for the module


@pytest.fixture(params=["sqlite", "postgresql"])
def new_database(request: pytest.FixtureRequest):
    """A function making a fresh database URL per state-machine run (and a cleanup)."""
    made: list[tuple[str, str]] = []
    if request.param == "sqlite":
        def make(folder: Path) -> str:
            return f"sqlite:///{folder / 'kb.sqlite'}"

        yield make
        return
    import sqlalchemy as sa

    server = sa.engine.make_url(request.getfixturevalue("pg_server_url"))
    if server.drivername == "postgresql":
        server = server.set(drivername="postgresql+psycopg")
    admin = sa.create_engine(server, isolation_level="AUTOCOMMIT", poolclass=sa.pool.NullPool)

    def make_pg(folder: Path) -> str:
        name = f"taskkb_state_{uuid.uuid4().hex[:12]}"
        with admin.connect() as conn:
            conn.exec_driver_sql(f'CREATE DATABASE "{name}"')
        made.append(("pg", name))
        return server.set(database=name).render_as_string(hide_password=False)

    try:
        yield make_pg
    finally:
        with admin.connect() as conn:
            for _, name in made:
                conn.exec_driver_sql(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        admin.dispose()


# ---------------------------------------------------------------------------- comparisons


def _cos_of(angular: float) -> float:
    """The cosine behind an Eq. (4) score (better conditioned to compare near 1)."""
    return math.cos((1.0 - angular) * math.pi / 2.0)


def _norm_rows(x: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return np.divide(x, n, out=np.zeros_like(x), where=n > 0)


def check_answers(results: list[tuple[int, float]], expected: dict[int, float], k: int, tol: float,
                  what: str) -> None:
    """Tie-aware: ``results`` (id, score) must be a best-``k`` of ``expected`` (id -> score):
    as many as there can be, distinct, each with its own score, and the i-th score equal to
    the i-th best score there is (so any order among equal scores is fine)."""
    got = list(results)
    best = sorted(expected.values(), reverse=True)
    assert len(got) == min(k, len(expected)), (what, got, best)
    ids = [i for i, _ in got]
    assert len(set(ids)) == len(ids), (what, ids)
    for (task_id, score), want in zip(got, best, strict=False):
        assert task_id in expected, (what, task_id)
        assert abs(score - expected[task_id]) <= tol, (what, task_id, score, expected[task_id])
        assert abs(score - want) <= tol, (what, got, best)


# ---------------------------------------------------------------------------- the machine


class KnowledgeBaseMachine(RuleBasedStateMachine):
    """The rules; ``word`` and ``make_url`` are set on the class by the test."""

    word: WordMethod
    make_url: object

    def __init__(self) -> None:
        super().__init__()
        self.tmp = Path(tempfile.mkdtemp(prefix="taskkb-state-"))
        self.folder = self.tmp / "trees"
        self.folder.mkdir()
        self.url = type(self).make_url(self.tmp)  # type: ignore[operator]
        self.kb = KnowledgeBase(self.url, index_dir=self.tmp / "index",
                                methods={"word": self.word})
        self.model = Model()
        self.on_disk: dict[str, list[Tree] | None] = {}  # None: not a tree file
        self.vectors: dict[str, np.ndarray] = {}  # by content hash

    def teardown(self) -> None:
        self.kb.close()
        shutil.rmtree(self.tmp, ignore_errors=True)

    # -- helpers ----------------------------------------------------------------------

    def path(self, slot: int) -> str:
        return str(self.folder / SLOTS[slot])

    def vector(self, tree: Tree) -> np.ndarray:
        h = tree.content_hash
        if h not in self.vectors:
            self.vectors[h] = self.word.embed([tree]).vectors[0].astype(np.float64)
        return self.vectors[h]

    def _ingest(self, slots: list[int], inputs: list[str]) -> None:
        files = [(self.path(s), self.on_disk[self.path(s)]) for s in sorted(slots)]
        readable = [(p, t) for p, t in files if t is not None]
        old_ids = {h: t.id for h, t in self.model.tasks.items()}
        want = self.model.ingest(readable)
        report = self.kb.ingest(inputs, jobs=0)
        assert len(report.rejected) == len(files) - len(readable), report.rejected
        got = {k: getattr(report, k) for k in want}
        assert got == want, (got, want)
        assert report.reembedded == 0  # sub-trees are private to their file here
        stored = self.kb.store.ids_by_content_hash(list(self.model.tasks))
        assert set(stored) == set(self.model.tasks)
        live = set()
        for h, task in self.model.tasks.items():
            if task.id is None:
                task.id = stored[h]
            else:  # an existing task keeps its id (duplicate, or updated in place)
                assert stored[h] == task.id, (h, task.id, stored[h], old_ids.get(h))
            live.add(task.id)
        assert len(live) == len(self.model.tasks)

    # -- rules ------------------------------------------------------------------------

    def _write(self, data: st.DataObject, slot: int) -> str:
        trees = data.draw(file_contents(slot), label=f"content of {SLOTS[slot]}")
        p = self.path(slot)
        text = write_json(trees) if p.endswith(".json") else write_xml(trees)
        Path(p).write_text(text, encoding="utf-8")
        self.on_disk[p] = trees
        return p

    @initialize(data=st.data(), slots=st.sets(st.integers(0, len(SLOTS) - 1), min_size=1,
                                              max_size=3))
    def start_with_files(self, data: st.DataObject, slots: set[int]) -> None:
        assert self.kb.count() == 0
        for slot in sorted(slots):
            self._write(data, slot)
        self._ingest(sorted(slots), [str(self.folder)])

    @rule(data=st.data(), slot=st.integers(0, len(SLOTS) - 1))
    def write_file(self, data: st.DataObject, slot: int) -> None:
        self._write(data, slot)

    @rule(data=st.data(), slot=st.integers(0, len(SLOTS) - 1))
    def edit_and_ingest(self, data: st.DataObject, slot: int) -> None:
        p = self._write(data, slot)
        self._ingest([slot], [p])

    @rule(slot=st.integers(0, len(SLOTS) - 1),
          junk=st.sampled_from([b"<root><BehaviorTree ID='x'>", b"{\"id\": 1}", b"\x00\x01",
                                b"<root BTCPP_format='4'></root>"]))
    def corrupt_file(self, slot: int, junk: bytes) -> None:
        p = self.path(slot)
        Path(p).write_bytes(junk)
        self.on_disk[p] = None

    @precondition(lambda self: bool(self.on_disk))
    @rule(data=st.data())
    def ingest_one(self, data: st.DataObject) -> None:
        p = data.draw(st.sampled_from(sorted(self.on_disk)), label="file")
        self._ingest([SLOTS.index(Path(p).name)], [p])

    @precondition(lambda self: bool(self.on_disk))
    @rule()
    def ingest_folder(self) -> None:
        slots = [SLOTS.index(Path(p).name) for p in self.on_disk]
        self._ingest(slots, [str(self.folder)])

    @precondition(lambda self: bool(self.model.tasks))
    @rule(data=st.data())
    def remove(self, data: st.DataObject) -> None:
        ids = sorted(self.model.by_id())
        task_id = data.draw(st.one_of(st.sampled_from(ids), st.integers(10_000, 10_010)),
                            label="task id")
        assert self.kb.remove(task_id) == self.model.remove(task_id)

    @precondition(lambda self: len(self.model.tasks) >= 2)
    @rule(data=st.data(), k=st.integers(1, 4), measure=st.sampled_from(["angular",
                                                                        "magnitude"]))
    def similar_by_id(self, data: st.DataObject, k: int, measure: str) -> None:
        by_id = self.model.by_id()
        task_id = data.draw(st.sampled_from(sorted(by_id)), label="query id")
        query = self.vector(by_id[task_id].tree)
        results = self.kb.similar(task_id, k=k, method="word", measure=measure)
        self._check(results, query, exclude=task_id, k=k, measure=measure)

    @precondition(lambda self: any(self.on_disk.values()) and bool(self.model.tasks))
    @rule(data=st.data(), k=st.integers(1, 4))
    def similar_by_tree(self, data: st.DataObject, k: int) -> None:
        trees = [t for ts in self.on_disk.values() if ts for t in ts]
        tree = data.draw(st.sampled_from(trees), label="query tree")
        own = self.model.tasks.get(tree.content_hash)
        exclude = own.id if own is not None else None
        if exclude is not None and len(self.model.tasks) < 2:
            return
        results = self.kb.similar(tree, k=k, method="word")
        self._check(results, self.vector(tree), exclude=exclude, k=k, measure="angular")

    @precondition(lambda self: bool(self.model.tasks))
    @rule()
    def rebuild_index(self) -> None:
        index = self.kb.rebuild_index("word")
        assert len(index) == len(self.model.tasks)
        report = self.kb.check_index("word")
        assert report["vectors_in_db"] == len(self.model.tasks)

    @rule()
    def reopen(self) -> None:
        """Another process's view: a new KnowledgeBase on the same database and index."""
        self.kb.close()
        self.kb = KnowledgeBase(self.url, index_dir=self.tmp / "index",
                                methods={"word": self.word})

    # -- the comparison of answers ----------------------------------------------------

    def _check(self, results, query: np.ndarray, *, exclude: int | None, k: int,
               measure: str) -> None:
        by_id = self.model.by_id()
        ids = sorted(i for i in by_id if i != exclude)
        vecs = np.array([self.vector(by_id[i].tree) for i in ids])
        q = query / np.linalg.norm(query) if np.linalg.norm(query) > 0 else query
        cos = dict(zip(ids, (_norm_rows(vecs) @ q).tolist(), strict=True))
        for r in results:  # what each answer says about itself
            task = by_id[r.id]
            assert (r.tree, r.source) == (task.tree.id, task.source)
        if measure == "angular":
            check_answers([(r.id, _cos_of(r.score)) for r in results], cos, k, COS_TOL,
                          "angular")
            return
        qn = float(np.linalg.norm(query))
        norms = dict(zip(ids, np.linalg.norm(vecs, axis=1).tolist(), strict=True))
        mag = {i: (1.0 - abs(norms[i] - qn) / max(norms[i], qn)) if max(norms[i], qn) > 0
               else 1.0 for i in ids}
        pool = 5 * k
        ranked = sorted(cos.values(), reverse=True)
        if len(ranked) > pool and ranked[pool - 1] - ranked[pool] <= COS_TOL:
            event("magnitude pool boundary tied: answers not checked")
            assert len(results) == min(k, len(ids))
            return
        chosen = {i: mag[i] for i in ids if len(ranked) <= pool or cos[i] > ranked[pool]}
        check_answers([(r.id, r.score) for r in results], chosen, k, MAG_TOL, "magnitude")

    # -- what must hold after every step ---------------------------------------------

    @invariant()
    def same_tasks_sources_and_vectors(self) -> None:
        by_id = self.model.by_id()
        assert self.kb.count() == len(by_id)
        stored = {t.id: t for t in self.kb.store.find_tasks()}
        assert set(stored) == set(by_id)
        for task_id, task in by_id.items():
            row = stored[task_id]
            assert (row.tree_id, row.content_hash, row.source) == (
                task.tree.id, task.tree.content_hash, task.source)
            assert self.kb.store.sources_of(task_id) == sorted({s for s, _ in task.keys})
        if by_id:
            ids, vecs = self.kb.vectors("word")
            assert sorted(ids.tolist()) == sorted(by_id)
            for i, v in zip(ids.tolist(), vecs, strict=True):
                np.testing.assert_allclose(v, self.vector(by_id[i].tree), rtol=0, atol=1e-6)
        unresolved = {n.id for t in self.model.tasks.values() for _, n in t.tree.walk()
                      if n.kind is SUB and not n.children}
        assert set(self.kb.store.unresolved_refs()) == unresolved


def test_knowledge_base_against_a_model(new_database, word: WordMethod) -> None:
    machine = type("Machine", (KnowledgeBaseMachine,), {"word": word,
                                                        "make_url": staticmethod(new_database)})
    base = settings.default  # the profile (tests/conftest.py): a share of its examples
    run_state_machine_as_test(machine, settings=settings(
        base, max_examples=max(5, base.max_examples // 4), stateful_step_count=14))
