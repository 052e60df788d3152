"""In-memory segments of a lexical index: raw postings by term (CSC) with their
vocabulary, the vocabulary of a delta-backed index, and what an index derives from them."""

from __future__ import annotations

import bisect
import heapq
import os
import threading
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from taskkb.lexical.kernel import ColumnAdder, column_adder
from taskkb.lexical.matrix import _by_column


class Vocabulary(Sequence[str]):
    """The sorted terms of a loaded index, read from the file's bytes on demand: a query
    looks up its few terms by bisection without building a list of every term."""

    def __init__(self, blob: bytes | memoryview, offsets: np.ndarray) -> None:
        self._blob = blob
        self._offsets = offsets  # int64 (n + 1,): term i is blob[offsets[i]:offsets[i+1]]

    def __len__(self) -> int:
        return len(self._offsets) - 1

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        return bytes(self._blob[int(self._offsets[i]) : int(self._offsets[i + 1])]).decode()

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sequence) or isinstance(other, str | bytes):
            return NotImplemented
        return len(self) == len(other) and list(self) == list(other)

    __hash__ = None  # type: ignore[assignment]

    def __iter__(self):
        blob, at = bytes(self._blob), self._offsets.tolist()
        return (blob[at[i] : at[i + 1]].decode() for i in range(len(self)))


_LOOKUP_MEMO = 200_000  # terms remembered per index (about 20 MB at most)


def _tf(counts: np.ndarray) -> np.ndarray:
    """Sublinear term frequency ``1 + ln(count)`` of each posting (float32)."""
    w = np.log(np.asarray(counts, dtype=np.float32))
    w += 1.0
    return w


DENSE_SHARE = 8
"""A term in at least 1/DENSE_SHARE of a segment's rows has its column kept dense as well
where the compiled kernel is not used (once the segment has answered a second query):
scoring it is then two passes over a row array instead of ``np.add.at`` per posting,
several times faster for such terms."""
DENSE_BUDGET = 64 << 20
"""Bytes of dense columns per segment at most (the most frequent terms first)."""


def _position_type(postings: int) -> type:
    """The integer type of posting positions: int32 while they fit."""
    return np.int32 if postings < 2**31 else np.int64


def _generation() -> str:
    """A fresh name for a main file's content, which its delta file refers to."""
    return os.urandom(8).hex()


