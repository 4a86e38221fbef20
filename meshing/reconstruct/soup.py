"""Triangle soups: repair, then the integrated-weight approximant of ALGORITHM.md section 9.

A soup's orientation cannot be trusted, nor its faces. The repair, in order:

1. **Weld and clean**: vertices closer than ``1e-9`` times the diameter are merged (an STL file
   repeats every vertex), faces that lose a vertex or have (near-)zero area are dropped, and
   faces with the same three vertices are kept once.
2. **Consistent patches**: faces that share a manifold edge (one shared by exactly two faces)
   must run through it in opposite directions; a breadth-first walk over those edges flips faces
   to agree with their neighbours and splits the soup into patches.
3. **Outward patches**: a patch that encloses volume (a closed surface, or one with holes) is
   turned so that its signed volume is positive. For the others (fragments, sheets), the
   generalized winding number of the soup without the face itself, ``w_rest``, rises from 0
   outside to 1 inside across a face, so the sign of ``w_rest(c - eta n) - w_rest(c + eta n)``
   (``eta`` half the face diameter) votes on whether the normal ``n`` points out; each patch
   takes the area-weighted verdict of its faces, and the vote is taken again after flips.
   (Inner cavities given as separate closed patches would be turned outward: not handled.)
4. **Strays**: on a face of the true surface the winding number is 1/2 (its principal value,
   the mean of both sides); faces with a sample point where it leaves ``0.5 +- 0.3`` lie inside
   or outside the body (stray triangles, the inner parts of overlapping solids) and go, unless
   they would be most of the area (an open sheet is no body's skin; then all stay). A stray
   that pierces the surface also pushes the true faces around the piercing point out of the
   band; judged again against the faces kept so far, faces of mostly kept patches come back,
   ring by ring, for up to ``STRAY_ROUNDS`` rounds (faces of mostly stray patches never do).
5. **Holes**: the boundary edges (those of one face only) of a closed body's skin form loops
   around missing faces. The approximant has no element there, so the weights of the faces
   around a hole take over: next to a sharp edge the plane across the edge wins, the zero level
   dents or bulges by a good part of ``eps`` and the gradient turns (measured on the block soup
   of tests/meshing/test_reconstruct_mesh.py, 10 % of its faces deleted: the zero level up to
   0.21 h off the true surface, gradients 41 degrees off the intact soup's at the 99th
   percentile; intact 0.033 h; filled 0.033 h and 1.2 degrees). Small holes (at most
   ``HOLE_EDGES`` edges, fill area at most ``HOLE_SHARE`` of the patches around them) are
   closed by the triangulation of their loop that bends least: the minimum over
   triangulations of ``sum_edges |e| angle(n_1, n_2)`` (the discrete total mean curvature,
   over the new edges and the loop's edges against the faces across them), found by dynamic
   programming over the loop's sub-polygons as in Liepa's hole filling (Liepa, "Filling holes
   in meshes", SGP 2003; he minimizes the largest angle first, which cuts across a sharp edge
   rather than restore it). A lone missing triangle comes back as itself, a missing pair
   across a sharp edge with the edge. A hole that took a corner or a stretch of a sharp edge
   with it (all faces around a vertex gone) gets the fan around the point nearest to the
   planes of the faces around it (the quadric of dual contouring), one new vertex, when the
   triangulation cuts that point off. Not on an open sheet (step 4 kept all).
"""

from __future__ import annotations

import logging
import math

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components

from meshing._typing import FloatArray, IntArray
from meshing.reconstruct.field import MLSField
from meshing.reconstruct.kernels import DUNAVANT_BARY, DUNAVANT_W
from meshing.reconstruct.node import DataError, DataNode, clip_box, finite_rows, sample_rows
from meshing.reconstruct.tree import TRIANGLES, build_tree

__all__ = ["TriangleSoup", "repair_soup"]

log = logging.getLogger(__name__)

