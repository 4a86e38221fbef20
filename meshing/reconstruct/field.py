"""The approximant ``u(x) = N(x)/D(x) - ubar`` over an element tree (2-D or 3-D)."""

from __future__ import annotations

import numpy as np

from meshing._typing import FloatArray
from meshing.reconstruct.tree import THETA, ElementTree

__all__ = ["MLSField", "mean_subtracted"]

MEAN_SAMPLES = 50_000
"""At most this many points enter the mean ``ubar`` (evenly strided beyond)."""


class MLSField:
    """``u_eps(x) - ubar`` of ALGORITHM.md sections 8 and 9 (the mean is set by ``set_mean``).

    Parameters
    ----------
    tree : ElementTree
        The elements.
    eps : float
        Smoothing length (> 0).
    theta : float
        Opening ratio of the far-field expansion (0 evaluates every element exactly).
    """

    def __init__(self, tree: ElementTree, eps: float, theta: float = THETA) -> None:
        if not (np.isfinite(eps) and eps > 0):
            raise ValueError(f"epsilon must be > 0, got {eps!r}")
        self.tree = tree
        self.eps = float(eps)
        self.theta = float(theta)
        self.ubar = 0.0

    def raw(self, x: FloatArray) -> FloatArray:
        """``u_eps (n,)`` at ``x (n, D)``, before the mean is subtracted."""
        n, d, _, _ = self.tree.mls(x, self.eps, grad=False, theta=self.theta)
        return n / d

    def value(self, x: FloatArray) -> FloatArray:
        """``u (n,)`` at ``x (n, D)``."""
        return self.raw(x) - self.ubar

    def value_grad(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        """``u (n,)`` and ``grad u (n, D)`` at ``x (n, D)``."""
        n, d, gn, gd = self.tree.mls(x, self.eps, grad=True, theta=self.theta)
        u = n / d
        g = (gn - u[:, None] * gd) / d[:, None]
        return u - self.ubar, g

    def set_mean(self, points: FloatArray, weights: FloatArray) -> None:
        """``ubar`` = the weighted mean of ``u_eps`` over ``points (k, D)``."""
        self.ubar = mean_subtracted(self.raw, points, weights)


def mean_subtracted(fun, points: FloatArray, weights: FloatArray) -> float:
    """Weighted mean of ``fun`` over at most MEAN_SAMPLES of ``points (k, D)``."""
    k = points.shape[0]
    if k > MEAN_SAMPLES:
        idx = np.linspace(0, k - 1, MEAN_SAMPLES).astype(np.int64)
        points, weights = points[idx], weights[idx]
    values = fun(points)
    return float(np.sum(weights * values) / np.sum(weights))
