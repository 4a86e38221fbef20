"""Numba kernels of the self-organization: tet adjacency, force sums and per-tet geometry.

Each kernel reproduces the numpy expression it replaces operation for operation (same
products, same order of additions, accumulators starting at 0.0 as ``np.bincount`` and
``np.einsum`` do), so the meshes are the same bit for bit; ``tests/meshing/test_kernels.py``
holds every kernel to its numpy reference.

- adjacency: :func:`face_neighbors` (hash of the sorted face triples, for tets that do not
  come from Qhull), :func:`sub_neighbors` (the neighbours of a subset of tets),
  :func:`boundary_flags` (a face is on the boundary of the alive tets iff its neighbour is
  missing or dead; :func:`remove_tets` keeps it up to date as tets go), :func:`face_ids`
  (one id per distinct face), :func:`unique_edges`
  (sorted unique edges and each tet edge's index, without sorting all ``6 m`` keys;
  :func:`edge_list` the edges alone),
  :func:`manifold_defects` (does the boundary have an edge of more than two faces, or a
  vertex whose faces form more than one fan);
- forces: the repulsive sums F_e, F_ee, F_vf, scattered in the order of the concatenated
  numpy arrays they replace;
- geometry: the six dihedral cosines of every tet, the ray test of sculpting rule D13 and the
  radius-edge ratio.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_JIT = dict(cache=True, nogil=True, fastmath=False)

_FACE = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)
_EDGE = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)
_OPP = np.array([[0, 2, 1, 3], [0, 1, 2, 3], [0, 3, 1, 2]], dtype=np.int64)
"""The opposite edge pairs ``(i1, i3), (i2, i4)`` of OPPOSITE_EDGE_PAIRS, flattened."""
_PAIRS = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)
"""FACE_PAIRS of sculpt.dihedral_extremes."""


# --------------------------------------------------------------------------- adjacency


@nb.njit(**_JIT)
def _sort3(a, b, c):
    if a > b:
        a, b = b, a
    if b > c:
        b, c = c, b
    if a > b:
        a, b = b, a
    return a, b, c


@nb.njit(**_JIT)
def face_neighbors(tets: np.ndarray) -> np.ndarray:
    """Face adjacency of ``tets``: the tet across face ``f`` (opposite local vertex f).

    A face of one tet has neighbour -1. (A face shared by more than two tets, which no
    triangulation has, gets one of the others.) Open addressing on the key of the sorted
    triple, ``(a n + b) n + c`` (exact below 2 million vertices), Fibonacci-hashed.

    tets : (m, 4) int64
    returns : (m, 4) int64
    """
    m = tets.shape[0]
    nbr = np.full((m, 4), -1, dtype=np.int64)
    if m == 0:
        return nbr
    n = np.int64(tets.max()) + 1
    bits = 1
    while (1 << bits) < 8 * m:
        bits += 1
    size = 1 << bits
    mask = size - 1
    shift = np.uint64(64 - bits)
    golden = np.uint64(0x9E3779B97F4A7C15)
    slot_key = np.full(size, -1, dtype=np.int64)
    slot_face = np.empty(size, dtype=np.int64)
    for t in range(m):
        for f in range(4):
            a, b, c = _sort3(tets[t, _FACE[f, 0]], tets[t, _FACE[f, 1]], tets[t, _FACE[f, 2]])
            key = (a * n + b) * n + c
            s = np.int64((np.uint64(key) * golden) >> shift)
            while True:
                sk = slot_key[s]
                if sk == -1:
                    slot_key[s] = key
                    slot_face[s] = 4 * t + f
                    break
                if sk == key:
                    other = slot_face[s]
                    ot = other // 4
                    nbr[t, f] = ot
                    if nbr[ot, other % 4] == -1:
                        nbr[ot, other % 4] = t
                    break
                s = (s + 1) & mask
    return nbr


@nb.njit(**_JIT)
def sub_neighbors(nbr: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The neighbours of the kept tets, renumbered; a dropped neighbour becomes -1.

    nbr : (m, 4) int64; keep : (m,) bool
    returns : (k, 4) int64 with k = keep.sum()
    """
    m = nbr.shape[0]
    new = np.full(m, -1, dtype=np.int64)
    k = 0
    for t in range(m):
        if keep[t]:
            new[t] = k
            k += 1
    out = np.empty((k, 4), dtype=np.int64)
    for t in range(m):
        if keep[t]:
            for f in range(4):
                o = nbr[t, f]
                out[new[t], f] = new[o] if o >= 0 else -1
    return out