WELD_REL = 1e-9
"""Vertices closer than this times the diameter are one."""

AREA_REL = 1e-14
"""Faces with area below this times the squared diameter are degenerate."""

STRAY_BAND = 0.3
"""A face is stray when its winding number leaves ``0.5 +- STRAY_BAND`` at a sample point."""

STRAY_ROUNDS = 10
"""Rounds that give back the faces of mostly kept patches wrongly taken for strays."""

MAX_VOTES = 4
"""Rounds of the patch orientation vote."""

ENCLOSING = 0.05
"""A patch encloses volume when ``|V| > ENCLOSING`` times that of a sphere of its area."""

HOLE_EDGES = 40
"""Holes bounded by at most this many edges are filled (the fill costs O(k^3) for k edges)."""

HOLE_SHARE = 0.05
"""... when the fill has at most this share of the area of the patches around the hole (a lone
triangle or an open sheet is bounded by a loop too, but its "fill" would be itself)."""

HOLE_AREA_TIE = 1e-3
"""Weight of the fill's area (over the mean edge length) against its bending; breaks ties."""

FAN_DIST = 0.1
"""A hole takes the fan around its feature point when that lies farther than this many mean
loop edges off the least bending triangulation and the fan bends no more against the faces
around the hole (a corner the triangulation cuts off)."""

FAN_RESIDUAL = 0.05
"""The feature point lies within this many mean loop edges (RMS) of the planes around."""

FAN_EIG = 0.1
"""Eigenvalues of the plane quadric below this share of the largest are dropped."""

FAN_AREA = 1e-3
"""Fan triangles smaller than this times the squared mean loop edge are degenerate."""

FAN_FOLD = 0.75 * math.pi
"""Consecutive fan triangles whose normals are farther apart than this fold over."""

_STRAY_BARY = np.array([[0.6, 0.2, 0.2], [0.2, 0.6, 0.2], [0.2, 0.2, 0.6]])


def _check_arrays(vertices: npt.ArrayLike, faces: npt.ArrayLike) -> tuple[FloatArray, IntArray]:
    v = finite_rows(vertices, 3, "vertices")
    if v.shape[0] < 3:
        raise DataError("vertices", f"needs at least 3 vertices, got {v.shape[0]}")
    f_raw = np.asarray(faces)
    if f_raw.size == 0:
        raise DataError("faces", "no faces")
    if f_raw.ndim != 2 or f_raw.shape[1] != 3:
        raise DataError("faces", f"must have shape (m, 3), got {f_raw.shape}")
    if not np.issubdtype(f_raw.dtype, np.integer):
        fl = np.asarray(f_raw, dtype=np.float64)
        nonint = np.flatnonzero(~np.all(np.isfinite(fl) & (fl == np.round(fl)), axis=1))
        if nonint.size:
            raise DataError(f"faces[{nonint[0]}]", f"indices must be integers: {f_raw[nonint[0]]}")
    f = f_raw.astype(np.int64)
    out = np.flatnonzero(((f < 0) | (f >= v.shape[0])).any(axis=1))
    if out.size:
        raise DataError(
            f"faces[{out[0]}]",
            f"index out of range: {f[out[0]].tolist()} with {v.shape[0]} vertices",
        )
    return v, f


def _geometry(v: FloatArray, f: IntArray):
    """Per face: vertices (m, 3, 3), unit normals (m, 3), areas (m,), centroids, diameters."""
    geo = v[f]
    cr = np.cross(geo[:, 1] - geo[:, 0], geo[:, 2] - geo[:, 0])
    area2 = np.linalg.norm(cr, axis=1)
    nrm = cr / np.where(area2 > 0, area2, 1.0)[:, None]
    diam = np.max(
        [np.linalg.norm(geo[:, i] - geo[:, (i + 1) % 3], axis=1) for i in range(3)], axis=0
    )
    return geo, nrm, 0.5 * area2, geo.mean(axis=1), diam


