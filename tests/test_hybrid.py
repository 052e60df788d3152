"""Hybrid and lexical retrieval through the KnowledgeBase, against brute-force computations
written independently here (scikit-learn TF-IDF over each stored task's terms, cosines of
the stored word vectors). Runs on a SQLite file and on PostgreSQL (see conftest.db_url)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from sklearn.feature_extraction import DictVectorizer
from sklearn.feature_extraction.text import TfidfTransformer

from taskkb.errors import TaskKBError
from taskkb.fields import stored_terms, text_terms
from taskkb.formats import read_file
from taskkb.hybrid import ALPHA_TEXT, ALPHA_TREE
from taskkb.index import FlatVectors
from taskkb.kb import KnowledgeBase
from taskkb.lexical import LexicalIndex
from taskkb.tree import Kind, Tree

ROOT = Path(__file__).resolve().parents[1]
TRAIN = ROOT / "corpus" / "train"
TEST = ROOT / "corpus" / "test"
DEV = ROOT.parent / "shared" / "corpora" / "btgenbot-dev"

TEXTS = ["weld the seam of the steel plates", "pour water into the cup and stir",
         "seal the box and put a label on the package", "slice the salmon"]


@pytest.fixture
def kb(db_url: str, tmp_path: Path):
    with KnowledgeBase(db_url, index_dir=tmp_path / "index") as base:
        base.ingest([str(TRAIN)])
        yield base


# -- the brute force -------------------------------------------------------------------------


class Brute:
    """Every stored task's TF-IDF row (scikit-learn) and unit word vector."""

    def __init__(self, kb: KnowledgeBase) -> None:
        docs: dict[str, dict[int, object]] = {"tree": {}, "text": {}}
        with kb.store.snapshot() as r:
            for page in r.text_rows():
                for task_id, tree_id, canonical, xml, is_main in page:
                    for profile, found in docs.items():
                        found[task_id] = stored_terms(tree_id, canonical, xml, is_main,
                                                      profile)
        self.ids = np.array(sorted(docs["tree"]), dtype=np.int64)
        self.vectorizer = DictVectorizer()
        counts = self.vectorizer.fit_transform([docs["tree"][int(i)] for i in self.ids])
        self.tfidf = TfidfTransformer(sublinear_tf=True, smooth_idf=True, norm="l2")
        self.rows = self.tfidf.fit_transform(counts).toarray()
        # Text queries are answered by the text profile's rows (its own vocabulary and idf).
        self.text_vectorizer = DictVectorizer()
        text_counts = self.text_vectorizer.fit_transform([docs["text"][int(i)]
                                                          for i in self.ids])
        self.text_tfidf = TfidfTransformer(sublinear_tf=True, smooth_idf=True, norm="l2")
        self.text_rows = self.text_tfidf.fit_transform(text_counts).toarray()
        dense_ids, vectors = kb.vectors("word")
        order = np.argsort(dense_ids)
        assert dense_ids[order].tolist() == self.ids.tolist()
        v = vectors[order].astype(np.float64)
        self.units = v / np.linalg.norm(v, axis=1, keepdims=True)
        self.kb = kb

    def lexical_text(self, text: str) -> np.ndarray:
        q = self.text_tfidf.transform(
            self.text_vectorizer.transform([text_terms(text)])).toarray()[0]
        return self.text_rows @ q

    def lexical_id(self, task_id: int) -> np.ndarray:
        return self.rows @ self.rows[self.row(task_id)]

    def dense(self, vector: np.ndarray) -> np.ndarray:
        v = np.asarray(vector, dtype=np.float64)
        n = np.linalg.norm(v)
        return self.units @ (v / n) if n > 0 else np.zeros(len(self.ids))

    def row(self, task_id: int) -> int:
        return int(np.flatnonzero(self.ids == task_id)[0])

    def hybrid(self, query: str | int) -> np.ndarray:
        if isinstance(query, str):
            vector, _ = self.kb.query_vector(query, "word")
            return (1 - ALPHA_TEXT) * self.lexical_text(query) + ALPHA_TEXT * self.dense(vector)
        return ((1 - ALPHA_TREE) * self.lexical_id(query)
                + ALPHA_TREE * self.units @ self.units[self.row(query)])

    def ranking(self, scores: np.ndarray, exclude: int | None = None,
                allow: set[int] | None = None, positive: bool = False) -> list[tuple[int, float]]:
        pairs = [(int(i), float(s)) for i, s in zip(self.ids, scores, strict=True)
                 if int(i) != exclude and (allow is None or int(i) in allow)
                 and (not positive or s > 1e-12)]
        return sorted(pairs, key=lambda p: (-p[1], p[0]))


