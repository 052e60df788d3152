"""Free-text queries of the dense methods: the SIF rule (issue 10, item 3).

``python tests/test_text_queries.py`` prints the btgenbot-dev table of docs/embeddings.md
("Free-text queries") and the sweep of SIF's ``a``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pytest

from taskkb.methods.typed import TypedMethod
from taskkb.methods.word import WordMethod, sif_text_vectors
from taskkb.tree import Kind, Node, Tree

CORPORA = Path(__file__).resolve().parents[1].parent / "shared" / "corpora"
DEV = CORPORA / "btgenbot-dev"


@pytest.fixture(scope="module")
def word() -> WordMethod:
    return WordMethod()


def zipf_p(rank: int, size: int, c: float) -> float:
    """p(w) ∝ 1/(rank + c), normalised over the vocabulary, written out independently."""
    return (1.0 / (rank + c)) / math.fsum(1.0 / (r + c) for r in range(size))


def test_two_words_are_the_sif_weighted_mean(word: WordMethod) -> None:
    from taskkb.methods.word import SIF_A, ZIPF_C

    wv = word._wv()
    a, b = "grasp", "ball"
    size = len(wv)
    weights = []
    for w in (a, b):
        rank = wv.words.index(w)  # GloVe 6B is stored most frequent first
        weights.append(SIF_A / (SIF_A + zipf_p(rank, size, ZIPF_C)))
    va = np.asarray(wv.vector(a), dtype=np.float64)
    vb = np.asarray(wv.vector(b), dtype=np.float64)
    expected = (weights[0] * va + weights[1] * vb) / (weights[0] + weights[1])
    got = word.embed_text(["Grasp the ball"])[0]  # "the" is a stop word
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
    assert weights[0] != weights[1]  # a weighted mean, not the flat one
    flat = WordMethod(vectors=wv, text_query="flat").embed_text(["grasp ball"])[0]
    np.testing.assert_allclose(flat, (va + vb) / 2, rtol=1e-5, atol=1e-6)


def test_typed_word_block_follows_the_same_rule(word: WordMethod) -> None:
    typed = TypedMethod(vectors=word._wv())
    text = "compute a path to the goal and follow it"
    got = typed.embed_text([text])[0]
    np.testing.assert_array_equal(got[: typed.word_dim], word.embed_text([text])[0])
    assert not got[typed.word_dim:].any()


@pytest.mark.parametrize("text_query", ["sif", "flat"])
def test_stop_words_alone_give_zeros(word: WordMethod, text_query: str) -> None:
    wv = word._wv()
    if text_query == "sif":
        for method in (word, TypedMethod(vectors=wv)):
            out = method.embed_text(["the and of it", ""])
            assert out.shape[0] == 2 and not out.any()
    else:  # the flat rule keeps stop words (today's behaviour); only no words at all is zero
        assert not WordMethod(vectors=wv, text_query="flat").embed_text([""]).any()


def test_tree_embeddings_do_not_depend_on_the_text_rule(word: WordMethod) -> None:
    wv = word._wv()
    root = Node(Kind.SEQUENCE, "Sequence", children=(
        Node(Kind.ACTION, "ComputePathToPose"),
        Node(Kind.FALLBACK, "Fallback", children=(
            Node(Kind.CONDITION, "IsBatteryLow"), Node(Kind.ACTION, "FollowPath"))),
        Node(Kind.DECORATOR, "RetryUntilSuccessful", children=(Node(Kind.ACTION, "Spin"),)),
    ))
    trees = [Tree("T", root)]
    for cls in (WordMethod, TypedMethod):
        flat = cls(vectors=wv, text_query="flat")
        sif = cls(vectors=wv, text_query="sif")
        np.testing.assert_array_equal(flat.embed(trees).vectors, sif.embed(trees).vectors)
        assert flat.identity == sif.identity
    assert "text_query" not in TypedMethod(vectors=wv).parameters()


# -- btgenbot-dev ---------------------------------------------------------------------------


def load_dev(root: Path = DEV) -> tuple[list[Tree], list[str], list[tuple[str, str]]]:
    """Items (every tree of every readable file), their file labels, and the queries
    ``(text, file)`` whose file was read."""
    from taskkb.errors import TaskKBError
    from taskkb.formats import read_file

    trees: list[Tree] = []
    labels: list[str] = []
    for path in sorted((root / "trees").glob("*.xml")):
        try:
            doc = read_file(path)
        except TaskKBError:
            continue
        label = f"trees/{path.name}"
        for tree in doc.trees:
            trees.append(tree)
            labels.append(label)
    read = set(labels)
    queries = []
    for line in (root / "queries.jsonl").read_text(encoding="utf-8").splitlines():
        if line.strip():
            q = json.loads(line)
            if q["file"] in read:
                queries.append((q["query"], q["file"]))
    return trees, labels, queries


def ranks(items: np.ndarray, labels: Sequence[str], queries: np.ndarray,
          files: Sequence[str], seed: int = 7) -> list[int]:
    """Per query, the 1-based position of the first item of its file, by cosine (a zero
    vector scores 0), ties broken by one seeded random permutation of the items."""
    def unit(m: np.ndarray) -> np.ndarray:
        m = np.asarray(m, dtype=np.float64)
        norms = np.linalg.norm(m, axis=1, keepdims=True)
        return np.divide(m, norms, out=np.zeros_like(m), where=norms > 0)

    scores = unit(queries) @ unit(items).T
    tie = np.random.default_rng(seed).permutation(len(labels))
    label_arr = np.asarray(labels)
    out = []
    for q, file in enumerate(files):
        order = np.lexsort((tie, -scores[q]))  # by score descending, then the permutation
        out.append(int(np.flatnonzero(label_arr[order] == file)[0]) + 1)
    return out


def metrics(rs: Sequence[int]) -> dict[str, float]:
    n = len(rs)
    return {"r@1": sum(r <= 1 for r in rs) / n, "r@10": sum(r <= 10 for r in rs) / n,
            "mrr": sum(1 / r for r in rs) / n}


def evaluate(method, embed_text: Callable[[list[str]], np.ndarray] | None = None,
             data=None) -> dict[str, float]:
    trees, labels, queries = data if data is not None else load_dev()
    items = method.embed(trees).vectors
    texts = [q for q, _ in queries]
    qv = (embed_text or method.embed_text)(texts)
    return metrics(ranks(items, labels, qv, [f for _, f in queries]))


@pytest.mark.shared
def test_sif_beats_flat_on_btgenbot_dev(word: WordMethod) -> None:
    if not DEV.is_dir():
        pytest.skip(f"{DEV} is absent")
    data = load_dev()
    assert data[2], "no query of btgenbot-dev has a readable file"
    wv = word._wv()
    flat = evaluate(WordMethod(vectors=wv, text_query="flat"), data=data)
    sif = evaluate(WordMethod(vectors=wv, text_query="sif"), data=data)
    assert sif["mrr"] > flat["mrr"], (sif, flat)


def main() -> None:
    data = load_dev()
    trees, labels, queries = data
    print(f"btgenbot-dev: {len(set(labels))} files read, {len(trees)} trees, "
          f"{len(queries)} queries")
    word = WordMethod()
    wv = word._wv()
    typed = TypedMethod(vectors=wv)
    print("| method | rule | r@1 | r@10 | MRR |\n|---|---|---|---|---|")
    for name, cls in (("word", WordMethod), ("typed", TypedMethod)):
        for rule in ("flat", "sif"):
            m = evaluate(cls(vectors=wv, text_query=rule), data=data)
            print(f"| {name} | {rule} | {m['r@1']:.3f} | {m['r@10']:.3f} | {m['mrr']:.3f} |")
    print("\nsweep of a (and Zipf's c; a = 1e9: stop words dropped, no weighting)\n"
          "a | c | word r@1 r@10 MRR | typed r@1 r@10 MRR")
    grid = [(a, 1.0) for a in (1e9, 1e-2, 1e-3, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7, 1e-9)]
    for a, c in [*grid, (1e-6, 2.7), (1e-6, 10.0)]:
        def word_text(texts, a=a, c=c):
            return sif_text_vectors(wv, texts, a, c)

        def typed_text(texts, f=word_text):
            return np.hstack([f(texts), np.zeros((len(texts), typed.dim - wv.dim))])

        w = evaluate(word, word_text, data)
        t = evaluate(typed, typed_text, data)
        print(f"| {a:g} | {c:g} | {w['r@1']:.3f} | {w['r@10']:.3f} | {w['mrr']:.3f} "
              f"| {t['r@1']:.3f} | {t['r@10']:.3f} | {t['mrr']:.3f} |")
    flat = ranks(items := word.embed(trees).vectors, labels,
                 WordMethod(vectors=wv, text_query="flat").embed_text([q for q, _ in queries]),
                 [f for _, f in queries])
    sif = ranks(items, labels, word.embed_text([q for q, _ in queries]),
                [f for _, f in queries])
    diff = np.array([1 / s - 1 / f for s, f in zip(sif, flat, strict=True)])
    print(f"\nword, MRR(sif) - MRR(flat) = {diff.mean():.3f} "
          f"(paired standard error {diff.std(ddof=1) / math.sqrt(len(diff)):.3f})")

if __name__ == "__main__":
    main()
