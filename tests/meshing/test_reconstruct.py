"""Data nodes: kernels against quadrature, the far-field tree against exact sums, contour
reconstructions against their contours, soup repair, point clouds, files and bad data."""

from __future__ import annotations

import json

import meshio
import mpmath
import numpy as np
import pytest
from scipy import integrate, ndimage
from scipy.spatial import ConvexHull, cKDTree

from meshing.compile import compile_domain
from meshing.errors import SpecError
from meshing.reconstruct import ContourStack, PointCloud, Section, TriangleSoup, repair_soup
from meshing.reconstruct.kernels import seg_i2, solid_angle, triangle_weight, triangle_weight_far
from meshing.reconstruct.tree import POINTS, TRIANGLES, build_tree
from meshing.spec import parse_job

RNG = np.random.default_rng(7)


# --- kernels ------------------------------------------------------------------------------------


def test_segment_integral_matches_40_digit_quadrature_in_stress_cases():
    mpmath.mp.dps = 40
    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(300):
        k1 = float(rng.normal() * rng.choice([0.1, 1.0, 10.0, 1e3]))
        k2 = float(10 ** rng.uniform(-12, 2))
        f = lambda t, k1=k1, k2=k2: 1 / ((t + mpmath.mpf(k1)) ** 2 + mpmath.mpf(k2)) ** 2
        pole = -k1
        pts = [0, pole, 1] if 0 < pole < 1 else [0, 1]
        ref = float(mpmath.quad(f, pts))
        worst = max(worst, abs(seg_i2(k1, k2) - ref) / ref)
    assert worst < 1e-10


def _unit_normal(tri):
    n = np.cross(tri[1] - tri[0], tri[2] - tri[0])
    return n / np.linalg.norm(n), 0.5 * np.linalg.norm(n)


def test_triangle_weight_closed_form_against_dblquad_and_its_gradient_against_differences():
    rng = np.random.default_rng(4)
    for _ in range(12):
        tri = rng.normal(size=(3, 3))
        n, area = _unit_normal(tri)
        x = rng.normal(size=3) * rng.choice([0.3, 1.0, 3.0])
        eps = float(rng.choice([0.02, 0.1, 0.5]))

        def w(t, s, x=x, tri=tri, eps=eps):
            y = tri[0] + s * (tri[1] - tri[0]) + t * (tri[2] - tri[0])
            return 1.0 / (np.sum((x - y) ** 2) + eps**2) ** 2

        ref = 2 * area * integrate.dblquad(w, 0, 1, 0, lambda s: 1 - s, epsabs=0, epsrel=1e-11)[0]
        g = np.zeros(3)
        val = triangle_weight(x, tri[0], tri[1], tri[2], n, eps, g, True)
        assert val == pytest.approx(ref, rel=1e-9)
        step = 1e-4 * eps
        fd = [
            (
                triangle_weight(x + step * e, *tri, n, eps, np.zeros(3), False)
                - triangle_weight(x - step * e, *tri, n, eps, np.zeros(3), False)
            )
            / (2 * step)
            for e in np.eye(3)
        ]
        assert np.allclose(g, fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())
        # the Dunavant rule of far triangles agrees at three diameters
        c = tri.mean(axis=0)
        diam = max(np.linalg.norm(tri[i] - tri[(i + 1) % 3]) for i in range(3))
        far = c + 3.0 * diam * (x - c) / np.linalg.norm(x - c)
        exact = triangle_weight(far, *tri, n, eps, np.zeros(3), False)
        quad = triangle_weight_far(far, *tri, area, eps, np.zeros(3), False)
        assert quad == pytest.approx(exact, rel=1e-4)


def test_solid_angles_of_a_closed_tetrahedron_give_winding_one_inside_zero_outside():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    faces = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]  # outward
    inside, outside = v.mean(axis=0), np.array([2.0, 2.0, 2.0])
    w_in = sum(solid_angle(inside, *v[f]) for f in faces) / (4 * np.pi)
    w_out = sum(solid_angle(outside, *v[f]) for f in faces) / (4 * np.pi)
    assert w_in == pytest.approx(1.0, abs=1e-12)
    assert w_out == pytest.approx(0.0, abs=1e-12)