def assert_same_ranking(results, expected: list[tuple[int, float]], k: int) -> None:
    """Scores equal to the brute force's; ids equal wherever the scores are not near-ties."""
    top = expected[:k]
    assert len(results) == len(top)
    assert [r.score for r in results] == pytest.approx([s for _, s in top], abs=1e-5)
    assert [r.rank for r in results] == list(range(1, len(results) + 1))
    everyone = dict(expected)
    for r, (tid, score) in zip(results, top, strict=True):
        if r.id != tid:  # only a tie may swap two answers
            assert everyone[r.id] == pytest.approx(score, abs=1e-5), (r.id, tid)


def leaf_actions(tree: Tree) -> set[str]:
    return {n.id for _, n in tree.walk() if n.kind in (Kind.ACTION, Kind.CONDITION)}


# -- rankings --------------------------------------------------------------------------------


def test_hybrid_text_query_equals_brute_force(kb: KnowledgeBase) -> None:
    brute = Brute(kb)
    for text in TEXTS:
        results = kb.similar(text, k=8, method="hybrid")
        assert_same_ranking(results, brute.ranking(brute.hybrid(text)), 8)
        assert all(r.magnitude is not None for r in results)


def test_hybrid_id_query_equals_brute_force(kb: KnowledgeBase) -> None:
    brute = Brute(kb)
    for task_id in brute.ids[[0, 7, 15, 29]].tolist():
        results = kb.similar(task_id, k=10, method="hybrid")
        assert task_id not in [r.id for r in results]
        assert_same_ranking(results, brute.ranking(brute.hybrid(task_id), exclude=task_id), 10)


def test_hybrid_tree_file_query_uses_the_tree_alpha(kb: KnowledgeBase) -> None:
    brute = Brute(kb)
    path = TEST / "cooking" / "c11_cut_apple.xml"
    tree = read_file(path).trees[0]
    vector, own = kb.query_vector(tree, "word")
    assert own is None
    from taskkb.fields import tree_terms

    q = brute.tfidf.transform(brute.vectorizer.transform([tree_terms(tree)])).toarray()[0]
    scores = (1 - ALPHA_TREE) * (brute.rows @ q) + ALPHA_TREE * brute.dense(vector)
    assert_same_ranking(kb.similar(tree, k=6, method="hybrid"), brute.ranking(scores), 6)


def test_lexical_method_follows_the_index_scores(kb: KnowledgeBase) -> None:
    index = kb.sync_lexical("text")  # text queries: the text profile
    brute = Brute(kb)
    for text in TEXTS:
        results = kb.similar(text, k=30, method="lexical")
        s = index.scores(index.query(text_terms(text)))
        expected = sorted(((int(i), float(v)) for i, v in zip(index.ids, s, strict=True)
                           if v > 0), key=lambda p: (-p[1], p[0]))
        assert [(r.id, r.score) for r in results] == [
            (i, pytest.approx(v, abs=1e-6)) for i, v in expected]
        # and the index agrees with scikit-learn's TF-IDF
        assert [r.score for r in results] == pytest.approx(
            [s for _, s in brute.ranking(brute.lexical_text(text), positive=True)], abs=1e-5)
        assert all(r.magnitude is None for r in results)
    task_id = int(kb.sync_lexical("tree").ids[3])
    results = kb.similar(task_id, k=5, method="lexical")
    assert_same_ranking(results, brute.ranking(brute.lexical_id(task_id), exclude=task_id,
                                               positive=True), 5)