def _solid_angles(x: FloatArray, geo: FloatArray) -> FloatArray:
    """Signed solid angle of triangle ``geo[i] (3, 3)`` seen from ``x[i]``, vectorized (n,)."""
    a, b, c = (geo[:, k] - x for k in range(3))
    la, lb, lc = (np.linalg.norm(t, axis=1) for t in (a, b, c))
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    den = (
        la * lb * lc
        + np.einsum("ij,ij->i", a, b) * lc
        + np.einsum("ij,ij->i", a, c) * lb
        + np.einsum("ij,ij->i", b, c) * la
    )
    return 2.0 * np.arctan2(det, den)


def _patches(f: IntArray) -> tuple[IntArray, npt.NDArray[np.bool_]]:
    """Patch label of each face and the flips that make each patch consistent."""
    m = f.shape[0]
    a = f.ravel()
    b = f[:, [1, 2, 0]].ravel()
    face = np.repeat(np.arange(m), 3)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    forward = a < b
    key = lo * (int(f.max()) + 1) + hi
    order = np.argsort(key, kind="stable")
    ks = key[order]
    # runs of equal keys; a manifold edge has a run of exactly two
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[starts, ks.size])
    two = starts[counts == 2]
    f1, f2 = face[order[two]], face[order[two + 1]]
    same_dir = forward[order[two]] == forward[order[two + 1]]  # needs a relative flip
    graph = coo_matrix(
        (np.r_[same_dir, same_dir].astype(np.int8) + 1, (np.r_[f1, f2], np.r_[f2, f1])),
        shape=(m, m),
    ).tocsr()
    n_comp, label = connected_components(graph, directed=False)
    flip = np.zeros(m, dtype=bool)
    seen = np.zeros(m, dtype=bool)
    indptr, indices, data = graph.indptr, graph.indices, graph.data
    for root in range(m):
        if seen[root]:
            continue
        order_bfs, pred = breadth_first_order(graph, root, directed=False)
        seen[order_bfs] = True
        for node in order_bfs[1:]:
            p = pred[node]
            row = slice(indptr[p], indptr[p + 1])
            k = np.flatnonzero(indices[row] == node)[0]
            rel = data[row][k] == 2
            flip[node] = flip[p] ^ rel
    return label, flip


def _boundary_loops(f: IntArray) -> list[tuple[IntArray, IntArray]]:
    """The holes of an oriented surface: closed loops of its boundary edges (in one face only).

    A hole runs against the faces around it (face ``a -> b``, hole ``b -> a``), so a fill
    triangle that contains the hole's edge ``b -> a`` agrees with the face across it. Where two
    holes touch at a vertex the walk cuts out each loop as it closes; open chains (edges of
    non-manifold or inconsistent faces) are dropped.

    f : (m, 3); returns : ``[(loop (k,) vertex ids, owner (k,) id of the face across the edge
    loop[i] -> loop[(i + 1) % k])]``
    """
    m = f.shape[0]
    a = f.ravel()
    b = f[:, [1, 2, 0]].ravel()
    face = np.repeat(np.arange(m), 3)
    key = np.minimum(a, b) * (int(f.max()) + 1) + np.maximum(a, b)
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    one = counts[inverse.reshape(-1)] == 1
    src, dst, own = b[one], a[one], face[one]
    if src.size == 0:
        return []
    order = np.argsort(src, kind="stable")
    first = np.searchsorted(src[order], np.arange(int(src.max()) + 2))
    ptr = first[:-1].copy()  # next candidate out-edge of each vertex (in `order`)
    used = np.zeros(src.size, dtype=bool)

    def next_out(vert: int) -> int:
        if vert >= ptr.size:
            return -1
        while ptr[vert] < first[vert + 1]:
            e = int(order[ptr[vert]])
            ptr[vert] += 1
            if not used[e]:
                return e
        return -1

    loops: list[tuple[IntArray, IntArray]] = []
    for e0 in range(src.size):
        if used[e0]:
            continue
        path_v, path_e = [int(src[e0])], []
        pos = {int(src[e0]): 0}
        e = e0
        while True:
            used[e] = True
            path_e.append(e)
            vert = int(dst[e])
            if vert in pos:  # a loop closes at vert: cut it out, go on from vert
                p = pos[vert]
                loops.append((np.array(path_v[p:]), own[np.array(path_e[p:])]))
                for w in path_v[p + 1 :]:
                    del pos[w]
                del path_v[p + 1 :]
                del path_e[p:]
                if not path_e:
                    break
            else:
                pos[vert] = len(path_v)
                path_v.append(vert)
            e = next_out(vert)
            if e < 0:
                break  # an open chain
    return loops


