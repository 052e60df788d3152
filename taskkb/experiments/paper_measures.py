"""The reproduction's measurements: Figs. 6-10 and Table III, each from the corpus
(:mod:`taskkb.experiments.paper_corpus`) and its vectors. :mod:`taskkb.experiments.paper`
runs them all.
"""

from __future__ import annotations

import itertools
import tempfile
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from taskkb.errors import TaskKBError
from taskkb.experiments.paper_corpus import (
    CATEGORIES,
    FIG7_STRUCTURES,
    INTER_THRESHOLD,
    INTRA_THRESHOLD,
    PAIR_SCORES,
    PAPER,
    SAME_CATEGORY_SCORE,
    SCORE_NAMES,
    SHORT,
    VALIDATION_PAIRS,
    Corpus,
    Embedded,
    Settings,
)

if TYPE_CHECKING:
    import numpy as np

    from taskkb.methods import EmbeddingMethod
    from taskkb.tree import Tree


# -- Fig. 6: PCA and how cleanly the categories separate -----------------------------------


def cluster_agreement(labels: Sequence[str], clusters: Sequence[int]) -> dict[str, float]:
    """Purity, adjusted Rand index and members outside their category's cluster."""
    from sklearn.metrics import adjusted_rand_score

    purity = 0
    for c in set(clusters):
        members = [lab for lab, k in zip(labels, clusters, strict=True) if k == c]
        purity += max(members.count(lab) for lab in set(members))
    return {
        "purity": purity / len(labels),
        "ari": float(adjusted_rand_score(labels, clusters)),
        "misplaced": len(misplaced_members(labels, clusters)),
    }


def misplaced_members(labels: Sequence[str], clusters: Sequence[int]) -> list[int]:
    """Positions of the members outside their category's cluster (best one-to-one match)."""
    import numpy as np
    from scipy.optimize import linear_sum_assignment

    cats = sorted(set(labels))
    ks = sorted(set(clusters))
    table = np.zeros((len(ks), len(cats)), dtype=int)
    for lab, c in zip(labels, clusters, strict=True):
        table[ks.index(c), cats.index(lab)] += 1
    rows, cols = linear_sum_assignment(-table)
    home = {cats[c]: ks[r] for r, c in zip(rows, cols, strict=True)}
    return [i for i, (lab, c) in enumerate(zip(labels, clusters, strict=True))
            if home.get(lab) != c]


def loo_nearest_centroid(vectors: np.ndarray, labels: Sequence[str], cosine: bool) -> float:
    """Leave-one-out nearest-centroid accuracy: each tree against the other trees' centroids."""
    import numpy as np

    x = np.asarray(vectors, dtype=np.float64)
    if cosine:
        x = x / np.linalg.norm(x, axis=1, keepdims=True)
    lab = np.asarray(labels)
    cats = sorted(set(labels))
    hits = 0
    for i in range(len(x)):
        keep = np.arange(len(x)) != i
        cents = np.stack([x[keep & (lab == c)].mean(axis=0) for c in cats])
        if cosine:
            scores = (cents / np.linalg.norm(cents, axis=1, keepdims=True)) @ x[i]
            guess = cats[int(np.argmax(scores))]
        else:
            guess = cats[int(np.argmin(np.linalg.norm(cents - x[i], axis=1)))]
        hits += guess == lab[i]
    return hits / len(x)


def fig6_separation(vectors: np.ndarray, labels: Sequence[str], st: Settings) -> dict[str, Any]:
    """PCA to 2-D, k-means (k=3) on the projection, and nearest-centroid accuracy (full space)."""
    from sklearn.cluster import KMeans
    from sklearn.decomposition import PCA

    pca = PCA(n_components=2, svd_solver="full")
    proj = pca.fit_transform(vectors)
    clusters = KMeans(n_clusters=3, n_init=st.kmeans_init, random_state=st.seed).fit_predict(proj)
    agree = cluster_agreement(labels, clusters.tolist())
    return {
        "kmeans_misplaced_positions": misplaced_members(labels, clusters.tolist()),
        "explained_variance": [float(v) for v in pca.explained_variance_ratio_],
        "kmeans_purity": agree["purity"],
        "kmeans_ari": agree["ari"],
        "kmeans_misplaced": agree["misplaced"],
        "loo_centroid_accuracy": loo_nearest_centroid(vectors, labels, cosine=False),
        "loo_centroid_accuracy_cosine": loo_nearest_centroid(vectors, labels, cosine=True),
        "projection": proj.tolist(),
        "clusters": clusters.tolist(),
    }


