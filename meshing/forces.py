"""The forces of the self-organization (ALGORITHM.md section 3; paper, formulas (1)-(3)).

Every kernel returns a per-vertex force ``(n, 3) float``. F_e, F_ee and F_vf run as numba
loops (:mod:`meshing.kernels`) that sum in the order of the numpy reference kept here
(``_*_numpy``: per-element arrays scattered with ``np.bincount``), so both give the same bits.
The repulsive struts F_e, the edge-edge force F_ee and the vertex-face force F_vf conserve
momentum (their sum over all vertices is zero); the sharpening force F_b pulls boundary
vertices onto the tangent planes of their boundary faces, which makes sharp edges and conical
points appear without any feature detection.
"""

from __future__ import annotations

import numpy as np

from meshing import kernels
from meshing._typing import FloatArray, IntArray
from meshing.delaunay import FACE_TABLE, OPPOSITE_EDGE_PAIRS

W_E = 0.1
W_EE = 0.1
W_VF = 0.1
W_B = 5.0
"""Force weights (correction C1): w_b = 5, the three repulsive ones 0.1."""

EDGE_EDGE_REST = 1.0 / np.sqrt(2.0)
"""Opposite-edge distance of the regular tet with unit edge."""
VERTEX_FACE_REST = np.sqrt(2.0 / 3.0)
"""Height of the regular tet with unit edge."""


def scatter(n: int, idx: IntArray, values: FloatArray) -> FloatArray:
    """Sum rows of ``values`` into ``n`` slots.

    idx : (k,) int, target vertex of each row
    values : (k, 3) float
    returns : (n, 3) float
    """
    out = np.empty((n, 3))
    for k in range(3):
        out[:, k] = np.bincount(idx, weights=values[:, k], minlength=n)
    return out


def _edge_force_numpy(points: FloatArray, edges: IntArray, rest: FloatArray) -> FloatArray:
    """Repulsive struts F_e (1): ``dhat (L0 - L)_+`` on i, the opposite on j.

    edges : (e, 2) int
    rest : (e,) float, the rest length ``L0 = M f(midpoint)``
    """
    d = points[edges[:, 0]] - points[edges[:, 1]]
    length = np.sqrt(np.einsum("ij,ij->i", d, d))
    push = np.where(length > 0.0, np.maximum(rest - length, 0.0) / np.maximum(length, 1e-300), 0.0)
    fd = d * push[:, None]
    n = len(points)
    return scatter(n, edges[:, 0], fd) - scatter(n, edges[:, 1], fd)


def _edge_edge_force_numpy(points: FloatArray, tets: IntArray, rest: FloatArray) -> FloatArray:
    """Edge-edge repulsion F_ee between the three pairs of opposite edges of every tet.

    The force acts along the common perpendicular ``n_e`` of the two edge lines, only when
    both of its feet lie on the segments (D9), with the bounded magnitude ``(L0 - |n_e|)_+``
    distributed to the end points by the foot parameters, so momentum is conserved.

    tets : (m, 4) int
    rest : (m,) float, ``M f(c)`` at the tet centroid (the rest distance is rest / sqrt 2)
    """
    n = len(points)
    L0 = rest * EDGE_EDGE_REST
    idx_all = []
    val_all = []
    for (i1, i3), (i2, i4) in OPPOSITE_EDGE_PAIRS:
        p1 = points[tets[:, i1]]
        p3 = points[tets[:, i3]]
        p2 = points[tets[:, i2]]
        p4 = points[tets[:, i4]]
        d1 = p3 - p1
        d2 = p4 - p2
        r = p1 - p2
        a11 = np.einsum("ij,ij->i", d1, d1)
        a12 = np.einsum("ij,ij->i", d1, d2)
        a22 = np.einsum("ij,ij->i", d2, d2)
        b1 = np.einsum("ij,ij->i", d1, r)
        b2 = np.einsum("ij,ij->i", d2, r)
        D = a11 * a22 - a12 * a12
        ok = D > 1e-12 * a11 * a22
        Ds = np.where(ok, D, 1.0)
        mu = (a12 * b2 - a22 * b1) / Ds
        nu = (a11 * b2 - a12 * b1) / Ds
        ok &= (mu >= 0.0) & (mu <= 1.0) & (nu >= 0.0) & (nu <= 1.0)
        ne = (p1 + mu[:, None] * d1) - (p2 + nu[:, None] * d2)
        L = np.sqrt(np.einsum("ij,ij->i", ne, ne))
        ok &= L > 1e-12 * rest
        s = np.where(ok, np.maximum(L0 - L, 0.0) / np.where(ok, L, 1.0), 0.0)
        fe = ne * s[:, None]
        idx_all += [tets[:, i1], tets[:, i3], tets[:, i2], tets[:, i4]]
        val_all += [
            (1.0 - mu)[:, None] * fe,
            mu[:, None] * fe,
            -(1.0 - nu)[:, None] * fe,
            -nu[:, None] * fe,
        ]
    return scatter(n, np.concatenate(idx_all), np.concatenate(val_all))