def _fill_loop(v: FloatArray, loop: IntArray, outer: FloatArray) -> IntArray:
    """The triangulation of the hole ``loop`` that bends least (module docstring, step 5).

    ``W(i, k)``, the cost of the sub-polygon ``loop[i..k]``, is the minimum over ``i < j < k``
    of ``W(i, j) + W(j, k)`` plus, for the triangle ``(i, j, k)``, ``|e| angle(n, n_e)`` on
    its edges ``e = (i, j), (j, k)`` (``n_e`` the normal of the triangle on their other side:
    the face across a loop edge, else the apex triangle chosen for that sub-polygon), plus the
    tie-break ``HOLE_AREA_TIE`` area / mean edge length; the closing edge ``(k-1, 0)`` meets
    the face across it. Degenerate triangles bend by pi. Vectorized over ``i`` and ``j`` for
    each gap ``k - i``.

    v : (n, 3); loop : (k,) vertex ids in hole order; outer : (k, 3) unit normals of the faces
    across the loop edges ``loop[i] -> loop[i + 1]``; returns : triangles (k - 2, 3), outward
    """
    k = loop.size
    p = v[loop]
    if k == 3:
        return loop[None, :].copy()
    length = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)  # (k, k)
    tie = HOLE_AREA_TIE / float(np.mean(np.diag(length, 1)))
    cost = np.zeros((k, k))
    apex = np.full((k, k), -1, dtype=np.int64)
    normal = np.zeros((k, k, 3))  # unit normal on the inner side of edge (i, j), i < j
    idx = np.arange(k - 1)
    normal[idx, idx + 1] = outer[:-1]

    def bend(n1: FloatArray, n2: FloatArray, ok: np.ndarray) -> FloatArray:
        ang = np.arccos(np.clip(np.einsum("...d,...d->...", n1, n2), -1.0, 1.0))
        return np.where(ok, ang, math.pi)

    for gap in range(2, k):
        i = np.arange(k - gap)[:, None]  # (r, 1)
        j = i + np.arange(1, gap)[None, :]  # (r, gap - 1)
        kk = i + gap
        cr = np.cross(p[j] - p[i], p[kk] - p[i])  # (r, gap - 1, 3)
        area2 = np.linalg.norm(cr, axis=2)
        ok = area2 > 1e-12 * length.max() ** 2
        n = cr / np.where(ok, area2, 1.0)[..., None]
        c = (
            cost[i, j]
            + cost[j, kk]
            + length[i, j] * bend(n, normal[i, j], ok)
            + length[j, kk] * bend(n, normal[j, kk], ok)
            + tie * 0.5 * area2
        )
        if gap == k - 1:  # the whole loop: the closing edge meets the face across it
            c = c + length[0, k - 1] * bend(n, outer[k - 1], ok)
        best = np.argmin(c, axis=1)
        r = np.arange(k - gap)
        cost[r, r + gap] = c[r, best]
        apex[r, r + gap] = j[r, best]
        normal[r, r + gap] = n[r, best]
    tris = []
    stack = [(0, k - 1)]
    while stack:
        i, kk = stack.pop()
        if kk - i < 2:
            continue
        j = int(apex[i, kk])
        tris.append((loop[i], loop[j], loop[kk]))
        stack += [(i, j), (j, kk)]
    return np.array(tris, dtype=np.int64)