def test_category_k_and_magnitude_with_hybrid(kb: KnowledgeBase) -> None:
    brute = Brute(kb)
    welding = {t.id for t in kb.store.find_tasks(category="welding")}
    assert 0 < len(welding) < kb.count()
    text = "pour water into the cup and stir"
    results = kb.similar(text, k=4, method="hybrid", category="welding")
    assert len(results) == 4 and {r.id for r in results} <= welding
    assert {r.category for r in results} == {"welding"}
    assert_same_ranking(results, brute.ranking(brute.hybrid(text), allow=welding), 4)
    for k in (1, 3, 12):
        assert len(kb.similar(text, k=k, method="hybrid")) == k
    # magnitude: Eq. (5) of the word vectors, recomputed here, on the fused neighbourhood
    dense_ids, vectors = kb.vectors("word")
    norms = dict(zip(dense_ids.tolist(), np.linalg.norm(vectors, axis=1).tolist(),
                     strict=True))
    qnorm = float(np.linalg.norm(kb.query_vector(text, "word")[0]))
    mag = kb.similar(text, k=3, method="hybrid", measure="magnitude", category="cooking")
    cooking = {t.id for t in kb.store.find_tasks(category="cooking")}
    assert len(mag) == 3 and {r.id for r in mag} <= cooking
    scores = [r.score for r in mag]
    assert scores == sorted(scores, reverse=True)
    for r in mag:
        expected = 1 - abs(norms[r.id] - qnorm) / max(norms[r.id], qnorm)
        assert r.score == pytest.approx(expected, abs=1e-5) == r.magnitude
    neighbourhood = [r.id for r in kb.similar(text, k=15, method="hybrid", category="cooking")]
    assert {r.id for r in mag} <= set(neighbourhood)
    with pytest.raises(TaskKBError):
        kb.similar(text, k=3, method="lexical", measure="magnitude")


def test_no_lexical_match_still_gets_dense_answers(kb: KnowledgeBase) -> None:
    text = "automobile"  # a GloVe word that no tree of the corpus has
    q = kb.sync_lexical("text").query(text_terms(text))
    assert q.empty and q.unknown >= 1
    assert kb.query_vector(text, "word")[0].any()
    hybrid = kb.similar(text, k=5, method="hybrid")
    word = kb.similar(text, k=5, method="word")
    assert len(hybrid) == 5
    assert [r.id for r in hybrid] == [r.id for r in word]
    with pytest.raises(TaskKBError, match="no term"):
        kb.similar(text, k=5, method="lexical")


# -- explanations ----------------------------------------------------------------------------


MIXED = """<root BTCPP_format="4" main_tree_to_execute="Mixed"><BehaviorTree ID="Mixed">
  <Sequence><ScanJoint/><SeamWeld/><InspectBead/><PourWater/><CutApple/></Sequence>
</BehaviorTree></root>"""


def test_explain_shared_actions_and_signal_ranks_of_a_tree_query(kb: KnowledgeBase) -> None:
    from taskkb.formats import read_text

    tree = read_text(MIXED, fmt="xml").trees[0]  # stored actions, but no stored task
    results = kb.similar(tree, k=6, method="hybrid", explain=True)
    q_actions = leaf_actions(tree)
    brute = Brute(kb)
    from taskkb.fields import tree_terms

    lex = brute.rows @ brute.tfidf.transform(
        brute.vectorizer.transform([tree_terms(tree)])).toarray()[0]
    dense = brute.dense(kb.query_vector(tree, "word")[0])
    assert kb.query_vector(tree, "word")[1] is None
    assert sum(bool(r.explain["shared_actions"]) for r in results) >= 2
    for r in results:
        info = r.explain
        assert set(info["shared_actions"]) == q_actions & leaf_actions(kb.get(r.id).tree())
        signals = info["signals"]
        assert set(signals) == {"lexical", "word", "hybrid"}
        assert signals["hybrid"]["rank"] == r.rank
        row = brute.row(r.id)
        assert signals["lexical"]["score"] == pytest.approx(lex[row], abs=1e-5)
        assert signals["lexical"]["rank"] == 1 + int(np.sum(lex > lex[row] + 1e-9))
        assert signals["word"]["rank"] == 1 + int(np.sum(dense > dense[row] + 1e-6))
        terms = {t["term"] for t in info["shared_terms"]}
        assert all(t["weight"] > 0 for t in info["shared_terms"])
        assert bool(terms) == (lex[row] > 0)


