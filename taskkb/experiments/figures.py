"""The figures of the reproduction (PNG), drawn from the numbers of :mod:`paper`.

Drawn on ``matplotlib.figure.Figure`` objects with the Agg canvas, never through pyplot, so
the caller's matplotlib backend and global state are left alone.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from taskkb.plots import draw_heatmap, new_figure, save_figure

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from taskkb.experiments.paper_corpus import Corpus
    from taskkb.tree import Node

COLORS = {"welding": "#d62728", "cooking": "#2ca02c", "packaging": "#1f77b4"}
METHOD_TITLES = {"word": "word-embedding method", "sentence": "sentence-embedding method"}
FIG8_LABELS = {
    "fig8_flat": "flat",
    "fig8_pairs": "pairs",
    "fig8_pairs_swapped": "swapped",
    "fig8_deep": "deep",
    "fig8_repeat2": "T1→T1",
    "fig8_repeat3": "T1→T1→T1",
}
SUB_COLORS = {"source": "#d62728", "target": "#1f77b4"}


def short_id(tree_id: str) -> str:
    """``w01_butt_weld_plates`` -> ``W01``."""
    head = tree_id.split("_", 1)[0]
    return head.upper() if head[:1] in "wcp" and head[1:].isdigit() else tree_id


def draw_fig6(res: dict[str, Any], path: Path, dpi: int) -> Path:
    """PCA projections of the 30 train trees, coloured by category."""
    fig = new_figure(11, 5)
    cats = res["fig6"]["categories"]
    ids = res["fig6"]["trees"]
    for k, name in enumerate(("word", "sentence")):
        r = res["fig6"][name]
        ax = fig.add_subplot(1, 2, k + 1)
        proj = r["projection"]
        for cat, color in COLORS.items():
            pts = [p for p, c in zip(proj, cats, strict=True) if c == cat]
            ax.scatter([p[0] for p in pts], [p[1] for p in pts], c=color, label=cat, s=30)
        for p, tid in zip(proj, ids, strict=True):
            ax.annotate(short_id(tid), (p[0], p[1]), fontsize=6, xytext=(3, 2),
                        textcoords="offset points")
        ev = r["explained_variance"]
        ax.set_xlabel(f"PC1 ({ev[0]:.0%} of variance)")
        ax.set_ylabel(f"PC2 ({ev[1]:.0%})")
        ax.set_title(f"({'ab'[k]}) {METHOD_TITLES[name]}\nk-means purity {r['kmeans_purity']:.2f}, "
                     f"ARI {r['kmeans_ari']:.2f}, LOO centroid acc. "
                     f"{r['loo_centroid_accuracy']:.2f}", fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path, dpi)


def draw_fig7(res: dict[str, Any], path: Path, dpi: int) -> Path:
    """Angular-similarity matrices (Eq. 4) of 4 trees per category."""
    fig = new_figure(12, 5.8)
    labels = [short_id(t) for t in res["fig7"]["trees"]]
    image = None
    for k, name in enumerate(("word", "sentence")):
        r = res["fig7"][name]
        ax = fig.add_subplot(1, 2, k + 1)
        s = r["shown"]
        image = draw_heatmap(ax, r["matrix"], labels,
                         f"({'ab'[k]}) {METHOD_TITLES[name]}\nintra > 0.6: "
                         f"{s['intra_above']:.0%}, inter < 0.4: {s['inter_below']:.0%}",
                         fontsize=5.5)
        for edge in (3.5, 7.5):
            ax.axhline(edge, color="white", lw=1)
            ax.axvline(edge, color="white", lw=1)
    if image is not None:
        fig.colorbar(image, ax=fig.axes, shrink=0.8, label="Eq. (4) angular similarity")
    return save_figure(fig, path, dpi)


def draw_fig8(res: dict[str, Any], path: Path, dpi: int) -> Path:
    """Eq. (4) and Eq. (5) over trees with the same actions in different structures."""
    fig = new_figure(11, 10)
    labels = [FIG8_LABELS.get(t, t) for t in res["fig8"]["trees"]]
    for row, name in enumerate(("word", "sentence")):
        r = res["fig8"][name]
        draw_heatmap(fig.add_subplot(2, 2, 2 * row + 1), r["angular"], labels,
                 f"{METHOD_TITLES[name]}: Eq. (4) angular\nmin {r['angular_min']:.3f}",
                 fmt="{:.3f}", fontsize=7)
        note = " (all norms 1)" if r["magnitudes_all_one"] else ""
        draw_heatmap(fig.add_subplot(2, 2, 2 * row + 2), r["magnitude"], labels,
                 f"{METHOD_TITLES[name]}: Eq. (5) magnitude{note}\nmin {r['magnitude_min']:.3f}",
                 fmt="{:.3f}", fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path, dpi)


def draw_fig9(res: dict[str, Any], path: Path, dpi: int) -> Path:
    """The relatedness network, as boxes and arrows."""
    fig = new_figure(5.5, 7)
    ax = fig.add_subplot(1, 1, 1)
    ax.set_xlim(0, 10)
    ax.set_ylim(0, 10)
    ax.axis("off")
    mlp = res["table3"]["mlp"]
    h1, h2 = mlp["hidden_layer_sizes"]
    dims = {n: res["table3"][n]["input_dim"] for n in ("word", "sentence")}
    boxes = [
        (9.3, "Similarity score ∈ {1, 2, 3, 4}", None),
        (8.2, "Softmax (cross-entropy loss)", "#f4e3c1"),
        (7.1, "FC 25 → 4", "#d9e8f5"),
        (6.0, f"FC {h1} → {h2}, ReLU", "#d9e8f5"),
        (4.9, f"FC in → {h1}, ReLU", "#d9e8f5"),
        (3.8, f"[u ⊙ v, |u − v|]  ({dims['word']}-d word, {dims['sentence']}-d sentence)",
         "#e6e6e6"),
    ]
    for y, text, color in boxes:
        style = {"boxstyle": "round,pad=0.4", "fc": color or "white", "ec": "black"}
        ax.text(5, y, text, ha="center", va="center", fontsize=8, bbox=style)
    for y0, y1 in zip([b[0] for b in boxes[1:]], [b[0] for b in boxes[:-1]], strict=True):
        ax.annotate("", xy=(5, y1 - 0.35), xytext=(5, y0 + 0.35),
                    arrowprops={"arrowstyle": "->"})
    for x, side in ((2.5, "U"), (7.5, "V")):
        low = side.lower()
        ax.text(x, 2.5, f"Embedding {low}", ha="center", va="center", fontsize=8,
                bbox={"boxstyle": "round,pad=0.4", "fc": "#e9f5e1", "ec": "black"})
        ax.text(x, 1.2, f"Behavior tree {side}", ha="center", va="center", fontsize=8,
                bbox={"boxstyle": "round,pad=0.4", "fc": "white", "ec": "black"})
        ax.annotate("", xy=(x, 2.15), xytext=(x, 1.55), arrowprops={"arrowstyle": "->"})
        ax.annotate("", xy=(5 + (x - 5) * 0.3, 3.45), xytext=(x, 2.85),
                    arrowprops={"arrowstyle": "->"})
    ax.set_title("Fig. 9: relatedness prediction (scikit-learn MLPClassifier, SGD)", fontsize=9)
    return save_figure(fig, path, dpi)


def draw_table3(res: dict[str, Any], path: Path, dpi: int) -> Path:
    """Test-set confusion matrices of the headline classifiers (raw inputs)."""
    import numpy as np

    fig = new_figure(10, 4.6)
    names = ["C-W (1)", "W-P (2)", "C-P (3)", "same (4)"]
    for k, name in enumerate(("word", "sentence")):
        r = res["table3"][name]["raw"]
        m = np.asarray(r["confusion_test"])
        ax = fig.add_subplot(1, 2, k + 1)
        ax.imshow(m, cmap="Blues", vmin=0, vmax=max(1, m.max()))
        for i in range(4):
            for j in range(4):
                ax.text(j, i, str(m[i, j]), ha="center", va="center", fontsize=8,
                        color="white" if m[i, j] > 0.6 * m.max() else "black")
        ax.set_xticks(range(4), names, fontsize=7)
        ax.set_yticks(range(4), names, fontsize=7)
        ax.set_xlabel("predicted")
        ax.set_ylabel("true")
        ax.set_title(f"{METHOD_TITLES[name]}: test accuracy {r['test_accuracy']:.3f}",
                     fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path, dpi)


def _tree_layout(root: Node) -> tuple[list[tuple[float, float, Node, tuple[int, ...]]],
                                      list[tuple[int, int]]]:
    """Leaves spaced evenly left to right, parents above the mean of their children."""
    nodes: list[tuple[float, float, Node, tuple[int, ...]]] = []
    edges: list[tuple[int, int]] = []
    next_leaf = [0.0]

    def place(node: Node, depth: int, path: tuple[int, ...]) -> int:
        me = len(nodes)
        nodes.append((0.0, -float(depth), node, path))
        if not node.children:
            x = next_leaf[0]
            next_leaf[0] += 1.0
        else:
            kids = [place(c, depth + 1, (*path, i)) for i, c in enumerate(node.children)]
            edges.extend((me, k) for k in kids)
            x = sum(nodes[k][0] for k in kids) / len(kids)
        nodes[me] = (x, -float(depth), node, path)
        return me

    place(root, 0, ())
    return nodes, edges


def _draw_tree(ax: Axes, root: Node, mark: tuple[int, ...], color: str, title: str) -> None:
    from taskkb.text import DEFAULT_RULE
    from taskkb.tree import Kind

    nodes, edges = _tree_layout(root)
    for a, b in edges:
        ax.plot([nodes[a][0], nodes[b][0]], [nodes[a][1], nodes[b][1]], color="grey", lw=1,
                zorder=1)
    for x, y, node, path in nodes:
        inside = path[: len(mark)] == mark
        if node.kind is Kind.SEQUENCE:
            text, fc = "→", "#eeeeee"
        else:
            text, fc = DEFAULT_RULE.phrase(node).replace(" ", "\n"), "white"
        ax.text(x, y, text, ha="center", va="center", fontsize=7, zorder=2,
                color=color if inside else "black",
                bbox={"boxstyle": "round,pad=0.3", "fc": fc,
                      "ec": color if inside else "black", "lw": 1.5 if inside else 0.8})
    xs = [n[0] for n in nodes]
    ys = [n[1] for n in nodes]
    ax.set_xlim(min(xs) - 0.7, max(xs) + 0.7)
    ax.set_ylim(min(ys) - 0.6, max(ys) + 0.5)
    ax.axis("off")
    ax.set_title(title, fontsize=9)


def draw_fig10(res: dict[str, Any], corpus: Corpus, path: Path, dpi: int) -> Path:
    """The source and target trees (replaced sub-tree in colour) and the similarities."""
    from taskkb.tree import parse_path

    r = res["fig10"]
    mark = parse_path(r["path"])
    fig = new_figure(12, 8)
    grid = fig.add_gridspec(2, 2, height_ratios=[1.2, 1])
    for k, role in enumerate(("source", "target")):
        tree = corpus.trees[corpus.index_of(r["trees"][role])]
        _draw_tree(fig.add_subplot(grid[0, k]), tree.root, mark, SUB_COLORS[role],
                   f"({'ab'[k]}) {role}: {tree.id} (sub-tree at {r['path']} in colour)")
    ax = fig.add_subplot(grid[1, :])
    bars = [("Sim(h_tgt, h_src)", "sim_source", res["paper"]["fig10_sim_source"]),
            (f"k = {r['k_paper']:g} (paper)", "sim_paper_k", res["paper"]["fig10_sim_estimate"]),
            (f"k = {r['k_exact']:.3f} (exact)", "sim_exact_k", None)]
    width = 0.27
    for m, name in enumerate(("word", "sentence")):
        vals = [r[name][key] for _, key, _ in bars]
        xs = [i + (m - 0.5) * width for i in range(len(bars))]
        ax.bar(xs, vals, width, label=f"ours, {METHOD_TITLES[name]}")
        for x, v in zip(xs, vals, strict=True):
            ax.text(x, v + 0.01, f"{v:.3f}", ha="center", fontsize=7)
    paper = [(i, p) for i, (_, _, p) in enumerate(bars) if p is not None]
    ax.scatter([i for i, _ in paper], [p for _, p in paper], marker="_", s=900, color="black",
               label="paper (word method, GloVe twitter 200d)", zorder=3)
    ax.set_xticks(range(len(bars)), [b[0] for b in bars], fontsize=8)
    ax.set_ylabel("Eq. (4) with h_tgt")
    lows = [r[n][key] for n in ("word", "sentence") for _, key, _ in bars]
    ax.set_ylim(max(0.0, min(lows) - 0.1), 1.05)
    ax.set_title("(c) Sim(h_tgt, h_src − h_src_sub/k + h_tgt_sub/k); knowledge-base rank of "
                 f"the target (word, exact k): {r['word']['rank_exact_k']} of "
                 f"{r['word']['candidates']}", fontsize=9)
    ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=3)
    fig.tight_layout()
    return save_figure(fig, path, dpi)


def draw_all(res: dict[str, Any], corpus: Corpus, fig_dir: Path, dpi: int = 150) -> dict[str,
                                                                                          Path]:
    """Every figure of the run, by key, as PNG files in ``fig_dir``."""
    fig_dir.mkdir(parents=True, exist_ok=True)
    return {
        "fig6": draw_fig6(res, fig_dir / "fig6_pca.png", dpi),
        "fig7": draw_fig7(res, fig_dir / "fig7_similarity.png", dpi),
        "fig8": draw_fig8(res, fig_dir / "fig8_structures.png", dpi),
        "fig9": draw_fig9(res, fig_dir / "fig9_architecture.png", dpi),
        "table3": draw_table3(res, fig_dir / "table3_confusion.png", dpi),
        "fig10": draw_fig10(res, corpus, fig_dir / "fig10_transfer.png", dpi),
    }
