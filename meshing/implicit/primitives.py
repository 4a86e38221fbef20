"""Primitive implicit functions with analytic gradients (ALGORITHM.md section 1, SPEC-FORMAT.md).

Each primitive is a maximum of one to three smooth *pieces* ``u = max_j v_j(x)``; ``_pieces``
returns their values ``(n, P)`` and gradients ``(n, P, 3)``, from which the base machinery derives
the active branch and the active sets. Rotationally symmetric primitives work with the axial
coordinate ``t = (x - c).a`` and the radial vector ``w = (x - c) - t a``, ``r = |w|``, so an
arbitrary axis needs no rotation matrix; ``w/r`` is replaced by a fixed unit vector normal to the
axis where ``r`` vanishes.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from meshing._typing import FloatArray
from meshing.implicit.base import K_ACTIVE, Implicit, select_active

_TINY = 1e-300


def _vec3(v: npt.ArrayLike, name: str) -> FloatArray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"`{name}` must be 3 finite numbers, got {v!r}")
    return a


def _unit(v: npt.ArrayLike, name: str) -> FloatArray:
    a = _vec3(v, name)
    n = float(np.linalg.norm(a))
    if n == 0.0:
        raise ValueError(f"`{name}` must be non-zero")
    return a / n


def _positive(v: float, name: str) -> float:
    v = float(v)
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"`{name}` must be > 0, got {v!r}")
    return v


def perpendicular(a: FloatArray) -> FloatArray:
    """A unit vector normal to the unit vector ``a : (3,)``."""
    e = np.zeros(3)
    e[int(np.argmin(np.abs(a)))] = 1.0
    p = e - (e @ a) * a
    return p / np.linalg.norm(p)


def _radial(x: FloatArray, c: FloatArray, a: FloatArray, e_perp: FloatArray):
    """Axial coordinate ``t (n,)``, radius ``r (n,)`` and radial unit vector ``w/r (n, 3)``."""
    d = x - c
    t = d @ a
    w = d - t[:, None] * a
    r = np.sqrt(np.einsum("ij,ij->i", w, w))
    ok = r > 1e-14 * (1.0 + np.abs(t))
    wr = np.where(ok[:, None], w / np.where(ok, r, 1.0)[:, None], e_perp)
    return t, r, wr


def _axial(x: FloatArray, c: FloatArray, a: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Axial coordinate ``t (n,)`` and radius ``r (n,)``, value path only (no ``w`` array)."""
    d = x - c
    t = d @ a
    r2 = np.einsum("ij,ij->i", d, d)
    r2 -= t * t
    np.maximum(r2, 0.0, out=r2)
    return t, np.sqrt(r2, out=r2)


class Primitive(Implicit):
    """A primitive: one leaf, the maximum of its smooth pieces."""

    n_pieces = 1

    @property
    def _leaf_specs(self) -> list[tuple[Implicit, str | None]]:
        return [(self, self.name)]

    def _pieces(self, x: FloatArray) -> tuple[FloatArray, FloatArray]:
        raise NotImplementedError

    def lipschitz(self, lo, hi):
        # every primitive here is a max of pieces with |grad| <= 1 (the ellipsoid's
        # min(a) (x/a^2)/|x/a| included, since |x/a^2| <= |x/a| / min(a))
        return 1.0

    def _value(self, x: FloatArray) -> FloatArray:
        return self._pieces(x)[0].max(axis=1)

    def _grad(self, x: FloatArray):
        vals, grads = self._pieces(x)
        leaf = np.zeros(x.shape[0], dtype=np.int32)
        if vals.shape[1] == 1:
            return vals[:, 0], grads[:, 0], leaf
        j = np.argmax(vals, axis=1)
        rows = np.arange(x.shape[0])
        return vals[rows, j], grads[rows, j], leaf

    def _active(self, x: FloatArray, delta: float):
        vals, grads = self._pieces(x)
        n = x.shape[0]
        if vals.shape[1] == 1:
            au = np.full((n, K_ACTIVE), np.nan)
            au[:, 0] = vals[:, 0]
            ag = np.zeros((n, K_ACTIVE, 3))
            ag[:, 0] = grads[:, 0]
            al = np.full((n, K_ACTIVE), -1, dtype=np.int32)
            al[:, 0] = 0
            return vals[:, 0], grads[:, 0], np.zeros(n, dtype=np.int32), au, ag, al
        rows = np.arange(n)
        j = np.argmax(vals, axis=1)
        u, g = vals[rows, j], grads[rows, j]
        ids = np.zeros(vals.shape, dtype=np.int32)
        au, ag, al = select_active(u, vals, grads, ids, delta)
        return u, g, np.zeros(n, dtype=np.int32), au, ag, al


