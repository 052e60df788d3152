"""Query benchmark: k=10 latency (p50, p99) of exact and approximate search, recall@10,
index build time and memory, at 10k, 100k and 1M stored 50-d vectors.

Usage::

    python bench/bench_query.py [--sizes 10000,100000,1000000] [--queries 1000]
                                [--db KB.sqlite] [--hnsw 32:64,32:128] [--ef 16,32,64,128,256]
                                [--kb-queries 300]

Two kinds of vectors:

* ``word``: the word method's vectors of generated trees, read from a knowledge base made
  by ``bench/bench_ingest.py --keep-db KB.sqlite`` (``--db``); sizes up to its count; the
  queries are stored tasks, left out of their own answers (as ``taskkb similar --id``);
* ``synthetic``: GloVe 6B 50d sums shaped like tree vectors: per vector, as many leaves as
  a generated tree has (the Ghzouli size histogram, 57 % leaves), each leaf the mean GloVe
  vector of an action ID's words (the IDs harvested by ``bench/generate_trees.py``, drawn
  with their corpus frequencies), weighted ``exp(-j/5)`` by position and a random factor;
  the queries are fresh vectors drawn the same way (not in the index). Used for every size,
  and the only kind at 1M.

Every search is one query at a time through :class:`taskkb.index.VectorIndex` (normalising,
FAISS search, exclusion, result objects), timed with ``time.perf_counter``, once per FAISS
OpenMP thread count of ``--threads`` (when ``VectorIndex.search`` sets the count itself, as
it does since commit ebea6e1, only the first value is run). Exact ground
truth is the flat index; recall@10 counts an approximate hit as right when its cosine is at
least the 10th exact cosine (minus 1e-6), so ties among equal vectors are not counted as
misses. HNSW parameters are given as ``M:efConstruction``; efConstruction is set on the FAISS
object before the vectors are added (``VectorIndex`` itself fixes it at ``max(40, 2M)``).

With ``--db``, :meth:`taskkb.kb.KnowledgeBase.search_vector` (the index caught up with the
store before each query, then the store lookup of the result rows) and
:meth:`~taskkb.kb.KnowledgeBase.similar` by stored id are timed too, with both index kinds
(the HNSW one is built by the knowledge base and saved beside the database).

Memory: ``VmRSS`` of this process (``/proc/self/status``) before and after each index is
built, and ``VmHWM``, its peak. Quick check: ``python bench/bench_query.py --n 1000
--queries 200``.
"""

from __future__ import annotations

import argparse
import gc
import os
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchutil import code_state  # noqa: E402

K = 10
DECAY = 5.0
LEAF_SHARE = 0.57


def proc_status(field: str) -> float:
    """A ``/proc/self/status`` field in MB (``VmRSS``, ``VmHWM``); NaN elsewhere."""
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    if field == "VmHWM":
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return float("nan")


