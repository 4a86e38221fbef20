"""Mending the sculpted boundary: notches filled, fins cut, the surface kept a closed manifold."""

import numpy as np

from meshing.compile import compile_domain
from meshing.delaunay import delaunay, signed_volumes6
from meshing.mend import (
    CollapseStats,
    MendStats,
    _link_condition,
    collapse_pinned_edges,
    mend_boundary,
)
from meshing.quality import boundary_faces, surface_check
from meshing.spec import parse_job

H = 0.25


def cube():
    job = parse_job(
        {
            "version": 1,
            "domain": {"type": "box", "center": [0, 0, 0], "size": [2, 2, 2], "name": "cube"},
            "sizing": {"h": H},
        }
    )
    return compile_domain(job.domain)


def size(x):
    return np.full(len(x), 1.2 * H)


def cube_mesh(extra=None):
    """A jittered interior lattice of the cube with exact surface points, its Delaunay tets and
    the tets whose centroid lies in the cube."""
    ax = np.arange(-1.0, 1.0 + 1e-9, H)
    g = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    rng = np.random.default_rng(3)
    interior = (np.abs(g) < 1 - 1e-9).all(axis=1)
    g[interior] += rng.uniform(-0.05, 0.05, (interior.sum(), 3)) * H
    on = ~interior
    # jitter the surface points within their faces, keeping edges and corners exact
    for k in range(3):
        free = on & (np.abs(np.abs(g[:, k]) - 1) > 1e-9)
        g[free, k] += rng.uniform(-0.05, 0.05, free.sum()) * H
    if extra is not None:
        g = np.vstack([g, extra])
    t = delaunay(g)
    f = cube()
    inside = f(g[t].mean(axis=1)) < 0
    return g, t, t[inside], f


def sorted_rows(t):
    return {tuple(r) for r in np.sort(t, axis=1).tolist()}


def closed_manifold(tets, n):
    chk = surface_check(boundary_faces(tets)[0], n)
    return chk["closed"] and chk["manifold"], chk["euler"]


def test_a_notch_at_a_convex_edge_is_filled():
    p, t_all, kept, f = cube_mesh()
    assert closed_manifold(kept, len(p)) == (True, 2)
    # the tets of one cube edge's vertex (1, 1, 0): removing them cuts a notch into the edge
    v = np.argmin(np.linalg.norm(p - [1.0, 1.0, 0.0], axis=1))
    assert np.allclose(p[v, :2], 1.0)
    notch = (kept == v).any(axis=1)
    cut = kept[~notch]
    ok, euler = closed_manifold(cut, len(p))
    assert ok and euler == 2
    stats = MendStats()
    mended = mend_boundary(p, t_all, cut, f, size, stats=stats)
    assert stats.added > 0 and stats.removed == 0
    assert stats.worst_before > 0.08 and stats.worst_after <= 0.08
    assert sorted_rows(mended) == sorted_rows(kept)
    assert closed_manifold(mended, len(p)) == (True, 2)


def test_a_fin_standing_off_a_face_is_cut():
    top = np.array([[0.1, 0.05, 1.0 + 0.5 * H]])  # a point above the face z = 1
    p, t_all, kept, f = cube_mesh(extra=top)
    fin = np.flatnonzero((t_all == len(p) - 1).any(axis=1))
    # keep one tet of the extra point that sits on a boundary face of the cube
    bface = sorted_rows(boundary_faces(kept)[0])
    on_face = [i for i in fin if any(tuple(sorted(set(t_all[i]) - {j})) in bface for j in t_all[i])]
    assert on_face
    with_fin = np.vstack([kept, t_all[on_face[:1]]])
    assert closed_manifold(with_fin, len(p)) == (True, 2)
    stats = MendStats()
    mended = mend_boundary(p, t_all, with_fin, f, size, stats=stats)
    assert stats.removed == 1
    assert sorted_rows(mended) == sorted_rows(kept)


def test_a_good_boundary_is_left_alone():
    p, t_all, kept, f = cube_mesh()
    stats = MendStats()
    out = mend_boundary(p, t_all, kept, f, size, stats=stats)
    assert out is kept
    assert stats.rounds == 0 and stats.worst_before < 1e-9


def test_collapse_removes_a_twin_next_to_a_corner():
    # a vertex on the cube edge y = z = 1, 0.05 h from the corner (1, 1, 1)
    twin = np.array([[1.0 - 0.05 * H, 1.0, 1.0]])
    p, t_all, kept, f = cube_mesh(extra=twin)
    n = len(p)
    assert closed_manifold(kept, n) == (True, 2)
    corner = np.argmin(np.linalg.norm(p - 1.0, axis=1))
    rank = np.zeros(n, dtype=np.int64)
    bverts = np.unique(boundary_faces(kept)[0])
    on = np.abs(np.abs(p[bverts]) - 1.0) < 1e-9
    rank[bverts] = on.sum(axis=1)
    assert rank[corner] == 3 and rank[n - 1] == 2
    stats = CollapseStats()
    q, t, old = collapse_pinned_edges(p, kept, rank, f, size, stats=stats)
    assert stats.collapsed >= 1
    assert n - 1 not in old and corner in old
    assert np.allclose(q, p[old])
    assert closed_manifold(t, len(q)) == (True, 2)
    assert (signed_volumes6(q, t) > 0).all()
    # the volume of the cube is kept: the collapse moved a vertex along the edge only
    assert abs(signed_volumes6(q, t).sum() / 6 - 8.0) < 1e-9


