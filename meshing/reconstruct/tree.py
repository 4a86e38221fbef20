"""A bounding-ball tree over the elements of a data node, and its far-field evaluation.

The weights ``w(r) = (r^2 + eps^2)^-2`` decay only like ``r^-4``, so on a surface the far elements
together still shift ``u`` by about ``eps^2 / r0`` (``r0`` the near radius): they cannot be
dropped. Like a Barnes-Hut tree, the walk replaces a cluster ``C`` of elements by a Taylor
expansion of ``w(x - y)`` about its area centroid ``c`` once its radius ``rho`` is small against
``sqrt(|x - c|^2 + eps^2)`` (the distance to the complex singularity of ``w``):

- ``D_C = A w + H:Q / 2`` (the first moment vanishes about the centroid: error O(theta^3)),
- ``N_C = w (P.d - m) - grad w . (M d) + grad w . T2 + H:(T3 d)/2`` (error O(theta^3)),

with ``d = x - c``, ``A = sum a_j``, ``P = sum a_j n_j``, ``m = sum a_j n_j.(c_j - c)``,
``M = sum a_j (c_j - c) n_j^T`` and ``Q`` the second moment of the elements about ``c`` (their own
spread included), ``T2 = sum a_j (c_j - c) n_j.(c_j - c)`` and
``T3 = sum (a_j (c_j - c)(c_j - c)^T + Cov_j) (x) n_j``. Gradients are analytic. Measured on a
40k-triangle sphere (eps = 0.05 R): near-surface error of u 3e-4 R at theta = 0.5, 3e-5 R at
0.3. The same tree evaluates generalized winding numbers with the dipole
``P.(c - x)/|c - x|^3`` per far cluster (orientation repair of soups).

Elements (arrays in tree order, ``D`` = 2 or 3):

- ``kind``: 0 points (3-D), 1 segments (2-D), 2 triangles (3-D);
- ``geo (m, k, D)``: the point, the segment's ends or the triangle's vertices;
- ``nrm (m, D)`` unit normals, ``meas (m,)`` weights, lengths or areas, ``ctr (m, D)`` centroids.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from meshing._typing import FloatArray, IntArray
from meshing.reconstruct.kernels import (
    FAR_DIAMETERS,
    segment_value,
    segment_weight,
    solid_angle,
    triangle_weight,
    triangle_weight_far,
)

__all__ = ["THETA", "ElementTree", "build_tree"]

POINTS, SEGMENTS, TRIANGLES = 0, 1, 2
"""Element kinds."""

THETA = 0.5
"""Default opening ratio: a cluster of radius rho is expanded when rho < theta sqrt(r^2 + eps^2)."""

THETA_WINDING = 0.5
"""Opening ratio of the winding-number walk (rho < theta r)."""

LEAF_SIZE = 8
"""Elements per leaf."""

_JIT = dict(cache=True, nogil=True, fastmath=False)
_STACK = 256


@dataclass(frozen=True)
class ElementTree:
    """Elements in tree order and the tree over them (see the module docstring).

    Node arrays have one row per node; node 0 is the root; ``left = right = -1`` on leaves, whose
    elements are ``start .. end - 1``.
    """

    kind: int
    dim: int
    geo: FloatArray
    nrm: FloatArray
    meas: FloatArray
    ctr: FloatArray
    off: FloatArray
    diam: FloatArray
    order: IntArray
    start: IntArray
    end: IntArray
    left: IntArray
    right: IntArray
    cent: FloatArray
    rad: FloatArray
    A: FloatArray
    P: FloatArray
    m: FloatArray
    M: FloatArray
    Q: FloatArray
    T2: FloatArray
    T3: FloatArray

    @property
    def size(self) -> int:
        return int(self.meas.shape[0])

    # ------------------------------------------------------------------------------------
    def mls(self, x: FloatArray, eps: float, *, grad: bool = True, theta: float = THETA):
        """``N (n,), D (n,), grad N (n, D), grad D (n, D)`` at ``x (n, D)``."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        n = x.shape[0]
        out_n = np.zeros(n)
        out_d = np.zeros(n)
        gn = np.zeros((n, self.dim) if grad else (1, self.dim))
        gd = np.zeros_like(gn)
        _mls_walk(
            x, self.kind, self.geo, self.nrm, self.meas, self.off, self.ctr, self.diam,
            self.start, self.end, self.left, self.right, self.cent, self.rad,
            self.A, self.P, self.m, self.M, self.Q, self.T2, self.T3,
            float(eps), float(theta), bool(grad), out_n, out_d, gn, gd,
        )  # fmt: skip
        return out_n, out_d, gn, gd

    def winding(self, x: FloatArray, *, theta: float = THETA_WINDING) -> FloatArray:
        """Generalized winding numbers ``(n,)`` of the (triangle) elements at ``x (n, 3)``."""
        if self.kind != TRIANGLES:
            raise ValueError("winding numbers are defined for triangles only")
        x = np.ascontiguousarray(x, dtype=np.float64)
        out = np.zeros(x.shape[0])
        _winding_walk(
            x, self.geo, self.start, self.end, self.left, self.right, self.cent, self.rad,
            self.P, float(theta), out,
        )  # fmt: skip
        return out