# -- Fig. 7: angular-similarity matrices ----------------------------------------------------


def fig7_selection(corpus: Corpus) -> list[int]:
    """The 4 train trees per category shown: structures 1, 4, 7, 10, in W, C, P order."""
    chosen = []
    for cat in CATEGORIES:
        for s in FIG7_STRUCTURES:
            found = corpus.where(split="train", category=cat, structure=s)
            if len(found) != 1:
                raise TaskKBError(f"corpus: expected one train {cat} tree of structure {s}")
            chosen.append(found[0])
    return chosen


def shared_words(corpus: Corpus, split: str = "train") -> dict[str, list[str]]:
    """Action words two categories have in common, per pair of categories."""
    from taskkb.text import DEFAULT_RULE
    from taskkb.tree import Kind

    vocab: dict[str, set[str]] = {c: set() for c in CATEGORIES}
    for i in corpus.where(split=split, role="task"):
        for _, node in corpus.trees[i].walk():
            if node.kind is Kind.ACTION:
                vocab[corpus.entries[i]["category"]].update(DEFAULT_RULE.words(node))
    return {f"{SHORT[a]}-{SHORT[b]}": sorted(vocab[a] & vocab[b])
            for a, b in itertools.combinations(CATEGORIES, 2)}


def category_shares(sim: np.ndarray, labels: Sequence[str]) -> dict[str, Any]:
    """Over unordered pairs: share of intra-category pairs above 0.6 and inter below 0.4."""
    import numpy as np

    lab = np.asarray(labels)
    i, j = np.triu_indices(len(lab), k=1)
    vals = sim[i, j]
    same = lab[i] == lab[j]
    blocks: dict[str, float] = {}
    for a, b in itertools.combinations_with_replacement(CATEGORIES, 2):
        mask = ((lab[i] == a) & (lab[j] == b)) | ((lab[i] == b) & (lab[j] == a))
        if mask.any():
            blocks[f"{SHORT[a]}-{SHORT[b]}"] = float(vals[mask].mean())
    return {
        "intra_above": float((vals[same] > INTRA_THRESHOLD).mean()),
        "inter_below": float((vals[~same] < INTER_THRESHOLD).mean()),
        "intra_mean": float(vals[same].mean()),
        "inter_mean": float(vals[~same].mean()),
        "inter_cosine_mean": float(np.cos((1 - vals[~same]) * np.pi / 2).mean()),
        "n_intra": int(same.sum()),
        "n_inter": int((~same).sum()),
        "block_means": blocks,
    }


# -- Fig. 8: same actions, different structures --------------------------------------------


def action_spread(method: EmbeddingMethod, trees: Sequence[Tree]) -> dict[str, Any]:
    """The distinct actions of some trees: their phrases and the mean pairwise cosine of their
    vectors (each action embedded as a one-node tree). Re-weighting the actions (a change of
    structure) moves a tree's direction more the less parallel these vectors are."""
    import numpy as np

    from taskkb.similarity import cosine_matrix
    from taskkb.tree import Kind, Node

    ids: list[str] = []
    for tree in trees:
        for _, node in tree.walk():
            if node.kind is Kind.ACTION and node.id not in ids:
                ids.append(node.id)
    vecs = method.embed([Node(Kind.ACTION, i) for i in ids]).vectors
    cos = cosine_matrix(vecs)
    i, j = np.triu_indices(len(ids), k=1)
    return {"actions": ids, "cosine_mean": float(cos[i, j].mean()) if len(i) else 1.0}


def fig8_structures(vectors: np.ndarray, names: Sequence[str]) -> dict[str, Any]:
    """Eq. (4) and Eq. (5) over trees that share their actions."""
    import numpy as np

    from taskkb.similarity import angular_matrix, cosine_matrix, magnitude_matrix

    ang = angular_matrix(vectors)
    mag = magnitude_matrix(vectors)
    cos = cosine_matrix(vectors)
    norms = np.linalg.norm(vectors, axis=1)
    i, j = np.triu_indices(len(names), k=1)
    pairs = [{"a": names[a], "b": names[b], "angular": float(ang[a, b]),
              "cosine": float(cos[a, b]), "magnitude": float(mag[a, b])}
             for a, b in zip(i.tolist(), j.tolist(), strict=True)]
    return {
        "angular": ang.tolist(),
        "magnitude": mag.tolist(),
        "norms": norms.tolist(),
        "pairs": pairs,
        "angular_min": float(ang[i, j].min()),
        "angular_mean": float(ang[i, j].mean()),
        "angular_share_above_0.99": float((ang[i, j] > 0.99).mean()),
        "magnitude_min": float(mag[i, j].min()),
        "magnitudes_all_one": bool(np.allclose(norms, 1.0, atol=1e-5)),
    }


