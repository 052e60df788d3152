"""The lexical index (taskkb.lexical) against independent TF-IDF computations, and the text
fields it is built from (taskkb.fields)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import sparse
from sklearn.feature_extraction.text import TfidfTransformer

from taskkb.fields import (
    comments_by_tree,
    stored_terms,
    task_comments,
    text_terms,
    tree_fields,
    tree_terms,
)
from taskkb.formats import read_text
from taskkb.lexical import LexicalIndex

TERMS = [f"term{i:02d}" for i in range(40)]


def random_docs(seed: int, n: int, ids: list[int] | None = None,
                terms: list[str] = TERMS) -> list[tuple[int, dict[str, float]]]:
    """``n`` documents of random integer counts (2 to 8 distinct terms each)."""
    rng = np.random.default_rng(seed)
    ids = ids if ids is not None else [int(i) for i in rng.choice(10_000, n, replace=False)]
    docs = []
    for i in ids:
        chosen = rng.choice(len(terms), int(rng.integers(2, 9)), replace=False)
        docs.append((int(i), {terms[c]: float(rng.integers(1, 6)) for c in chosen}))
    return docs


def matrix(docs: list[tuple[int, dict[str, float]]], terms: list[str]) -> np.ndarray:
    col = {t: j for j, t in enumerate(terms)}
    out = np.zeros((len(docs), len(terms)))
    for row, (_, counts) in enumerate(docs):
        for t, c in counts.items():
            out[row, col[t]] = c
    return out


def brute_tfidf(counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sublinear tf, smooth idf, l2 rows, written out by hand."""
    n = counts.shape[0]
    df = (counts > 0).sum(axis=0)
    idf = np.log((1 + n) / (1 + df)) + 1
    tf = np.zeros_like(counts)
    tf[counts > 0] = 1 + np.log(counts[counts > 0])
    w = tf * idf
    norms = np.linalg.norm(w, axis=1, keepdims=True)
    return np.divide(w, norms, out=np.zeros_like(w), where=norms > 0), idf


def weight_table(index: LexicalIndex, which: str = "weights") -> dict[tuple[int, str], float]:
    """(task id, term) -> stored weight (or count) of an index."""
    values = getattr(index, which)
    out = {}
    for col, term in enumerate(index.vocab):
        for p in range(int(index.indptr[col]), int(index.indptr[col + 1])):
            out[(int(index.ids[index.rows[p]]), term)] = float(values[p])
    return out


# -- the query transform and the scores ------------------------------------------------------


def test_query_transform_equals_scikit_learn() -> None:
    docs = random_docs(1, 25)
    index = LexicalIndex.build(docs)
    used = sorted({t for _, c in docs for t in c})
    counts = sparse.csr_matrix(matrix(docs, used))
    rng = np.random.default_rng(2)
    fitted = TfidfTransformer(sublinear_tf=True).fit(counts)
    for _ in range(20):
        chosen = rng.choice(len(used), int(rng.integers(1, 7)), replace=False)
        query = {used[c]: float(rng.integers(1, 9)) for c in chosen}
        expected = fitted.transform(sparse.csr_matrix(matrix([(0, query)], used))).toarray()[0]
        q = index.query({**query, "neverseen": 3.0})
        assert q.unknown == 1
        got = np.zeros(len(used))
        for col, w in zip(q.columns.tolist(), q.weights.tolist(), strict=True):
            got[used.index(index.vocab[col])] = w
        np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-9)  # counts are float32
        assert list(q.columns) == sorted(q.columns)
    np.testing.assert_allclose([index.idf[index.columns[t]] for t in used], fitted.idf_,
                               rtol=1e-6)


def test_query_of_only_unknown_terms_is_empty() -> None:
    index = LexicalIndex.build(random_docs(3, 5))
    q = index.query({"nothing": 1.0, "nowhere": 2.0})
    assert q.empty and q.unknown == 2
    assert not index.scores(q).any()
    ids, scores = index.search(q, 5)
    assert len(ids) == 0 and len(scores) == 0


def test_scores_equal_brute_force_cosine() -> None:
    docs = random_docs(4, 30)
    index = LexicalIndex.build(docs)
    rows, _ = brute_tfidf(matrix(docs, TERMS))
    order = np.argsort([i for i, _ in docs])
    assert index.ids.tolist() == sorted(i for i, _ in docs)
    rng = np.random.default_rng(5)
    for _ in range(10):
        chosen = rng.choice(len(TERMS), 4, replace=False)
        query = {TERMS[c]: float(rng.integers(1, 4)) for c in chosen}
        qrow = matrix([(0, query)], TERMS)[0]
        # the query weighed with the documents' idf, by hand
        n = len(docs)
        df = (matrix(docs, TERMS) > 0).sum(axis=0)
        idf = np.log((1 + n) / (1 + df)) + 1
        qw = np.where(qrow > 0, 1 + np.log(np.where(qrow > 0, qrow, 1)), 0) * idf * (df > 0)
        qw = qw / np.linalg.norm(qw) if qw.any() else qw
        expected = rows[order] @ qw
        np.testing.assert_allclose(index.scores(index.query(query)), expected, atol=1e-6)