# --- the tree -----------------------------------------------------------------------------------


def sphere_soup(n=1500, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1)[:, None]
    f = ConvexHull(p).simplices.copy()
    geo = p[f]
    out = np.einsum("ij,ij->i", np.cross(geo[:, 1] - geo[:, 0], geo[:, 2] - geo[:, 0]), geo[:, 0])
    f[out < 0] = f[out < 0][:, [0, 2, 1]]
    return p, f


def _tree_of(p, f):
    geo = p[f]
    cr = np.cross(geo[:, 1] - geo[:, 0], geo[:, 2] - geo[:, 0])
    area = 0.5 * np.linalg.norm(cr, axis=1)
    return build_tree(TRIANGLES, geo, cr / (2 * area[:, None]), area)


def test_far_field_tree_matches_the_exact_sum_near_the_surface():
    p, f = sphere_soup()
    tree = _tree_of(p, f)
    x = RNG.normal(size=(1500, 3))
    x *= (1 + RNG.uniform(-0.1, 0.1, len(x)))[:, None] / np.linalg.norm(x, axis=1)[:, None]
    eps = 0.05
    n0, d0, _, _ = tree.mls(x, eps, theta=0.0, grad=False)
    n1, d1, gn, gd = tree.mls(x, eps)
    assert np.max(np.abs(n1 / d1 - n0 / d0)) < 1e-3  # measured 3e-4 at theta = 0.5
    # analytic gradient of the tree's own approximant
    step = 1e-6
    u = lambda y: np.divide(*tree.mls(y, eps, grad=False)[:2])
    fd = np.stack(
        [(u(x[:40] + step * e) - u(x[:40] - step * e)) / (2 * step) for e in np.eye(3)], 1
    )
    g = (gn[:40] - (n1 / d1)[:40, None] * gd[:40]) / d1[:40, None]
    assert np.allclose(g, fd, atol=1e-5)


def test_far_field_expansion_error_falls_with_distance_like_theta_cubed():
    pts = RNG.normal(size=(60, 3)) * 0.1
    nrm = RNG.normal(size=(60, 3))
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    tree = build_tree(POINTS, pts[:, None, :], nrm, RNG.uniform(0.5, 1, 60), leaf_size=100)
    direction = np.array([[1.0, 2.0, 3.0]]) / np.sqrt(14)
    errs = []
    for r in (4.0, 8.0, 16.0):
        x = tree.cent[0] + r * direction
        exact = tree.mls(x, 0.01, theta=0.0, grad=False)[0][0]
        approx = tree.mls(x, 0.01, theta=100.0, grad=False)[0][0]
        errs.append(abs(approx / exact - 1))
    assert errs[1] < errs[0] / 6 and errs[2] < errs[1] / 6


def test_winding_numbers_from_the_tree():
    p, f = sphere_soup()
    tree = _tree_of(p, f)
    x = RNG.uniform(-1.5, 1.5, (2000, 3))
    r = np.linalg.norm(x, axis=1)
    keep = np.abs(r - 1) > 0.05
    w = tree.winding(x[keep])
    assert np.all(np.abs(w - (r[keep] < 1)) < 0.1)


# --- contours in 2-D ----------------------------------------------------------------------------


