"""The lexical index: TF-IDF over every text field of every stored task, derived from the store.

Each task's weighted term counts (:mod:`taskkb.fields`) become one row. Weighting is
scikit-learn's ``TfidfTransformer`` definition (sublinear tf ``1 + ln tf``, smooth idf
``ln((1 + n) / (1 + df)) + 1``, rows l2-normalised) over the whole knowledge base, computed
here with numpy (the tests check it against scikit-learn itself and an independent numpy
TF-IDF); the score of a task for a query is the cosine of the two TF-IDF vectors. Why
TF-IDF rather than BM25 (bm25s), and how it scales, is in docs/methods.md.

The index is derived data, like the FAISS index (:mod:`taskkb.index`): per profile, a main
file and a small delta file beside it (:func:`delta_path`), each written atomically, whose
heads name the store revision the index reflects. Both are stored by column (term ->
postings, with raw counts and tf); the delta holds the rows written since the main file was
made and the ids of the main rows they replaced or removed (tombstones). The weights are not
stored: idf and row norms are derived from all live rows, so a catch-up after a few writes
merges them into the delta and writes that small file, and answers are exactly those of an
index built from scratch. A delta larger than :data:`FOLD_FRACTION` of the main segment is
folded into a new main file. A query touches only its own terms' postings. Answering needs
numpy only (the main file is memory-mapped); ``scipy`` is used to build and merge.
"""

from __future__ import annotations

import bisect
import heapq
import json
import mmap
import os
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from taskkb.fields import FIELDS_VERSION
from taskkb.index import _atomic_write

MANIFEST_VERSION = 3  # 3: raw counts and tf by segment, a delta file beside the main one
_MAGIC = b"TASKKB-LEXICAL-3\n"


@dataclass(frozen=True)
class LexicalManifest:
    """What a lexical index file holds, checked against the store on open."""

    revision: int
    count: int
    terms: int
    postings: int
    fields_version: int = FIELDS_VERSION
    version: int = MANIFEST_VERSION


@dataclass(frozen=True)
class QueryVector:
    """A query's TF-IDF vector: term columns (sorted) and their weights (unit norm).

    ``unknown`` counts the query's terms that no stored task has.
    """

    columns: np.ndarray  # int64
    weights: np.ndarray  # float64
    unknown: int = 0

    @property
    def empty(self) -> bool:
        """True when no term of the query is in the index."""
        return len(self.columns) == 0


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

    def row_postings(self, row: int) -> tuple[np.ndarray, np.ndarray]:
        """(columns, posting positions) of one row: a scan over all postings."""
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


