"""Every search method on real trees, in one table: the paper's dense methods, the lexical
index, hybrid, and two TF-IDF baselines a user could script by hand.

Benchmarks (the corpora under ``../shared/corpora``; labels nobody made up for taskkb):

* **Ghzouli same-repository retrieval**: :mod:`taskkb.experiments.realcorpus`'s rules
  (distinct top-level trees, leave-one-out, a hit shares a repository); precision@5, MAP.
* **btgenbot-dev text -> tree**: every ``<BehaviorTree>`` of every readable file of
  ``btgenbot-dev/trees`` is an item, as the knowledge base stores each tree as a task; a
  description's rank is the position of the first item from its file (score ties broken by a
  seeded random order). Queries whose file does not read are left out (and counted).
  Recall@1, recall@10, mean reciprocal rank.
* **Navigation vs manipulation**: realcorpus's labels; leave-one-out nearest-centroid
  accuracy.

Each method gives item vectors and query vectors whose cosine is its score, so one ranking
code serves all of them. The lexical index's vectors are its TF-IDF rows; hybrid's are the
concatenation ``[sqrt(1-alpha) lexical ; sqrt(alpha) dense unit]``, whose cosine is exactly
the fused score the knowledge base ranks by (:mod:`taskkb.hybrid`).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from taskkb.errors import TaskKBError
from taskkb.tree import Tree

BTGENBOT = "btgenbot-dev"
SECTION = "## Search methods on real trees: dense, lexical, hybrid, TF-IDF"
METHODS = ("word", "typed", "sentence", "tfidf-leaf", "tfidf-all", "lexical", "hybrid")
SEED = 7


@dataclass
class Items:
    """Trees to search, with what each one's comments are and where it came from."""

    trees: list[Tree]
    comments: list[list[str]]
    labels: list[Any]


@dataclass
class Space:
    """A method's vectors: items ``(n, d)`` and a function from query texts to ``(m, d)``;
    ``items_text`` are the items as text queries see them, when that differs (the lexical
    index's text profile)."""

    items: np.ndarray
    text: Callable[[Sequence[str]], np.ndarray] | None
    items_text: np.ndarray | None = None