def zero_level(field, lo, hi, n=400):
    """Points of ``{u = 0}`` on grid edges, refined by Newton steps; and the sign grid."""
    xs, ys = np.linspace(lo, hi, n), np.linspace(lo, hi, n)
    grid = np.stack(np.meshgrid(xs, ys, indexing="ij"), axis=-1)
    u = field.value(grid.reshape(-1, 2)).reshape(n, n)
    found = []
    for a, b, ua, ub in (
        (grid[:-1], grid[1:], u[:-1], u[1:]),
        (grid[:, :-1], grid[:, 1:], u[:, :-1], u[:, 1:]),
    ):
        cross = ua * ub < 0
        t = ua[cross] / (ua[cross] - ub[cross])
        found.append(a[cross] + t[:, None] * (b[cross] - a[cross]))
    z = np.concatenate(found)
    for _ in range(3):
        val, g = field.value_grad(z)
        z = z - (val / np.einsum("ij,ij->i", g, g))[:, None] * g
    return z, u


def polyline_distance(x, loops):
    """Distance from ``x (n, 2)`` to the closed polygons ``loops``."""
    best = np.full(len(x), np.inf)
    for poly in loops:
        a, b = poly, np.roll(poly, -1, axis=0)
        d = b - a
        t = np.clip(np.einsum("nkj,kj->nk", x[:, None] - a[None], d) / np.sum(d * d, 1), 0, 1)
        q = a[None] + t[..., None] * d[None]
        best = np.minimum(best, np.linalg.norm(x[:, None] - q, axis=2).min(axis=1))
    return best


def circle(r=1.0, n=200, c=(0.0, 0.0), cw=False):
    th = np.linspace(0, 2 * np.pi, n, endpoint=False)
    loop = np.c_[c[0] + r * np.cos(th), c[1] + r * np.sin(th)]
    return loop[::-1] if cw else loop


def square(half=1.0, per_side=50):
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * half
    return np.concatenate(
        [np.linspace(corners[i], corners[(i + 1) % 4], per_side, endpoint=False) for i in range(4)]
    )


def components(sign_grid):
    """Connected components of the negative and of the positive part of a sign grid."""
    return ndimage.label(sign_grid < 0)[1], ndimage.label(sign_grid > 0)[1]


@pytest.mark.parametrize("case", ["circle", "square_with_hole"])
def test_clean_contour_zero_level_within_a_hundredth_of_the_diameter(case):
    loops = [circle()] if case == "circle" else [square(), circle(0.4, cw=True)]
    diam = 2.0 if case == "circle" else 2 * np.sqrt(2)
    sec = Section(0.0, loops, epsilon=0.02 * diam)
    z, u = zero_level(sec.field, -1.5, 1.5, 500)
    assert polyline_distance(z, loops).max() < 0.01 * diam
    on_contour = np.concatenate(loops)
    assert cKDTree(z).query(on_contour)[0].max() < 0.01 * diam
    inside, outside = components(u)
    assert (inside, outside) == ((1, 1) if case == "circle" else (1, 2))


def test_contour_with_jumps_and_self_intersections_stays_within_two_epsilon():
    rng = np.random.default_rng(5)
    truth = circle(1.0, 240)
    eps = 0.08
    # a jump: one arc displaced outward, a small self-intersecting loop, open ends and noise
    noisy = truth + rng.normal(scale=0.01, size=truth.shape)
    noisy[40:70] *= 1.06
    kink = noisy[120:126].copy()
    noisy = np.concatenate([noisy[:123], kink[::-1] * 1.02, noisy[123:]])
    sec = Section(0.0, [noisy[:-8]], epsilon=eps)  # the last 8 points missing: an open gap
    z, u = zero_level(sec.field, -1.6, 1.6, 400)
    assert polyline_distance(z, [truth]).max() < 2 * eps
    assert components(u) == (1, 1)  # no spurious loops


def test_contour_errors_name_the_section_and_loop():
    good = {"z": 0.0, "loops": [circle().tolist()]}
    cases = [
        ([good, {"z": 1.0, "loops": [[[0, 0], [1, 1]]]}], "sections[1].loops[0]"),
        ([good, {"z": 1.0, "loops": [[[0, 0]] * 5]}], "sections[1].loops[0]"),
        (
            [good, {"z": 1.0, "loops": [[[0, 0], [1, float("nan")], [0, 1]]]}],
            "sections[1].loops[0]",
        ),
        ([good, {"z": 0.0, "loops": [circle().tolist()]}], "sections[1].z"),
        ([good], "sections"),
    ]
    for sections, where in cases:
        with pytest.raises(SpecError) as err:
            compile_domain({"type": "contours", "sections": sections}, "domain")
        assert err.value.errors[0][0].startswith(f"domain.{where}"), err.value.errors


