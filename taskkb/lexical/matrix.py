"""Count matrices (scipy CSR) of term counts, and the TF-IDF formula for a matrix held
whole; scipy is imported only when they are called."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np


def _empty_counts() -> Any:
    from scipy import sparse

    return sparse.csr_matrix((0, 0), dtype=np.float32)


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
