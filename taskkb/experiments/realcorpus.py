"""Beyond the paper: the embedding methods on real behavior trees (../shared/corpora).

Two measures, each with labels that nobody made up for this project:

**Same-repository retrieval** on the Ghzouli et al. dataset (``ghzouli-btcpp/``). Its files
are named ``owner_repo_path.xml`` after where they were mined. The repository is read from
the name by :func:`repo_of`: the owner is the text before the first ``_`` (exact: GitHub
logins cannot contain ``_``); repository names can, and so can paths, so the split between
repository and path is ambiguous, and the rule keeps the first ``_``-separated token after the
owner (``Adlink-ROS_BT_ros2_bt_xml_x.xml`` -> ``Adlink-ROS/BT``). Checked against the
dataset authors' own project list (``commit-dates-extraction/...btcpp...csv`` of
RazanGhzouli/Behavior-Trees-in-Action), this never splits a repository and merges sibling
repositories of one owner whose names share their first token (``gentlebots/gb_common`` and
``gentlebots/gb_navigation``); ``known_repos`` gives exact longest-prefix matching instead
when such a list is at hand.

The trees: every top-level tree of every file that reads (a ``<BehaviorTree>`` that no other
tree of the same file uses as a sub-tree; sub-trees are resolved into it). Identical trees
(same top node, sub-trees expanded; the tree ID is ignored) are one item whose repositories
are the union of its copies' (forks ship the same files). Leave-one-out: every item is a query
against all others; a retrieved item is relevant when it shares a repository with the query.
Items with no other item of their repository are not queries (they stay in the pool as
distractors). Ties in score are broken by a seeded random order, never by file order.
Reported: precision@5, mean average precision, and the random-ranking expectation.

**Navigation vs manipulation separation.** Navigation: the Nav2 navigator trees
(``nav2/humble``, ``nav2/jazzy``) and Ghzouli files whose *name* says navigation (``nav2``,
``navigat``, ``bt_navigator``). Manipulation: Ghzouli files whose name says manipulation
(``pick``, ``place``, ``grasp``, ``grip``, ``manipulat``, ``arm``, ``depalletiz``, ``peg``).
A name matching both is left out, as are duplicates with conflicting labels. Labels come from
names only, never from the node IDs the methods embed. Reported: leave-one-out
nearest-centroid accuracy (cosine to each class's mean unit vector, the query left out),
its class-balanced version, and the silhouette score (cosine distance).
"""

from __future__ import annotations

import hashlib
import json
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from taskkb.errors import TaskKBError
from taskkb.tree import Kind, Node, Tree

if TYPE_CHECKING:
    import numpy as np

GHZOULI = "ghzouli-btcpp"
NAV2 = ("nav2/humble", "nav2/jazzy")
DEFAULT_METHODS = ("word", "sentence", "typed", "tfidf")
SECTION = "## Beyond the paper: real trees"
K = 5
SEED = 7

NAVIGATION_WORDS = ("nav2", "navigat", "bt_navigator")
MANIPULATION_WORDS = ("pick", "place", "grasp", "grip", "manipulat", "arm", "depalletiz", "peg")


# -- labels -------------------------------------------------------------------------------


def repo_of(filename: str, known_repos: Iterable[str] | None = None) -> str:
    """The ``owner/repo`` a Ghzouli file came from (see the module doc for the rule).

    With ``known_repos`` (``"owner/repo"`` names), the longest one whose ``owner_repo_``
    prefixes the file name wins; a name matching none falls back to the rule.
    """
    stem = Path(filename).name
    if stem.lower().endswith(".xml"):
        stem = stem[:-4]
    if known_repos is not None:
        best = ""
        for repo in known_repos:
            prefix = repo.replace("/", "_", 1) + "_"
            if stem.startswith(prefix) and len(repo) > len(best):
                best = repo
        if best:
            return best
    owner, _, rest = stem.partition("_")
    token = rest.split("_", 1)[0]
    return f"{owner}/{token}" if token else owner


def task_label(filename: str) -> str | None:
    """``"navigation"``, ``"manipulation"`` or ``None`` from a Ghzouli file name alone."""
    name = Path(filename).name.lower()
    nav = any(w in name for w in NAVIGATION_WORDS)
    # "arm" and "peg" only as whole tokens ("alarm", "pegasus" are not manipulation).
    tokens = set(re.split(r"[^a-z0-9]+", name))
    manip = any(w in name for w in MANIPULATION_WORDS if w not in ("arm", "peg")) or bool(
        tokens & {"arm", "arms", "peg"}
    )
    if nav == manip:
        return None
    return "navigation" if nav else "manipulation"


# -- reading ------------------------------------------------------------------------------


@dataclass
class Item:
    """One distinct tree: its first copy's tree and file, and every copy's labels."""

    tree: Tree
    source: str
    labels: set[str] = field(default_factory=set)


