"""Eq. (4) and Eq. (5), for pairs and matrices, against values computed by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from taskkb.similarity import (
    angular_matrix,
    angular_similarity,
    cosine_matrix,
    magnitude_matrix,
    magnitude_similarity,
)


def test_angular_similarity_as_printed_in_eq4() -> None:
    u, v = np.array([1.0, 0.0]), np.array([1.0, 1.0])
    # 45 degrees: 1 - 2 * (pi/4) / pi = 0.5
    assert angular_similarity(u, v) == pytest.approx(0.5)
    assert angular_similarity(u, 3 * u) == pytest.approx(1.0)
    assert angular_similarity(u, np.array([0.0, 2.0])) == pytest.approx(0.0)
    assert angular_similarity(u, -u) == pytest.approx(-1.0)
    theta = math.radians(30)
    w = np.array([math.cos(theta), math.sin(theta)])
    assert angular_similarity(u, w) == pytest.approx(1 - 2 * theta / math.pi)


def test_magnitude_similarity_eq5() -> None:
    u, v = np.array([3.0, 4.0]), np.array([0.0, 2.0])  # norms 5 and 2
    assert magnitude_similarity(u, v) == pytest.approx(1 - 3 / 5)
    assert magnitude_similarity(u, -u) == pytest.approx(1.0)


def test_matrices_match_pairs() -> None:
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(5, 7)), rng.normal(size=(4, 7))
    ang, mag = angular_matrix(a, b), magnitude_matrix(a, b)
    assert ang.shape == mag.shape == (5, 4)
    for i in range(5):
        for j in range(4):
            assert ang[i, j] == pytest.approx(angular_similarity(a[i], b[j]))
            assert mag[i, j] == pytest.approx(magnitude_similarity(a[i], b[j]))
    square = angular_matrix(a)
    np.testing.assert_allclose(np.diag(square), 1.0, atol=1e-6)
    np.testing.assert_allclose(square, square.T)


def test_zero_vectors_never_nan() -> None:
    z, u = np.zeros(3), np.array([1.0, 2.0, 3.0])
    assert cosine_matrix(z, u)[0, 0] == 0.0
    assert angular_similarity(z, u) == 0.0
    assert magnitude_similarity(z, z) == 1.0
    assert magnitude_similarity(z, u) == 0.0
    assert not np.isnan(angular_matrix(np.vstack([z, u]))).any()
