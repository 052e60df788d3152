"""Pictures of a knowledge base: similarity heat maps and 2-D PCA maps.

Drawn on ``matplotlib.figure.Figure`` objects with the Agg canvas, never through pyplot, so
the caller's backend and global state are left alone; the reproduction's figures
(:mod:`taskkb.experiments.figures`) use the same pieces.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure


def new_figure(width: float, height: float) -> Figure:
    """A figure on the Agg canvas, made without pyplot (no global matplotlib state)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height))
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path: Path, dpi: int) -> Path:
    """Write a figure as PNG, without the software stamp (same input, same bytes)."""
    fig.savefig(path, dpi=dpi, metadata={"Software": None})
    return path


def draw_heatmap(ax: Axes, matrix: Any, labels: Sequence[str], title: str, *,
                 fmt: str = "{:.2f}", fontsize: float = 6, vmin: float = 0.0,
                 vmax: float = 1.0, rotation: float = 90, annotate: bool = True) -> Any:
    """A similarity matrix on ``ax``, its values written in the cells; returns the image."""
    m = np.asarray(matrix)
    image = ax.imshow(m, vmin=vmin, vmax=vmax, cmap="viridis")
    ax.set_xticks(range(len(labels)), labels, rotation=rotation, fontsize=7,
                  ha="center" if rotation == 90 else "right")
    ax.set_yticks(range(len(labels)), labels, fontsize=7)
    if annotate:
        for i in range(m.shape[0]):
            for j in range(m.shape[1]):
                color = "black" if m[i, j] > 0.6 * vmax else "white"
                ax.text(j, i, fmt.format(m[i, j]), ha="center", va="center",
                        fontsize=fontsize, color=color)
    ax.set_title(title, fontsize=9)
    return image


def heatmap(matrices: dict[str, np.ndarray], labels: Sequence[str], out: Path,
            title: str = "") -> Path:
    """One heat map per named matrix, side by side (values written when they fit)."""
    n = len(matrices)
    size = max(4.0, 0.5 * len(labels) + 2)
    fig = new_figure(size * n, size)
    for k, (name, matrix) in enumerate(matrices.items(), start=1):
        ax = fig.add_subplot(1, n, k)
        image = draw_heatmap(ax, matrix, labels, name, fontsize=7,
                             vmin=min(0.0, float(np.min(matrix))), rotation=60,
                             annotate=len(labels) <= 16)
        fig.colorbar(image, ax=ax, fraction=0.046)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, out, 110)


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
    points, ratio = pca_2d(vectors)
    fig = new_figure(6.5, 5.5)
    ax = fig.add_subplot(1, 1, 1)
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
    return save_figure(fig, out, 110)