# --- contour stacks in 3-D ----------------------------------------------------------------------


def test_stack_interpolates_between_sections_and_caps_the_ends():
    sections = [{"z": z, "loops": [circle(r).tolist()]} for z, r in ((0.0, 1.0), (1.0, 0.5))]
    stack = ContourStack(sections, epsilon=0.02)
    # halfway the blend of the two section fields vanishes near radius 0.75 (each field is a
    # distance only near its own contour); beyond the caps u > 0
    x = np.array([[0.75, 0, 0.5], [0.6, 0, 0.5], [0.9, 0, 0.5], [0, 0, -0.1], [0, 0, 1.1]])
    u = stack(x)
    assert abs(u[0]) < 0.06 and u[1] < 0 < u[2]
    assert u[3] > 0 and u[4] > 0
    # the gradient of the blend against differences (inside a slab)
    y = np.array([[0.3, 0.4, 0.3], [-0.5, 0.2, 0.7]])
    _, g = stack.eval(y)
    step = 1e-6
    fd = np.stack([(stack(y + step * e) - stack(y - step * e)) / (2 * step) for e in np.eye(3)], 1)
    assert np.allclose(g, fd, atol=1e-5)


def test_centroid_field_follows_shifted_sections():
    sections = [{"z": float(z), "loops": [circle(0.5, c=(z, 0.0)).tolist()]} for z in (0, 1, 2)]
    vertical = ContourStack(sections, epsilon=0.02)
    following = ContourStack(sections, epsilon=0.02, field="centroids")
    mid = np.array([[0.5, 0.0, 0.5]])  # on the axis of the sheared cylinder
    assert following(mid)[0] < -0.4
    assert vertical(mid)[0] > following(mid)[0]


# --- soups --------------------------------------------------------------------------------------


def corrupt(p, f, rng, strays=30):
    """Delete 10 %, duplicate 10 %, flip 10 % of the faces, add stray triangles."""
    m = len(f)
    f = f[rng.permutation(m)[: int(0.9 * m)]]
    dup = f[rng.choice(len(f), int(0.1 * m), replace=False)]
    f = np.concatenate([f, dup[:, [0, 2, 1]]])
    flip = rng.random(len(f)) < 0.1
    f[flip] = f[flip][:, [0, 2, 1]]
    centres = rng.uniform(-0.8, 0.8, (strays, 3))
    tris = centres[:, None, :] + rng.normal(scale=0.15, size=(strays, 3, 3))
    v = np.concatenate([p, tris.reshape(-1, 3)])
    extra = len(p) + np.arange(3 * strays).reshape(-1, 3)
    return v, np.concatenate([f, extra])


def test_soup_repair_orients_outward_and_removes_strays():
    p, f = sphere_soup(1500, seed=1)
    v, fc = corrupt(p, f, np.random.default_rng(2))
    v2, f2, stats = repair_soup(v, fc)
    geo = v2[f2]
    normal = np.cross(geo[:, 1] - geo[:, 0], geo[:, 2] - geo[:, 0])
    outward = np.einsum("ij,ij->i", normal, geo.mean(axis=1)) > 0
    on_sphere = np.all(np.abs(np.linalg.norm(geo, axis=2) - 1) < 1e-9, axis=1)
    assert outward[on_sphere].all()
    assert stats["duplicates"] >= int(0.1 * len(f)) - 1
    # strays inside the ball (winding number 1) are all gone; the rest cross the surface
    assert on_sphere.sum() >= 0.85 * len(f) and (~on_sphere).sum() <= 6
    soup = TriangleSoup(v, fc, epsilon=0.05)
    x = RNG.normal(size=(400, 3))
    x /= np.linalg.norm(x, axis=1)[:, None]
    assert np.all(soup(0.8 * x) < 0) and np.all(soup(1.2 * x) > 0)


