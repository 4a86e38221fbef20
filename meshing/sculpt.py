"""Elimination of tetrahedra ("sculpting"), ALGORITHM.md section 4 (paper, section 2).

Input is the full positively oriented Delaunay set; the output keeps the tets that form the
polyhedral approximation of the domain:

- I.   remove tets whose centroid lies outside (u(c) > 0);
- II.  remove external *bridges*: tets whose faces cross the outside (D12);
- III/IV. remove shallow external tets that leave no pocket behind (D13, D14);
- repeat II and III/IV until a pass removes nothing;
- V.   once, remove flat external tets near the boundary that leave no pocket (D15).

A tet is *external* when one of its faces is a boundary face, i.e. owned by this tet alone.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from meshing import kernels
from meshing._typing import FloatArray, IntArray
from meshing.delaunay import oriented_boundary_faces, tet_neighbors
from meshing.parallel import map_rows

BRIDGE_SAMPLES = np.array([0.25, 0.5, 0.75])
"""Samples on the segment from a face vertex to the incentre (the incentre itself, t = 1,
is shared by the three vertices and evaluated once)."""

FACE_PAIRS = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])
FLAT_MIN_DIHEDRAL = 10.0
FLAT_MAX_DIHEDRAL = 170.0
FLAT_NEAR = 0.25
"""Rule V applies when u > -0.25 M f |g| at the centroid or a vertex."""
EXPOSE_LIMIT = 0.4
"""Rules III-V never expose an interior vertex deeper than this (units of M f)."""


@dataclass
class SculptStats:
    """How many tets each rule removed."""

    outside: int = 0
    bridge: int = 0
    shallow: int = 0
    flat: int = 0
    manifold_repair: int = 0
    passes: int = 0
    removed: dict = field(default_factory=dict)


def dihedral_extremes(points: FloatArray, tets: IntArray) -> tuple[FloatArray, FloatArray]:
    """Minimum and maximum dihedral angle of every tet, in degrees.

    The dihedral angle at the edge shared by faces f and g is pi minus the angle between
    their outward normals.

    returns : min (m,), max (m,)
    """
    points = _f64(points)

    def block(t):
        cosang = kernels.dihedral_cosines(points, t)
        dihedral = 180.0 - np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
        return dihedral.min(axis=1), dihedral.max(axis=1)

    # row-wise: blocks of tets on both cores give the same bits (meshing.parallel)
    return map_rows(block, _i64(tets))


def _i64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.int64)


def _f64(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _norm(v: FloatArray) -> FloatArray:
    return np.sqrt(np.einsum("...i,...i->...", v, v))


def face_vertex_marks(points: FloatArray, faces: IntArray, value: Callable) -> IntArray:
    """Rule II marks (D12) of each face's vertices.

    Vertex v of a face is marked when u > 0 at a sample of the segment from v to the face
    incentre (t = 1/4, 1/2, 3/4 and the incentre itself).

    faces : (k, 3) int
    value : callable (j, 3) -> (j,), u
    returns : (k, 3) bool, one flag per face vertex in the order of ``faces``
    """
    k = len(faces)
    if k == 0:
        return np.zeros((0, 3), dtype=bool)
    seg, incentre = kernels.bridge_samples(_f64(points), _i64(faces), BRIDGE_SAMPLES)
    u_seg = value(seg).reshape(k, 3, len(BRIDGE_SAMPLES))
    u_inc = value(incentre)
    return (u_seg > 0.0).any(axis=2) | (u_inc > 0.0)[:, None]


def bridge_flags(
    points: FloatArray, tets: IntArray, value: Callable, neighbors: IntArray | None = None
) -> IntArray:
    """Rule II (D12) for each tet: is it a bridge?

    Each face shared by two tets is sampled once. The tet is a bridge when one of its vertices
    has 3 marks (one per face it lies on) or at least two vertices have 2 or more.

    value : callable (j, 3) -> (j,), u
    neighbors : (m, 4) int, the face adjacency of ``tets`` (computed when not given)
    returns : (m,) bool
    """
    m = len(tets)
    if m == 0:
        return np.zeros(0, dtype=bool)
    if neighbors is None:
        neighbors = tet_neighbors(tets)
    tets = _i64(tets)
    ids, first = kernels.face_ids(_i64(neighbors))
    # u is evaluated point by point, so the order of the distinct faces does not matter
    marks = face_vertex_marks(points, kernels.face_triples(tets, first), value)
    return kernels.bridge_from_marks(tets, ids, marks)


def enters_tet(points: FloatArray, tets: IntArray, direction: FloatArray) -> IntArray:
    """Whether the ray from each vertex along ``direction`` of that vertex enters the tet.

    Solves ``[a - p, b - p, c - p] lam = d`` over the other three vertices by Cramer's rule
    and tests ``lam >= 0`` (numba; :func:`_enters_tet_numpy` is the reference).

    direction : (n, 3) float, per vertex (the outward unit normal ghat)
    returns : (m, 4) bool
    """
    points, direction = _f64(points), _f64(direction)
    return map_rows(lambda t: kernels.enters_tet(points, t, direction), _i64(tets))


def _enters_tet_numpy(points: FloatArray, tets: IntArray, direction: FloatArray) -> IntArray:
    p = points[tets]
    out = np.empty((len(tets), 4), dtype=bool)
    for v in range(4):
        others = [k for k in range(4) if k != v]
        e1, e2, e3 = (p[:, k] - p[:, v] for k in others)
        d = direction[tets[:, v]]
        c23, c31, c12 = np.cross(e2, e3), np.cross(e3, e1), np.cross(e1, e2)
        det = np.einsum("ij,ij->i", e1, c23)
        lam = (
            np.stack([np.einsum("ij,ij->i", d, c) for c in (c23, c31, c12)], axis=1)
            * np.sign(det)[:, None]
        )
        out[:, v] = (lam >= 0.0).all(axis=1)
    return out


def sculpt(
    points: FloatArray,
    tets: IntArray,
    f,
    size: Callable[[FloatArray], FloatArray],
    eps_hat: float,
    uv: FloatArray,
    gv: FloatArray,
    sv: FloatArray,
    stats: SculptStats | None = None,
    neighbors: IntArray | None = None,
) -> IntArray:
    """Apply rules I-V and return the kept tets.

    points : (n, 3) float
    tets : (m, 4) int, positively oriented Delaunay tets
    f : implicit function with ``eval(x) -> (u, g)`` and ``__call__(x) -> u``
    size : callable, the local target ``M f(x)``
    eps_hat : relative geometric tolerance, eps_b = eps_hat M f
    uv, gv, sv : (n,), (n, 3), (n,) u, grad u and M f at the vertices
    neighbors : (m, 4) int, the face adjacency of ``tets`` (``delaunay(..., neighbors=True)``;
                computed when not given)
    returns : (k, 4) int, the kept tets
    """
    return sculpt_adjacency(points, tets, f, size, eps_hat, uv, gv, sv, stats, neighbors)[0]


def sculpt_adjacency(
    points: FloatArray,
    tets: IntArray,
    f,
    size: Callable[[FloatArray], FloatArray],
    eps_hat: float,
    uv: FloatArray,
    gv: FloatArray,
    sv: FloatArray,
    stats: SculptStats | None = None,
    neighbors: IntArray | None = None,
) -> tuple[IntArray, IntArray]:
    """:func:`sculpt`, returning the kept tets and their face adjacency ``(k, 4)`` (-1 on the
    boundary: ``neighbors < 0`` is the boundary face mask)."""
    stats = stats if stats is not None else SculptStats()
    n = len(points)
    if neighbors is None:
        neighbors = tet_neighbors(tets)
    points = _f64(points)
    c = map_rows(lambda t: kernels.tet_centroids(points, t), _i64(tets))
    uc, gc = f.eval(c)
    inside = uc <= 0.0
    stats.outside = int((~inside).sum())
    T = tets[inside]
    nbr = kernels.sub_neighbors(_i64(neighbors), inside)
    c, uc, gc = c[inside], uc[inside], gc[inside]
    m = len(T)
    if m == 0:
        return T, nbr
    sc = size(c)
    gcn = _norm(gc)
    dist_c = uc / np.maximum(gcn, 1e-300)

    # per-tet kernels in row blocks on both cores (meshing.parallel: the same bits)
    const = getattr(size, "constant", None)  # organize's ScaledSize: uniform sizing
    if const is not None:
        elen = map_rows(lambda t: kernels.tet_edge_lengths(points, t), T)  # (m, 6)
        hmid = np.full((m, 6), const)
    else:
        elen, mids = map_rows(lambda t: kernels.tet_edges(points, t), T)  # (m, 6), (6 m, 3)
        hmid = _f64(size(mids)).reshape(m, 6)

    gvn = np.maximum(_norm(gv), 1e-300)
    dv = uv / gvn  # signed distance estimate at the vertices
    deep_v = uv < -eps_hat * sv * gvn

    # Candidates: tets that some rule could remove (all others are too deep for II-V):
    # shallow = dist_c > -eps_hat sc max(1, rho) with rho = max(elen / M f(mid)),
    # near = any(dv[T] > -FLAT_NEAR sv[T]) | (dist_c > -FLAT_NEAR sc),
    # reach = any(dv[T] > -1.1 max(elen))
    sv = _f64(sv)
    shallow, near, reach = kernels.sculpt_candidates(
        T, elen, hmid, _f64(dist_c), _f64(sc), _f64(dv), sv, float(eps_hat), FLAT_NEAR
    )
    cand = shallow | near | reach

    # Bridge flags are computed lazily, for the tets that are external in some pass.
    bridge = np.zeros(m, dtype=bool)
    bridge_known = ~reach  # tets out of reach of the outside are no bridges

    ghat = gv / gvn[:, None]
    enters = np.ones((m, 4), dtype=bool)
    idx = np.flatnonzero(cand)
    enters[idx] = enters_tet(points, T[idx], ghat)
    # (m, 4): removing the tet would expose this vertex wrongly: deep with an outward
    # direction that misses the tet (D13), or deeper than EXPOSE_LIMIT M f whatever its
    # direction (a dent no later projection repairs without distortion)
    guarded = kernels.guarded_vertices(T, deep_v, enters, dv, sv, EXPOSE_LIMIT)

    dmin, dmax = np.full(m, 90.0), np.full(m, 90.0)
    idx = np.flatnonzero(near)
    dmin[idx], dmax[idx] = dihedral_extremes(points, T[idx])
    flat = (dmin < FLAT_MIN_DIHEDRAL) | (dmax > FLAT_MAX_DIHEDRAL)

    alive = np.ones(m, dtype=bool)
    # rule II's marks, per distinct face (a face can turn up in two passes: once per tet)
    fid, first = kernels.face_ids(nbr)
    marks = np.zeros((len(first), 3), dtype=bool)
    marked = np.zeros(len(first), dtype=bool)

    # the boundary of the alive tets, updated as tets go: boundary face flags, external tets,
    # and how many boundary faces each vertex lies on (a removal is pocket free when each of
    # the tet's guarded vertices is on one already)
    isb, ext = kernels.boundary_flags(nbr, alive)
    bcount = kernels.boundary_vertex_counts(T, isb, n)

    def remove(rm: IntArray) -> None:
        nonlocal isb, ext, bcount
        if not kernels.remove_tets(T, nbr, alive, isb, ext, bcount, np.flatnonzero(rm)):
            isb, ext = kernels.boundary_flags(nbr, alive)
            bcount = kernels.boundary_vertex_counts(T, isb, n)

    while True:
        stats.passes += 1
        todo = np.flatnonzero(ext & ~bridge_known)
        if len(todo):
            new = kernels.unknown_faces(fid, todo, marked)
            marks[new] = face_vertex_marks(points, kernels.face_triples(T, first[new]), f)
            bridge[todo] = kernels.bridge_from_marks(T[todo], fid[todo], marks)
            bridge_known[todo] = True
        rm = ext & bridge
        n_bridge = int(rm.sum())
        remove(rm)
        rm = kernels.removable(T, ext, shallow, guarded, bcount)
        n_shallow = int(rm.sum())
        remove(rm)
        stats.bridge += n_bridge
        stats.shallow += n_shallow
        if n_bridge == 0 and n_shallow == 0:
            break

    rm = kernels.removable(T, ext, flat & near, guarded, bcount)
    stats.flat = int(rm.sum())
    alive[rm] = False
    kept, kept_nbr = repair_manifold(
        points, T[alive], neighbors=kernels.sub_neighbors(nbr, alive), return_neighbors=True
    )
    stats.manifold_repair += int(alive.sum()) - len(kept)
    return kept, kept_nbr


def _tet_volumes(points: FloatArray, tets: IntArray) -> FloatArray:
    p = points[tets]
    a, b, c = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    return np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0


def _components(n_nodes: int, a: IntArray, b: IntArray) -> IntArray:
    """Connected component label of each node of the graph with edges (a, b)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(len(a)), (a, b)), shape=(n_nodes, n_nodes))
    return connected_components(g, directed=False)[1]