def _covariance(geo: FloatArray, ctr: FloatArray, meas: FloatArray, kind: int) -> FloatArray:
    """``(m, D, D)``: ``int_T (y - c)(y - c)^T dA`` of each element about its centroid."""
    dv = geo - ctr[:, None, :]
    outer = np.einsum("mka,mkb->mab", dv, dv)
    factor = {POINTS: 0.0, SEGMENTS: 1.0 / 6.0, TRIANGLES: 1.0 / 12.0}[kind]
    return factor * meas[:, None, None] * outer


def build_tree(
    kind: int, geo: FloatArray, nrm: FloatArray, meas: FloatArray, leaf_size: int = LEAF_SIZE
) -> ElementTree:
    """Sort the elements into a median-split tree and compute the node moments.

    Parameters
    ----------
    kind : int
        ``POINTS``, ``SEGMENTS`` or ``TRIANGLES``.
    geo : (m, k, D) float
        Element vertices.
    nrm : (m, D) float
        Unit normals.
    meas : (m,) float
        Positive weights (areas, lengths).
    """
    geo = np.ascontiguousarray(geo, dtype=np.float64)
    m_el, _, dim = geo.shape
    if m_el == 0:
        raise ValueError("no elements")
    ctr = geo.mean(axis=1)
    # median splits along the widest axis of the centroids, breadth first
    order = np.arange(m_el)
    starts, ends, lefts, rights = [0], [m_el], [-1], [-1]
    queue = [0]
    while queue:
        node = queue.pop()
        s, e = starts[node], ends[node]
        if e - s <= leaf_size:
            continue
        idx = order[s:e]
        c = ctr[idx]
        axis = int(np.argmax(c.max(axis=0) - c.min(axis=0)))
        half = (e - s) // 2
        part = np.argpartition(c[:, axis], half)
        order[s:e] = idx[part]
        for lo, hi in ((s, s + half), (s + half, e)):
            starts.append(lo)
            ends.append(hi)
            lefts.append(-1)
            rights.append(-1)
            queue.append(len(starts) - 1)
        lefts[node] = len(starts) - 2
        rights[node] = len(starts) - 1
    geo = geo[order]
    nrm = np.ascontiguousarray(nrm[order], dtype=np.float64)
    meas = np.ascontiguousarray(meas[order], dtype=np.float64)
    ctr = np.ascontiguousarray(ctr[order])
    off = np.einsum("ij,ij->i", nrm, ctr)
    erad = np.sqrt(((geo - ctr[:, None, :]) ** 2).sum(axis=2)).max(axis=1)
    diam = np.zeros(m_el)
    k = geo.shape[1]
    for i in range(k):
        for j in range(i + 1, k):
            diam = np.maximum(diam, np.linalg.norm(geo[:, i] - geo[:, j], axis=1))
    cov = _covariance(geo, ctr, meas, kind)
    start = np.asarray(starts, dtype=np.int64)
    end = np.asarray(ends, dtype=np.int64)
    nn = start.shape[0]
    cent = np.zeros((nn, dim))
    rad = np.zeros(nn)
    A = np.zeros(nn)
    P = np.zeros((nn, dim))
    mm = np.zeros(nn)
    M = np.zeros((nn, dim, dim))
    Q = np.zeros((nn, dim, dim))
    T2 = np.zeros((nn, dim))
    T3 = np.zeros((nn, dim, dim, dim))
    _moments(start, end, ctr, nrm, meas, erad, cov, cent, rad, A, P, mm, M, Q, T2, T3)
    return ElementTree(
        kind=kind, dim=dim, geo=geo, nrm=nrm, meas=meas, ctr=ctr, off=off, diam=diam,
        order=order, start=start, end=end,
        left=np.asarray(lefts, dtype=np.int64), right=np.asarray(rights, dtype=np.int64),
        cent=cent, rad=rad, A=A, P=P, m=mm, M=M, Q=Q, T2=T2, T3=T3,
    )  # fmt: skip


