"""Placement transforms (ALGORITHM.md section 1).

A transformed body ``A(Omega)`` has ``u_A(y) = s u(x)`` with ``x = A^-1 y`` and gradient
``s J^T grad u(x)``, ``J = dx/dy``. Each transform maps the query points into the child's frame
(``_map``), evaluates the child there, and pulls the gradients back (``_pull``), including the
gradients of the active pieces.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from meshing._typing import FloatArray
from meshing.implicit.base import Implicit
from meshing.implicit.primitives import _positive, _unit, _vec3


class Transform(Implicit):
    """One child, a point map into its frame and a value factor ``scale``."""

    scale = 1.0

    def __init__(self, child: Implicit, name: str | None = None) -> None:
        self.child = child
        self.name = name

    @property
    def _leaf_specs(self):
        return [(p, nm if nm is not None else self.name) for p, nm in self.child._leaf_specs]

    def _map(self, y: FloatArray) -> tuple[FloatArray, object]:
        """Child-frame points ``x (n, 3)`` and whatever ``_pull`` needs."""
        raise NotImplementedError

    def _pull(self, g: FloatArray, aux: object) -> FloatArray:
        """World gradients from child gradients ``g : (n, 3)`` or ``(n, K, 3)`` (``J^T g``)."""
        raise NotImplementedError

    def _value(self, y):
        x, _ = self._map(y)
        return self.scale * self.child._value(x)

    def _grad(self, y):
        x, aux = self._map(y)
        u, g, leaf = self.child._grad(x)
        return self.scale * u, self._pull(g, aux), leaf

    def _active(self, y, delta):
        x, aux = self._map(y)
        u, g, leaf, au, ag, al = self.child._active(x, delta / self.scale)
        return self.scale * u, self._pull(g, aux), leaf, self.scale * au, self._pull(ag, aux), al


class Translate(Transform):
    """``u(y - offset)``."""

    type = "translate"

    def __init__(self, child: Implicit, offset: npt.ArrayLike, name: str | None = None) -> None:
        super().__init__(child, name)
        self.offset = _vec3(offset, "offset")

    def _map(self, y):
        return y - self.offset, None

    def _pull(self, g, aux):
        return g

    def bounds(self):
        lo, hi = self.child.bounds()
        return lo + self.offset, hi + self.offset

    def lipschitz(self, lo, hi):
        return self.child.lipschitz(lo - self.offset, hi - self.offset)


def rotation_matrix(axis: npt.ArrayLike, angle_deg: float) -> FloatArray:
    """(3, 3) right-handed rotation by ``angle_deg`` degrees about ``axis`` (Rodrigues)."""
    a = _unit(axis, "axis")
    th = np.radians(float(angle_deg))
    k = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    return np.eye(3) + np.sin(th) * k + (1.0 - np.cos(th)) * (k @ k)


def affine_box(
    mat: FloatArray, center: FloatArray, lo: FloatArray, hi: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Box of ``{mat (x - center) + center : lo <= x <= hi}`` by interval arithmetic.

    Equal to the box of the 8 transformed corners for a finite box; entries of ``mat`` below
    1e-12 in magnitude are treated as zero against an infinite interval (``0 * inf``).
    """
    lo_r, hi_r = lo - center, hi - center
    a = mat * lo_r[None, :]
    b = mat * hi_r[None, :]
    small = np.abs(mat) < 1e-12
    inf_col = ~np.isfinite(lo_r) | ~np.isfinite(hi_r)
    zero = small & inf_col[None, :]
    a = np.where(zero | (mat == 0), 0.0, a)
    b = np.where(zero | (mat == 0), 0.0, b)
    return center + np.minimum(a, b).sum(axis=1), center + np.maximum(a, b).sum(axis=1)


class Rotate(Transform):
    """Rotation by ``angle`` degrees about ``axis`` through ``center``: ``u(R^T (y - c) + c)``."""

    type = "rotate"

    def __init__(
        self,
        child: Implicit,
        axis: npt.ArrayLike,
        angle: float,
        center: npt.ArrayLike | None = None,
        name: str | None = None,
    ) -> None:
        super().__init__(child, name)
        self.axis = _unit(axis, "axis")
        self.angle = float(angle)
        self.center = np.zeros(3) if center is None else _vec3(center, "center")
        self.matrix = rotation_matrix(self.axis, self.angle)

    def _map(self, y):
        # rows: x = R^T (y - c) + c  <=>  x_row = (y - c) @ R + c
        return (y - self.center) @ self.matrix + self.center, None

    def _pull(self, g, aux):
        return g @ self.matrix.T

    def bounds(self):
        lo, hi = self.child.bounds()
        return affine_box(self.matrix, self.center, lo, hi)

    def lipschitz(self, lo, hi):
        return self.child.lipschitz(*affine_box(self.matrix.T, self.center, lo, hi))


