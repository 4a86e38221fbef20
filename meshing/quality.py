"""Mesh quality measures, boundary topology and the benchmark referee (ALGORITHM.md section 10).

Everything here is plain vectorized numpy/scipy over row arrays: ``points (n, 3) float``,
``tets (m, 4) int`` positively oriented (``det[p1-p0, p2-p0, p3-p0] > 0``), boundary triangles
``faces (k, 3) int`` oriented outward. No meshio.

Per-tet measures that are normalized (radius ratio, volume-length) equal 1 for the regular
tetrahedron and tend to 0 for degenerate ones, as in meshplex (``q_radius_ratio``,
``q_vol_rms_edgelength3``); the radius-edge ratio ``R / l_min`` is left unnormalized because
criterion (d) of section 6 is stated in it (regular tet: ``sqrt(6)/4 = 0.612``).

The two referee functions, :func:`feature_recovery` and :func:`surface_distance`, are what the
benchmark scores sharp-edge recovery and geometric fidelity with (``../shared/bench/README.md``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from meshing._typing import FloatArray, IntArray, as_cells, as_points
from meshing.parallel import map_rows

__all__ = [
    "EDGES",
    "FACES",
    "QualityReport",
    "boundary_faces",
    "dihedral_angles",
    "edge_lengths",
    "feature_recovery",
    "point_segment_distance",
    "point_triangle_distance",
    "quality_report",
    "radius_edge_ratio",
    "radius_ratio",
    "sharp_edges",
    "solid_euler",
    "surface_check",
    "surface_distance",
    "tet_volumes",
    "volume_length",
]

EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)
"""Local vertex pairs of the six tet edges; column ``j`` of the dihedral angles is edge ``j``."""

FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)
"""Face ``i`` is opposite local vertex ``i``; outward ``(b-a) x (c-a)`` for a positive tet."""

_OPPOSITE = np.array([[2, 3], [1, 3], [1, 2], [0, 3], [0, 2], [0, 1]], dtype=np.int64)


class ImplicitLike(Protocol):
    """What the referee needs of an implicit function: ``u < 0`` inside, and its gradient."""

    def eval(self, x: FloatArray) -> tuple[FloatArray, FloatArray]: ...


# ---------------------------------------------------------------------------------------------
# per-tet measures


def _corners(points: FloatArray, tets: IntArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Edge vectors ``a = p1 - p0``, ``b = p2 - p0``, ``c = p3 - p0``, each ``(m, 3)``."""
    p0 = points[tets[:, 0]]
    return points[tets[:, 1]] - p0, points[tets[:, 2]] - p0, points[tets[:, 3]] - p0


def _dot(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.einsum("ij,ij->i", a, b)


def _norm(a: FloatArray) -> FloatArray:
    return np.sqrt(_dot(a, a))


def _cross3(a: FloatArray, b: FloatArray) -> FloatArray:
    """Cross product of arrays whose first axis holds the three components."""
    return np.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def tet_volumes(points: npt.ArrayLike, tets: npt.ArrayLike) -> FloatArray:
    """Signed volumes ``det[p1-p0, p2-p0, p3-p0] / 6``.

    points : (n, 3) float
    tets : (m, 4) int
    returns : (m,) float, positive for positively oriented tets
    """
    points, tets = as_points(points), as_cells(tets, 4, "tets")
    a, b, c = _corners(points, tets)
    return _dot(np.cross(a, b), c) / 6.0


def edge_lengths(points: npt.ArrayLike, tets: npt.ArrayLike) -> FloatArray:
    """Lengths of the six edges of every tet, in the order of :data:`EDGES`.

    returns : (m, 6) float
    """
    points, tets = as_points(points), as_cells(tets, 4, "tets")
    d = points[tets[:, EDGES[:, 1]]] - points[tets[:, EDGES[:, 0]]]
    return np.sqrt(np.einsum("mek,mek->me", d, d))


def dihedral_angles(points: npt.ArrayLike, tets: npt.ArrayLike) -> FloatArray:
    """Interior dihedral angles at the six edges, in degrees.

    For edge ``(i, j)`` with opposite vertices ``k, l`` the angle is the one between the
    components of ``p_k - p_i`` and ``p_l - p_i`` orthogonal to ``e = p_j - p_i``. The normals
    ``e x (p_k - p_i)`` and ``e x (p_l - p_i)`` are those components turned by 90 degrees about
    ``e``, so they include the same angle; their cross product is ``e det`` (``det = 6 V``),
    so the angle is ``atan2(|e| |det|, (e x u) . (e x w))``, accurate for slivers and needles.
    Degenerate edges (zero length) give 0.

    points : (n, 3) float
    tets : (m, 4) int
    returns : (m, 6) float, column ``j`` is the edge ``EDGES[j]``
    """
    points, tets = as_points(points), as_cells(tets, 4, "tets")
    # row-wise: blocks of tets on both cores give the same bits (meshing.parallel)
    return map_rows(lambda t: _dihedral_angles(points, t), tets)


def _dihedral_angles(points: FloatArray, tets: IntArray) -> FloatArray:
    """:func:`dihedral_angles` of validated input: points (n, 3) float, tets (m, 4) int."""
    # coordinate planes (3, m, 4): component-wise arithmetic is several times faster than
    # np.cross / einsum over (m, 6, 3) stacks
    p = np.moveaxis(points[tets], 2, 0)
    pi, pj = p[:, :, EDGES[:, 0]], p[:, :, EDGES[:, 1]]
    e = pj - pi
    u = p[:, :, _OPPOSITE[:, 0]] - pi
    w = p[:, :, _OPPOSITE[:, 1]] - pi
    nu, nw = _cross3(e, u), _cross3(e, w)
    cos_part = nu[0] * nw[0] + nu[1] * nw[1] + nu[2] * nw[2]
    a, b, c = p[:, :, 1] - p[:, :, 0], p[:, :, 2] - p[:, :, 0], p[:, :, 3] - p[:, :, 0]
    n = _cross3(a, b)
    det = np.abs(n[0] * c[0] + n[1] * c[1] + n[2] * c[2])
    sin_part = np.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2]) * det[:, None]
    return np.degrees(np.arctan2(sin_part, cos_part))