@nb.njit(**_JIT)
def _moments(start, end, ctr, nrm, meas, erad, cov, cent, rad, A, P, mm, M, Q, T2, T3):
    dim = ctr.shape[1]
    for node in range(start.shape[0]):
        s, e = start[node], end[node]
        a = 0.0
        for j in range(s, e):
            a += meas[j]
            for k in range(dim):
                cent[node, k] += meas[j] * ctr[j, k]
                P[node, k] += meas[j] * nrm[j, k]
        A[node] = a
        for k in range(dim):
            cent[node, k] /= a
        r = 0.0
        for j in range(s, e):
            dist = 0.0
            nd = 0.0
            for k in range(dim):
                dk = ctr[j, k] - cent[node, k]
                dist += dk * dk
                nd += nrm[j, k] * dk
            r = max(r, math.sqrt(dist) + erad[j])
            mm[node] += meas[j] * nd
            for p in range(dim):
                dp = ctr[j, p] - cent[node, p]
                T2[node, p] += meas[j] * dp * nd
                for q in range(dim):
                    dq = ctr[j, q] - cent[node, q]
                    M[node, p, q] += meas[j] * dp * nrm[j, q]
                    qq = meas[j] * dp * dq + cov[j, p, q]
                    Q[node, p, q] += qq
                    for k in range(dim):
                        T3[node, p, q, k] += qq * nrm[j, k]
        rad[node] = r