def _rim_bending(v: FloatArray, loop: IntArray, outer: FloatArray, tris: IntArray) -> float:
    """``sum_i |e_i| angle(n_i, outer_i)`` over the loop edges ``e_i = loop[i] -> loop[i+1]``,
    ``n_i`` the normal of the fill triangle that holds ``e_i`` (pi if none or degenerate).

    v : (n, 3) (with the fill's new vertex); tris : (j, 3) the fill; returns : float
    """
    _, nrm, area, _, _ = _geometry(v, tris)
    where = {}
    for t, (a, b, c) in enumerate(tris.tolist()):
        where[(a, b)] = where[(b, c)] = where[(c, a)] = t
    nxt = np.roll(loop, -1)
    t = np.array([where.get((a, b), -1) for a, b in zip(loop.tolist(), nxt.tolist(), strict=True)])
    ok = (t >= 0) & (area[t] > 0)
    ang = np.arccos(np.clip(np.einsum("ij,ij->i", nrm[t], outer), -1.0, 1.0))
    length = np.linalg.norm(v[nxt] - v[loop], axis=1)
    return float(np.sum(length * np.where(ok, ang, math.pi)))


def _feature_point(v: FloatArray, loop: IntArray, outer: FloatArray) -> FloatArray | None:
    """The point nearest (least squares) to the planes of the faces around the hole.

    The quadric of dual contouring: the planes through the loop edges' midpoints with the
    normals ``outer`` of the faces across them, weighted by edge length, minimized from the
    loop's centroid with the eigenvalues below ``FAN_EIG`` of the largest dropped (planes
    within about 35 degrees of each other count as one). Where the faces around the hole meet
    at a sharp edge or corner the hole lost, this is a point of it. None when the point lies
    farther from the centroid than the loop's radius, or off the planes by more than
    ``FAN_RESIDUAL`` mean edges (RMS; they do not meet in one feature).

    v : (n, 3); loop : (k,); outer : (k, 3) unit normals; returns : (3,) or None
    """
    p = v[loop]
    c = p.mean(axis=0)
    mid = 0.5 * (p + np.roll(p, -1, axis=0)) - c
    w = np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1)
    a = np.einsum("i,ij,ik->jk", w, outer, outer)
    r = np.einsum("i,ij,i->j", w, outer, np.einsum("ij,ij->i", outer, mid))
    lam, vec = np.linalg.eigh(a)
    keep = lam > FAN_EIG * lam[-1]
    x = c + vec[:, keep] @ ((vec[:, keep].T @ r) / lam[keep])
    if np.linalg.norm(x - c) > np.linalg.norm(p - c, axis=1).max():
        return None
    resid = np.sqrt(
        np.sum(w * (outer @ (x - c) - np.einsum("ij,ij->i", outer, mid)) ** 2) / w.sum()
    )
    if resid > FAN_RESIDUAL * float(np.mean(w)):
        return None
    return x


def _fan_fill(v: FloatArray, loop: IntArray, outer: FloatArray, q: FloatArray):
    """The fan of triangles ``(loop[i], loop[i+1], q)``, ``q`` the new vertex ``n``; None
    when a triangle is degenerate (area below ``FAN_AREA`` of the squared mean edge), folds
    over the face across its loop edge (normals more than 90 degrees apart) or over the next
    fan triangle (more than ``FAN_FOLD``).

    returns : (vertices with q (n + 1, 3), triangles (k, 3)) or None
    """
    vq = np.concatenate([v, q[None, :]])
    tris = np.stack([loop, np.roll(loop, -1), np.full(loop.size, v.shape[0])], axis=1)
    _, nrm, area, _, _ = _geometry(vq, tris)
    mean_edge = float(np.mean(np.linalg.norm(v[np.roll(loop, -1)] - v[loop], axis=1)))
    if np.any(area <= FAN_AREA * mean_edge**2) or np.any(np.einsum("ij,ij->i", nrm, outer) <= 0):
        return None
    if np.any(np.einsum("ij,ij->i", nrm, np.roll(nrm, -1, axis=0)) < math.cos(FAN_FOLD)):
        return None
    return vq, tris