class LexicalIndex:
    """TF-IDF rows of task ids, stored by term (CSC) as raw counts and tf: a main segment,
    and a small delta segment beside it (the rows written since the main one was made, and
    the ids of the main rows those replaced or removed: tombstones). Weights are derived
    from the counts with the df of all live rows, so that an index backed by a delta answers
    exactly as one built from scratch (``tests/test_lexical_delta.py``)."""

    def __init__(self, main: _Segment, delta: _Segment | None = None,
                 dead: np.ndarray | None = None, revision: int = 0, *,
                 delta_main: np.ndarray | None = None) -> None:
        self.main = main
        self.delta = delta if delta is not None else _Segment.empty()
        self.dead = dead if dead is not None else np.zeros(0, np.int64)  # main ids, sorted
        # Each delta term's column in the main segment, or -(insertion point) - 1.
        self.delta_main = (delta_main if delta_main is not None
                           else np.zeros(len(self.delta.vocab), np.int64))
        self.revision = revision
        self._view_cache: _View | None = None
        self._columns: dict[str, int] | None = None
        self._folded: LexicalIndex | None = None

    @property
    def alone(self) -> bool:
        """True when the main segment is the whole index (no delta, no tombstone)."""
        return len(self.delta.ids) == 0 and len(self.dead) == 0

    # -- building ------------------------------------------------------------------------

    @classmethod
    def empty(cls, revision: int = 0) -> LexicalIndex:
        """An index of no tasks."""
        return cls(_Segment.empty(), revision=revision)

    @classmethod
    def build(cls, docs: Iterable[tuple[int, Mapping[str, float]]], revision: int = 0
              ) -> LexicalIndex:
        """An index of ``(task id, term counts)`` pairs."""
        return cls.empty(revision).updated(docs, remove=())

    def updated(self, docs: Iterable[tuple[int, Mapping[str, float]]],
                remove: Iterable[int] = (), revision: int | None = None, *,
                fold: bool | None = None) -> LexicalIndex:
        """A new index: this one without ``remove`` (and without the ids of ``docs``), plus
        ``docs`` (see :meth:`updated_counts`)."""
        docs = list(docs)
        counts, vocab = term_matrix([terms for _, terms in docs])
        ids = np.array([i for i, _ in docs], dtype=np.int64)
        return self.updated_counts(ids, counts, vocab, remove, revision, fold=fold)

    def updated_counts(self, ids: np.ndarray, counts: Any, vocab: Sequence[str],
                       remove: Iterable[int] = (), revision: int | None = None, *,
                       fold: bool | None = None) -> LexicalIndex:
        """:meth:`updated` with the new rows given as a count matrix (scipy CSR, one row per
        id, columns ``vocab``).

        The new rows go to the delta segment (merged with it: a cost of the delta's size)
        and the main rows they replace or that ``remove`` names become tombstones; the
        main segment is left as it is. When the delta passes :data:`FOLD_FRACTION` of the
        main rows (or ``fold`` is true) the two are merged into a new main segment. Either
        way the idf and the row norms are derived again (one pass over the postings:
        every weight depends on the number of tasks)."""
        ids = np.asarray(ids, dtype=np.int64)
        removed = np.fromiter((int(i) for i in remove), dtype=np.int64)
        gone = np.union1d(removed, ids)
        revision = self.revision if revision is None else revision
        main, delta = self.main, self.delta
        dead = np.union1d(self.dead, gone[_held(main.ids, gone)]) if len(gone) \
            else self.dead
        if fold is None:
            fold = len(delta.ids) + len(ids) + len(dead) > FOLD_FRACTION * len(main.ids)
        if fold and not len(delta.ids):  # a build, or a fold of the new rows alone
            new_main = main.merged(ids, counts, vocab, remove=dead)
        elif fold:
            joined = delta.merged(ids, counts, vocab, remove=gone)
            rows, terms = joined.as_counts()
            new_main = main.merged(joined.ids, rows, terms, remove=dead)
        if fold:
            new_main.revision = revision
            out = LexicalIndex(new_main, revision=revision)
        else:
            new_delta = delta.merged(ids, counts, vocab, remove=gone)
            old = dict(zip(delta.vocab, self.delta_main.tolist(), strict=True))
            at = np.array([old[t] if t in old else main.locate(t) for t in new_delta.vocab],
                          dtype=np.int64)
            out = LexicalIndex(main, new_delta, dead, revision, delta_main=at)
        out._view  # noqa: B018  (derived now: the writer pays, not the first reader)
        return out

    def folded(self) -> LexicalIndex:
        """This index with its delta merged into the main segment (in memory)."""
        if self.alone:
            return self
        if self._folded is None:
            self._folded = self.updated_counts(np.zeros(0, np.int64),
                                               _empty_counts(), [], revision=self.revision,
                                               fold=True)
        return self._folded

    # -- what is derived -----------------------------------------------------------------

    @property
    def _view(self) -> _View:
        if self._view_cache is None:
            self._view_cache = self._derive()
        return self._view_cache

    def _derive(self, norm: np.ndarray | None = None, df_dead: np.ndarray | None = None
                ) -> _View:
        """The global rows, columns, idf and norms (``norm``/``df_dead``: as saved)."""
        m, d = self.main, self.delta
        df_main = np.diff(m.indptr)
        if self.alone:
            n = len(m.ids)
            idf = np.log((1.0 + n) / (1.0 + df_main.astype(np.float64))) + 1.0
            idf32 = idf.astype(np.float32)
            if norm is None:
                norm = m.norm
            if norm is None:
                norm = _row_norms(np.asarray(m.rows), m.tf, np.repeat(idf32, df_main), n)
                m.norm = norm
            return _View(m.ids, idf, idf32, np.where(norm > 0, norm, 1.0), len(m.rows))
        # Rows: the live main ones and the delta's, in ascending id order.
        alive = ~np.isin(m.ids, self.dead) if len(self.dead) else np.ones(len(m.ids), bool)
        main_rows = np.flatnonzero(alive)
        live_ids = m.ids[main_rows]
        n = len(live_ids) + len(d.ids)
        if not len(d.ids) or not len(live_ids) or d.ids[0] > live_ids[-1]:
            ids = np.concatenate([live_ids, d.ids])
            main_pos = np.arange(len(live_ids), dtype=np.int64)
            delta_pos = np.arange(len(live_ids), n, dtype=np.int64)
        else:
            both = np.concatenate([live_ids, d.ids])
            order = np.argsort(both, kind="stable")
            ids = both[order]
            pos = np.empty(n, dtype=np.int64)
            pos[order] = np.arange(n)
            main_pos, delta_pos = pos[: len(live_ids)], pos[len(live_ids):]
        # Terms: main terms with a live posting, and the delta's terms the main lacks,
        # merged in sorted order by where each delta-only term would go in the main.
        if df_dead is None:
            if len(self.dead):
                dead_posting = ~alive[np.asarray(m.rows)]
                cum = np.concatenate([[0], np.cumsum(dead_posting, dtype=np.int64)])
                df_dead = cum[m.indptr[1:]] - cum[m.indptr[:-1]]
            else:
                df_dead = np.zeros(len(df_main), np.int64)
        df_live = df_main - df_dead
        df_delta = np.diff(d.indptr)
        shared = self.delta_main >= 0
        df_live[self.delta_main[shared]] += df_delta[shared]
        live = df_live > 0
        only = np.flatnonzero(~shared)  # delta columns, in term order
        ins = -self.delta_main[only] - 1  # where each would go among the main terms
        rank = np.cumsum(live) - 1
        cum_live = np.concatenate([[0], np.cumsum(live)])
        gcol_main = np.where(live, rank + np.searchsorted(ins, np.arange(len(live)),
                                                          side="right"), -1)
        gcol_only = cum_live[ins] + np.arange(len(only))
        g = int(live.sum()) + len(only)
        gcol_delta = np.empty(len(d.vocab), dtype=np.int64)
        gcol_delta[shared] = gcol_main[self.delta_main[shared]]
        gcol_delta[only] = gcol_only
        g_main = np.full(g, -1, dtype=np.int64)
        g_main[gcol_main[live]] = np.flatnonzero(live)
        g_delta = np.full(g, -1, dtype=np.int64)
        g_delta[gcol_delta] = np.arange(len(d.vocab))
        df = np.zeros(g, dtype=np.int64)
        df[gcol_main[live]] = df_live[live]
        df[gcol_only] = df_delta[only]
        idf = np.log((1.0 + n) / (1.0 + df.astype(np.float64))) + 1.0
        idf32 = idf.astype(np.float32)
        if norm is None:
            # A term whose main postings are all tombstoned has no global column: its
            # postings are in dead rows only, whose norms are not used.
            main_idf = idf32[np.where(gcol_main >= 0, gcol_main, 0)] if g else \
                np.zeros(len(gcol_main), np.float32)
            main_norm = _row_norms(np.asarray(m.rows), m.tf, np.repeat(main_idf, df_main),
                                   len(m.ids))
            delta_norm = _row_norms(d.rows, d.tf, np.repeat(idf32[gcol_delta], df_delta),
                                    len(d.ids))
            norm = np.empty(n, dtype=np.float64)
            norm[main_pos] = main_norm[main_rows]
            norm[delta_pos] = delta_norm
        return _View(ids, idf, idf32, np.where(norm > 0, norm, 1.0), int(df.sum()),
                     df_dead, g_main, g_delta, gcol_main, gcol_delta, main_rows, main_pos,
                     delta_pos)

    # -- reading -------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self._view.ids)

    def __contains__(self, task_id: object) -> bool:
        if not isinstance(task_id, int | np.integer):
            return False
        ids = self.ids
        at = int(np.searchsorted(ids, task_id))
        return at < len(ids) and int(ids[at]) == task_id

    @property
    def ids(self) -> np.ndarray:
        """int64 (n,), ascending: row -> task id."""
        return self._view.ids

    @property
    def vocab(self) -> Sequence[str]:
        """Column -> term, sorted: the terms some task has."""
        v = self._view
        if v.g_main is None:
            return self.main.vocab
        assert v.g_delta is not None
        return _GlobalVocabulary(self.main.vocab, self.delta.vocab, v.g_main, v.g_delta)

    @property
    def idf(self) -> np.ndarray:
        """float64 (terms,): the idf of each column."""
        return self._view.idf

    @property
    def norms(self) -> np.ndarray:
        """float64 (n,): the norm of each row's tf-idf vector (1 for a row of no term)."""
        return self._view.norm

    # The matrix as one CSC (columns of :attr:`vocab`, rows of :attr:`ids`): for the
    # experiments and tests; a delta-backed index folds itself in memory to give it.

    @property
    def indptr(self) -> np.ndarray:
        """int64 (terms + 1,)."""
        return self.folded().main.indptr

    @property
    def rows(self) -> np.ndarray:
        """int32 (postings,), ascending within a column."""
        return self.folded().main.rows

    @property
    def counts(self) -> np.ndarray:
        """float32 (postings,): weighted term counts."""
        return self.folded().main.counts

    @property
    def weights(self) -> np.ndarray:
        """float32 (postings,): TF-IDF weights, rows of unit norm."""
        f = self.folded()
        if f is not self:
            return f.weights
        cached = self.__dict__.get("_weights")
        if cached is None:
            v, m = self._view, self.main
            w = np.multiply(m.tf, np.repeat(v.idf32, np.diff(m.indptr)), dtype=np.float32)
            cached = (w / v.norm[np.asarray(m.rows)]).astype(np.float32)
            self.__dict__["_weights"] = cached
        return cached

    @property
    def columns(self) -> dict[str, int]:
        """Term -> column."""
        if self._columns is None:
            self._columns = {t: i for i, t in enumerate(self.vocab)}
        return self._columns

    @property
    def postings(self) -> int:
        """Number of stored (task, term) pairs."""
        return self._view.postings

    def column_of(self, term: str) -> int | None:
        """The column of a term, or None (the vocabularies are sorted: no dict to build;
        the terms looked up are remembered, since the queries of a server share most)."""
        v = self._view
        c = self.main.locate(term)
        if v.gcol_main is None:
            return c if c >= 0 else None
        if c >= 0 and int(v.gcol_main[c]) >= 0:
            return int(v.gcol_main[c])
        if len(self.delta.vocab):
            at = self.delta.locate(term)
            if at >= 0:
                assert v.gcol_delta is not None
                return int(v.gcol_delta[at])
        return None

    def query(self, terms: Mapping[str, float]) -> QueryVector:
        """The TF-IDF vector of a query's term counts, as the index weighs its rows
        (sublinear tf, this index's idf, unit norm; unknown terms dropped)."""
        cols, tfs, unknown = [], [], 0
        for term, count in terms.items():
            col = self.column_of(term)
            if col is None:
                unknown += 1
            elif count > 0:
                cols.append(col)
                tfs.append(count)
        if not cols:
            return QueryVector(np.zeros(0, np.int64), np.zeros(0), unknown)
        c = np.array(cols, dtype=np.int64)
        w = (1.0 + np.log(np.array(tfs, dtype=np.float64))) * self.idf[c]
        order = np.argsort(c)
        c, w = c[order], w[order]
        return QueryVector(c, w / float(np.linalg.norm(w)), unknown)

    def scores(self, q: QueryVector) -> np.ndarray:
        """The cosine of every row with the query, ``(n,)`` in row order: the query's
        terms' postings, one column at a time (a row occurs once in a column), in each
        segment; each row's sum is made in the same (term) order whichever segment holds
        it, then divided by its norm."""
        v, m, d = self._view, self.main, self.delta
        acc = np.zeros(len(m.ids), dtype=np.float32)
        acc_d = np.zeros(len(d.ids), dtype=np.float32)
        indptr, rows, tf = m.indptr, m.rows, m.tf
        for col, w in zip(q.columns.tolist(), q.weights.tolist(), strict=True):
            f = np.float32(w * v.idf[col])
            c = col if v.g_main is None else int(v.g_main[col])
            if c >= 0:
                lo, hi = int(indptr[c]), int(indptr[c + 1])
                acc[rows[lo:hi]] += f * tf[lo:hi]
            if v.g_delta is not None:
                c = int(v.g_delta[col])
                if c >= 0:
                    lo, hi = int(d.indptr[c]), int(d.indptr[c + 1])
                    acc_d[d.rows[lo:hi]] += f * d.tf[lo:hi]
        if v.main_pos is None:
            out = acc.astype(np.float64)
        else:
            out = np.zeros(len(v.ids), dtype=np.float64)
            out[v.main_pos] = acc[v.main_rows]
            out[v.delta_pos] = acc_d
        out /= v.norm
        return out

    def search(self, q: QueryVector, k: int, *, exclude: Iterable[int] = (),
               allow: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` best task ids and their cosines, best first (ties: lower id first);
        tasks with no shared term are not answers."""
        return self.top(self.scores(q), k, exclude=exclude, allow=allow)

    def top(self, s: np.ndarray, k: int, *, exclude: Iterable[int] = (),
            allow: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`search` over scores already computed (``scores(q)``)."""
        ids = self.ids
        mask = s > 0
        banned = np.fromiter((int(i) for i in exclude), dtype=np.int64)
        if len(banned):
            mask &= ~np.isin(ids, banned)
        if allow is not None:
            mask &= np.isin(ids, allow)
        rows = np.flatnonzero(mask)
        if len(rows) > k:
            # Every row that scores at least the k-th best, so that ties at the cut are
            # broken by id like the others.
            kth = -np.partition(-s[rows], k - 1)[k - 1]
            rows = rows[s[rows] >= kth]
        rows = rows[np.lexsort((ids[rows], -s[rows]))][:k]
        return ids[rows], s[rows]

    def rank_of(self, q: QueryVector, task_ids: Sequence[int], *, exclude: Iterable[int] = (),
                allow: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The cosine of some tasks with the query and their ranks among all tasks (or those
        of ``allow``) but ``exclude`` (1 = best; a task not in the index gets score 0 and
        rank 0)."""
        ids = self.ids
        s = self.scores(q)
        banned = np.fromiter((int(i) for i in exclude), dtype=np.int64)
        if len(banned):
            s = np.where(np.isin(ids, banned), -np.inf, s)
        if allow is not None:
            s = np.where(np.isin(ids, allow), s, -np.inf)
        out_s = np.zeros(len(task_ids))
        out_r = np.zeros(len(task_ids), dtype=np.int64)
        for j, tid in enumerate(task_ids):
            at = int(np.searchsorted(ids, tid))
            if at < len(ids) and int(ids[at]) == tid:
                out_s[j] = s[at]
                out_r[j] = 1 + int(np.sum(s > s[at]))
        return out_s, out_r

    def _row(self, task_id: int) -> tuple[np.ndarray, np.ndarray, float] | None:
        """One task's (global columns, tf of each, row norm), or None when not held (a
        scan over a segment's postings: for explanations, not hot loops)."""
        v = self._view
        ids = v.ids
        at = int(np.searchsorted(ids, task_id))
        if at >= len(ids) or int(ids[at]) != task_id:
            return None
        d = self.delta
        r = int(np.searchsorted(d.ids, task_id))
        if r < len(d.ids) and int(d.ids[r]) == task_id:
            assert v.gcol_delta is not None
            cols, pos = d.row_postings(r)
            return v.gcol_delta[cols], d.tf[pos], float(v.norm[at])
        r = int(np.searchsorted(self.main.ids, task_id))
        cols, pos = self.main.row_postings(r)
        if v.gcol_main is not None:
            cols = v.gcol_main[cols]
        return cols, self.main.tf[pos], float(v.norm[at])

    def row_terms(self, task_id: int) -> dict[int, float]:
        """Column -> TF-IDF weight of one task's row (a scan over all postings: for
        explanations, not hot loops)."""
        row = self._row(task_id)
        if row is None:
            return {}
        cols, tf, norm = row
        w = np.multiply(tf, self._view.idf32[cols], dtype=np.float32) / norm
        return {int(c): float(np.float32(x)) for c, x in zip(cols, w, strict=True)}

    def row_vector(self, task_id: int) -> QueryVector:
        """A stored task's own TF-IDF vector (as a query)."""
        terms = self.row_terms(task_id)
        cols = np.array(sorted(terms), dtype=np.int64)
        return QueryVector(cols, np.array([terms[c] for c in cols.tolist()]))

    def shared_terms(self, q: QueryVector, task_id: int, top: int = 8
                     ) -> list[tuple[str, float]]:
        """The terms query and task share, by their part of the cosine, largest first."""
        row = self._row(task_id)
        if row is None:
            return []
        cols, tf, norm = row
        own = dict(zip(cols.tolist(), tf.tolist(), strict=True))
        vocab, idf = self.vocab, self._view.idf
        out = []
        for col, qw in zip(q.columns.tolist(), q.weights.tolist(), strict=True):
            if col in own:
                part = float(np.float32(qw * idf[col]) * np.float32(own[col])) / norm
                out.append((vocab[col], part))
        out.sort(key=lambda x: -x[1])
        return out[:top]

    # -- files ---------------------------------------------------------------------------

    def manifest(self) -> LexicalManifest:
        """This index's manifest."""
        return LexicalManifest(self.revision, len(self), len(self._view.idf), self.postings)

    def save(self, path: Path) -> None:
        """The main segment (unless ``path`` already holds it) and the delta beside it
        (:func:`delta_path`), each written atomically. The delta names the main file's
        content it applies to: a main file folded or rebuilt since (by this process or
        another) makes an old delta file inert, so no order of crashes pairs the two
        wrongly."""
        path.parent.mkdir(parents=True, exist_ok=True)
        main = self.main
        on_disk = _generation_of(path)
        if on_disk != main.generation:
            if on_disk is not None and not self.alone:
                # Another process's main file (folded or rebuilt since this one was read),
                # with its delta: a consistent pair at its revision, which a reader catches
                # up from. Not replaced by a whole main file for a small change (two
                # servers would write their main files in turn).
                return
            _save_main(path, main, self.revision if self.alone else main.revision,
                       self._view.norm if self.alone else None)
        extra = delta_path(path)
        if self.alone and _revision_of(path) == self.revision:
            extra.unlink(missing_ok=True)
            return
        _save_delta(extra, self)

    @classmethod
    def load(cls, path: Path) -> LexicalIndex:
        """Read a main file written by :meth:`save`, and its delta file when there is one
        for it; ValueError when anything is off in the main file (an unreadable delta, or
        one for another main file, is left out: the index is then at the main file's
        revision, and catching up from there is right). The main file is mapped, not read:
        a query touches only its terms' postings."""
        main, norm = _load_main(path)
        extra = delta_path(path)
        if extra.exists():
            try:
                found = _load_delta(extra, main)
            except ValueError:
                found = None
            if found is not None:
                return found
        index = cls(main, revision=main.revision)
        index._view_cache = index._derive(norm=norm)
        main.norm = norm
        return index


FOLD_FRACTION = 0.1
"""A delta segment with more rows (new ones and tombstones) than this fraction of the main
segment's is merged into it."""

DELTA_SUFFIX = ".delta"
_DELTA_MAGIC = b"TASKKB-LEXDELT-1\n"


def delta_path(path: Path) -> Path:
    """The delta file beside a lexical index file."""
    return path.with_name(path.name + DELTA_SUFFIX)


def _empty_counts() -> Any:
    from scipy import sparse

    return sparse.csr_matrix((0, 0), dtype=np.float32)


def _vocab_blob(vocab: Sequence[str]) -> tuple[bytes, np.ndarray]:
    """The terms' UTF-8 bytes one after another, and where each starts (term i is
    ``blob[offsets[i]:offsets[i + 1]]``)."""
    if isinstance(vocab, list) and vocab:
        # One join and one encode, the boundaries found by numpy (when no term holds the
        # separator, as none of the analysed terms does).
        joined = "\n".join(vocab)
        if joined.count("\n") == len(vocab) - 1:
            raw = joined.encode("utf-8")
            cuts = np.flatnonzero(np.frombuffer(raw, dtype=np.uint8) == 10)
            offsets = np.empty(len(vocab) + 1, dtype="<i8")
            offsets[0] = 0
            offsets[1:-1] = cuts - np.arange(len(cuts))
            offsets[-1] = len(raw) - len(cuts)
            return raw.replace(b"\n", b""), offsets
    terms = [t.encode("utf-8") for t in vocab]
    offsets = np.zeros(len(terms) + 1, dtype="<i8")
    offsets[1:] = np.cumsum(np.fromiter((len(t) for t in terms), dtype=np.int64,
                                        count=len(terms)))
    return b"".join(terms), offsets


def _write(path: Path, magic: bytes, head: dict[str, Any], blob: bytes,
           arrays: Sequence[tuple[Any, str]]) -> None:
    """Magic, head (JSON), vocabulary bytes and arrays as one file, written atomically."""
    arrays = [np.asarray(a, dtype=t) for a, t in arrays]
    head = {**head, "vocab_bytes": len(blob), "lengths": [len(a) for a in arrays]}
    raw = json.dumps(head).encode()
    parts = [magic, np.array([len(raw)], dtype="<i8").tobytes(), raw, blob]
    # The arrays are written as they are (views, not copies: little-endian already on
    # the machines this runs on, else converted above).
    _atomic_write(path, [*parts, *(memoryview(np.ascontiguousarray(a)).cast("B")
                                   for a in arrays)])


def _read(path: Path, magic: bytes, dtypes: Sequence[str]
          ) -> tuple[dict[str, Any], memoryview, list[np.ndarray]]:
    """What :func:`_write` wrote (the file mapped); ValueError when anything is off."""
    try:
        with open(path, "rb") as fh:
            size = os.fstat(fh.fileno()).st_size
            raw = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
        if not raw[: len(magic)] == magic:
            raise ValueError("not a taskkb lexical index file")
        at = len(magic)
        (head_len,) = np.frombuffer(raw[at : at + 8], dtype="<i8")
        at += 8
        head = json.loads(raw[at : at + int(head_len)])
        at += int(head_len)
        vocab_bytes = int(head["vocab_bytes"])
        if vocab_bytes < 0 or at + vocab_bytes > len(raw):
            raise ValueError("truncated")
        blob = memoryview(raw)[at : at + vocab_bytes]
        at += vocab_bytes
        arrays = []
        for dtype, n in zip(dtypes, head["lengths"], strict=True):
            size = np.dtype(dtype).itemsize * int(n)
            if int(n) < 0 or at + size > len(raw):
                raise ValueError("truncated")
            arrays.append(np.frombuffer(raw, dtype=dtype, count=int(n), offset=at))
            at += size
        bytes(blob).decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"lexical index {path}: vocabulary is not UTF-8") from None
    except (OSError, ValueError, TypeError, KeyError, AttributeError) as exc:
        raise ValueError(f"unreadable lexical index {path}: {exc}") from None
    return head, blob, arrays


def _segment_ok(ids: np.ndarray, indptr: np.ndarray, rows: np.ndarray, counts: np.ndarray,
                offsets: np.ndarray, vocab_bytes: int, small: bool = False) -> bool:
    """Cheap checks of everything a query indexes with, so that a damaged file is rebuilt
    rather than answered from (or crashed on); ``small``: a delta's, whose counts are
    checked too (a main file's are not read by a query)."""
    return not (
        (len(offsets) == 0 or int(offsets[0]) != 0 or int(offsets[-1]) != vocab_bytes)
        or (len(offsets) > 1 and bool(np.any(np.diff(offsets) < 0)))
        or len(indptr) != len(offsets) or int(indptr[0]) != 0
        or (len(indptr) > 1 and bool(np.any(np.diff(indptr) <= 0)))
        or int(indptr[-1]) != len(rows) or len(counts) != len(rows)
        or (len(ids) > 1 and bool(np.any(np.diff(ids) <= 0)))
        or (len(rows) and (int(rows.min()) < 0 or int(rows.max()) >= len(ids)))
        or (small and len(counts) and not bool(np.all(counts > 0))))


_MAIN_TYPES = ("<i8", "<i8", "<i4", "<f4", "<f4", "<f8", "<i8")  # ids indptr rows counts tf
                                                                 # norm offsets


def _save_main(path: Path, main: _Segment, revision: int, norm: np.ndarray | None) -> None:
    blob, offsets = _vocab_blob(main.vocab)
    manifest = LexicalManifest(revision, len(main.ids), len(main.vocab), main.postings)
    _write(path, _MAGIC, {"manifest": asdict(manifest), "generation": main.generation},
           blob, [(main.ids, "<i8"), (main.indptr, "<i8"), (main.rows, "<i4"),
                  (main.counts, "<f4"), (main.tf, "<f4"),
                  (norm if norm is not None else np.zeros(0), "<f8"), (offsets, "<i8")])
    main.revision = revision


def _load_main(path: Path) -> tuple[_Segment, np.ndarray | None]:
    head, blob, arrays = _read(path, _MAGIC, _MAIN_TYPES)
    ids, indptr, rows, counts, tf, norm, offsets = arrays
    try:
        manifest = LexicalManifest(**head["manifest"])
        generation = str(head["generation"])
    except (TypeError, KeyError):
        raise ValueError(f"unreadable lexical index {path}: no manifest") from None
    if (manifest.fields_version != FIELDS_VERSION or manifest.version != MANIFEST_VERSION
            or not _segment_ok(ids, indptr, rows, counts, offsets, len(blob))
            or len(ids) != manifest.count or len(offsets) != manifest.terms + 1
            or len(rows) != manifest.postings or len(tf) != len(rows)
            or len(norm) not in (0, len(ids))):
        raise ValueError(f"lexical index {path}: inconsistent ({manifest})")
    # rows, counts and tf stay views of the mapped file: a query reads only its terms'
    # postings from disk.
    main = _Segment(ids.astype(np.int64), Vocabulary(blob, offsets), indptr.astype(np.int64),
                    rows, counts, tf, generation=generation, revision=manifest.revision)
    return main, (norm if len(norm) else None)


_DELTA_TYPES = ("<i8", "<i8", "<i8", "<i4", "<f4", "<i8", "<f8", "<i8", "<i8", "<i8")
# dead, ids, indptr, rows, counts, delta_main, norm, dead df (columns, values), offsets


def _save_delta(path: Path, index: LexicalIndex) -> None:
    d, v = index.delta, index._view
    blob, offsets = _vocab_blob(d.vocab)
    df_dead = v.df_dead if v.df_dead is not None else np.zeros(0, np.int64)
    dead_cols = np.flatnonzero(df_dead)
    head = {"version": MANIFEST_VERSION, "fields_version": FIELDS_VERSION,
            "base": index.main.generation, "revision": index.revision, "count": len(index),
            "postings": index.postings}
    _write(path, _DELTA_MAGIC, head, blob,
           [(index.dead, "<i8"), (d.ids, "<i8"), (d.indptr, "<i8"), (d.rows, "<i4"),
            (d.counts, "<f4"), (index.delta_main, "<i8"), (v.norm, "<f8"),
            (dead_cols, "<i8"), (df_dead[dead_cols], "<i8"), (offsets, "<i8")])


def _load_delta(path: Path, main: _Segment) -> LexicalIndex | None:
    """The index a delta file makes of ``main``; None when it belongs to another main file;
    ValueError when it is damaged."""
    head, blob, arrays = _read(path, _DELTA_MAGIC, _DELTA_TYPES)
    try:
        if head["base"] != main.generation:
            return None
        revision, count = int(head["revision"]), int(head["count"])
        postings = int(head["postings"])
        versions = (head["version"], head["fields_version"])
    except (TypeError, KeyError, ValueError):
        raise ValueError(f"lexical delta {path}: no manifest") from None
    dead, ids, indptr, rows, counts, at, norm, dead_cols, dead_df, offsets = (
        np.array(a) for a in arrays)  # small: copied, the file is not kept mapped
    tm = len(main.vocab)
    if (versions != (MANIFEST_VERSION, FIELDS_VERSION)
            or not _segment_ok(ids, indptr, rows, counts, offsets, len(blob), small=True)
            or len(at) != len(offsets) - 1 or len(dead_cols) != len(dead_df)
            or (len(at) and (int(at.max()) >= tm or int(at.min()) < -tm - 1))
            or (len(dead_cols) and (int(dead_cols.min()) < 0 or int(dead_cols.max()) >= tm))
            or (len(dead) > 1 and bool(np.any(np.diff(dead) <= 0)))
            or not _held(main.ids, dead).all()
            or bool((_held(main.ids, ids) & ~_held(dead, ids)).any())
            or len(norm) != len(main.ids) - len(dead) + len(ids) or len(norm) != count):
        raise ValueError(f"lexical delta {path}: inconsistent")
    vocab = list(Vocabulary(bytes(blob), offsets))
    delta = _Segment(ids, vocab, indptr, rows, counts)
    df_dead = np.zeros(tm, dtype=np.int64)
    df_dead[dead_cols] = dead_df
    index = LexicalIndex(main, delta, dead, revision, delta_main=at)
    index._view_cache = index._derive(norm=norm, df_dead=df_dead)
    if index.postings != postings:
        raise ValueError(f"lexical delta {path}: inconsistent")
    return index


def _held(sorted_ids: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Which of ``ids`` are in the ascending array ``sorted_ids``."""
    at = np.minimum(np.searchsorted(sorted_ids, ids), max(len(sorted_ids) - 1, 0))
    return (sorted_ids[at] == ids) if len(sorted_ids) else np.zeros(len(ids), bool)


def saved_revision(path: Path) -> int | None:
    """The store revision the saved files at ``path`` reflect (its delta's, when there is
    one for this main file), from their heads alone; None when there is no readable main
    file. A damaged delta can claim a revision that :meth:`LexicalIndex.load` then does
    not give: compare the loaded index's own."""
    head = _main_head(path)
    try:
        if head is None:
            return None
        revision, generation = int(head["manifest"]["revision"]), head.get("generation")
        extra = _main_head(delta_path(path), _DELTA_MAGIC)
        if extra is not None and extra.get("base") == generation:
            return int(extra["revision"])
        return revision
    except (KeyError, TypeError, ValueError):
        return None


def _main_head(path: Path, magic: bytes = _MAGIC) -> dict[str, Any] | None:
    """The head of the file at ``path``, read alone (None: no such file, or not one)."""
    try:
        with open(path, "rb") as fh:
            if fh.read(len(magic)) != magic:
                return None
            (n,) = np.frombuffer(fh.read(8), dtype="<i8")
            head = json.loads(fh.read(int(n)))
        return head if isinstance(head, dict) else None
    except (OSError, ValueError):
        return None


def _generation_of(path: Path) -> str | None:
    """The generation named by the main file at ``path`` (None: none readable)."""
    head = _main_head(path)
    return None if head is None else str(head.get("generation"))


def _revision_of(path: Path) -> int | None:
    """The revision the main file at ``path`` was written at (None: none readable)."""
    try:
        head = _main_head(path)
        return None if head is None else int(head["manifest"]["revision"])
    except (KeyError, TypeError, ValueError):
        return None


def _by_column(counts: Any, mapping: np.ndarray, order: np.ndarray, n_terms: int
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """New rows (scipy CSR, columns through ``mapping``, rows put in ``order``) as postings in
    (term, row) order: ``(rows, counts, postings per term)``."""
    from scipy import sparse

    m = sparse.csr_matrix((np.asarray(counts.data, dtype=np.float32),
                           mapping.astype(np.int32)[counts.indices], counts.indptr),
                          shape=(counts.shape[0], n_terms))
    if len(order) > 1 and not bool(np.all(order[1:] > order[:-1])):
        m = m[order]
    m.sum_duplicates()
    by_column = m.tocsc()
    del m
    by_column.sort_indices()
    return (by_column.indices.astype(np.int32, copy=False), by_column.data,
            np.diff(by_column.indptr))


def term_matrix(rows: Sequence[Mapping[str, float]]) -> tuple[Any, list[str]]:
    """Rows of term counts as ``(scipy CSR (rows, terms), vocabulary)``, the terms in the
    order they first occur; counts that are not positive are left out."""
    from scipy import sparse

    vocab: list[str] = []
    column: dict[str, int] = {}
    r, c, v = [], [], []
    for row, terms in enumerate(rows):
        for term, count in terms.items():
            if count > 0:
                col = column.get(term)
                if col is None:
                    col = column[term] = len(vocab)
                    vocab.append(term)
                r.append(row)
                c.append(col)
                v.append(count)
    return sparse.csr_matrix((np.asarray(v, np.float32), (r, c)),
                             shape=(len(rows), len(vocab))), vocab


def count_matrix(doc_units: Sequence[Sequence[int]], unit_terms: Sequence[Mapping[str, float]]
                 ) -> tuple[Any, list[str]]:
    """Documents' term counts as the sum of their pieces' (see
    :class:`taskkb.fields.TermTable`): ``(scipy CSR (docs, terms), vocabulary)``, by one
    sparse product of the document-piece incidence and the piece-term matrix."""
    from scipy import sparse

    pieces, vocab = term_matrix(unit_terms)
    lengths = np.fromiter((len(u) for u in doc_units), dtype=np.int64, count=len(doc_units))
    flat = np.fromiter((i for u in doc_units for i in u), dtype=np.int64,
                       count=int(lengths.sum()))
    rows = np.repeat(np.arange(len(doc_units)), lengths)
    incidence = sparse.csr_matrix((np.ones(len(flat), np.float32), (rows, flat)),
                                  shape=(len(doc_units), len(unit_terms)))
    counts = (incidence @ pieces).tocsr()
    counts.eliminate_zeros()
    return counts, vocab


def stack_counts(parts: Sequence[tuple[Any, Sequence[str]]]) -> tuple[Any, list[str]]:
    """Count matrices of consecutive row ranges, each with its own vocabulary, as one
    matrix over the union of the vocabularies."""
    from scipy import sparse

    if len(parts) == 1:
        return parts[0][0], list(parts[0][1])
    vocab: list[str] = []
    column: dict[str, int] = {}
    blocks = []
    for counts, terms in parts:
        mapping = np.empty(len(terms), dtype=np.int64)
        for j, term in enumerate(terms):
            col = column.get(term)
            if col is None:
                col = column[term] = len(vocab)
                vocab.append(term)
            mapping[j] = col
        blocks.append((counts, mapping))
    rows = [sparse.csr_matrix((c.data, m[c.indices], c.indptr), shape=(c.shape[0], len(vocab)))
            for c, m in blocks]
    if not rows:
        return sparse.csr_matrix((0, 0), dtype=np.float32), []
    return sparse.vstack(rows, format="csr"), vocab


def tfidf_weights(rows: np.ndarray, counts: np.ndarray, df: np.ndarray, n: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The TF-IDF weight of each posting and the idf of each term, exactly as
    scikit-learn's ``TfidfTransformer(sublinear_tf=True, smooth_idf=True, norm="l2")``
    computes them (``tests/test_lexical.py`` checks it against scikit-learn): tf
    ``1 + ln(count)``, idf ``ln((1 + n) / (1 + df)) + 1``, each row scaled to unit norm.
    Written with numpy rather than called, because scikit-learn takes a second to import and
    re-fits by rebuilding the whole matrix. The postings are in term order (``df[t]`` of
    them for term ``t``). The index itself no longer stores weights: it derives idf and row
    norms from its segments (:class:`LexicalIndex`, same formula); this is the formula in
    one piece, for a matrix held whole."""
    idf = np.log((1.0 + n) / (1.0 + df.astype(np.float64))) + 1.0
    w = np.log(np.asarray(counts, dtype=np.float32))
    w += 1.0
    w *= np.repeat(idf.astype(np.float32), df)
    norms = np.sqrt(np.bincount(rows, weights=np.square(w, dtype=np.float64), minlength=n))
    w /= np.where(norms > 0, norms, 1.0).astype(np.float32)[rows]
    return w, idf


__all__ = ["FOLD_FRACTION", "LexicalIndex", "LexicalManifest", "QueryVector", "Vocabulary",
           "count_matrix", "delta_path", "saved_revision", "stack_counts", "term_matrix",
           "tfidf_weights"]