def cube_soup(n=6):
    """The cube [-1, 1]^3, an n x n grid of split squares per side (every side with its own
    copy of the vertices: the weld merges them); outward; points (k, 3), faces (m, 3)."""
    t = np.linspace(-1.0, 1.0, n + 1)
    a, b = np.meshgrid(t, t, indexing="ij")
    grid = np.stack([a.ravel(), b.ravel()], axis=1)
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]).ravel()
    tris = np.concatenate(
        [np.stack([i, i + n + 1, i + n + 2], 1), np.stack([i, i + n + 2, i + 1], 1)]
    )
    pts, faces = [], []
    for axis in range(3):
        for side in (-1.0, 1.0):
            p = np.insert(grid, axis, side, axis=1)
            f = tris + len(pts) * len(grid)
            geo = p[tris]
            out = np.cross(geo[:, 1] - geo[:, 0], geo[:, 2] - geo[:, 0])[:, axis] * side < 0
            f[out] = f[out][:, [0, 2, 1]]
            pts.append(p)
            faces.append(f)
    return np.concatenate(pts), np.concatenate(faces)


def test_soup_holes_at_a_sharp_edge_and_a_corner_are_filled_with_the_edge_and_the_corner():
    """Missing faces next to a sharp edge turn the field (the plane across the edge takes
    over their weight): u moved by 1.2 eps there, the zero level up to 2.4 eps off the cube
    (intact: 0.24 eps). Filled, the field is the intact soup's (2.7e-4 eps): a lost corner
    comes back as the fan around the point where its planes meet, a pair across the edge
    with the edge, a lone triangle as itself."""
    p, f = cube_soup()
    geo = p[f]
    corner = np.isclose(geo, 1.0).all(axis=2).any(axis=1)  # the star of (1, 1, 1): 6 faces
    crease = np.isclose(geo[:, :, 0], 1.0) & np.isclose(geo[:, :, 1], 1.0)
    pair = (crease & (geo[:, :, 2] > -1e-9) & (geo[:, :, 2] < 1 / 3 + 1e-9)).sum(axis=1) == 2
    flat = np.flatnonzero(np.isclose(geo[:, :, 2], -1.0).all(axis=1))[:1]
    gone = corner | pair
    gone[flat] = True
    assert (corner.sum(), pair.sum()) == (6, 2)
    # the field near the holes: as the intact soup's, not as the holed one's
    rng = np.random.default_rng(0)
    z = rng.uniform(-0.3, 1.0, 300)
    s = 1 - rng.uniform(0, 0.4, 300)
    x = np.concatenate([np.stack([np.ones_like(z), s, z], 1), np.stack([s, np.ones_like(z), z], 1)])
    x = np.concatenate([x, x - 0.05 * np.array([1.0, 1.0, 0.0])])
    eps = 0.05
    intact = TriangleSoup(p, f, epsilon=eps).field.value(x)
    holed = TriangleSoup(p, f[~gone], epsilon=eps, repair=False).field.value(x)
    filled = TriangleSoup(p, f[~gone], epsilon=eps)
    assert np.abs(holed - intact).max() > 0.5 * eps
    assert np.abs(filled.field.value(x) - intact).max() < 1e-3 * eps
    v, fr, stats = repair_soup(p, f[~gone])
    assert (stats["holes_filled"], stats["vertices_added"]) == (3, 1)
    assert np.allclose(v[-1], [1.0, 1.0, 1.0])
    tri = v[fr]
    cr = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.isclose(0.5 * np.linalg.norm(cr, axis=1).sum(), 24.0)  # no fold, no overlap
    assert np.isclose(np.einsum("ij,ij->i", tri[:, 0], cr).sum() / 6.0, 8.0)
    assert np.all(np.abs(tri).max(axis=2) > 1 - 1e-12)  # every face on a side of the cube
    assert filled.samples.shape[0] == len(np.unique(v[fr[fr < len(v) - 1]], axis=0))


