"""Bodies from stacks of planar contours (ALGORITHM.md section 8, the paper's section 5).

Per section, the segments of its loops give the 2-D approximant ``u_i = N/D - ubar_i`` with the
closed-form segment weights (:mod:`meshing.reconstruct.kernels`); counter-clockwise loops bound
the body, clockwise ones are holes. A loop is closed by the segment from its last point back to
its first unless that gap is wider than ``CLOSE_FACTOR`` times the loop's median segment and
``2 eps``: such a loop stays open and the smoothing bridges its gap. Between the sections
``z_i < z_(i+1)`` the body is the linear blend along the slab field ``v = (v', 1)``::

    u = (1 - s) u_i(x' - (t - z_i) v') + s u_(i+1)(x' + (z_(i+1) - t) v'),   s = (t - z_i)/dz

with ``v' = 0`` ("vertical", the default) or ``v'`` following the section centroids
("centroids"); the field decides the topology (paper, Fig. 23). Beyond the first and last
section the body is capped by the planes of those sections (D23), which are part of the node's
clip box.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from meshing._typing import FloatArray
from meshing.reconstruct.field import MLSField
from meshing.reconstruct.kernels import GAUSS3_T, GAUSS3_W
from meshing.reconstruct.node import DataError, DataNode, clip_box, finite_rows, sample_rows
from meshing.reconstruct.tree import SEGMENTS, build_tree

__all__ = ["ContourStack", "Section"]

CLOSE_FACTOR = 4.0
"""A loop whose closing gap exceeds this many median segments (and 2 eps) stays open."""

EPS_DEFAULT = 0.05
"""Default smoothing length, relative to the section's diameter (SPEC-FORMAT)."""

_AXES = {"x": (1, 2, 0), "y": (2, 0, 1), "z": (0, 1, 2)}
"""In-plane coordinates and the axis coordinate, in right-handed cyclic order."""


def _loop(points: npt.ArrayLike, where: str) -> FloatArray:
    p = finite_rows(points, 2, where)
    if p.shape[0] >= 2 and np.array_equal(p[0], p[-1]):
        p = p[:-1]  # a repeated first point closes the loop explicitly
    if p.shape[0] < 3:
        raise DataError(where, f"a loop needs at least 3 distinct points, got {p.shape[0]}")
    if np.all(p == p[0]):
        raise DataError(where, "all points of the loop are equal")
    return p


class Section:
    """One planar section: its loops, segments and 2-D field.

    Parameters
    ----------
    z : float
        Position along the stack axis.
    loops : list of (k, 2) float
        Counter-clockwise outer loops, clockwise holes.
    epsilon : float, optional
        Smoothing length; default ``EPS_DEFAULT`` times the section's diameter.
    where : str
        JSON path of the section, for errors.
    """

    def __init__(self, z: float, loops, epsilon: float | None = None, where: str = "") -> None:
        if not isinstance(loops, list | tuple) or len(loops) == 0:
            raise DataError(f"{where}.loops", "a section needs at least one loop")
        pts = [_loop(lp, f"{where}.loops[{k}]") for k, lp in enumerate(loops)]
        allp = np.concatenate(pts)
        diam = float(np.linalg.norm(allp.max(axis=0) - allp.min(axis=0)))
        self.z = float(z)
        self.eps = EPS_DEFAULT * diam if epsilon is None else float(epsilon)
        a_list, b_list = [], []
        for p in pts:
            nxt = np.roll(p, -1, axis=0)
            seg = np.linalg.norm(nxt - p, axis=1)
            gap = seg[-1]
            open_loop = gap > max(CLOSE_FACTOR * float(np.median(seg[:-1])), 2.0 * self.eps)
            keep = slice(0, p.shape[0] - 1) if open_loop else slice(None)
            a_list.append(p[keep])
            b_list.append(nxt[keep])
        a = np.concatenate(a_list)
        b = np.concatenate(b_list)
        d = b - a
        length = np.linalg.norm(d, axis=1)
        ok = length > 1e-12 * diam
        a, b, d, length = a[ok], b[ok], d[ok], length[ok]
        nrm = np.stack([d[:, 1], -d[:, 0]], axis=1) / length[:, None]
        self.points = allp
        self.field = MLSField(build_tree(SEGMENTS, np.stack([a, b], axis=1), nrm, length), self.eps)
        quad = (a[:, None, :] + GAUSS3_T[None, :, None] * d[:, None, :]).reshape(-1, 2)
        self.field.set_mean(quad, (length[:, None] * GAUSS3_W[None, :]).ravel())
        # area centroid of the signed polygon(s); the vertex mean if the area vanishes
        cross = a[:, 0] * b[:, 1] - b[:, 0] * a[:, 1]
        area = 0.5 * cross.sum()
        if abs(area) > 1e-12 * diam * diam:
            self.centroid = ((a + b) * cross[:, None]).sum(axis=0) / (6.0 * area)
        else:
            self.centroid = allp.mean(axis=0)
        self.lo, self.hi = allp.min(axis=0), allp.max(axis=0)


