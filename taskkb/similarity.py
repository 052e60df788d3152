"""The paper's two similarity measures, for pairs and for whole matrices at once.

* Angular similarity, Eq. (4): ``Sim(u, v) = 1 - 2 * arccos(u.v / (|u| |v|)) / pi``. As printed,
  it is 1 for parallel vectors, 0 for orthogonal ones and -1 for opposite ones (the paper
  says "ranges from 0 to 1", which holds for the non-negative cosines it observed).
* Magnitude similarity, Eq. (5): ``Sim(u, v) = 1 - | |u| - |v| | / max(|u|, |v|)``, in [0, 1].

Zero vectors (a tree none of whose words the model knows) never produce NaN: their cosine
with anything is taken as 0 (angular similarity 0), and two zero vectors have magnitude
similarity 1.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # numpy.typing costs a query's start a few ms
    from numpy.typing import ArrayLike, NDArray


def _peak_scaled(rows: NDArray[np.float64]) -> NDArray[np.float64]:
    """Each row divided by its largest absolute component (a zero row stays zero): the same
    cosines, but norms that neither square tiny components into subnormal numbers (which
    keep too few digits: the cosine of [2e-161, 2e-161] with [0, 1] came out 0.50003 as an
    angular similarity, not 0.5) nor overflow on huge ones."""
    peak = np.max(np.abs(rows), axis=1, keepdims=True)
    return rows / np.where(peak > 0, peak, 1.0)


def cosine_matrix(a: ArrayLike, b: ArrayLike | None = None) -> NDArray[np.float64]:
    """Cosine of every row of ``a`` with every row of ``b`` (default ``a``), zero rows -> 0."""
    x = _peak_scaled(np.atleast_2d(np.asarray(a, dtype=np.float64)))
    y = x if b is None else _peak_scaled(np.atleast_2d(np.asarray(b, dtype=np.float64)))
    nx = np.linalg.norm(x, axis=1)
    ny = np.linalg.norm(y, axis=1)
    denom = np.outer(nx, ny)
    dots = x @ y.T
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.where(denom > 0, dots / np.where(denom > 0, denom, 1.0), 0.0)
    return np.clip(cos, -1.0, 1.0)


def angular_from_cosine(cos: ArrayLike) -> NDArray[np.float64]:
    """Eq. (4) applied to cosine values."""
    c = np.clip(np.asarray(cos, dtype=np.float64), -1.0, 1.0)
    return 1.0 - 2.0 * np.arccos(c) / np.pi


def angular_matrix(a: ArrayLike, b: ArrayLike | None = None) -> NDArray[np.float64]:
    """Eq. (4) for every pair of rows."""
    return angular_from_cosine(cosine_matrix(a, b))


def angular_similarity(u: ArrayLike, v: ArrayLike) -> float:
    """Eq. (4) for one pair of vectors."""
    return float(angular_matrix(u, v)[0, 0])


def magnitude_from_norms(norms: ArrayLike, other: ArrayLike) -> NDArray[np.float64]:
    """Eq. (5) from vector lengths (broadcast): ``1 - |a - b| / max(a, b)``, 1 when both are
    zero."""
    a = np.asarray(norms, dtype=np.float64)
    b = np.asarray(other, dtype=np.float64)
    biggest = np.maximum(a, b)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(biggest > 0, 1.0 - np.abs(a - b) / np.where(biggest > 0, biggest, 1.0),
                        1.0)


def magnitude_matrix(a: ArrayLike, b: ArrayLike | None = None) -> NDArray[np.float64]:
    """Eq. (5) for every pair of rows."""
    x = np.atleast_2d(np.asarray(a, dtype=np.float64))
    nx = np.linalg.norm(x, axis=1)
    ny = nx if b is None else np.linalg.norm(np.atleast_2d(np.asarray(b, np.float64)), axis=1)
    return magnitude_from_norms(nx[:, None], ny[None, :])


def magnitude_similarity(u: ArrayLike, v: ArrayLike) -> float:
    """Eq. (5) for one pair of vectors."""
    return float(magnitude_matrix(u, v)[0, 0])