def test_link_condition_implies_the_boundary_topology_is_kept():
    rng = np.random.default_rng(5)
    p = rng.random((120, 3))
    t = delaunay(p)
    n = len(p)
    faces = boundary_faces(t)[0]
    edges = np.unique(np.sort(t[:, [0, 1, 0, 2, 0, 3, 1, 2, 1, 3, 2, 3]].reshape(-1, 2)), axis=0)
    passed = refused = 0
    for g, s in edges[:400].tolist():
        sg = np.flatnonzero((t == g).any(axis=1))
        ss = np.flatnonzero((t == s).any(axis=1))
        fg = faces[(faces == g).any(axis=1)]
        fs = faces[(faces == s).any(axis=1)]
        ok = _link_condition(g, s, t[sg], t[ss], fg, fs)
        keep = ~((t == g).any(axis=1) & (t == s).any(axis=1))
        after = np.where(t[keep] == g, s, t[keep])
        if ok:
            passed += 1
            # a link-preserving collapse keeps a closed 2-manifold boundary of Euler 2
            assert closed_manifold(after, n) == (True, 2)
        else:
            refused += 1
    assert passed > 50 and refused > 0


def test_collapse_of_twins_on_one_edge_goes_the_other_way_when_the_first_inverts():
    # two vertices of one cube edge, a fraction of h apart: both rank 2, so either may go; where
    # taking the first into the second would invert a tet, the second goes into the first
    rng = np.random.default_rng(0)
    reversed_runs = 0
    for _ in range(30):
        x, d = rng.uniform(-0.8, 0.8), rng.uniform(0.03, 0.2) * H
        p, _, kept, f = cube_mesh(extra=np.array([[x, 1.0, 1.0], [x + d, 1.0, 1.0]]))
        n = len(p)
        rank = np.zeros(n, dtype=np.int64)
        bverts = np.unique(boundary_faces(kept)[0])
        rank[bverts] = (np.abs(np.abs(p[bverts]) - 1.0) < 1e-9).sum(axis=1)
        stats = CollapseStats()
        q, t, old = collapse_pinned_edges(p, kept, rank, f, size, stats=stats)
        assert closed_manifold(t, len(q)) == (True, 2)
        assert (signed_volumes6(q, t) > 0).all()
        assert abs(signed_volumes6(q, t).sum() / 6 - 8.0) < 1e-9
        assert stats.collapsed >= 1
        if stats.reversed:
            reversed_runs += 1
            assert stats.refused_volume == 0
            # a twin went: the two are no longer both there
            assert not (n - 2 in old and n - 1 in old)
    assert reversed_runs >= 2


def test_the_local_surface_check_agrees_with_the_whole_mesh_one():
    """mend's toggles are judged from the tets around them (_surface_change): on a random walk
    of 400 toggles of one to four tets near the boundary, its verdict and Euler change equal
    those of the whole-mesh check (_boundary_euler), accepted and refused toggles alike."""
    from meshing.delaunay import tet_neighbors
    from meshing.mend import _boundary_euler, _surface_change, _vertex_tets

    p, t_all, kept, _ = cube_mesh()
    n = len(p)
    nb = tet_neighbors(t_all)
    star = _vertex_tets(t_all, n)
    rows = {r: i for i, r in enumerate(map(tuple, np.sort(t_all, axis=1).tolist()))}
    inmesh = np.zeros(len(t_all), dtype=bool)
    inmesh[[rows[r] for r in map(tuple, np.sort(kept, axis=1).tolist())]] = True
    euler0, ok0 = _boundary_euler(t_all[inmesh], n)
    assert ok0
    rng = np.random.default_rng(11)
    verdicts = {True: 0, False: 0}
    for _ in range(400):
        # a tet on the boundary (either side) and up to three of its neighbours
        bt = np.flatnonzero(inmesh & (np.where(nb >= 0, ~inmesh[np.maximum(nb, 0)], True)).any(1))
        seed = int(rng.choice(bt))
        if rng.random() < 0.5:
            across = nb[seed][nb[seed] >= 0]
            across = across[~inmesh[across]]
            seed = int(rng.choice(across)) if len(across) else seed
        ring = nb[seed][nb[seed] >= 0]
        group = np.unique(np.concatenate([[seed], rng.permutation(ring)[: rng.integers(0, 4)]]))
        adding = not inmesh[seed]
        trial = inmesh.copy()
        trial[group] = adding
        d_local, ok_local = _surface_change(t_all, nb, star, inmesh, trial, group)
        euler, ok = _boundary_euler(t_all[trial], n)
        assert ok_local == ok
        if ok:
            assert d_local == euler - euler0
        verdicts[ok and euler == euler0] += 1
        if ok and euler == euler0:
            inmesh = trial  # walk on, so later toggles meet other shapes
    assert verdicts[True] > 50 and verdicts[False] > 50, verdicts
