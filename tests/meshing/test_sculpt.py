"""Sculpting rules I-V on hand-built cases and on a lattice."""

import numpy as np

from meshing.delaunay import (
    boundary_face_mask,
    delaunay,
    oriented_boundary_faces,
    signed_volumes6,
)
from meshing.organize import ScaledSize
from meshing.sculpt import SculptStats, dihedral_extremes, enters_tet, sculpt
from meshing.sizing import SizingField


class HalfSpace:
    """u = z: the domain z < 0 (a real implicit function, distance-exact)."""

    def __call__(self, x):
        return x[:, 2].copy()

    def eval(self, x):
        g = np.zeros_like(x)
        g[:, 2] = 1.0
        return x[:, 2].copy(), g


class Balls:
    """Union of balls: u = min_i |x - c_i| - r_i."""

    def __init__(self, centres, radii):
        self.c = np.asarray(centres, float)
        self.r = np.asarray(radii, float)

    def eval(self, x):
        d = x[:, None, :] - self.c[None]
        dist = np.sqrt((d**2).sum(-1))
        vals = dist - self.r[None]
        k = vals.argmin(axis=1)
        i = np.arange(len(x))
        g = d[i, k] / np.maximum(dist[i, k], 1e-300)[:, None]
        g[dist[i, k] == 0.0] = [0.0, 0.0, 1.0]  # as the sphere primitive: e3 at the centre
        return vals[i, k], g

    def __call__(self, x):
        return self.eval(x)[0]


def unit_size(x):
    return np.ones(len(x))


def run(points, tets, f, eps_hat=0.1):
    uv, gv = f.eval(points)
    stats = SculptStats()
    kept = sculpt(points, tets, f, unit_size, eps_hat, uv, gv, unit_size(points), stats)
    return kept, stats


def oriented(p, t):
    t = np.array(t)
    if signed_volumes6(p, t[None])[0] < 0:
        t = t[[1, 0, 2, 3]]
    return t[None]


CORNER = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])


def test_rule_I_removes_outside_centroids():
    rng = np.random.default_rng(1)
    p = rng.random((400, 3)) - 0.5
    t = delaunay(p)
    kept, stats = run(p, t, HalfSpace())
    c = p[kept].mean(axis=1)
    assert (c[:, 2] <= 0).all()
    assert stats.outside == int((p[t].mean(axis=1)[:, 2] > 0).sum())


def test_rule_II_removes_a_bridge_and_keeps_a_solid_tet():
    t = oriented(CORNER, [0, 1, 2, 3])
    centre = CORNER.mean(axis=0)
    beads = Balls(np.vstack([CORNER, centre]), [0.3, 0.3, 0.3, 0.3, 0.1])
    kept, stats = run(CORNER, t, beads)
    assert len(kept) == 0 and stats.bridge == 1
    solid = Balls([centre], [5.0])
    kept, stats = run(CORNER, t, solid)
    assert len(kept) == 1 and stats.bridge == 0


def test_rule_III_removes_a_shallow_tet():
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0.3, 0.3, -0.2]])
    kept, stats = run(p, oriented(p, [0, 1, 2, 3]), HalfSpace())
    assert len(kept) == 0 and stats.shallow == 1
    deep = p.copy()
    deep[:, 2] -= 0.5
    kept, stats = run(deep, oriented(deep, [0, 1, 2, 3]), HalfSpace())
    assert len(kept) == 1


def test_rule_V_removes_a_flat_tet_near_the_boundary():
    d = 0.01
    p = np.array([[0, 0, -0.15 - d], [1, 1, -0.15 - d], [1, 0, -0.15 + d], [0, 1, -0.15 + d]])
    t = oriented(p, [0, 1, 2, 3])
    dmin, dmax = dihedral_extremes(p, t)
    assert dmin[0] < 10 or dmax[0] > 170
    kept, stats = run(p, t, HalfSpace())
    assert len(kept) == 0 and stats.flat == 1 and stats.shallow == 0
    # the same sliver deep inside stays (rule V needs u > -0.25 M f somewhere)
    q = p.copy()
    q[:, 2] -= 0.5
    kept, stats = run(q, oriented(q, [0, 1, 2, 3]), HalfSpace())
    assert len(kept) == 1


def test_enters_tet():
    t = oriented(CORNER, [0, 1, 2, 3])
    direction = np.tile([1.0, 1.0, 1.0], (4, 1)) / np.sqrt(3)
    e = enters_tet(CORNER, t, direction)
    # from the corner at the origin the diagonal direction enters the tet
    local0 = list(t[0]).index(0)
    assert e[0, local0]
    # from vertex (1,0,0) the same direction leaves it
    local1 = list(t[0]).index(1)
    assert not e[0, local1]