def _unit(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    n = np.linalg.norm(x, axis=1, keepdims=True)
    return np.divide(x, n, out=np.zeros_like(x), where=n > 0)


# -- reading ------------------------------------------------------------------------------


def file_comments(path: Path, tree_ids: Sequence[str], main: str | None) -> list[list[str]]:
    """The comments of each of a file's trees, as the knowledge base attributes them."""
    from taskkb.fields import task_comments

    try:
        xml = path.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return [[] for _ in tree_ids]
    return [task_comments(xml, t, t == main) for t in tree_ids]


def load_btgenbot(folder: Path) -> tuple[Items, list[dict[str, str]], dict[str, int]]:
    """The items (every tree of every readable file, labelled by file) and the queries whose
    file reads; and the counts (files, unreadable, queries, unanswerable)."""
    from taskkb.formats import read_file

    trees, comments, labels = [], [], []
    readable = set()
    files = sorted((folder / "trees").glob("*.xml"))
    for path in files:
        try:
            doc = read_file(path)
        except TaskKBError:
            continue
        name = f"trees/{path.name}"
        readable.add(name)
        main = doc.main.id if doc.main is not None else None
        ids = [t.id for t in doc.trees]
        for tree, c in zip(doc.trees, file_comments(path, ids, main), strict=True):
            trees.append(tree)
            comments.append(c)
            labels.append(name)
    queries = [json.loads(line) for line in
               (folder / "queries.jsonl").read_text(encoding="utf-8").splitlines() if line]
    usable = [q for q in queries if q["file"] in readable]
    counts = {"files": len(files), "unreadable": len(files) - len(readable),
              "items": len(trees), "queries": len(queries),
              "unanswerable": len(queries) - len(usable)}
    return Items(trees, comments, labels), usable, counts


def items_of(collection: Any, folders: Sequence[Path]) -> Items:
    """A realcorpus collection as items, with each tree's comments from its file."""
    trees, comments, labels = [], [], []
    for item in collection.items:
        path = next((f / item.source for f in folders if (f / item.source).is_file()), None)
        c = file_comments(path, [item.tree.id], item.tree.id)[0] if path else []
        trees.append(item.tree)
        comments.append(c)
        labels.append(item.labels)
    return Items(trees, comments, labels)


# -- methods ------------------------------------------------------------------------------


def _tfidf_space(docs: list[list[str]], query_words: Callable[[str], list[str]]) -> Space:
    from sklearn.feature_extraction.text import TfidfVectorizer

    vectorizer = TfidfVectorizer(analyzer=lambda d: d, lowercase=False, sublinear_tf=True)
    x = vectorizer.fit_transform(docs)
    return Space(x.toarray(), lambda qs: vectorizer.transform([query_words(q) for q in qs])
                 .toarray())


def all_text_words(tree: Tree) -> list[str]:
    """The issue's hand-scripted baseline: words of tags, IDs, names and port values."""
    from taskkb.text import split_identifier

    out: list[str] = []
    for _, n in tree.walk():
        out += split_identifier(n.id)
        if n.name:
            out += split_identifier(n.name)
        for _, value in n.ports:
            out += split_identifier(value)
    return out


def _lexical_rows(index: Any) -> np.ndarray:
    dense = np.zeros((len(index), len(index.vocab)))
    col = np.repeat(np.arange(len(index.vocab)), np.diff(index.indptr))
    dense[index.rows, col] = index.weights
    return dense


def lexical_space(items: Items) -> Space:
    """The lexical indexes over the items (ids 0..n-1), as dense TF-IDF rows: the tree
    profile's for tree queries, the text profile's for text queries."""
    from taskkb.fields import field_terms, text_terms, tree_fields
    from taskkb.lexical import LexicalIndex

    fields = [tree_fields(t, comments=c)
              for t, c in zip(items.trees, items.comments, strict=True)]
    tree = LexicalIndex.build((i, field_terms(f, "tree")) for i, f in enumerate(fields))
    text = LexicalIndex.build((i, field_terms(f, "text")) for i, f in enumerate(fields))

    def queries(texts: Sequence[str]) -> np.ndarray:
        out = np.zeros((len(texts), len(text.vocab)))
        for j, query in enumerate(texts):
            q = text.query(text_terms(query))
            out[j, q.columns] = q.weights
        return out

    return Space(_lexical_rows(tree), queries, _lexical_rows(text))


def dense_space(name: str, items: Items, made: dict[str, Any]) -> Space:
    """A taskkb dense method's vectors."""
    if name not in made:
        from taskkb.methods import get_method

        made[name] = get_method(name)
    method = made[name]
    vectors = np.asarray(method.embed(items.trees).vectors, dtype=np.float64)
    return Space(vectors, lambda qs: np.asarray(method.embed_text(list(qs)), np.float64))


def hybrid_space(lexical: Space, dense: Space, alpha_tree: float, alpha_text: float) -> Space:
    """Concatenated unit parts: cosine = (1-alpha) lexical + alpha dense."""
    def join(lex: np.ndarray, den: np.ndarray, alpha: float) -> np.ndarray:
        return np.hstack([np.sqrt(1 - alpha) * _unit(lex), np.sqrt(alpha) * _unit(den)])

    lex_text = lexical.items if lexical.items_text is None else lexical.items_text
    assert lexical.text is not None and dense.text is not None
    lex_q, dense_q = lexical.text, dense.text
    return Space(join(lexical.items, dense.items, alpha_tree),
                 lambda qs: join(lex_q(qs), dense_q(qs), alpha_text),
                 join(lex_text, dense.items, alpha_text))


def spaces(items: Items, methods: Sequence[str], made: dict[str, Any], *,
           alpha_tree: float | None = None, alpha_text: float | None = None,
           dense: str = "word") -> dict[str, Space]:
    """Every method's space over the items."""
    from taskkb import hybrid
    from taskkb.experiments.realcorpus import leaf_words
    from taskkb.text import query_words, split_identifier

    out: dict[str, Space] = {}
    cache: dict[str, Space] = {}

    def get(name: str) -> Space:
        if name not in cache:
            if name == "tfidf-leaf":
                cache[name] = _tfidf_space([leaf_words(t) for t in items.trees],
                                           split_identifier)
            elif name == "tfidf-all":
                cache[name] = _tfidf_space([all_text_words(t) for t in items.trees],
                                           split_identifier)
            elif name == "tfidf-all-stop":
                cache[name] = _tfidf_space([all_text_words(t) for t in items.trees],
                                           query_words)
            elif name == "lexical":
                cache[name] = lexical_space(items)
            else:
                cache[name] = dense_space(name, items, made)
        return cache[name]

    for name in methods:
        if name == "hybrid":
            out[name] = hybrid_space(
                get("lexical"), get(dense),
                hybrid.ALPHA_TREE if alpha_tree is None else alpha_tree,
                hybrid.ALPHA_TEXT if alpha_text is None else alpha_text)
        else:
            out[name] = get(name)
    return out


# -- measures -----------------------------------------------------------------------------


def text_ranks(items: np.ndarray, queries: np.ndarray, item_files: Sequence[str],
               query_files: Sequence[str], seed: int = SEED) -> np.ndarray:
    """Per query, the rank of the first item from its file (1 = best)."""
    files = np.asarray(item_files)
    scores = _unit(queries) @ _unit(items).T
    tiebreak = np.random.RandomState(seed).permutation(len(files))
    out = np.empty(len(query_files), dtype=np.int64)
    for j, gold in enumerate(query_files):
        order = np.lexsort((tiebreak, -scores[j]))
        out[j] = int(np.flatnonzero(files[order] == gold)[0]) + 1
    return out


def text_scores(ranks: np.ndarray) -> dict[str, float]:
    """Recall@1, recall@10, MRR from ranks."""
    return {"r_at_1": float(np.mean(ranks <= 1)), "r_at_10": float(np.mean(ranks <= 10)),
            "mrr": float(np.mean(1.0 / ranks)), "queries": len(ranks)}


def text_benchmark(space: Space, items: Items, queries: list[dict[str, str]]) -> dict:
    """btgenbot-dev scores of one method."""
    if space.text is None:
        return {}
    item_vectors = space.items if space.items_text is None else space.items_text
    ranks = text_ranks(item_vectors, space.text([q["query"] for q in queries]), items.labels,
                       [q["file"] for q in queries])
    return text_scores(ranks)


def evaluate(corpora: Path, methods: Sequence[str] = METHODS, *,
             alpha_tree: float | None = None, alpha_text: float | None = None,
             dense: str = "word") -> dict[str, Any]:
    """The table's numbers for every method on every benchmark."""
    from taskkb.experiments import realcorpus as rc

    corpora = Path(corpora)
    if not (corpora / rc.GHZOULI).is_dir():
        raise TaskKBError(f"{corpora}: no {rc.GHZOULI}/ folder (is this the corpora "
                          "directory?)")
    made: dict[str, Any] = {}
    out: dict[str, Any] = {"ghzouli": {}, "btgenbot": {}, "separation": {}, "counts": {}}
    ghz = items_of(rc.load_ghzouli(corpora / rc.GHZOULI), [corpora / rc.GHZOULI])
    for name, space in spaces(ghz, methods, made, alpha_tree=alpha_tree,
                              alpha_text=alpha_text, dense=dense).items():
        out["ghzouli"][name] = rc.retrieval_scores(space.items, ghz.labels)
    out["counts"]["ghzouli"] = len(ghz.trees)
    sep_items = items_of(rc.load_separation(corpora),
                         [corpora / rc.GHZOULI, *(corpora / s for s in rc.NAV2)])
    classes = [next(iter(s)) for s in sep_items.labels]
    if len(set(classes)) > 1:
        for name, space in spaces(sep_items, methods, made, alpha_tree=alpha_tree,
                                  alpha_text=alpha_text, dense=dense).items():
            out["separation"][name] = rc.separation_scores(space.items, classes)
    out["counts"]["separation"] = len(sep_items.trees)
    if (corpora / BTGENBOT / "queries.jsonl").is_file():
        items, queries, counts = load_btgenbot(corpora / BTGENBOT)
        out["counts"]["btgenbot"] = counts
        for name, space in spaces(items, methods, made, alpha_tree=alpha_tree,
                                  alpha_text=alpha_text, dense=dense).items():
            out["btgenbot"][name] = text_benchmark(space, items, queries)
    return out


def render_section(results: dict[str, Any]) -> str:
    """The markdown section (heading included)."""
    from taskkb import hybrid

    counts = results["counts"]
    bt = counts.get("btgenbot", {})
    lines = [
        SECTION, "",
        "Written by `taskkb.experiments.retrieval` (`taskkb reproduce --corpora "
        "../shared/corpora`, or `python bench/eval_hybrid.py`). `tfidf-leaf`: scikit-learn "
        "TF-IDF over the words the paper's methods see; `tfidf-all`: over the words of every "
        "tag, ID, name and port value (what a user scripts by hand); `lexical`: taskkb's "
        "lexical index (every field, comments, stemming; docs/methods.md); `hybrid`: "
        f"lexical fused with `word` (alpha {hybrid.ALPHA_TREE} for trees, "
        f"{hybrid.ALPHA_TEXT} for text).", "",
        f"Ghzouli: {counts.get('ghzouli', 0)} distinct trees. btgenbot-dev: "
        f"{bt.get('items', 0)} trees of {bt.get('files', 0) - bt.get('unreadable', 0)} "
        f"readable files ({bt.get('unreadable', 0)} unreadable), "
        f"{bt.get('queries', 0) - bt.get('unanswerable', 0)} of {bt.get('queries', 0)} "
        "descriptions (those whose file reads). Navigation vs manipulation: "
        f"{counts.get('separation', 0)} trees.", "",
        "| method | Ghzouli P@5 | Ghzouli MAP | btgenbot R@1 | btgenbot R@10 | btgenbot MRR "
        "| nav/manip accuracy |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, g in results["ghzouli"].items():
        b = results["btgenbot"].get(name) or {}
        s = results["separation"].get(name) or {}

        def f(d: dict, key: str) -> str:
            return f"{d[key]:.3f}" if key in d else "—"

        lines.append(f"| {name} | {f(g, 'p_at_k')} | {f(g, 'map')} | {f(b, 'r_at_1')} | "
                     f"{f(b, 'r_at_10')} | {f(b, 'mrr')} | {f(s, 'nc_accuracy')} |")
    lines.append("")
    return "\n".join(lines)


def write_section(results: dict[str, Any], docs_path: Path) -> None:
    """Put the section into docs/results.md (replacing an earlier one)."""
    from taskkb.experiments.realcorpus import replace_section

    replace_section(Path(docs_path), SECTION, render_section(results))
