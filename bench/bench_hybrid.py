"""Hybrid and lexical query benchmark: in-process latency of ``KnowledgeBase.similar`` by
text and by stored id, with the hybrid, lexical and word methods, and the lexical index's
size and build time (issue 10, "No loss of speed").

Usage::

    python bench/bench_hybrid.py KB.sqlite [--queries 200] [-k 10] [--no-rebuild]

``KB.sqlite`` is a knowledge base of generated trees (``bench/bench_ingest.py --keep-db`` or
``taskkb --db KB.sqlite ingest DIR``; 100,000 tasks for the issue's target). The script
opens it once, brings the word (FAISS) index and the lexical index up to date (the first
time, the lexical index is built and saved beside the database: that time is printed), runs
every kind of query a few times to warm up, then times ``--queries`` calls of each kind one
at a time with ``time.perf_counter`` around :meth:`taskkb.kb.KnowledgeBase.similar`:

* text queries (``similar("...", method=M)``), a fixed list of 20 robot-task descriptions
  cycled, with ``M`` = ``hybrid``, ``lexical`` and ``word``;
* stored-id queries (``similar(id, method=M)``), ids drawn once (seeded) from the store,
  with ``M`` = ``hybrid`` and ``word``.

Each kind is timed in its own loop, the kinds interleaved round-robin in blocks of 20
queries so that a drift in the (shared) machine's speed touches all of them alike. It
prints p50/p90/p99 in ms per kind, the lexical index files' sizes (one per profile, ``text``
and ``tree``, since commit 81a3f83) against the FAISS word index file's, and the time
:meth:`~taskkb.kb.KnowledgeBase.rebuild_lexical` takes from scratch (read every task's text
from the store, analyse, fit TF-IDF, save; skipped with ``--no-rebuild``).
``bench/machine_speed.py``'s loop is run before and after and printed beside the numbers.

Quick check: ``python bench/bench_hybrid.py KB.sqlite --queries 20``.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from benchutil import code_state  # noqa: E402
from machine_speed import loop_seconds  # noqa: E402

K = 10
TARGET_HYBRID_TEXT_P50_MS = 10.0
BLOCK = 20
WARMUP = 5

TEXTS = [
    "compute a path to the goal and follow it",
    "pick up the cup and pour water",
    "navigate to the kitchen and open the fridge door",
    "grasp the red block and place it in the box",
    "recover when the robot is stuck: clear the costmap and spin",
    "dock the robot at the charging station when the battery is low",
    "follow the waypoints and wait at each one",
    "detect the object with the camera then approach it",
    "back up and retry the navigation",
    "move the arm to the home pose and open the gripper",
    "check if the door is open, otherwise knock",
    "patrol the corridor until an intruder is seen",
    "plan a trajectory with moveit and execute it",
    "say hello to the person and ask for the cup",
    "weld the two plates along the seam",
    "cut the apple into slices with the knife",
    "pack the items into the carton and seal it",
    "look for the bottle on the table and pick it",
    "rotate in place until the marker is visible",
    "go to the pose, take a picture and come back",
]


def percentile(xs: Sequence[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def md_table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(x) for x in r) + " |" for r in rows]
    return "\n".join(lines)


def mb(path: Path | None) -> str:
    if path is None or not path.exists():
        return "missing"
    return f"{path.stat().st_size / 1e6:,.1f} MB"


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("db", type=Path, help="a knowledge base of ingested generated trees")
    ap.add_argument("--queries", type=int, default=200, help="timed queries of each kind")
    ap.add_argument("-k", type=int, default=K)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-rebuild", action="store_true",
                    help="skip timing rebuild_lexical() from scratch")
    args = ap.parse_args(argv)
    if not args.db.exists():
        raise SystemExit(f"{args.db}: no such knowledge base")
    import faiss

    from taskkb.kb import KnowledgeBase

    loop_before = loop_seconds()
    print(f"# hybrid and lexical query benchmark (k={args.k}, one query at a time, "
          f"in process)\n")
    print(f"python {platform.python_version()}, {code_state()}, numpy {np.__version__}, faiss "
          f"{faiss.__version__}, load {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores; "
          f"machine_speed loop {loop_before:.2f} s before\n")

    t0 = time.perf_counter()
    kb = KnowledgeBase(args.db)
    t_open = time.perf_counter() - t0
    try:  # one lexical index per profile (text, tree) since 81a3f83; one before
        from taskkb.fields import PROFILES
        profiles = list(PROFILES)
    except ImportError:
        profiles = []
    lexical_path = kb._lexical_path()
    index_dir = lexical_path.parent if lexical_path is not None else None
    had_lexical = lexical_path is not None and lexical_path.exists()
    t0 = time.perf_counter()
    index = kb.sync_index("word")
    t_word = time.perf_counter() - t0
    t0 = time.perf_counter()
    lexicals = {p: kb.sync_lexical(p) for p in profiles} if profiles else {
        "": kb.sync_lexical()}
    t_lex = time.perf_counter() - t0
    n = kb.count()
    sizes = "; ".join(f"{p or 'one index'}: {len(lx.vocab):,} terms, {lx.postings:,} "
                      f"postings" for p, lx in lexicals.items())
    print(f"{n:,} tasks; open {t_open:.2f} s; word index synced in {t_word:.2f} s; lexical "
          f"index{'es' if len(lexicals) > 1 else ''} "
          f"{'loaded and caught up' if had_lexical else 'built and saved'} in "
          f"{t_lex:.2f} s ({sizes})\n")

    rng = np.random.default_rng(args.seed)
    with kb.store.snapshot() as r:
        all_ids = np.asarray(r.task_ids())
    qids = [int(x) for x in rng.choice(all_ids, size=args.queries, replace=len(all_ids)
                                       < args.queries)]

    kinds: dict[str, Callable[[int], object]] = {
        "text, hybrid": lambda i: kb.similar(TEXTS[i % len(TEXTS)], args.k, method="hybrid"),
        "text, lexical": lambda i: kb.similar(TEXTS[i % len(TEXTS)], args.k, method="lexical"),
        "text, word": lambda i: kb.similar(TEXTS[i % len(TEXTS)], args.k, method="word"),
        "--id, hybrid": lambda i: kb.similar(qids[i], args.k, method="hybrid"),
        "--id, word": lambda i: kb.similar(qids[i], args.k, method="word"),
    }
    for fn in kinds.values():  # warm-up: caches, the stemmer, first pages of SQLite
        for i in range(WARMUP):
            fn(i)
    lat: dict[str, list[float]] = {name: [] for name in kinds}
    for start in range(0, args.queries, BLOCK):
        for name, fn in kinds.items():
            for i in range(start, min(start + BLOCK, args.queries)):
                t0 = time.perf_counter()
                fn(i)
                lat[name].append((time.perf_counter() - t0) * 1e3)
    loop_after = loop_seconds()

    rows = []
    for name, xs in lat.items():
        rows.append([name, len(xs), f"{percentile(xs, 50):.2f}", f"{percentile(xs, 90):.2f}",
                     f"{percentile(xs, 99):.2f}"])
    print(md_table(["query", "timed", "p50 ms", "p90 ms", "p99 ms"], rows))
    p50 = percentile(lat["text, hybrid"], 50)
    verdict = "met" if p50 < TARGET_HYBRID_TEXT_P50_MS else "MISSED"
    print(f"\ntarget: hybrid text queries p50 < {TARGET_HYBRID_TEXT_P50_MS:.0f} ms: "
          f"{p50:.2f} ms, {verdict}")
    print(f"machine_speed loop {loop_before:.2f} s before, {loop_after:.2f} s after the "
          f"queries")

    lexical_files = sorted(index_dir.glob("lexical-*.idx")) if index_dir else []
    word_files = sorted(index_dir.glob("word-*.faiss")) if index_dir else []
    print()
    for p in lexical_files:
        print(f"lexical index file {p}: {mb(p)}")
    if len(lexical_files) > 1:
        print(f"lexical index files together: "
              f"{sum(p.stat().st_size for p in lexical_files) / 1e6:,.1f} MB")
    for p in word_files:
        print(f"word (FAISS) index file {p}: {mb(p)}")
    print(f"FAISS index in memory: {len(index):,} vectors of {index.dim} dimensions")
    if not args.no_rebuild:
        loop_b = loop_seconds()
        t0 = time.perf_counter()
        rebuilt = kb.rebuild_lexical()
        t_build = time.perf_counter() - t0
        what = f"every profile ({', '.join(profiles)})" if profiles else "one index"
        print(f"\nrebuild_lexical() from scratch, {what}: {t_build:.1f} s for "
              f"{len(rebuilt):,} tasks ({len(rebuilt) / t_build:,.0f} tasks/s); "
              f"machine_speed loop {loop_b:.2f} s before")
    kb.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
