"""Mending the sculpted boundary where it misses the surface (after sculpting, rules I-V).

Sculpting decides tet by tet from the centroid and a few samples, so it leaves a few local
defects that no force repairs at equilibrium:

- *notches*: tets inside the domain removed next to a convex sharp edge (rule II or III
  fired on a tet whose faces hug the edge), so a boundary face cuts through the solid;
- *fins*: a tet kept outside a reflex corner, whose boundary faces stand off the surface.

Both show as boundary faces whose points lie far from ``u = 0``. :func:`mend_boundary` walks
the Delaunay set around such faces and toggles single tets, adding an inside tet across a
face that cuts the solid and removing the owner of a face that stands outside, when the toggle
lowers the largest distance to the surface among the faces it changes. Each round keeps the
boundary a closed 2-manifold with the same Euler characteristic, or it is undone.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from itertools import combinations

import numpy as np

from meshing._typing import FloatArray, IntArray
from meshing.delaunay import (
    EDGE_TABLE,
    FACE_TABLE,
    face_keys,
    signed_volumes6,
    tet_neighbors,
    unique_edges,
)
from meshing.flips import tet_quality
from meshing.quality import boundary_faces, surface_check

FACE_SAMPLES = np.array(
    [
        [1.0, 1.0, 1.0],
        [4.0, 1.0, 1.0],
        [1.0, 4.0, 1.0],
        [1.0, 1.0, 4.0],
    ]
) / np.array([[3.0], [6.0], [6.0], [6.0]])
"""Barycentric points of a face whose distance to ``u = 0`` measures it: the centroid and
the points (4, 1, 1)/6 towards each vertex."""


MEND_MIN_DIHEDRAL = 0.0
"""Added tets need no quality: a tet that fills a crack between surface vertices is a sliver
of four surface points, which the optimize stage repairs by an edge removal or takes out again
(:func:`meshing.flips.peel_slivers`). Measured on the bench's self-organized meshes: with 15
degrees asked of them, D3, D5, D6 and D7 kept two-sided distances of 0.155-0.418 h; with
none, 0.119-0.142 h, and the optimized meshes reach 11.6 (D6) and 19.8 degrees or more."""


@dataclass
class MendStats:
    """What :func:`mend_boundary` did."""

    added: int = 0
    removed: int = 0
    rounds: int = 0
    undone: int = 0
    worst_before: float = 0.0
    worst_after: float = 0.0


def triangle_distance(
    points: FloatArray, tri: IntArray, f, size: Callable[[FloatArray], FloatArray]
) -> FloatArray:
    """Distance of triangles to ``u = 0`` in units of ``M f``: the largest ``|u| / |grad u|``
    over their vertices and the points of :data:`FACE_SAMPLES`.

    tri : (j, 3) int
    returns : (j,) float
    """
    if len(tri) == 0:
        return np.zeros(0)
    fv = points[tri]  # (j, 3, 3)
    x = np.einsum("sk,jki->jsi", FACE_SAMPLES, fv)  # (j, 4, 3)
    x = np.concatenate([x, fv], axis=1).reshape(-1, 3)
    u, g = f.eval(x)
    gn = np.maximum(np.sqrt(np.einsum("ij,ij->i", g, g)), 1e-300)
    return (np.abs(u) / gn / size(x)).reshape(len(tri), 7).max(axis=1)


def _row_view(rows: IntArray) -> np.ndarray:
    s = np.ascontiguousarray(np.sort(rows, axis=1))
    return s.view(np.dtype((np.void, s.dtype.itemsize * s.shape[1]))).ravel()


def _boundary_euler(tets: IntArray, n_points: int) -> tuple[int, bool]:
    """Euler characteristic of the boundary surface and whether it is a closed 2-manifold."""
    faces, _ = boundary_faces(tets)
    chk = surface_check(faces, n_points)
    return int(chk["euler"]), bool(chk["closed"] and chk["manifold"])


def _vertex_tets(tets: IntArray, n_points: int) -> tuple[IntArray, IntArray]:
    """CSR of the tets around each vertex: ``idx[ptr[v]:ptr[v + 1]]``."""
    flat = tets.ravel()
    order = np.argsort(flat, kind="stable")
    ptr = np.zeros(n_points + 1, dtype=np.int64)
    np.cumsum(np.bincount(flat, minlength=n_points), out=ptr[1:])
    return ptr, order // 4


def _surface_change(
    tets: IntArray,
    nb: IntArray,
    star: tuple[IntArray, IntArray],
    before: np.ndarray,
    after: np.ndarray,
    group: IntArray,
) -> tuple[int, bool]:
    """What toggling the tets ``group`` does to the boundary surface of the tets ``before``
    (a closed 2-manifold), found from the tets around the group's vertices alone.

    Only faces of the group's tets change, so only vertices and edges of those faces can
    change; every face through one of the group's vertices belongs to a tet of ``star``. The
    result equals :func:`_boundary_euler` of ``after`` against ``before``, whole-mesh checks
    being ``O(m log m)`` per toggle (tested against them).

    tets : (m, 4); nb : (m, 4) adjacency (-1: none); before, after : (m,) bool
    returns : (change of the Euler characteristic, whether the surface around the group is
    still closed and manifold: every edge between group vertices in zero or two faces of
    opposite directions, the faces at every group vertex one fan)
    """
    ptr, idx = star
    vg = np.unique(tets[group])
    local = np.unique(np.concatenate([idx[ptr[v] : ptr[v + 1]] for v in vg.tolist()]))
    counts = []
    ok = True
    for state, check in ((before, False), (after, True)):
        t = local[state[local]]
        other = nb[t]
        bnd = (other < 0) | ~state[np.maximum(other, 0)]
        faces = tets[t[:, None, None], FACE_TABLE[None]][bnd]  # (k, 3), outward
        faces = faces[np.isin(faces, vg).any(axis=1)]
        tail = faces.ravel()
        head = faces[:, [1, 2, 0]].ravel()
        both = np.isin(tail, vg) & np.isin(head, vg)
        n = len(ptr) - 1
        keys = np.minimum(tail, head)[both] * n + np.maximum(tail, head)[both]
        ukeys, inverse, ecount = np.unique(keys, return_inverse=True, return_counts=True)
        n_verts = len(np.intersect1d(vg, faces.ravel()))
        counts.append(n_verts - len(ukeys) + len(faces))
        if not check:
            continue
        if np.any(ecount != 2):
            ok = False  # an open edge, or more than two faces on one
            break
        # the two half-edges of an edge must run in opposite directions
        dirs = (tail[both] < head[both]).astype(np.int64)
        if np.any(np.bincount(inverse, weights=dirs, minlength=len(ukeys)) != 1):
            ok = False
            break
        # one fan at every group vertex: its faces joined across the edges through it that
        # exactly two faces share
        ok = all(_one_fan(faces, v) for v in vg.tolist())
    return counts[1] - counts[0], ok


def _one_fan(faces: IntArray, v: int) -> bool:
    """Do the faces through ``v`` form a single fan (none: true)?"""
    at = faces[(faces == v).any(axis=1)]
    if len(at) == 0:
        return True
    others = [[w for w in row if w != v] for row in at.tolist()]
    by_end: dict[int, list[int]] = {}
    for i, ends in enumerate(others):
        for w in ends:
            by_end.setdefault(w, []).append(i)
    parent = list(range(len(at)))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for fs in by_end.values():
        if len(fs) == 2:
            parent[root(fs[0])] = root(fs[1])
    return len({root(i) for i in range(len(at))}) == 1


def mend_boundary(
    points: FloatArray,
    tets_all: IntArray,
    kept: IntArray,
    f,
    size: Callable[[FloatArray], FloatArray],
    tol: float = 0.08,
    min_dihedral: float = MEND_MIN_DIHEDRAL,
    max_rounds: int = 8,
    max_candidates: int = 200,
    stats: MendStats | None = None,
    neighbors: IntArray | None = None,
) -> IntArray:
    """Toggle single tets of the Delaunay set where the kept boundary misses the surface.

    points : (n, 3) float
    tets_all : (m, 4) int, the Delaunay tets that were sculpted
    kept : (k, 4) int, the rows of ``tets_all`` that sculpting kept
    f : implicit function with ``eval(x) -> (u, grad u)``
    size : callable, the local target ``M f(x)``; distances are measured in its units
    tol : faces farther than ``tol * M f`` from ``u = 0`` are mended
    neighbors : (m, 4) int, the face adjacency of ``tets_all`` (``delaunay(...,
                neighbors=True)``; computed when not given)
    min_dihedral : tets with a dihedral angle below it or above 180 minus it are never added
    returns : (k', 4) int, the mended tets (``kept`` itself when nothing changed)
    """
    stats = stats if stats is not None else MendStats()
    n, m = len(points), len(tets_all)
    if m == 0 or len(kept) == 0:
        return kept
    nb = tet_neighbors(tets_all) if neighbors is None else neighbors
    inmesh = np.isin(_row_view(tets_all), _row_view(kept))
    fkeys = face_keys(tets_all, n)  # (m, 4)
    cache: dict[int, float] = {}

    def face_dist(t: IntArray, lf: IntArray) -> FloatArray:
        """Distance to u = 0 of faces (t, lf), in units of M f, max over the samples."""
        keys = fkeys[t, lf]
        out = np.empty(len(t))
        todo = []
        for i, k in enumerate(keys.tolist()):
            d = cache.get(k)
            if d is None:
                todo.append(i)
            else:
                out[i] = d
        if todo:
            ti, li = t[todo], lf[todo]
            d = triangle_distance(points, tets_all[ti[:, None], FACE_TABLE[li]], f, size)
            out[todo] = d
            for k, v in zip(keys[todo].tolist(), d.tolist(), strict=True):
                cache[k] = v
        return out

    def boundary_of(mask: np.ndarray) -> tuple[IntArray, IntArray]:
        t, lf = np.nonzero(mask[:, None] & ~np.where(nb >= 0, mask[np.maximum(nb, 0)], False))
        return t, lf

    t0, l0 = boundary_of(inmesh)
    euler0, ok0 = _boundary_euler(kept, n)
    worst = float(face_dist(t0, l0).max()) if len(t0) else 0.0
    stats.worst_before = stats.worst_after = worst
    if not ok0 or worst <= tol:
        return kept

    def inside(t: IntArray) -> np.ndarray:
        """Tets fit to add: no point of them (centroid, face centroids, edge midpoints) lies
        outside by more than ``tol * M f``, so they bury no part of the true surface, and
        their quality (:func:`meshing.flips.tet_quality`) is ``min_dihedral`` or better."""
        fit = tet_quality(points, tets_all[t]) >= min_dihedral
        p = points[tets_all[t]]  # (j, 4, 3)
        x = np.concatenate(
            [
                p.mean(axis=1, keepdims=True),
                (p.sum(axis=1, keepdims=True) - p) / 3.0,
                0.5 * (p[:, EDGE_TABLE[:, 0]] + p[:, EDGE_TABLE[:, 1]]),
            ],
            axis=1,
        ).reshape(-1, 3)
        u, g = f.eval(x)
        gn = np.maximum(np.sqrt(np.einsum("ij,ij->i", g, g)), 1e-300)
        return fit & (u / gn / size(x) <= tol).reshape(len(t), -1).all(axis=1)

    def gain_of(group: IntArray, adding: bool) -> float:
        """Largest distance among the faces the toggle of ``group`` covers, minus the largest
        among those it exposes."""
        ct = np.repeat(group, 4)
        cl = np.tile(np.arange(4), len(group))
        other = nb[ct, cl]
        internal = np.isin(other, group)
        other_in = np.where(other >= 0, inmesh[np.maximum(other, 0)], False)
        # adding: faces toward the mesh are covered, the others exposed; removing: the reverse
        exposed = (~other_in if adding else other_in) & ~internal
        covered = ~exposed & ~internal
        dist = face_dist(ct, cl)
        c = dist[covered].max() if covered.any() else 0.0
        e = dist[exposed].max() if exposed.any() else 0.0
        return float(c - e)

    star = _vertex_tets(tets_all, n)

    def try_toggle(group: IntArray, adding: bool) -> bool:
        nonlocal inmesh
        if gain_of(group, adding) <= 0.0:
            return False
        trial = inmesh.copy()
        trial[group] = adding
        # the surface is a closed manifold of Euler characteristic euler0 before each toggle:
        # only the part around the group can change (_surface_change)
        d_euler, ok = _surface_change(tets_all, nb, star, inmesh, trial, group)
        if not ok or d_euler != 0:
            return False
        inmesh = trial
        return True

    for _ in range(max_rounds):
        bt, bl = boundary_of(inmesh)
        d = face_dist(bt, bl)
        bad = np.flatnonzero(d > tol)
        if len(bad) == 0:
            break
        stats.rounds += 1
        bad = bad[np.argsort(-d[bad], kind="stable")][:max_candidates]
        bt, bl = bt[bad], bl[bad]
        # a face whose centroid is inside cuts the solid: add the tet across it; one whose
        # centroid is outside stands off: remove its owner
        fv = points[tets_all[bt[:, None], FACE_TABLE[bl]]]
        uc = f.eval(fv.mean(axis=1))[0]
        across = nb[bt, bl]
        changed = 0
        touched = np.zeros(m, dtype=bool)
        for t, a, u_face in zip(bt.tolist(), across.tolist(), uc.tolist(), strict=True):
            adding = u_face < 0.0 and a >= 0
            seed = a if adding else t
            if touched[seed] or inmesh[seed] != (not adding):
                continue
            touched[seed] = True
            if not adding:
                ok = try_toggle(np.array([seed]), False)
            elif not inside(np.array([seed]))[0]:
                continue
            else:
                ok = try_toggle(np.array([seed]), True)
                if not ok:
                    # a pit: fill the seed with its neighbours outside the mesh that lie inside
                    ring = nb[seed][nb[seed] >= 0]
                    ring = ring[~inmesh[ring]]
                    if len(ring):
                        group = np.concatenate([[seed], ring[inside(ring)]])
                        ok = try_toggle(group, True)
                        touched[group] = True
            if ok:
                changed += 1
                if adding:
                    stats.added += 1
                else:
                    stats.removed += 1
            else:
                stats.undone += 1
        if changed == 0:
            break
    if stats.added + stats.removed == 0:
        return kept
    bt, bl = boundary_of(inmesh)
    stats.worst_after = float(face_dist(bt, bl).max())
    return tets_all[inmesh]


COLLAPSE_REL = 0.35
"""Edges shorter than this many ``M f`` between a crease or corner vertex and another
boundary vertex are collapsed before the optimization (:func:`collapse_pinned_edges`)."""


@dataclass
class CollapseStats:
    """What :func:`collapse_pinned_edges` did."""

    collapsed: int = 0
    refused_volume: int = 0
    """a changed tet would not keep a positive volume"""
    refused_topology: int = 0
    """the boundary would not stay a closed 2-manifold of the same Euler characteristic"""
    refused_distance: int = 0
    """a new boundary face would stand off the surface"""
    reversed: int = 0
    """of the collapses, those of equal-rank ends made the other way round (the first way would
    have inverted a tet)"""
    rounds: int = 0


class Stars:
    """The cells around each vertex: ``stars(v) -> (k,) int`` row indices of ``cells``."""

    def __init__(self, cells: IntArray, n: int, width: int = 4) -> None:
        flat = cells.ravel()
        self.width = width
        self.order = np.argsort(flat, kind="stable")
        self.start = np.searchsorted(flat[self.order], np.arange(n + 1))

    def __call__(self, v: int) -> IntArray:
        return self.order[self.start[v] : self.start[v + 1]] // self.width


_OMEGA = -1
"""The vertex at infinity that cones the boundary, for the link condition."""


def _closure(simplices) -> set[frozenset]:
    out: set[frozenset] = set()
    for sx in simplices:
        sx = tuple(sx)
        for r in range(1, len(sx) + 1):
            out.update(frozenset(c) for c in combinations(sx, r))
    return out


def _link(v: int, tets: IntArray, faces: IntArray) -> set[frozenset]:
    """Link of ``v`` in the tets around it and the cone of its boundary faces to omega."""
    opp = [set(t) - {v} for t in tets.tolist()]
    opp += [(set(fc) - {v}) | {_OMEGA} for fc in faces.tolist()]
    return _closure(opp)


def _link_condition(
    g: int, s: int, tets_g: IntArray, tets_s: IntArray, faces_g: IntArray, faces_s: IntArray
) -> bool:
    """Dey-Edelsbrunner link condition ``Lk(g) & Lk(s) == Lk(gs)`` on the mesh closed by a
    cone of its boundary: collapsing the edge ``gs`` keeps the topology of the mesh and of its
    boundary.

    tets_g, tets_s : (k, 4) the tets around g and around s; faces_g, faces_s : (j, 3) the
    boundary faces around them
    """
    lg = _link(g, tets_g, faces_g)
    ls = _link(s, tets_s, faces_s)
    opp = [set(t) - {g, s} for t in tets_g.tolist() if s in t]
    opp += [(set(fc) - {g, s}) | {_OMEGA} for fc in faces_g.tolist() if s in fc]
    return lg & ls == _closure(opp)


def collapse_pinned_edges(
    points: FloatArray,
    tets: IntArray,
    rank: IntArray,
    f,
    size: Callable[[FloatArray], FloatArray],
    tol: float = COLLAPSE_REL,
    face_tol: float = 0.08,
    max_rounds: int = 8,
    stats: CollapseStats | None = None,
) -> tuple[FloatArray, IntArray, IntArray]:
    """Collapse short edges the optimizer cannot lengthen.

    A vertex held on a crease (rank 2) or at a corner (rank 3) moves along its edge or not at
    all, so a boundary vertex that sits a fraction of ``h`` from it (twins pulled into a corner
    or onto one crease) leaves needles and slivers that no move repairs. Such an edge
    ``(a, b)``, shorter than ``tol * M f`` with both ends on the boundary, is collapsed into its
    end of higher rank (of equal ranks, into the first, or into the second when the first way
    would invert a tet): the tets around both are dropped and the end that goes is replaced by
    the other in the rest. A collapse is refused when a changed tet would
    not keep a positive volume, when two tets would coincide, when the boundary would stop
    being a closed 2-manifold with the same Euler characteristic, or when a new boundary face
    would lie farther than ``face_tol * M f`` from ``u = 0`` (and farther than the faces it
    replaces).

    points : (n, 3) float
    tets : (m, 4) int, positively oriented
    rank : (n,) int, 0 interior, 1 on a face, 2 on a crease, 3 at a corner
    f : implicit function with ``eval(x) -> (u, grad u)``
    size : callable, the local target ``M f(x)``
    returns : points (n', 3), tets (m', 4) over them, and ``kept`` (n',) the old index of each
    """
    stats = stats if stats is not None else CollapseStats()
    n = len(points)
    sv = size(points)
    euler0, ok0 = _boundary_euler(tets, n)
    alive = np.ones(n, dtype=bool)
    if not ok0:
        return points, tets, np.arange(n)
    for _ in range(max_rounds):
        e, _ = unique_edges(tets, n, inverse=False)
        a, b = e[:, 0], e[:, 1]
        length = np.linalg.norm(points[a] - points[b], axis=1)
        short = (
            (length < tol * np.minimum(sv[a], sv[b]))
            & (rank[a] > 0)
            & (rank[b] > 0)
            & (np.maximum(rank[a], rank[b]) >= 2)
            & ((rank[a] != rank[b]) | (rank[a] >= 2))
        )
        idx = np.flatnonzero(short)
        if len(idx) == 0:
            break
        stats.rounds += 1
        idx = idx[np.argsort(length[idx], kind="stable")]
        # the lower-ranked end goes
        first = rank[a[idx]] >= rank[b[idx]]
        gone = np.where(first, b[idx], a[idx])
        stay = np.where(first, a[idx], b[idx])
        star = Stars(tets, n)
        bfaces = boundary_faces(tets)[0]
        bstar = Stars(bfaces, n, width=3)
        locked = np.zeros(n, dtype=bool)
        drop = np.zeros(len(tets), dtype=bool)
        new_tets = tets.copy()
        done = 0
        equal = (rank[a[idx]] == rank[b[idx]]).tolist()
        for g0, s0, eq in zip(gone.tolist(), stay.tolist(), equal, strict=True):
            # collapses in one round touch disjoint stars
            if locked[tets[star(g0)]].any() or locked[tets[star(s0)]].any():
                continue
            # of equal ranks either end may go: the other way round when the first inverts a tet
            for g, s in ((g0, s0), (s0, g0)) if eq else ((g0, s0),):
                sg, ss = star(g), star(s)
                has_s = (tets[sg] == s).any(axis=1)
                both, moved = sg[has_s], sg[~has_s]
                cand = tets[moved].copy()
                cand[cand == g] = s
                if not (signed_volumes6(points, cand) <= 0).any():
                    break
            else:
                stats.refused_volume += 1
                continue
            fg, fs = bfaces[bstar(g)], bfaces[bstar(s)]
            if not _link_condition(g, s, tets[sg], tets[ss], fg, fs):
                stats.refused_topology += 1
                continue
            new_faces = fg[~(fg == s).any(axis=1)]
            if len(new_faces):
                new_faces = np.where(new_faces == g, s, new_faces)
                d_new = triangle_distance(points, new_faces, f, size).max()
                if d_new > face_tol:
                    d_old = triangle_distance(points, fg, f, size).max()
                    if d_new > d_old:
                        stats.refused_distance += 1
                        continue
            new_tets[moved] = cand
            stats.reversed += int(g != g0)
            drop[both] = True
            locked[tets[sg]] = True
            locked[tets[ss]] = True
            alive[g] = False
            done += 1
        tets = new_tets[~drop]
        stats.collapsed += done
        if done == 0:
            break
    euler, ok = _boundary_euler(tets, n)
    if not ok or euler != euler0:  # the link condition guarantees this; never trust it blindly
        raise AssertionError("an edge collapse changed the boundary's topology")
    kept = np.flatnonzero(alive)
    remap = np.full(n, -1, dtype=np.int64)
    remap[kept] = np.arange(len(kept))
    return points[kept], remap[tets], kept