def test_a_stored_row_is_its_own_best_match() -> None:
    docs = random_docs(6, 20)
    index = LexicalIndex.build(docs)
    for task_id, _ in docs[:5]:
        q = index.row_vector(task_id)
        assert np.linalg.norm(q.weights) == pytest.approx(1.0, abs=1e-5)
        s = index.scores(q)
        assert s[int(np.searchsorted(index.ids, task_id))] == pytest.approx(s.max())
        assert s.max() == pytest.approx(1.0, abs=1e-5)


# -- updated() is build() of the final set ---------------------------------------------------


def test_updated_equals_build_of_the_final_docs() -> None:
    first = random_docs(7, 20, ids=list(range(1, 21)))
    extra_terms = [*TERMS, "fresh1", "fresh2", "fresh3"]
    added = random_docs(8, 6, ids=[30, 31, 5, 32, 9, 33], terms=extra_terms)  # 5, 9 replaced
    removed = [2, 3, 17, 5]  # 5 both removed and re-added: the new one counts
    index = LexicalIndex.build(first, revision=1)
    new = index.updated(added, remove=removed, revision=2)
    final = {i: c for i, c in first if i not in removed}
    final.update(dict(added))
    built = LexicalIndex.build(sorted(final.items()), revision=2)
    assert new.ids.tolist() == built.ids.tolist() == sorted(final)
    assert set(new.vocab) == set(built.vocab) == {t for c in final.values() for t in c}
    assert new.revision == 2 and index.revision == 1
    expected, got = weight_table(built), weight_table(new)
    assert got.keys() == expected.keys()
    for key, w in expected.items():
        assert got[key] == pytest.approx(w, abs=1e-6), key
    assert weight_table(new, "counts") == weight_table(built, "counts")
    for term in built.vocab:
        assert new.idf[new.columns[term]] == pytest.approx(built.idf[built.columns[term]])
    # the old index is unchanged
    assert index.ids.tolist() == list(range(1, 21))


def test_terms_no_task_has_any_more_leave_the_vocabulary() -> None:
    index = LexicalIndex.build([(1, {"alpha": 1.0, "beta": 2.0}), (2, {"beta": 1.0})])
    new = index.updated([], remove=[1])
    assert new.vocab == ["beta"] and new.ids.tolist() == [2]
    assert new.query({"alpha": 1.0}).empty


def test_updated_to_nothing_and_back() -> None:
    docs = random_docs(9, 4)
    index = LexicalIndex.build(docs)
    empty = index.updated([], remove=[i for i, _ in docs])
    assert len(empty) == 0 and empty.vocab == []
    again = empty.updated(docs)
    assert weight_table(again) == pytest.approx(weight_table(index))


# -- files -----------------------------------------------------------------------------------


def test_save_load_round_trip(tmp_path: Path) -> None:
    docs = random_docs(10, 15, terms=[*TERMS, "élan", "über"])
    index = LexicalIndex.build(docs, revision=42)
    path = tmp_path / "sub" / "lexical.idx"
    index.save(path)
    back = LexicalIndex.load(path)
    assert back.revision == 42 and back.vocab == index.vocab
    for name in ("ids", "indptr", "rows", "counts", "weights", "idf"):
        np.testing.assert_array_equal(getattr(back, name), getattr(index, name))
    q = {"term01": 2.0, "élan": 1.0}
    np.testing.assert_array_equal(back.scores(back.query(q)), index.scores(index.query(q)))
    assert back.manifest() == index.manifest()
    assert [p.name for p in path.parent.iterdir()] == ["lexical.idx"]  # no temp file left


def test_empty_index_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "empty.idx"
    LexicalIndex.empty(revision=3).save(path)
    back = LexicalIndex.load(path)
    assert len(back) == 0 and back.vocab == [] and back.revision == 3