def test_explain_ranks_of_a_text_query(kb: KnowledgeBase) -> None:
    text = "weld the seam of the steel plates"
    lexical = kb.similar(text, k=5, method="lexical", explain=True)
    assert lexical[0].explain["signals"]["lexical"]["rank"] == 1
    assert [r.explain["signals"]["lexical"]["rank"] for r in lexical] == \
        sorted(r.explain["signals"]["lexical"]["rank"] for r in lexical)
    word = kb.similar(text, k=5, method="word", explain=True)
    assert word[0].explain["signals"]["word"]["rank"] == 1
    hybrid = kb.similar(text, k=30, method="hybrid", explain=True)
    by_lex = min(hybrid, key=lambda r: r.explain["signals"]["lexical"]["rank"])
    assert by_lex.id == lexical[0].id and by_lex.explain["signals"]["lexical"]["rank"] == 1
    by_word = min(hybrid, key=lambda r: r.explain["signals"]["word"]["rank"])
    assert by_word.id == word[0].id and by_word.explain["signals"]["word"]["rank"] == 1
    for r in hybrid[:5]:
        for a in r.explain["shared_actions"]:  # an action of the answer, with a query word
            assert a in leaf_actions(kb.get(r.id).tree())
            assert set(text_terms(a)) & set(text_terms(text))


def test_explain_ranks_of_an_id_query_leave_the_query_out(kb: KnowledgeBase) -> None:
    task_id = int(kb.sync_lexical().ids[0])
    lexical = kb.similar(task_id, k=3, method="lexical", explain=True)
    assert lexical[0].explain["signals"]["lexical"]["rank"] == 1
    word = kb.similar(task_id, k=3, method="word", explain=True)
    assert word[0].explain["signals"]["word"]["rank"] == 1


# -- the index follows the store -------------------------------------------------------------


def test_lexical_index_catches_up_across_two_knowledge_bases(db_url: str, tmp_path: Path
                                                              ) -> None:
    lib = tmp_path / "lib"
    shutil.copytree(TRAIN / "cooking", lib / "cooking")
    with KnowledgeBase(db_url, index_dir=tmp_path / "index") as writer, \
            KnowledgeBase(db_url, index_dir=tmp_path / "index") as reader:
        writer.ingest([str(lib)])
        with pytest.raises(TaskKBError):
            reader.similar("weld the seam", k=3, method="lexical")
        assert reader.check_lexical()["status"] == "ok"
        # more files, written by the other object
        shutil.copytree(TRAIN / "welding", lib / "welding")
        writer.ingest([str(lib)])
        answers = reader.similar("weld the seam", k=3, method="lexical")
        assert answers and all("/welding/" in r.source for r in answers)
        assert_same_ranking(answers, Brute(reader).ranking(
            Brute(reader).lexical_text("weld the seam"), positive=True), 3)
        assert reader.check_lexical()["status"] == "ok"
        # a removal
        gone = answers[0].id
        assert writer.remove(gone)
        after = reader.similar("weld the seam", k=30, method="lexical")
        assert gone not in [r.id for r in after]
        assert gone not in reader.sync_lexical()
        brute = Brute(reader)
        assert_same_ranking(after, brute.ranking(brute.lexical_text("weld the seam"),
                                                 positive=True), 30)
        hybrid = reader.similar("weld the seam", k=reader.count(), method="hybrid")
        assert gone not in [r.id for r in hybrid] and len(hybrid) == reader.count()
        # a file changed in place: its new words are found, its old ones are not
        path = lib / "cooking" / "c01_slice_salmon.xml"
        path.write_text(path.read_text().replace("SliceSalmon", "SliceZucchini"))
        writer.ingest([str(lib)])
        found = reader.similar("zucchini", k=3, method="lexical")
        assert found and found[0].tree == "c01_slice_salmon"
        index = reader.sync_lexical()
        terms = {index.vocab[c] for c in index.row_terms(found[0].id)}
        assert {"zucchini", "slicezucchini"} <= terms and "slicesalmon" not in terms
        others = [t.id for t in reader.store.find_tasks() if "SliceSalmon" in t.canonical_json]
        assert "slicesalmon" in index.columns and others
        assert {int(index.ids[r]) for r in index.rows[
            index.indptr[index.columns["slicesalmon"]]:
            index.indptr[index.columns["slicesalmon"] + 1]]} == set(others)
        assert reader.check_lexical()["status"] == "ok"
        assert len(reader.sync_lexical()) == reader.count() == writer.count()