class Scale(Transform):
    """Uniform scaling about the origin: ``factor * u(y / factor)`` (keeps ``|g|``)."""

    type = "scale"

    def __init__(self, child: Implicit, factor: float, name: str | None = None) -> None:
        super().__init__(child, name)
        self.factor = _positive(factor, "factor")
        self.scale = self.factor

    def _map(self, y):
        return y / self.factor, None

    def _pull(self, g, aux):
        return g

    def bounds(self):
        lo, hi = self.child.bounds()
        return lo * self.factor, hi * self.factor

    def lipschitz(self, lo, hi):
        return self.child.lipschitz(lo / self.factor, hi / self.factor)


_TWIST_AXES = {"x": (1, 2, 0), "y": (2, 0, 1), "z": (0, 1, 2)}
"""Cyclic (p, q, t) permutations: the twist is about t, right-handed in the (p, q) plane."""


class Twist(Transform):
    """Twist about a coordinate axis through the origin at ``rate`` degrees per unit length.

    The child is evaluated at the point rotated by ``-k t`` about the axis, ``k = radians(rate)``,
    ``t`` the coordinate along it. In the cyclic frame ``(p, q, t)`` of the axis (ALGORITHM.md
    section 1, written there for t = x3): ``x_p = c p - s q``, ``x_q = s p + c q``, ``x_t = t``
    with ``c, s = cos, sin(-k t)``, and the gradient
    ``grad_y = (c g_p + s g_q, -s g_p + c g_q, g_t + k (x_q g_p - x_p g_q))``.

    ``|grad_y| / |g|`` lies between ``1/sigma`` and ``sigma = (k r + sqrt(k^2 r^2 + 4))/2``.
    """

    type = "twist"

    def __init__(self, child: Implicit, axis: str, rate: float, name: str | None = None) -> None:
        super().__init__(child, name)
        if axis not in _TWIST_AXES:
            raise ValueError(f"`axis` must be one of 'x', 'y', 'z', got {axis!r}")
        self.axis = axis
        self.rate = float(rate)
        if not np.isfinite(self.rate):
            raise ValueError(f"`rate` must be finite, got {rate!r}")
        self.k = np.radians(self.rate)
        self.perm = _TWIST_AXES[axis]

    def _map(self, y):
        ip, iq, it = self.perm
        p, q, t = y[:, ip], y[:, iq], y[:, it]
        th = -self.k * t
        c, s = np.cos(th), np.sin(th)
        x = np.zeros_like(y)
        x[:, ip] = c * p - s * q
        x[:, iq] = s * p + c * q
        x[:, it] = t
        return x, (c, s, x[:, ip], x[:, iq])

    def _pull(self, g, aux):
        c, s, xp, xq = aux
        if g.ndim == 3:
            c, s, xp, xq = c[:, None], s[:, None], xp[:, None], xq[:, None]
        ip, iq, it = self.perm
        gp, gq, gt = g[..., ip], g[..., iq], g[..., it]
        out = np.zeros_like(g)
        out[..., ip] = c * gp + s * gq
        out[..., iq] = -s * gp + c * gq
        out[..., it] = gt + self.k * (xq * gp - xp * gq)
        return out

    def _disc_box(self, lo, hi):
        """Box containing ``[lo, hi]`` rotated by any angle about the axis."""
        ip, iq, it = self.perm
        out_lo, out_hi = np.zeros(3), np.zeros(3)
        out_lo[it], out_hi[it] = lo[it], hi[it]
        with np.errstate(invalid="ignore"):
            rad = float(np.max(np.hypot(np.array([lo[ip], hi[ip]])[:, None], [lo[iq], hi[iq]])))
        out_lo[ip] = out_lo[iq] = -rad
        out_hi[ip] = out_hi[iq] = rad
        return out_lo, out_hi, rad

    def lipschitz(self, lo, hi):
        child_lo, child_hi, rad = self._disc_box(lo, hi)
        kr = abs(self.k) * rad
        sigma = 0.5 * (kr + np.sqrt(kr * kr + 4.0))
        return sigma * self.child.lipschitz(child_lo, child_hi)

    def bounds(self):
        lo, hi = self.child.bounds()
        if self.k == 0.0:
            return lo.copy(), hi.copy()
        return self._disc_box(lo, hi)[:2]
