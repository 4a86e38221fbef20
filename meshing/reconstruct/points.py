"""Oriented point clouds: the discrete approximant of ALGORITHM.md section 9 with area weights.

``u(x) = sum_i a_i w(|x - p_i|) n_i.(x - p_i) / sum_i a_i w(|x - p_i|) - ubar``, where ``a_i`` is
the area a sample stands for, ``pi r8_i^2`` with ``r8_i`` the distance to its 8th neighbour (D24),
so that denser patches do not outweigh sparser ones, and ``ubar`` the weighted mean of ``u_eps``
over the samples. Normals are trusted to point outward, as SPEC-FORMAT says.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from meshing.reconstruct.field import MLSField
from meshing.reconstruct.node import DataError, DataNode, clip_box, finite_rows, sample_rows
from meshing.reconstruct.tree import POINTS, build_tree

__all__ = ["PointCloud", "area_weights"]

NEIGHBOUR = 8
"""The neighbour whose distance sets a sample's area (D24)."""


def area_weights(points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """``pi r8^2`` per point ``(n,)``; duplicates share the area of their neighbourhood."""
    n = points.shape[0]
    k = min(NEIGHBOUR, n - 1)
    dist, _ = cKDTree(points).query(points, k=k + 1)
    r = dist[:, k]
    r = np.where(r > 0, r, np.max(r) if np.max(r) > 0 else 1.0)
    return np.pi * r * r


class PointCloud(DataNode):
    """A body from points with outward normals (``{"type": "points"}``).

    Parameters
    ----------
    points, normals : (n, 3) float
        Samples and their outward normals (any non-zero length; normalized here).
    epsilon : float, optional
        Smoothing length; default twice the median distance to the 8th neighbour.
    """

    type = "points"

    def __init__(self, points, normals, epsilon=None, name=None):
        self.name = name
        p = finite_rows(points, 3, "points")
        nv = finite_rows(normals, 3, "normals")
        if nv.shape[0] != p.shape[0]:
            raise DataError(
                "normals", f"{nv.shape[0]} normals for {p.shape[0]} points (need one each)"
            )
        if p.shape[0] < 4:
            raise DataError("points", f"needs at least 4 points, got {p.shape[0]}")
        length = np.linalg.norm(nv, axis=1)
        zero = np.flatnonzero(length == 0)
        if zero.size:
            raise DataError(f"normals[{zero[0]}]", "zero normal")
        lo, hi = p.min(axis=0), p.max(axis=0)
        diam = float(np.linalg.norm(hi - lo))
        if diam == 0:
            raise DataError("points", "all points are equal")
        a = area_weights(p)
        eps = 2.0 * float(np.median(np.sqrt(a / np.pi))) if epsilon is None else float(epsilon)
        self.field = MLSField(build_tree(POINTS, p[:, None, :], nv / length[:, None], a), eps)
        self.field.set_mean(p, a)
        self.epsilon = eps
        self.lo, self.hi = clip_box(lo, hi, eps)
        self.samples = sample_rows(p)
        self.points = p
