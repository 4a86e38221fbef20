"""Element kernels of the moving-least-squares approximants (ALGORITHM.md sections 8 and 9).

Every data node is a weighted average of linear functions, one per element ``j`` (a point, a
contour segment or a triangle), with the weight ``W_j(x) = int_{T_j} w(|x - y|) dy`` and
``w(r) = 1/(r^2 + eps^2)^2``::

    u_eps(x) = N(x) / D(x),   N = sum_j W_j(x) (n_j . x - o_j),   D = sum_j W_j(x)

where ``n_j`` is the outward unit normal and ``o_j = n_j . c_j``. This module holds the per-element
weights and their gradients, compiled with numba:

- points (3-D): ``W = a w(|x - p|)``;
- segments (2-D): ``W = l^-3 I2(K1, K2)`` with the hybrid evaluation of I2 (8- or 16-point Gauss
  far from the pole, a series near the line extension, the cancellation-free closed form
  otherwise); the gradient is analytic on the Gauss branch, a central difference (step
  ``1e-3 eps``, about 1e-7 relative) near the pole;
- triangles (3-D): the closed form ``W = sum_edges d_e/(2 a^2 R) atan2(...)`` with an analytic
  gradient (in-plane part by the divergence theorem as line integrals over the edges, normal part by
  differentiating the closed form in ``a``), and the 7-point degree-5 Dunavant rule beyond three
  diameters (cheaper, and the closed form loses digits far away);
- the solid angle of a triangle (Van Oosterom and Strackee) for winding numbers.

All functions take scalars or small views and allocate nothing, so the tree walk of
:mod:`meshing.reconstruct.tree` can call them in its inner loop.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

__all__ = [
    "DUNAVANT_BARY",
    "DUNAVANT_W",
    "GAUSS3_T",
    "GAUSS3_W",
    "seg_i2",
    "segment_weight",
    "solid_angle",
    "triangle_weight",
]

_GX, _GW = np.polynomial.legendre.leggauss(16)
GAUSS16_T = 0.5 * (_GX + 1.0)
"""16 Gauss-Legendre nodes on [0, 1]."""
GAUSS16_W = 0.5 * _GW
"""Their weights (sum 1)."""

_G8X, _G8W = np.polynomial.legendre.leggauss(8)
GAUSS8_T = 0.5 * (_G8X + 1.0)
"""8 Gauss-Legendre nodes on [0, 1], for poles farther than ``FAR_POLE`` from the segment."""
GAUSS8_W = 0.5 * _G8W

FAR_POLE = 3.0
"""Pole distance (in segment lengths) beyond which 8 Gauss points reach 1e-12 relative
(the error falls like ``(rho + sqrt(1 + rho^2))^(-2n)``)."""

_G3X, _G3W = np.polynomial.legendre.leggauss(3)
GAUSS3_T = 0.5 * (_G3X + 1.0)
"""3 Gauss-Legendre nodes on [0, 1] (the mean of a contour's u over its segments)."""
GAUSS3_W = 0.5 * _G3W

_A1, _B1 = 0.059715871789770, 0.470142064105115
_A2, _B2 = 0.797426985353087, 0.101286507323456
DUNAVANT_BARY = np.array(
    [
        [1 / 3, 1 / 3, 1 / 3],
        [_A1, _B1, _B1],
        [_B1, _A1, _B1],
        [_B1, _B1, _A1],
        [_A2, _B2, _B2],
        [_B2, _A2, _B2],
        [_B2, _B2, _A2],
    ]
)
"""(7, 3) barycentric points of Dunavant's 7-point rule, exact for degree 5."""
DUNAVANT_W = np.array([0.225] + [0.132394152788506] * 3 + [0.125939180544827] * 3)
"""(7,) its weights (sum 1)."""

FAR_DIAMETERS = 3.0
"""A triangle farther than this many diameters from x is integrated by the Dunavant rule
(relative error measured 1.2e-5 at 3 diameters, 2e-6 at 4; the closed form is slower)."""

_FD_REL = 1e-3
"""Central-difference step of the segment gradient, relative to eps."""

_JIT = dict(cache=True, nogil=True, fastmath=False)


@nb.njit(**_JIT)
def seg_i2(k1: float, k2: float) -> float:
    """``I2 = int_0^1 dt / ((t + K1)^2 + K2)^2`` for ``K2 > 0``, robust everywhere.

    The pole of the integrand sits at ``t* = -K1`` at the distance ``sqrt(K2)`` off the real line;
    ``rho`` is its distance to ``[0, 1]``.
    """
    ts = -k1
    if ts < 0.0:
        dt = -ts
    elif ts > 1.0:
        dt = ts - 1.0
    else:
        dt = 0.0
    rho = math.sqrt(dt * dt + k2)
    if rho >= FAR_POLE:
        s = 0.0
        for g in range(8):
            q = (GAUSS8_T[g] + k1) ** 2 + k2
            s += GAUSS8_W[g] / (q * q)
        return s
    if rho >= 0.5:
        s = 0.0
        for g in range(16):
            q = (GAUSS16_T[g] + k1) ** 2 + k2
            s += GAUSS16_W[g] / (q * q)
        return s
    if dt > 0.0 and k2 < 0.25 * dt * dt:
        # (s^2 + K2)^-2 = s^-4 sum (-1)^m (m+1) (K2/s^2)^m, integrated over s in [dt, dt + 1]
        s1 = dt
        s2 = dt + 1.0
        total = 0.0
        k2m = 1.0
        p1 = s1**-3
        p2 = s2**-3
        r1 = 1.0 / (s1 * s1)
        r2 = 1.0 / (s2 * s2)
        for m in range(40):
            term = (m + 1) * k2m * (p1 - p2) / (3 + 2 * m)
            total += term if m % 2 == 0 else -term
            k2m *= k2
            p1 *= r1
            p2 *= r2
        return total
    sk = math.sqrt(k2)
    xa = k1 / sk
    xb = (1.0 + k1) / sk
    d = 1.0 / sk
    ang = math.atan2(d, 1.0 + xa * xb)
    rat = d * (1.0 - xa * xb) / ((1.0 + xa * xa) * (1.0 + xb * xb))
    return (ang + rat) / (2.0 * k2 * sk)


@nb.njit(**_JIT)
def _segment_k(x0, x1, a0, a1, b0, b1, eps):
    """``K1, K2`` of the segment ``[a, b]`` at ``x``, with ``d = b - a``, ``l^2`` and the cross
    product ``d x (a - x)`` (the cancellation-free form of ALGORITHM.md section 8)."""
    d0 = b0 - a0
    d1 = b1 - a1
    l2 = d0 * d0 + d1 * d1
    e0 = a0 - x0
    e1 = a1 - x1
    cross = d0 * e1 - d1 * e0
    k1 = (d0 * e0 + d1 * e1) / l2
    k2 = (cross * cross / l2 + eps * eps) / l2
    return k1, k2, l2, cross, d0, d1


@nb.njit(**_JIT)
def _segment_w(x0: float, x1: float, a0: float, a1: float, b0: float, b1: float, eps: float):
    k1, k2, l2, _, _, _ = _segment_k(x0, x1, a0, a1, b0, b1, eps)
    return seg_i2(k1, k2) / (l2 * math.sqrt(l2))


@nb.njit(**_JIT)
def segment_weight(x0, x1, a0, a1, b0, b1, eps, grad):
    """``W`` of the segment ``[a, b]`` at the 2-D point ``x``, and ``grad W`` into ``grad (2,)``.

    Where I2 is a Gauss sum (the pole at least 0.5 segment lengths away) the gradient is the
    Gauss sum of the integrand's gradient, ``-2 q^-3 dq/dx`` with ``q = (t + K1)^2 + K2``;
    nearer, a central difference of step ``1e-3 eps``.
    """
    k1, k2, l2, cross, d0, d1 = _segment_k(x0, x1, a0, a1, b0, b1, eps)
    ts = -k1
    dt = -ts if ts < 0.0 else (ts - 1.0 if ts > 1.0 else 0.0)
    rho = math.sqrt(dt * dt + k2)
    if rho >= 0.5:
        # dK1/dx = -d / l^2, dK2/dx = 2 cross dcross/dx / l^4 with dcross/dx = (d1, -d0)
        dk1_0 = -d0 / l2
        dk1_1 = -d1 / l2
        c4 = 2.0 * cross / (l2 * l2)
        dk2_0 = c4 * d1
        dk2_1 = -c4 * d0
        s = 0.0
        g0 = 0.0
        g1 = 0.0
        far = rho >= FAR_POLE
        for g in range(8 if far else 16):
            t = GAUSS8_T[g] if far else GAUSS16_T[g]
            wg = GAUSS8_W[g] if far else GAUSS16_W[g]
            tk = t + k1
            q = tk * tk + k2
            iq2 = wg / (q * q)
            s += iq2
            c = -2.0 * iq2 / q
            g0 += c * (2.0 * tk * dk1_0 + dk2_0)
            g1 += c * (2.0 * tk * dk1_1 + dk2_1)
        scale = 1.0 / (l2 * math.sqrt(l2))
        grad[0] = g0 * scale
        grad[1] = g1 * scale
        return s * scale
    w = _segment_w(x0, x1, a0, a1, b0, b1, eps)
    h = _FD_REL * eps
    grad[0] = (
        _segment_w(x0 + h, x1, a0, a1, b0, b1, eps) - _segment_w(x0 - h, x1, a0, a1, b0, b1, eps)
    ) / (2.0 * h)
    grad[1] = (
        _segment_w(x0, x1 + h, a0, a1, b0, b1, eps) - _segment_w(x0, x1 - h, a0, a1, b0, b1, eps)
    ) / (2.0 * h)
    return w


@nb.njit(**_JIT)
def segment_value(x0, x1, a0, a1, b0, b1, eps):
    """``W`` of the segment ``[a, b]`` at the 2-D point ``x`` (no gradient)."""
    return _segment_w(x0, x1, a0, a1, b0, b1, eps)


@nb.njit(**_JIT)
def _prim_f(s: float, r: float) -> float:
    """Antiderivative of ``1/(s^2 + R^2)^2`` in ``s``."""
    r2 = r * r
    return s / (2.0 * r2 * (s * s + r2)) + math.atan(s / r) / (2.0 * r2 * r)


@nb.njit(**_JIT)
def triangle_weight(x, p, q, r, nrm, eps, grad, want_grad):
    """Closed-form ``W = int_T w(|x - y|) dA`` of the triangle ``(p, q, r)``, unit normal ``nrm``.

    Parameters
    ----------
    x, p, q, r, nrm : (3,) float
        The point, the vertices (counter-clockwise about ``nrm``) and the unit normal.
    grad : (3,) float
        Receives ``grad_x W`` when ``want_grad``.
    """
    z = (x[0] - p[0]) * nrm[0] + (x[1] - p[1]) * nrm[1] + (x[2] - p[2]) * nrm[2]
    a2 = z * z + eps * eps
    a = math.sqrt(a2)
    xp0 = x[0] - z * nrm[0]
    xp1 = x[1] - z * nrm[1]
    xp2 = x[2] - z * nrm[2]
    w = 0.0
    dwda = 0.0
    g0 = 0.0
    g1 = 0.0
    g2 = 0.0
    for e in range(3):
        if e == 0:
            A, B = p, q
        elif e == 1:
            A, B = q, r
        else:
            A, B = r, p
        t0 = B[0] - A[0]
        t1 = B[1] - A[1]
        t2 = B[2] - A[2]
        ln = math.sqrt(t0 * t0 + t1 * t1 + t2 * t2)
        if ln == 0.0:
            continue
        t0 /= ln
        t1 /= ln
        t2 /= ln
        # m = n x t points into the triangle
        m0 = nrm[1] * t2 - nrm[2] * t1
        m1 = nrm[2] * t0 - nrm[0] * t2
        m2 = nrm[0] * t1 - nrm[1] * t0
        de = (xp0 - A[0]) * m0 + (xp1 - A[1]) * m1 + (xp2 - A[2]) * m2
        sa = (A[0] - xp0) * t0 + (A[1] - xp1) * t1 + (A[2] - xp2) * t2
        sb = (B[0] - xp0) * t0 + (B[1] - xp1) * t1 + (B[2] - xp2) * t2
        R2 = de * de + a2
        R = math.sqrt(R2)
        phi = math.atan2((sb - sa) * R, R2 + sa * sb)
        w += de * phi / (2.0 * a2 * R)
        if want_grad:
            dphi_dr = -sb / (R2 + sb * sb) + sa / (R2 + sa * sa)
            dwda += de * (
                phi * (-1.0 / (a2 * a * R) - 0.5 / (a * R2 * R)) + dphi_dr * a / (2.0 * a2 * R2)
            )
            line = _prim_f(sb, R) - _prim_f(sa, R)
            g0 += m0 * line
            g1 += m1 * line
            g2 += m2 * line
    if want_grad:
        dz = dwda * z / a
        grad[0] = g0 + dz * nrm[0]
        grad[1] = g1 + dz * nrm[1]
        grad[2] = g2 + dz * nrm[2]
    return w


@nb.njit(**_JIT)
def triangle_weight_far(x, p, q, r, area, eps, grad, want_grad):
    """``W`` of a far triangle by the 7-point Dunavant rule (``grad`` as in triangle_weight)."""
    w = 0.0
    g0 = 0.0
    g1 = 0.0
    g2 = 0.0
    e2 = eps * eps
    for k in range(7):
        b0 = DUNAVANT_BARY[k, 0]
        b1 = DUNAVANT_BARY[k, 1]
        b2 = DUNAVANT_BARY[k, 2]
        d0 = x[0] - (b0 * p[0] + b1 * q[0] + b2 * r[0])
        d1 = x[1] - (b0 * p[1] + b1 * q[1] + b2 * r[1])
        d2 = x[2] - (b0 * p[2] + b1 * q[2] + b2 * r[2])
        s = d0 * d0 + d1 * d1 + d2 * d2 + e2
        wk = DUNAVANT_W[k] / (s * s)
        w += wk
        if want_grad:
            c = -4.0 * wk / s
            g0 += c * d0
            g1 += c * d1
            g2 += c * d2
    if want_grad:
        grad[0] = area * g0
        grad[1] = area * g1
        grad[2] = area * g2
    return area * w


@nb.njit(**_JIT)
def solid_angle(x, p, q, r) -> float:
    """Signed solid angle of the triangle ``(p, q, r)`` seen from ``x`` (positive when ``x`` is
    behind it, on the side opposite to its right-hand normal)."""
    a0 = p[0] - x[0]
    a1 = p[1] - x[1]
    a2 = p[2] - x[2]
    b0 = q[0] - x[0]
    b1 = q[1] - x[1]
    b2 = q[2] - x[2]
    c0 = r[0] - x[0]
    c1 = r[1] - x[1]
    c2 = r[2] - x[2]
    la = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
    lb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
    lc = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    det = a0 * (b1 * c2 - b2 * c1) - a1 * (b0 * c2 - b2 * c0) + a2 * (b0 * c1 - b1 * c0)
    ab = a0 * b0 + a1 * b1 + a2 * b2
    ac = a0 * c0 + a1 * c1 + a2 * c2
    bc = b0 * c0 + b1 * c1 + b2 * c2
    return 2.0 * math.atan2(det, la * lb * lc + ab * lc + ac * lb + bc * la)