def _vertex_face_force_numpy(points: FloatArray, tets: IntArray, rest: FloatArray) -> FloatArray:
    """Vertex-face repulsion F_vf for the four (face, opposite vertex) pairs of every tet.

    Magnitude ``(L0 - |q|)_+ sin^2(alpha)`` with ``q`` from the face centroid to the vertex and
    alpha its angle to the face normal; ``+m n_in`` on the vertex, ``-m n_in / 3`` on each face
    vertex. The normal comes from the (positive) tet orientation, not from the sign of
    ``n.q`` (flat tets).

    rest : (m,) float, ``M f(c)`` (the rest height is sqrt(2/3) rest)
    """
    n = len(points)
    L0 = rest * VERTEX_FACE_REST
    idx_all = []
    val_all = []
    for v in range(4):
        fa, fb, fc = FACE_TABLE[v]
        a = points[tets[:, fa]]
        b = points[tets[:, fb]]
        c = points[tets[:, fc]]
        nout = np.cross(b - a, c - a)
        nn = np.sqrt(np.einsum("ij,ij->i", nout, nout))
        n_in = -nout / np.maximum(nn, 1e-300)[:, None]
        q = points[tets[:, v]] - (a + b + c) / 3.0
        q2 = np.einsum("ij,ij->i", q, q)
        qn = np.einsum("ij,ij->i", q, n_in)
        qlen = np.sqrt(q2)
        ok = (qlen > 1e-12 * rest) & (nn > 0.0)
        sin2 = np.where(ok, 1.0 - qn * qn / np.where(ok, q2, 1.0), 0.0)
        m = np.where(ok, np.maximum(L0 - qlen, 0.0) * np.clip(sin2, 0.0, 1.0), 0.0)
        fv = n_in * m[:, None]
        idx_all += [tets[:, v], tets[:, fa], tets[:, fb], tets[:, fc]]
        val_all += [fv, -fv / 3.0, -fv / 3.0, -fv / 3.0]
    return scatter(n, np.concatenate(idx_all), np.concatenate(val_all))


def edge_force(points: FloatArray, edges: IntArray, rest: FloatArray) -> FloatArray:
    """Repulsive struts F_e (1): ``dhat (L0 - L)_+`` on i, the opposite on j.

    edges : (e, 2) int
    rest : (e,) float, the rest length ``L0 = M f(midpoint)``
    """
    return kernels.edge_force_sum(_f64(points), _i64(edges), _f64(rest))


def edge_edge_force(points: FloatArray, tets: IntArray, rest: FloatArray) -> FloatArray:
    """Edge-edge repulsion F_ee between the three pairs of opposite edges of every tet.

    The force acts along the common perpendicular ``n_e`` of the two edge lines, only when
    both of its feet lie on the segments (D9), with the bounded magnitude ``(L0 - |n_e|)_+``
    distributed to the end points by the foot parameters, so momentum is conserved.

    tets : (m, 4) int
    rest : (m,) float, ``M f(c)`` at the tet centroid (the rest distance is rest / sqrt 2)
    """
    return kernels.edge_edge_force_sum(_f64(points), _i64(tets), _f64(rest), EDGE_EDGE_REST)