def _circum_and_areas(
    points: FloatArray, tets: IntArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(V, |N|, S)``: signed volume, ``|N| = 12 |V| R``, total face area ``S``."""
    a, b, c = _corners(points, tets)
    vol = _dot(np.cross(a, b), c) / 6.0
    aa, bb, cc = _dot(a, a), _dot(b, b), _dot(c, c)
    n = aa[:, None] * np.cross(b, c) + bb[:, None] * np.cross(c, a) + cc[:, None] * np.cross(a, b)
    area = 0.5 * (
        _norm(np.cross(a, b))
        + _norm(np.cross(b, c))
        + _norm(np.cross(c, a))
        + _norm(np.cross(b - a, c - a))
    )
    return vol, _norm(n), area


def radius_ratio(points: npt.ArrayLike, tets: npt.ArrayLike) -> FloatArray:
    """Normalized radius ratio ``3 r_in / R_circ`` (1 regular, 0 degenerate).

    ``R = |a^2 (b x c) + b^2 (c x a) + c^2 (a x b)| / (12 V)`` and ``r_in = 3 V / S``
    (section 10) combine to ``108 V^2 / (S |N|)``, which needs no division by ``V``.
    Orientation is ignored (``>= 0``); inverted tets are counted with :func:`tet_volumes`.

    returns : (m,) float in [0, 1]
    """
    points, tets = as_points(points), as_cells(tets, 4, "tets")
    vol, n, area = _circum_and_areas(points, tets)
    den = area * n
    return np.divide(108.0 * vol * vol, den, out=np.zeros_like(vol), where=den > 0)


def radius_edge_ratio(points: npt.ArrayLike, tets: npt.ArrayLike) -> FloatArray:
    """Circumradius over shortest edge ``R / l_min`` (regular tet ``sqrt(6)/4``; ``inf`` if flat).

    returns : (m,) float
    """
    points, tets = as_points(points), as_cells(tets, 4, "tets")
    vol, n, _ = _circum_and_areas(points, tets)
    lmin = edge_lengths(points, tets).min(axis=1)
    den = 12.0 * np.abs(vol) * lmin
    return np.divide(n, den, out=np.full_like(vol, np.inf), where=den > 0)


def volume_length(points: npt.ArrayLike, tets: npt.ArrayLike) -> FloatArray:
    """Signed volume-length measure ``6 sqrt(2) V / l_rms^3`` (1 regular, < 0 inverted).

    returns : (m,) float
    """
    points, tets = as_points(points), as_cells(tets, 4, "tets")
    vol = tet_volumes(points, tets)
    l = edge_lengths(points, tets)
    lrms3 = np.mean(l * l, axis=1) ** 1.5
    return np.divide(6.0 * math.sqrt(2.0) * vol, lrms3, out=np.zeros_like(vol), where=lrms3 > 0)


# ---------------------------------------------------------------------------------------------
# topology


def _row_key(rows: IntArray) -> IntArray | None:
    """One int64 per row that orders rows lexicographically, or None if it would overflow."""
    base = int(rows.max()) + 1 if rows.size else 1
    if rows.min(initial=0) < 0 or base ** rows.shape[1] >= 2**63:
        return None
    key = rows[:, 0].astype(np.int64)
    for j in range(1, rows.shape[1]):
        key = key * base + rows[:, j]
    return key


def _unique_edges(tets: IntArray) -> IntArray:
    """The distinct edges of a tet list, rows ``(lo, hi)``, ``lo < hi``, sorted."""
    e = np.sort(tets[:, EDGES].reshape(-1, 2), axis=1)
    order, starts, _ = _group_rows(e)
    return e[order[starts]]


def _group_rows(rows: IntArray) -> tuple[IntArray, IntArray, IntArray]:
    """Group equal rows of a sorted-within-row int array.

    returns : ``order`` (permutation putting equal rows next to each other), ``starts`` (index
    into ``order`` of each group's first row) and ``counts`` (group sizes)
    """
    if len(rows) == 0:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, empty
    key = _row_key(rows)
    if key is not None:
        order = np.argsort(key, kind="stable")
        s = key[order]
        new = np.ones(len(s), dtype=bool)
        new[1:] = s[1:] != s[:-1]
    else:
        order = np.lexsort(rows.T[::-1])
        s = rows[order]
        new = np.ones(len(s), dtype=bool)
        new[1:] = np.any(s[1:] != s[:-1], axis=1)
    starts = np.flatnonzero(new)
    counts = np.diff(np.append(starts, len(s)))
    return order, starts, counts


def boundary_faces(tets: npt.ArrayLike) -> tuple[IntArray, IntArray]:
    """Faces that belong to exactly one tet, oriented outward.

    Assumes positively oriented tets; face ``i`` of a tet is ``FACES[i]`` (opposite local
    vertex ``i``), whose normal ``(b-a) x (c-a)`` points out of the tet.

    tets : (m, 4) int
    returns : ``faces (k, 3) int`` and ``owner (k,) int`` (index of the tet each face belongs to),
    in the order of the tets and their local faces
    """
    tets = as_cells(tets, 4, "tets")
    m = len(tets)
    allf = tets[:, FACES].reshape(-1, 3)
    order, starts, counts = _group_rows(np.sort(allf, axis=1))
    single = np.sort(order[starts[counts == 1]])
    return allf[single], single // 4 if m else single


def _unique_count(rows: IntArray) -> int:
    return len(_group_rows(np.sort(rows, axis=1))[1])


def solid_euler(tets: npt.ArrayLike) -> int:
    """Euler characteristic ``V - E + F - T`` of the complex of the given tets.

    Only vertices, edges and faces of these tets count (criterion (a) of section 6).
    """
    tets = as_cells(tets, 4, "tets")
    if len(tets) == 0:
        return 0
    v = len(np.unique(tets))
    e = len(_unique_edges(tets))
    f = _unique_count(tets[:, FACES].reshape(-1, 3))
    return int(v - e + f - len(tets))


def _edge_table(faces: IntArray) -> dict[str, IntArray]:
    """Directed half-edges of a triangle list, grouped by undirected edge.

    Half-edge ``3 f + i`` runs from ``faces[f, i]`` to ``faces[f, (i+1) % 3]``.
    """
    tail = faces.reshape(-1)
    head = faces[:, [1, 2, 0]].reshape(-1)
    key = np.stack([np.minimum(tail, head), np.maximum(tail, head)], axis=1)
    order, starts, counts = _group_rows(key)
    group = np.repeat(np.arange(len(starts)), counts)
    return {
        "tail": tail,
        "head": head,
        "key": key,
        "order": order,
        "starts": starts,
        "counts": counts,
        "group_of_sorted": group,
    }


def surface_check(faces: npt.ArrayLike, n_points: int) -> dict[str, Any]:
    """Topology of a triangle surface.

    A surface is ``closed`` when no edge is in only one face; ``manifold`` when no edge is in
    more than two faces, every edge shared by two faces is traversed in opposite directions by
    them (consistent orientation) and the faces around every vertex form a single fan (one
    edge-connected cycle or strip, so no two surface sheets touch at a vertex).
    ``components`` counts the vertex-connected pieces, ``euler`` is ``V - E + F`` over the
    vertices used by faces.

    faces : (k, 3) int
    n_points : number of points the indices refer to
    returns : dict with ``closed, manifold, euler, components, boundary_edges,
    nonmanifold_edges, nonmanifold_vertices, misoriented_edges``
    """
    faces = as_cells(faces, 3, "faces")
    k = len(faces)
    if k == 0:
        return dict(
            closed=True,
            manifold=True,
            euler=0,
            components=0,
            boundary_edges=0,
            nonmanifold_edges=0,
            nonmanifold_vertices=0,
            misoriented_edges=0,
        )
    t = _edge_table(faces)
    counts, order = t["counts"], t["order"]
    boundary_edges = int(np.sum(counts == 1))
    nonmanifold_edges = int(np.sum(counts > 2))
    # consecutive half-edges of one undirected edge (in sorted order) are glued to each other
    same = t["group_of_sorted"][1:] == t["group_of_sorted"][:-1]
    h0, h1 = order[:-1][same], order[1:][same]
    pair_groups = t["group_of_sorted"][:-1][same]
    two = counts[pair_groups] == 2
    misoriented = int(np.sum(t["tail"][h0[two]] == t["tail"][h1[two]]))
    # corners 3 f + i (vertex faces[f, i] in face f); half-edge 3 f + i starts at corner 3 f + i
    # and ends at corner 3 f + (i+1) % 3. Glue the corners of the same vertex across each pair.
    start_corner = np.arange(3 * k)
    end_corner = 3 * (start_corner // 3) + (start_corner % 3 + 1) % 3
    tail, head = t["tail"], t["head"]

    def corner_of(h: IntArray, v: IntArray) -> IntArray:
        return np.where(tail[h] == v, start_corner[h], end_corner[h])

    lo, hi = t["key"][h0, 0], t["key"][h0, 1]
    ca = np.concatenate([corner_of(h0, lo), corner_of(h0, hi)])
    cb = np.concatenate([corner_of(h1, lo), corner_of(h1, hi)])
    graph = coo_matrix((np.ones(len(ca)), (ca, cb)), shape=(3 * k, 3 * k))
    _, label = connected_components(graph, directed=False)
    vert = faces.reshape(-1)
    fans = np.unique(np.stack([vert, label], axis=1), axis=0)
    fans_per_vertex = np.bincount(fans[:, 0], minlength=n_points)
    nonmanifold_vertices = int(np.sum(fans_per_vertex > 1))
    # components over vertices joined by face edges
    used = np.unique(vert)
    vgraph = coo_matrix((np.ones(3 * k), (tail, head)), shape=(n_points, n_points))
    _, vlabel = connected_components(vgraph, directed=False)
    components = len(np.unique(vlabel[used]))
    euler = int(len(used) - len(counts) + k)
    manifold = nonmanifold_edges == 0 and nonmanifold_vertices == 0 and misoriented == 0
    return dict(
        closed=boundary_edges == 0,
        manifold=bool(manifold),
        euler=euler,
        components=int(components),
        boundary_edges=boundary_edges,
        nonmanifold_edges=nonmanifold_edges,
        nonmanifold_vertices=nonmanifold_vertices,
        misoriented_edges=misoriented,
    )


# ---------------------------------------------------------------------------------------------
# sharp edges and the referee


def face_normals(points: npt.ArrayLike, faces: npt.ArrayLike) -> FloatArray:
    """Unnormalized normals ``(b-a) x (c-a)`` (length = twice the area).

    returns : (k, 3) float
    """
    points, faces = as_points(points), as_cells(faces, 3, "faces")
    a = points[faces[:, 0]]
    return np.cross(points[faces[:, 1]] - a, points[faces[:, 2]] - a)


def sharp_edges(points: npt.ArrayLike, faces: npt.ArrayLike, angle: float = 30.0) -> IntArray:
    """Edges shared by exactly two faces whose normals differ by more than ``angle`` degrees.

    Edges of an open rim (one face) or non-manifold edges (three or more) are never sharp.

    points : (n, 3) float
    faces : (k, 3) int, consistently oriented
    returns : (e, 2) int, each row ``(lo, hi)`` with ``lo < hi``, rows sorted
    """
    return _sharp_edge_faces(points, faces, angle)[0]


def _sharp_edge_faces(
    points: npt.ArrayLike, faces: npt.ArrayLike, angle: float
) -> tuple[IntArray, IntArray]:
    """The sharp edges ``(e, 2)`` and the two faces ``(e, 2)`` that meet at each."""
    points, faces = as_points(points), as_cells(faces, 3, "faces")
    if len(faces) == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros((0, 2), dtype=np.int64)
    n = face_normals(points, faces)
    t = _edge_table(faces)
    sel = t["counts"] == 2
    h0 = t["order"][t["starts"][sel]]
    h1 = t["order"][t["starts"][sel] + 1]
    n0, n1 = n[h0 // 3], n[h1 // 3]
    ang = np.degrees(np.arctan2(_norm(np.cross(n0, n1)), _dot(n0, n1)))
    keep = ang > angle
    return t["key"][h0[keep]], np.stack([h0[keep] // 3, h1[keep] // 3], axis=1)


def _true_turn(f: ImplicitLike, points: FloatArray, faces: IntArray, pairs: IntArray, h: float):
    """Angle (degrees) between the true surface normals under the two faces of each edge.

    Each face's centroid is taken onto ``u = 0`` by Newton steps and the unit gradients there
    are compared.

    pairs : (e, 2) face indices; returns : (e,) float
    """
    c = points[faces[pairs.ravel()]].mean(axis=1)
    x, _ = _newton_to_surface(f, c, h)
    _, g = f.eval(x)
    g = g / np.maximum(_norm(g), 1e-300)[:, None]
    g0, g1 = g[0::2], g[1::2]
    return np.degrees(np.arctan2(_norm(np.cross(g0, g1)), _dot(g0, g1)))


def point_segment_distance(x: FloatArray, a: FloatArray, b: FloatArray) -> FloatArray:
    """Distances from points ``x`` to segments ``[a, b]``, all ``(n, 3)``, row by row.

    returns : (n,) float
    """
    d = b - a
    dd = _dot(d, d)
    s = np.divide(_dot(x - a, d), dd, out=np.zeros(len(x)), where=dd > 0)
    s = np.clip(s, 0.0, 1.0)
    return _norm(x - a - s[:, None] * d)


def point_triangle_distance(
    x: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray
) -> FloatArray:
    """Exact distances from points ``x`` to triangles ``(a, b, c)``, row by row.

    The closest point is found by the Voronoi region of the triangle the point projects into
    (three vertex regions, three edge regions, the interior), all branches evaluated on whole
    arrays and selected with masks. Degenerate triangles fall back to their edges.

    returns : (n,) float
    """
    ab, ac, ap = b - a, c - a, x - a
    d1, d2 = _dot(ab, ap), _dot(ac, ap)
    bp = x - b
    d3, d4 = _dot(ab, bp), _dot(ac, bp)
    cp = x - c
    d5, d6 = _dot(ab, cp), _dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    den = va + vb + vc
    inside = (va >= 0) & (vb >= 0) & (vc >= 0) & (den > 0)
    safe = np.where(den > 0, den, 1.0)
    v = vb / safe
    w = vc / safe
    out = _norm(ap - v[:, None] * ab - w[:, None] * ac)
    o = np.flatnonzero(~inside)  # closest point on the rim: the nearest of the three edges
    xo, ao, bo, co = x[o], a[o], b[o], c[o]
    out[o] = np.minimum(
        np.minimum(point_segment_distance(xo, ao, bo), point_segment_distance(xo, bo, co)),
        point_segment_distance(xo, co, ao),
    )
    return out


def _segment_samples(p0: FloatArray, p1: FloatArray, step: float) -> tuple[FloatArray, IntArray]:
    """Points along each segment no farther than ``step`` apart (ends included).

    returns : samples (s, 3), segment index (s,)
    """
    length = _norm(p1 - p0)
    nseg = np.maximum(np.ceil(length / step).astype(np.int64), 1)
    seg = np.repeat(np.arange(len(p0)), nseg + 1)
    first = np.repeat(np.cumsum(nseg + 1) - (nseg + 1), nseg + 1)
    t = (np.arange(len(seg)) - first) / nseg[seg]
    return p0[seg] + t[:, None] * (p1[seg] - p0[seg]), seg


def feature_recovery(
    points: npt.ArrayLike,
    faces: npt.ArrayLike,
    feature_points: npt.ArrayLike,
    h: float,
    tol: float = 0.1,
    angle: float = 30.0,
    spurious_tol: float = 0.5,
    implicit: ImplicitLike | None = None,
    excuse_turn: float = 15.0,
) -> dict[str, Any]:
    """How well the sharp mesh edges reproduce the true sharp edges (the benchmark referee).

    ``recovered`` is the share of ``feature_points`` (samples of the true sharp curves) within
    ``tol * h`` of a sharp mesh edge (:func:`sharp_edges` with ``angle``), by exact
    point-to-segment distance. Candidates come from a cKDTree over samples spaced ``tol * h``
    along the sharp edges, queried with radius ``1.5 tol h`` (a point within ``tol h`` of a
    segment is within ``tol h + step/2`` of one of its samples), so no segment is missed.

    ``spurious_length_share`` is the share of the total sharp-edge length lying farther than
    ``spurious_tol * h`` (default 0.5 h) from every feature point, measured on sub-segments of
    length <= 0.05 h by their midpoints. It flags sharp mesh edges where the true surface is
    smooth. The benchmark excuses sharp mesh edges where the true surface itself turns by
    ``excuse_turn`` (15) degrees or more across them (a hole a couple of h wide): with
    ``implicit`` given, the true normals under the edge's two faces (centroids taken onto
    ``u = 0``) are compared and such edges count as ``excused_length``, not as spurious.

    points : (n, 3) float
    faces : (k, 3) int, outward boundary triangles
    feature_points : (p, 3) float
    h : target edge length the tolerances are relative to
    implicit : the true domain (``eval``), optional
    returns : dict ``recovered, spurious_length_share, n_sharp_edges, sharp_length,
    spurious_length, excused_length, n_feature_points, n_recovered``
    """
    points, faces = as_points(points), as_cells(faces, 3, "faces")
    fp = as_points(feature_points, "feature_points")
    if not h > 0:
        raise ValueError(f"`h` must be positive, got {h}")
    edges, pairs = _sharp_edge_faces(points, faces, angle)
    p0, p1 = points[edges[:, 0]], points[edges[:, 1]]
    lengths = _norm(p1 - p0)
    total = float(lengths.sum())
    out: dict[str, Any] = dict(
        recovered=0.0,
        spurious_length_share=0.0,
        n_sharp_edges=len(edges),
        sharp_length=total,
        spurious_length=0.0,
        excused_length=0.0,
        n_feature_points=len(fp),
        n_recovered=0,
    )
    if len(edges) == 0:
        out["recovered"] = 0.0 if len(fp) else 1.0
        return out
    # recovered feature points
    r = tol * h
    if len(fp):
        samples, seg = _segment_samples(p0, p1, r)
        tree = cKDTree(samples)
        hits = tree.query_ball_point(fp, 1.5 * r + 1e-12 * h)
        sizes = np.fromiter((len(x) for x in hits), dtype=np.int64, count=len(fp))
        ok = np.zeros(len(fp), dtype=bool)
        if sizes.sum():
            who = np.repeat(np.arange(len(fp)), sizes)
            cand = seg[np.concatenate([np.asarray(x, dtype=np.int64) for x in hits if len(x)])]
            pair = np.unique(np.stack([who, cand], axis=1), axis=0)
            d = point_segment_distance(fp[pair[:, 0]], p0[pair[:, 1]], p1[pair[:, 1]])
            ok[pair[d <= r, 0]] = True
        out["n_recovered"] = int(ok.sum())
        out["recovered"] = float(ok.mean())
    # spurious sharp length
    step = 0.05 * h
    nsub = np.maximum(np.ceil(lengths / step).astype(np.int64), 1)
    seg = np.repeat(np.arange(len(edges)), nsub)
    first = np.repeat(np.cumsum(nsub) - nsub, nsub)
    t = (np.arange(len(seg)) - first + 0.5) / nsub[seg]
    mid = p0[seg] + t[:, None] * (p1[seg] - p0[seg])
    sub_len = lengths[seg] / nsub[seg]
    if len(fp):
        dist, _ = cKDTree(fp).query(mid, k=1)
        far = dist > spurious_tol * h
    else:
        far = np.ones(len(mid), dtype=bool)
    if implicit is not None and far.any():
        cand = np.unique(seg[far])
        turned = np.zeros(len(edges), dtype=bool)
        turned[cand] = _true_turn(implicit, points, faces, pairs[cand], h) >= excuse_turn
        out["excused_length"] = float(sub_len[far & turned[seg]].sum())
        far &= ~turned[seg]
    spurious = float(sub_len[far].sum())
    out["spurious_length"] = spurious
    out["spurious_length_share"] = spurious / total if total > 0 else 0.0
    return out


def _area_weighted_points(
    points: FloatArray, faces: IntArray, n: int, rng: np.random.Generator
) -> tuple[FloatArray, IntArray]:
    """``n`` random points on the triangles, uniform by area, and the face of each."""
    a, b, c = (points[faces[:, i]] for i in range(3))
    area = 0.5 * _norm(np.cross(b - a, c - a))
    prob = area / area.sum()
    f = rng.choice(len(faces), size=n, p=prob)
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    wa, wb, wc = 1.0 - s, s * (1.0 - r2), s * r2
    return wa[:, None] * a[f] + wb[:, None] * b[f] + wc[:, None] * c[f], f


def _newton_to_surface(
    f: ImplicitLike, x: FloatArray, h: float, steps: int = 20, rel: float = 1e-6
) -> tuple[FloatArray, np.ndarray]:
    """Newton steps ``x -= u g / |g|^2`` onto ``u = 0``; converged when ``|u|/|g| <= rel h``."""
    x = x.copy()
    for _ in range(steps):
        u, g = f.eval(x)
        gg = _dot(g, g)
        safe = np.where(gg > 0, gg, 1.0)
        x -= (np.where(gg > 0, u / safe, 0.0))[:, None] * g
    u, g = f.eval(x)
    gn = _norm(g)
    ok = (gn > 0) & np.isfinite(u) & (np.abs(u) <= rel * h * np.where(gn > 0, gn, 1.0))
    return x, ok


def _distance_to_triangles(
    x: FloatArray, points: FloatArray, faces: IntArray, k: int
) -> FloatArray:
    """Exact distances from ``x`` to the triangle set.

    A cKDTree over centroids gives ``k`` candidates; a candidate set is provably complete when
    the ``k``-th centroid distance exceeds ``d_best + r_max`` (``r_max`` = the largest
    centroid-to-vertex distance); the other points are redone with a radius query.
    """
    tri = points[faces]
    cen = tri.mean(axis=1)
    rmax = float(np.sqrt(np.einsum("fvk,fvk->fv", tri - cen[:, None], tri - cen[:, None])).max())
    k = min(k, len(faces))
    tree = cKDTree(cen)
    dc, idx = tree.query(x, k=k)
    dc, idx = dc.reshape(len(x), k), idx.reshape(len(x), k)
    rep = np.repeat(x, k, axis=0)
    fi = idx.reshape(-1)
    d = point_triangle_distance(rep, tri[fi, 0], tri[fi, 1], tri[fi, 2]).reshape(len(x), k)
    best = d.min(axis=1)
    redo = np.flatnonzero((dc[:, -1] <= best + rmax) & (k < len(faces)))
    if len(redo):
        hits = tree.query_ball_point(x[redo], best[redo] + rmax)
        sizes = np.fromiter((len(c) for c in hits), dtype=np.int64, count=len(redo))
        who = np.repeat(redo, sizes)
        cand = np.concatenate([np.asarray(c, dtype=np.int64) for c in hits])
        dd = point_triangle_distance(x[who], tri[cand, 0], tri[cand, 1], tri[cand, 2])
        np.minimum.at(best, who, dd)
    return best


def surface_distance(
    points: npt.ArrayLike,
    faces: npt.ArrayLike,
    f: ImplicitLike,
    h: float,
    n_samples: int = 20000,
    seed: int = 0,
    face_samples: int = 3,
) -> dict[str, Any]:
    """Two-sided distance between the boundary mesh and the true surface ``u = 0``, in units of h.

    mesh -> surface: ``|u| / |grad u|`` at the face vertices, the face centroids and
    ``face_samples`` fixed interior points of every face (barycentric ``(4,1,1)/6`` and its
    rotations); max over all, RMS over the face points weighted by face area.

    surface -> mesh: points of the true surface, half from random points on the mesh faces
    pushed off by up to ``2 h`` along the normal, half from random points of the box around the
    mesh (grown by ``2 h``) kept inside the shell ``|u| / |g| < 2 h``; each is projected onto
    ``u = 0`` by Newton steps ``x -= u g / |g|^2`` and kept if ``|u| / |g| <= 1e-6 h`` after
    them. Their exact distance to the nearest mesh triangle (see :func:`point_triangle_distance`)
    gives the max. ``seed`` makes the sampling deterministic.

    returns : dict ``mesh_to_surface_max, mesh_to_surface_rms, surface_to_mesh_max,
    surface_to_mesh_rms, two_sided_max, n_surface_samples``
    """
    points, faces = as_points(points), as_cells(faces, 3, "faces")
    if not h > 0:
        raise ValueError(f"`h` must be positive, got {h}")
    if len(faces) == 0:
        raise ValueError("`faces` is empty: no surface to measure")
    rng = np.random.default_rng(seed)
    a, b, c = (points[faces[:, i]] for i in range(3))
    nrm = np.cross(b - a, c - a)
    area = 0.5 * _norm(nrm)
    # mesh -> surface
    bary = [np.array([1.0, 1.0, 1.0]) / 3.0]
    base = np.array([4.0, 1.0, 1.0]) / 6.0
    bary += [np.roll(base, i) for i in range(face_samples)]
    fpts = np.concatenate([w[0] * a + w[1] * b + w[2] * c for w in bary])
    fw = np.tile(area, len(bary))

    def dist_est(x: FloatArray) -> FloatArray:
        u, g = f.eval(x)
        return np.abs(u) / np.maximum(_norm(g), np.finfo(float).tiny)

    d_face = dist_est(fpts) / h
    d_vert = dist_est(points[np.unique(faces)]) / h
    m2s_max = float(max(d_face.max(), d_vert.max()))
    m2s_rms = float(np.sqrt(np.sum(fw * d_face**2) / np.sum(fw)))
    # surface -> mesh
    n_near = n_samples // 2
    x_near, fidx = _area_weighted_points(points, faces, n_near, rng)
    off = (rng.random(n_near) * 4.0 - 2.0) * h
    x_near = x_near + off[:, None] * (nrm[fidx] / np.maximum(2 * area[fidx], 1e-300)[:, None])
    lo = points.min(axis=0) - 2.0 * h
    hi = points.max(axis=0) + 2.0 * h
    shell: list[FloatArray] = []
    want = n_samples - n_near
    got = 0
    for _ in range(20):
        if got >= want:
            break
        x = lo + rng.random((max(4 * want, 1000), 3)) * (hi - lo)
        keep = x[dist_est(x) < 2.0 * h]
        shell.append(keep)
        got += len(keep)
    x_shell = np.concatenate(shell)[:want] if shell else np.zeros((0, 3))
    xs, ok = _newton_to_surface(f, np.concatenate([x_near, x_shell]), h)
    xs = xs[ok]
    if len(xs):
        d_s = _distance_to_triangles(xs, points, faces, k=4) / h
        s2m_max, s2m_rms = float(d_s.max()), float(np.sqrt(np.mean(d_s**2)))
    else:
        s2m_max = s2m_rms = float("nan")
    return dict(
        mesh_to_surface_max=m2s_max,
        mesh_to_surface_rms=m2s_rms,
        surface_to_mesh_max=s2m_max,
        surface_to_mesh_rms=s2m_rms,
        two_sided_max=float(max(m2s_max, s2m_max)),
        n_surface_samples=int(len(xs)),
    )


# ---------------------------------------------------------------------------------------------
# the report


class QualityReport(BaseModel):
    """Quality of one tetrahedral mesh (ALGORITHM.md section 10), JSON-ready.

    Lengths are dimensionless, in units of the target edge length, where a name ends in ``_h``.
    Fields that need the implicit function or a length scale are ``None`` without them.
    """

    model_config = ConfigDict(extra="forbid")

    n_vertices: int = Field(description="Number of mesh points.")
    n_tets: int = Field(description="Number of tetrahedra.")
    n_boundary_faces: int = Field(description="Number of boundary triangles.")

    dihedral_min_deg: float | None = Field(description="Smallest dihedral angle, degrees.")
    dihedral_max_deg: float | None = Field(description="Largest dihedral angle, degrees.")
    dihedral_mean_deg: float | None = Field(
        description="Mean over all 6 m dihedral angles, degrees."
    )
    dihedral_histogram: list[int] = Field(
        description="180 counts of dihedral angles; bin k holds [k, k+1) degrees (180 in bin 179)."
        " Sums to 6 n_tets."
    )
    n_tets_min_dihedral_below_5: int = Field(description="Tets whose smallest dihedral < 5 deg.")
    n_tets_min_dihedral_below_10: int = Field(
        description="Tets whose smallest dihedral < 10 deg (slivers, criterion (d))."
    )
    n_tets_min_dihedral_below_15: int = Field(description="Tets whose smallest dihedral < 15 deg.")
    radius_ratio_min: float | None = Field(description="Smallest 3 r_in / R_circ (1 = regular).")
    radius_ratio_mean: float | None = Field(description="Mean 3 r_in / R_circ.")
    radius_edge_ratio_max: float | None = Field(
        description="Largest circumradius / shortest edge R / l_min (regular 0.612); None if a tet"
        " is flat."
    )
    n_tets_bad_radius_edge: int = Field(
        description="Tets with R / l_min > 3 and smallest dihedral < 10 deg (needles, caps, wedges;"
        " criterion (d) asks for none)."
    )
    volume_length_min: float | None = Field(
        description="Smallest 6 sqrt(2) V / l_rms^3 (1 = regular)."
    )
    n_inverted_tets: int = Field(description="Tets with signed volume <= 0.")
    volume: float = Field(description="Sum of the signed tet volumes, in model units cubed.")

    edge_length_mean_h: float | None = Field(
        default=None, description="Mean tet edge length / target edge length at its midpoint."
    )
    edge_length_p5_h: float | None = Field(default=None, description="5th percentile of the same.")
    edge_length_p95_h: float | None = Field(
        default=None, description="95th percentile of the same."
    )

    boundary_closed: bool = Field(description="Every boundary edge lies in exactly two faces.")
    boundary_manifold: bool = Field(
        description="No edge in more than two faces, consistent orientation, single fan per vertex."
    )
    boundary_euler: int = Field(description="V - E + F of the boundary surface (2 per sphere).")
    boundary_components: int = Field(description="Connected pieces of the boundary surface.")
    boundary_open_edges: int = Field(description="Boundary edges in only one face.")
    boundary_nonmanifold_edges: int = Field(description="Boundary edges in three or more faces.")
    boundary_nonmanifold_vertices: int = Field(
        description="Vertices whose faces form several fans."
    )
    solid_euler: int = Field(description="V - E + F - T over the tets (criterion (a)).")
    chi_target: int | None = Field(default=None, description="Target solid Euler characteristic.")
    chi_ok: bool | None = Field(default=None, description="solid_euler == chi_target.")

    length_scale: str = Field(
        description="What the _h fields are divided by: 'size' (local target edge length h(x)),"
        " 'h' (the global target) or 'mean_boundary_edge' when neither was given."
    )
    proximity_max_h: float | None = Field(
        default=None,
        description="Max |u| / |grad u| over boundary vertices and face centroids, in units of the"
        " target edge length (criterion (b) at eps_hat = 0.05 is <= 0.06 with M = 1.2 h).",
    )
    proximity_rms_h: float | None = Field(default=None, description="RMS of the same samples.")
    normal_share_090: float | None = Field(
        default=None,
        description="Share of boundary faces with n_f . g(c) >= 0.9 |n_f| |g(c)| (criterion (6),"
        " eps_hat = 0.1).",
    )
    normal_share_095: float | None = Field(
        default=None, description="Same share for the final threshold 0.95 (eps_hat = 0.05)."
    )
    normal_deviation_max_deg: float | None = Field(
        default=None, description="Max angle between face normal and grad u at the centroid, deg."
    )
    normal_deviation_p99_deg: float | None = Field(
        default=None, description="99th percentile of the same angle, degrees."
    )

    n_sharp_edges: int = Field(description="Boundary edges with a dihedral turn > 30 degrees.")
    sharp_edge_length: float = Field(description="Total length of those edges, model units.")

    stages: dict[str, Any] = Field(
        default_factory=dict,
        description="Per-stage statistics passed in by the pipeline (iterations, seconds), copied.",
    )


def _plain(x: Any) -> Any:
    """numpy scalars/arrays -> Python values, dataclasses -> dicts, non-finite floats -> None,
    anything else that JSON cannot hold -> its ``str`` (so the report always serializes)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return _plain(dataclasses.asdict(x))
    if isinstance(x, Mapping):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, np.ndarray):
        return _plain(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if x is None or isinstance(x, (bool, int, float, str)):
        return x
    return str(x)


def _finite(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def quality_report(
    points: npt.ArrayLike,
    tets: npt.ArrayLike,
    faces: npt.ArrayLike | None = None,
    f: ImplicitLike | None = None,
    size: Callable[[FloatArray], FloatArray] | float | None = None,
    *,
    h: float | None = None,
    stats: Mapping[str, Any] | None = None,
    chi_target: int | None = None,
    sharp_angle: float = 30.0,
) -> QualityReport:
    """Measure a mesh and return a :class:`QualityReport`.

    points : (n, 3) float
    tets : (m, 4) int, positively oriented
    faces : (k, 3) int outward boundary triangles; computed with :func:`boundary_faces` if None
    f : implicit function with ``eval(x) -> (u, g)``; enables the proximity and normal fields
    size : local target edge length, a callable ``x (n, 3) -> (n,)`` (e.g. a SizingField) or a
        number; the ``_h`` fields are divided by it, else by ``h``, else by the mean boundary
        edge length
    h : global target edge length
    stats : per-stage statistics of the run, copied into ``stages``
    chi_target : expected solid Euler characteristic
    """
    points, tets = as_points(points), as_cells(tets, 4, "tets")
    faces = boundary_faces(tets)[0] if faces is None else as_cells(faces, 3, "faces")
    m = len(tets)

    def scale_at(x: FloatArray) -> FloatArray:
        if callable(size):
            return np.asarray(size(x), dtype=np.float64).reshape(len(x))
        if size is not None:
            return np.full(len(x), float(size))
        if h is not None:
            return np.full(len(x), float(h))
        return np.full(len(x), mean_edge)

    fe = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    mean_edge = float(_norm(points[fe[:, 1]] - points[fe[:, 0]]).mean()) if len(faces) else 1.0
    scale_name = "size" if size is not None else ("h" if h is not None else "mean_boundary_edge")

    out: dict[str, Any] = dict(
        n_vertices=len(points), n_tets=m, n_boundary_faces=len(faces), length_scale=scale_name
    )
    if m:
        dih = dihedral_angles(points, tets)
        dmin = dih.min(axis=1)
        rr = radius_ratio(points, tets)
        rer = radius_edge_ratio(points, tets)
        vl = volume_length(points, tets)
        vol = tet_volumes(points, tets)
        hist = np.bincount(np.clip(dih.reshape(-1).astype(np.int64), 0, 179), minlength=180)
        out.update(
            dihedral_min_deg=float(dih.min()),
            dihedral_max_deg=float(dih.max()),
            dihedral_mean_deg=float(dih.mean()),
            dihedral_histogram=hist.tolist(),
            n_tets_min_dihedral_below_5=int(np.sum(dmin < 5)),
            n_tets_min_dihedral_below_10=int(np.sum(dmin < 10)),
            n_tets_min_dihedral_below_15=int(np.sum(dmin < 15)),
            radius_ratio_min=float(rr.min()),
            radius_ratio_mean=float(rr.mean()),
            radius_edge_ratio_max=_finite(rer.max()),
            n_tets_bad_radius_edge=int(np.sum((rer > 3) & (dmin < 10))),
            volume_length_min=float(vl.min()),
            n_inverted_tets=int(np.sum(vol <= 0)),
            volume=float(vol.sum()),
        )
        if size is not None or h is not None:
            e = _unique_edges(tets)
            pa, pb = points[e[:, 0]], points[e[:, 1]]
            ratio = _norm(pb - pa) / scale_at(0.5 * (pa + pb))
            out.update(
                edge_length_mean_h=float(ratio.mean()),
                edge_length_p5_h=float(np.percentile(ratio, 5)),
                edge_length_p95_h=float(np.percentile(ratio, 95)),
            )
    else:
        out.update(
            dihedral_min_deg=None,
            dihedral_max_deg=None,
            dihedral_mean_deg=None,
            dihedral_histogram=[0] * 180,
            n_tets_min_dihedral_below_5=0,
            n_tets_min_dihedral_below_10=0,
            n_tets_min_dihedral_below_15=0,
            radius_ratio_min=None,
            radius_ratio_mean=None,
            radius_edge_ratio_max=None,
            n_tets_bad_radius_edge=0,
            volume_length_min=None,
            n_inverted_tets=0,
            volume=0.0,
        )
    sc = surface_check(faces, len(points))
    chi = solid_euler(tets)
    out.update(
        boundary_closed=sc["closed"],
        boundary_manifold=sc["manifold"],
        boundary_euler=sc["euler"],
        boundary_components=sc["components"],
        boundary_open_edges=sc["boundary_edges"],
        boundary_nonmanifold_edges=sc["nonmanifold_edges"],
        boundary_nonmanifold_vertices=sc["nonmanifold_vertices"],
        solid_euler=chi,
        chi_target=chi_target,
        chi_ok=None if chi_target is None else chi == chi_target,
    )
    if f is not None and len(faces):
        bv = np.unique(faces)
        a, b, c = (points[faces[:, i]] for i in range(3))
        cen = (a + b + c) / 3.0
        nf = np.cross(b - a, c - a)
        x = np.concatenate([points[bv], cen])
        u, g = f.eval(x)
        gn = np.maximum(_norm(g), np.finfo(float).tiny)
        prox = np.abs(u) / gn / scale_at(x)
        gc = g[len(bv) :]
        cosang = _dot(nf, gc) / np.maximum(_norm(nf) * gn[len(bv) :], np.finfo(float).tiny)
        dev = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
        out.update(
            proximity_max_h=_finite(prox.max()),
            proximity_rms_h=_finite(np.sqrt(np.mean(prox**2))),
            normal_share_090=float(np.mean(cosang >= 0.9)),
            normal_share_095=float(np.mean(cosang >= 0.95)),
            normal_deviation_max_deg=float(dev.max()),
            normal_deviation_p99_deg=float(np.percentile(dev, 99)),
        )
    se = sharp_edges(points, faces, sharp_angle)
    out.update(
        n_sharp_edges=len(se),
        sharp_edge_length=float(_norm(points[se[:, 1]] - points[se[:, 0]]).sum()),
        stages=_plain(dict(stats or {})),
    )
    return QualityReport(**out)