class Sphere(Primitive):
    """Ball ``|x - c| <= R``: ``u = |x - c| - R`` (the exact signed distance)."""

    type = "sphere"

    def __init__(self, center, radius, name: str | None = None) -> None:
        self.center = _vec3(center, "center")
        self.radius = _positive(radius, "radius")
        self.name = name

    def _value(self, x):
        d = x - self.center
        return np.sqrt(np.einsum("ij,ij->i", d, d)) - self.radius

    def _pieces(self, x):
        d = x - self.center
        r = np.sqrt(np.einsum("ij,ij->i", d, d))
        ok = r > 0
        g = np.where(ok[:, None], d / np.where(ok, r, 1.0)[:, None], np.array([0.0, 0.0, 1.0]))
        return (r - self.radius)[:, None], g[:, None, :]

    def bounds(self):
        return self.center - self.radius, self.center + self.radius


class Box(Primitive):
    """Axis-aligned box of full side lengths ``size``: ``u = max_i(|x_i - c_i| - s_i/2)``.

    The signed distance inside and in the slabs beside each face; outside, off the edges and
    corners, it is smaller than the distance (but within a factor sqrt(3) of it).
    """

    type = "box"
    n_pieces = 3

    def __init__(self, center, size, name: str | None = None) -> None:
        self.center = _vec3(center, "center")
        self.size = _vec3(size, "size")
        if not np.all(self.size > 0):
            raise ValueError(f"`size` must be > 0, got {size!r}")
        self.half = self.size / 2.0
        self.name = name

    def _value(self, x):
        return (np.abs(x - self.center) - self.half).max(axis=1)

    def _pieces(self, x):
        d = x - self.center
        vals = np.abs(d) - self.half
        sign = np.where(d >= 0, 1.0, -1.0)
        grads = sign[:, :, None] * np.eye(3)  # (n, 3 pieces, 3)
        return vals, grads

    def bounds(self):
        return self.center - self.half, self.center + self.half


class Cylinder(Primitive):
    """Finite cylinder centred at ``center``: ``u = max(r - R, |t| - H/2)``."""

    type = "cylinder"
    n_pieces = 2

    def __init__(self, center, axis, radius, height, name: str | None = None) -> None:
        self.center = _vec3(center, "center")
        self.axis = _unit(axis, "axis")
        self.radius = _positive(radius, "radius")
        self.height = _positive(height, "height")
        self.name = name
        self._perp = perpendicular(self.axis)

    def _value(self, x):
        t, r = _axial(x, self.center, self.axis)
        r -= self.radius
        np.abs(t, out=t)
        t -= self.height / 2.0
        return np.maximum(r, t, out=r)

    def _pieces(self, x):
        t, r, wr = _radial(x, self.center, self.axis, self._perp)
        vals = np.stack([r - self.radius, np.abs(t) - self.height / 2.0], axis=1)
        cap = np.where(t >= 0, 1.0, -1.0)[:, None] * self.axis
        return vals, np.stack([wr, cap], axis=1)

    def bounds(self):
        a = self.axis
        ext = 0.5 * self.height * np.abs(a) + self.radius * np.sqrt(np.clip(1.0 - a * a, 0.0, 1.0))
        return self.center - ext, self.center + ext


class Cone(Primitive):
    """Solid finite cone: base disc of radius R at ``base``, apex at ``base + H a``.

    ``u = max((H r + R t - R H)/sqrt(H^2 + R^2), -t)``; the lateral piece is the signed distance to
    the cone's generator line in the meridian half-plane. The apex is a conical point.
    """

    type = "cone"
    n_pieces = 2

    def __init__(self, base, axis, radius, height, name: str | None = None) -> None:
        self.base = _vec3(base, "base")
        self.axis = _unit(axis, "axis")
        self.radius = _positive(radius, "radius")
        self.height = _positive(height, "height")
        self.name = name
        self._perp = perpendicular(self.axis)
        self._slant = float(np.hypot(self.height, self.radius))

    def _lateral(self, t, r):
        h, rad = self.height, self.radius
        return (h * r + rad * t - rad * h) / self._slant

    def _value(self, x):
        t, r = _axial(x, self.base, self.axis)
        return np.maximum(self._lateral(t, r), -t)

    def _pieces(self, x):
        t, r, wr = _radial(x, self.base, self.axis, self._perp)
        vals = np.stack([self._lateral(t, r), -t], axis=1)
        g_lat = (self.height * wr + self.radius * self.axis) / self._slant
        g_base = np.broadcast_to(-self.axis, g_lat.shape)
        return vals, np.stack([g_lat, g_base], axis=1)

    def bounds(self):
        a = self.axis
        disc = self.radius * np.sqrt(np.clip(1.0 - a * a, 0.0, 1.0))
        apex = self.base + self.height * a
        return np.minimum(self.base - disc, apex), np.maximum(self.base + disc, apex)


