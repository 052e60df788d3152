"""The lexical index itself: TF-IDF rows of task ids over a main and a delta segment,
queried by cosine, saved to and loaded from its files."""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from taskkb.lexical.files import (
    LexicalManifest,
    _generation_of,
    _load_delta,
    _load_main,
    _revision_of,
    _save_delta,
    _save_main,
    delta_path,
)
from taskkb.lexical.matrix import _empty_counts, term_matrix
from taskkb.lexical.segments import (
    _GlobalVocabulary,
    _held,
    _row_norms,
    _Segment,
    _tf,
    _View,
)


class QueryVector(NamedTuple):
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
        return self._query_vector(np.array(cols, dtype=np.int64),
                                  np.array(tfs, dtype=np.float64), unknown)

    def _query_vector(self, c: np.ndarray, counts: np.ndarray, unknown: int = 0
                      ) -> QueryVector:
        """The unit TF-IDF vector of some columns' counts (columns distinct, counts > 0)."""
        if not len(c):
            return QueryVector(np.zeros(0, np.int64), np.zeros(0), unknown)
        w = (1.0 + np.log(counts)) * self.idf[c]
        order = np.argsort(c)
        c, w = c[order], w[order]
        return QueryVector(c, w / float(np.linalg.norm(w)), unknown)

    def task_query(self, task_id: int) -> QueryVector | None:
        """A stored task's terms as a query: the vector :meth:`query` makes of the terms
        it was indexed with, from its row's postings (the main file keeps where each row's
        postings are), without reading and analysing its tree again. None when the task
        is not in the index, or its row does not check out (:func:`_row_checks_out`)."""
        v = self._view
        at = int(np.searchsorted(v.ids, task_id))
        if at >= len(v.ids) or int(v.ids[at]) != task_id:
            return None
        d = self.delta
        r = int(np.searchsorted(d.ids, task_id))
        if r < len(d.ids) and int(d.ids[r]) == task_id:
            seg, to_global = d, v.gcol_delta
        else:
            seg, to_global = self.main, v.gcol_main
            r = int(np.searchsorted(seg.ids, task_id))
        pos = seg.row_positions(r)
        if pos is None or not len(pos):
            return None
        cols = np.searchsorted(seg.indptr, pos, side="right") - 1
        if to_global is not None:
            cols = np.asarray(to_global[cols], dtype=np.int64)
            if bool(np.any(cols < 0)):
                return None
        counts = np.asarray(seg.counts, np.float32)[pos]
        if not _row_checks_out(counts, np.asarray(seg.tf, np.float32)[pos],
                               self._view.idf32[cols], float(v.norm[at])):
            return None
        # The counts are whole numbers (weights of 1 to 4 times term counts): exact in
        # float32, so the same float64 values as the analysed terms' counts.
        return self._query_vector(cols, counts.astype(np.float64))

    def scores(self, q: QueryVector) -> np.ndarray:
        """The cosine of every row with the query, ``(n,)`` in row order: the query's
        terms' postings, one column at a time (a row occurs once in a column), in each
        segment; each row's sum is made in the same order (the last term first) whichever
        segment holds it, then divided by its norm. A column is added in one pass: by the
        compiled kernel of :mod:`taskkb.lexical.kernel` (all of a segment's columns in one
        call) once the segment has answered a query, else by
        :meth:`_Segment.add_column` (``np.add.at``, a third of the time of ``acc[rows] +=
        ...``, which gathers, adds and scatters, or a dense column); the same sums, bit for
        bit, every way."""
        v, m, d = self._view, self.main, self.delta
        acc = np.zeros(len(m.ids), dtype=np.float32)
        acc_d = np.zeros(len(d.ids), dtype=np.float32)
        adder, dense = m.scoring()
        part = np.empty(len(m.ids) if dense else 0, dtype=np.float32)
        cols = q.columns
        # Each term's factor (as float32: the same as one at a time) and main column.
        factors = (q.weights * v.idf[cols]).astype(np.float32)
        main_cols = cols if v.g_main is None else v.g_main[cols]
        # Each segment's sums have their own array: a term at a time in each, the last
        # term first (a segment's columns are in term order: descending, which the kernel
        # adds in one call).
        held = main_cols >= 0
        m.add_columns(acc, main_cols[held][::-1], factors[held][::-1], adder, dense, part)
        if v.g_delta is not None:
            delta_cols = v.g_delta[cols]
            held = delta_cols >= 0
            d.add_columns(acc_d, delta_cols[held][::-1], factors[held][::-1],
                          adder if d.takes_kernel else None)
        if v.main_pos is None:
            return np.divide(acc, v.norm, dtype=np.float64)  # float32 -> float64 is exact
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
        banned = np.fromiter((int(i) for i in exclude), dtype=np.int64)
        held = _held(ids, banned)  # the ids are sorted: a search each, not a scan
        at = np.searchsorted(ids, banned[held])
        if not s.flags.writeable:
            s = s.copy()
        kept = s[at]  # set to 0 for the selection and put back after, not a copy of s
        if allow is not None:
            s = np.where(np.isin(ids, allow), s, 0.0)
        try:
            s[at] = 0.0
            rows = _best_rows(s, k)
            rows = rows[np.lexsort((ids[rows], -s[rows]))][:k]
            return ids[rows], s[rows]
        finally:
            s[at] = kept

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

    def save(self, path: Path, *, by_row: bool = True) -> None:
        """The main segment (unless ``path`` already holds it) and the delta beside it
        (:func:`delta_path`), each written atomically. The delta names the main file's
        content it applies to: a main file folded or rebuilt since (by this process or
        another) makes an old delta file inert, so no order of crashes pairs the two
        wrongly. ``by_row``: with where each row's postings are (:meth:`task_query` reads
        them; 4 bytes a posting)."""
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
            _save_main(path, main, self.revision if self.alone else main.revision, by_row,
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


def _row_checks_out(counts: np.ndarray, tf: np.ndarray, idf32: np.ndarray, norm: float
                    ) -> bool:
    """Whether one row's postings, as read by row, are the row the index scores: positive
    counts whose tf is the stored tf, and the stored norm of the row, to the bit (the same
    products and the same sum in the same order as :func:`_row_norms`). A damaged count, a
    row boundary moved or a position repeated in a saved file fails one of them."""
    with np.errstate(all="ignore"):
        if not (bool(np.all(counts > 0)) and np.array_equal(_tf(counts), tf)):
            return False
        w = np.multiply(tf, idf32, dtype=np.float32).astype(np.float64)
        w *= w
        return float(np.sqrt(np.cumsum(w)[-1])) == norm


def _best_rows(s: np.ndarray, k: int) -> np.ndarray:
    """The rows with a positive score of at least the k-th best (every positive one when
    there are fewer), ascending: the k-th best is selected among the rows above a threshold
    (half the best score, then lower) once k of them are, rather than among every row."""
    rows = None
    best = float(s.max()) if k > 0 and len(s) > 8 * k else 0.0
    if 0 < best < np.inf:
        t = best / 2
        while rows is None and t >= best / 1024:
            above = np.flatnonzero(s >= t)
            if len(above) >= k:  # the k-th best is at least t: every answer is here
                rows = above
            t /= 2  # halved: a pass more at times, a much smaller partition after
    if rows is None:
        rows = np.flatnonzero(s > 0)
    if len(rows) > k:
        # Every row that scores at least the k-th best, so that ties at the cut are
        # broken by id like the others.
        kth = -np.partition(-s[rows], k - 1)[k - 1]
        rows = rows[s[rows] >= kth]
    return rows


FOLD_FRACTION = 0.1
"""A delta segment with more rows (new ones and tombstones) than this fraction of the main
segment's is merged into it."""
