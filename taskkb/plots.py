"""Pictures of a knowledge base: similarity heat maps and 2-D PCA maps (matplotlib, Agg)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def heatmap(matrices: dict[str, np.ndarray], labels: Sequence[str], out: Path,
            title: str = "") -> Path:
    """One heat map per named matrix, side by side, values written in the cells."""
    plt = _pyplot()
    n = len(matrices)
    size = max(4.0, 0.5 * len(labels) + 2)
    fig, axes = plt.subplots(1, n, figsize=(size * n, size), squeeze=False)
    for ax, (name, matrix) in zip(axes[0], matrices.items(), strict=True):
        im = ax.imshow(matrix, vmin=min(0.0, float(matrix.min())), vmax=1.0, cmap="viridis")
        ax.set_xticks(range(len(labels)), labels, rotation=60, ha="right", fontsize=8)
        ax.set_yticks(range(len(labels)), labels, fontsize=8)
        ax.set_title(name)
        if len(labels) <= 16:
            for i in range(matrix.shape[0]):
                for j in range(matrix.shape[1]):
                    ax.text(j, i, f"{matrix[i, j]:.2f}", ha="center", va="center",
                            fontsize=7, color="w" if matrix[i, j] < 0.6 else "k")
        fig.colorbar(im, ax=ax, fraction=0.046)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def pca_2d(vectors: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project rows onto their first two principal components; returns (points, explained
    variance ratios)."""
    x = np.asarray(vectors, dtype=np.float64)
    x = x - x.mean(axis=0)
    if x.shape[0] < 2:
        return np.zeros((x.shape[0], 2)), np.zeros(2)
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    comps = vt[:2]
    points = x @ comps.T
    if points.shape[1] < 2:
        points = np.pad(points, ((0, 0), (0, 2 - points.shape[1])))
    var = s**2
    ratio = var[:2] / var.sum() if var.sum() > 0 else np.zeros(2)
    return points, np.pad(ratio, (0, 2 - len(ratio)))


def pca_scatter(vectors: np.ndarray, categories: Sequence[str | None], out: Path,
                labels: Sequence[str] | None = None, title: str = "") -> Path:
    """The vectors in two dimensions, one colour per category."""
    plt = _pyplot()
    points, ratio = pca_2d(vectors)
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    cats = [c or "(none)" for c in categories]
    for cat in sorted(set(cats)):
        idx = [i for i, c in enumerate(cats) if c == cat]
        ax.scatter(points[idx, 0], points[idx, 1], label=cat, s=28, alpha=0.85)
    if labels is not None and len(labels) <= 60:
        for (x, y), text in zip(points, labels, strict=True):
            ax.annotate(text, (x, y), fontsize=6, alpha=0.7)
    ax.set_xlabel(f"PC1 ({ratio[0]:.0%})")
    ax.set_ylabel(f"PC2 ({ratio[1]:.0%})")
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
