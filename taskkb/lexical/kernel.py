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
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import numpy as np

ColumnAdder = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                        np.ndarray], None]
"""``add(acc, indptr, rows, tf, columns, factors)``: for each column ``c`` in turn (with its
float32 factor ``f``), ``acc[rows[lo:hi]] += f * tf[lo:hi]`` over its postings ``lo:hi =
indptr[c]:indptr[c + 1]`` (float32; a column's rows distinct)."""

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
        n = len(acc)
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
        acc = rng.random(4096, dtype=np.float32) * 100
        rows = np.sort(rng.choice(len(acc), 3000, replace=False)).astype(index_type)
        tf = 1 + np.log(rng.integers(1, 9, len(rows)).astype(np.float32))
        f = np.float32(rng.random() * 3)
        want = acc.copy()
        np.add.at(want, rows[:1000], f * tf[:1000])
        np.add.at(want, rows[1000:], f * tf[1000:])
        indptr = np.array([0, 1000, 1000, len(rows)], dtype=np.int64)
        try:
            add(acc, indptr, rows, tf, np.array([0, 1, 2]), np.array([f, f, f], np.float32))
        except Exception:
            return None
        if want.tobytes() != acc.tobytes():
            return None
    return add
