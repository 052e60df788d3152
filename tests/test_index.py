"""The FAISS index wrapper against brute-force numpy, and its file format."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from taskkb.index import Manifest, VectorIndex
from taskkb.similarity import angular_from_cosine


@pytest.fixture
def data():
    rng = np.random.default_rng(1)
    vectors = rng.normal(size=(500, 16)).astype(np.float32) * rng.uniform(0.5, 3, (500, 1))
    ids = np.arange(1000, 1500, dtype=np.int64)
    return ids, vectors


def brute(vectors: np.ndarray, ids: np.ndarray, q: np.ndarray, k: int):
    unit = vectors / np.linalg.norm(vectors, axis=1, keepdims=True)
    cos = unit @ (q / np.linalg.norm(q))
    order = np.argsort(-cos)[:k]
    return ids[order], cos[order]


def test_flat_search_is_exact(data) -> None:
    ids, vectors = data
    index = VectorIndex(16)
    index.add(ids[:300], vectors[:300])
    index.add(ids[300:], vectors[300:])
    q = vectors[7] + 0.1
    hits = index.search(q, 10)[0]
    want_ids, want_cos = brute(vectors, ids, q, 10)
    assert hits.ids.tolist() == want_ids.tolist()
    np.testing.assert_allclose(hits.cosine, want_cos, atol=1e-5)
    np.testing.assert_allclose(hits.angular, angular_from_cosine(want_cos), atol=1e-5)


def test_exclude_allow_norms_and_remove(data) -> None:
    ids, vectors = data
    index = VectorIndex(16)
    index.add(ids, vectors)
    hits = index.search(vectors[0], 5, exclude=[int(ids[0])])[0]
    assert int(ids[0]) not in hits.ids.tolist() and len(hits.ids) == 5
    allowed = ids[100:120]
    only = index.search(vectors[0], 5, allow=allowed)[0]
    assert set(only.ids.tolist()) <= set(allowed.tolist())
    np.testing.assert_allclose(index.norm_of(ids[[3, 9]]),
                               np.linalg.norm(vectors[[3, 9]], axis=1), rtol=1e-6)
    assert index.norm_of(np.array([7])).tolist() == [0.0]
    assert 1003 in index and 7 not in index
    assert index.remove([1003, 1004])
    assert len(index) == 498 and 1003 not in index
    assert 1003 not in index.search(vectors[3], 3)[0].ids.tolist()


def test_hnsw_recall_and_no_removal(data) -> None:
    ids, vectors = data
    index = VectorIndex(16, "hnsw", ef_search=128)
    index.add(ids, vectors)
    found = 0
    for i in range(0, 500, 25):
        want, _ = brute(vectors, ids, vectors[i], 10)
        found += len(set(want.tolist()) & set(index.search(vectors[i], 10)[0].ids.tolist()))
    assert found / (20 * 10) >= 0.95
    assert index.remove([1000]) is False  # HNSW cannot remove: the caller rebuilds


def test_save_load_roundtrip_and_damage(tmp_path: Path, data) -> None:
    ids, vectors = data
    index = VectorIndex(16)
    index.add(ids, vectors)
    path = tmp_path / "i.faiss"
    manifest = Manifest("flat", "word", "m:16:abc", 16, len(index), index.max_id, 42)
    index.save(path, manifest)
    loaded, got = VectorIndex.load(path)
    assert got == manifest and len(loaded) == 500 and loaded.max_id == 1499
    q = vectors[11]
    assert loaded.search(q, 5)[0].ids.tolist() == index.search(q, 5)[0].ids.tolist()
    np.testing.assert_allclose(loaded.norm_of(ids), index.norm_of(ids))
    raw = path.read_bytes()
    for damaged in (raw[: len(raw) // 2], b"not an index", raw[:40]):
        path.write_bytes(damaged)
        with pytest.raises(ValueError):
            VectorIndex.load(path)
    assert not list(tmp_path.glob("*.tmp"))  # atomic writes leave no temporary files


def test_the_mapped_file_answers_as_the_faiss_index(tmp_path: Path, data) -> None:
    """FlatVectors (the file memory-mapped, numpy, no FAISS) against the loaded index: the
    same ids and bit-identical cosines, with exclusions, an allow list and near-ties."""
    from taskkb.index import FlatVectors

    ids, vectors = data
    vectors = vectors.copy()
    vectors[10] = vectors[11] * 2.0  # same direction: a tie that the id must break
    index = VectorIndex(16)
    index.add(ids, vectors)
    path = tmp_path / "i.faiss"
    index.save(path, Manifest("flat", "word", "m:16:x", 16, len(index), index.max_id, 7))
    mapped, manifest = FlatVectors.open(path)
    assert manifest.revision == 7 and len(mapped) == len(index) == 500
    rng = np.random.default_rng(3)
    queries = [*rng.normal(size=(20, 16)), vectors[11]]
    for q in queries:
        for kwargs in ({}, {"exclude": [int(ids[0]), int(ids[11])]},
                       {"allow": ids[::3]}):
            a = index.search(q, 7, **kwargs)[0]
            b = mapped.search(q, 7, **kwargs)[0]
            assert a.ids.tolist() == b.ids.tolist()
            assert a.cosine.tolist() == b.cosine.tolist()
            want_ids, want_cos = brute(vectors, ids, q, 50)
            keep = [(i, c) for i, c in zip(want_ids, want_cos, strict=True)
                    if i not in kwargs.get("exclude", ())
                    and ("allow" not in kwargs or i in kwargs["allow"])][:7]
            assert b.cosine == pytest.approx([c for _, c in keep], abs=1e-6)
    tie = mapped.search(vectors[11], 2)[0]
    assert tie.ids.tolist() == [int(ids[10]), int(ids[11])]  # equal cosines: lower id first
    got = mapped.unit_vectors(ids[[5, 7]])
    assert np.array_equal(got, index.unit_vectors(ids[[5, 7]]))
    assert mapped.norm_of(ids[[5]]).tolist() == index.norm_of(ids[[5]]).tolist()
    with open(path, "r+b") as fh:  # a truncated file is refused, not misread
        fh.truncate(path.stat().st_size - 4)
    with pytest.raises(ValueError):
        FlatVectors.open(path)


def test_a_save_removes_what_a_killed_save_left_once_it_is_stale(tmp_path: Path, data) -> None:
    import os
    import time

    from taskkb.index import STALE_TEMPORARY_SECONDS

    ids, vectors = data
    index = VectorIndex(16)
    index.add(ids, vectors)
    path = tmp_path / "i.faiss"
    old = tmp_path / "i.faiss.abc123.tmp"  # what a save killed mid-write leaves
    young = tmp_path / "i.faiss.def456.tmp"  # another process's save in progress
    other = tmp_path / "j.faiss.abc123.tmp"
    for f in (old, young, other):
        f.write_bytes(b"partial")
    past = time.time() - STALE_TEMPORARY_SECONDS - 60
    os.utime(old, (past, past))
    os.utime(other, (past, past))
    index.save(path, Manifest("flat", "word", "m:16:x", 16, len(index), index.max_id, 1))
    assert not old.exists() and young.exists() and other.exists()
    assert VectorIndex.load(path)[0].max_id == index.max_id


def test_both_paths_agree_on_many_ties_and_a_zero_query(tmp_path: Path) -> None:
    """More equal vectors than k + the margin (FAISS keeps some, a partition others): both
    paths re-score every row tied with the k-th best and answer the lowest ids; a zero
    query is as near to every task and answers the lowest ids too."""
    from taskkb.index import FlatVectors

    rng = np.random.default_rng(5)
    ids = np.arange(1, 301, dtype=np.int64)
    a, b = rng.normal(size=8), rng.normal(size=8)
    vectors = np.array([a if i % 2 else b for i in range(300)], dtype=np.float32)
    # Same directions, lengths by powers of two: their unit vectors are equal to the bit.
    vectors *= rng.choice([0.5, 1.0, 2.0, 4.0], size=(300, 1)).astype(np.float32)
    index = VectorIndex(8)
    index.add(ids, vectors)
    path = tmp_path / "t.faiss"
    index.save(path, Manifest("flat", "word", "m:8:x", 8, 300, 300, 1))
    mapped, _ = FlatVectors.open(path)
    for q, kwargs in ((a, {}), (b, {"exclude": [2, 4]}), (a, {"allow": ids[100:]}),
                      (np.zeros(8), {}), (np.zeros(8), {"exclude": [1]})):
        x = index.search(q, 5, **kwargs)[0]
        y = mapped.search(q, 5, **kwargs)[0]
        assert x.ids.tolist() == y.ids.tolist()
        assert x.cosine.tolist() == y.cosine.tolist()
        allowed = [int(i) for i in ids if int(i) not in kwargs.get("exclude", ())
                   and ("allow" not in kwargs or i in kwargs["allow"])]
        if not q.any():
            assert x.ids.tolist() == allowed[:5] and not x.cosine.any()
        else:
            same = [i for i in allowed if (i % 2 == 0) == (q is a)]  # id i: vectors[i - 1]
            assert x.ids.tolist() == same[:5]  # the lowest ids among the tied


@pytest.mark.parametrize("kind", ["flat", "hnsw"])
@pytest.mark.parametrize("shuffled", [False, True])
def test_an_index_made_from_chunks_is_the_one_made_by_adding_them(kind: str,
                                                                  shuffled: bool) -> None:
    """``from_chunks`` (a rebuild's) and ``add`` chunk by chunk: the same ids, norms, vectors
    and answers, whether the chunks come in id order (a store's pages) or not; and chunks
    of the wrong width are refused as ``add`` refuses them."""
    rng = np.random.default_rng(3)
    ids = np.arange(1, 1001, dtype=np.int64) * 3
    if shuffled:
        rng.shuffle(ids)
    vectors = rng.standard_normal((len(ids), 8)).astype(np.float32) * 5
    chunks = [(ids[i:i + 97], vectors[i:i + 97]) for i in range(0, len(ids), 97)]
    chunks.insert(2, (np.zeros(0, np.int64), np.zeros((0, 8), np.float32)))
    added = VectorIndex(8, kind)
    for chunk_ids, chunk in chunks:
        added.add(chunk_ids, chunk)
    made = VectorIndex.from_chunks(8, kind, iter(chunks))
    assert len(made) == len(added) == len(ids) and made.max_id == added.max_id == 3000
    assert np.array_equal(made._ids, added._ids) and np.array_equal(made._norms, added._norms)
    probe = ids[::50]
    assert np.array_equal(made.unit_vectors(probe), added.unit_vectors(probe))
    if kind == "flat":  # (two HNSW graphs built apart may differ: FAISS builds in threads)
        queries = rng.standard_normal((5, 8)).astype(np.float32)
        for a, b in zip(made.search(queries, 10, exclude=[int(ids[0])]),
                        added.search(queries, 10, exclude=[int(ids[0])]), strict=True):
            assert np.array_equal(a.ids, b.ids) and np.array_equal(a.cosine, b.cosine)
    with pytest.raises(ValueError, match="dim"):
        VectorIndex.from_chunks(8, kind, [(np.array([1]), np.ones((1, 4), np.float32))])
    empty = VectorIndex.from_chunks(8, kind, [])
    assert len(empty) == 0 and empty.max_id == 0