def _fan_wins(
    v: FloatArray,
    loop: IntArray,
    outer: FloatArray,
    tris: IntArray,
    q: FloatArray,
    vq: FloatArray,
    fan: IntArray,
) -> bool:
    """Whether the hole takes the fan ``fan (k, 3)`` around ``q (3,)`` (vertices ``vq``, with
    ``q`` last) over the triangulation ``tris (k - 2, 3)``: when ``q`` lies off ``tris`` by
    more than ``FAN_DIST`` mean loop edges (the triangulation cuts off the feature the planes
    around the hole meet in) and the fan meets those faces with at most the triangulation's
    bending on the loop's edges (:func:`_rim_bending`).

    The bending cannot tell a cut corner from the corner itself: cutting a cube's corner by
    one triangle bends less (0.96 rad on each of its three edges) than the corner's three
    sharp edges (pi / 2 on each, which are shorter by 1 / sqrt(2)): 0.48 against 0.56 for the
    lost corner of the block soup of tests/meshing/test_reconstruct_mesh.py (edges 0.11-0.13).
    """
    from meshing.quality import point_triangle_distance

    mean_edge = float(np.mean(np.linalg.norm(v[np.roll(loop, -1)] - v[loop], axis=1)))
    geo = v[tris]
    off = float(
        point_triangle_distance(
            np.repeat(q[None, :], len(tris), 0), geo[:, 0], geo[:, 1], geo[:, 2]
        ).min()
    )
    if off <= FAN_DIST * mean_edge:
        return False
    return _rim_bending(vq, loop, outer, fan) <= _rim_bending(v, loop, outer, tris) + 1e-9


def fill_holes(
    v: FloatArray, f: IntArray, label: IntArray
) -> tuple[FloatArray, IntArray, dict[str, int]]:
    """Close the small holes of the surface ``f`` (module docstring, step 5).

    Each hole gets the least bending triangulation of its loop (:func:`_fill_loop`), or the
    fan around the feature point (:func:`_feature_point`, a corner or a stretch of a sharp
    edge inside the hole) when :func:`_fan_wins`; the fan adds one vertex.
    A face of ``f`` with the vertices of a fill triangle gives way to it (a lone face left in
    a hole, whose orientation was a vote); of equal fill triangles the first stays.

    v : (n, 3); f : (m, 3) consistently oriented; label : (m,) patch of each face
    returns : vertices (n + a, 3) (the fans' new ones appended), faces (m - r + j, 3) (the
    fills appended), ``{"holes_filled", "faces_filled", "vertices_added"}``
    """
    stats = {"holes_filled": 0, "faces_filled": 0, "vertices_added": 0}
    loops = _boundary_loops(f)
    if not loops:
        return v, f, stats
    _, nrm, area, _, _ = _geometry(v, f)
    parea = np.bincount(label, weights=area)
    added: list[FloatArray] = []
    fills: list[IntArray] = []
    for loop, owner in loops:
        if loop.size > HOLE_EDGES or np.unique(loop).size < loop.size:
            continue
        outer = nrm[owner]
        tris = _fill_loop(v, loop, outer)
        if _geometry(v, tris)[2].sum() > HOLE_SHARE * parea[np.unique(label[owner])].sum():
            continue
        q = _feature_point(v, loop, outer)
        fan = None if q is None else _fan_fill(v, loop, outer, q)
        if fan is not None and _fan_wins(v, loop, outer, tris, q, fan[0], fan[1]):
            tris = fan[1]
            tris[:, 2] += len(added)  # the fan's vertex goes after those of earlier fans
            added.append(q)
        fills.append(tris)
    if not fills:
        return v, f, stats
    new = np.concatenate(fills)
    both = np.concatenate([new, f])
    _, first = np.unique(np.sort(both, axis=1), axis=0, return_index=True)
    keep = np.zeros(both.shape[0], dtype=bool)
    keep[first] = True
    kept_new = new[keep[: new.shape[0]]]
    stats["holes_filled"] = len(fills)
    stats["faces_filled"] = int(kept_new.shape[0])
    stats["vertices_added"] = len(added)
    if added:
        v = np.concatenate([v, np.array(added)])
    return v, np.concatenate([f[keep[new.shape[0] :]], kept_new]), stats


