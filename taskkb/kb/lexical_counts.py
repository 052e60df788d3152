"""Stored tasks' rows to per-profile term-count matrices, chunk by chunk, for the lexical
indexes; in two worker processes when the build is large.

Each chunk of :data:`LEXICAL_CHUNK` rows is analysed on its own
(:class:`taskkb.fields.TermTable`: every distinct piece once per chunk), so memory is bounded
by a chunk's pieces, and the result is the same whoever analyses it: a chunk's matrix
depends on its rows only. Building the indexes of a million tasks was 7 minutes of one CPU
(docs/performance.md); the analysis, nine tenths of it, runs in forked workers when there
are two chunks or more, the process is on Linux and runs no other thread (a fork copies
only the calling thread, and a lock another thread held would stay held in the child).
Rows go to a worker and matrices come back; the caller's database connection is never used
in a child.
"""

from __future__ import annotations

import os
import sys
import threading
from collections.abc import Iterable, Iterator, Sequence
from typing import Any

LEXICAL_CHUNK = 20_000
"""Tasks analysed together when a lexical index is built or caught up."""

Row = tuple[int, str, str, "str | None", bool]
"""A stored task as the lexical index reads it: ``(id, tree_id, canonical_json, source_xml,
is_main)`` (:meth:`taskkb.store.Reader.text_rows`)."""

Counts = tuple[Any, list[str]]
"""A count matrix (scipy CSR, a row per task) and its vocabulary."""

MAX_WORKERS = 2
AHEAD = 2  # chunks in flight per worker: the workers never wait, memory stays bounded


def chunk_counts(rows: Sequence[Row], profiles: Sequence[str]
                 ) -> tuple[list[int], dict[str, Counts]]:
    """One chunk's task ids and each profile's count matrix."""
    from taskkb.fields import TermTable
    from taskkb.lexical import count_matrix

    table = TermTable()
    ids = [row[0] for row in rows]
    units = [table.stored_units(tree_id, canonical, xml, is_main)
             for _, tree_id, canonical, xml, is_main in rows]
    return ids, {p: count_matrix(units, table.terms(p)) for p in profiles}


def _chunks(pages: Iterable[list[Row]], size: int) -> Iterator[list[Row]]:
    """The pages' rows regrouped in chunks of ``size`` (the last may be shorter)."""
    chunk: list[Row] = []
    for page in pages:
        at = 0
        while at < len(page):
            take = page[at : at + size - len(chunk)]
            chunk.extend(take)
            at += len(take)
            if len(chunk) == size:
                yield chunk
                chunk = []
    if chunk:
        yield chunk


def _workers(expected_rows: int, size: int) -> int:
    """Worker processes for a build of about ``expected_rows`` rows (0: this process)."""
    if expected_rows < 2 * size or not sys.platform.startswith("linux"):
        return 0
    if threading.active_count() != 1:
        return 0
    from taskkb.workers import usable_cpus

    cpus = usable_cpus()
    return min(MAX_WORKERS, cpus) if cpus > 1 else 0


def counted_chunks(pages: Iterable[list[Row]], profiles: Sequence[str], *,
                   expected_rows: int, size: int = LEXICAL_CHUNK
                   ) -> Iterator[tuple[list[int], dict[str, Counts]]]:
    """:func:`chunk_counts` of each chunk of the pages' rows, in order.

    ``expected_rows`` (how many rows the pages hold, about) decides whether workers are worth
    forking. The pages are read here as the workers go, at most :data:`AHEAD` chunks per
    worker ahead of the consumer.
    """
    chunks = _chunks(pages, size)
    workers = _workers(expected_rows, size)
    if workers == 0:
        for chunk in chunks:
            yield chunk_counts(chunk, profiles)
        return
    import gc
    import multiprocessing
    from collections import deque
    from concurrent.futures import Future, ProcessPoolExecutor
    from concurrent.futures.process import BrokenProcessPool

    from taskkb.errors import TaskKBError
    from taskkb.workers import tie_to_parent

    # What is garbage at the fork stays uncollected in the children: a database connection
    # the caller dropped is never closed from a child (a PostgreSQL one shares its socket).
    gc.freeze()
    pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"),
                               initializer=tie_to_parent, initargs=(os.getpid(),))
    try:
        pending: deque[Future[tuple[list[int], dict[str, Counts]]]] = deque()
        for chunk in chunks:
            pending.append(pool.submit(chunk_counts, chunk, tuple(profiles)))
            while len(pending) >= AHEAD * workers:
                yield pending.popleft().result()
        while pending:
            yield pending.popleft().result()
    except BrokenProcessPool:
        raise TaskKBError("a worker process building the lexical index died (killed, or out "
                          "of memory); nothing was saved: run the command again") from None
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        gc.unfreeze()


__all__ = ["LEXICAL_CHUNK", "chunk_counts", "counted_chunks"]
