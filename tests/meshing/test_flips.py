"""Edge removal: rings closed, the best triangulation found, the boundary and volume kept."""

import numpy as np
import pytest

from meshing.delaunay import delaunay, signed_volumes6
from meshing.flips import (
    FlipStats,
    best_triangulation,
    edge_ring,
    peel_slivers,
    remove_edges,
    tet_quality,
)
from meshing.quality import boundary_faces


def ring_mesh(m, height=1.0, radius=1.0, jitter=0.0, seed=0):
    """``m`` tets around the edge from (0, 0, -height) to (0, 0, height)."""
    rng = np.random.default_rng(seed)
    ang = 2 * np.pi * np.arange(m) / m + rng.uniform(-jitter, jitter, m)
    ring = np.column_stack([radius * np.cos(ang), radius * np.sin(ang), np.zeros(m)])
    points = np.vstack([[0.0, 0.0, -height], [0.0, 0.0, height], ring])
    tets = np.array([[0, 1, 2 + i, 2 + (i + 1) % m] for i in range(m)])
    return points, tets


def faces_set(tets):
    return {tuple(sorted(f)) for f in boundary_faces(tets)[0].tolist()}


def test_edge_ring_orders_the_polygon_around_the_edge():
    points, tets = ring_mesh(5)
    assert (signed_volumes6(points, tets) > 0).all()
    ring = edge_ring(0, 1, tets[np.random.default_rng(1).permutation(5)])
    # counter-clockwise seen from q = (0, 0, 1), starting anywhere
    start = ring.index(2)
    assert ring[start:] + ring[:start] == [2, 3, 4, 5, 6]
    assert edge_ring(0, 1, tets[:4]) is None  # an open ring (a boundary edge)


def test_three_two_flip_of_a_long_edge():
    # three flat tets around a long edge: the 3-2 flip gives two good tets
    points, tets = ring_mesh(3, height=3.0)
    before = tet_quality(points, tets).min()
    stats = FlipStats()
    out = remove_edges(points, tets, floor=30.0, stats=stats)
    assert stats.removed == 1 and len(out) == 2
    assert (signed_volumes6(points, out) > 0).all()
    assert tet_quality(points, out).min() > before
    assert faces_set(out) == faces_set(tets)
    assert np.isclose(signed_volumes6(points, out).sum(), signed_volumes6(points, tets).sum())


def testbest_triangulation_is_optimal_on_a_hexagon():
    points, tets = ring_mesh(6, height=0.3, jitter=0.2, seed=3)
    ring = edge_ring(0, 1, tets)
    score, tris = best_triangulation(points, 0, 1, ring)
    assert len(tris) == 4
    # brute force over the 14 triangulations of the hexagon (fans and zigzags alike)
    m = len(ring)

    def triangulations(i, k):
        if k - i < 2:
            return [[]]
        out = []
        for j in range(i + 1, k):
            for a in triangulations(i, j):
                for b in triangulations(j, k):
                    out.append(a + b + [(ring[i], ring[j], ring[k])])
        return out

    best = -np.inf
    all_t = triangulations(0, m - 1)
    assert len(all_t) == 14
    for tri in all_t:
        new = np.array([[i, k, j, 0] for i, j, k in tri] + [[i, j, k, 1] for i, j, k in tri])
        if (signed_volumes6(points, new) <= 0).any():
            continue
        best = max(best, tet_quality(points, new).min())
    assert np.isclose(score, best)


def test_remove_edges_keeps_a_delaunay_mesh_valid_and_its_boundary():
    rng = np.random.default_rng(7)
    points = rng.random((400, 3))
    tets = delaunay(points)
    stats = FlipStats()
    out = remove_edges(points, tets, floor=20.0, stats=stats)
    assert stats.removed > 0
    assert (signed_volumes6(points, out) > 0).all()
    assert faces_set(out) == faces_set(tets)
    assert np.isclose(signed_volumes6(points, out).sum(), signed_volumes6(points, tets).sum())
    # every removal raised the worst tet around its edge: the worst tet is no worse
    assert tet_quality(points, out).min() >= tet_quality(points, tets).min()