def repair_soup(vertices: npt.ArrayLike, faces: npt.ArrayLike) -> tuple[FloatArray, IntArray, dict]:
    """Clean, orient and filter a soup (module docstring); returns ``(V, F, stats)``."""
    v, f = _check_arrays(vertices, faces)
    stats: dict[str, int] = {"faces_in": int(f.shape[0])}
    diam = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    if diam == 0.0:
        raise DataError("vertices", "all vertices are equal")
    # 1. weld and clean
    key = np.round(v / (WELD_REL * diam)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    v = v[first]
    f = inverse.reshape(-1)[f]
    stats["vertices_welded"] = int(key.shape[0] - v.shape[0])
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    _, _, area, _, _ = _geometry(v, f)
    degenerate = repeated | (area <= AREA_REL * diam * diam)
    f = f[~degenerate]
    stats["degenerate"] = int(degenerate.sum())
    if f.shape[0] == 0:
        raise DataError("faces", "every face is degenerate (zero area)")
    _, keep = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    stats["duplicates"] = int(f.shape[0] - keep.size)
    f = f[np.sort(keep)]
    # 2. consistent patches
    label, flip = _patches(f)
    f[flip] = f[flip][:, [0, 2, 1]]
    flips = flip.copy()
    # 3. outward patches: those that enclose volume by the sign of it, the others by the vote
    n_patch = int(label.max()) + 1
    geo, nrm, area, ctr, fdiam = _geometry(v, f)
    c0 = np.average(ctr, axis=0, weights=area)
    vol = np.bincount(label, weights=area * np.einsum("ij,ij->i", nrm, ctr - c0), minlength=n_patch)
    parea = np.bincount(label, weights=area, minlength=n_patch)
    enclosing = np.abs(vol) / 3.0 > ENCLOSING * parea**1.5 / (6.0 * math.sqrt(math.pi))
    wrong = enclosing & (vol < 0)
    for _ in range(MAX_VOTES):
        if wrong.any():
            bad = wrong[label]
            f[bad] = f[bad][:, [0, 2, 1]]
            flips ^= bad
        if enclosing.all():
            break
        geo, nrm, area, ctr, fdiam = _geometry(v, f)
        tree = build_tree(TRIANGLES, geo, nrm, area)
        eta = 0.5 * fdiam[:, None]
        x_in = ctr - eta * nrm
        x_out = ctr + eta * nrm
        inv4pi = 1.0 / (4.0 * math.pi)
        w_in = tree.winding(x_in) - _solid_angles(x_in, geo) * inv4pi
        w_out = tree.winding(x_out) - _solid_angles(x_out, geo) * inv4pi
        vote = np.bincount(label, weights=area * (w_in - w_out), minlength=n_patch)
        wrong = ~enclosing & (vote < 0)
        if not wrong.any():
            break
    stats["flipped"] = int(flips.sum())
    stats["patches"] = n_patch
    # 4. strays: the principal value of the winding number (mean of both sides) at 3 points
    geo, nrm, area, ctr, fdiam = _geometry(v, f)
    samples = np.einsum("sk,mkd->msd", _STRAY_BARY, geo)
    off = (1e-6 * fdiam)[:, None, None] * nrm[:, None, :]

    def strays_against(keep, judge):
        """Faces ``judge`` out of the band of the winding number of the faces ``keep``; a face's
        own contribution cancels in the principal value, so kept or not it is judged alike."""
        tree = build_tree(TRIANGLES, geo[keep], nrm[keep], area[keep])
        s = samples[judge]
        o = off[judge]
        w_pv = 0.5 * (
            tree.winding((s + o).reshape(-1, 3)) + tree.winding((s - o).reshape(-1, 3))
        ).reshape(-1, 3)
        return np.any(np.abs(w_pv - 0.5) > STRAY_BAND, axis=1)

    everything = np.ones(f.shape[0], dtype=bool)
    stray = strays_against(everything, everything)
    body = area[stray].sum() <= 0.5 * area.sum()
    if not body:
        # not the skin of a body (an open sheet has winding numbers near 0 on itself): keep all
        log.info("soup: winding numbers do not describe a closed body; no stray removal")
        stray[:] = False
    # a stray that pierces the surface also pushes the winding number of the true faces around
    # the piercing point out of the band; judged again against the faces kept so far, faces of
    # patches that are mostly kept come back (from the rim of such a hole inwards, one ring a
    # round); faces of patches that are mostly stray (the strays themselves) never do
    for _ in range(STRAY_ROUNDS):
        kept_area = np.bincount(label, weights=area * ~stray, minlength=n_patch)
        judge = np.flatnonzero(stray & (kept_area[label] > 0.5 * parea[label]))
        if judge.size == 0:
            break
        back = judge[~strays_against(~stray, judge)]
        if back.size == 0:
            break
        stray[back] = False
    f = f[~stray]
    stats["strays"] = int(stray.sum())
    # 5. holes
    if body:
        v, f, filled = fill_holes(v, f, label[~stray])
    else:
        filled = {"holes_filled": 0, "faces_filled": 0, "vertices_added": 0}
    stats.update(filled)
    stats["faces"] = int(f.shape[0])
    return v, f, stats


class TriangleSoup(DataNode):
    """A body from a triangle soup (``{"type": "soup"}``).

    Parameters
    ----------
    vertices : (k, 3) float
    faces : (m, 3) int
        Indices into ``vertices``; orientation, duplicates, holes and strays are repaired.
    epsilon : float, optional
        Smoothing length; default 1 % of the diameter of the data.
    repair : bool
        Run :func:`repair_soup` (default); off, the faces are taken as they are, with their
        orientation, after dropping degenerate ones.
    """

    type = "soup"

    def __init__(self, vertices, faces, epsilon=None, name=None, repair=True):
        self.name = name
        if repair:
            v, f, self.repair_stats = repair_soup(vertices, faces)
        else:
            v, f = _check_arrays(vertices, faces)
            self.repair_stats = {"faces_in": int(f.shape[0])}
        geo, nrm, area, _, _ = _geometry(v, f)
        ok = area > 0
        geo, nrm, area = geo[ok], nrm[ok], area[ok]
        lo, hi = geo.reshape(-1, 3).min(axis=0), geo.reshape(-1, 3).max(axis=0)
        diam = float(np.linalg.norm(hi - lo))
        eps = 0.01 * diam if epsilon is None else float(epsilon)
        self.field = MLSField(build_tree(TRIANGLES, geo, nrm, area), eps)
        quad = np.einsum("qk,mkd->mqd", DUNAVANT_BARY, geo).reshape(-1, 3)
        weights = (area[:, None] * DUNAVANT_W[None, :]).ravel()
        self.field.set_mean(quad, weights)
        self.epsilon = eps
        self.lo, self.hi = clip_box(lo, hi, eps)
        used = np.unique(f)
        # the input's points: not the vertices the hole fill added (appended at the end)
        used = used[used < v.shape[0] - self.repair_stats.get("vertices_added", 0)]
        self.samples = sample_rows(v[used])
        self.vertices, self.faces = v, f