# -- Table III and Fig. 9: relatedness prediction -------------------------------------------


def pair_score(a: str, b: str) -> int:
    """Table III's label of a pair of categories."""
    return SAME_CATEGORY_SCORE if a == b else PAIR_SCORES[frozenset((a, b))]


def pair_dataset(vectors: np.ndarray, labels: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Every unordered pair: inputs ``[u * v, |u - v|]`` (element-wise) and its score."""
    import numpy as np

    i, j = np.triu_indices(len(labels), k=1)
    u, v = vectors[i], vectors[j]
    x = np.hstack([u * v, np.abs(u - v)])
    y = np.array([pair_score(labels[a], labels[b]) for a, b in zip(i, j, strict=True)])
    return x, y


@dataclass
class FitResult:
    """One trained classifier's accuracies."""

    train_accuracy: float
    val_accuracy: float
    test_accuracy: float
    n_iter: int
    converged: bool
    confusion_test: list[list[int]] = field(default_factory=list)


def fit_relatedness(
    x: np.ndarray, y: np.ndarray, x_test: np.ndarray, y_test: np.ndarray,
    seed: int, standardize: bool, st: Settings, learning_rate: float | None = None,
) -> FitResult:
    """Split 348/87 (stratified, seeded), train the MLP (SGD, cross-entropy), score it."""
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.metrics import confusion_matrix
    from sklearn.model_selection import train_test_split
    from sklearn.neural_network import MLPClassifier
    from sklearn.preprocessing import StandardScaler

    x_tr, x_val, y_tr, y_val = train_test_split(
        x, y, test_size=VALIDATION_PAIRS, random_state=seed, stratify=y)
    x_te = x_test
    if standardize:
        scaler = StandardScaler().fit(x_tr)
        x_tr, x_val, x_te = scaler.transform(x_tr), scaler.transform(x_val), scaler.transform(x_te)
    from threadpoolctl import threadpool_limits

    clf = MLPClassifier(hidden_layer_sizes=st.mlp_hidden, solver="sgd",
                        learning_rate_init=learning_rate or st.mlp_learning_rate,
                        max_iter=st.mlp_max_iter,
                        random_state=seed)
    # One BLAS thread: the matrices are small, so more threads only contend (5x slower on a
    # busy 2-core machine), and a fixed thread count keeps the order of the sums fixed.
    with warnings.catch_warnings(), threadpool_limits(1):
        warnings.simplefilter("ignore", ConvergenceWarning)
        clf.fit(x_tr, y_tr)
    predicted = clf.predict(x_te)
    return FitResult(
        train_accuracy=float(clf.score(x_tr, y_tr)),
        val_accuracy=float(clf.score(x_val, y_val)),
        test_accuracy=float((predicted == y_test).mean()),
        n_iter=int(clf.n_iter_),
        converged=bool(clf.n_iter_ < st.mlp_max_iter),
        confusion_test=confusion_matrix(y_test, predicted, labels=[1, 2, 3, 4]).tolist(),
    )


def table3_relatedness(
    vectors: np.ndarray, corpus: Corpus, st: Settings
) -> dict[str, Any]:
    """The headline fit at the run's seed, for raw and standardized inputs, a seed sweep, and
    (raw inputs, the run's seed) the test accuracy at other learning rates."""
    import numpy as np

    train = corpus.where(split="train", role="task")
    test = corpus.where(split="test", role="task")
    cats = [e["category"] for e in corpus.entries]
    x, y = pair_dataset(vectors[train], [cats[i] for i in train])
    x_test, y_test = pair_dataset(vectors[test], [cats[i] for i in test])
    out: dict[str, Any] = {
        "input_dim": int(x.shape[1]),
        "test_tree_centroid": centroid_assignment(
            vectors[train], [cats[i] for i in train], vectors[test], [cats[i] for i in test],
            [corpus.entries[i]["tree_id"] for i in test]),
    }
    for variant, standardize in (("raw", False), ("standardized", True)):
        head = fit_relatedness(x, y, x_test, y_test, st.seed, standardize, st)
        sweep = [fit_relatedness(x, y, x_test, y_test, st.seed + s, standardize, st)
                 for s in range(st.sweep_seeds)]
        tests = np.array([r.test_accuracy for r in sweep])
        out[variant] = {
            **asdict(head),
            "sweep_seeds": [st.seed + s for s in range(st.sweep_seeds)],
            "sweep_test_accuracy": tests.tolist(),
            "sweep_val_accuracy": [r.val_accuracy for r in sweep],
            "sweep_test_mean": float(tests.mean()),
            "sweep_test_std": float(tests.std()),
            "sweep_test_min": float(tests.min()),
            "sweep_test_max": float(tests.max()),
        }
    grid = {lr: fit_relatedness(x, y, x_test, y_test, st.seed, False, st, lr)
            for lr in st.lr_grid}
    out["raw"]["lr_grid"] = [{"learning_rate": lr, "val_accuracy": f.val_accuracy,
                              "test_accuracy": f.test_accuracy, "n_iter": f.n_iter}
                             for lr, f in grid.items()]
    return out


def centroid_assignment(train: np.ndarray, train_labels: Sequence[str], test: np.ndarray,
                        test_labels: Sequence[str], test_names: Sequence[str]) -> dict[str, Any]:
    """Each test tree against the train categories' centroids (cosine): the share assigned
    to its own category, and the trees that are not."""
    import numpy as np

    def unit(m: np.ndarray) -> np.ndarray:
        return m / np.linalg.norm(m, axis=-1, keepdims=True)

    lab = np.asarray(train_labels)
    cats = sorted(set(train_labels))
    cents = unit(np.stack([unit(train[lab == c]).mean(axis=0) for c in cats]))
    guess = [cats[k] for k in np.argmax(unit(test) @ cents.T, axis=1)]
    misses = [{"tree": n, "category": t, "nearest": g}
              for n, t, g in zip(test_names, test_labels, guess, strict=True) if g != t]
    return {"accuracy": 1 - len(misses) / len(guess), "misses": misses}


def word_overlap(corpus: Corpus) -> dict[str, Any]:
    """How many of the test split's action words (and Action IDs) occur in the train split."""
    from taskkb.text import DEFAULT_RULE
    from taskkb.tree import Kind

    def vocab(split: str) -> tuple[set[str], set[str]]:
        words: set[str] = set()
        actions: set[str] = set()
        for i in corpus.where(split=split, role="task"):
            for _, node in corpus.trees[i].walk():
                if node.kind is Kind.ACTION:
                    actions.add(node.id)
                    words.update(DEFAULT_RULE.words(node))
        return words, actions

    train_words, train_actions = vocab("train")
    test_words, test_actions = vocab("test")
    return {
        "test_words": len(test_words),
        "test_words_seen_in_train": len(test_words & train_words),
        "test_actions": len(test_actions),
        "test_actions_seen_in_train": len(test_actions & train_actions),
    }


def table3_counts(corpus: Corpus, split: str) -> dict[str, int]:
    """How many pairs of each Table III label a split gives."""
    idx = corpus.where(split=split, role="task")
    counts = {name: 0 for name in SCORE_NAMES.values()}
    for a, b in itertools.combinations(idx, 2):
        score = pair_score(corpus.entries[a]["category"], corpus.entries[b]["category"])
        counts[SCORE_NAMES[score]] += 1
    return counts


# -- Fig. 10: knowledge transfer by vector arithmetic ---------------------------------------


def transfer_trees(corpus: Corpus) -> dict[str, int]:
    """Indices of the source, target and both sub-trees of the Fig. 10 case."""
    t = corpus.transfer
    return {role: corpus.index_of(t[role])
            for role in ("source", "target", "source_sub", "target_sub")}


def transfer_numbers(vectors: np.ndarray, idx: dict[str, int], k_paper: float,
                     k_exact: float) -> dict[str, Any]:
    """Eq. (4) of the target with the source and with both estimates; residuals; cosines."""
    import numpy as np

    from taskkb.similarity import angular_similarity, cosine_matrix

    src, tgt = vectors[idx["source"]], vectors[idx["target"]]
    src_sub, tgt_sub = vectors[idx["source_sub"]], vectors[idx["target_sub"]]
    est_paper = src - src_sub / k_paper + tgt_sub / k_paper
    est_exact = src - src_sub / k_exact + tgt_sub / k_exact

    def rel(est: np.ndarray) -> float:
        return float(np.linalg.norm(tgt - est) / np.linalg.norm(tgt))

    return {
        "sim_subs": angular_similarity(src_sub, tgt_sub),
        "sim_source": angular_similarity(tgt, src),
        "sim_paper_k": angular_similarity(tgt, est_paper),
        "sim_exact_k": angular_similarity(tgt, est_exact),
        "cosine_source": float(cosine_matrix(tgt, src)[0, 0]),
        "cosine_paper_k": float(cosine_matrix(tgt, est_paper)[0, 0]),
        "cosine_exact_k": float(cosine_matrix(tgt, est_exact)[0, 0]),
        "residual_paper_k": rel(est_paper),
        "residual_exact_k": rel(est_exact),
        "_estimates": {"source": src, "paper_k": est_paper, "exact_k": est_exact},
    }


def kb_ranks(corpus: Corpus, embedded: dict[str, Embedded], idx: dict[str, int],
             numbers: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Store the whole corpus in a throwaway knowledge base and query it with each estimate.

    Returns, per method: the true target's rank among the stored tasks (the source left out)
    for the source vector and both estimates, the top answer, the target's Eq. (4) margin over
    the best other task (negative when it is not first), and how many tasks were stored.
    """
    from taskkb.kb import KnowledgeBase

    src_id_name = corpus.entries[idx["source"]]["tree_id"]
    tgt_id_name = corpus.entries[idx["target"]]["tree_id"]
    out: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory(prefix="taskkb-reproduce-") as tmp:
        methods = {name: e.method for name, e in embedded.items()}
        with KnowledgeBase(Path(tmp) / "kb.sqlite", methods=methods) as kb:
            report = kb.ingest([str(p) for p in corpus.files()], methods=tuple(methods))
            if report.rejected:
                raise TaskKBError(f"corpus file rejected: {report.rejected[0]}")
            stored = kb.count()
            src_id = kb.store.tasks_by_tree_id(src_id_name)[-1].id
            tgt_id = kb.store.tasks_by_tree_id(tgt_id_name)[-1].id
            for name in methods:
                ranks: dict[str, Any] = {"stored": stored, "candidates": stored - 1}
                for key, vec in numbers[name]["_estimates"].items():
                    hits = kb.search_vector(vec.astype("float32"), stored, method=name,
                                            exclude=(src_id,))
                    rank = next((r.rank for r in hits if r.id == tgt_id), None)
                    target = next((r.score for r in hits if r.id == tgt_id), float("nan"))
                    other = max((r.score for r in hits if r.id != tgt_id), default=float("nan"))
                    ranks[f"rank_{key}"] = rank
                    ranks[f"top_{key}"] = hits[0].tree if hits else None
                    ranks[f"margin_{key}"] = target - other
                out[name] = ranks
    return out


def fig10_transfer(corpus: Corpus, embedded: dict[str, Embedded]) -> dict[str, Any]:
    """The transfer case: the paper's k = 6, the exact k = 1/path_weight, and retrieval ranks."""
    from taskkb.methods.word import path_weight

    idx = transfer_trees(corpus)
    path = corpus.transfer["path"]
    k_paper = float(corpus.transfer.get("factor", PAPER["fig10_k"]))
    source = corpus.trees[idx["source"]]
    target = corpus.trees[idx["target"]]
    target_sub = corpus.trees[idx["target_sub"]]
    source_sub = corpus.trees[idx["source_sub"]]
    weight = path_weight(source, path)
    k_exact = 1.0 / weight
    replaced = source.replace(path, target_sub.root)
    numbers = {name: transfer_numbers(e.vectors, idx, k_paper, k_exact)
               for name, e in embedded.items()}
    ranks = kb_ranks(corpus, embedded, idx, numbers)
    result: dict[str, Any] = {
        "trees": {role: corpus.entries[i]["tree_id"] for role, i in idx.items()},
        "path": path,
        "k_paper": k_paper,
        "k_exact": k_exact,
        "path_weight": weight,
        "replace_gives_target": replaced.root == target.root,
        "source_sub_is_at_path": source.node_at(path) == source_sub.root,
        "actions_changed": sum(1 for _ in source_sub.root.leaves()),
        "actions_total": sum(1 for _ in source.root.leaves()),
    }
    for name, nums in numbers.items():
        result[name] = {k: v for k, v in nums.items() if not k.startswith("_")} | ranks[name]
    return result