class Torus(Primitive):
    """Solid torus: ``u = sqrt((r - R)^2 + t^2) - r0`` (the exact signed distance)."""

    type = "torus"

    def __init__(self, center, axis, major, minor, name: str | None = None) -> None:
        self.center = _vec3(center, "center")
        self.axis = _unit(axis, "axis")
        self.major = _positive(major, "major")
        self.minor = _positive(minor, "minor")
        if not self.major > self.minor:
            raise ValueError(f"`major` must be > `minor`, got {major!r} <= {minor!r}")
        self.name = name
        self._perp = perpendicular(self.axis)

    def _value(self, x):
        t, r = _axial(x, self.center, self.axis)
        r -= self.major
        return np.hypot(r, t) - self.minor

    def _pieces(self, x):
        t, r, wr = _radial(x, self.center, self.axis, self._perp)
        rho = r - self.major
        dist = np.hypot(rho, t)
        ok = dist > 0
        inv = 1.0 / np.where(ok, dist, 1.0)
        g = (rho * inv)[:, None] * wr + (t * inv)[:, None] * self.axis
        g = np.where(ok[:, None], g, wr)
        return (dist - self.minor)[:, None], g[:, None, :]

    def bounds(self):
        a = self.axis
        ext = self.major * np.sqrt(np.clip(1.0 - a * a, 0.0, 1.0)) + self.minor
        return self.center - ext, self.center + ext


class Ellipsoid(Primitive):
    """Axis-aligned solid ellipsoid: ``u = (|q| - 1) min(a)``, ``q = (x - c)/a``.

    Not a distance; ``|g|`` lies in ``[min a / max a, 1]`` near the surface.
    """

    type = "ellipsoid"

    def __init__(self, center, radii, name: str | None = None) -> None:
        self.center = _vec3(center, "center")
        self.radii = _vec3(radii, "radii")
        if not np.all(self.radii > 0):
            raise ValueError(f"`radii` must be > 0, got {radii!r}")
        self.name = name
        self._amin = float(self.radii.min())

    def _value(self, x):
        q = (x - self.center) / self.radii
        return (np.sqrt(np.einsum("ij,ij->i", q, q)) - 1.0) * self._amin

    def _pieces(self, x):
        q = (x - self.center) / self.radii
        s = np.sqrt(np.einsum("ij,ij->i", q, q))
        ok = s > 0
        g = self._amin * (q / self.radii) / np.where(ok, s, 1.0)[:, None]
        g = np.where(ok[:, None], g, np.array([0.0, 0.0, 1.0]))
        return ((s - 1.0) * self._amin)[:, None], g[:, None, :]

    def bounds(self):
        return self.center - self.radii, self.center + self.radii


class Halfspace(Primitive):
    """``{x : n.(x - p) <= 0}``: ``u = n.(x - p)`` with ``|n| = 1`` (the exact signed distance).

    The box is unbounded, except on the one side that an axis-aligned normal bounds.
    """

    type = "halfspace"

    def __init__(self, point, normal, name: str | None = None) -> None:
        self.point = _vec3(point, "point")
        self.normal = _unit(normal, "normal")
        self.name = name

    def _value(self, x):
        return (x - self.point) @ self.normal

    def _pieces(self, x):
        u = (x - self.point) @ self.normal
        g = np.broadcast_to(self.normal, (x.shape[0], 3))
        return u[:, None], g[:, None, :]

    def bounds(self):
        lo = np.full(3, -np.inf)
        hi = np.full(3, np.inf)
        nz = np.flatnonzero(self.normal != 0)
        if nz.size == 1:
            i = int(nz[0])
            if self.normal[i] > 0:
                hi[i] = self.point[i]
            else:
                lo[i] = self.point[i]
        return lo, hi
