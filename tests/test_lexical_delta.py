"""The lexical index's delta segment (taskkb.lexical): an index caught up through a delta (new
rows beside the main segment, tombstones for the main rows replaced or removed) answers as an
index built from scratch of the same tasks (scores bit for bit, rankings, idf, norms), and
as an independent numpy TF-IDF; it survives a save and a load, and its two files cannot be
paired wrongly (a delta for another main file is left out)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from taskkb.kb import KnowledgeBase
from taskkb.lexical import LexicalIndex, delta_path

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ROOT / "corpus" / "train"
TEST = ROOT / "corpus" / "test"

TERMS = [f"t{i:02d}" for i in range(30)]
LATE = [f"late{i}" for i in range(8)] + ["aa-first", "zz-last"]  # arrive later, sort anywhere


def oracle_scores(docs: dict[int, dict[str, float]], query: dict[str, float]) -> np.ndarray:
    """Cosines of TF-IDF rows (sublinear tf, smooth idf, l2), written out with numpy in
    float64 from the documents themselves, rows in ascending id order."""
    ids = sorted(docs)
    terms = sorted({t for d in docs.values() for t in d})
    col = {t: j for j, t in enumerate(terms)}
    counts = np.zeros((len(ids), len(terms)))
    for r, i in enumerate(ids):
        for t, c in docs[i].items():
            counts[r, col[t]] = c
    n = len(ids)
    df = (counts > 0).sum(axis=0)
    idf = np.log((1 + n) / (1 + df)) + 1
    tf = np.where(counts > 0, 1 + np.log(np.where(counts > 0, counts, 1)), 0)
    w = tf * idf
    norms = np.linalg.norm(w, axis=1, keepdims=True)
    w = np.divide(w, norms, out=np.zeros_like(w), where=norms > 0)
    q = np.zeros(len(terms))
    for t, c in query.items():
        if t in col and c > 0:
            q[col[t]] = (1 + np.log(c)) * idf[col[t]]
    if q.any():
        q /= np.linalg.norm(q)
    return w @ q


def random_doc(rng: np.random.Generator, terms: list[str]) -> dict[str, float]:
    chosen = rng.choice(len(terms), int(rng.integers(1, 7)), replace=False)
    return {terms[c]: float(rng.integers(1, 6)) for c in chosen}


def random_query(rng: np.random.Generator) -> dict[str, float]:
    pool = [*TERMS, *LATE, "never-seen"]
    chosen = rng.choice(len(pool), int(rng.integers(1, 6)), replace=False)
    return {pool[c]: float(rng.integers(1, 4)) for c in chosen}


def assert_same_as_built(index: LexicalIndex, docs: dict[int, dict[str, float]],
                         rng: np.random.Generator) -> None:
    """``index`` answers as ``LexicalIndex.build`` of ``docs`` does (bit for bit), and as
    the numpy oracle (to float32 precision)."""
    built = LexicalIndex.build(sorted(docs.items()), revision=index.revision)
    # built: scored by np.add.at alone; index: by the compiled kernel after its first query
    built.main._dense, built.main.compiled = {}, False
    assert index.ids.tolist() == built.ids.tolist() == sorted(docs)
    assert len(index) == len(docs) and index.postings == built.postings
    assert list(index.vocab) == list(built.vocab)
    assert np.array_equal(index.idf, built.idf)
    assert np.array_equal(index.norms, built.norms)
    assert index.manifest() == built.manifest()
    for _ in range(6):
        query = random_query(rng)
        q, qb = index.query(query), built.query(query)
        assert q.columns.tolist() == qb.columns.tolist() and q.unknown == qb.unknown
        assert np.array_equal(q.weights, qb.weights)
        s = index.scores(q)
        assert np.array_equal(s, built.scores(qb))
        np.testing.assert_allclose(s, oracle_scores(docs, query), atol=2e-6)
        for k in (1, 3, len(docs) + 1):
            got, want = index.search(q, k), built.search(qb, k)
            assert got[0].tolist() == want[0].tolist()
            assert np.array_equal(got[1], want[1])
        some = [int(i) for i in rng.choice(sorted(docs), min(4, len(docs)), replace=False)]
        for a, b in zip(index.rank_of(q, some), built.rank_of(qb, some), strict=True):
            assert np.array_equal(a, b)
        for tid in some[:2]:
            assert index.row_terms(tid) == built.row_terms(tid)
            assert index.shared_terms(q, tid, top=50) == built.shared_terms(qb, tid, top=50)
    # A stored task as a query: from its row's postings, as from its terms.
    for tid, terms in docs.items():
        own, analysed = index.task_query(tid), built.query(terms)
        assert own is not None
        assert own.columns.tolist() == analysed.columns.tolist()
        assert np.array_equal(own.weights, analysed.weights)
    assert index.task_query(10**7) is None
    # the whole matrix, as the experiments read it (a delta-backed index folds itself)
    assert index.indptr.tolist() == built.indptr.tolist()
    assert index.rows.tolist() == built.rows.tolist()
    assert np.array_equal(index.counts, built.counts)
    assert np.array_equal(index.weights, built.weights)


def step(rng: np.random.Generator, docs: dict[int, dict[str, float]], next_id: list[int]
         ) -> tuple[dict[int, dict[str, float]], list[int]]:
    """A random write: new tasks (some copies of stored ones, for exact ties), replaced ones
    and removed ones; applied to ``docs``."""
    terms = TERMS + LATE[: int(rng.integers(0, len(LATE) + 1))]
    added: dict[int, dict[str, float]] = {}
    for _ in range(int(rng.integers(0, 5))):
        doc = (dict(docs[int(rng.choice(sorted(docs)))]) if docs and rng.random() < 0.3
               else random_doc(rng, terms))
        added[next_id[0]] = doc
        next_id[0] += int(rng.integers(1, 3))
    stored = sorted(docs)
    for i in rng.choice(stored, min(len(stored), int(rng.integers(0, 3))), replace=False):
        added[int(i)] = random_doc(rng, terms)
    removed = [int(i) for i in rng.choice(stored, min(len(stored), int(rng.integers(0, 3))),
                                          replace=False) if int(i) not in added]
    if rng.random() < 0.1:  # also an id never stored, and one both removed and re-added
        removed.append(10**6)
        if added:
            removed.append(next(iter(added)))
    for i in removed:
        docs.pop(i, None)
    docs.update(added)
    return added, removed


@pytest.mark.parametrize("seed", range(6))
def test_random_writes_through_the_delta_equal_a_build(seed: int, tmp_path: Path) -> None:
    rng = np.random.default_rng(seed)
    docs = {i: random_doc(rng, TERMS) for i in range(1, 41)}
    for i in range(41, 46):  # copies: equal rows, some in the main segment, some not
        docs[i] = dict(docs[i - 40])
    index = LexicalIndex.build(sorted(docs.items()), revision=1)
    path = tmp_path / "lexical-tree.idx"
    index.save(path)
    next_id = [100]
    folds = deltas = 0
    for revision in range(2, 26):
        added, removed = step(rng, docs, next_id)
        fold = bool(rng.random() < 0.15)
        before = index
        index = index.updated(added.items(), remove=removed, revision=revision,
                              fold=fold)
        assert index.revision == revision and before.revision == revision - 1
        folds += index.alone
        deltas += not index.alone
        assert_same_as_built(index, docs, rng)
        # saved: only the delta is written while the main segment stays
        main_bytes = path.read_bytes()
        index.save(path)
        if not fold:
            assert path.read_bytes() == main_bytes
            assert delta_path(path).exists() or index.alone
        back = LexicalIndex.load(path)
        assert back.revision == revision
        assert_same_as_built(back, docs, rng)
        if rng.random() < 0.5:
            index = back  # go on from the loaded one (its main segment mapped from disk)
    assert deltas > 10 and folds > 0
    assert [p.name for p in tmp_path.iterdir() if p.suffix == ".tmp"] == []


def test_the_delta_is_folded_in_when_it_passes_the_fraction(tmp_path: Path,
                                                          monkeypatch) -> None:
    import taskkb.lexical.index as lexical

    monkeypatch.setattr(lexical, "FOLD_FRACTION", 0.2)
    rng = np.random.default_rng(9)
    docs = {i: random_doc(rng, TERMS) for i in range(1, 51)}
    index = LexicalIndex.build(sorted(docs.items()))
    path = tmp_path / "x.idx"
    index.save(path)
    sizes = []
    for j in range(12):
        added = {100 + j: random_doc(rng, TERMS)}
        docs.update(added)
        index = index.updated(added.items(), revision=j + 1)
        index.save(path)
        sizes.append(len(index.delta.ids))
        assert (not delta_path(path).exists()) == index.alone
    # 50 main rows: the 11th new one passes 20 % and folds (then the delta starts again)
    assert sizes == [*range(1, 11), 0, 1]
    assert_same_as_built(LexicalIndex.load(path), docs, rng)


def test_equal_rows_in_main_and_delta_tie_and_are_ordered_by_id() -> None:
    doc = {"t01": 2.0, "t02": 1.0, "t03": 3.0}
    index = LexicalIndex.build([(1, doc), (2, {"t04": 1.0}), (3, dict(doc))])
    index = index.updated([(7, dict(doc)), (5, {"t01": 1.0})], remove=[2], fold=False)
    assert not index.alone
    q = index.query({"t01": 1.0, "t03": 1.0})
    ids, scores = index.search(q, 3)
    assert ids.tolist() == [1, 3, 7] and scores[0] == scores[1] == scores[2]


def test_a_delta_for_another_main_file_is_left_out(tmp_path: Path) -> None:
    """A fold writes a new main file and then removes the delta: a crash between the two
    leaves the old delta beside a main file it does not belong to, which load leaves out
    (the index is then at the main file's revision, from which catching up is right)."""
    rng = np.random.default_rng(3)
    docs = {i: random_doc(rng, TERMS) for i in range(1, 31)}
    path = tmp_path / "x.idx"
    index = LexicalIndex.build(sorted(docs.items()), revision=1)
    index.save(path)
    index = index.updated([(40, random_doc(rng, TERMS))], remove=[3], revision=2, fold=False)
    index.save(path)
    old_delta = delta_path(path).read_bytes()
    folded = index.folded()
    assert folded.alone and folded is not index
    folded.revision = 2
    folded.save(path)
    assert not delta_path(path).exists()
    delta_path(path).write_bytes(old_delta)  # as if killed before the delta went
    back = LexicalIndex.load(path)
    assert back.alone and back.revision == 2 and back.ids.tolist() == index.ids.tolist()
    # and a main file rebuilt over an old delta: the same
    LexicalIndex.build(sorted(docs.items()), revision=5).save(path)
    delta_path(path).write_bytes(old_delta)
    back = LexicalIndex.load(path)
    assert back.alone and back.revision == 5 and back.ids.tolist() == sorted(docs)


def test_a_delta_over_another_processs_main_file_leaves_that_pair_alone(tmp_path: Path
                                                                       ) -> None:
    """Two processes over one index directory: after one folds (a new main file), the other,
    still on the old main segment, does not write its whole main file back for a small
    change; the files on disk stay a consistent pair at the folder's revision."""
    rng = np.random.default_rng(5)
    docs = {i: random_doc(rng, TERMS) for i in range(1, 31)}
    path = tmp_path / "x.idx"
    LexicalIndex.build(sorted(docs.items()), revision=1).save(path)
    one, two = LexicalIndex.load(path), LexicalIndex.load(path)
    new = {40: random_doc(rng, TERMS)}
    docs.update(new)
    one = one.updated(new.items(), revision=2, fold=True)
    one.save(path)
    main = path.read_bytes()
    two = two.updated(new.items(), revision=2, fold=False)
    two.save(path)
    assert path.read_bytes() == main and not delta_path(path).exists()
    back = LexicalIndex.load(path)
    assert back.revision == 2
    assert_same_as_built(back, docs, rng)


@pytest.mark.parametrize("damage", ["truncate", "garbage", "tombstone", "count"])
def test_a_damaged_delta_is_left_out(tmp_path: Path, damage: str) -> None:
    rng = np.random.default_rng(4)
    docs = {i: random_doc(rng, TERMS) for i in range(1, 31)}
    path = tmp_path / "x.idx"
    base = LexicalIndex.build(sorted(docs.items()), revision=1)
    base.save(path)
    base.updated([(40, random_doc(rng, TERMS))], remove=[3, 4], revision=2,
                 fold=False).save(path)
    extra = delta_path(path)
    raw = extra.read_bytes()
    assert LexicalIndex.load(path).revision == 2
    if damage == "truncate":
        extra.write_bytes(raw[: len(raw) // 2])
    elif damage == "garbage":
        extra.write_bytes(b"garbage" * 40)
    elif damage == "tombstone":  # a tombstone no main row has (lengths all right)
        at = raw.index(np.array([3, 4], "<i8").tobytes())
        extra.write_bytes(raw[:at] + np.array([3, 999], "<i8").tobytes() + raw[at + 16:])
    else:
        extra.write_bytes(raw.replace(b'"count": 29', b'"count": 30'))
    back = LexicalIndex.load(path)
    assert back.alone and back.revision == 1 and back.ids.tolist() == base.ids.tolist()


# -- through the knowledge base ----------------------------------------------------------------


def _answers(kb: KnowledgeBase) -> list:
    out = []
    for query in ("slice the salmon", "weld the seam of the plates", "pour water"):
        out.append([(r.id, r.score) for r in kb.similar(query, k=8, method="lexical")])
    task = kb.store.task_ids()[3]
    out.append([(r.id, r.score) for r in kb.similar(task, k=8, method="hybrid")])
    return out


def test_a_catch_up_writes_the_delta_and_answers_as_a_rebuild(tmp_path: Path,
                                                             monkeypatch) -> None:
    import taskkb.lexical.index as lexical

    monkeypatch.setattr(lexical, "FOLD_FRACTION", 10.0)  # the test corpus is a large delta
    lib = tmp_path / "lib"
    shutil.copytree(TRAIN, lib / "train")
    index_dir = tmp_path / "index"
    db = tmp_path / "kb.sqlite"
    with KnowledgeBase(db, index_dir=index_dir) as kb:
        kb.ingest([str(lib)])
        kb.similar("stir the soup", k=1)  # builds both profiles
        paths = {p: Path(v["path"]) for p, v in kb.check_lexical()["profiles"].items()}
        mains = {p: path.read_bytes() for p, path in paths.items()}
        shutil.copytree(TEST, lib / "test")
        kb.ingest([str(lib)])  # new tasks: caught up by a delta
        path = lib / "train" / "cooking" / "c01_slice_salmon.xml"
        path.write_text(path.read_text().replace("SliceSalmon", "SliceZucchini"))
        kb.ingest([str(lib)])  # a replaced task: a tombstone and a new row
        assert kb.remove(kb.store.task_ids()[5])  # a removal: a tombstone
        kb.sync_lexical()
        for p, file in paths.items():
            assert file.read_bytes() == mains[p]  # the main files were not written again
            assert delta_path(file).exists()
            live = kb.sync_lexical(p)
            assert not live.alone and len(live.dead) >= 2
        assert kb.check_lexical()["status"] == "ok"
        caught_up = _answers(kb)
        found = kb.similar("zucchini", k=3, method="lexical")
        assert found and found[0].tree == "c01_slice_salmon"
    with KnowledgeBase(db, index_dir=index_dir) as kb:  # another process: loads the delta
        assert _answers(kb) == caught_up
        assert kb.check_lexical()["status"] == "ok"
        kb.rebuild_lexical()  # folds: no delta file left
        assert not any(delta_path(f).exists() for f in paths.values())
        assert kb.check_lexical()["status"] == "ok"
        assert _answers(kb) == caught_up


@pytest.mark.parametrize("vocab", [[], ["a"], ["ab", "élan", "über", "z"], ["x", "", "y"],
                                   ["a\nb", "c"], ["\n"]])
def test_vocabulary_bytes_are_the_terms_one_after_another(vocab: list[str]) -> None:
    from taskkb.lexical.files import _vocab_blob

    blob, offsets = _vocab_blob(vocab)
    terms = [t.encode("utf-8") for t in vocab]
    assert blob == b"".join(terms)
    assert offsets.tolist() == [0, *np.cumsum([len(t) for t in terms]).tolist()]


def test_a_process_behind_reads_the_files_another_one_caught_up(tmp_path: Path) -> None:
    """Two knowledge base objects over one store and index directory (two servers): after
    one writes and catches the files up, the other, behind, reads those files instead of
    analysing the new tasks again, and answers as a rebuild would."""
    lib = tmp_path / "lib"
    shutil.copytree(TRAIN / "cooking", lib / "cooking")
    db, index_dir = tmp_path / "kb.sqlite", tmp_path / "index"
    with KnowledgeBase(db, index_dir=index_dir) as writer, \
            KnowledgeBase(db, index_dir=index_dir) as reader:
        writer.ingest([str(lib)])
        writer.similar("stir the soup", k=1)  # builds both profiles, saved
        before = reader.sync_lexical()
        shutil.copytree(TRAIN / "welding", lib / "welding")
        writer.ingest([str(lib)])  # caught up and saved by the writer
        analysed = []
        plain = reader._lexical_counts

        def counted(*args, **kwargs):  # type: ignore[no-untyped-def]
            analysed.append(args[1:])
            return plain(*args, **kwargs)

        reader._lexical_counts = counted  # type: ignore[method-assign]
        after = reader.sync_lexical()
        assert analysed == [] and after is not before
        assert after.revision == reader.store.revision() and len(after) == reader.count()
        got = [(r.id, r.score) for r in reader.similar("weld the seam", k=8,
                                                       method="lexical")]
        reader.rebuild_lexical()
        assert got == [(r.id, r.score) for r in reader.similar("weld the seam", k=8,
                                                               method="lexical")]
