"""The common part of the data nodes: a smooth field clipped to the box around its data."""

from __future__ import annotations

from functools import cached_property

import numpy as np

from meshing._typing import FloatArray
from meshing.implicit.primitives import Box, Primitive

__all__ = ["DataError", "DataNode", "clip_box", "finite_rows", "sample_rows"]

MAX_SAMPLES = 20_000
"""At most this many input points are kept for :meth:`DataNode.data_distance`."""

MAX_COORDINATE = 1e100
"""Largest magnitude of a data coordinate: the weights use fourth powers of distances."""

LIP_SAMPLES = 4096
"""Samples of the Lipschitz estimate."""

NEWTON_STEPS = 6
"""Newton steps of :meth:`DataNode.data_distance`."""


class DataError(ValueError):
    """Bad input data; ``where`` is the JSON path below the node (``"faces[3]"``), or ``""``."""

    def __init__(self, where: str, message: str) -> None:
        super().__init__(f"{where}: {message}" if where else message)
        self.where = where
        self.detail = message


def finite_rows(values, width: int, where: str) -> FloatArray:
    """``values`` as a ``(n, width) float`` array of finite numbers, else a DataError naming
    ``where`` (or the first bad row, ``where[i]``)."""
    what = "[x, y]" if width == 2 else "[x, y, z]"
    try:
        arr = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DataError(where, f"must be a list of {what} numbers") from exc
    if arr.ndim != 2 or arr.shape[1] != width:
        raise DataError(where, f"must be a list of {what} numbers, got shape {arr.shape}")
    bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
    if bad.size:
        raise DataError(f"{where}[{bad[0]}]", f"not finite: {arr[bad[0]].tolist()}")
    huge = np.flatnonzero((np.abs(arr) > MAX_COORDINATE).any(axis=1))
    if huge.size:
        raise DataError(
            f"{where}[{huge[0]}]",
            f"out of range (|value| > {MAX_COORDINATE:g}): {arr[huge[0]].tolist()}",
        )
    return arr


def clip_box(lo: FloatArray, hi: FloatArray, eps: float) -> tuple[FloatArray, FloatArray]:
    """The data box ``[lo, hi]`` (any dimension) grown on every side by the margin
    ``max(3 eps, 0.05 |hi - lo|)``, which keeps it clear of the zero level of a closed body."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    margin = max(3.0 * eps, 0.05 * float(np.linalg.norm(hi - lo)))
    return lo - margin, hi + margin


def sample_rows(points: FloatArray) -> FloatArray:
    """Every k-th row of ``points (n, 3)``, at most about MAX_SAMPLES of them."""
    return points[:: max(1, points.shape[0] // MAX_SAMPLES)]


class DataNode(Primitive):
    """A field reconstructed from data, intersected with a box that holds the data.

    The field alone need not be bounded (an open sheet of triangles has a negative side that
    extends to infinity); its intersection with the clip box is. Where the data describe a closed
    body the box lies at least ``margin`` away from the zero level and is never active.
    Subclasses set ``self.lo, self.hi`` (the clip box), ``self.samples (k, 3)`` (the input
    points, for :meth:`data_distance`), ``self.epsilon`` and either ``self.field`` (an MLSField
    in 3-D) or their own ``_field(x, grad)``.
    """

    type = "data"
    n_pieces = 4
    lo: FloatArray
    hi: FloatArray
    samples: FloatArray
    epsilon: float

    def _field(self, x: FloatArray, grad: bool):
        """``u (n,)`` and, when ``grad``, ``g (n, 3)`` (else None) of the reconstructed field."""
        if grad:
            return self.field.value_grad(x)
        return self.field.value(x), None

    @cached_property
    def clip(self) -> Box:
        """The clip box ``[lo, hi]`` as a box primitive (its three pieces)."""
        return Box(0.5 * (self.lo + self.hi), self.hi - self.lo)

    def bounds(self):
        return self.lo.copy(), self.hi.copy()

    def lipschitz(self, lo, hi):
        """A sampled bound: twice the largest ``|grad u|`` at 4096 points of the clip box.

        The fields of data have no analytic bound; the voxel topology estimate only uses this
        to skip blocks whose centre value is far from zero.
        """
        if getattr(self, "_lip", None) is None:
            rng = np.random.default_rng(0)
            x = self.lo + rng.random((LIP_SAMPLES, 3)) * (self.hi - self.lo)
            _, g = self._field(x, True)
            self._lip = max(1.0, 2.0 * float(np.max(np.linalg.norm(g, axis=1))))
        return self._lip

    def _value(self, x: FloatArray) -> FloatArray:
        u = self._field(x, False)[0]
        return np.maximum(u, self.clip._value(x))

    def _pieces(self, x: FloatArray):
        u, g = self._field(x, True)
        box_vals, box_grads = self.clip._pieces(x)
        vals = np.concatenate([u[:, None], box_vals], axis=1)
        grads = np.concatenate([g[:, None, :], box_grads], axis=1)
        return vals, grads

    def data_distance(self) -> dict[str, float | int]:
        """How far the zero level lies from the input points: ``{"samples", "max", "rms"}``.

        Each input point is moved onto ``{u = 0}`` of the field by Newton steps along the
        gradient; the distance is the length of the move.
        """
        p = self.samples
        x = p.copy()
        for _ in range(NEWTON_STEPS):
            u, g = self._field(x, True)
            g2 = np.einsum("ij,ij->i", g, g)
            step = np.where(g2 > 1e-24, u / np.maximum(g2, 1e-24), 0.0)
            x -= step[:, None] * g
        dist = np.linalg.norm(x - p, axis=1)
        return {
            "samples": int(p.shape[0]),
            "max": float(dist.max()) if dist.size else 0.0,
            "rms": float(np.sqrt(np.mean(dist**2))) if dist.size else 0.0,
        }