def test_check_lexical_and_a_lost_or_corrupt_file(db_url: str, tmp_path: Path) -> None:
    with KnowledgeBase(db_url, index_dir=tmp_path / "index") as kb:
        kb.ingest([str(TRAIN)])
        expected = [(r.id, r.score) for r in kb.similar("seal the box", k=5, method="hybrid")]
        report = kb.check_lexical()
        assert report["status"] == "ok" and report["tasks_in_index"] == kb.count()
        path = Path(report["path"])
        assert path.is_file()
    for damage in ("delete", "garbage", "truncate"):
        if damage == "delete":
            path.unlink()
        elif damage == "garbage":
            path.write_bytes(b"not an index at all" * 10)
        else:
            path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
        with KnowledgeBase(db_url, index_dir=tmp_path / "index") as kb:
            status = kb.check_lexical()["status"]
            assert status != "ok"
            assert ("missing" if damage == "delete" else "unreadable") in status
            got = [(r.id, r.score) for r in kb.similar("seal the box", k=5, method="hybrid")]
            assert [i for i, _ in got] == [i for i, _ in expected]
            assert [s for _, s in got] == pytest.approx([s for _, s in expected], abs=1e-6)
            assert kb.check_lexical()["status"] == "ok"
            assert len(LexicalIndex.load(path)) == kb.count()


def test_rebuild_lexical(kb: KnowledgeBase) -> None:
    before = kb.sync_lexical()
    path = Path(kb.check_lexical()["path"])
    path.write_bytes(b"junk")
    rebuilt = kb.rebuild_lexical()
    assert rebuilt.ids.tolist() == before.ids.tolist() and set(rebuilt.vocab) == set(before.vocab)
    assert kb.check_lexical()["status"] == "ok"


# -- btgenbot-dev: the fusion helps ----------------------------------------------------------


def _reciprocal_rank(results, file: str) -> float:
    for r in results:
        if Path(r.source).name == Path(file).name:
            return 1.0 / r.rank
    return 0.0


@pytest.mark.shared
def test_hybrid_against_each_signal_on_btgenbot_dev(tmp_path: Path) -> None:
    """Through the knowledge base: hybrid beats the dense signal, and is not worse than the
    lexical one beyond the noise of the paired difference (on descriptions the two differ
    only where lexical scores tie or nearly tie, which the knowledge base breaks by id)."""
    if not DEV.is_dir():
        pytest.skip(f"{DEV} is absent")
    with KnowledgeBase(tmp_path / "dev.sqlite") as kb:
        kb.ingest([str(DEV / "trees")])
        n = kb.count()
        assert n > 0
        stored = {Path(t.source).name for t in kb.store.find_tasks()}
        queries = []
        for line in (DEV / "queries.jsonl").read_text(encoding="utf-8").splitlines():
            if line.strip():
                q = json.loads(line)
                if Path(q["file"]).name in stored:
                    queries.append((q["query"], q["file"]))
        assert len(queries) > 50
        rr: dict[str, np.ndarray] = {}
        for method in ("hybrid", "lexical", "word"):
            got = []
            for text, file in queries:
                try:
                    results = kb.similar(text, k=n, method=method)
                except TaskKBError:  # lexical: no term of the query in any task
                    results = []
                got.append(_reciprocal_rank(results, file))
            rr[method] = np.array(got)
    mrr = {m: float(v.mean()) for m, v in rr.items()}
    assert mrr["hybrid"] > mrr["word"], mrr
    diff = rr["hybrid"] - rr["lexical"]
    noise = float(diff.std(ddof=1) / np.sqrt(len(diff)))
    assert mrr["hybrid"] >= mrr["lexical"] - 2 * noise, (mrr, noise)


