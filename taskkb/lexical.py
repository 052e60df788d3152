"""The lexical index: TF-IDF over every text field of every stored task, derived from the store.

Each task's weighted term counts (:mod:`taskkb.fields`) become one row. Weighting is
scikit-learn's ``TfidfTransformer`` definition (sublinear tf ``1 + ln tf``, smooth idf
``ln((1 + n) / (1 + df)) + 1``, rows l2-normalised) over the whole knowledge base, computed
here with numpy (:func:`tfidf_weights`; the tests check it against scikit-learn itself); the
score of a task for a query is the cosine of the two TF-IDF vectors. Why TF-IDF rather than
BM25 (bm25s), and how it scales, is in docs/methods.md.

The index is derived data, like the FAISS index (:mod:`taskkb.index`): one file per profile,
written atomically, whose manifest names the store revision it reflects. It is stored by
column (term -> postings, with counts and weights), so a query touches only its own terms'
postings, and catching up merges new postings instead of rebuilding. Answering needs numpy
only (the file is memory-mapped); ``scipy`` is used to build and merge.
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

MANIFEST_VERSION = 2
_MAGIC = b"TASKKB-LEXICAL-1\n"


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


class LexicalIndex:
    """TF-IDF rows of task ids, stored by term (CSC), with the raw counts to re-fit."""

    def __init__(self, ids: np.ndarray, vocab: Sequence[str], indptr: np.ndarray,
                 rows: np.ndarray, counts: np.ndarray, weights: np.ndarray, idf: np.ndarray,
                 revision: int = 0) -> None:
        self.ids = ids  # int64 (n,), ascending: row -> task id
        self.vocab = vocab  # column -> term
        self.indptr = indptr  # int64 (terms + 1,)
        self.rows = rows  # int32 (nnz,), ascending within a column
        self.counts = counts  # float32 (nnz,): weighted term counts
        self.weights = weights  # float32 (nnz,): TF-IDF, rows of unit norm
        self.idf = idf  # float64 (terms,)
        self.revision = revision
        self._columns: dict[str, int] | None = None

    # -- building ------------------------------------------------------------------------

    @classmethod
    def empty(cls, revision: int = 0) -> LexicalIndex:
        """An index of no tasks."""
        return cls(np.zeros(0, np.int64), [], np.zeros(1, np.int64), np.zeros(0, np.int32),
                   np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros(0), revision)

    @classmethod
    def build(cls, docs: Iterable[tuple[int, Mapping[str, float]]], revision: int = 0
              ) -> LexicalIndex:
        """An index of ``(task id, term counts)`` pairs."""
        return cls.empty(revision).updated(docs, remove=())

    def updated(self, docs: Iterable[tuple[int, Mapping[str, float]]],
                remove: Iterable[int] = (), revision: int | None = None) -> LexicalIndex:
        """A new index: this one without ``remove`` (and without the ids of ``docs``), plus
        ``docs``; TF-IDF re-fitted over all rows (idf depends on every task)."""
        docs = list(docs)
        counts, vocab = term_matrix([terms for _, terms in docs])
        ids = np.array([i for i, _ in docs], dtype=np.int64)
        return self.updated_counts(ids, counts, vocab, remove, revision)

    def updated_counts(self, ids: np.ndarray, counts: Any, vocab: Sequence[str],
                       remove: Iterable[int] = (), revision: int | None = None
                       ) -> LexicalIndex:
        """:meth:`updated` with the new rows given as a count matrix (scipy CSR, one row per
        id, columns ``vocab``).

        A merge, not a rebuild: the stored postings are already sorted by (term, row) and
        stay so, the few new ones are sorted and inserted, and the weights of all are
        re-derived from the counts in a few passes over the postings (numpy, no
        scikit-learn: see :func:`tfidf_weights`)."""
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
        known = [self.column_of(t) for t in vocab]
        fresh = sorted({t for t, c in zip(vocab, known, strict=True) if c is None})
        inserted = np.array([bisect.bisect_left(self.vocab, t) for t in fresh], dtype=np.int64)
        shift = np.searchsorted(inserted, np.arange(len(self.vocab)), side="right")
        old_col = np.arange(len(self.vocab), dtype=np.int64) + shift
        fresh_col = inserted + np.arange(len(fresh), dtype=np.int64)
        fresh_at = dict(zip(fresh, fresh_col.tolist(), strict=True))
        mapping = np.array([old_col[c] if c is not None else fresh_at[t]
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
            if unmoved and 4 * len(new_cols) < len(self.rows):
                # A small write that moves no stored row (new ids after the old ones):
                # insert the new postings where they belong.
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
        weights, idf = tfidf_weights(rows, all_counts, df, len(row_ids))
        return LexicalIndex(row_ids, all_vocab, indptr, rows.astype(np.int32),
                            all_counts.astype(np.float32), weights.astype(np.float32), idf,
                            self.revision if revision is None else revision)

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

    # -- reading -------------------------------------------------------------------------

    def __len__(self) -> int:
        return len(self.ids)

    def __contains__(self, task_id: object) -> bool:
        if not isinstance(task_id, int | np.integer):
            return False
        at = int(np.searchsorted(self.ids, task_id))
        return at < len(self.ids) and int(self.ids[at]) == task_id

    @property
    def columns(self) -> dict[str, int]:
        """Term -> column."""
        if self._columns is None:
            self._columns = {t: i for i, t in enumerate(self.vocab)}
        return self._columns

    @property
    def postings(self) -> int:
        """Number of stored (task, term) pairs."""
        return len(self.rows)

    def column_of(self, term: str) -> int | None:
        """The column of a term, or None (the vocabulary is sorted: no dict to build; the
        terms looked up are remembered, since the queries of a server share most terms)."""
        memo = self.__dict__.setdefault("_looked_up", {})
        try:
            return memo[term]
        except KeyError:
            pass
        at = bisect.bisect_left(self.vocab, term)
        found = at if at < len(self.vocab) and self.vocab[at] == term else None
        if len(memo) >= _LOOKUP_MEMO:
            memo.clear()
        memo[term] = found
        return found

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
        terms' postings, one column at a time (a row occurs once in a column)."""
        out = np.zeros(len(self.ids), dtype=np.float32)
        indptr, rows, weights = self.indptr, self.rows, self.weights
        for col, w in zip(q.columns.tolist(), q.weights.astype(np.float32), strict=True):
            lo, hi = int(indptr[col]), int(indptr[col + 1])
            out[rows[lo:hi]] += w * weights[lo:hi]
        return out.astype(np.float64)

    def search(self, q: QueryVector, k: int, *, exclude: Iterable[int] = (),
               allow: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The ``k`` best task ids and their cosines, best first (ties: lower id first);
        tasks with no shared term are not answers."""
        return self.top(self.scores(q), k, exclude=exclude, allow=allow)

    def top(self, s: np.ndarray, k: int, *, exclude: Iterable[int] = (),
            allow: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`search` over scores already computed (``scores(q)``)."""
        mask = s > 0
        banned = np.fromiter((int(i) for i in exclude), dtype=np.int64)
        if len(banned):
            mask &= ~np.isin(self.ids, banned)
        if allow is not None:
            mask &= np.isin(self.ids, allow)
        rows = np.flatnonzero(mask)
        if len(rows) > k:
            # Every row that scores at least the k-th best, so that ties at the cut are
            # broken by id like the others.
            kth = -np.partition(-s[rows], k - 1)[k - 1]
            rows = rows[s[rows] >= kth]
        rows = rows[np.lexsort((self.ids[rows], -s[rows]))][:k]
        return self.ids[rows], s[rows]

    def rank_of(self, q: QueryVector, task_ids: Sequence[int], *, exclude: Iterable[int] = (),
                allow: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """The cosine of some tasks with the query and their ranks among all tasks (or those
        of ``allow``) but ``exclude`` (1 = best; a task not in the index gets score 0 and
        rank 0)."""
        s = self.scores(q)
        banned = np.fromiter((int(i) for i in exclude), dtype=np.int64)
        if len(banned):
            s = np.where(np.isin(self.ids, banned), -np.inf, s)
        if allow is not None:
            s = np.where(np.isin(self.ids, allow), s, -np.inf)
        out_s = np.zeros(len(task_ids))
        out_r = np.zeros(len(task_ids), dtype=np.int64)
        for j, tid in enumerate(task_ids):
            at = int(np.searchsorted(self.ids, tid))
            if at < len(self.ids) and int(self.ids[at]) == tid:
                out_s[j] = s[at]
                out_r[j] = 1 + int(np.sum(s > s[at]))
        return out_s, out_r

    def row_terms(self, task_id: int) -> dict[int, float]:
        """Column -> TF-IDF weight of one task's row (a scan over all postings: for
        explanations, not hot loops)."""
        at = int(np.searchsorted(self.ids, task_id))
        if at >= len(self.ids) or int(self.ids[at]) != task_id:
            return {}
        pos = np.flatnonzero(self.rows == at)
        cols = np.searchsorted(self.indptr, pos, side="right") - 1
        return {int(c): float(self.weights[p]) for c, p in zip(cols, pos, strict=True)}

    def row_vector(self, task_id: int) -> QueryVector:
        """A stored task's own TF-IDF vector (as a query)."""
        terms = self.row_terms(task_id)
        cols = np.array(sorted(terms), dtype=np.int64)
        return QueryVector(cols, np.array([terms[c] for c in cols.tolist()]))

    def shared_terms(self, q: QueryVector, task_id: int, top: int = 8
                     ) -> list[tuple[str, float]]:
        """The terms query and task share, by their part of the cosine, largest first."""
        out = []
        at = int(np.searchsorted(self.ids, task_id))
        if at >= len(self.ids) or int(self.ids[at]) != task_id:
            return []
        for col, qw in zip(q.columns.tolist(), q.weights.tolist(), strict=True):
            lo, hi = int(self.indptr[col]), int(self.indptr[col + 1])
            j = lo + int(np.searchsorted(self.rows[lo:hi], at))
            if j < hi and int(self.rows[j]) == at:
                out.append((self.vocab[col], qw * float(self.weights[j])))
        out.sort(key=lambda x: -x[1])
        return out[:top]

    # -- files ---------------------------------------------------------------------------

    def manifest(self) -> LexicalManifest:
        """This index's manifest."""
        return LexicalManifest(self.revision, len(self.ids), len(self.vocab), self.postings)

    def save(self, path: Path) -> None:
        """Manifest, vocabulary and arrays as one file, written atomically."""
        path.parent.mkdir(parents=True, exist_ok=True)
        terms = [t.encode("utf-8") for t in self.vocab]
        vocab = b"".join(terms)  # term i is vocab[offsets[i]:offsets[i + 1]]
        offsets = np.zeros(len(terms) + 1, dtype="<i8")
        offsets[1:] = np.cumsum(np.fromiter((len(t) for t in terms), dtype=np.int64,
                                            count=len(terms)))
        arrays = [np.asarray(a, dtype=t) for a, t in (
            (self.ids, "<i8"), (self.indptr, "<i8"), (self.idf, "<f8"), (self.rows, "<i4"),
            (self.counts, "<f4"), (self.weights, "<f4"), (offsets, "<i8"))]
        head = json.dumps({"manifest": asdict(self.manifest()), "vocab_bytes": len(vocab),
                           "lengths": [len(a) for a in arrays]}).encode()
        parts = [_MAGIC, np.array([len(head)], dtype="<i8").tobytes(), head, vocab]
        # The arrays are written as they are (views, not copies: little-endian already on
        # the machines this runs on, else converted above).
        _atomic_write(path, [*parts, *(memoryview(np.ascontiguousarray(a)).cast("B")
                                       for a in arrays)])

    @classmethod
    def load(cls, path: Path) -> LexicalIndex:
        """Read a file written by :meth:`save`; ValueError when anything is off. The file is
        mapped, not read: a query touches only its terms' postings."""
        try:
            with open(path, "rb") as fh:
                size = os.fstat(fh.fileno()).st_size
                raw = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size else b""
            if not raw[: len(_MAGIC)] == _MAGIC:
                raise ValueError("not a taskkb lexical index file")
            at = len(_MAGIC)
            (head_len,) = np.frombuffer(raw[at : at + 8], dtype="<i8")
            at += 8
            head = json.loads(raw[at : at + int(head_len)])
            at += int(head_len)
            manifest = LexicalManifest(**head["manifest"])
            vocab_bytes = int(head["vocab_bytes"])
            if at + vocab_bytes > len(raw):
                raise ValueError("truncated")
            blob = memoryview(raw)[at : at + vocab_bytes]
            at += vocab_bytes
            arrays = []
            for dtype, n in zip(("<i8", "<i8", "<f8", "<i4", "<f4", "<f4", "<i8"),
                                head["lengths"], strict=True):
                size = np.dtype(dtype).itemsize * int(n)
                if at + size > len(raw):
                    raise ValueError("truncated")
                arrays.append(np.frombuffer(raw, dtype=dtype, count=int(n), offset=at))
                at += size
        except (OSError, ValueError, TypeError, KeyError, UnicodeDecodeError) as exc:
            raise ValueError(f"unreadable lexical index {path}: {exc}") from None
        ids, indptr, idf, rows, counts, weights, offsets = arrays
        vocab = Vocabulary(blob, offsets)
        # Cheap checks of everything a query indexes with, so that a damaged file is
        # rebuilt rather than answered from (or crashed on).
        try:
            bytes(blob).decode("utf-8")
        except UnicodeDecodeError:
            raise ValueError(f"lexical index {path}: vocabulary is not UTF-8") from None
        if (manifest.fields_version != FIELDS_VERSION
                or len(offsets) != manifest.terms + 1
                or (len(offsets) and (int(offsets[0]) != 0 or int(offsets[-1]) != vocab_bytes))
                or (len(offsets) > 1 and bool(np.any(np.diff(offsets) < 0)))
                or (len(indptr) and int(indptr[0]) != 0)
                or (len(indptr) > 1 and bool(np.any(np.diff(indptr) < 0)))
                or (len(ids) > 1 and bool(np.any(np.diff(ids) <= 0)))
                or (len(rows) and (int(rows.min()) < 0 or int(rows.max()) >= len(ids)))):
            raise ValueError(f"lexical index {path}: inconsistent")
        if (manifest.version != MANIFEST_VERSION or len(ids) != manifest.count
                or len(vocab) != manifest.terms or len(indptr) != len(vocab) + 1
                or len(rows) != manifest.postings or len(idf) != len(vocab)
                or len(counts) != len(rows) or len(weights) != len(rows)
                or (len(indptr) and int(indptr[-1]) != len(rows))):
            raise ValueError(f"lexical index {path}: inconsistent ({manifest})")
        # rows, counts and weights stay views of the mapped file: a query reads only its
        # terms' postings from disk.
        return cls(ids.astype(np.int64), vocab, indptr.astype(np.int64), rows, counts,
                   weights, idf.astype(np.float64), manifest.revision)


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
    re-fits by rebuilding the whole matrix: catching the index up after a small write would
    cost more than the write. The postings are in term order (``df[t]`` of them for term
    ``t``), as the index stores them."""
    idf = np.log((1.0 + n) / (1.0 + df.astype(np.float64))) + 1.0
    w = np.log(np.asarray(counts, dtype=np.float32))
    w += 1.0
    w *= np.repeat(idf.astype(np.float32), df)
    norms = np.sqrt(np.bincount(rows, weights=np.square(w, dtype=np.float64), minlength=n))
    w /= np.where(norms > 0, norms, 1.0).astype(np.float32)[rows]
    return w, idf


__all__ = ["LexicalIndex", "LexicalManifest", "QueryVector", "Vocabulary", "count_matrix",
           "stack_counts", "term_matrix", "tfidf_weights"]
