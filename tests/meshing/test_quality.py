"""Quality measures, boundary topology and the referee functions of meshing/quality.py."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial import ConvexHull, Delaunay

from meshing import quality as q

REGULAR = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=float)
CORNER = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
ONE = np.array([[0, 1, 2, 3]])


def oriented(points, tets):
    """Swap two vertices of every negative tet."""
    tets = tets.copy()
    neg = q.tet_volumes(points, tets) < 0
    tets[neg, 0], tets[neg, 1] = tets[neg, 1].copy(), tets[neg, 0].copy()
    return tets


def cube_delaunay(n=5, seed=0):
    """Delaunay of a jittered n^3 grid of [0,1]^3: coordinates strictly inside move, so points
    on sides stay on their sides and points on cube edges stay on their edges."""
    rng = np.random.default_rng(seed)
    g = np.linspace(0.0, 1.0, n)
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
    inner = (p > 1e-9) & (p < 1 - 1e-9)
    p = p + inner * rng.uniform(-0.2, 0.2, p.shape) / (n - 1)
    return p, oriented(p, Delaunay(p).simplices.astype(np.int64))


def kuhn_grid(n):
    """Freudenthal split of an n^3 cell grid of [0,n]^3 into 6 tets per cell.

    returns points, tets, cell index (m, 3) of every tet
    """
    g = np.arange(n + 1, dtype=float)
    p = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)

    def vid(i, j, k):
        return (i * (n + 1) + j) * (n + 1) + k

    cells = np.stack(np.meshgrid(*(np.arange(n),) * 3, indexing="ij"), axis=-1).reshape(-1, 3)
    tets, where = [], []
    for perm in ([0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]):
        c = cells.copy()
        verts = [vid(*c.T)]
        for axis in perm:
            c[:, axis] += 1
            verts.append(vid(*c.T))
        tets.append(np.stack(verts, axis=1))
        where.append(cells)
    t = np.concatenate(tets)
    return p, oriented(p, t), np.concatenate(where)


class Sphere:
    def __init__(self, r=1.0):
        self.r = r

    def eval(self, x):
        d = np.linalg.norm(x, axis=1)
        return d - self.r, x / np.maximum(d, 1e-300)[:, None]


class Box:
    """[lo, hi]^3 as max of the six half-spaces."""

    def __init__(self, lo=0.0, hi=1.0):
        self.c, self.a = 0.5 * (lo + hi), 0.5 * (hi - lo)

    def eval(self, x):
        y = x - self.c
        k = np.argmax(np.abs(y), axis=1)
        i = np.arange(len(x))
        g = np.zeros_like(x)
        g[i, k] = np.sign(y[i, k])
        return np.abs(y[i, k]) - self.a, g


def sphere_surface(n, r=1.0):
    """Convex hull of n Fibonacci points on the sphere, faces oriented outward."""
    i = np.arange(n) + 0.5
    z = 1 - 2 * i / n
    phi = math.pi * (1 + 5**0.5) * i
    s = np.sqrt(1 - z * z)
    p = r * np.stack([s * np.cos(phi), s * np.sin(phi), z], axis=1)
    f = ConvexHull(p).simplices.astype(np.int64)
    nrm = q.face_normals(p, f)
    flip = np.einsum("ij,ij->i", nrm, p[f].mean(axis=1)) < 0
    f[flip] = f[flip][:, [0, 2, 1]]
    return p, f


# --- per-tet measures -------------------------------------------------------------------------


def test_regular_tet():
    t = oriented(REGULAR, ONE)
    np.testing.assert_allclose(
        q.dihedral_angles(REGULAR, t), math.degrees(math.acos(1 / 3)), atol=1e-12, rtol=0
    )
    np.testing.assert_allclose(q.dihedral_angles(REGULAR, t), 70.52877936550931, atol=1e-10)
    np.testing.assert_allclose(q.radius_ratio(REGULAR, t), 1.0, atol=1e-14, rtol=0)
    np.testing.assert_allclose(q.volume_length(REGULAR, t), 1.0, atol=1e-14, rtol=0)
    np.testing.assert_allclose(q.radius_edge_ratio(REGULAR, t), math.sqrt(6) / 4, atol=1e-14)
    np.testing.assert_allclose(q.tet_volumes(REGULAR, t), 8 / 3, atol=1e-14, rtol=0)


def test_right_corner_tet():
    dih = q.dihedral_angles(CORNER, ONE)[0]
    # the three edges at the right corner meet perpendicular faces; the three far edges all
    # see the slanted face at acos(1/sqrt(3)) against a coordinate plane
    np.testing.assert_allclose(dih[:3], 90.0, atol=1e-12, rtol=0)
    np.testing.assert_allclose(dih[3:], math.degrees(math.acos(1 / math.sqrt(3))), atol=1e-12)
    np.testing.assert_allclose(q.radius_ratio(CORNER, ONE), math.sqrt(3) - 1, atol=1e-14)
    np.testing.assert_allclose(q.tet_volumes(CORNER, ONE), 1 / 6, atol=1e-15, rtol=0)


def test_invariance_and_sign():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(4, 3))
    t = oriented(p, ONE)
    rot, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    p2 = 3.7 * p @ rot.T + np.array([5.0, -2.0, 1.0])
    t2 = oriented(p2, ONE)
    np.testing.assert_allclose(
        np.sort(q.dihedral_angles(p2, t2)), np.sort(q.dihedral_angles(p, t)), atol=1e-9, rtol=0
    )
    np.testing.assert_allclose(q.radius_ratio(p2, t2), q.radius_ratio(p, t), atol=1e-12, rtol=0)
    # inverted: volume and volume-length change sign, angles and radius ratio do not
    bad = t[:, [1, 0, 2, 3]]
    assert q.tet_volumes(p, bad)[0] < 0 and q.volume_length(p, bad)[0] < 0
    np.testing.assert_allclose(q.radius_ratio(p, bad), q.radius_ratio(p, t), atol=1e-14)


def test_dihedral_sums_match_face_normals():
    """Cross-check against outward face normals: angle = 180 - angle(n_a, n_b)."""
    p, t = cube_delaunay(4, seed=3)
    dih = q.dihedral_angles(p, t)
    fa = p[t[:, q.FACES]]  # (m, 4, 3, 3)
    n = np.cross(fa[:, :, 1] - fa[:, :, 0], fa[:, :, 2] - fa[:, :, 0])
    n /= np.linalg.norm(n, axis=2, keepdims=True)
    opp = np.array([[2, 3], [1, 3], [1, 2], [0, 3], [0, 2], [0, 1]])
    ref = 180.0 - np.degrees(
        np.arccos(np.clip(np.einsum("mek,mek->me", n[:, opp[:, 0]], n[:, opp[:, 1]]), -1, 1))
    )
    np.testing.assert_allclose(dih, ref, atol=1e-6, rtol=0)


@pytest.mark.parametrize("eps", [1e-2, 1e-4, 1e-7])
def test_sliver(eps):
    p = np.array([[0, 0, 0], [1, 1, 0], [1, 0, eps], [0, 1, eps]], dtype=float)
    t = oriented(p, ONE)
    dih = q.dihedral_angles(p, t)[0]
    assert dih.min() < 200 * eps and dih.max() > 180 - 200 * eps
    rr = q.radius_ratio(p, t)[0]
    assert 0 < rr < 10 * eps
    assert q.volume_length(p, t)[0] < 10 * eps


def test_flat_tet_is_zero_not_nan():
    p = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    assert q.radius_ratio(p, ONE)[0] == 0.0
    assert q.radius_edge_ratio(p, ONE)[0] == np.inf
    assert np.all(np.isfinite(q.dihedral_angles(p, ONE)))


# --- topology ---------------------------------------------------------------------------------


def test_cube_delaunay_boundary_closed_outward():
    p, t = cube_delaunay(5)
    vol = q.tet_volumes(p, t)
    assert vol.min() > 0
    np.testing.assert_allclose(vol.sum(), 1.0, atol=1e-12, rtol=0)
    faces, owner = q.boundary_faces(t)
    # each boundary face is a face of its owner tet
    assert all(set(f) <= set(t[o]) for f, o in zip(faces, owner, strict=True))
    sc = q.surface_check(faces, len(p))
    assert sc["closed"] and sc["manifold"]
    assert sc["euler"] == 2 and sc["components"] == 1
    assert sc["boundary_edges"] == sc["nonmanifold_edges"] == sc["nonmanifold_vertices"] == 0
    # divergence theorem: sum of signed volumes of (origin, face) equals the volume
    a, b, c = (p[faces[:, i]] for i in range(3))
    np.testing.assert_allclose(
        np.einsum("ij,ij->i", np.cross(a, b), c).sum() / 6, 1.0, atol=1e-12, rtol=0
    )
    # and every normal points away from the cube centre along its side's axis
    nrm = q.face_normals(p, faces)
    assert np.all(np.einsum("ij,ij->i", nrm, (a + b + c) / 3 - 0.5) > 0)
    assert q.solid_euler(t) == 1


def test_cube_with_cavity():
    p, t, cell = kuhn_grid(4)
    hole = np.all((cell >= 1) & (cell <= 2), axis=1)
    t = t[~hole]
    faces, _ = q.boundary_faces(t)
    sc = q.surface_check(faces, len(p))
    assert sc["closed"] and sc["manifold"]
    assert sc["components"] == 2 and sc["euler"] == 4
    assert q.solid_euler(t) == 2
    a, b, c = (p[faces[:, i]] for i in range(3))
    np.testing.assert_allclose(
        np.einsum("ij,ij->i", np.cross(a, b), c).sum() / 6, 64 - 8, atol=1e-9, rtol=0
    )


def test_torus_like_solid():
    """A 3x3 ring of cells (the centre column removed): a solid torus, chi 0, boundary 0."""
    p, t, cell = kuhn_grid(3)
    t = t[~((cell[:, 0] == 1) & (cell[:, 1] == 1))]
    faces, _ = q.boundary_faces(t)
    sc = q.surface_check(faces, len(p))
    assert sc["closed"] and sc["manifold"] and sc["euler"] == 0 and sc["components"] == 1
    assert q.solid_euler(t) == 0


def test_open_surface_flagged():
    p, t = cube_delaunay(4)
    faces, _ = q.boundary_faces(t)
    sc = q.surface_check(faces[1:], len(p))
    assert not sc["closed"] and sc["boundary_edges"] == 3
    assert sc["euler"] == 1


def test_misoriented_face_flagged():
    p, t = cube_delaunay(4)
    faces, _ = q.boundary_faces(t)
    faces[0] = faces[0, [0, 2, 1]]
    sc = q.surface_check(faces, len(p))
    assert sc["closed"] and not sc["manifold"] and sc["misoriented_edges"] == 3


def test_nonmanifold_vertex_and_edge():
    # two tets touching at one vertex: closed, but the vertex has two fans
    p = np.concatenate([CORNER, -CORNER[1:]])
    t = oriented(p, np.array([[0, 1, 2, 3], [0, 4, 5, 6]]))
    faces, _ = q.boundary_faces(t)
    sc = q.surface_check(faces, len(p))
    assert sc["closed"] and not sc["manifold"] and sc["nonmanifold_vertices"] == 1
    assert sc["components"] == 1
    # three triangles on one edge
    f = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    sc = q.surface_check(f, 5)
    assert sc["nonmanifold_edges"] == 1 and not sc["manifold"]


def test_boundary_faces_empty():
    faces, owner = q.boundary_faces(np.zeros((0, 4), dtype=np.int64))
    assert faces.shape == (0, 3) and owner.shape == (0,)


# --- sharp edges and the referee --------------------------------------------------------------


def cube_edge_segments(p):
    """All pairs of consecutive grid points along the 12 edges of [0,1]^3."""
    on = (np.abs(p) < 1e-12) | (np.abs(p - 1) < 1e-12)
    segs = set()
    for axis in range(3):
        others = [a for a in range(3) if a != axis]
        sel = np.flatnonzero(on[:, others[0]] & on[:, others[1]])
        key = np.round(p[sel][:, others], 9)
        for k in {tuple(r) for r in key}:
            idx = sel[np.all(key == k, axis=1)]
            idx = idx[np.argsort(p[idx, axis])]
            segs |= {tuple(sorted(e)) for e in zip(idx[:-1], idx[1:], strict=True)}
    return segs


def test_sharp_edges_of_cube_are_the_cube_edges():
    n = 5
    p, t = cube_delaunay(n)
    faces, _ = q.boundary_faces(t)
    e = q.sharp_edges(p, faces)
    assert e.shape == (12 * (n - 1), 2)
    assert {tuple(r) for r in e} == cube_edge_segments(p)
    assert np.all(e[:, 0] < e[:, 1])


def cube_feature_points(step):
    s = np.arange(0.0, 1.0 + 1e-12, step)
    pts = []
    for axis in range(3):
        for u in (0.0, 1.0):
            for v in (0.0, 1.0):
                x = np.zeros((len(s), 3))
                x[:, axis] = s
                x[:, [a for a in range(3) if a != axis]] = (u, v)
                pts.append(x)
    return np.concatenate(pts)


def test_feature_recovery_cube():
    n = 6
    h = 1.0 / (n - 1)
    p, t = cube_delaunay(n)
    faces, _ = q.boundary_faces(t)
    fp = cube_feature_points(h / 20)
    r = q.feature_recovery(p, faces, fp, h)
    assert r["recovered"] == 1.0 and r["spurious_length_share"] == 0.0
    assert r["n_sharp_edges"] == 12 * (n - 1)
    np.testing.assert_allclose(r["sharp_length"], 12.0, atol=1e-12, rtol=0)
    # points moved 0.3 h off the edges, outward: none recovered, and all sharp length spurious
    # once the tolerance is below the offset
    off = fp + 0.3 * h * np.sign(fp - 0.5)
    r = q.feature_recovery(p, faces, off, h, spurious_tol=0.2)
    assert r["recovered"] == 0.0 and r["spurious_length_share"] > 0.99
    # only the four edges along x are true features: the other 8 are spurious except for the
    # 0.5 h at each of their ends that lies within 0.5 h of an x edge
    fx = fp[(np.abs(fp[:, 1] - 0.5) > 0.49) & (np.abs(fp[:, 2] - 0.5) > 0.49)]
    r = q.feature_recovery(p, faces, fx, h)
    assert r["recovered"] == 1.0
    # (sub-segments of <= 0.05 h are judged by their midpoints: +-0.025 h at each of 16 ends)
    np.testing.assert_allclose(r["spurious_length_share"], 8 * (1 - h) / 12, atol=0.01, rtol=0)


def test_feature_recovery_excuses_edges_where_the_true_surface_turns():
    """A thin hole's facets meet at sharp mesh edges; the true cylinder turns 36 degrees under
    them, so with the implicit function they are excused, not spurious; a flat strip with a
    fake crease is not excused."""
    from meshing.implicit.primitives import Box, Cylinder

    r, k, hgt = 0.12, 10, 0.3
    a = np.linspace(0.0, 2 * np.pi, k, endpoint=False)
    ring = np.stack([r * np.cos(a), r * np.sin(a)], axis=1)
    z = np.array([-hgt / 2, 0.0, hgt / 2])
    p = np.array([[x, y, zz] for zz in z for x, y in ring] + [[0, 0, -hgt / 2], [0, 0, hgt / 2]])
    faces = []
    for lvl in range(2):
        for i in range(k):
            j = (i + 1) % k
            a0, a1, b0, b1 = lvl * k + i, lvl * k + j, (lvl + 1) * k + i, (lvl + 1) * k + j
            faces += [[a0, a1, b1], [a0, b1, b0]]
    bot, top = 3 * k, 3 * k + 1
    for i in range(k):
        j = (i + 1) % k
        faces += [[bot, j, i], [top, 2 * k + i, 2 * k + j]]
    faces = np.array(faces)
    cyl = Cylinder([0, 0, 0], [0, 0, 1], r, hgt)
    t = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    rims = np.concatenate(
        [np.stack([r * np.cos(t), r * np.sin(t), np.full_like(t, zz)], axis=1) for zz in z[[0, 2]]]
    )
    h = 0.07
    plain = q.feature_recovery(p, faces, rims, h)
    assert plain["spurious_length_share"] > 0.2  # the 10 vertical edges, 0.3 long each
    judged = q.feature_recovery(p, faces, rims, h, implicit=cyl)
    assert judged["spurious_length_share"] < 0.01
    np.testing.assert_allclose(judged["excused_length"], plain["spurious_length"], rtol=1e-9)
    # a fold in a flat face of a box: the true surface does not turn, nothing is excused
    box = Box([0, 0, 0], [2, 2, 2])
    q_pts = np.array(
        [[-0.5, -0.5, 1.0], [0.5, -0.5, 1.0], [0.5, 0.5, 1.0], [-0.5, 0.5, 1.0], [0.0, 0.0, 1.3]]
    )
    fold = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]])
    res = q.feature_recovery(q_pts, fold, np.zeros((0, 3)), h, implicit=box)
    assert res["n_sharp_edges"] == 4 and res["excused_length"] == 0.0
    assert res["spurious_length_share"] == pytest.approx(1.0)


def test_feature_recovery_tolerance_is_exact():
    """A point 0.099 h from the middle of an edge counts, one at 0.101 h does not."""
    p, t = cube_delaunay(3)
    faces, _ = q.boundary_faces(t)
    h = 0.5
    a = np.array([[0.25, -0.099 * h, 0.0], [0.25, -0.101 * h, 0.0]])
    r = q.feature_recovery(p, faces, a, h)
    assert r["n_recovered"] == 1


def test_point_triangle_distance_brute_force():
    rng = np.random.default_rng(2)
    a, b, c = rng.normal(size=(3, 3))
    x = rng.normal(size=(400, 3)) * 1.5
    d = q.point_triangle_distance(x, *(np.repeat(v[None], len(x), axis=0) for v in (a, b, c)))
    s, t = np.meshgrid(np.linspace(0, 1, 201), np.linspace(0, 1, 201))
    keep = s + t <= 1
    tri = a + s[keep, None] * (b - a) + t[keep, None] * (c - a)
    brute = np.array([np.min(np.linalg.norm(tri - xi, axis=1)) for xi in x])
    assert np.all(d <= brute + 1e-12)
    np.testing.assert_allclose(d, brute, atol=1e-2, rtol=0)


def test_surface_distance_sphere_shrinks():
    sphere = Sphere(1.0)
    out = []
    for n in (300, 1200):
        p, f = sphere_surface(n)
        h = math.sqrt(4 * math.pi / n * 2)  # edge length of ~n points on the unit sphere
        d = q.surface_distance(p, f, sphere, h, n_samples=4000)
        assert d == q.surface_distance(p, f, sphere, h, n_samples=4000)  # deterministic
        assert d["n_surface_samples"] > 3000
        # chord sag of an edge of length l is about l^2 / (8 R)
        assert d["mesh_to_surface_max"] < 0.1 and d["surface_to_mesh_max"] < 0.1
        assert d["two_sided_max"] == max(d["mesh_to_surface_max"], d["surface_to_mesh_max"])
        out.append(d["two_sided_max"] * h)
    assert out[1] < 0.4 * out[0]


def test_surface_distance_sees_a_missing_cap():
    """Dropping the faces of a polar cap leaves part of the true surface far from the mesh."""
    p, f = sphere_surface(800)
    h = math.sqrt(8 * math.pi / 800)
    keep = p[f].mean(axis=1)[:, 2] < 0.8
    d_full = q.surface_distance(p, f, Sphere(), h, n_samples=4000)
    d_cut = q.surface_distance(p, f[keep], Sphere(), h, n_samples=4000)
    assert d_cut["surface_to_mesh_max"] > 3 * d_full["surface_to_mesh_max"]
    assert d_cut["surface_to_mesh_max"] * h > 0.1


# --- the report -------------------------------------------------------------------------------


def test_quality_report_cube():
    n = 6
    p, t = cube_delaunay(n)
    faces, _ = q.boundary_faces(t)
    stats = {
        "organize": {"iterations": np.int64(12), "seconds": np.float64(0.5)},
        "seed": {"box": np.array([0.0, 1.0]), "bad": float("inf"), "note": Sphere(2.0)},
    }
    r = q.quality_report(p, t, faces, Box(), h=1 / (n - 1), stats=stats, chi_target=1)
    assert r.n_tets == len(t) and r.n_vertices == len(p) and r.n_boundary_faces == len(faces)
    assert sum(r.dihedral_histogram) == 6 * len(t) and len(r.dihedral_histogram) == 180
    dih = q.dihedral_angles(p, t)
    assert r.dihedral_min_deg == dih.min() and r.dihedral_max_deg == dih.max()
    assert r.n_tets_min_dihedral_below_5 <= r.n_tets_min_dihedral_below_10
    assert r.n_tets_min_dihedral_below_10 <= r.n_tets_min_dihedral_below_15
    assert r.n_inverted_tets == 0 and abs(r.volume - 1.0) < 1e-12
    assert r.boundary_closed and r.boundary_manifold and r.boundary_euler == 2
    assert r.solid_euler == 1 and r.chi_ok is True
    assert r.proximity_max_h < 1e-12 and r.normal_share_095 == 1.0
    assert r.n_sharp_edges == 12 * (n - 1) and abs(r.sharp_edge_length - 12) < 1e-12
    assert 0.5 < r.edge_length_mean_h < 2.0
    assert r.stages["organize"] == {"iterations": 12, "seconds": 0.5}
    assert r.stages["seed"]["box"] == [0.0, 1.0] and r.stages["seed"]["bad"] is None
    assert isinstance(r.stages["seed"]["note"], str)
    back = q.QualityReport.model_validate(json.loads(r.model_dump_json()))
    assert back == r


def test_quality_report_minimal_and_empty():
    p, t = cube_delaunay(3)
    r = q.quality_report(p, t)
    assert r.proximity_max_h is None and r.length_scale == "mean_boundary_edge"
    assert r.n_boundary_faces == len(q.boundary_faces(t)[0])
    e = q.quality_report(p, np.zeros((0, 4), dtype=np.int64))
    assert e.n_tets == 0 and e.dihedral_min_deg is None and e.volume == 0.0
    json.dumps(e.model_dump())


def test_quality_report_sizing_callable():
    p, f = sphere_surface(400)
    hull = Delaunay(p).simplices.astype(np.int64)
    t = oriented(p, hull)
    r = q.quality_report(p, t, f, Sphere(), size=lambda x: np.full(len(x), 0.2))
    assert r.length_scale == "size"
    assert 0 < r.proximity_max_h < 0.2
    assert r.normal_share_090 == 1.0
    assert r.n_sharp_edges == 0


def test_surface_distance_exact_cube_and_pushed_corner():
    n = 6
    h = 1 / (n - 1)
    p, t = cube_delaunay(n)
    faces, _ = q.boundary_faces(t)
    d = q.surface_distance(p, faces, Box(), h, n_samples=4000)
    assert d["two_sided_max"] < 1e-12
    # the corner vertex pushed 0.1 inward along the diagonal is 0.1 from every side it touches
    p[np.flatnonzero(np.all(p == 1, axis=1))[0]] -= 0.1
    d = q.surface_distance(p, faces, Box(), h, n_samples=4000)
    np.testing.assert_allclose(d["mesh_to_surface_max"], 0.1 / h, atol=1e-12, rtol=0)
    # and the true corner region is left off the mesh, far above the exact cube's 1e-15
    assert d["surface_to_mesh_max"] > 0.2