@pytest.mark.shared
@pytest.mark.slow
def test_hybrid_is_as_good_as_each_part_on_every_benchmark() -> None:
    """The reproduction's table (taskkb.experiments.retrieval, ties broken by a seeded
    random order): hybrid at least as good as lexical and as word on every benchmark."""
    from taskkb.experiments import retrieval

    corpora = DEV.parent
    if not (corpora / "ghzouli-btcpp").is_dir() or not DEV.is_dir():
        pytest.skip(f"{corpora} is incomplete")
    r = retrieval.evaluate(corpora, ("word", "lexical", "hybrid"))
    for part in ("word", "lexical"):
        for key in ("p_at_k", "map"):
            assert r["ghzouli"]["hybrid"][key] >= r["ghzouli"][part][key], (part, key)
        for key in ("r_at_1", "r_at_10", "mrr"):
            assert r["btgenbot"]["hybrid"][key] >= r["btgenbot"][part][key], (part, key)
        assert (r["separation"]["hybrid"]["nc_accuracy"]
                >= r["separation"][part]["nc_accuracy"]), part


def test_explain_ranks_within_the_category_and_the_fused_score(kb: KnowledgeBase) -> None:
    """With a category each signal's rank is among that category's tasks; under the
    magnitude measure the hybrid signal still reports the fused score and rank."""
    text = "pour water into the cup and stir"
    plain = kb.similar(text, k=4, method="hybrid", category="cooking", explain=True)
    assert [r.explain["signals"]["hybrid"]["rank"] for r in plain] == [1, 2, 3, 4]
    lexical_only = kb.similar(text, k=40, method="lexical", category="cooking")
    ranks = {r.id: r.explain["signals"]["lexical"]["rank"] for r in plain}
    checked = 0
    for r in lexical_only:  # the lexical ranks are those of a lexical search in the category
        if r.id in ranks:
            assert ranks[r.id] == r.rank, (r.id, ranks[r.id], r.rank)
            checked += 1
    assert checked == len(plain)
    mag = kb.similar(text, k=4, method="hybrid", measure="magnitude", explain=True)
    fused = {r.id: r.score for r in kb.similar(text, k=40, method="hybrid")}
    for r in mag:
        assert r.explain["signals"]["hybrid"]["score"] == pytest.approx(fused[r.id], abs=1e-6)
        assert r.score == pytest.approx(r.magnitude)


def test_a_build_in_chunks_is_the_build_in_one(kb: KnowledgeBase, monkeypatch) -> None:
    """The lexical indexes are built a chunk of tasks at a time (bounded memory): with
    chunks of 4 tasks they are exactly what one chunk gives."""
    import taskkb.kb.indexes as indexes

    whole = {p: kb.rebuild_lexical() if p == "tree" else kb.sync_lexical(p)
             for p in ("tree", "text")}
    monkeypatch.setattr(indexes, "LEXICAL_CHUNK", 4)
    kb.rebuild_lexical()
    for profile, one in whole.items():
        chunked = kb.sync_lexical(profile)
        assert chunked.ids.tolist() == one.ids.tolist()
        assert list(chunked.vocab) == list(one.vocab)
        assert chunked.indptr.tolist() == one.indptr.tolist()
        assert chunked.rows.tolist() == one.rows.tolist()
        assert np.allclose(chunked.weights, one.weights, atol=1e-7)
        assert np.array_equal(chunked.counts, one.counts)