def test_open_sheet_is_bounded_by_its_clip_box():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    soup = TriangleSoup(v, [[0, 1, 2], [0, 2, 3]], epsilon=0.05)
    lo, hi = soup.bounds()
    assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))
    assert soup(np.array([[0.5, 0.5, -0.02]]))[0] < 0 < soup(np.array([[0.5, 0.5, 0.02]]))[0]
    assert soup(np.array([[0.5, 0.5, -50.0]]))[0] > 0  # outside the clip box


def test_soup_errors_name_the_face_or_vertex():
    v = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    cases = [
        ({"vertices": v, "faces": [[0, 1, 2], [0, 1, 9]]}, "domain.faces[1]"),
        ({"vertices": [[0, 0, 0]] * 4, "faces": [[0, 1, 2]]}, "domain.vertices"),
        ({"vertices": v[:3] + [[0, float("nan"), 0]], "faces": [[0, 1, 2]]}, "domain.vertices[3]"),
        ({"vertices": v, "faces": [[0, 0, 1]]}, "domain.faces"),
        ({"vertices": v[:3] + [[1e200, 0, 0]], "faces": [[0, 1, 3]]}, "domain.vertices[3]"),
    ]
    for fields, where in cases:
        with pytest.raises(SpecError) as err:
            compile_domain({"type": "soup", **fields}, "domain")
        assert err.value.errors[0][0] == where, err.value.errors


# --- point clouds -------------------------------------------------------------------------------


def test_point_cloud_zero_level_is_the_sampled_sphere():
    p = RNG.normal(size=(3000, 3))
    p /= np.linalg.norm(p, axis=1)[:, None]
    noisy = p * (1 + RNG.normal(scale=0.005, size=(len(p), 1)))
    cloud = PointCloud(noisy, p + RNG.normal(scale=0.05, size=p.shape))
    dist = cloud.data_distance()
    assert dist["samples"] == 3000 and dist["max"] < 0.05
    x = RNG.normal(size=(300, 3))
    x /= np.linalg.norm(x, axis=1)[:, None]
    assert np.all(cloud(0.85 * x) < 0) and np.all(cloud(1.15 * x) > 0)


def test_point_errors():
    p = RNG.normal(size=(10, 3)).tolist()
    for fields, where in [
        ({"points": p, "normals": p[:9]}, "domain.normals"),
        ({"points": [[1, 1, 1]] * 10, "normals": p}, "domain.points"),
        ({"points": p, "normals": [[0, 0, 0]] + p[1:]}, "domain.normals[0]"),
    ]:
        with pytest.raises(SpecError) as err:
            compile_domain({"type": "points", **fields}, "domain")
        assert err.value.errors[0][0] == where, err.value.errors


# --- files and the job document -----------------------------------------------------------------


def test_file_nodes_read_stl_obj_ply_off_xyz_and_json(tmp_path):
    p, f = sphere_soup(400)
    for ext in ("stl", "obj", "ply", "off"):
        path = tmp_path / f"ball.{ext}"
        meshio.write(path, meshio.Mesh(p, [("triangle", f)]), file_format=ext)
        node = compile_domain({"type": "file", "path": str(path), "epsilon": 0.05})
        assert node(np.zeros((1, 3)))[0] < 0 < node(np.array([[1.3, 0, 0]]))[0], ext
    xyz = tmp_path / "ball.xyz"
    np.savetxt(xyz, np.c_[p, p])
    node = compile_domain({"type": "file", "path": str(xyz)})
    assert node(np.zeros((1, 3)))[0] < 0
    js = tmp_path / "stack.json"
    js.write_text(
        json.dumps({"sections": [{"z": z, "loops": [circle().tolist()]} for z in (0, 1)]})
    )
    node = compile_domain({"type": "file", "path": str(js)})
    assert node(np.array([[0.0, 0.0, 0.5]]))[0] < 0