def _boundary(tets: IntArray, n_points: int) -> tuple[IntArray, IntArray]:
    """Oriented boundary faces ``(k, 3)`` of the tets and the tet owning each ``(k,)``."""
    from meshing.delaunay import boundary_face_mask, oriented_boundary_faces

    return oriented_boundary_faces(tets, boundary_face_mask(tets, n_points))


def nonmanifold_vertex_fans(
    tets: IntArray, n_points: int, boundary: tuple[IntArray, IntArray] | None = None
) -> list[list[IntArray]]:
    """The boundary fans of vertices where the boundary surface is pinched.

    Around a manifold boundary vertex the boundary faces form one fan (a disc). Two faces of a
    vertex belong to one fan when they share a boundary edge through it.

    boundary : the result of ``_boundary(tets, n_points)`` when the caller has it
    returns : for each pinched vertex, its fans as arrays of the tets that own their faces
    """
    faces, owner = boundary if boundary is not None else _boundary(tets, n_points)
    k = len(faces)
    if k == 0:
        return []
    # corner (face i, position j) is node 3 i + j; join the corners of one vertex across each
    # boundary edge shared by exactly two faces
    e = np.stack([faces, np.roll(faces, -1, axis=1)], axis=2).reshape(-1, 2)  # edge j: j -> j+1
    srt = np.sort(e, axis=1)
    key = srt[:, 0] * n_points + srt[:, 1]
    order = np.argsort(key, kind="stable")
    ks = key[order]
    pair = np.flatnonzero(ks[1:] == ks[:-1])
    a_list, b_list = [], []
    for end in (0, 1):
        i1, j1 = np.divmod(order[pair], 3)
        i2, j2 = np.divmod(order[pair + 1], 3)
        v = e[order[pair], end]
        c1 = 3 * i1 + np.where(faces[i1, j1] == v, j1, (j1 + 1) % 3)
        c2 = 3 * i2 + np.where(faces[i2, j2] == v, j2, (j2 + 1) % 3)
        a_list.append(c1)
        b_list.append(c2)
    labels = _components(3 * k, np.concatenate(a_list), np.concatenate(b_list))
    vert = faces.ravel()
    uniq = np.unique(np.stack([vert, labels], axis=1), axis=0)
    count = np.bincount(uniq[:, 0], minlength=n_points)
    out = []
    for v in np.flatnonzero(count > 1):
        corners = np.flatnonzero(vert == v)
        labs = labels[corners]
        out.append([np.unique(owner[corners[labs == lab] // 3]) for lab in np.unique(labs)])
    return out


def nonmanifold_edge_fans(
    tets: IntArray, n_points: int, boundary: tuple[IntArray, IntArray] | None = None
) -> list[list[IntArray]]:
    """The tet fans around boundary edges shared by more than two boundary faces.

    boundary : the result of ``_boundary(tets, n_points)`` when the caller has it
    returns : for each such edge, the list of its fans (arrays of tet indices)
    """
    faces, _ = boundary if boundary is not None else _boundary(tets, n_points)
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    key, counts = np.unique(e[:, 0] * n_points + e[:, 1], return_counts=True)
    out = []
    bad = key[counts > 2]
    if len(bad) == 0:
        return out
    # the tets of each end of a bad edge, in increasing order (only the tets at those ends:
    # sorting all of a million-tet mesh's corners took 0.2 s a round)
    ends = np.unique(np.concatenate([bad // n_points, bad % n_points]))
    sub = np.flatnonzero(np.isin(tets, ends).any(axis=1))
    corners = tets[sub].ravel()
    order = np.argsort(corners, kind="stable")
    start = np.concatenate([[0], np.cumsum(np.bincount(corners, minlength=n_points))])
    tet_of = sub[order // 4]
    for k in bad:
        a, b = divmod(int(k), n_points)
        ts = np.intersect1d(
            tet_of[start[a] : start[a + 1]], tet_of[start[b] : start[b + 1]], assume_unique=True
        )
        others = np.sort(tets[ts][(tets[ts] != a) & (tets[ts] != b)].reshape(-1, 2), axis=1)
        # tets sharing a third vertex share a face through the edge: one fan
        ids, inv = np.unique(others.ravel(), return_inverse=True)
        inv = inv.reshape(-1, 2)
        labels = _components(len(ids), inv[:, 0], inv[:, 1])[inv[:, 0]]
        out.append([ts[labels == lab] for lab in np.unique(labels)])
    return out


def repair_manifold(
    points: FloatArray,
    tets: IntArray,
    max_rounds: int = 8,
    neighbors: IntArray | None = None,
    return_neighbors: bool = False,
):
    """Make the boundary of the kept tets a 2-manifold.

    Where pieces of the solid touch along an edge only (thin wedges of the outside between
    them), the fan of smallest volume around that edge is removed; where the boundary is
    pinched at a vertex, the tets under its boundary fan of smallest volume are removed.
    Repeats until no such contact is left (at most ``max_rounds`` rounds).

    neighbors : (m, 4) int, the face adjacency of ``tets`` (computed when not given)
    returns : (k, 4) int, the kept tets; with ``return_neighbors`` also their adjacency
    """
    n = len(points)
    nbr = tet_neighbors(tets) if neighbors is None else _i64(neighbors)
    for _ in range(max_rounds):
        bnd = oriented_boundary_faces(tets, nbr < 0)
        # the fast test first: most rounds find a manifold boundary and stop here
        bad_edge, bad_vertex = kernels.manifold_defects(_i64(bnd[0]), n)
        if bad_edge:
            groups = nonmanifold_edge_fans(tets, n, bnd)
        elif bad_vertex:
            groups = nonmanifold_vertex_fans(tets, n, bnd)
        else:
            break
        # the volumes of the tets in the fans only (all of a million-tet mesh: 0.5 s a round)
        vol = np.zeros(len(tets))
        some = np.unique(np.concatenate([t for pieces in groups for t in pieces]))
        vol[some] = _tet_volumes(points, tets[some])
        drop = np.zeros(len(tets), dtype=bool)
        for pieces in groups:
            smallest = min(pieces, key=lambda t: vol[t].sum())
            drop[smallest] = True
        tets = tets[~drop]
        nbr = kernels.sub_neighbors(nbr, ~drop)
    return (tets, nbr) if return_neighbors else tets