def test_truncated_or_garbage_files_raise_value_error(tmp_path: Path) -> None:
    path = tmp_path / "lexical.idx"
    LexicalIndex.build(random_docs(11, 8), revision=1).save(path)
    raw = path.read_bytes()
    bad = tmp_path / "bad.idx"
    cuts = sorted({*range(0, 80), *range(80, len(raw), max(1, len(raw) // 300)), len(raw) - 1})
    for cut in cuts:
        bad.write_bytes(raw[:cut])
        with pytest.raises(ValueError):
            LexicalIndex.load(bad)
    rng = np.random.default_rng(12)
    for blob in (b"", b"garbage" * 50, rng.bytes(4096), raw[:17] + rng.bytes(4096),
                 raw[:17] + b"\xff" * 8 + raw[25:], raw.replace(b'"count": ', b'"count": 1')):
        bad.write_bytes(blob)
        with pytest.raises(ValueError):
            LexicalIndex.load(bad)
    with pytest.raises(ValueError):
        LexicalIndex.load(tmp_path / "missing.idx")


# -- search ----------------------------------------------------------------------------------


def test_search_respects_k_exclude_allow_and_orders_by_score() -> None:
    docs = random_docs(13, 40, terms=TERMS[:8])  # few terms: many matches and ties
    index = LexicalIndex.build(docs)
    query = index.query({"term00": 1.0, "term03": 2.0})
    s = dict(zip(index.ids.tolist(), index.scores(query).tolist(), strict=True))
    ids_all = sorted(s)
    rng = np.random.default_rng(14)
    exclude = [int(i) for i in rng.choice(ids_all, 5, replace=False)]
    allow = np.array(sorted(int(i) for i in rng.choice(ids_all, 25, replace=False)))
    for k in (1, 3, 10, 100):
        for ex, al in (((), None), (exclude, None), ((), allow), (exclude, allow)):
            ids, scores = index.search(query, k, exclude=ex, allow=al)
            eligible = [i for i in ids_all if s[i] > 0 and i not in ex
                        and (al is None or i in al.tolist())]
            expected = sorted(eligible, key=lambda i: (-s[i], i))[:k]
            assert ids.tolist() == expected
            assert scores.tolist() == pytest.approx([s[i] for i in expected])
            assert list(scores) == sorted(scores, reverse=True)
            assert len(ids) <= k


def test_rank_of_matches_the_full_ordering() -> None:
    docs = random_docs(15, 30)
    index = LexicalIndex.build(docs)
    q = index.query({"term05": 1.0, "term06": 1.0, "term07": 3.0})
    s = index.scores(q)
    some = [int(i) for i in index.ids[:10]] + [999_999]
    scores, ranks = index.rank_of(q, some)
    for tid, sc, rk in zip(some, scores.tolist(), ranks.tolist(), strict=True):
        if tid == 999_999:
            assert (sc, rk) == (0, 0)
            continue
        own = s[int(np.searchsorted(index.ids, tid))]
        assert sc == pytest.approx(own) and rk == 1 + int(np.sum(s > own))
    top, _ = index.search(q, 1)
    assert index.rank_of(q, [int(top[0])])[1].tolist() == [1]


def test_shared_terms_are_the_parts_of_the_cosine() -> None:
    docs = random_docs(16, 12)
    index = LexicalIndex.build(docs)
    q = index.query({t: 1.0 for t in TERMS[:10]})
    for task_id, counts in docs[:6]:
        shared = index.shared_terms(q, task_id, top=100)
        assert {t for t, _ in shared} == set(counts) & set(TERMS[:10])
        total = sum(w for _, w in shared)
        assert total == pytest.approx(index.scores(q)[int(np.searchsorted(index.ids, task_id))],
                                      abs=1e-6)
        assert [w for _, w in shared] == sorted((w for _, w in shared), reverse=True)


# -- fields ----------------------------------------------------------------------------------

TWO_TREES = """<root BTCPP_format="4" main_tree_to_execute="Alpha">
  <!-- file header about welding -->
  <BehaviorTree ID="Alpha">
    <!-- inside alpha: grasping -->
    <Sequence><GraspCup/><SubTree ID="Beta"/></Sequence>
  </BehaviorTree>
  <BehaviorTree ID="Beta">
    <Sequence><!-- inside beta: pouring --><PourWater/></Sequence>
  </BehaviorTree>
  <!-- trailing note -->
</root>"""


def test_comments_by_tree_attribution() -> None:
    found = comments_by_tree(TWO_TREES)
    assert [c.strip() for c in found["Alpha"]] == ["inside alpha: grasping"]
    assert [c.strip() for c in found["Beta"]] == ["inside beta: pouring"]
    assert [c.strip() for c in found[None]] == ["file header about welding", "trailing note"]


def test_task_comments_give_the_file_comments_only_to_the_main_tree() -> None:
    main = [c.strip() for c in task_comments(TWO_TREES, "Alpha", True)]
    other = [c.strip() for c in task_comments(TWO_TREES, "Beta", False)]
    assert set(main) == {"inside alpha: grasping", "file header about welding", "trailing note"}
    assert other == ["inside beta: pouring"]
    assert task_comments(None, "Alpha", True) == [] and task_comments("<root/>", "A", True) == []


def test_the_only_tree_gets_the_file_comments_even_when_not_main() -> None:
    xml = '<root><!-- about the task --><BehaviorTree ID="Only"><Spin/></BehaviorTree></root>'
    assert [c.strip() for c in task_comments(xml, "Only", False)] == ["about the task"]


def test_a_commented_out_tree_does_not_move_comments() -> None:
    xml = """<root main_tree_to_execute="Main">
      <BehaviorTree ID="Main"><Sequence><A/></Sequence></BehaviorTree>
      <BehaviorTree ID="Helper"><Sequence>
        <!-- <BehaviorTree ID="Old"><B/></BehaviorTree> -->
        <!-- helper note --><C/></Sequence></BehaviorTree>
    </root>"""
    assert "helper note" in " ".join(task_comments(xml, "Helper", False))
    assert "helper note" not in " ".join(task_comments(xml, "Main", True))


def test_comments_reach_the_stored_terms_of_the_right_tree() -> None:
    doc = read_text(TWO_TREES, fmt="xml")
    by_id = {t.id: t for t in doc.trees}
    alpha = tree_terms(by_id["Alpha"], task_comments(TWO_TREES, "Alpha", True))
    beta = tree_terms(by_id["Beta"], task_comments(TWO_TREES, "Beta", False))
    assert alpha["weld"] >= 1 and alpha["grasp"] >= 1  # header and own comment
    assert "weld" not in beta and "note" not in beta and beta["pour"] >= 1
    # a stored row (canonical JSON + the file's XML) gives the same terms
    assert stored_terms("Alpha", by_id["Alpha"].canonical_json(), TWO_TREES, True) == alpha
    assert stored_terms("Beta", by_id["Beta"].canonical_json(), TWO_TREES, False) == beta


def test_description_goes_to_the_description_field() -> None:
    xml = ('<root BTCPP_format="4"><BehaviorTree ID="T"><Sequence>'
           '<GraspMug _description="carefully lift the porcelain" speed="slow"/>'
           '</Sequence></BehaviorTree></root>')
    tree = read_text(xml, fmt="xml").trees[0]
    f = tree_fields(tree)
    assert {"carefully", "lift", "porcelain"} <= set(f["description"])
    assert "porcelain" not in f["port"] and "description" not in f["key"]
    assert "slow" in f["port"] and "speed" in f["key"]
    assert text_terms("porcelain").keys() <= tree_terms(tree).keys()


def test_stop_words_are_dropped() -> None:
    terms = text_terms("Pick up the cup and pour it into the bowl")
    assert "the" not in terms and "and" not in terms and "it" not in terms
    assert {"pick", "cup", "pour", "bowl"} <= set(terms)
    assert not text_terms("the and of it")
    tree = read_text('<root BTCPP_format="4"><BehaviorTree ID="T"><Sequence>'
                     '<GoToTheDoor/></Sequence></BehaviorTree></root>', fmt="xml").trees[0]
    terms = tree_terms(tree)
    assert "the" not in terms and "door" in terms
    assert "gotothedoor" in terms  # the whole ID, unstemmed, stays


def test_stemming_makes_word_forms_meet() -> None:
    assert text_terms("replanning").keys() == text_terms("replans").keys()
    assert text_terms("replanning").keys() == text_terms("Replan").keys()
    tree = read_text('<root BTCPP_format="4"><BehaviorTree ID="T"><Sequence>'
                     '<ReplanPath/></Sequence></BehaviorTree></root>', fmt="xml").trees[0]
    index = LexicalIndex.build([(1, tree_terms(tree)), (2, text_terms("follow the road"))])
    q = index.query(text_terms("replanning paths"))
    assert not q.empty and q.unknown == 0
    ids, _ = index.search(q, 5)
    assert ids.tolist() == [1]


CORPORA = Path(__file__).resolve().parents[1].parent / "shared" / "corpora"


@pytest.mark.shared
@pytest.mark.parametrize("profile", ["tree", "text"])
def test_pieces_sum_to_each_trees_own_terms(profile: str) -> None:
    """The knowledge base's fast path (TermTable pieces summed by count_matrix) gives every
    real tree exactly the terms of the direct path (stored_terms), comments included."""
    from taskkb.errors import TaskKBError
    from taskkb.fields import TermTable, stored_terms
    from taskkb.formats import read_file
    from taskkb.lexical import count_matrix

    files = sorted((CORPORA / "btgenbot-dev" / "trees").glob("*.xml"))
    files += sorted((CORPORA / "ghzouli-btcpp").glob("*.xml"))[:150]
    if not files:
        pytest.skip(f"{CORPORA} is absent")
    table, units, expected = TermTable(), [], []
    for path in files:
        try:
            doc = read_file(path)
        except TaskKBError:
            continue
        xml = path.read_text(encoding="utf-8", errors="replace")
        main = doc.main.id if doc.main is not None else None
        for tree in doc.trees:
            row = (tree.id, tree.canonical_json(), xml, tree.id == main)
            units.append(table.stored_units(*row))
            expected.append(stored_terms(*row, profile))
    assert len(units) > 300
    counts, vocab = count_matrix(units, table.terms(profile))
    for j, want in enumerate(expected):
        lo, hi = counts.indptr[j], counts.indptr[j + 1]
        got = {vocab[c]: float(v) for c, v in zip(counts.indices[lo:hi], counts.data[lo:hi],
                                                 strict=True)}
        assert got == {t: float(c) for t, c in want.items() if c}, j


def test_weights_and_idf_are_scikit_learns_after_every_update() -> None:
    """The index derives its weights with numpy (tfidf_weights); scikit-learn's
    TfidfTransformer, fitted on the same counts, is the oracle, after a build and after each
    merge of added, replaced and removed rows."""
    from sklearn.feature_extraction.text import TfidfTransformer

    docs = dict(random_docs(11, 40))
    index = LexicalIndex.build(docs.items())
    rng = np.random.default_rng(12)
    extra = TERMS + [f"late{i}" for i in range(6)]  # terms that arrive later
    for step in range(6):
        added = dict(random_docs(20 + step, 5, terms=extra))
        replaced = dict(random_docs(30 + step, 2, ids=[int(i) for i in
                                                       rng.choice(sorted(docs), 2, False)],
                                    terms=extra))
        removed = [int(i) for i in rng.choice(sorted(docs), 3, replace=False)
                   if int(i) not in replaced]
        for i in removed:
            docs.pop(i)
        docs.update(added)
        docs.update(replaced)
        index = index.updated({**added, **replaced}.items(), remove=removed)
        ids = sorted(docs)
        terms = sorted({t for d in docs.values() for t in d})
        assert index.ids.tolist() == ids and list(index.vocab) == terms
        counts = matrix([(i, docs[i]) for i in ids], terms)
        oracle = TfidfTransformer(sublinear_tf=True, smooth_idf=True, norm="l2")
        expected = oracle.fit_transform(counts).toarray()
        np.testing.assert_allclose(index.idf, oracle.idf_, rtol=1e-12)
        got = weight_table(index)
        for r, i in enumerate(ids):
            for c, t in enumerate(terms):
                assert got.get((i, t), 0.0) == pytest.approx(expected[r, c], abs=1e-6)


def test_small_appends_merge_as_a_rebuild_would(monkeypatch) -> None:
    """A small write of new tasks after the stored ones takes the insertion path; its index
    equals a build of the final set, weight for weight."""
    from taskkb.lexical.segments import _Segment

    inserted = []
    plain = _Segment._inserted

    def spy(self, *args):  # type: ignore[no-untyped-def]
        inserted.append(len(args[1]))
        return plain(self, *args)

    monkeypatch.setattr(_Segment, "_inserted", spy)
    base = random_docs(40, 1000, ids=list(range(1, 1001)))
    index = LexicalIndex.build(base)
    docs = dict(base)
    extra = [*TERMS, "zz-late", "aa-early"]  # new terms sort before and after the old ones
    for step in range(4):
        added = random_docs(50 + step, 3, ids=[2000 + 10 * step + j for j in range(3)],
                            terms=extra)
        docs.update(added)
        index = index.updated(added, fold=True)
        built = LexicalIndex.build(docs.items())
        assert index.ids.tolist() == built.ids.tolist()
        assert list(index.vocab) == list(built.vocab)
        assert index.indptr.tolist() == built.indptr.tolist()
        assert weight_table(index, "counts") == weight_table(built, "counts")
        got, want = weight_table(index), weight_table(built)
        assert got.keys() == want.keys()
        assert all(got[k] == pytest.approx(want[k], abs=1e-6) for k in want)
    assert len(inserted) == 4 and all(inserted)


def test_comment_scan_on_hostile_text_is_linear_and_right() -> None:
    """Inputs that made the first, regex-based scan quadratic (an opening with no closing,
    again and again, about a megabyte of it): each is scanned in one pass (a quadratic scan
    would not finish), and what is found is right."""
    from taskkb.fields import scan_comments

    tail = "<BehaviorTree ID='A'><!--kept--></BehaviorTree>"
    cases = [
        "<root>" + "<!--" * 250_000,
        "<root><?junk " + "<!--" * 250_000 + " ?>" + tail,
        "<root>" + "<BehaviorTree " * 80_000,
        "<root><BehaviorTree " + 'a="x" ' * 150_000,
        "<root><BehaviorTree " + "a=\"x\" b='y' " * 80_000 + ">" + tail,
        "<root>" + "<![CDATA[<!--" * 80_000,
    ]
    found = [scan_comments(x) for x in cases]
    assert found[0] == ({}, 0)
    assert found[1] == ({"A": ["kept"]}, 1)  # nothing of the processing instruction
    assert found[2] == ({}, 0) and found[3] == ({}, 0)
    assert found[4][0] == {"A": ["kept"]} and found[4][1] == 2
    assert found[5] == ({}, 0)


def test_comment_attribution_follows_xml_not_text() -> None:
    from taskkb.fields import scan_comments, task_comments

    xml = ("<root main_tree_to_execute='C&amp;D'><!-- file note -->"
           "<![CDATA[ <BehaviorTree ID='Fake'><!-- not a comment --></BehaviorTree> ]]>"
           "<?pi <!-- nor this --> ?>"
           "<BehaviorTree note='a > b' ID='C&amp;D'><Sequence><!-- mine --><A/></Sequence>"
           "</BehaviorTree>"
           "<BehaviorTree ID=\"Other\"/><!-- after -->"
           "</root>")
    comments, trees = scan_comments(xml)
    assert trees == 2
    assert comments == {None: [" file note ", " after "], "C&D": [" mine "]}
    assert task_comments(xml, "C&D", True) == [" mine ", " file note ", " after "]
    assert task_comments(xml, "Other", False) == []


def test_top_breaks_ties_at_the_cut_by_id() -> None:
    index = LexicalIndex.build([(i, {"t": 1.0}) for i in range(1, 101)])
    s = np.full(len(index), 0.5)
    s[[3, 70]] = 0.9  # ids 4 and 71
    ids, scores = index.top(s, 5)
    assert ids.tolist() == [4, 71, 1, 2, 3]
    assert scores.tolist() == [0.9, 0.9, 0.5, 0.5, 0.5]


@pytest.mark.parametrize("seed", range(40))
def test_top_is_a_full_sort_of_the_positive_scores(seed: int) -> None:
    """``top`` selects among the rows above a threshold when it can (``_best_rows``): the
    same answers as sorting every allowed, positive row by (score desc, id asc), on score
    vectors with ties, zeros, a few large scores or a long flat tail."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 3000))
    index = LexicalIndex.build([(int(i), {"t": 1.0}) for i in
                                np.sort(rng.choice(10 * n, n, replace=False))])
    shape = seed % 4
    if shape == 0:  # few distinct values: ties everywhere
        s = rng.integers(0, 4, n) / 4.0
    elif shape == 1:  # a handful of high scores over a low tail
        s = rng.random(n) * 1e-3
        s[rng.choice(n, min(n, 3), replace=False)] = 0.9
    elif shape == 2:  # mostly zero
        s = np.where(rng.random(n) < 0.02, rng.random(n), 0.0)
    else:
        s = rng.random(n)
    exclude = rng.choice(index.ids, min(n, 3), replace=False).tolist()
    allow = rng.choice(index.ids, max(1, n // 3), replace=False) if seed % 3 == 0 else None
    for k in (1, 7, 100):
        ok = (s > 0) & ~np.isin(index.ids, exclude)
        if allow is not None:
            ok &= np.isin(index.ids, allow)
        rows = np.flatnonzero(ok)
        rows = rows[np.lexsort((index.ids[rows], -s[rows]))][:k]
        before = s.copy()
        ids, scores = index.top(s, k, exclude=exclude, allow=allow)
        assert np.array_equal(s, before)  # the excluded rows' scores are put back
        assert ids.tolist() == index.ids[rows].tolist()
        assert scores.tolist() == s[rows].tolist()
        frozen = s.copy()
        frozen.flags.writeable = False  # a read-only array is not written to
        assert index.top(frozen, k, exclude=exclude, allow=allow)[0].tolist() == ids.tolist()


def test_top_of_an_infinite_score_ends() -> None:
    index = LexicalIndex.build([(i, {"t": 1.0}) for i in range(1, 101)])
    s = np.zeros(len(index))
    s[[0, 5]] = [np.inf, 1.0]
    ids, _ = index.top(s, 2)
    assert ids.tolist() == [1, 6]


def _main_file_layout(raw: bytes) -> tuple[int, dict[str, int]]:
    """Where a main file's vocabulary and each of its arrays start."""
    import json as _json

    head_len = int(np.frombuffer(raw[17:25], dtype="<i8")[0])
    head = _json.loads(bytes(raw[25 : 25 + head_len]))
    at = 25 + head_len
    vocab_at, at = at, at + head["vocab_bytes"]
    offsets = {}
    for name, dtype, n in zip(("ids", "indptr", "rows", "counts", "tf", "norm", "offsets",
                               "starts", "positions", "positions64"),
                              ("<i8", "<i8", "<i4", "<f4", "<f4", "<f8", "<i8", "<i8", "<i4",
                               "<i8"),
                              head["lengths"], strict=True):
        at += -at % 8  # each array starts aligned (files.ALIGN)
        offsets[name] = at
        at += np.dtype(dtype).itemsize * n
    return vocab_at, offsets


@pytest.mark.parametrize("damage", ["row", "negative row", "indptr", "vocabulary", "starts"])
def test_a_damaged_file_that_looks_whole_is_refused(tmp_path: Path, damage: str) -> None:
    """Lengths right, contents wrong: load refuses it (so the knowledge base rebuilds it)
    rather than answer from it or crash on it."""
    index = LexicalIndex.build(random_docs(60, 30))
    path = tmp_path / "x.idx"
    index.save(path)
    raw = bytearray(path.read_bytes())
    vocab_at, offsets = _main_file_layout(raw)
    if damage == "row":
        raw[offsets["rows"] : offsets["rows"] + 4] = np.array([10**6], "<i4").tobytes()
    elif damage == "negative row":
        raw[offsets["rows"] : offsets["rows"] + 4] = np.array([-3], "<i4").tobytes()
    elif damage == "indptr":
        raw[offsets["indptr"] + 8 : offsets["indptr"] + 16] = np.array([10**6], "<i8").tobytes()
    elif damage == "starts":
        raw[offsets["starts"] + 8 : offsets["starts"] + 16] = np.array([10**6], "<i8").tobytes()
    else:
        raw[vocab_at] = 0xFF
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError):
        LexicalIndex.load(path)


def _zipf_docs(seed: int, n: int = 400) -> list[tuple[int, dict[str, float]]]:
    """Zipf-like documents: the first terms are in most rows, the last in few."""
    rng = np.random.default_rng(seed)
    terms = [f"w{i}" for i in range(40)]
    docs = [(i, {t: float(rng.integers(1, 5)) for j, t in enumerate(terms)
                 if rng.random() < 1 / (1 + j)}) for i in range(1, n)]
    return [(i, d or {"w0": 1.0}) for i, d in docs]


def _numpy_only(index: LexicalIndex) -> LexicalIndex:
    """The index scored by ``np.add.at`` alone: no kernel, no dense column."""
    index.main._dense, index.main.compiled = {}, False
    return index


def test_dense_columns_score_bit_for_bit_as_the_scatter() -> None:
    """Without the compiled kernel, a segment keeps its frequent terms' columns dense after
    its first query; the scores are the same floats as the scatter's, and the one-shot
    first query builds nothing."""
    from taskkb.lexical import segments

    docs = _zipf_docs(7)
    index = LexicalIndex.build(docs)
    index.main.compiled = False
    sparse = _numpy_only(LexicalIndex.build(docs))
    queries = [index.query(dict(docs[j][1])) for j in range(0, 399, 7)]
    first = index.scores(queries[0])
    assert index.main._dense is None  # a single query: nothing built
    assert np.array_equal(first, sparse.scores(queries[0]))
    for q in queries:
        assert np.array_equal(index.scores(q), sparse.scores(q))
    dense = index.main._dense
    assert dense  # the frequent terms, and only those
    df = np.diff(index.main.indptr)
    assert all(df[c] * segments.DENSE_SHARE >= len(index) for c in dense)
    assert {int(c) for c in np.flatnonzero(df * segments.DENSE_SHARE >= len(index))} == set(dense)


def test_compiled_kernel_scores_bit_for_bit_as_numpy() -> None:
    """From its second query a segment adds columns with SciPy's kernel (here, where it
    passes its probe): every score is the same float as ``np.add.at``'s, with and without
    a delta segment, and the best rows are the same."""
    from taskkb.lexical.kernel import column_adder

    if column_adder() is None:
        pytest.skip("SciPy's kernel differs from numpy here (or is missing): numpy is used")
    docs = _zipf_docs(11, 3000)
    index = LexicalIndex.build(docs)
    slow = _numpy_only(LexicalIndex.build(docs))
    queries = [index.query(dict(docs[j][1])) for j in range(0, 2999, 37)]
    for q in queries:
        assert np.array_equal(index.scores(q), slow.scores(q))
        assert all(np.array_equal(a, b) for a, b in zip(index.search(q, 10, exclude=[5]),
                                                        slow.search(q, 10, exclude=[5]),
                                                        strict=True))
    assert index.main.scoring()[0] is not None and index.main._dense is None
    more = [(i, {"w0": 2.0, "w3": 1.0, "late": 3.0}) for i in range(3000, 3100)]
    changed = index.updated(more)
    slow_changed = _numpy_only(slow.updated(more))
    slow_changed.delta.compiled = False
    assert not changed.alone and changed.delta.takes_kernel  # its delta goes through it too
    for q in [changed.query({"w0": 1.0, "late": 1.0, "w7": 2.0}), *queries[:5]]:
        assert np.array_equal(changed.scores(q), slow_changed.scores(q))
    other = LexicalIndex.build(docs)
    other.main.tf = other.main.tf.astype(np.float64)  # a type the kernel was not checked with
    other.scores(queries[0])
    assert not other.main.takes_kernel and other.main.scoring()[0] is None


def test_kernel_adds_descending_columns_in_one_call(monkeypatch: pytest.MonkeyPatch) -> None:
    """Columns in descending order (as a query's are given) are one call of the kernel, with
    empty spans between them; the sums are ``np.add.at``'s in the same order, bit for bit,
    empty columns and overlapping rows included. Other orders are a call per column."""
    from scipy.sparse import _sparsetools

    from taskkb.lexical import kernel

    calls = []
    real = _sparsetools.csc_matvec
    monkeypatch.setattr(_sparsetools, "csc_matvec",
                        lambda *a: (calls.append(a[1]), real(*a))[1])
    monkeypatch.setattr(kernel, "_checked", False)  # made again, over the counting wrapper
    monkeypatch.setattr(kernel, "_adder", None)
    add = kernel.column_adder()
    if add is None:
        pytest.skip("SciPy's kernel differs from numpy here (or is missing): numpy is used")
    rng = np.random.default_rng(5)
    sizes = rng.integers(0, 300, 40)
    sizes[[3, 4, 17]] = 0
    n = 500
    rows = np.concatenate([np.sort(rng.choice(n, s, replace=False)) for s in sizes]
                          ).astype(np.int32)
    tf = (1 + np.log(rng.integers(1, 9, len(rows)))).astype(np.float32)
    indptr = np.concatenate(([0], np.cumsum(sizes))).astype(np.int64)
    for columns in (np.array([39, 30, 17, 5, 4, 3, 0]), np.arange(40)[::-1],
                    np.array([2, 9, 4])):
        factors = (rng.random(len(columns)) * 3).astype(np.float32)
        start = (rng.random(n) * 10).astype(np.float32)
        want, got = start.copy(), start.copy()
        for c, f in zip(columns.tolist(), factors, strict=True):
            np.add.at(want, rows[indptr[c] : indptr[c + 1]], f * tf[indptr[c] : indptr[c + 1]])
        calls.clear()
        add(got, indptr, rows, tf, columns, factors)
        assert got.tobytes() == want.tobytes()
        descending = bool(np.all(np.diff(columns) < 0))
        assert calls == ([2 * len(columns) - 1] if descending
                         else [1] * int(np.count_nonzero(sizes[columns])))
    # Positions past the rows' type (int32 rows, more than 2**31 postings before a column)
    # would not fit the one call's spans: a call per column then. Shown with a fake indptr
    # whose last position is past int32 (the columns used lie below it).
    far = indptr.copy()
    far[-1] = 2**31
    calls.clear()
    got = np.zeros(n, np.float32)
    add(got, far, rows, tf, np.array([30, 5, 0]), np.ones(3, np.float32))
    assert calls == [1] * int(np.count_nonzero(sizes[[30, 5, 0]]))


def test_a_saved_index_is_aligned_for_the_kernel(tmp_path: Path) -> None:
    """The files put each array at a multiple of 8 bytes: a loaded index's postings are
    aligned C arrays, which the kernel takes (and an unaligned copy is not taken)."""
    from taskkb.lexical.kernel import column_adder

    docs = _zipf_docs(13, 2500)
    path = tmp_path / "x.idx"
    LexicalIndex.build(docs).save(path)
    loaded = LexicalIndex.load(path)
    assert loaded.main.rows.flags.aligned and loaded.main.tf.flags.aligned
    assert not loaded.main.rows.flags.writeable  # mapped from the file, not copied
    slow = _numpy_only(LexicalIndex.load(path))
    for j in range(0, 2499, 101):
        q = loaded.query(dict(docs[j][1]))
        assert np.array_equal(loaded.scores(q), slow.scores(q))
    if column_adder() is not None:
        assert loaded.main.takes_kernel and loaded.main.scoring()[0] is not None
    raw = np.zeros(len(loaded.main.tf) * 4 + 1, np.uint8)
    odd = raw[1:].view(np.float32)  # the same values, one byte off
    odd[:] = loaded.main.tf
    loaded.main.tf = odd
    assert not odd.flags.aligned and not loaded.main.takes_kernel


def test_kernel_probe_refuses_a_fused_multiply_add(monkeypatch: pytest.MonkeyPatch) -> None:
    """A kernel that rounds ``acc + f * tf`` once (a fused multiply-add, as a compiler may
    make it where the processor has one) differs from numpy in the last bit of some sums:
    the probe refuses it, and queries use numpy."""
    from scipy.sparse import _sparsetools

    from taskkb.lexical import kernel

    def fused(n_row, n_col, ap, rows, tf, x, acc):
        for j in range(n_col):  # the kernel's loop, each sum rounded once
            r, t = rows[ap[j] : ap[j + 1]], tf[ap[j] : ap[j + 1]]
            acc[r] = (acc[r].astype(np.float64)
                      + np.float64(x[j]) * t.astype(np.float64)).astype(np.float32)

    monkeypatch.setattr(_sparsetools, "csc_matvec", fused)
    monkeypatch.setattr(kernel, "_checked", False)
    monkeypatch.setattr(kernel, "_adder", None)
    assert kernel.column_adder() is None
    docs = _zipf_docs(17, 2500)
    index, slow = LexicalIndex.build(docs), _numpy_only(LexicalIndex.build(docs))
    for j in range(0, 2499, 97):
        q = index.query(dict(docs[j][1]))
        assert np.array_equal(index.scores(q), slow.scores(q))
    assert index.main.scoring()[0] is None and index.main._dense  # numpy's dense columns


def test_a_kernel_that_fails_on_the_probe_is_not_used(monkeypatch: pytest.MonkeyPatch
                                                       ) -> None:
    from scipy.sparse import _sparsetools

    from taskkb.lexical import kernel

    def broken(*args):
        raise RuntimeError("as SciPy's wrapper reports an error of its C++")

    monkeypatch.setattr(_sparsetools, "csc_matvec", broken)
    monkeypatch.setattr(kernel, "_checked", False)
    monkeypatch.setattr(kernel, "_adder", None)
    assert kernel.column_adder() is None