@dataclass
class Collection:
    """Distinct trees with their label sets, and what reading them cost."""

    items: list[Item]
    files: int = 0
    rejected: int = 0
    trees: int = 0

    @property
    def duplicates(self) -> int:
        """Trees dropped as copies of an earlier one."""
        return self.trees - len(self.items)


def tree_key(tree: Tree) -> str:
    """What makes two trees the same item: the top node's canonical JSON (ID ignored)."""
    text = json.dumps(tree.root.to_dict(), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _referenced(node: Node) -> set[str]:
    return {n.id for _, n in node.walk() if n.kind is Kind.SUBTREE}


def top_level_trees(trees: Sequence[Tree]) -> list[Tree]:
    """The trees of a file that no other tree of the file uses as a sub-tree."""
    used: set[str] = set()
    for t in trees:
        used |= _referenced(t.root) - {t.id}
    return [t for t in trees if t.id not in used]


def collect(paths: Iterable[Path], label_of) -> Collection:
    """Read files, keep their top-level trees, merge identical ones; ``label_of(path)``
    gives a file's label (``None``: the file is skipped)."""
    from taskkb.formats import read_file

    items: dict[str, Item] = {}
    out = Collection([])
    for path in sorted(paths):
        label = label_of(path)
        if label is None:
            continue
        out.files += 1
        try:
            doc = read_file(path)
        except TaskKBError:
            out.rejected += 1
            continue
        for tree in top_level_trees(doc.trees):
            out.trees += 1
            key = tree_key(tree)
            item = items.get(key)
            if item is None:
                item = items[key] = Item(tree, path.name)
            item.labels.add(label)
    out.items = list(items.values())
    return out


def load_ghzouli(folder: Path, known_repos: Iterable[str] | None = None) -> Collection:
    """The Ghzouli files of ``folder`` as distinct trees labelled by repository."""
    repos = list(known_repos) if known_repos is not None else None
    return collect(folder.glob("*.xml"), lambda p: repo_of(p.name, repos))


def load_separation(corpora: Path) -> Collection:
    """Navigation and manipulation trees (see the module doc); conflicting duplicates out."""
    paths: list[Path] = []
    labels: dict[Path, str] = {}
    for sub in NAV2:
        for p in (corpora / sub).glob("*.xml"):
            paths.append(p)
            labels[p] = "navigation"
    for p in (corpora / GHZOULI).glob("*.xml"):
        label = task_label(p.name)
        if label is not None:
            paths.append(p)
            labels[p] = label
    found = collect(paths, labels.get)
    found.items = [it for it in found.items if len(it.labels) == 1]
    return found


# -- measures -----------------------------------------------------------------------------


def _ranking(vectors: np.ndarray, seed: int = SEED) -> np.ndarray:
    """Per query row, the other items best first by cosine; ties in a seeded random order."""
    import numpy as np

    from taskkb.similarity import cosine_matrix

    n = len(vectors)
    cos = cosine_matrix(vectors)
    np.fill_diagonal(cos, -np.inf)
    tiebreak = np.random.RandomState(seed).permutation(n)
    # lexsort: last key is primary; sort by -cos, then by the random tie-break.
    order = np.empty((n, n - 1), dtype=np.int64)
    for q in range(n):
        ranked = np.lexsort((tiebreak, -cos[q]))
        order[q] = ranked[ranked != q]
    return order


def retrieval_scores(
    vectors: np.ndarray, labels: Sequence[set[str]], k: int = K, seed: int = SEED
) -> dict[str, float]:
    """Leave-one-out precision@k and mean average precision over the queries that have at
    least one relevant item; relevance is a shared label. Also the standard error of
    precision@k over the queries, its random-ranking expectation and the number of queries."""
    import numpy as np

    n = len(labels)
    order = _ranking(np.asarray(vectors, dtype=np.float64), seed) if n > 1 else None
    precisions: list[float] = []
    aps: list[float] = []
    randoms: list[float] = []
    for q in range(n):
        relevant = np.array([bool(labels[q] & labels[j]) for j in range(n)])
        relevant[q] = False
        total = int(relevant.sum())
        if total == 0 or order is None:
            continue
        hits = relevant[order[q]]
        precisions.append(float(hits[:k].sum()) / k)
        ranks = np.flatnonzero(hits) + 1
        aps.append(float(np.mean(np.arange(1, total + 1) / ranks)))
        randoms.append(total / (n - 1))
    if not precisions:
        return {"p_at_k": float("nan"), "p_at_k_se": float("nan"), "map": float("nan"),
                "random_p_at_k": float("nan"), "queries": 0, "k": k}
    se = float("nan")
    if len(precisions) > 1:
        se = float(np.std(precisions, ddof=1) / np.sqrt(len(precisions)))
    return {
        "p_at_k": float(np.mean(precisions)),
        "p_at_k_se": se,
        "map": float(np.mean(aps)),
        "random_p_at_k": float(np.mean(randoms)),
        "queries": len(precisions),
        "k": k,
    }


def separation_scores(vectors: np.ndarray, classes: Sequence[str]) -> dict[str, float]:
    """Leave-one-out nearest-centroid accuracy (and class-balanced), and silhouette (cosine)."""
    import numpy as np
    from sklearn.metrics import silhouette_score

    x = np.asarray(vectors, dtype=np.float64)
    norms = np.linalg.norm(x, axis=1, keepdims=True)
    unit = np.divide(x, norms, out=np.zeros_like(x), where=norms > 0)
    names = sorted(set(classes))
    y = np.array([names.index(c) for c in classes])
    sums = np.vstack([unit[y == c].sum(axis=0) for c in range(len(names))])
    counts = np.bincount(y, minlength=len(names)).astype(np.float64)
    correct = np.zeros(len(y), dtype=bool)
    for i in range(len(y)):
        cents = sums.copy()
        cents[y[i]] -= unit[i]
        cnt = counts.copy()
        cnt[y[i]] -= 1
        cents = cents / np.maximum(cnt, 1)[:, None]
        cn = np.linalg.norm(cents, axis=1)
        scores = np.divide(cents @ unit[i], cn, out=np.full(len(names), -np.inf), where=cn > 0)
        correct[i] = int(np.argmax(scores)) == y[i]
    per_class = [float(correct[y == c].mean()) for c in range(len(names))]
    usable = norms[:, 0] > 0
    sil = (float(silhouette_score(x[usable], y[usable], metric="cosine"))
           if len(set(y[usable])) > 1 else float("nan"))
    return {
        "nc_accuracy": float(correct.mean()),
        "balanced_accuracy": float(np.mean(per_class)),
        "silhouette": sil,
        **{f"n_{name}": int(counts[i]) for i, name in enumerate(names)},
    }


# -- methods ------------------------------------------------------------------------------


def leaf_words(tree: Tree) -> list[str]:
    """The words the word method sees: of every action, condition and unresolved SubTree."""
    from taskkb.methods.word import is_word_leaf
    from taskkb.text import DEFAULT_RULE

    return [w for _, n in tree.root.walk() if is_word_leaf(n) for w in DEFAULT_RULE.words(n)]


def tfidf_vectors(trees: Sequence[Tree]) -> np.ndarray:
    """TF-IDF (scikit-learn, smooth idf, l2 rows) over each tree's leaf words."""
    from sklearn.feature_extraction.text import TfidfVectorizer

    docs = [leaf_words(t) for t in trees]
    vectorizer = TfidfVectorizer(analyzer=lambda d: d, lowercase=False)
    if not any(docs):
        import numpy as np

        return np.zeros((len(docs), 1))
    return vectorizer.fit_transform(docs).toarray()


def embed_all(name: str, trees: Sequence[Tree], methods: dict[str, Any]) -> np.ndarray:
    """Vectors of ``trees`` by method name (``tfidf`` or a taskkb method)."""
    import numpy as np

    if name == "tfidf":
        return tfidf_vectors(trees)
    if name not in methods:
        from taskkb.methods import get_method

        methods[name] = get_method(name)
    return np.asarray(methods[name].embed(list(trees)).vectors, dtype=np.float64)


def model_name(name: str, methods: dict[str, Any]) -> str:
    """What made a method's vectors, for the report."""
    if name == "tfidf":
        return "scikit-learn TfidfVectorizer over leaf words"
    return methods[name].identity.name


def evaluate_real_corpora(
    corpora_dir: Path,
    methods: Sequence[str] = DEFAULT_METHODS,
    *,
    instances: dict[str, Any] | None = None,
    known_repos: Iterable[str] | None = None,
    k: int = K,
) -> dict[str, Any]:
    """Retrieval and separation for each method on the corpora under ``corpora_dir``.

    ``instances`` maps a method name to a ready method object (else ``get_method(name)``);
    extra names there (e.g. a ``typed`` variant under another key) are evaluated too when
    listed in ``methods``.
    """
    corpora = Path(corpora_dir)
    ghz = corpora / GHZOULI
    if not ghz.is_dir():
        raise TaskKBError(f"{corpora}: no {GHZOULI}/ folder (is this the corpora directory?)")
    made: dict[str, Any] = dict(instances or {})
    retrieval = load_ghzouli(ghz, known_repos)
    sep = load_separation(corpora)
    rtrees = [it.tree for it in retrieval.items]
    rlabels = [it.labels for it in retrieval.items]
    stree = [it.tree for it in sep.items]
    sclass = [next(iter(it.labels)) for it in sep.items]
    out: dict[str, Any] = {
        "k": k,
        "retrieval_corpus": {
            "files": retrieval.files, "rejected": retrieval.rejected,
            "top_level_trees": retrieval.trees, "distinct_trees": len(retrieval.items),
            "duplicates": retrieval.duplicates,
            "repositories": len({r for s in rlabels for r in s}),
            "shared_across_repositories": sum(1 for s in rlabels if len(s) > 1),
        },
        "separation_corpus": {
            "files": sep.files, "rejected": sep.rejected, "distinct_trees": len(sep.items),
            "navigation": sclass.count("navigation"),
            "manipulation": sclass.count("manipulation"),
        },
        "retrieval": {},
        "separation": {},
        "models": {},
    }
    for name in methods:
        vectors = embed_all(name, rtrees, made)
        out["retrieval"][name] = retrieval_scores(vectors, rlabels, k)
        if len(set(sclass)) > 1:
            svec = embed_all(name, stree, made)
            out["separation"][name] = separation_scores(svec, sclass)
        out["models"][name] = model_name(name, made)
    return out


# -- the report ---------------------------------------------------------------------------


def render_section(results: dict[str, Any]) -> str:
    """The markdown of the section (heading included)."""
    rc, sc = results["retrieval_corpus"], results["separation_corpus"]
    k = results["k"]
    lines = [
        SECTION,
        "",
        "Written by `taskkb.experiments.realcorpus.write_section`; the rules (repository from "
        "the file name, labels, dedup) are in that module's documentation and in "
        "[methods.md](methods.md).",
        "",
        f"**Same-repository retrieval** on the Ghzouli et al. dataset: {rc['files']} files, "
        f"{rc['rejected']} unreadable, {rc['top_level_trees']} top-level trees, "
        f"{rc['distinct_trees']} distinct ({rc['duplicates']} copies merged, "
        f"{rc['shared_across_repositories']} shared by several repositories), "
        f"{rc['repositories']} repositories. Leave-one-out; a hit shares a repository with "
        "the query.",
        "",
        f"| method | model | precision@{k} (± s.e.) | MAP | queries |",
        "|---|---|---|---|---|",
    ]
    random_p = None
    for name, r in results["retrieval"].items():
        random_p = r["random_p_at_k"]
        lines.append(f"| {name} | {results['models'][name]} | {r['p_at_k']:.3f} ± "
                     f"{r['p_at_k_se']:.3f} | {r['map']:.3f} | {r['queries']} |")
    if random_p is not None:
        lines.append(f"| random ranking | — | {random_p:.3f} | — | — |")
    lines += [
        "",
        f"**Navigation vs manipulation** ({sc['navigation']} navigation trees: Nav2's "
        f"navigators and Ghzouli files named for navigation; {sc['manipulation']} "
        "manipulation trees: Ghzouli files named for picking, placing, grasping, arms). "
        "Leave-one-out nearest-centroid accuracy, its class-balanced mean, silhouette "
        "(cosine).",
        "",
        "| method | accuracy | balanced accuracy | silhouette |",
        "|---|---|---|---|",
    ]
    for name, s in results["separation"].items():
        lines.append(f"| {name} | {s['nc_accuracy']:.3f} | {s['balanced_accuracy']:.3f} | "
                     f"{s['silhouette']:.3f} |")
    lines.append("")
    return "\n".join(lines)


def write_section(results: dict[str, Any], docs_path: Path) -> None:
    """Put the section into ``docs_path`` (docs/results.md)."""
    replace_section(Path(docs_path), SECTION, render_section(results))


def replace_section(path: Path, heading: str, section: str) -> None:
    """Replace what is under ``heading`` in a markdown file up to the next ``## `` heading
    with ``section``, or append it at the end."""
    text = path.read_text(encoding="utf-8") if path.exists() else ""
    lines = text.splitlines(keepends=True)
    start = next((i for i, ln in enumerate(lines) if ln.rstrip() == heading), None)
    if start is None:
        sep = "" if not text or text.endswith("\n\n") else ("\n" if text.endswith("\n")
                                                             else "\n\n")
        path.write_text(text + sep + section, encoding="utf-8")
        return
    end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")),
               len(lines))
    tail = "".join(lines[end:])
    new = "".join(lines[:start]) + section + ("\n" + tail if tail else "")
    path.write_text(new, encoding="utf-8")


__all__ = [
    "DEFAULT_METHODS",
    "SECTION",
    "Collection",
    "Item",
    "collect",
    "evaluate_real_corpora",
    "leaf_words",
    "load_ghzouli",
    "load_separation",
    "render_section",
    "replace_section",
    "repo_of",
    "retrieval_scores",
    "separation_scores",
    "task_label",
    "tfidf_vectors",
    "top_level_trees",
    "tree_key",
    "write_section",
]