class _Segment:
    """Raw postings of some tasks by term (CSC): ascending task ids, a sorted vocabulary
    (no unused term), the (term, row)-ordered rows with their weighted counts and tf.

    Nothing here depends on other tasks: the weights (idf, row norms) are derived by
    :class:`LexicalIndex` from all its segments."""

    def __init__(self, ids: np.ndarray, vocab: Sequence[str], indptr: np.ndarray,
                 rows: np.ndarray, counts: np.ndarray, tf: np.ndarray | None = None, *,
                 generation: str | None = None, revision: int = 0,
                 norm: np.ndarray | None = None) -> None:
        self.ids = ids  # int64 (n,), ascending: row -> task id
        self.vocab = vocab  # column -> term, sorted
        self.indptr = indptr  # int64 (terms + 1,)
        self.rows = rows  # int32 (nnz,), ascending within a column
        self.counts = counts  # float32 (nnz,): weighted term counts
        self.tf = _tf(counts) if tf is None else tf  # float32 (nnz,)
        self.generation = generation or _generation()
        self.revision = revision  # the store revision this segment was made at (main)
        self.norm = norm  # float64 (n,): row norms when this segment is the whole index
        self._memo: dict[str, int] = {}
        self._by_row: tuple[np.ndarray, np.ndarray] | None = None
        self._dense: dict[int, np.ndarray] | None = None
        self._scored = 0  # queries answered, counted up to 2 (see scoring)
        self.compiled = True  # may use the compiled kernel (tests compare without it)
        self._dense_lock = threading.Lock()

    @classmethod
    def empty(cls) -> _Segment:
        return cls(np.zeros(0, np.int64), [], np.zeros(1, np.int64), np.zeros(0, np.int32),
                   np.zeros(0, np.float32), np.zeros(0, np.float32))

    @property
    def postings(self) -> int:
        return len(self.rows)

    def locate(self, term: str) -> int:
        """The column of a term, or ``-(insertion point) - 1`` when absent (remembered:
        the terms of a server's queries and writes recur)."""
        try:
            return self._memo[term]
        except KeyError:
            pass
        at = bisect.bisect_left(self.vocab, term)
        found = at if at < len(self.vocab) and self.vocab[at] == term else -at - 1
        if len(self._memo) >= _LOOKUP_MEMO:
            self._memo.clear()
        self._memo[term] = found
        return found

    def scoring(self) -> tuple[ColumnAdder | None, dict[int, np.ndarray]]:
        """How this segment adds a query's columns: from its second query on, the compiled
        kernel (:func:`~taskkb.lexical.kernel.column_adder`) or, where there is none, its
        dense columns (:meth:`dense_columns`); before that (a one-shot query), neither:
        ``np.add.at``. The same floats every way."""
        if self._scored < 2:
            self._scored += 1
            if self._scored < 2:
                return None, {}
        adder = column_adder() if self.takes_kernel else None
        return (adder, {}) if adder is not None else (None, self.dense_columns())

    @property
    def takes_kernel(self) -> bool:
        """Whether the compiled kernel may add this segment's columns: allowed, and its
        postings of the types the kernel was checked with (int32 or int64 rows, float32
        tf), aligned for them (a C array; the files align them: ``files.ALIGN``)."""
        rows, tf = self.rows, self.tf
        return (self.compiled and tf.dtype == np.float32 and rows.dtype in (np.int32, np.int64)
                and bool(rows.flags.aligned) and bool(tf.flags.aligned))

    def dense_columns(self) -> dict[int, np.ndarray]:
        """Column -> tf of every row (float32, 0 where the term is absent) for the terms in
        at least 1/:data:`DENSE_SHARE` of the rows, within :data:`DENSE_BUDGET` (made on
        the first call)."""
        if self._dense is not None:
            return self._dense
        with self._dense_lock:
            if self._dense is None:
                n = len(self.ids)
                df = np.diff(self.indptr)
                wide = np.flatnonzero(df * DENSE_SHARE >= max(n, 1))
                wide = wide[np.argsort(-df[wide], kind="stable")][:DENSE_BUDGET // max(4 * n, 1)]
                dense = {}
                for c in wide.tolist():
                    lo, hi = int(self.indptr[c]), int(self.indptr[c + 1])
                    column = np.zeros(n, dtype=np.float32)
                    column[self.rows[lo:hi]] = self.tf[lo:hi]
                    dense[c] = column
                self._dense = dense
        return self._dense

    def add_columns(self, acc: np.ndarray, columns: np.ndarray, factors: np.ndarray,
                    adder: ColumnAdder | None = None,
                    dense: dict[int, np.ndarray] | None = None,
                    part: np.ndarray | None = None) -> None:
        """``acc += f * tf`` of each column in turn with its float32 factor, as
        :meth:`scoring` said: all by the kernel when it is given, else one at a time
        (:meth:`add_column`)."""
        if adder is not None:
            adder(acc, self.indptr, self.rows, self.tf, columns, factors)
            return
        for c, f in zip(columns.tolist(), factors, strict=True):
            self.add_column(acc, c, f, dense, part)

    def add_column(self, acc: np.ndarray, c: int, f: np.float32,
                   dense: dict[int, np.ndarray] | None = None,
                   part: np.ndarray | None = None) -> None:
        """``acc += f * tf`` of column ``c`` over this segment's rows (float32: a product,
        then a sum, per row), without the kernel: by its dense form when there is one (a
        row without the term adds an exact 0), else by ``np.add.at``."""
        column = dense.get(c) if dense else None
        if column is not None:
            np.multiply(column, f, out=part)
            acc += part
        else:
            lo, hi = int(self.indptr[c]), int(self.indptr[c + 1])
            np.add.at(acc, self.rows[lo:hi], f * self.tf[lo:hi])

    def by_row(self) -> tuple[np.ndarray, np.ndarray]:
        """Where each row's postings are: ``(starts, positions)``, row ``r``'s postings
        being ``positions[starts[r]:starts[r + 1]]`` in column order (int64 starts, int32
        positions while they fit). Read from the main file, else derived once (a stable
        sort of the rows: a fraction of a second at 100k tasks)."""
        if self._by_row is None:
            rows = np.asarray(self.rows)
            starts = np.zeros(len(self.ids) + 1, dtype=np.int64)
            np.cumsum(np.bincount(rows, minlength=len(self.ids)), out=starts[1:])
            order = np.argsort(rows, kind="stable")
            self._by_row = (starts, order.astype(_position_type(len(rows))))
        return self._by_row

    def row_positions(self, row: int) -> np.ndarray | None:
        """The posting positions of one row, in column order (int64), from :meth:`by_row`;
        None when they do not check out (a damaged file: each must be a posting of
        ``row``)."""
        starts, order = self.by_row()
        if not 0 <= row < len(starts) - 1:
            return None
        lo, hi = int(starts[row]), int(starts[row + 1])
        if not 0 <= lo <= hi <= len(order):
            return None
        pos = np.asarray(order[lo:hi], dtype=np.int64)
        if len(pos) and (int(pos.min()) < 0 or int(pos.max()) >= len(self.rows)
                         or not bool(np.all(np.asarray(self.rows)[pos] == row))
                         or bool(np.any(np.diff(pos) <= 0))):  # column order, no repeat
            return None
        return pos

    def row_postings(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        """(columns, posting positions) of one row (from :meth:`by_row` when it is at hand,
        else a scan over all postings)."""
        pos = self.row_positions(row) if self._by_row is not None else None
        if pos is None:
            pos = np.flatnonzero(np.asarray(self.rows) == row)
        return np.searchsorted(self.indptr, pos, side="right") - 1, pos

    def as_counts(self) -> tuple[Any, list[str]]:
        """This segment's rows as (scipy CSR count matrix, vocabulary)."""
        from scipy import sparse

        m = sparse.csc_matrix((np.asarray(self.counts, np.float32),
                               np.asarray(self.rows, np.int32), self.indptr),
                              shape=(len(self.ids), len(self.vocab))).tocsr()
        m.sort_indices()
        return m, list(self.vocab)

    def merged(self, ids: np.ndarray, counts: Any, vocab: Sequence[str],
               remove: Iterable[int] = ()) -> _Segment:
        """This segment without ``remove`` and the ids of the new rows, plus the new rows
        (scipy CSR, one row per id, columns ``vocab``).

        A merge, not a rebuild: the stored postings are already sorted by (term, row) and
        stay so, the new ones are sorted and inserted."""
        ids = np.asarray(ids, dtype=np.int64)
        n_old = len(self.ids)
        gone = np.union1d(np.fromiter((int(i) for i in remove), dtype=np.int64), ids)
        # Rows: the kept old ones and the new ones, in ascending id order.
        keep = ~np.isin(self.ids, gone) if len(gone) else np.ones(n_old, dtype=bool)
        order = np.argsort(ids, kind="stable")
        ids = ids[order]
        row_ids = np.concatenate([self.ids[keep], ids])
        row_order = np.argsort(row_ids, kind="stable")
        row_ids = row_ids[row_order]
        position = np.empty(len(row_ids), dtype=np.int64)
        position[row_order] = np.arange(len(row_ids))
        old_row = np.full(n_old, -1, dtype=np.int64)
        old_row[np.flatnonzero(keep)] = position[: int(keep.sum())]
        new_row = np.empty(len(ids), dtype=np.int64)
        new_row[order] = position[int(keep.sum()):]  # new row j (as given) -> final row
        # Terms: the sorted union; old columns move up by the new terms sorted before them.
        known = [self.locate(t) for t in vocab]
        fresh = sorted({t for t, c in zip(vocab, known, strict=True) if c < 0})
        inserted = np.array([bisect.bisect_left(self.vocab, t) for t in fresh], dtype=np.int64)
        shift = np.searchsorted(inserted, np.arange(len(self.vocab)), side="right")
        old_col = np.arange(len(self.vocab), dtype=np.int64) + shift
        fresh_col = inserted + np.arange(len(fresh), dtype=np.int64)
        fresh_at = dict(zip(fresh, fresh_col.tolist(), strict=True))
        mapping = np.array([old_col[c] if c >= 0 else fresh_at[t]
                            for t, c in zip(vocab, known, strict=True)], dtype=np.int64)
        all_vocab = list(heapq.merge(self.vocab, fresh))  # both sorted, no term in both
        # Postings: old ones (kept rows, remapped: still sorted), new ones (sorted), merged.
        unmoved = bool(keep.all()) and bool(np.array_equal(old_row, np.arange(n_old)))
        if n_old == 0:
            # A build: scipy turns the rows into columns (rows stay sorted within each)
            # without the int64 keys of a merge, at a fraction of the memory.
            rows, all_counts, df = _by_column(counts, mapping, order, len(all_vocab))
        else:
            lengths = np.diff(counts.indptr)
            new_cols = mapping[counts.indices] if counts.nnz else np.zeros(0, np.int64)
            new_rows = np.repeat(new_row, lengths)
            new_count = np.asarray(counts.data, dtype=np.float32)
            if unmoved and 64 * len(new_cols) < len(self.rows):
                # A small write that moves no stored row (new ids after the old ones):
                # insert the new postings where they belong (a search per new posting:
                # for a large segment, not for a delta a few times the write's size).
                rows, all_counts, df = self._inserted(old_col, new_cols, new_rows, new_count,
                                                      len(all_vocab))
            else:
                old_cols = np.repeat(old_col, np.diff(self.indptr))
                old_rows = old_row[self.rows]
                alive = old_rows >= 0
                width = max(len(row_ids), 1)
                old_key = old_cols[alive] * width + old_rows[alive]
                old_count = np.asarray(self.counts, dtype=np.float32)[alive]
                del old_cols, old_rows, alive
                new_key = new_cols * width + new_rows
                by_key = np.argsort(new_key, kind="stable")
                new_key, new_count = new_key[by_key], new_count[by_key]
                where = np.searchsorted(old_key, new_key)
                keys = np.insert(old_key, where, new_key)
                all_counts = np.insert(old_count, where, new_count)
                del old_key, old_count
                df = np.bincount(keys // width, minlength=len(all_vocab))
                rows = (keys % width).astype(np.int32)
                del keys
        # Terms no task has any more are dropped, so the vocabulary does not only grow.
        used = df > 0
        if not bool(used.all()):
            all_vocab = [t for t, u in zip(all_vocab, used.tolist(), strict=True) if u]
            df = df[used]
        indptr = np.concatenate([[0], np.cumsum(df)]).astype(np.int64)
        return _Segment(row_ids, all_vocab, indptr, rows.astype(np.int32, copy=False),
                        all_counts.astype(np.float32, copy=False))

    def _inserted(self, old_col: np.ndarray, new_cols: np.ndarray, new_rows: np.ndarray,
                  new_count: np.ndarray, n_terms: int
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The stored postings with a few new ones inserted in (term, row) order, when no
        stored row moved: ``(rows, counts, postings per term)``."""
        order = np.lexsort((new_rows, new_cols))
        new_cols, new_rows, new_count = new_cols[order], new_rows[order], new_count[order]
        # Where each merged column's stored segment starts in the old arrays.
        segment = np.searchsorted(old_col, new_cols)  # the old column at or after it
        is_old = (segment < len(old_col)) & (old_col[np.minimum(segment, len(old_col) - 1)]
                                             == new_cols) if len(old_col) else \
            np.zeros(len(new_cols), bool)
        starts = self.indptr[segment]
        where = starts.copy()
        for j in np.flatnonzero(is_old).tolist():
            lo, hi = int(starts[j]), int(self.indptr[segment[j] + 1])
            where[j] = lo + int(np.searchsorted(self.rows[lo:hi], new_rows[j]))
        rows = np.insert(np.asarray(self.rows, dtype=np.int32), where,
                         new_rows.astype(np.int32))
        counts = np.insert(np.asarray(self.counts, dtype=np.float32), where, new_count)
        df = np.zeros(n_terms, dtype=np.int64)
        df[old_col] = np.diff(self.indptr)
        df += np.bincount(new_cols, minlength=n_terms)
        return rows, counts, df


class _GlobalVocabulary(Sequence[str]):
    """The sorted terms of a delta-backed index: each from its main or its delta segment."""

    def __init__(self, main: Sequence[str], delta: Sequence[str], g_main: np.ndarray,
                 g_delta: np.ndarray) -> None:
        self._main, self._delta = main, delta
        self._g_main, self._g_delta = g_main, g_delta

    def __len__(self) -> int:
        return len(self._g_main)

    def __getitem__(self, i):  # type: ignore[override]
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        if i < 0:
            i += len(self)
        if not 0 <= i < len(self):
            raise IndexError(i)
        c = int(self._g_main[i])
        return self._main[c] if c >= 0 else self._delta[int(self._g_delta[i])]

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Sequence) or isinstance(other, str | bytes):
            return NotImplemented
        return len(self) == len(other) and list(self) == list(other)

    __hash__ = None  # type: ignore[assignment]


@dataclass
class _View:
    """What a :class:`LexicalIndex` derives from its segments: the rows (ascending ids) and
    their norms, the global columns (sorted live terms) with their idf, and where each
    row and column lives. ``None`` mappings: the index is its main segment alone."""

    ids: np.ndarray  # int64 (n,)
    idf: np.ndarray  # float64 (G,)
    idf32: np.ndarray  # float32 (G,)
    norm: np.ndarray  # float64 (n,), 1 where a row has no term
    postings: int
    df_dead: np.ndarray | None = None  # int64 (main terms,): postings of tombstoned rows
    g_main: np.ndarray | None = None  # (G,) global column -> main column or -1
    g_delta: np.ndarray | None = None  # (G,) global column -> delta column or -1
    gcol_main: np.ndarray | None = None  # (main terms,) -> global column or -1 (unused)
    gcol_delta: np.ndarray | None = None  # (delta terms,) -> global column
    main_rows: np.ndarray | None = None  # the live main rows
    main_pos: np.ndarray | None = None  # their positions among all rows
    delta_pos: np.ndarray | None = None  # the delta rows' positions among all rows


def _row_norms(rows: np.ndarray, tf: np.ndarray, idf32_of_posting: np.ndarray, n: int
               ) -> np.ndarray:
    """``sqrt(sum over a row's postings of (tf * idf)^2)``, with the products in float32 and
    the sum in float64 in posting (term) order: the same arithmetic whichever segment a
    row lives in, so that equal rows get equal norms."""
    w = np.multiply(tf, idf32_of_posting, dtype=np.float32)
    w2 = w.astype(np.float64)
    del w
    w2 *= w2
    return np.sqrt(np.bincount(rows, weights=w2, minlength=n))


def _held(sorted_ids: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Which of ``ids`` are in the ascending array ``sorted_ids``."""
    at = np.minimum(np.searchsorted(sorted_ids, ids), max(len(sorted_ids) - 1, 0))
    return (sorted_ids[at] == ids) if len(sorted_ids) else np.zeros(len(ids), bool)