@nb.njit(**_JIT)
def boundary_flags(nbr: np.ndarray, alive: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Faces of the alive tets that no other alive tet shares, and the tets that have one.

    nbr : (m, 4) int64; alive : (m,) bool
    returns : (m, 4) bool; (m,) bool, its ``any(axis=1)``
    """
    m = nbr.shape[0]
    out = np.zeros((m, 4), dtype=np.bool_)
    ext = np.zeros(m, dtype=np.bool_)
    for t in range(m):
        if alive[t]:
            for f in range(4):
                o = nbr[t, f]
                b = o < 0 or not alive[o]
                out[t, f] = b
                ext[t] |= b
    return out, ext


@nb.njit(**_JIT)
def face_ids(nbr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One id per distinct face, numbered in the order of first appearance (tet, local face).

    nbr : (m, 4) int64
    returns : ids (m, 4) int64; first (nf,) int64, the first ``4 t + f`` of each face
    """
    m = nbr.shape[0]
    ids = np.empty((m, 4), dtype=np.int64)
    first = np.empty(4 * m, dtype=np.int64)
    nf = 0
    for t in range(m):
        for f in range(4):
            o = nbr[t, f]
            if o < 0 or o > t:
                ids[t, f] = nf
                first[nf] = 4 * t + f
                nf += 1
            else:
                g = 0
                while g < 4 and nbr[o, g] != t:
                    g += 1
                if g == 4:  # not mutual (never for a triangulation): a face of its own
                    ids[t, f] = nf
                    first[nf] = 4 * t + f
                    nf += 1
                else:
                    ids[t, f] = ids[o, g]
    return ids, first[:nf]


@nb.njit(**_JIT)
def unique_edges(tets: np.ndarray, n_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Unique edges of ``tets`` in lexicographic order and each tet edge's index among them.

    Same result as sorting the keys ``a n + b`` of all ``6 m`` edges: a counting sort by the
    smaller end, then each vertex's (few) larger ends sorted.

    returns : edges (e, 2) int64 with edges[:, 0] < edges[:, 1]; inverse (m, 6) int64
    """
    m = tets.shape[0]
    count = np.zeros(n_points + 1, dtype=np.int64)
    for t in range(m):
        for j in range(6):
            a = tets[t, _EDGE[j, 0]]
            b = tets[t, _EDGE[j, 1]]
            count[min(a, b) + 1] += 1
    for v in range(n_points):
        count[v + 1] += count[v]
    fill = count[:-1].copy()
    bucket_hi = np.empty(6 * m, dtype=np.int64)
    bucket_at = np.empty(6 * m, dtype=np.int64)
    for t in range(m):
        for j in range(6):
            a = tets[t, _EDGE[j, 0]]
            b = tets[t, _EDGE[j, 1]]
            if a > b:
                a, b = b, a
            s = fill[a]
            bucket_hi[s] = b
            bucket_at[s] = 6 * t + j
            fill[a] = s + 1
    inverse = np.empty(6 * m, dtype=np.int64)
    edges = np.empty((6 * m, 2), dtype=np.int64)
    pos = np.full(n_points, -1, dtype=np.int64)
    ends = np.empty(64, dtype=np.int64)
    ne = 0
    for a in range(n_points):
        s0 = count[a]
        s1 = count[a + 1]
        k = 0
        for s in range(s0, s1):
            b = bucket_hi[s]
            if pos[b] < ne:  # not yet among this vertex's ends (earlier ids are < ne)
                if k == ends.shape[0]:
                    grown = np.empty(2 * k, dtype=np.int64)
                    grown[:k] = ends
                    ends = grown
                # insertion into the sorted ends
                i = k
                while i > 0 and ends[i - 1] > b:
                    ends[i] = ends[i - 1]
                    i -= 1
                ends[i] = b
                k += 1
                pos[b] = ne  # provisional: seen for this vertex
        for j in range(k):
            b = ends[j]
            pos[b] = ne + j
            edges[ne + j, 0] = a
            edges[ne + j, 1] = b
        for s in range(s0, s1):
            inverse[bucket_at[s]] = pos[bucket_hi[s]]
        ne += k
    return edges[:ne].copy(), inverse.reshape(m, 6)


@nb.njit(**_JIT)
def edge_list(tets: np.ndarray, n_points: int) -> np.ndarray:
    """The edges of :func:`unique_edges` without the inverse, faster: the ``6 m`` tet edges
    counting-sorted by their smaller end, then each vertex's larger ends deduplicated (a
    marker per vertex) and insertion-sorted in place (a vertex has a dozen or two).

    returns : (e, 2) int64, in lexicographic order
    """
    m = tets.shape[0]
    count = np.zeros(n_points + 1, dtype=np.int64)
    for t in range(m):
        for j in range(6):
            a = tets[t, _EDGE[j, 0]]
            b = tets[t, _EDGE[j, 1]]
            count[min(a, b) + 1] += 1
    for v in range(n_points):
        count[v + 1] += count[v]
    fill = count[:-1].copy()
    bucket_hi = np.empty(6 * m, dtype=np.int64)
    for t in range(m):
        for j in range(6):
            a = tets[t, _EDGE[j, 0]]
            b = tets[t, _EDGE[j, 1]]
            if a > b:
                a, b = b, a
            bucket_hi[fill[a]] = b
            fill[a] += 1
    seen = np.full(n_points, -1, dtype=np.int64)
    edges = np.empty((6 * m, 2), dtype=np.int64)
    ne = 0
    for a in range(n_points):
        k0 = ne
        for s in range(count[a], count[a + 1]):
            b = bucket_hi[s]
            if seen[b] != a:
                seen[b] = a
                i = ne
                while i > k0 and edges[i - 1, 1] > b:
                    edges[i, 1] = edges[i - 1, 1]
                    i -= 1
                edges[i, 1] = b
                ne += 1
        for i in range(k0, ne):
            edges[i, 0] = a
    return edges[:ne].copy()


@nb.njit(**_JIT)
def manifold_defects(faces: np.ndarray, n_points: int) -> tuple[bool, bool]:
    """Whether a boundary surface has an edge of more than two faces, and whether some vertex
    has faces that form more than one fan (two faces of a vertex are in one fan when they
    share an edge through it that exactly two faces share).

    faces : (k, 3) int64
    returns : (edge defect, vertex defect)
    """
    k = faces.shape[0]
    start = np.zeros(n_points + 1, dtype=np.int64)
    for i in range(k):
        for j in range(3):
            start[faces[i, j] + 1] += 1
    for v in range(n_points):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    corner = np.empty(3 * k, dtype=np.int64)
    for i in range(k):
        for j in range(3):
            v = faces[i, j]
            corner[fill[v]] = 3 * i + j
            fill[v] += 1
    bad_vertex = False
    parent = np.empty(3 * k, dtype=np.int64)
    for v in range(n_points):
        s0 = start[v]
        d = start[v + 1] - s0
        if d == 0:
            continue
        for p in range(d):
            parent[p] = p
        # the two other vertices of each corner's face: the ends of its edges through v
        for p in range(d):
            c = corner[s0 + p]
            i = c // 3
            j = c % 3
            for w in (faces[i, (j + 1) % 3], faces[i, (j + 2) % 3]):
                # corners of v whose face has the edge (v, w)
                cnt = 0
                other = -1
                for q in range(d):
                    cq = corner[s0 + q]
                    iq = cq // 3
                    if faces[iq, 0] == w or faces[iq, 1] == w or faces[iq, 2] == w:
                        cnt += 1
                        if q != p:
                            other = q
                if cnt > 2:
                    return True, bad_vertex
                if cnt == 2:
                    ra = p
                    while parent[ra] != ra:
                        ra = parent[ra]
                    rb = other
                    while parent[rb] != rb:
                        rb = parent[rb]
                    if ra != rb:
                        parent[max(ra, rb)] = min(ra, rb)
        roots = 0
        for p in range(d):
            if parent[p] == p:
                roots += 1
        if roots > 1:
            bad_vertex = True
    return False, bad_vertex


# --------------------------------------------------------------------------- forces


@nb.njit(**_JIT)
def _dot(x0, x1, x2, y0, y1, y2):
    # np.einsum("ij,ij->i") over 3 components: SIMD lanes (x0 y0, x1 y1, x2 y2, 0, ...)
    # summed as a tree, (x0 y0 + x2 y2) + x1 y1, added to the zeroed output
    return 0.0 + ((x0 * y0 + x2 * y2) + x1 * y1)


@nb.njit(**_JIT)
def edge_force_sum(points: np.ndarray, edges: np.ndarray, rest: np.ndarray) -> np.ndarray:
    """forces.edge_force: ``scatter(e0, fd) - scatter(e1, fd)``."""
    n = points.shape[0]
    ne = edges.shape[0]
    plus = np.zeros((n, 3))
    minus = np.zeros((n, 3))
    for k in range(ne):
        i = edges[k, 0]
        j = edges[k, 1]
        d0 = points[i, 0] - points[j, 0]
        d1 = points[i, 1] - points[j, 1]
        d2 = points[i, 2] - points[j, 2]
        length = math.sqrt(_dot(d0, d1, d2, d0, d1, d2))
        if length > 0.0:
            push = max(rest[k] - length, 0.0) / max(length, 1e-300)
        else:
            push = 0.0
        plus[i, 0] += d0 * push
        plus[i, 1] += d1 * push
        plus[i, 2] += d2 * push
        minus[j, 0] += d0 * push
        minus[j, 1] += d1 * push
        minus[j, 2] += d2 * push
    return plus - minus


@nb.njit(**_JIT)
def edge_edge_force_sum(
    points: np.ndarray, tets: np.ndarray, rest: np.ndarray, rest_scale: float
) -> np.ndarray:
    """forces.edge_edge_force, scattered pair by pair, end point by end point."""
    n = points.shape[0]
    m = tets.shape[0]
    out = np.zeros((n, 3))
    mu = np.empty(m)
    nu = np.empty(m)
    fe = np.empty((m, 3))
    for pr in range(3):
        i1 = _OPP[pr, 0]
        i3 = _OPP[pr, 1]
        i2 = _OPP[pr, 2]
        i4 = _OPP[pr, 3]
        for t in range(m):
            p1 = points[tets[t, i1]]
            p3 = points[tets[t, i3]]
            p2 = points[tets[t, i2]]
            p4 = points[tets[t, i4]]
            d10 = p3[0] - p1[0]
            d11 = p3[1] - p1[1]
            d12 = p3[2] - p1[2]
            d20 = p4[0] - p2[0]
            d21 = p4[1] - p2[1]
            d22 = p4[2] - p2[2]
            r0 = p1[0] - p2[0]
            r1 = p1[1] - p2[1]
            r2 = p1[2] - p2[2]
            a11 = _dot(d10, d11, d12, d10, d11, d12)
            a12 = _dot(d10, d11, d12, d20, d21, d22)
            a22 = _dot(d20, d21, d22, d20, d21, d22)
            b1 = _dot(d10, d11, d12, r0, r1, r2)
            b2 = _dot(d20, d21, d22, r0, r1, r2)
            D = a11 * a22 - a12 * a12
            ok = D > 1e-12 * a11 * a22
            Ds = D if ok else 1.0
            m_ = (a12 * b2 - a22 * b1) / Ds
            n_ = (a11 * b2 - a12 * b1) / Ds
            ok = ok and (m_ >= 0.0) and (m_ <= 1.0) and (n_ >= 0.0) and (n_ <= 1.0)
            e0 = (p1[0] + m_ * d10) - (p2[0] + n_ * d20)
            e1 = (p1[1] + m_ * d11) - (p2[1] + n_ * d21)
            e2 = (p1[2] + m_ * d12) - (p2[2] + n_ * d22)
            L = math.sqrt(_dot(e0, e1, e2, e0, e1, e2))
            ok = ok and L > 1e-12 * rest[t]
            s = max(rest[t] * rest_scale - L, 0.0) / L if ok else 0.0
            mu[t] = m_
            nu[t] = n_
            fe[t, 0] = e0 * s
            fe[t, 1] = e1 * s
            fe[t, 2] = e2 * s
        for t in range(m):
            v = tets[t, i1]
            w = 1.0 - mu[t]
            for c in range(3):
                out[v, c] += w * fe[t, c]
        for t in range(m):
            v = tets[t, i3]
            w = mu[t]
            for c in range(3):
                out[v, c] += w * fe[t, c]
        for t in range(m):
            v = tets[t, i2]
            w = -(1.0 - nu[t])
            for c in range(3):
                out[v, c] += w * fe[t, c]
        for t in range(m):
            v = tets[t, i4]
            w = -nu[t]
            for c in range(3):
                out[v, c] += w * fe[t, c]
    return out


@nb.njit(**_JIT)
def vertex_face_force_sum(
    points: np.ndarray, tets: np.ndarray, rest: np.ndarray, rest_scale: float
) -> np.ndarray:
    """forces.vertex_face_force, scattered vertex by vertex (the vertex, then its face's)."""
    n = points.shape[0]
    m = tets.shape[0]
    out = np.zeros((n, 3))
    fv = np.empty((m, 3))
    for v in range(4):
        fa = _FACE[v, 0]
        fb = _FACE[v, 1]
        fc = _FACE[v, 2]
        for t in range(m):
            a = points[tets[t, fa]]
            b = points[tets[t, fb]]
            c = points[tets[t, fc]]
            p = points[tets[t, v]]
            x0 = b[0] - a[0]
            x1 = b[1] - a[1]
            x2 = b[2] - a[2]
            y0 = c[0] - a[0]
            y1 = c[1] - a[1]
            y2 = c[2] - a[2]
            o0 = x1 * y2 - x2 * y1
            o1 = x2 * y0 - x0 * y2
            o2 = x0 * y1 - x1 * y0
            nn = math.sqrt(_dot(o0, o1, o2, o0, o1, o2))
            den = max(nn, 1e-300)
            n0 = -o0 / den
            n1 = -o1 / den
            n2 = -o2 / den
            q0 = p[0] - (a[0] + b[0] + c[0]) / 3.0
            q1 = p[1] - (a[1] + b[1] + c[1]) / 3.0
            q2_ = p[2] - (a[2] + b[2] + c[2]) / 3.0
            q2 = _dot(q0, q1, q2_, q0, q1, q2_)
            qn = _dot(q0, q1, q2_, n0, n1, n2)
            qlen = math.sqrt(q2)
            ok = (qlen > 1e-12 * rest[t]) and (nn > 0.0)
            if ok:
                sin2 = 1.0 - qn * qn / q2
                mag = max(rest[t] * rest_scale - qlen, 0.0) * min(max(sin2, 0.0), 1.0)
            else:
                mag = 0.0
            fv[t, 0] = n0 * mag
            fv[t, 1] = n1 * mag
            fv[t, 2] = n2 * mag
        for t in range(m):
            w = tets[t, v]
            for c in range(3):
                out[w, c] += fv[t, c]
        for corner in (fa, fb, fc):
            for t in range(m):
                w = tets[t, corner]
                for c in range(3):
                    out[w, c] += -fv[t, c] / 3.0
    return out


# --------------------------------------------------------------------------- geometry


@nb.njit(**_JIT)
def dihedral_cosines(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Cosines of the angles between the outward unit normals of the six face pairs.

    returns : (m, 6) float, in the order of sculpt.FACE_PAIRS
    """
    m = tets.shape[0]
    out = np.empty((m, 6))
    unit = np.empty((4, 3))
    for t in range(m):
        for f in range(4):
            a = points[tets[t, _FACE[f, 0]]]
            b = points[tets[t, _FACE[f, 1]]]
            c = points[tets[t, _FACE[f, 2]]]
            x0 = b[0] - a[0]
            x1 = b[1] - a[1]
            x2 = b[2] - a[2]
            y0 = c[0] - a[0]
            y1 = c[1] - a[1]
            y2 = c[2] - a[2]
            o0 = x1 * y2 - x2 * y1
            o1 = x2 * y0 - x0 * y2
            o2 = x0 * y1 - x1 * y0
            den = max(math.sqrt(_dot(o0, o1, o2, o0, o1, o2)), 1e-300)
            unit[f, 0] = o0 / den
            unit[f, 1] = o1 / den
            unit[f, 2] = o2 / den
        for k in range(6):
            f = _PAIRS[k, 0]
            g = _PAIRS[k, 1]
            out[t, k] = _dot(unit[f, 0], unit[f, 1], unit[f, 2], unit[g, 0], unit[g, 1], unit[g, 2])
    return out


@nb.njit(**_JIT)
def enters_tet(points: np.ndarray, tets: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """sculpt.enters_tet: does the ray from each vertex along its direction enter the tet?

    returns : (m, 4) bool
    """
    m = tets.shape[0]
    out = np.empty((m, 4), dtype=np.bool_)
    e = np.empty((3, 3))
    for t in range(m):
        for v in range(4):
            pv = points[tets[t, v]]
            k = 0
            for w in range(4):
                if w != v:
                    pw = points[tets[t, w]]
                    for c in range(3):
                        e[k, c] = pw[c] - pv[c]
                    k += 1
            d = direction[tets[t, v]]
            c23_0 = e[1, 1] * e[2, 2] - e[1, 2] * e[2, 1]
            c23_1 = e[1, 2] * e[2, 0] - e[1, 0] * e[2, 2]
            c23_2 = e[1, 0] * e[2, 1] - e[1, 1] * e[2, 0]
            c31_0 = e[2, 1] * e[0, 2] - e[2, 2] * e[0, 1]
            c31_1 = e[2, 2] * e[0, 0] - e[2, 0] * e[0, 2]
            c31_2 = e[2, 0] * e[0, 1] - e[2, 1] * e[0, 0]
            c12_0 = e[0, 1] * e[1, 2] - e[0, 2] * e[1, 1]
            c12_1 = e[0, 2] * e[1, 0] - e[0, 0] * e[1, 2]
            c12_2 = e[0, 0] * e[1, 1] - e[0, 1] * e[1, 0]
            det = _dot(e[0, 0], e[0, 1], e[0, 2], c23_0, c23_1, c23_2)
            sg = 1.0 if det > 0.0 else (-1.0 if det < 0.0 else (0.0 if det == 0.0 else det))
            l0 = _dot(d[0], d[1], d[2], c23_0, c23_1, c23_2) * sg
            l1 = _dot(d[0], d[1], d[2], c31_0, c31_1, c31_2) * sg
            l2 = _dot(d[0], d[1], d[2], c12_0, c12_1, c12_2) * sg
            out[t, v] = (l0 >= 0.0) and (l1 >= 0.0) and (l2 >= 0.0)
    return out


@nb.njit(**_JIT)
def radius_edge(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """organize._radius_edge: circumradius over shortest edge of every tet.

    returns : (m,) float
    """
    m = tets.shape[0]
    out = np.empty(m)
    p = np.empty((4, 3))
    for t in range(m):
        for k in range(4):
            for c in range(3):
                p[k, c] = points[tets[t, k], c]
        a0 = p[1, 0] - p[0, 0]
        a1 = p[1, 1] - p[0, 1]
        a2 = p[1, 2] - p[0, 2]
        b0 = p[2, 0] - p[0, 0]
        b1 = p[2, 1] - p[0, 1]
        b2 = p[2, 2] - p[0, 2]
        c0 = p[3, 0] - p[0, 0]
        c1 = p[3, 1] - p[0, 1]
        c2 = p[3, 2] - p[0, 2]
        bc0 = b1 * c2 - b2 * c1
        bc1 = b2 * c0 - b0 * c2
        bc2 = b0 * c1 - b1 * c0
        ca0 = c1 * a2 - c2 * a1
        ca1 = c2 * a0 - c0 * a2
        ca2 = c0 * a1 - c1 * a0
        ab0 = a1 * b2 - a2 * b1
        ab1 = a2 * b0 - a0 * b2
        ab2 = a0 * b1 - a1 * b0
        vol6 = _dot(a0, a1, a2, bc0, bc1, bc2)
        aa = _dot(a0, a1, a2, a0, a1, a2)
        bb = _dot(b0, b1, b2, b0, b1, b2)
        cc = _dot(c0, c1, c2, c0, c1, c2)
        n0 = aa * bc0 + bb * ca0 + cc * ab0
        n1 = aa * bc1 + bb * ca1 + cc * ab1
        n2 = aa * bc2 + bb * ca2 + cc * ab2
        R = math.sqrt(_dot(n0, n1, n2, n0, n1, n2)) / max(2.0 * abs(vol6), 1e-300)
        lmin = np.inf
        for j in range(6):
            u = _EDGE[j, 0]
            w = _EDGE[j, 1]
            e0 = p[w, 0] - p[u, 0]
            e1 = p[w, 1] - p[u, 1]
            e2 = p[w, 2] - p[u, 2]
            ln = math.sqrt(_dot(e0, e1, e2, e0, e1, e2))
            if j == 0 or ln < lmin:
                lmin = ln
        out[t] = R / max(lmin, 1e-300)
    return out


@nb.njit(**_JIT)
def tet_centroids(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """``points[tets].mean(axis=1)``: ((p0 + p1) + p2) + p3, over 4.

    returns : (m, 3) float
    """
    m = tets.shape[0]
    out = np.empty((m, 3))
    for t in range(m):
        for c in range(3):
            s = points[tets[t, 0], c]
            s += points[tets[t, 1], c]
            s += points[tets[t, 2], c]
            s += points[tets[t, 3], c]
            out[t, c] = s / 4.0
    return out


@nb.njit(**_JIT)
def tet_edges(points: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Length and midpoint of the six edges (EDGE_TABLE order) of every tet.

    returns : lengths (m, 6); midpoints (6 m, 3), ``0.5 (p_b + p_a)`` for edge (a, b)
    """
    m = tets.shape[0]
    length = np.empty((m, 6))
    mids = np.empty((6 * m, 3))
    for t in range(m):
        for j in range(6):
            a = points[tets[t, _EDGE[j, 0]]]
            b = points[tets[t, _EDGE[j, 1]]]
            e0 = b[0] - a[0]
            e1 = b[1] - a[1]
            e2 = b[2] - a[2]
            length[t, j] = math.sqrt(_dot(e0, e1, e2, e0, e1, e2))
            for c in range(3):
                mids[6 * t + j, c] = 0.5 * (b[c] + a[c])
    return length, mids


@nb.njit(**_JIT)
def tet_edge_lengths(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """The lengths of :func:`tet_edges` alone.

    returns : (m, 6)
    """
    m = tets.shape[0]
    length = np.empty((m, 6))
    for t in range(m):
        for j in range(6):
            a = tets[t, _EDGE[j, 0]]
            b = tets[t, _EDGE[j, 1]]
            e0 = points[b, 0] - points[a, 0]
            e1 = points[b, 1] - points[a, 1]
            e2 = points[b, 2] - points[a, 2]
            length[t, j] = math.sqrt(_dot(e0, e1, e2, e0, e1, e2))
    return length


@nb.njit(**_JIT)
def signed_volumes6(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """delaunay.signed_volumes6: ``det[p1 - p0, p2 - p0, p3 - p0]``.

    returns : (m,) float
    """
    m = tets.shape[0]
    out = np.empty(m)
    for t in range(m):
        p0 = points[tets[t, 0]]
        p1 = points[tets[t, 1]]
        p2 = points[tets[t, 2]]
        p3 = points[tets[t, 3]]
        a0 = p1[0] - p0[0]
        a1 = p1[1] - p0[1]
        a2 = p1[2] - p0[2]
        b0 = p2[0] - p0[0]
        b1 = p2[1] - p0[1]
        b2 = p2[2] - p0[2]
        c0 = p3[0] - p0[0]
        c1 = p3[1] - p0[1]
        c2 = p3[2] - p0[2]
        x0 = b1 * c2 - b2 * c1
        x1 = b2 * c0 - b0 * c2
        x2 = b0 * c1 - b1 * c0
        out[t] = _dot(a0, a1, a2, x0, x1, x2)
    return out


# --------------------------------------------------------------------------- rule II


@nb.njit(**_JIT)
def face_triples(tets: np.ndarray, where: np.ndarray) -> np.ndarray:
    """The sorted vertex triples of the faces ``where = 4 t + f``.

    returns : (k, 3) int64
    """
    out = np.empty((where.shape[0], 3), dtype=np.int64)
    for i in range(where.shape[0]):
        t = where[i] // 4
        f = where[i] % 4
        a, b, c = _sort3(tets[t, _FACE[f, 0]], tets[t, _FACE[f, 1]], tets[t, _FACE[f, 2]])
        out[i, 0] = a
        out[i, 1] = b
        out[i, 2] = c
    return out


@nb.njit(**_JIT)
def bridge_samples(points: np.ndarray, faces: np.ndarray, ts: np.ndarray):
    """The samples of rule II (sculpt.face_vertex_marks): for each face vertex the points
    ``x + t (c - x)`` towards the incentre ``c``, and the incentres.

    faces : (k, 3) int64; ts : (s,) float
    returns : samples (3 s k, 3) ordered [face][vertex][t]; incentres (k, 3)
    """
    k = faces.shape[0]
    ns = ts.shape[0]
    seg = np.empty((3 * ns * k, 3))
    inc = np.empty((k, 3))
    side = np.empty(3)
    for i in range(k):
        for j in range(3):
            a = points[faces[i, (j + 1) % 3]]
            b = points[faces[i, (j + 2) % 3]]
            d0 = a[0] - b[0]
            d1 = a[1] - b[1]
            d2 = a[2] - b[2]
            side[j] = math.sqrt(_dot(d0, d1, d2, d0, d1, d2))
        den = max((side[0] + side[1]) + side[2], 1e-300)
        for c in range(3):
            acc = 0.0  # np.einsum("kj,kji->ki"): a sequential sum into the zeroed output
            for j in range(3):
                acc += side[j] * points[faces[i, j], c]
            inc[i, c] = acc / den
        for j in range(3):
            x = points[faces[i, j]]
            for q in range(ns):
                row = (3 * i + j) * ns + q
                for c in range(3):
                    seg[row, c] = x[c] + ts[q] * (inc[i, c] - x[c])
    return seg, inc


@nb.njit(**_JIT)
def bridge_from_marks(tets: np.ndarray, ids: np.ndarray, marks: np.ndarray) -> np.ndarray:
    """Rule II from the face marks: a tet is a bridge when one of its vertices has 3 marks
    (one per face it lies on) or at least two vertices have 2 or more.

    tets : (m, 4) int64; ids : (m, 4) int64, face id of each face
    marks : (nf, 3) bool, per face id, one flag per vertex of the sorted triple
    returns : (m,) bool
    """
    m = tets.shape[0]
    out = np.zeros(m, dtype=np.bool_)
    count = np.empty(4, dtype=np.int64)
    for t in range(m):
        count[:] = 0
        for f in range(4):
            s0, s1, _ = _sort3(tets[t, _FACE[f, 0]], tets[t, _FACE[f, 1]], tets[t, _FACE[f, 2]])
            fid = ids[t, f]
            for j in range(3):
                v = tets[t, _FACE[f, j]]
                pos = 0 if v == s0 else (1 if v == s1 else 2)
                if marks[fid, pos]:
                    count[_FACE[f, j]] += 1
        three = False
        two = 0
        for v in range(4):
            if count[v] == 3:
                three = True
            if count[v] >= 2:
                two += 1
        out[t] = three or two >= 2
    return out


@nb.njit(**_JIT)
def unknown_faces(ids: np.ndarray, rows: np.ndarray, known: np.ndarray) -> np.ndarray:
    """The face ids of the tets ``rows`` not yet ``known``, each once; marks them known.

    returns : (j,) int64, in order of first appearance
    """
    out = np.empty(4 * rows.shape[0], dtype=np.int64)
    k = 0
    for r in range(rows.shape[0]):
        for f in range(4):
            i = ids[rows[r], f]
            if not known[i]:
                known[i] = True
                out[k] = i
                k += 1
    return out[:k]


# --------------------------------------------------------------------------- sculpting


@nb.njit(**_JIT)
def _row_max(a: np.ndarray, t: int) -> float:
    # ndarray.max: the largest entry, NaN if there is one
    best = a[t, 0]
    for j in range(1, a.shape[1]):
        v = a[t, j]
        if v > best or v != v:
            best = v
            if v != v:
                break
    return best


@nb.njit(**_JIT)
def sculpt_candidates(
    tets: np.ndarray,
    elen: np.ndarray,
    hmid: np.ndarray,
    dist_c: np.ndarray,
    sc: np.ndarray,
    dv: np.ndarray,
    sv: np.ndarray,
    eps_hat: float,
    near_rel: float,
):
    """The candidate flags of sculpt.sculpt_adjacency, tet by tet.

    tets : (m, 4); elen, hmid : (m, 6) edge lengths and M f at the edge midpoints
    dist_c, sc : (m,) signed distance estimate and M f at the centroids
    dv, sv : (n,) signed distance estimate and M f at the vertices
    returns : shallow, near, reach (m,) bool::

        rho = max(elen / hmid); shallow = dist_c > -eps_hat sc max(1, rho)
        near = any(dv > -near_rel sv) | (dist_c > -near_rel sc)
        reach = any(dv > -1.1 max(elen))
    """
    m = tets.shape[0]
    shallow = np.empty(m, dtype=np.bool_)
    near = np.empty(m, dtype=np.bool_)
    reach = np.empty(m, dtype=np.bool_)
    ratio = np.empty((1, 6))
    for t in range(m):
        for j in range(6):
            ratio[0, j] = elen[t, j] / hmid[t, j]
        rho = _row_max(ratio, 0)
        grow = rho if (rho > 1.0 or rho != rho) else 1.0
        shallow[t] = dist_c[t] > -eps_hat * sc[t] * grow
        far = -1.1 * _row_max(elen, t)
        nr = False
        rc = False
        for k in range(4):
            v = tets[t, k]
            if dv[v] > -near_rel * sv[v]:
                nr = True
            if dv[v] > far:
                rc = True
        near[t] = nr or dist_c[t] > -near_rel * sc[t]
        reach[t] = rc
    return shallow, near, reach


@nb.njit(**_JIT)
def guarded_vertices(
    tets: np.ndarray,
    deep_v: np.ndarray,
    enters: np.ndarray,
    dv: np.ndarray,
    sv: np.ndarray,
    limit: float,
) -> np.ndarray:
    """``(deep_v[tets] & ~enters) | (dv[tets] < -limit * sv[tets])``.

    returns : (m, 4) bool
    """
    m = tets.shape[0]
    out = np.empty((m, 4), dtype=np.bool_)
    for t in range(m):
        for k in range(4):
            v = tets[t, k]
            out[t, k] = (deep_v[v] and not enters[t, k]) or dv[v] < -limit * sv[v]
    return out


@nb.njit(**_JIT)
def boundary_vertex_counts(tets: np.ndarray, isb: np.ndarray, n_points: int) -> np.ndarray:
    """How many flagged faces each vertex lies on.

    returns : (n_points,) int64
    """
    out = np.zeros(n_points, dtype=np.int64)
    for t in range(tets.shape[0]):
        for f in range(4):
            if isb[t, f]:
                for j in range(3):
                    out[tets[t, _FACE[f, j]]] += 1
    return out


@nb.njit(**_JIT)
def remove_tets(tets, nbr, alive, isb, ext, bcount, gone) -> bool:
    """Kill the alive tets ``gone`` and update the boundary state in place: the flags
    ``isb``, ``ext`` of :func:`boundary_flags` and the counts of :func:`boundary_vertex_counts`
    (the faces of the dead tets leave the boundary, the faces of their alive neighbours across
    them join it).

    returns : False when the adjacency is not mutual (then the state must be recomputed)
    """
    for i in range(gone.shape[0]):
        t = gone[i]
        alive[t] = False
        ext[t] = False
        for f in range(4):
            if isb[t, f]:
                isb[t, f] = False
                for j in range(3):
                    bcount[tets[t, _FACE[f, j]]] -= 1
    for i in range(gone.shape[0]):
        t = gone[i]
        for f in range(4):
            o = nbr[t, f]
            if o < 0 or not alive[o]:
                continue
            g = 0
            while g < 4 and nbr[o, g] != t:
                g += 1
            if g == 4:
                return False
            if not isb[o, g]:
                isb[o, g] = True
                ext[o] = True
                for j in range(3):
                    bcount[tets[o, _FACE[g, j]]] += 1
    return True


@nb.njit(**_JIT)
def removable(tets, ext, cond, guarded, bcount) -> np.ndarray:
    """``ext & cond & pocket_free``: external tets meeting ``cond`` whose removal exposes no
    guarded vertex (every guarded vertex already lies on a boundary face).

    returns : (m,) bool
    """
    m = tets.shape[0]
    out = np.zeros(m, dtype=np.bool_)
    for t in range(m):
        if ext[t] and cond[t]:
            ok = True
            for k in range(4):
                if guarded[t, k] and bcount[tets[t, k]] == 0:
                    ok = False
                    break
            out[t] = ok
    return out


# --------------------------------------------------------------------------- optimization
#
# The per-tet parts of meshing.optimize (ALGORITHM.md section 7): the element measure phi of
# S = X^T B / s, its vertex gradient and its PSD-projected, basis-reduced vertex Hessian. They
# repeat the numpy code of optimize.element_derivatives_numpy operation for operation, so they
# are equal bit for bit (tests/meshing/test_optimize_kernels.py): einsum's summation orders on
# this numpy, found by test, are "mai,aj->mij", "aj,mjc->mac", "mcd,mcx->mdx",
# "mdai,maic->mdac", "makc,mak->mac" and the strided "mi,mi->m" in sequence from 0.0, the
# contiguous 3-term "mi,mi->m" and "aj,mij->mai" as (p0 + p2) + p1 (two SSE lanes), "mij,mij->m"
# as the two lanes of the even and odd products; numpy's stacked ``W^T @ W`` is OpenBLAS's SYRK,
# one fused multiply-add per term in order. The SVD and the 3 x 3 eigh stay LAPACK's (numpy).
# All serial: on the shared two cores (load 2-3) prange made the optimizer slower (D2: 9.0 s
# with two threads, 7.3 s with one).

from llvmlite import ir as llvm_ir  # noqa: E402
from numba.core import cgutils  # noqa: E402
from numba.extending import intrinsic  # noqa: E402

_OPT_JIT = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")


@nb.njit(**_OPT_JIT)
def _opt_chi(d, eps):
    """optimize.chi at one ``d``: chi, chi', chi''."""
    r = math.sqrt(eps * eps + d * d)
    if d > 0:
        c = 0.5 * (d + r)
    elif r > 0:
        c = eps * eps / (2.0 * (r - d))
    else:
        c = 0.0
    if r > 0:
        c1 = c / r
        c2 = eps * eps / (2.0 * r**3.0)
    else:
        c1 = 0.5
        c2 = 0.0
    return c, c1, c2


@nb.njit(**_OPT_JIT)
def _opt_phi(t, d, eps, theta, order):
    """optimize._phi_scalars at one ``(t, d)``: phi, F_t, F_d, F_td, F_dd (the derivatives
    past ``order`` are 0)."""
    c, c1, c2 = _opt_chi(d, eps)
    ok = c > 0
    cs = c if ok else 1.0
    g = cs ** (-2.0 / 3.0) / 3.0
    n = d * d + 1.0
    phi = theta * n / (2.0 * cs) + (1.0 - theta) * t * g if ok else np.inf
    if order == 0:
        return phi, 0.0, 0.0, 0.0, 0.0
    g1 = -(2.0 / 9.0) * cs ** (-5.0 / 3.0) * c1
    a = 2.0 * d * cs - n * c1
    mu1 = a / (2.0 * cs * cs)
    f_t = (1.0 - theta) * g
    f_d = theta * mu1 + (1.0 - theta) * t * g1
    if order == 1:
        return phi, f_t, f_d, 0.0, 0.0
    g2 = -(2.0 / 9.0) * (cs ** (-5.0 / 3.0) * c2 - (5.0 / 3.0) * cs ** (-8.0 / 3.0) * c1 * c1)
    mu2 = ((2.0 * cs - n * c2) * cs - 2.0 * c1 * a) / (2.0 * cs**3.0)
    f_td = (1.0 - theta) * g1
    f_dd = theta * mu2 + (1.0 - theta) * t * g2
    return phi, f_t, f_d, f_td, f_dd


@nb.njit(**_OPT_JIT)
def _opt_jacobian(X, k, bref, s, S):
    """``S = X^T B / s`` of tet ``k`` into ``S (3, 3)`` (optimize.element_jacobians)."""
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for a in range(4):
                acc += X[k, a, i] * bref[a, j]
            S[i, j] = acc / s


@nb.njit(**_OPT_JIT)
def _opt_invariants(S, cof):
    """optimize._invariants: fills ``cof (3, 3)``, returns ``t = |S|^2`` and ``d = det S``."""
    for c in range(3):
        p = (c + 1) % 3
        q = (c + 2) % 3
        cof[0, c] = S[1, p] * S[2, q] - S[2, p] * S[1, q]
        cof[1, c] = S[2, p] * S[0, q] - S[0, p] * S[2, q]
        cof[2, c] = S[0, p] * S[1, q] - S[1, p] * S[0, q]
    d = 0.0 + S[0, 0] * cof[0, 0] + S[1, 0] * cof[1, 0] + S[2, 0] * cof[2, 0]
    even = 0.0
    odd = 0.0
    for e in range(3, -1, -1):  # the products 0, 2, 4, 6 and 1, 3, 5, 7 summed from the back
        x = S[(2 * e) // 3, (2 * e) % 3]
        y = S[(2 * e + 1) // 3, (2 * e + 1) % 3]
        even = x * x + even
        odd = y * y + odd
    even = S[2, 2] * S[2, 2] + even
    t = 0.0 + (even + (0.0 + odd))
    return t, d


@nb.njit(**_OPT_JIT)
def _opt_gradient(S, cof, s, w, f_t, f_d, bref, G):
    """``G (4, 3) = (w / s) B dphi`` with ``dphi = 2 F_t S + F_d cof`` (unscaled by a power)."""
    dphi = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            dphi[i, j] = 2.0 * f_t * S[i, j] + f_d * cof[i, j]
    ws = w / s
    for a in range(4):
        for i in range(3):
            p0 = bref[a, 0] * dphi[i, 0]
            p1 = bref[a, 1] * dphi[i, 1]
            p2 = bref[a, 2] * dphi[i, 2]
            G[a, i] = ws * (0.0 + ((p0 + p2) + p1))


@nb.njit(**_OPT_JIT)
def tet_energies(X, s, bref, unit_volume, eps, theta, power):
    """optimize.element_energy: ``w phi^power`` with ``w = unit_volume s^3``.

    X : (m, 4, 3) float, the tets' corners; s : (m,) float; bref : (4, 3) optimize._BREF
    returns : (m,) float (+inf where chi <= 0)
    """
    m = X.shape[0]
    out = np.empty(m)
    for k in range(m):
        S = np.empty((3, 3))
        cof = np.empty((3, 3))
        _opt_jacobian(X, k, bref, s[k], S)
        t, d = _opt_invariants(S, cof)
        phi = _opt_phi(t, d, eps, theta, 0)[0]
        w = unit_volume * s[k] ** 3.0
        out[k] = w * (phi if power == 1.0 else phi**power)
    return out


@nb.njit(**_OPT_JIT)
def tet_gradients(X, s, bref, unit_volume, eps, theta, power):
    """optimize.element_derivatives with ``hessian="none"``: energies and vertex gradients.

    X : (m, 4, 3) float; s : (m,) float; bref : (4, 3)
    returns : E (m,), G (m, 4, 3), phi (m,)
    """
    m = X.shape[0]
    E = np.empty(m)
    G = np.empty((m, 4, 3))
    phis = np.empty(m)
    for k in range(m):
        S = np.empty((3, 3))
        cof = np.empty((3, 3))
        _opt_jacobian(X, k, bref, s[k], S)
        t, d = _opt_invariants(S, cof)
        phi, f_t, f_d, _, _ = _opt_phi(t, d, eps, theta, 1)
        w = unit_volume * s[k] ** 3.0
        _opt_gradient(S, cof, s[k], w, f_t, f_d, bref, G[k])
        phis[k] = phi
        if power == 1.0:
            E[k] = w * phi
        else:
            E[k] = w * phi**power
            scale = power * phi ** (power - 1.0)
            for a in range(4):
                for i in range(3):
                    G[k, a, i] = scale * G[k, a, i]
    return E, G, phis


@nb.njit(**_OPT_JIT)
def tet_jacobians(X, s, bref):
    """optimize.element_jacobians: ``S = X^T B / s``.

    X : (m, 4, 3) float; s : (m,) float; bref : (4, 3)
    returns : (m, 3, 3)
    """
    m = X.shape[0]
    S = np.empty((m, 3, 3))
    for k in range(m):
        _opt_jacobian(X, k, bref, s[k], S[k])
    return S


@intrinsic
def _fma(typingctx, a, b, c):
    """``a b + c`` rounded once (llvm.fma): OpenBLAS's GEMM/SYRK kernels accumulate so."""
    sig = nb.types.float64(nb.types.float64, nb.types.float64, nb.types.float64)

    def codegen(context, builder, signature, args):
        fnty = llvm_ir.FunctionType(llvm_ir.DoubleType(), [llvm_ir.DoubleType()] * 3)
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.fma.f64")
        return builder.call(fn, args)

    return sig, codegen


@nb.njit(**_OPT_JIT)
def _det3_negative(W):
    """``det W < 0`` for a 3 x 3 orthogonal W (its determinant is +-1: the sign is robust)."""
    d = (
        W[0, 0] * (W[1, 1] * W[2, 2] - W[1, 2] * W[2, 1])
        - W[0, 1] * (W[1, 0] * W[2, 2] - W[1, 2] * W[2, 0])
        + W[0, 2] * (W[1, 0] * W[2, 1] - W[1, 1] * W[2, 0])
    )
    return d < 0


_OPT_PAIRS = np.array([[1, 2, 0], [0, 2, 1], [0, 1, 2]], dtype=np.int64)
"""optimize._PAIRS: the index pairs of the flip and twist modes and the third index."""


@nb.njit(**_OPT_JIT)
def tet_scaling_systems(U, sig, Vt, eps, theta):
    """optimize._rotation_svd and the scaling block ``K`` of optimize._eigensystem from LAPACK's
    SVD ``S = U diag(sig) Vt``: U and V turned into rotations (sig[2] takes the signs), the
    3 x 3 Hessian ``K`` in ``sig`` and the flip and twist eigenvalues, bit for bit.

    U, Vt : (m, 3, 3); sig : (m, 3) (np.linalg.svd)
    returns : U (m, 3, 3), V (m, 3, 3), sig (m, 3), K (m, 3, 3), lam (m, 9) with lam[:, 3:]
    filled (flip 3-5, twist 6-8; 0-2 are the eigenvalues of K, left 0)
    """
    m = U.shape[0]
    Uo = U.copy()
    V = np.empty((m, 3, 3))
    sg = sig.copy()
    K = np.empty((m, 3, 3))
    lam = np.zeros((m, 9))
    for k in range(m):
        for i in range(3):
            for j in range(3):
                V[k, i, j] = Vt[k, j, i]
        if _det3_negative(Uo[k]):
            for i in range(3):
                Uo[k, i, 2] *= -1.0
            sg[k, 2] *= -1.0
        if _det3_negative(V[k]):
            for i in range(3):
                V[k, i, 2] *= -1.0
            sg[k, 2] *= -1.0
        s0, s1, s2 = sg[k, 0], sg[k, 1], sg[k, 2]
        t = 0.0 + ((s0 * s0 + s2 * s2) + s1 * s1)
        d = s0 * s1 * s2
        _, f_t, f_d, f_td, f_dd = _opt_phi(t, d, eps, theta, 2)
        c = (s1 * s2, s0 * s2, s0 * s1)
        for i in range(3):
            for j in range(3):
                eye = 1.0 if i == j else 0.0
                sc = sg[k, i] * c[j] + sg[k, j] * c[i]
                K[k, i, j] = ((2.0 * f_t) * eye + (2.0 * f_td) * sc) + f_dd * (c[i] * c[j])
        for p in range(3):
            i, j, kk = _OPT_PAIRS[p, 0], _OPT_PAIRS[p, 1], _OPT_PAIRS[p, 2]
            K[k, i, j] += f_d * sg[k, kk]
            K[k, j, i] += f_d * sg[k, kk]
            lam[k, 3 + p] = 2.0 * f_t - f_d * sg[k, kk]
            lam[k, 6 + p] = 2.0 * f_t + f_d * sg[k, kk]
    return Uo, V, sg, K, lam


@nb.njit(**_OPT_JIT)
def tet_psd_hessians(U, V, q, lam, s, w, bref, bases, reduce, G, phi, power, correct):
    """The PSD vertex Hessians of optimize.element_derivatives_numpy (``hessian="psd"``) from
    the eigensystem: the nine modes in vertex space (``u_a v_b^T -> (B v_b / s) (x) u_a``),
    reduced to the bases of the tets ``reduce``, scaled by ``sqrt(w max(lam, 0))`` and
    multiplied out as numpy's ``W^T @ W`` does (BLAS SYRK: fused multiply-adds over the modes
    in order), then, with ``correct``, ``scale H + c2 g g^T`` for the power; bit for bit.

    U, V, q : (m, 3, 3); lam : (m, 9); s, w : (m,); bref : (4, 3); bases : (m, 4, 3, 3)
    (read where ``reduce (m,) bool`` and, with ``correct``, for g); G : (m, 4, 3) unscaled
    gradients; phi : (m,); correct : add the power's term (``bases.shape[0] == 0``: g = G)
    returns : (m, 12, 12)
    """
    m = U.shape[0]
    H = np.empty((m, 12, 12))
    r2 = np.sqrt(0.5)
    has_bases = bases.shape[0] > 0
    for k in range(m):
        P = np.empty((4, 3))
        W = np.empty((9, 12))
        for a in range(4):
            for c in range(3):
                acc = 0.0
                for j in range(3):
                    acc += bref[a, j] * V[k, j, c]
                P[a, c] = acc / s[k]
        for x in range(4):
            for y in range(3):
                col = 3 * x + y
                for dd in range(3):
                    acc = 0.0
                    for c in range(3):
                        acc += q[k, c, dd] * (P[x, c] * U[k, y, c])
                    W[dd, col] = acc
                for p in range(3):
                    i, j = _OPT_PAIRS[p, 0], _OPT_PAIRS[p, 1]
                    oij = P[x, i] * U[k, y, j]
                    oji = P[x, j] * U[k, y, i]
                    W[3 + p, col] = r2 * (oij + oji)
                    W[6 + p, col] = r2 * (oij - oji)
        if reduce[k]:
            for mode in range(9):
                for x in range(4):
                    w0 = W[mode, 3 * x]
                    w1 = W[mode, 3 * x + 1]
                    w2 = W[mode, 3 * x + 2]
                    for c in range(3):
                        acc = 0.0
                        acc += w0 * bases[k, x, 0, c]
                        acc += w1 * bases[k, x, 1, c]
                        acc += w2 * bases[k, x, 2, c]
                        W[mode, 3 * x + c] = acc
        for mode in range(9):
            lm = lam[k, mode]
            f = math.sqrt(w[k] * (lm if (lm >= 0.0 or lm != lm) else 0.0))
            for col in range(12):
                W[mode, col] = W[mode, col] * f
        Hk = H[k]
        for p in range(12):
            for r in range(p, 12):
                acc = 0.0
                for mode in range(9):
                    acc = _fma(W[mode, p], W[mode, r], acc)
                Hk[p, r] = acc
                Hk[r, p] = acc
        if correct:
            g = np.empty(12)
            for x in range(4):
                for c in range(3):
                    if has_bases:
                        acc = 0.0
                        for i in range(3):
                            acc += bases[k, x, i, c] * G[k, x, i]
                        g[3 * x + c] = acc
                    else:
                        g[3 * x + c] = G[k, x, c]
            scale = power * phi[k] ** (power - 1.0)
            c2 = (power - 1.0) * scale / (phi[k] * w[k])
            for p in range(12):
                for r in range(12):
                    Hk[p, r] = scale * Hk[p, r] + c2 * (g[p] * g[r])
    return H


@nb.njit(**_OPT_JIT)
def scatter_blocks(blk_idx, rows, H, H_old, size):
    """optimize.ReducedSystem.blocks: ``np.bincount`` of the tets' 3 x 3 blocks into the BSR
    pattern, in the same order (tet, vertex a, vertex b, row, column), of ``H`` or, with
    ``H_old`` non-empty, of ``H - H_old[rows]``.

    blk_idx : (m, 144) int; rows : (k,) int, the tets of ``H``; H : (k, 12, 12);
    H_old : (m, 12, 12) or (0, 12, 12); size : 9 nblocks
    returns : (size,) float
    """
    out = np.zeros(size)
    diff = H_old.shape[0] > 0
    for r in range(rows.shape[0]):
        t = rows[r]
        for a in range(4):
            for b in range(4):
                for i in range(3):
                    for j in range(3):
                        v = H[r, 3 * a + i, 3 * b + j]
                        if diff:
                            v = v - H_old[t, 3 * a + i, 3 * b + j]
                        out[blk_idx[t, (4 * a + b) * 9 + 3 * i + j]] += v
    return out


@nb.njit(**_OPT_JIT)
def _einsum_dot(a, b):
    """``np.einsum("i,i->", a, b)``: numpy's buffered iteration hands the loop chunks of 8192;
    each is summed in two SSE lanes, four pairs at a time from the back, and added to the
    result."""
    n = a.shape[0]
    out = 0.0
    for s0 in range(0, n, 8192):
        e = min(n, s0 + 8192)
        l0 = 0.0
        l1 = 0.0
        k = s0
        while e - k >= 8:
            t0 = a[k + 6] * b[k + 6] + l0
            t1 = a[k + 7] * b[k + 7] + l1
            t0 = a[k + 4] * b[k + 4] + t0
            t1 = a[k + 5] * b[k + 5] + t1
            t0 = a[k + 2] * b[k + 2] + t0
            t1 = a[k + 3] * b[k + 3] + t1
            l0 = a[k] * b[k] + t0
            l1 = a[k + 1] * b[k + 1] + t1
            k += 8
        while k < e:
            l0 = a[k] * b[k] + l0
            if k + 1 < e:
                l1 = a[k + 1] * b[k + 1] + l1
            k += 2
        out = out + (l0 + l1)
    return out


@nb.njit(**_OPT_JIT)
def bsr_matvec3(indptr, indices, data, x):
    """``A @ x`` for the BSR matrix ``(data (nblocks, 3, 3), indices, indptr)`` as scipy's
    bsr_matvec sums it (block by block along a row, each row of a block in order).

    returns : (3 n,) float
    """
    n = indptr.shape[0] - 1
    y = np.zeros(3 * n)
    for i in range(n):
        for jj in range(indptr[i], indptr[i + 1]):
            j = indices[jj]
            for r in range(3):
                acc = y[3 * i + r]
                for c in range(3):
                    acc += data[jj, r, c] * x[3 * j + c]
                y[3 * i + r] = acc
    return y


@nb.njit(**_OPT_JIT)
def _block_jacobi(dinv, r, z):
    """``np.einsum("nij,nj->ni", dinv, r)`` ((p0 + p2) + p1 per row) into ``z``."""
    for i in range(dinv.shape[0]):
        for a in range(3):
            p0 = dinv[i, a, 0] * r[3 * i]
            p1 = dinv[i, a, 1] * r[3 * i + 1]
            p2 = dinv[i, a, 2] * r[3 * i + 2]
            z[3 * i + a] = 0.0 + ((p0 + p2) + p1)


@nb.njit(**_OPT_JIT)
def pcg_bsr3(indptr, indices, data, b, dinv, rtol, maxiter):
    """optimize._pcg with the block-Jacobi preconditioner ``dinv (n, 3, 3)`` on the BSR
    matrix of :func:`bsr_matvec3`, operation for operation (same stops, same updates).

    returns : x (3 n,), iterations
    """
    x = np.zeros_like(b)
    r = b.copy()
    z = np.empty_like(b)
    _block_jacobi(dinv, r, z)
    p = z.copy()
    rz = _einsum_dot(r, z)
    stop = rtol * math.sqrt(_einsum_dot(b, b))
    k = 0
    while k < maxiter:
        k += 1
        Ap = bsr_matvec3(indptr, indices, data, p)
        pAp = _einsum_dot(p, Ap)
        if not pAp > 0:
            break
        alpha = rz / pAp
        for i in range(x.shape[0]):
            x[i] = x[i] + alpha * p[i]
            r[i] = r[i] - alpha * Ap[i]
        if math.sqrt(_einsum_dot(r, r)) <= stop:
            break
        _block_jacobi(dinv, r, z)
        rz_new = _einsum_dot(r, z)
        beta = rz_new / rz
        for i in range(p.shape[0]):
            p[i] = z[i] + beta * p[i]
        rz = rz_new
    return x, k