def test_pocket_test_guards_a_deep_interior_vertex():
    # A closed star of 8 tets around the deep vertex p (an octahedron whose top vertex is
    # tilted): the four upper tets are shallow, but p's outward normal (up) enters only the
    # one over (-x, -y). Removing any other first would expose p under a tet: a pocket. So
    # the first pass removes that one tet, and only then (p now on the boundary) the rest.
    z0 = -0.12
    p = np.array(
        [
            [0.0, 0.0, z0],
            [0.03, 0.045, z0 + 0.1],
            [0.3, 0, z0],
            [0, 0.3, z0],
            [-0.3, 0, z0],
            [0, -0.3, z0],
            [0.0, 0.0, z0 - 0.3],
        ]
    )
    ring = [2, 3, 4, 5]
    t = np.concatenate(
        [oriented(p, [0, pole, ring[i], ring[(i + 1) % 4]]) for pole in (1, 6) for i in range(4)]
    )
    kept, stats = run(p, t, HalfSpace())
    assert stats.shallow == 4 and stats.bridge == 0
    assert stats.passes == 3
    assert len(kept) == 4 and (kept == 6).any(axis=1).all()


def test_lattice_in_a_ball_gives_a_closed_manifold():
    h = 0.25
    ax = np.arange(-1.5, 1.5 + 1e-9, h)
    g = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    p = np.vstack([g, g + h / 2])
    ball = Balls([[0.0, 0.0, 0.0]], [1.0])
    p = p[ball(p) < 0.1]
    t = delaunay(p)

    def size(x):
        return np.full(len(x), 1.2 * h)

    uv, gv = ball.eval(p)
    kept = sculpt(p, t, ball, size, 0.1, uv, gv, size(p))
    isb = boundary_face_mask(kept, len(p))
    faces, _ = oriented_boundary_faces(kept, isb)
    # every boundary edge in exactly two faces
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    _, counts = np.unique(e[:, 0] * len(p) + e[:, 1], return_counts=True)
    assert (counts == 2).all()
    # an unorganized lattice: the sculpted body lies between the balls of radius 1 - h and 1.1
    vol = signed_volumes6(p, kept).sum() / 6
    assert 4 / 3 * np.pi * (1 - h) ** 3 < vol < 4 / 3 * np.pi * 1.1**3


def test_uniform_size_shortcut_keeps_the_same_tets():
    # organize's ScaledSize tells sculpting that the target is one constant, so the edge
    # midpoints are never built or evaluated; the kept tets must be those of the plain call
    h = 0.2
    rng = np.random.default_rng(4)
    p = rng.uniform(-1.3, 1.3, (3000, 3))
    t, nbr = delaunay(p, neighbors=True)
    ball = Balls([[0.0, 0.0, 0.0]], [1.0])
    uv, gv = ball.eval(p)
    scaled = ScaledSize(SizingField(h), 1.2)
    assert scaled.constant is not None and (scaled(p) == scaled.constant).all()

    def plain(x):
        return 1.2 * SizingField(h)(x)

    kept = sculpt(p, t, ball, scaled, 0.1, uv, gv, scaled(p), neighbors=nbr)
    ref = sculpt(p, t, ball, plain, 0.1, uv, gv, plain(p), neighbors=nbr)
    assert len(kept) > 1000 and np.array_equal(kept, ref)
    # a field that lowers h somewhere: no constant
    assert ScaledSize(SizingField(h, [(ball, 0.1, 0.3)]), 1.2).constant is None


def test_repair_manifold_splits_pieces_touching_at_an_edge_or_a_vertex():
    from meshing.quality import boundary_faces, surface_check
    from meshing.sculpt import repair_manifold

    # two tets sharing only the edge 0-1 (the second one smaller)
    p = np.array(
        [[0, 0, 0], [0, 0, 1], [1, 0, 0], [0, 1, 0], [-0.5, -0.5, 0.0], [-0.4, -0.6, 0.2]], float
    )
    t = np.concatenate([oriented(p, [0, 1, 2, 3]), oriented(p, [0, 1, 4, 5])])
    assert not surface_check(boundary_faces(t)[0], len(p))["manifold"]
    kept = repair_manifold(p, t)
    np.testing.assert_array_equal(kept, t[:1])
    # two tets sharing only vertex 0
    q = np.array(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, -0.5]], float
    )
    t = np.concatenate([oriented(q, [0, 1, 2, 3]), oriented(q, [0, 4, 5, 6])])
    kept = repair_manifold(q, t)
    np.testing.assert_array_equal(kept, t[:1])
    assert surface_check(boundary_faces(kept)[0], len(q))["manifold"]