class ContourStack(DataNode):
    """A body from planar sections (``{"type": "contours"}``).

    Parameters
    ----------
    sections : list of {"z": float, "loops": [[[x, y], ...], ...]}
        At least two, at distinct ``z`` (sorted here).
    epsilon : float, optional
        One smoothing length for every section (default: per section, SPEC-FORMAT).
    axis : {"x", "y", "z"}
        Normal of the section planes; in-plane coordinates are the next two in cyclic order.
    field : {"vertical", "centroids"}
        The slab field ``v'`` of the interpolation.
    """

    type = "contours"

    def __init__(self, sections, epsilon=None, axis="z", field="vertical", name=None):
        self.name = name
        if axis not in _AXES:
            raise DataError("axis", f"must be 'x', 'y' or 'z', got {axis!r}")
        if field not in ("vertical", "centroids"):
            raise DataError("field", f"must be 'vertical' or 'centroids', got {field!r}")
        if not isinstance(sections, list | tuple) or len(sections) < 2:
            raise DataError("sections", "needs at least 2 sections")
        secs = []
        for i, s in enumerate(sections):
            z = s["z"] if isinstance(s, dict) else s.z
            loops = s["loops"] if isinstance(s, dict) else s.loops
            if not np.isfinite(float(z)):
                raise DataError(f"sections[{i}].z", f"not finite: {z!r}")
            secs.append((float(z), i, loops))
        secs.sort(key=lambda t: t[0])
        for (z0, i0, _), (z1, i1, _) in zip(secs[:-1], secs[1:], strict=True):
            if z1 == z0:
                raise DataError(f"sections[{i1}].z", f"equal to sections[{i0}].z = {z0}")
        self.sections = [Section(z, lp, epsilon, f"sections[{i}]") for z, i, lp in secs]
        self.epsilon = max(s.eps for s in self.sections)
        self.axis = axis
        self.field_kind = field
        self._ix = _AXES[axis]
        self.z = np.array([s.z for s in self.sections])
        dz = np.diff(self.z)
        if field == "centroids":
            cen = np.array([s.centroid for s in self.sections])
            self.vprime = np.diff(cen, axis=0) / dz[:, None]
        else:
            self.vprime = np.zeros((len(self.sections) - 1, 2))
        # clip box: the sections' in-plane box, swept along the field, grown by a margin; the
        # planes of the first and last section cap the stack
        lo2, hi2 = clip_box(
            np.min([s.lo for s in self.sections], axis=0),
            np.max([s.hi for s in self.sections], axis=0),
            self.epsilon,
        )
        lo, hi = np.empty(3), np.empty(3)
        i0, i1, it = self._ix
        lo[[i0, i1]], hi[[i0, i1]] = lo2, hi2
        lo[it], hi[it] = self.z[0], self.z[-1]
        self.lo, self.hi = lo, hi
        self.samples = sample_rows(
            np.concatenate([self._to_global(s.points, s.z) for s in self.sections], axis=0)
        )

    def _to_global(self, p2: FloatArray, z: float) -> FloatArray:
        out = np.empty((p2.shape[0], 3))
        i0, i1, it = self._ix
        out[:, i0], out[:, i1], out[:, it] = p2[:, 0], p2[:, 1], z
        return out

    def _field(self, x, grad):
        i0, i1, it = self._ix
        xp = x[:, [i0, i1]]
        t = np.clip(x[:, it], self.z[0], self.z[-1])
        slab = np.clip(np.searchsorted(self.z, t, side="right") - 1, 0, len(self.z) - 2)
        n = x.shape[0]
        u = np.empty(n)
        g = np.zeros((n, 3)) if grad else None
        inside = (x[:, it] >= self.z[0]) & (x[:, it] <= self.z[-1])
        for k in np.unique(slab):
            rows = np.flatnonzero(slab == k)
            z0, z1 = self.z[k], self.z[k + 1]
            dz = z1 - z0
            tk = t[rows]
            s = (tk - z0) / dz
            vp = self.vprime[k]
            y0 = xp[rows] - (tk - z0)[:, None] * vp
            y1 = xp[rows] + (z1 - tk)[:, None] * vp
            lower, upper = self.sections[k].field, self.sections[k + 1].field
            if grad:
                u0, g0 = lower.value_grad(y0)
                u1, g1 = upper.value_grad(y1)
                gin = (1.0 - s)[:, None] * g0 + s[:, None] * g1
                g[rows, i0] = gin[:, 0]
                g[rows, i1] = gin[:, 1]
                gt = (u1 - u0) / dz - gin @ vp
                g[rows, it] = np.where(inside[rows], gt, 0.0)
            else:
                u0 = lower.value(y0)
                u1 = upper.value(y1)
            u[rows] = (1.0 - s) * u0 + s * u1
        return u, g
