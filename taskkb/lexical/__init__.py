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
folded into a new main file. A query touches only its own terms' postings. A one-shot
answer needs numpy only (the main file is memory-mapped); ``scipy`` is used to build and
merge, and by a long-running process to add each query term's postings
(:mod:`~taskkb.lexical.kernel`, from a segment's second query on, checked against numpy).

The package: :mod:`~taskkb.lexical.index` (:class:`LexicalIndex`, its queries, save and
load), :mod:`~taskkb.lexical.segments` (the postings in memory),
:mod:`~taskkb.lexical.files` (the file format), :mod:`~taskkb.lexical.matrix` (count
matrices, the TF-IDF formula) and :mod:`~taskkb.lexical.kernel` (the compiled loop of a
query). The names below are re-exported from them: a test that
changes :data:`FOLD_FRACTION` sets it on :mod:`taskkb.lexical.index`, where it is read.
"""

from taskkb.lexical.files import (
    DELTA_SUFFIX,
    MANIFEST_VERSION,
    LexicalManifest,
    delta_path,
    saved_revision,
)
from taskkb.lexical.index import FOLD_FRACTION, LexicalIndex, QueryVector
from taskkb.lexical.matrix import count_matrix, stack_counts, term_matrix, tfidf_weights
from taskkb.lexical.segments import Vocabulary

__all__ = ["DELTA_SUFFIX", "FOLD_FRACTION", "MANIFEST_VERSION", "LexicalIndex",
           "LexicalManifest", "QueryVector", "Vocabulary", "count_matrix", "delta_path",
           "saved_revision", "stack_counts", "term_matrix", "tfidf_weights"]