def test_an_ingest_catches_up_lexical_indexes_that_exist(tmp_path: Path) -> None:
    """An ingest merges its tasks into lexical indexes already built (so the next query
    does not), and builds none that were never built (an ingest should not cost a pass
    over every task)."""
    index_dir = tmp_path / "index"
    with KnowledgeBase(tmp_path / "kb.sqlite", index_dir=index_dir) as kb:
        kb.ingest([str(TRAIN / "cooking")])
        assert kb.check_lexical()["status"] == "missing"  # never built: left alone
        kb.similar("stir the soup", k=1)  # builds both profiles
        kb.ingest([str(TRAIN / "welding")])
    with KnowledgeBase(tmp_path / "kb.sqlite", index_dir=index_dir) as kb:
        report = kb.check_lexical()
        assert report["status"] == "ok", report  # caught up by the ingest, on disk
        assert report["tasks_in_index"] == kb.count()


def _fuse_by_union(lexical, q, index, vector, k, alpha, exclude, pool):
    """The fusion as it was first written (the oracle): the union of both signals' ``pool``
    best, every candidate scored exactly, the ``k`` best."""
    from taskkb.hybrid import dense_cosines

    want = max(pool, k)
    all_lex = lexical.scores(q)
    lex_ids, _ = lexical.top(all_lex, want, exclude=exclude)
    candidates = set(lex_ids.tolist())
    if float(np.linalg.norm(vector)) > 0 and len(index):
        candidates.update(index.search(np.asarray(vector)[None, :], want,
                                       exclude=exclude)[0].ids.tolist())
    ids = np.array(sorted(candidates), dtype=np.int64)
    rows = np.searchsorted(lexical.ids, ids)
    lex = np.where(lexical.ids[np.minimum(rows, len(lexical.ids) - 1)] == ids,
                   all_lex[np.minimum(rows, len(lexical.ids) - 1)], 0.0)
    dense = dense_cosines(index, vector, ids)
    score = (1 - alpha) * lex + alpha * dense
    order = np.lexsort((ids, -score))[:k]
    return [(int(ids[i]), float(score[i]), float(lex[i]), float(dense[i])) for i in order]


def test_fusion_skips_the_dense_search_only_when_it_cannot_change_the_answer(
        kb: KnowledgeBase, monkeypatch) -> None:
    """Without the dense search when the lexical candidates settle the answer (see
    ``hybrid._settled``), the same answers as the union of both signals' candidates, bit for
    bit, over weights from lexical-only to dense-only and pools from tiny to all; both
    branches are taken."""
    from taskkb import hybrid

    taken = {True: 0, False: 0}
    settled = hybrid._settled

    def counting(*args):
        out = settled(*args)
        taken[out] += 1
        return out

    monkeypatch.setattr(hybrid, "_settled", counting)
    lexical, index = kb.sync_lexical("tree"), kb.sync_index("word", save=True)
    # The one-shot path's index: the saved file, mapped (unpopulated), scanned with numpy.
    identity = kb.method("word").identity
    mapped, _ = FlatVectors.open(kb._index_path("word", identity.name, identity.checksum),
                                 populate=False)
    for task in kb.store.task_ids()[::3]:
        q = lexical.task_query(task)
        vector, _ = kb.query_vector(task, "word")
        for alpha in (0.0, 0.001, ALPHA_TREE, 0.3, 0.9, 1.0):
            for k, pool in ((1, 1), (3, 4), (5, 10), (10, 100)):
                want = _fuse_by_union(lexical, q, index, vector, k, alpha, (task,), pool)
                for vectors in (index, mapped):
                    got = hybrid.fuse(lexical, q, vectors, vector, k, alpha,
                                      exclude=(task,), pool=pool)
                    assert [(f.task_id, f.score, f.lexical, f.dense) for f in got] == want
    assert taken[True] > 0 and taken[False] > 0