def percentile(xs: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


# -- vectors ------------------------------------------------------------------------------


def phrase_matrix() -> tuple[np.ndarray, np.ndarray, str]:
    """Eq. (1) vectors of the action IDs of the generator's vocabulary, and their weights."""
    from generate_trees import load_vocabulary

    from taskkb.methods.word import WordMethod
    from taskkb.text import split_identifier

    vocab = load_vocabulary("auto")
    method = WordMethod()
    leaves = [*vocab.actions, *vocab.conditions]
    vecs, weights = [], []
    for leaf in leaves:
        v = method.phrase_vector(split_identifier(leaf.id))
        if np.any(v):
            vecs.append(v)
            weights.append(leaf.weight)
    w = np.asarray(weights, dtype=np.float64)
    return np.asarray(vecs, dtype=np.float64), w / w.sum(), vocab.origin


def synthetic_vectors(n: int, phrases: np.ndarray, probs: np.ndarray, seed: int) -> np.ndarray:
    """``n`` tree-like vectors: weighted sums of phrase vectors (see the module doc)."""
    from generate_trees import SIZE_HISTOGRAM
    from scipy import sparse

    rng = np.random.default_rng(seed)
    keys = np.array(sorted(SIZE_HISTOGRAM))
    p = np.array([SIZE_HISTOGRAM[k] for k in keys], dtype=np.float64)
    sizes = rng.choice(keys, size=n, p=p / p.sum())
    leaves = np.maximum(1, np.rint(sizes * LEAF_SHARE)).astype(np.int64)
    indptr = np.concatenate([[0], np.cumsum(leaves)])
    nnz = int(indptr[-1])
    cols = rng.choice(len(phrases), size=nnz, p=probs)
    pos = np.arange(nnz) - np.repeat(indptr[:-1], leaves)
    vals = np.exp(-pos / DECAY) * rng.uniform(0.3, 1.0, nnz) / np.repeat(leaves, leaves)
    m = sparse.csr_matrix((vals, cols, indptr), shape=(n, len(phrases)))
    m.sum_duplicates()
    return np.asarray(m @ phrases, dtype=np.float32)


def word_vectors(db: Path, limit: int) -> tuple[np.ndarray, np.ndarray]:
    """The first ``limit`` stored word-method vectors of a knowledge base (ids, vectors)."""
    from taskkb.kb import KnowledgeBase

    with KnowledgeBase(db) as kb:
        model = kb.store.get_or_create_model(kb.method("word").identity)
        ids, vecs = [], []
        got = 0
        for i, v in kb.store.iter_embeddings("word", model.id):
            ids.append(i)
            vecs.append(v)
            got += len(i)
            if got >= limit:
                break
    return np.concatenate(ids)[:limit], np.concatenate(vecs)[:limit]


# -- timing -------------------------------------------------------------------------------


def build(kind: str, vectors: np.ndarray, ids: np.ndarray, m: int = 32, ef_c: int = 64):
    """A VectorIndex over the vectors, added in 10k chunks as the knowledge base does."""
    import faiss

    from taskkb.index import VectorIndex

    index = VectorIndex(vectors.shape[1], kind, hnsw_m=m)  # type: ignore[arg-type]
    if kind == "hnsw":
        faiss.downcast_index(index._faiss.index).hnsw.efConstruction = ef_c
    t0 = time.perf_counter()
    for start in range(0, len(ids), 10_000):
        index.add(ids[start : start + 10_000], vectors[start : start + 10_000])
    return index, time.perf_counter() - t0


def pins_threads() -> bool:
    """True when ``VectorIndex.search`` sets FAISS's OpenMP thread count itself."""
    import faiss

    from taskkb.index import VectorIndex

    index = VectorIndex(4, "flat")
    index.add(np.arange(1, 3), np.eye(2, 4, dtype=np.float32))
    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(2)
    try:
        index.search(np.ones(4, dtype=np.float32), 1)
        return faiss.omp_get_max_threads() != 2
    finally:
        faiss.omp_set_num_threads(before)


def time_queries(index, queries: np.ndarray, exclude: Sequence[int] | None) -> tuple[list, list]:
    """Per-query latency (ms) and the hits, one query at a time."""
    lat, hits = [], []
    for qi, q in enumerate(queries):
        ex = (exclude[qi],) if exclude is not None else ()
        t0 = time.perf_counter()
        h = index.search(q, K, exclude=ex)[0]
        lat.append((time.perf_counter() - t0) * 1e3)
        hits.append(h)
    return lat, hits


def recall(approx: list, exact: list) -> float:
    """Tie-aware recall@10: hits whose cosine reaches the exact 10th cosine."""
    right = total = 0
    for a, e in zip(approx, exact, strict=True):
        if len(e.cosine) == 0:
            continue
        bar = float(e.cosine[-1]) - 1e-6
        exact_ids = set(e.ids.tolist())
        right += sum(1 for i, c in zip(a.ids.tolist(), a.cosine.tolist(), strict=True)
                     if i in exact_ids or c >= bar)
        total += len(e.ids)
    return right / total if total else float("nan")


def md_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


def timed(index, queries: np.ndarray, exclude: Sequence[int] | None,
          threads: int) -> tuple[list, list]:
    """:func:`time_queries` with FAISS limited to ``threads`` OpenMP threads."""
    import faiss

    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(threads)
    try:
        return time_queries(index, queries, exclude)
    finally:
        faiss.omp_set_num_threads(before)


def bench_size(label: str, ids: np.ndarray, vectors: np.ndarray, queries: np.ndarray,
               exclude: Sequence[int] | None, hnsw: Sequence[tuple[int, int]],
               efs: Sequence[int], threads: Sequence[int], rows: list, mem: list) -> None:
    n = len(ids)
    rss0 = proc_status("VmRSS")
    flat, t_flat = build("flat", vectors, ids)
    rss1 = proc_status("VmRSS")
    mem.append([label, f"{n:,}", "flat", f"{rss1 - rss0:,.0f}", f"{rss1:,.0f}"])
    exact: list = []
    for th in threads:
        lat, exact = timed(flat, queries, exclude, th)
        rows.append([label, f"{n:,}", "flat (exact)", "", th, f"{t_flat:.1f}",
                     f"{percentile(lat, 50):.2f}", f"{percentile(lat, 99):.2f}", "1.000"])
        print(f"  {label} {n:,} flat, {th} threads: build {t_flat:.1f} s, p50 "
              f"{percentile(lat, 50):.2f} ms", file=sys.stderr, flush=True)
    del flat
    gc.collect()
    for m, ef_c in hnsw:
        rss0 = proc_status("VmRSS")
        index, t_build = build("hnsw", vectors, ids, m, ef_c)
        rss1 = proc_status("VmRSS")
        mem.append([label, f"{n:,}", f"hnsw M={m} efC={ef_c}", f"{rss1 - rss0:,.0f}",
                    f"{rss1:,.0f}"])
        for ef in efs:
            index.set_ef_search(ef)
            for th in threads:
                lat, approx = timed(index, queries, exclude, th)
                rec = recall(approx, exact)
                rows.append([label, f"{n:,}", f"hnsw M={m} efC={ef_c}", ef, th,
                             f"{t_build:.1f}", f"{percentile(lat, 50):.3f}",
                             f"{percentile(lat, 99):.3f}", f"{rec:.3f}"])
                print(f"  {label} {n:,} hnsw M={m} efC={ef_c} ef={ef}, {th} threads: build "
                      f"{t_build:.1f} s, p50 {percentile(lat, 50):.3f} ms, recall {rec:.3f}",
                      file=sys.stderr, flush=True)
        del index
        gc.collect()


def bench_kb(db: Path, n_queries: int, ef: int, threads: Sequence[int]) -> list:
    """``KnowledgeBase.search_vector`` and ``similar(id)`` latency, flat and HNSW."""
    import faiss

    from taskkb.kb import KnowledgeBase

    rows = []
    exact: list = []
    default_threads = faiss.omp_get_max_threads()
    for kind in ("flat", "hnsw"):
        kb = KnowledgeBase(db, index_kind=kind)  # type: ignore[arg-type]
        t0 = time.perf_counter()
        index = kb.sync_index("word")
        t_sync = time.perf_counter() - t0
        if kind == "hnsw":
            index.set_ef_search(ef)
        model = kb.store.get_or_create_model(kb.method("word").identity)
        n = len(index)
        rng = np.random.default_rng(1)
        with kb.store.snapshot() as r:
            all_ids = r.task_ids()
        qids = sorted(int(x) for x in rng.choice(all_ids, size=min(n_queries, n),
                                                 replace=False))
        _, qvecs = kb.store.get_embeddings("word", model.id, qids)
        label = "flat" if kind == "flat" else f"hnsw (M=32, efC=64, efSearch={ef})"
        for th in threads:
            faiss.omp_set_num_threads(th)
            lat_sv, lat_sim, got = [], [], []
            for tid, v in zip(qids, qvecs, strict=True):
                t0 = time.perf_counter()
                res = kb.search_vector(v, K, exclude=(tid,))
                lat_sv.append((time.perf_counter() - t0) * 1e3)
                got.append(res)
                t0 = time.perf_counter()
                kb.similar(tid, K)
                lat_sim.append((time.perf_counter() - t0) * 1e3)
            if kind == "flat":
                exact = got
                rec = "1.000"
            else:
                right = total = 0
                for a, e in zip(got, exact, strict=True):
                    bar = e[-1].angular - 1e-6
                    ids = {r.id for r in e}
                    right += sum(1 for r in a if r.id in ids or r.angular >= bar)
                    total += len(e)
                rec = f"{right / total:.3f}"
            rows.append([f"{n:,}", label, th, f"{t_sync:.1f}", "search_vector",
                         f"{percentile(lat_sv, 50):.2f}", f"{percentile(lat_sv, 99):.2f}", rec])
            rows.append([f"{n:,}", label, th, "", "similar(id)",
                         f"{percentile(lat_sim, 50):.2f}", f"{percentile(lat_sim, 99):.2f}", ""])
            print(f"  kb {kind}, {th} threads: sync {t_sync:.1f} s, search_vector p50 "
                  f"{percentile(lat_sv, 50):.2f} ms", file=sys.stderr, flush=True)
        faiss.omp_set_num_threads(default_threads)
        kb.close()
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="10000,100000,1000000")
    ap.add_argument("--n", type=int, help="one size only (a quick check: --n 1000)")
    ap.add_argument("--queries", type=int, default=1000)
    ap.add_argument("--db", type=Path, help="a knowledge base of ingested generated trees")
    ap.add_argument("--hnsw", default="32:64,32:128", help="HNSW M:efConstruction list")
    ap.add_argument("--ef", default="16,32,64,128,256", help="efSearch values")
    ap.add_argument("--kb-queries", type=int, default=300)
    ap.add_argument("--kb-ef", type=int, default=64, help="efSearch for the knowledge base")
    ap.add_argument("--kinds", default="word,synthetic")
    ap.add_argument("--threads", default="1,2", help="FAISS OpenMP threads while querying "
                    "(a list: each is timed); indexes are built with FAISS's default")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    import faiss

    sizes = [args.n] if args.n else [int(x) for x in args.sizes.split(",")]
    hnsw = [tuple(int(y) for y in x.split(":")) for x in args.hnsw.split(",") if x]
    efs = [int(x) for x in args.ef.split(",")]
    kinds = args.kinds.split(",")
    threads = [int(x) for x in args.threads.split(",")]
    if pins_threads():
        print("note: VectorIndex.search sets FAISS's thread count itself (one thread for a "
              "few queries), so --threads has no effect: only the first value is run\n")
        threads = threads[:1]
    print(f"# query benchmark (k={K}, one query at a time)\n")
    print(f"python {platform.python_version()}, {code_state()}, numpy {np.__version__}, faiss "
          f"{faiss.__version__}, FAISS threads {faiss.omp_get_max_threads()}, load "
          f"{os.getloadavg()[0]:.2f} on {os.cpu_count()} cores\n")
    rows: list = []
    mem: list = []
    rss_base = proc_status("VmRSS")
    if "word" in kinds and args.db is not None:
        for n in sizes:
            ids, vecs = word_vectors(args.db, n)
            if len(ids) < n:
                print(f"  word: the knowledge base holds {len(ids)} vectors, not {n}: skipped",
                      file=sys.stderr)
                continue
            rng = np.random.default_rng(args.seed)
            pick = rng.choice(n, size=min(args.queries, n), replace=False)
            bench_size("word", ids, vecs, vecs[pick], ids[pick].tolist(), hnsw, efs, threads,
                       rows, mem)
            del vecs
    if "synthetic" in kinds:
        phrases, probs, origin = phrase_matrix()
        print(f"synthetic vectors: sums of {len(phrases)} phrase vectors, {origin}\n")
        queries = synthetic_vectors(args.queries, phrases, probs, args.seed + 1)
        for n in sizes:
            t0 = time.perf_counter()
            vecs = synthetic_vectors(n, phrases, probs, args.seed)
            t_gen = time.perf_counter() - t0
            print(f"  synthetic {n:,}: drawn in {t_gen:.1f} s", file=sys.stderr, flush=True)
            ids = np.arange(1, n + 1, dtype=np.int64)
            bench_size("synthetic", ids, vecs, queries, None, hnsw, efs, threads, rows, mem)
            del vecs, ids
            gc.collect()
    print(md_table(["vectors", "stored", "index", "efSearch", "threads", "build s", "p50 ms",
                    "p99 ms", "recall@10"], rows))
    print(f"\n## memory (process RSS, MB; {rss_base:,.0f} MB after imports)\n")
    print(md_table(["vectors", "stored", "index", "RSS growth while building", "RSS after"],
                   mem))
    print(f"\npeak RSS (VmHWM) {proc_status('VmHWM'):,.0f} MB")
    if args.db is not None:
        print(f"\n## through KnowledgeBase ({args.db})\n")
        print(md_table(["stored", "index", "threads", "sync s", "call", "p50 ms", "p99 ms",
                        "recall@10"], bench_kb(args.db, args.kb_queries, args.kb_ef, threads)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