def test_bad_files_get_clear_errors(tmp_path):
    empty = tmp_path / "empty.stl"
    empty.write_bytes(b"")
    junk = tmp_path / "junk.stl"
    junk.write_bytes(b"this is not a mesh at all\n" * 10)
    for path, text in [
        (empty, "empty"),
        (junk, "not a readable STL"),
        (tmp_path / "missing.obj", "no such file"),
        (tmp_path / "model.step", "unsupported file type"),
    ]:
        with pytest.raises(SpecError) as err:
            compile_domain({"type": "file", "path": str(path)}, "domain")
        assert text in str(err.value) and err.value.errors[0][0] == "domain.path"
    with pytest.raises(SpecError) as err:
        compile_domain({"type": "file", "upload": "up_" + "0" * 24}, "domain")
    assert err.value.errors[0][0] == "domain.upload"
    # an upload that is no mesh is named by its upload id and the `upload` field
    from meshing.reconstruct import use_uploads

    with use_uploads(lambda _id: junk), pytest.raises(SpecError) as err:
        compile_domain({"type": "file", "upload": "up_" + "1" * 24}, "domain")
    assert err.value.errors[0][0] == "domain.upload"
    assert "not a readable STL" in str(err.value) and "up_111" in str(err.value)


def test_job_document_accepts_data_nodes_inside_booleans():
    p, f = sphere_soup(300)
    job = parse_job(
        {
            "version": 1,
            "domain": {
                "type": "difference",
                "children": [
                    {"type": "soup", "name": "ball", "vertices": p.tolist(), "faces": f.tolist()},
                    {"type": "cylinder", "center": [0, 0, 0], "axis": [0, 0, 1],
                     "radius": 0.3, "height": 3, "name": "bore"},
                ],
            },
            "sizing": {"h": 0.2},
        }
    )  # fmt: skip
    dom = compile_domain(job.domain)
    assert dom(np.array([[0.0, 0, 0]]))[0] > 0 and dom(np.array([[0.6, 0, 0]]))[0] < 0
    assert sorted(dom.tag_names.values()) == ["ball", "bore"]
    with pytest.raises(SpecError) as err:
        parse_job({"version": 1, "domain": {"type": "file"}, "sizing": {"h": 1}})
    assert "exactly one of" in str(err.value)
    with pytest.raises(SpecError) as err:
        bad = {"type": "soup", "vertices": p.tolist(), "faces": [[0, 1, True]]}
        parse_job({"version": 1, "domain": bad, "sizing": {"h": 1}})
    assert err.value.errors[0][0] == "domain.faces[0][2]"


def test_segment_weight_gradient_against_differences_on_every_branch():
    from meshing.reconstruct.kernels import segment_value, segment_weight

    rng = np.random.default_rng(11)
    a, b = np.array([0.0, 0.0]), np.array([1.0, 0.2])
    for scale in (0.05, 0.6, 2.0, 10.0):  # near the segment, both Gauss branches, far
        for _ in range(20):
            x = rng.normal(size=2) * scale + 0.5 * (a + b)
            eps = float(rng.choice([0.01, 0.1]))
            g = np.zeros(2)
            w = segment_weight(x[0], x[1], *a, *b, eps, g)
            assert w == pytest.approx(segment_value(x[0], x[1], *a, *b, eps), rel=1e-12)
            step = 1e-5 * max(eps, scale)
            fd = [
                (
                    segment_value(*(x + step * e), *a, *b, eps)
                    - segment_value(*(x - step * e), *a, *b, eps)
                )
                / (2 * step)
                for e in np.eye(2)
            ]
            assert np.allclose(g, fd, rtol=1e-5, atol=1e-8 * np.abs(fd).max())
