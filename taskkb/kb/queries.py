"""The knowledge base's queries: dense, lexical and hybrid search, and explanations."""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any

from taskkb.errors import TaskKBError
from taskkb.tree import Tree

if TYPE_CHECKING:
    import numpy as np

    from taskkb.index import VectorIndex
    from taskkb.lexical import LexicalIndex, QueryVector

from taskkb.kb.common import (
    DEFAULT_SEARCH,
    DENSE_FOR_HYBRID,
    SEARCH_METHODS,
    subtree_ids,
    unresolved_ids,
)
from taskkb.ranking import (
    RERANK_POOL,
    Measure,
    Result,
    fused_results,
    order_fused,
    rank_hits,
)


class QueriesMixin:
    """The queries of a :class:`~taskkb.kb.KnowledgeBase`."""

    # -- queries -----------------------------------------------------------------------

    def query_vector(
        self, query: Tree | int | str, method: str = "word"
    ) -> tuple[np.ndarray, int | None]:
        """The vector of a query and the stored task it is (to leave out of the answers).

        ``query`` is a tree, a stored task id, or free text (a phrase such as "pick up the
        cup and pour water": one action node's words for ``word``, a sentence for
        ``sentence``).
        """
        import numpy as np

        m = self.method(method)
        if isinstance(query, int):
            if not self.store.holds_id(query):
                self.get(query)  # no task can have this id: the user's mistake
            model_id = self._model_ids.get(method)
            with self.store.snapshot() as reader:
                if model_id is None:  # read, not made: no vector of it is stored yet
                    ident = m.identity
                    model_id = reader.lookups.model_id(ident.name, ident.dim, ident.checksum)
                    if model_id is not None:
                        self._model_ids[method] = model_id
                blob = (None if model_id is None
                        else reader.lookups.vector(query, method, model_id))
            if blob is None:
                self.get(query)  # unknown id: the user's mistake
                raise TaskKBError(f"task {query} has no {method!r} embedding; ingest it with "
                                  f"--method {method}")
            return np.frombuffer(blob, dtype="<f4").astype(np.float32), query
        if isinstance(query, Tree):
            resolved = self._resolve_for_query(query)
            return m.embed([resolved]).vectors[0], self._own_task(resolved)
        text = str(query).strip()
        if not text:
            raise TaskKBError("empty query text")
        return np.asarray(m.embed_text([text])[0], dtype=np.float32), None

    def _own_task(self, resolved: Tree) -> int | None:
        """The stored task that is this (resolved) query tree, if any."""
        return self.store.ids_by_content_hash([resolved.content_hash]).get(
            resolved.content_hash)

    def _resolve_for_query(self, tree: Tree) -> Tree:
        from taskkb.formats import resolve_subtrees

        wanted = unresolved_ids(tree)
        if not wanted:
            return tree
        library = {}
        for ref in wanted:
            stored = self.store.tasks_by_tree_id(ref)
            if stored:
                library[ref] = stored[-1].tree()
        return resolve_subtrees([tree], library).trees[0] if library else tree

    def similar(
        self,
        query: Tree | int | str,
        k: int = 10,
        *,
        method: str = DEFAULT_SEARCH,
        measure: Measure = "angular",
        category: str | None = None,
        explain: bool = False,
        dense: str = DENSE_FOR_HYBRID,
    ) -> list[Result]:
        """The stored tasks most like ``query`` (a tree, a task id or text), best first.

        ``method`` is a dense method (``word``, ``typed``, ``sentence``: the paper's
        vectors), ``lexical`` (TF-IDF over every text field, :mod:`taskkb.lexical`) or
        ``hybrid`` (both, fused: :mod:`taskkb.hybrid`; ``dense`` names its dense method).
        ``measure="angular"`` ranks by Eq. (4). ``measure="magnitude"`` takes the
        ``RERANK_POOL * k`` best and re-ranks them by Eq. (5) of the dense vectors, ties
        broken by the first ranking: magnitude alone would match any tree of similar size,
        so it refines the neighbourhood rather than replacing it. The query task is never
        an answer. ``explain=True`` fills each result's ``explain``.
        """
        if method not in SEARCH_METHODS:
            raise TaskKBError(f"unknown method {method!r}: choose one of "
                              f"{', '.join(SEARCH_METHODS)}")
        if measure not in ("angular", "magnitude"):
            raise TaskKBError(f"unknown measure {measure!r}: angular or magnitude")
        if k < 1:
            raise TaskKBError("k must be at least 1")
        if isinstance(query, str):
            query = _checked_text(query)
        elif isinstance(query, int) and not self.store.holds_id(query):
            self.get(query)  # no task can have this id: the user's mistake
        with self.store.pinned():  # one read transaction for the query's reads
            return self._similar(query, k, method, measure, category, explain, dense)

    def _similar(self, query: Tree | int | str, k: int, method: str, measure: Measure,
                 category: str | None, explain: bool, dense: str) -> list[Result]:
        if method in ("lexical", "hybrid"):
            return self._similar_fused(query, k, method, measure, category, explain, dense)
        vector, own = self.query_vector(query, method)
        if isinstance(query, str) and not vector.any() and method != "sentence":
            raise TaskKBError("no word of the query is known to the word model; try "
                              "--method hybrid or other words")
        results = self.search_vector(vector, k, method=method, measure=measure,
                                     category=category, exclude=() if own is None else (own,))
        if explain:
            results = self._explained(results, query, method, dense=method, vector=vector,
                                      exclude=() if own is None else (own,),
                                      allow=self._category_ids(category))
        return results

    def _lexical_query(self, query: Tree | int | str, *, resolved: bool = False,
                       with_tree: bool = True
                       ) -> tuple[LexicalIndex, QueryVector, Tree | None]:
        """The lexical index for this kind of query (its profile), the query's vector in
        it, and the query tree when there is one and ``with_tree`` (``resolved``: a tree
        query's sub-trees are linked already)."""
        from taskkb.fields import stored_terms, text_terms, tree_terms

        if isinstance(query, str):
            lexical = self.sync_lexical("text")
            return lexical, lexical.query(text_terms(query)), None
        lexical = self.sync_lexical("tree")
        if isinstance(query, int):
            # The task's own terms: from its row in the index, else (a task the index does
            # not hold) from its row in the store (the light read: no dates, tags or hash).
            own = lexical.task_query(query) if not with_tree else None
            if own is not None:
                return lexical, own, None
            row = self.store.terms_row(query)
            if row is None:
                self.get(query)  # an unknown id is the user's mistake: one clear line
            assert row is not None
            terms = stored_terms(row.tree_id, row.canonical_json, row.source_xml,
                                 row.is_main, "tree")
            tree = Tree.from_dict(json.loads(row.canonical_json)) if with_tree else None
            return lexical, lexical.query(terms), tree
        tree = query if resolved else self._resolve_for_query(query)
        return lexical, lexical.query(tree_terms(tree)), tree

    def _similar_fused(self, query: Tree | int | str, k: int, method: str, measure: Measure,
                       category: str | None, explain: bool, dense: str) -> list[Result]:
        import numpy as np

        from taskkb import hybrid

        if dense not in ("word", "typed", "sentence"):
            raise TaskKBError(f"unknown dense method {dense!r}: word, typed or sentence")
        if self.store.is_empty():
            raise TaskKBError("the knowledge base has no tasks yet: run 'taskkb ingest' first")
        if method == "lexical" and measure == "magnitude":
            raise TaskKBError("--measure magnitude needs a dense vector: use --method hybrid "
                              "or a dense method")
        own = query if isinstance(query, int) else None
        if isinstance(query, Tree):  # linked once, for the lexical and the dense side
            query = self._resolve_for_query(query)
            own = self._own_task(query)
        lexical, q, _ = self._lexical_query(query, resolved=True, with_tree=False)
        exclude = () if own is None else (own,)
        allow = self._category_ids(category)
        pool = k * RERANK_POOL if measure == "magnitude" else k
        if method == "lexical":
            if q.empty:
                raise TaskKBError("no term of the query occurs in any stored task")
            ids, scores = lexical.search(q, pool, exclude=exclude, allow=allow)
            fused = [hybrid.Fused(int(i), float(sc), float(sc), 0.0)
                     for i, sc in zip(ids, scores, strict=True)]
            index, vector = None, None
        else:
            vector = (self.method(dense).embed([query]).vectors[0] if isinstance(query, Tree)
                      else self.query_vector(query, dense)[0])
            index = self.sync_index(dense)
            if q.empty and not np.asarray(vector).any():
                raise TaskKBError("nothing in the query is known: no term occurs in a stored "
                                  "task and no word has a vector")
            alpha = hybrid.ALPHA_TEXT if isinstance(query, str) else hybrid.ALPHA_TREE
            fused = hybrid.fuse(lexical, q, index, np.asarray(vector), pool, alpha,
                                exclude=exclude, allow=allow,
                                pool=max(hybrid.POOL, pool))
        return self._fused_results(fused, k, method, measure, index, vector, query, explain,
                                   dense, exclude, allow)

    def _category_ids(self, category: str | None) -> np.ndarray | None:
        import numpy as np

        if category is None:
            return None
        allow = np.array(self.store.task_ids(category=category), np.int64)
        if len(allow) == 0:
            raise TaskKBError(f"no task has category {category!r}")
        return allow

    def _fused_results(self, fused: list, k: int, method: str, measure: Measure,
                       index: VectorIndex | None, vector: np.ndarray | None,
                       query: Tree | int | str, explain: bool, dense: str,
                       exclude: tuple[int, ...] = (), allow: np.ndarray | None = None
                       ) -> list[Result]:
        by_fusion = {f.task_id: (n, f.score) for n, f in enumerate(fused, start=1)}
        fused = order_fused(fused, k, measure, index, vector)
        rows = {t.id: (t.tree_id, t.category, t.source)
                for t in self.store.get_task_summaries([f.task_id for f in fused])}
        results = fused_results(fused, rows, method, measure, index, vector)
        if explain:
            results = self._explained(results, query, method, dense=dense, vector=vector,
                                      exclude=exclude, allow=allow,
                                      fusion=by_fusion if method == "hybrid" else None)
        return results

    def _explained(self, results: list[Result], query: Tree | int | str, method: str, *,
                   dense: str, vector: np.ndarray | None, exclude: tuple[int, ...] = (),
                   allow: np.ndarray | None = None,
                   fusion: Mapping[int, tuple[int, float]] | None = None) -> list[Result]:
        """The results with ``explain`` filled in (see :func:`taskkb.hybrid.explanation`).
        Each signal's rank is among the tasks the query searched (``allow``: its category)
        but the query's own (``exclude``); ``fusion`` gives each answer's rank and score by
        the fused score (before a magnitude re-ranking)."""
        import dataclasses

        import numpy as np

        from taskkb import hybrid
        from taskkb.fields import surface_forms, tree_surface_forms
        from taskkb.similarity import angular_from_cosine

        if not results:
            return results
        lexical, q, qtree = self._lexical_query(query)
        ids = [r.id for r in results]
        lex_scores, lex_ranks = lexical.rank_of(q, ids, exclude=exclude, allow=allow)
        dense_part: dict[int, tuple[float, int]] = {}
        if vector is None and method != "lexical":
            vector, _ = self.query_vector(query, dense)
        if vector is not None and np.asarray(vector).any():
            index = self.sync_index(dense)
            everything = index.search(np.asarray(vector)[None, :], len(index),
                                      exclude=exclude, allow=allow)[0]
            position = {int(i): n + 1 for n, i in enumerate(everything.ids.tolist())}
            for i, c in zip(everything.ids.tolist(), everything.cosine.tolist(), strict=True):
                if i in ids:
                    dense_part[int(i)] = (float(c), position[int(i)])
        forms = (surface_forms(query) if isinstance(query, str)
                 else tree_surface_forms(qtree) if qtree is not None else {})
        q_actions = _leaf_ids(qtree) if qtree is not None else set()
        q_subtrees = subtree_ids(qtree) if qtree is not None else set()
        out = []
        for r, ls, lr in zip(results, lex_scores.tolist(), lex_ranks.tolist(), strict=True):
            tree = self.get(r.id).tree()
            signals: dict[str, dict[str, Any]] = {
                "lexical": {"score": round(ls, 6), "rank": int(lr)}}
            if r.id in dense_part:
                c, rank = dense_part[r.id]
                signals[dense] = {"score": round(float(angular_from_cosine(np.array(c))), 6),
                                  "cosine": round(c, 6), "rank": rank}
            if fusion is not None and r.id in fusion:
                rank, score = fusion[r.id]
                signals["hybrid"] = {"score": round(score, 6), "rank": rank}
            terms = [(forms.get(t, t), w) for t, w in lexical.shared_terms(q, r.id)]
            if isinstance(query, str):
                words = set(surface_forms(query))
                actions = sorted(i for i in _leaf_ids(tree)
                                 if set(surface_forms(i)) & words)
            else:
                actions = sorted(q_actions & _leaf_ids(tree))
            info = hybrid.explanation(signals=signals, shared_terms=terms,
                                      shared_actions=actions,
                                      shared_subtrees=sorted(q_subtrees & subtree_ids(tree)))
            out.append(dataclasses.replace(r, explain=info))
        return out

    def search_vector(
        self,
        vector: np.ndarray,
        k: int = 10,
        *,
        method: str = "word",
        measure: Measure = "angular",
        category: str | None = None,
        exclude: Iterable[int] = (),
    ) -> list[Result]:
        """The stored tasks nearest a vector (see :meth:`similar`)."""
        import numpy as np

        if k < 1:
            raise TaskKBError("k must be at least 1")
        if measure not in ("angular", "magnitude"):
            raise TaskKBError(f"unknown measure {measure!r}: angular or magnitude")
        index = self.sync_index(method)
        if len(index) == 0:
            if self.store.is_empty():
                raise TaskKBError("the knowledge base has no tasks yet: run 'taskkb ingest' "
                                  "first")
            raise TaskKBError(f"no stored task has a {method!r} vector yet: run 'taskkb "
                              f"ingest --method {method} ...' on its files")
        allow = self._category_ids(category)
        ranked = rank_hits(index, np.asarray(vector), k, measure, exclude=exclude, allow=allow)
        tasks = {t.id: t for t in self.store.get_task_summaries([r[0] for r in ranked])}
        results = []
        for rank, (task_id, score, angular, magnitude) in enumerate(ranked, start=1):
            task = tasks.get(task_id)
            if task is None:
                continue  # removed by another process since the index was caught up
            results.append(Result(rank, task.id, task.tree_id, task.category, score, angular,
                                  magnitude, task.source))
        return results



def _leaf_ids(tree: Tree) -> set[str]:
    """The IDs of a tree's actions and conditions."""
    return {n.id for _, n in tree.walk() if n.kind.is_leaf_kind}


def _checked_text(text: str) -> str:
    """A free-text query, or the user's mistake in one line."""
    from taskkb.fields import MAX_QUERY_CHARS
    from taskkb.text import query_words, split_identifier

    text = text.strip()
    if not text:
        raise TaskKBError("empty query text")
    if len(text) > MAX_QUERY_CHARS:
        raise TaskKBError(f"query text of {len(text):,} characters: at most "
                          f"{MAX_QUERY_CHARS:,}")
    if not split_identifier(text):
        raise TaskKBError("the query text has no words (only punctuation)")
    if not query_words(text):
        raise TaskKBError("the query text has only stop words ('the', 'and', ...)")
    return text