@nb.njit(parallel=True, **_JIT)
def _mls_walk(
    xq, kind, geo, nrm, meas, off, ctr, diam, start, end, left, right, cent, rad,
    A, P, mm, M, Q, T2, T3, eps, theta, want_grad, out_n, out_d, gn, gd,
):  # fmt: skip
    n, dim = xq.shape
    e2 = eps * eps
    th2 = theta * theta
    for i in nb.prange(n):
        x = xq[i]
        stack = np.empty(_STACK, np.int64)
        d = np.zeros(3)
        gw = np.zeros(3)
        md = np.zeros(3)
        qd = np.zeros(3)
        cg = np.zeros(3)
        ac_n = 0.0
        ac_d = 0.0
        g_n = np.zeros(3)
        g_d = np.zeros(3)
        top = 0
        stack[0] = 0
        top = 1
        while top > 0:
            top -= 1
            node = stack[top]
            r2 = 0.0
            for k in range(dim):
                d[k] = x[k] - cent[node, k]
                r2 += d[k] * d[k]
            s = r2 + e2
            if rad[node] * rad[node] < th2 * s:
                s2 = s * s
                w = 1.0 / s2
                trq = 0.0
                dqd = 0.0
                dmd = 0.0
                pd = 0.0
                for p in range(dim):
                    trq += Q[node, p, p]
                    pd += P[node, p] * d[p]
                    qd[p] = 0.0
                    md[p] = 0.0
                    for q in range(dim):
                        qd[p] += Q[node, p, q] * d[q]
                        md[p] += (M[node, p, q] + M[node, q, p]) * d[q]
                    dqd += d[p] * qd[p]
                for p in range(dim):
                    for q in range(dim):
                        dmd += d[p] * M[node, p, q] * d[q]
                # second order of N: T2 . d, t . d (t_r = T3_ppr) and the cubic form T3[d, d, d]
                d2 = 0.0
                td = 0.0
                cub = 0.0
                for p in range(dim):
                    d2 += T2[node, p] * d[p]
                    for r in range(dim):
                        td += T3[node, p, p, r] * d[r]
                    cg[p] = 0.0
                for p in range(dim):
                    for q in range(dim):
                        for r in range(dim):
                            t = T3[node, p, q, r]
                            cub += t * d[p] * d[q] * d[r]
                            if want_grad:
                                cg[p] += t * d[q] * d[r]
                                cg[q] += t * d[p] * d[r]
                                cg[r] += t * d[p] * d[q]
                s3 = s2 * s
                s4 = s2 * s2
                lin = pd - mm[node]
                ac_d += A[node] * w + 0.5 * (-4.0 * trq / s3 + 24.0 * dqd / s4)
                ac_n += w * lin + 4.0 * dmd / s3 - (4.0 * d2 + 2.0 * td) / s3 + 12.0 * cub / s4
                if want_grad:
                    s5 = s4 * s
                    for k in range(dim):
                        trk = 0.0
                        for p in range(dim):
                            trk += T3[node, p, p, k]
                        g_n[k] += (
                            (24.0 * d2 + 12.0 * td) * d[k] / s4
                            - (4.0 * T2[node, k] + 2.0 * trk) / s3
                            - 96.0 * cub * d[k] / s5
                            + 12.0 * cg[k] / s4
                        )
                        gwk = -4.0 * d[k] / s3
                        g_d[k] += (
                            A[node] * gwk
                            + 12.0 * trq * d[k] / s4
                            - 96.0 * dqd * d[k] / s5
                            + 24.0 * qd[k] / s4
                        )
                        g_n[k] += (
                            gwk * lin + w * P[node, k] - 24.0 * dmd * d[k] / s4 + 4.0 * md[k] / s3
                        )
                continue
            if left[node] >= 0:
                stack[top] = left[node]
                stack[top + 1] = right[node]
                top += 2
                continue
            for j in range(start[node], end[node]):
                if kind == 0:
                    r2 = 0.0
                    for k in range(dim):
                        d[k] = x[k] - geo[j, 0, k]
                        r2 += d[k] * d[k]
                    s = r2 + e2
                    W = meas[j] / (s * s)
                    for k in range(dim):
                        gw[k] = -4.0 * W * d[k] / s
                elif kind == 1:
                    if want_grad:
                        W = segment_weight(
                            x[0], x[1], geo[j, 0, 0], geo[j, 0, 1], geo[j, 1, 0], geo[j, 1, 1],
                            eps, gw,
                        )  # fmt: skip
                    else:
                        W = segment_value(
                            x[0], x[1], geo[j, 0, 0], geo[j, 0, 1], geo[j, 1, 0], geo[j, 1, 1],
                            eps,
                        )  # fmt: skip
                else:
                    r2 = 0.0
                    for k in range(3):
                        r2 += (x[k] - ctr[j, k]) ** 2
                    if r2 > (FAR_DIAMETERS * diam[j]) ** 2:
                        W = triangle_weight_far(
                            x, geo[j, 0], geo[j, 1], geo[j, 2], meas[j], eps, gw, want_grad
                        )
                    else:
                        W = triangle_weight(
                            x, geo[j, 0], geo[j, 1], geo[j, 2], nrm[j], eps, gw, want_grad
                        )
                lin = -off[j]
                for k in range(dim):
                    lin += nrm[j, k] * x[k]
                ac_n += W * lin
                ac_d += W
                if want_grad:
                    for k in range(dim):
                        g_n[k] += gw[k] * lin + W * nrm[j, k]
                        g_d[k] += gw[k]
        out_n[i] = ac_n
        out_d[i] = ac_d
        if want_grad:
            for k in range(dim):
                gn[i, k] = g_n[k]
                gd[i, k] = g_d[k]


@nb.njit(parallel=True, **_JIT)
def _winding_walk(xq, geo, start, end, left, right, cent, rad, P, theta, out):
    n = xq.shape[0]
    th2 = theta * theta
    inv4pi = 1.0 / (4.0 * math.pi)
    for i in nb.prange(n):
        x = xq[i]
        stack = np.empty(_STACK, np.int64)
        stack[0] = 0
        top = 1
        acc = 0.0
        while top > 0:
            top -= 1
            node = stack[top]
            d0 = cent[node, 0] - x[0]
            d1 = cent[node, 1] - x[1]
            d2 = cent[node, 2] - x[2]
            r2 = d0 * d0 + d1 * d1 + d2 * d2
            if rad[node] * rad[node] < th2 * r2:
                acc += (P[node, 0] * d0 + P[node, 1] * d1 + P[node, 2] * d2) / (r2 * math.sqrt(r2))
                continue
            if left[node] >= 0:
                stack[top] = left[node]
                stack[top + 1] = right[node]
                top += 2
                continue
            for j in range(start[node], end[node]):
                acc += solid_angle(x, geo[j, 0], geo[j, 1], geo[j, 2])
        out[i] = acc * inv4pi
