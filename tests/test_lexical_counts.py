"""The lexical indexes' term counts, chunk by chunk, in worker processes for a large build
(taskkb.kb.lexical_counts): the same matrices whoever computes them."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import threading
from pathlib import Path

from taskkb.kb import lexical_counts

ROOT = Path(__file__).resolve().parents[1]

_SCRIPT = textwrap.dedent("""
    import multiprocessing, os, signal, sys
    import numpy as np
    from taskkb.kb import KnowledgeBase
    from taskkb.kb.lexical_counts import counted_chunks

    kb = KnowledgeBase(sys.argv[1])
    kb.ingest([sys.argv[2]])
    with kb.store.snapshot() as r:
        rows = [row for page in r.text_rows() for row in page]
    assert len(rows) >= 20, len(rows)
    profiles = ("tree", "text")
    here = list(counted_chunks([rows], profiles, expected_rows=0, size=6))
    forked, children = [], set()
    for got in counted_chunks([rows[:9], rows[9:]], profiles, expected_rows=len(rows),
                              size=6):
        if not children:  # Ctrl-C reaches the workers too: they leave it to this process
            for p in multiprocessing.active_children():
                os.kill(p.pid, signal.SIGINT)
        children.update(p.pid for p in multiprocessing.active_children())
        forked.append(got)
    assert children, "no worker process was used"
    assert len(here) == len(forked) == -(-len(rows) // 6)
    for (ids_a, a), (ids_b, b) in zip(here, forked, strict=True):
        assert ids_a == ids_b
        for p in profiles:
            (ma, va), (mb, vb) = a[p], b[p]
            assert va == vb
            assert np.array_equal(ma.indptr, mb.indptr)
            assert np.array_equal(ma.indices, mb.indices)
            assert ma.data.tobytes() == mb.data.tobytes()
    print("ok", len(children))
""")


def test_worker_processes_count_exactly_what_this_process_counts(tmp_path: Path) -> None:
    """A build's chunks counted in forked workers (a process with no other thread) are the
    matrices this process makes of the same chunks, bit for bit, in the same order, pages
    regrouped into chunks across their boundaries; a SIGINT sent to the workers midway
    changes nothing (Ctrl-C is the parent's to handle). Run in a fresh interpreter: the
    test process has threads of its own, and workers are refused beside threads."""
    if not sys.platform.startswith("linux"):
        return
    done = subprocess.run(
        [sys.executable, "-c", _SCRIPT, str(tmp_path / "kb.sqlite"),
         str(ROOT / "corpus" / "train")],
        capture_output=True, text=True, timeout=300, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.startswith("ok ")


def test_no_workers_beside_other_threads_or_for_a_small_build() -> None:
    """A fork copies only the calling thread (a lock another one holds stays held in the
    child): with another thread running there are no workers; nor for fewer than two
    chunks."""
    size = lexical_counts.LEXICAL_CHUNK
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:
        assert lexical_counts._workers(100 * size, size) == 0
    finally:
        stop.set()
        other.join()
    assert lexical_counts._workers(2 * size - 1, size) == 0
