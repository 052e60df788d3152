"""The compiled loop of a lexical query: ``acc[rows] += f * tf`` for one term's postings.

numpy's ``np.add.at`` does it at 2 to 3 ns a posting, plus a product array and some 10 µs
a call; a tree's query at 100,000 tasks has some 60 terms and a million postings. SciPy's
CSC matrix-vector product (``csc_matvec`` of ``scipy.sparse._sparsetools``, the loop behind
``csc_array @ x``) does the same sum in C++ over a column's rows and tf, at about 1 ns a
posting and no temporary: one column of a matrix with one column, times the term's factor.

It is used only where it gives the same floats as numpy: a product rounded to float32, then
a sum rounded to float32, per posting. A compiler may fuse the two into one multiply-add
(one rounding) where the processor has it, which would change the last bit of some scores;
so :func:`column_adder` checks the kernel against ``np.add.at`` on a probe the first time it
is asked, and answers None (numpy it is) if they differ in any bit, or if SciPy does not
have the function as expected. It reads the postings as C arrays: a segment gives it only
aligned int32/int64 rows and float32 tf (``_Segment.takes_kernel``; the index files align
their arrays). Importing ``scipy.sparse`` costs 0.1-0.2 s, so a segment asks for the kernel
from its second query on (a one-shot command's single query is numpy's).

A query's columns in descending order are one call of the kernel, not one per column: the
kernel's column ``j`` is ``Ap[j]:Ap[j + 1]``, so the columns are given as ``Ap = [lo_0, hi_0,
lo_1, hi_1, ...]`` with factors ``[f_0, 0, f_1, 0, ...]``, and each "column" between two of
them, ``hi_k:lo_{k+1}``, is empty because column ``k + 1`` ends where or before column ``k``
begins. The same products and sums in the same order as one call per column (the probe
checks both ways); the Python loop of 60 calls is what it saves.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

ColumnAdder = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                        np.ndarray], None]
"""``add(acc, indptr, rows, tf, columns, factors)``: for each column ``c`` in turn (with its
float32 factor ``f``), ``acc[rows[lo:hi]] += f * tf[lo:hi]`` over its postings ``lo:hi =
indptr[c]:indptr[c + 1]`` (float32; a column's rows distinct). Fastest with the columns in
descending order (one call of the kernel)."""

_lock = threading.Lock()
_checked = False
_adder: ColumnAdder | None = None


def column_adder() -> ColumnAdder | None:
    """SciPy's kernel as a :data:`ColumnAdder`, once it has been checked bit for bit
    against ``np.add.at``; None when it is missing or differs."""
    global _checked, _adder
    if not _checked:
        with _lock:
            if not _checked:
                _adder = _checked_adder()
                _checked = True
    return _adder


def _checked_adder() -> ColumnAdder | None:
    try:
        from scipy.sparse import _sparsetools

        matvec = _sparsetools.csc_matvec
    except Exception:
        return None

    def add(acc: np.ndarray, indptr: np.ndarray, rows: np.ndarray, tf: np.ndarray,
            columns: np.ndarray, factors: np.ndarray) -> None:
        # The kernel takes one float type for every float array, the sums' included (a
        # float64 acc would make the products float64: other bits), and does not check
        # that a row is below len(acc): the segments' files are checked for that on load.
        if acc.dtype != np.float32 or tf.dtype != np.float32:
            raise TypeError("the lexical kernel adds float32 postings into float32 sums")
        n, m = len(acc), len(columns)
        if (m > 1 and int(indptr[-1]) <= np.iinfo(rows.dtype).max
                and bool(np.all(columns[1:] < columns[:-1]))):
            # Descending: one call, the columns' spans interleaved with empty ones (as
            # positions in the postings, of the rows' type: only while every one fits).
            spans = np.empty(2 * m, dtype=rows.dtype)
            spans[0::2] = indptr[columns]
            spans[1::2] = indptr[columns + 1]
            x = np.zeros(2 * m - 1, dtype=np.float32)
            x[0::2] = factors
            matvec(n, 2 * m - 1, spans, rows, tf, x, acc)
            return
        span = np.zeros(2, dtype=rows.dtype)  # one column's [0, length)
        x = np.zeros(1, dtype=np.float32)  # its factor
        starts, ends = indptr[columns].tolist(), indptr[columns + 1].tolist()
        for lo, hi, f in zip(starts, ends, factors.tolist(), strict=True):
            if hi > lo:
                span[1] = hi - lo
                x[0] = f
                matvec(n, 1, span, rows[lo:hi], tf[lo:hi], x, acc)

    rng = np.random.default_rng(0)
    for index_type in (np.int32, np.int64):
        # Four columns (one empty) whose rows overlap, added in both orders: ascending (a
        # call per column) and descending (one call).
        start = rng.random(4096, dtype=np.float32) * 100
        rows = np.concatenate([np.sort(rng.choice(len(start), size, replace=False))
                               for size in (1000, 0, 1200, 800)]).astype(index_type)
        tf = 1 + np.log(rng.integers(1, 9, len(rows)).astype(np.float32))
        indptr = np.array([0, 1000, 1000, 2200, 3000], dtype=np.int64)
        factors = (rng.random(4) * 3).astype(np.float32)
        for columns in (np.arange(4), np.arange(4)[::-1]):
            want, acc = start.copy(), start.copy()
            for c in columns.tolist():
                lo, hi = int(indptr[c]), int(indptr[c + 1])
                np.add.at(want, rows[lo:hi], factors[c] * tf[lo:hi])
            try:
                add(acc, indptr, rows, tf, columns, factors[columns])
            except Exception:
                return None
            if want.tobytes() != acc.tobytes():
                return None
    return add