def vertex_face_force(points: FloatArray, tets: IntArray, rest: FloatArray) -> FloatArray:
    """Vertex-face repulsion F_vf for the four (face, opposite vertex) pairs of every tet.

    Magnitude ``(L0 - |q|)_+ sin^2(alpha)`` with ``q`` from the face centroid to the vertex and
    alpha its angle to the face normal; ``+m n_in`` on the vertex, ``-m n_in / 3`` on each face
    vertex. The normal comes from the (positive) tet orientation, not from the sign of
    ``n.q`` (flat tets).

    rest : (m,) float, ``M f(c)`` (the rest height is sqrt(2/3) rest)
    """
    return kernels.vertex_face_force_sum(_f64(points), _i64(tets), _f64(rest), VERTEX_FACE_REST)


def _i64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int64)


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def sharpening_force(points: FloatArray, faces: IntArray, centroid_grad: FloatArray) -> FloatArray:
    """Sharpening force F_b (2): area-weighted moves of each face vertex onto the plane
    through the face centroid ``c`` with normal ``g_c = grad u(c)``.

    faces : (k, 3) int, boundary triangles
    centroid_grad : (k, 3) float, ``grad u`` at the (unprojected, D10) face centroids
    returns : (n, 3) float, zero at vertices on no boundary face
    """
    n = len(points)
    pa, pb, pc = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    c = (pa + pb + pc) / 3.0
    cr = np.cross(pb - pa, pc - pa)
    area = 0.5 * np.sqrt(np.einsum("ij,ij->i", cr, cr))
    g = centroid_grad
    g2 = np.maximum(np.einsum("ij,ij->i", g, g), 1e-300)
    idx = faces.T.ravel()
    vals = []
    for p in (pa, pb, pc):
        s = area * np.einsum("ij,ij->i", c - p, g) / g2
        vals.append(g * s[:, None])
    total = scatter(n, idx, np.concatenate(vals))
    star = np.bincount(idx, weights=np.tile(area, 3), minlength=n)
    return total / np.maximum(star, 1e-300)[:, None]


def tangential(force: FloatArray, grad: FloatArray, mask: IntArray) -> FloatArray:
    """The operator U: remove the normal component ``g (q.g)/|g|^2`` at masked vertices.

    force : (n, 3) float
    grad : (n, 3) float, (generalized) gradient of u at the vertices
    mask : (n,) bool, the boundary vertices
    """
    out = force.copy()
    g = grad[mask]
    q = force[mask]
    g2 = np.maximum(np.einsum("ij,ij->i", g, g), 1e-300)
    out[mask] = q - g * (np.einsum("ij,ij->i", q, g) / g2)[:, None]
    return out


def tangential_cone(force: FloatArray, normals: FloatArray, used: IntArray) -> FloatArray:
    """The operator U near kinks: project onto the orthogonal complement of the span of the
    active unit normals (one normal: the tangent plane; two: the edge tangent; three
    independent ones: zero).

    force : (b, 3) float, at boundary vertices
    normals : (b, K, 3) float, gradients of the active pieces (any length)
    used : (b, K) bool, which entries of ``normals`` are active
    returns : (b, 3) float
    """
    out = force.copy()
    basis = np.zeros_like(normals)
    for k in range(normals.shape[1]):
        v = np.where(used[:, k, None], normals[:, k], 0.0)
        for j in range(k):
            v = v - basis[:, j] * np.einsum("ij,ij->i", v, basis[:, j])[:, None]
        vn = np.sqrt(np.einsum("ij,ij->i", v, v))
        # a normal within ~8 degrees of the span of the previous ones adds no direction
        keep = vn > 0.15 * np.sqrt(np.einsum("ij,ij->i", normals[:, k], normals[:, k]))
        basis[:, k] = np.where(keep[:, None], v / np.maximum(vn, 1e-300)[:, None], 0.0)
        out = out - basis[:, k] * np.einsum("ij,ij->i", out, basis[:, k])[:, None]
    return out