def test_remove_edges_with_a_max_dihedral_does_not_trade_a_small_angle_for_a_large_one():
    from meshing.sculpt import dihedral_extremes

    rng = np.random.default_rng(7)
    points = rng.random((400, 3))
    tets = delaunay(points)

    def added_and_removed(out):
        a, b = {tuple(sorted(t)) for t in out}, {tuple(sorted(t)) for t in tets}
        new = np.array([t for t in out if tuple(sorted(t)) not in b])
        gone = np.array([t for t in tets if tuple(sorted(t)) not in a])
        return dihedral_extremes(points, new)[1].max(), dihedral_extremes(points, gone)[1].max()

    free = remove_edges(points, tets, floor=30.0)
    new_max, _ = added_and_removed(free)
    assert new_max > 150.0  # unconstrained, some removal makes an angle above 150
    stats = FlipStats()
    held = remove_edges(points, tets, floor=30.0, max_dihedral=150.0, stats=stats)
    assert stats.removed > 0
    new_max, gone_max = added_and_removed(held)
    assert new_max <= max(150.0, gone_max)
    assert (signed_volumes6(points, held) > 0).all() and faces_set(held) == faces_set(tets)


def valley_with_filler():
    """Two tets under a valley along the edge a-c, and the flat tet that fills the valley."""
    a, c = [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]
    b, d = [0.0, -1.0, 0.05], [0.0, 1.0, 0.05]
    points = np.array([a, b, c, d, [0.0, 0.0, -1.0]])
    tets = np.array([[0, 1, 2, 4], [0, 2, 3, 4], [0, 1, 2, 3]])
    v = signed_volumes6(points, tets)
    tets[v < 0] = tets[v < 0][:, [1, 0, 2, 3]]
    return points, tets


def test_peel_takes_out_a_flat_filler_of_surface_points():
    points, tets = valley_with_filler()
    assert tet_quality(points, tets[2:]).min() < 5
    stats = FlipStats()
    out = peel_slivers(points, tets, 15.0, np.ones(len(points), dtype=bool), stats=stats)
    assert stats.peeled == 1
    assert {tuple(sorted(t)) for t in out.tolist()} == {(0, 1, 2, 4), (0, 2, 3, 4)}
    # a tet with a vertex off the boundary is no surface sliver: it stays
    off = np.array([True, False, True, True, True])
    assert len(peel_slivers(points, tets, 15.0, off)) == 3
    # nor is one with a single boundary face
    assert len(peel_slivers(points, tets[[0, 2]], 15.0, np.ones(5, dtype=bool))) == 2


def test_edge_removal_repairs_the_filler_first():
    points, tets = valley_with_filler()
    out = remove_edges(points, tets, 15.0)
    # the 3-2 flip of the valley edge a-c: two tets through the ridge b-d
    assert len(out) == 2 and all({1, 3, 4} <= set(t) for t in out.tolist())
    assert faces_set(out) == faces_set(tets)


def test_peel_leaves_a_cap_on_a_crease():
    """A thin cap over the convex edge a-b of the body y <= 0, z <= 0: its boundary faces lie on
    the planes z = 0 and y = 0 and meet at the crease. Removing it would put the interior
    faces p-q-a and p-q-b on the surface and cut the crease off by about 0.07 (the distance
    from the crease's midpoint to them), so it stays unless that cut is allowed."""
    a, b = [-1.0, 0.0, 0.0], [1.0, 0.0, 0.0]
    p, q, w = [0.0, -0.1, 0.0], [0.0, 0.0, -0.1], [0.0, -1.0, -1.0]
    points = np.array([a, b, p, q, w])
    tets = np.array([[0, 1, 2, 3], [0, 2, 3, 4], [1, 2, 3, 4]])
    v = signed_volumes6(points, tets)
    tets[v < 0] = tets[v < 0][:, [1, 0, 2, 3]]
    assert tet_quality(points, tets[:1])[0] < 15
    # w counts as inside: the cap is the one candidate
    everywhere = np.array([True, True, True, True, False])
    stats = FlipStats()
    assert len(peel_slivers(points, tets, 15.0, everywhere, stats=stats)) == 3
    assert stats.peeled == 0 and stats.kept_sharp == 1
    # the crease's midpoint (the origin) is 0.01 / |(0.01, 0.1, 0.1)| from the plane p-q-a
    assert stats.sharp_cut_max == pytest.approx(0.01 / np.sqrt(0.0201))
    assert len(peel_slivers(points, tets, 15.0, everywhere, sharp_cut=0.07)) == 3
    # a deeper cut allowed, or no guard: the cap goes
    for kw in ({"sharp_cut": 0.0706}, {"sharp_angle": None}):
        out = peel_slivers(points, tets, 15.0, everywhere, **kw)
        assert (0, 1, 2, 3) not in {tuple(sorted(t)) for t in out.tolist()}
