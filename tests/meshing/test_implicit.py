"""Implicit tree: gradients vs finite differences, distances, active sets, ggen, bounds, tags."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.spatial import cKDTree

from meshing.compile import compile_domain
from meshing.errors import SpecError
from meshing.implicit import (
    Box,
    Cone,
    Cylinder,
    Difference,
    Ellipsoid,
    Halfspace,
    Intersection,
    Rotate,
    Scale,
    Sphere,
    Torus,
    Translate,
    Twist,
    Union,
    generalized_gradient,
)

FD_STEP = 1e-6


def fd_grad(f, x, step=FD_STEP):
    """Central differences of ``f`` at ``x (n, 3)``."""
    g = np.zeros_like(x)
    for i in range(3):
        e = np.zeros(3)
        e[i] = step
        g[:, i] = (f(x + e) - f(x - e)) / (2 * step)
    return g


def smooth_points(f, lo, hi, n=400, gap=1e-4, seed=0):
    """Random points in the box where exactly one piece is within ``gap`` of the extreme."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(lo, hi, size=(n, 3))
    ev = f.eval_active(x, delta=gap)
    return x[ev.n_active == 1]


def ellipsoid_pair():
    return Intersection(
        [
            Ellipsoid([0, 0, 0], [1.0, 0.45, 1.4], name="ellipsoid_a"),
            Ellipsoid([0, 0, 0], [0.45, 1.0, 1.4], name="ellipsoid_b"),
        ]
    )


CASES = {
    "sphere": Sphere([0.1, -0.2, 0.3], 0.8),
    "box": Box([0.1, 0.2, -0.1], [1.0, 0.6, 1.4]),
    "cylinder": Cylinder([0.1, 0.0, 0.2], [1.0, 2.0, -0.5], 0.4, 1.2),
    "cone": Cone([0.0, 0.1, -0.5], [0.3, -1.0, 0.4], 0.6, 1.1),
    "torus": Torus([0.0, 0.1, 0.0], [1.0, 1.0, 1.0], 0.9, 0.3),
    "ellipsoid": Ellipsoid([0.1, 0.0, -0.1], [1.0, 0.5, 0.7]),
    "halfspace": Halfspace([0.1, 0.2, 0.3], [1.0, -2.0, 0.5]),
    "union": Union(
        [Sphere([0, 0, 0], 0.7), Box([0.5, 0, 0], [1, 1, 1]), Torus([0, 0, 0], [0, 0, 1], 1, 0.2)]
    ),
    "intersection": Intersection([Sphere([0, 0, 0], 1.0), Box([0, 0, 0], [1.6, 1.6, 1.6])]),
    "difference": Difference(
        [Box([0, 0, 0], [2, 2, 2]), Sphere([1, 1, 1], 1.2), Cylinder([0, 0, 0], [0, 0, 1], 0.3, 4)]
    ),
    "nested": Difference(
        [
            Intersection([Box([0, 0, 0], [2, 2, 2]), Sphere([0, 0, 0], 1.35)]),
            Union([Cylinder([0, 0, 0], [1, 0, 0], 0.5, 4), Cylinder([0, 0, 0], [0, 1, 0], 0.5, 4)]),
        ]
    ),
    "translate": Translate(Cone([0, 0, 0], [0, 0, 1], 0.5, 1.0), [0.2, -0.3, 0.1]),
    "rotate": Rotate(
        Box([0.3, 0, 0], [1.2, 0.5, 0.4]), [1.0, 1.0, 0.0], 37.0, center=[0.2, 0.1, -0.3]
    ),
    "scale": Scale(Torus([0.1, 0, 0], [0, 1, 0], 0.6, 0.2), 1.7),
    "twist_z": Twist(ellipsoid_pair(), "z", 64.28571428571429),
    "twist_x": Twist(Box([0, 0, 0], [1.4, 0.8, 0.3]), "x", 50.0),
    "twist_y": Twist(Cylinder([0.2, 0, 0], [0, 1, 0], 0.3, 1.5), "y", -80.0),
    "rotations": Rotate(Rotate(Box([0, 0, 0], [2, 0.64, 0.64]), [1, 0, 0], -20), [0, 0, 1], 80),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_gradient_matches_finite_differences(name):
    f = CASES[name]
    x = smooth_points(f, -1.6, 1.6)
    assert len(x) > 200
    u, g, leaf = f.eval_leaf(x)
    np.testing.assert_allclose(u, f(x), rtol=0, atol=1e-14)
    np.testing.assert_allclose(g, fd_grad(f, x), rtol=1e-6, atol=1e-6)
    ev = f.eval_active(x, delta=1e-8)
    np.testing.assert_allclose(ev.u, u, rtol=0, atol=0)
    np.testing.assert_allclose(ev.g, g, rtol=0, atol=0)
    np.testing.assert_array_equal(ev.leaf, leaf)
    np.testing.assert_allclose(ev.act_g[:, 0], g, rtol=0, atol=0)
    np.testing.assert_allclose(ev.act_u[:, 0], u, rtol=0, atol=0)
    np.testing.assert_allclose(ev.ggen, g, rtol=1e-12, atol=1e-12)
    assert np.all(ev.act_leaf[:, 1:] == -1)
    assert leaf.min() >= 0 and leaf.max() < f.n_leaves


def test_twist_gradient_magnitude_bound():
    k = np.radians(64.28571428571429)
    f = Twist(Sphere([0.3, 0.0, 0.0], 0.5), "z", 64.28571428571429)
    x = smooth_points(f, -1, 1)
    _, g = f.eval(x)
    kr = k * np.hypot(x[:, 0], x[:, 1])
    # the singular values of the twist Jacobian are 1 and (sqrt(kr^2 + 4) +- kr)/2
    sigma = (np.sqrt(kr**2 + 4) + kr) / 2
    gn = np.linalg.norm(g, axis=1)
    assert np.all(gn <= sigma + 1e-12) and np.all(gn >= 1 / sigma - 1e-12)
    assert np.any(gn > np.sqrt(1 + kr**2))  # ALGORITHM.md's sqrt(1 + k^2 r^2) is not a bound


def test_rotation_about_center_keeps_center_fixed():
    c = np.array([0.4, -0.2, 0.7])
    f = Rotate(Sphere(c, 0.5), [0.3, 0.2, 1.0], 71.0, center=c)
    x = np.random.default_rng(1).normal(size=(50, 3))
    np.testing.assert_allclose(f(x), np.linalg.norm(x - c, axis=1) - 0.5, rtol=0, atol=1e-14)
    # a quarter turn about z through (1, 0, 0) maps the point (2, 0, 0) to (1, 1, 0)
    g = Rotate(Sphere([2, 0, 0], 0.1), [0, 0, 1], 90, center=[1, 0, 0])
    np.testing.assert_allclose(g([[1, 1, 0]]), [-0.1], rtol=0, atol=1e-14)


def _surface_tree(kind):
    """Dense samples of the boundary of a few primitives, for brute-force distances."""
    t = np.linspace(0, 2 * np.pi, 801)[:-1]
    if kind == "sphere":
        f = Sphere([0.1, -0.2, 0.3], 0.8)
        k = np.arange(200_000) + 0.5
        phi = np.arccos(1 - 2 * k / k.size)
        th = np.pi * (1 + 5**0.5) * k
        pts = (
            np.c_[np.cos(th) * np.sin(phi), np.sin(th) * np.sin(phi), np.cos(phi)] * 0.8 + f.center
        )
    elif kind == "torus":
        f = Torus([0, 0, 0], [0, 0, 1], 0.9, 0.3)
        a, b = np.meshgrid(t, np.linspace(0, 2 * np.pi, 301)[:-1])
        a, b = a.ravel(), b.ravel()
        rr = 0.9 + 0.3 * np.cos(b)
        pts = np.c_[rr * np.cos(a), rr * np.sin(a), 0.3 * np.sin(b)]
    elif kind == "box":
        f = Box([0, 0, 0], [1.0, 0.6, 1.4])
        s = np.linspace(-1, 1, 301)
        p, q = [m.ravel() for m in np.meshgrid(s, s)]
        faces = []
        for i in range(3):
            j, k = [a for a in range(3) if a != i]
            for sign in (-1, 1):
                pt = np.zeros((p.size, 3))
                pt[:, i] = sign
                pt[:, j], pt[:, k] = p, q
                faces.append(pt * f.half)
        pts = np.concatenate(faces)
    elif kind == "cylinder":
        f = Cylinder([0, 0, 0], [0, 0, 1], 0.4, 1.2)
        a, z = [m.ravel() for m in np.meshgrid(t, np.linspace(-0.6, 0.6, 301))]
        side = np.c_[0.4 * np.cos(a), 0.4 * np.sin(a), z]
        a, r = [m.ravel() for m in np.meshgrid(t, np.sqrt(np.linspace(0, 1, 200)) * 0.4)]
        caps = [np.c_[r * np.cos(a), r * np.sin(a), np.full(a.size, s)] for s in (-0.6, 0.6)]
        pts = np.concatenate([side, *caps])
    elif kind == "cone":
        f = Cone([0, 0, 0], [0, 0, 1], 0.6, 1.1)
        a, z = [m.ravel() for m in np.meshgrid(t, np.linspace(0, 1.1, 401))]
        r = 0.6 * (1 - z / 1.1)
        side = np.c_[r * np.cos(a), r * np.sin(a), z]
        a, r = [m.ravel() for m in np.meshgrid(t, np.sqrt(np.linspace(0, 1, 250)) * 0.6)]
        pts = np.concatenate([side, np.c_[r * np.cos(a), r * np.sin(a), np.zeros(a.size)]])
    return f, cKDTree(pts)


@pytest.mark.parametrize(
    ("kind", "region"),
    [
        ("sphere", "all"),
        ("torus", "all"),
        ("box", "inside"),
        ("box", "slab"),
        ("cylinder", "inside"),
        ("cylinder", "slab"),
        ("cone", "inside"),
    ],
)
def test_distance_like_values(kind, region):
    f, tree = _surface_tree(kind)
    rng = np.random.default_rng(2)
    x = rng.uniform(-1.6, 1.6, size=(20_000, 3))
    u = f(x)
    keep = np.abs(u) > 0.05
    if region == "inside":
        keep &= u < 0
    elif region == "slab" and kind == "box":
        keep &= (u > 0) & (np.count_nonzero(np.abs(x) > f.half, axis=1) == 1)
    elif region == "slab":
        r = np.hypot(x[:, 0], x[:, 1])
        keep &= (u > 0) & ((np.abs(x[:, 2]) < 0.6) ^ (r < 0.4))
    x, u = x[keep][:500], u[keep][:500]
    assert len(x) > 100
    dist, _ = tree.query(x)
    np.testing.assert_allclose(np.abs(u), dist, rtol=0, atol=2e-3)


def test_ellipsoid_and_halfspace_signs():
    e = Ellipsoid([0.1, 0, 0], [1.0, 0.5, 0.7])
    x = np.random.default_rng(3).uniform(-1.2, 1.2, (1000, 3))
    inside = np.sum(((x - e.center) / e.radii) ** 2, axis=1) < 1
    np.testing.assert_array_equal(e(x) < 0, inside)
    h = Halfspace([0.1, 0.2, 0.3], [0, 0, 2])
    np.testing.assert_allclose(h(x), x[:, 2] - 0.3, rtol=0, atol=1e-15)
    lo, hi = h.bounds()
    assert hi[2] == 0.3 and np.isinf(lo).all() and np.isinf(hi[:2]).all()


# --- Booleans -------------------------------------------------------------------------------


def test_booleans_flatten_and_values():
    a, b, c, d = (Sphere([i * 0.3, 0, 0], 0.5) for i in range(4))
    u = Union([a, Union([b, Union([c, d])])])
    assert len(u.children) == 4
    diff = Difference([Intersection([a, b]), Union([c, d])])
    assert len(diff.children) == 4
    np.testing.assert_array_equal(diff.signs, [1, 1, -1, -1])
    x = np.random.default_rng(4).normal(size=(200, 3))
    ua, ub, uc, ud = a(x), b(x), c(x), d(x)
    np.testing.assert_array_equal(u(x), np.minimum.reduce([ua, ub, uc, ud]))
    np.testing.assert_array_equal(diff(x), np.maximum.reduce([ua, ub, -uc, -ud]))
    np.testing.assert_array_equal((a | b)(x), np.minimum(ua, ub))
    np.testing.assert_array_equal((a & b)(x), np.maximum(ua, ub))
    np.testing.assert_array_equal((a - b)(x), np.maximum(ua, -ub))
    # leaf ids follow the depth-first order, also after flattening
    _, _, leaf = diff.eval_leaf(x)
    vals = np.stack([ua, ub, -uc, -ud], axis=1)
    np.testing.assert_array_equal(leaf, np.argmax(vals, axis=1))


def test_boolean_bounds():
    a = Box([0, 0, 0], [2, 2, 2])
    b = Sphere([1.5, 0, 0], 1.0)
    np.testing.assert_allclose(np.array((a | b).bounds()), [[-1, -1, -1], [2.5, 1, 1]])
    np.testing.assert_allclose(np.array((a & b).bounds()), [[0.5, -1, -1], [1, 1, 1]])
    np.testing.assert_allclose(np.array((a - b).bounds()), [[-1, -1, -1], [1, 1, 1]])
    hs = Intersection([Halfspace([0, 0, 0.5], [0, 0, 1]), Sphere([0, 0, 0], 1)])
    np.testing.assert_allclose(np.array(hs.bounds()), [[-1, -1, -1], [1, 1, 0.5]])


def test_difference_active_set_is_negated():
    f = Difference([Box([0, 0, 0], [2, 2, 2]), Sphere([1, 1, 1], 1.2)])
    # a point on the circle where the face x = 1 meets the sphere
    p = np.array([[1.0, 1.0 - 1.2 / np.sqrt(2), 1.0 - 1.2 / np.sqrt(2)]])
    ev = f.eval_active(p, delta=1e-8)
    assert sorted(ev.act_leaf[0][ev.act_leaf[0] >= 0]) == [0, 1]
    j = int(np.flatnonzero(ev.act_leaf[0] == 1)[0])
    np.testing.assert_allclose(ev.act_g[0, j], -(p[0] - 1) / 1.2, atol=1e-12)
    np.testing.assert_allclose(ev.act_u[0, j], 0.0, atol=1e-12)


# --- generalized gradient -------------------------------------------------------------------


def _min_norm_reference(normals):
    cons = [{"type": "ineq", "fun": lambda g, n=n: n @ g - 1.0} for n in normals]
    res = minimize(
        lambda g: g @ g,
        np.mean(normals, axis=0) * 3,
        constraints=cons,
        method="SLSQP",
        options={"ftol": 1e-14, "maxiter": 200},
    )
    return res.x


def test_ggen_on_cube_edges_and_corners():
    cube = Box([0, 0, 0], [2, 2, 2])
    pts = np.array(
        [[1, 1, 0.3], [1, -1, -0.5], [-1, 0.2, 1], [1, 1, 1], [-1, 1, -1], [0.3, 0.2, 1]]
    )
    ev = cube.eval_active(pts, delta=1e-8)
    np.testing.assert_array_equal(ev.n_active, [2, 2, 2, 3, 3, 1])
    expected = np.array([[1, 1, 0], [1, -1, 0], [-1, 0, 1], [1, 1, 1], [-1, 1, -1], [0, 0, 1]])
    np.testing.assert_allclose(ev.ggen, expected, rtol=0, atol=1e-12)
    for i in range(len(pts)):
        used = ev.act_leaf[i] >= 0
        normals = ev.act_g[i, used]
        np.testing.assert_allclose(normals @ ev.ggen[i], 1.0, rtol=0, atol=1e-12)
        ref = _min_norm_reference(normals)
        np.testing.assert_allclose(np.linalg.norm(ev.ggen[i]), np.linalg.norm(ref), rtol=1e-6)


def test_ggen_minimum_norm_against_scipy():
    rng = np.random.default_rng(5)
    cases = [
        # third constraint slack: active-set elimination drops it
        [[1, 0, 0], [0, 1, 0], [1, 1, 0.1]],
        # obtuse pair plus a nearly aligned one
        [[1, 0, 0], [np.cos(2.0), np.sin(2.0), 0], [0.9, 0.1, 0.4]],
    ]
    for _ in range(20):
        base = rng.normal(size=3)
        base /= np.linalg.norm(base)
        cases.append(base + 0.6 * rng.normal(size=(3, 3)))
    for case in cases:
        n = np.asarray(case, float)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        scale = np.array([0.5, 1.0, 2.0])
        act_g = (n * scale[:, None])[None]
        g = generalized_gradient(act_g, np.array([[0, 1, 2]], np.int32))[0] / scale.mean()
        ref = _min_norm_reference(n)
        assert np.all(n @ ref >= 1 - 1e-6)  # every case here is feasible
        assert np.all(n @ g >= 1 - 1e-9)
        np.testing.assert_allclose(g, ref, rtol=1e-5, atol=1e-5)


def test_ggen_fallback_when_infeasible():
    n = np.array([[1.0, 0, 0], [-0.5, np.sqrt(3) / 2, 0], [-0.5, -np.sqrt(3) / 2, 0]])
    g = generalized_gradient(n[None], np.array([[0, 1, 2]], np.int32))
    assert np.all(np.isfinite(g))
    np.testing.assert_allclose(np.linalg.norm(g), 1.0, atol=1e-12)


def test_twist_ridge_has_two_active_pieces():
    f = Twist(ellipsoid_pair(), "z", 64.28571428571429)
    # the ridge of the untwisted pair at z = 0 lies on x = y; twisting keeps z = 0 fixed
    s = 0.45 / np.sqrt(0.45**2 + 1) * 1.0
    p = np.array([[s, s, 0.0]])
    ev = f.eval_active(p, delta=1e-8)
    assert ev.n_active[0] == 2
    used = ev.act_leaf[0] >= 0
    nrm = ev.act_g[0, used] / np.linalg.norm(ev.act_g[0, used], axis=1, keepdims=True)
    mean_norm = np.linalg.norm(ev.act_g[0, used], axis=1).mean()
    np.testing.assert_allclose(nrm @ ev.ggen[0] / mean_norm, 1.0, atol=1e-12)


# --- bounds ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(CASES))
def test_bounds_contain_interior(name):
    f = CASES[name]
    lo, hi = f.bounds()
    box_lo = np.where(np.isfinite(lo), lo - 0.5, -3.0)
    box_hi = np.where(np.isfinite(hi), hi + 0.5, 3.0)
    x = np.random.default_rng(6).uniform(box_lo, box_hi, size=(50_000, 3))
    inside = x[f(x) < 0]
    assert len(inside) > 0
    assert np.all(inside >= lo - 1e-12) and np.all(inside <= hi + 1e-12)


def test_primitive_bounds_are_tight():
    cyl = Cylinder([0, 0, 0], [1, 1, 0], 0.5, 2.0)
    lo, hi = cyl.bounds()
    x = np.random.default_rng(7).uniform(lo, hi, size=(200_000, 3))
    inside = x[cyl(x) < 0]
    np.testing.assert_allclose(inside.max(axis=0), hi, atol=0.05)
    np.testing.assert_allclose(inside.min(axis=0), lo, atol=0.05)


# --- leaves and tags ------------------------------------------------------------------------


def test_leaf_names_and_tags():
    f = Difference(
        [
            Union([Box([0, 0, 0], [1, 1, 1]), Sphere([0, 0, 0], 0.6, name="ball")], name="body"),
            Sphere([0.5, 0, 0], 0.2, name="hole"),
            Sphere([-0.5, 0, 0], 0.2, name="hole"),
            Cylinder([0, 0, 0], [0, 0, 1], 0.1, 3),
        ]
    )
    names = [leaf.name for leaf in f.leaves]
    assert names == ["body", "ball", "hole", "hole", "cylinder_4"]
    assert f.tag_names == {1: "body", 2: "ball", 3: "hole", 4: "cylinder_4"}
    np.testing.assert_array_equal(f.leaf_tags, [1, 2, 3, 3, 4])
    tw = Twist(ellipsoid_pair(), "z", 10.0, name="spiral")
    assert [leaf.name for leaf in tw.leaves] == ["ellipsoid_a", "ellipsoid_b"]
    tw2 = Twist(
        Intersection([Ellipsoid([0, 0, 0], [1, 1, 2]), Sphere([0, 0, 0], 1)]), "z", 1, name="s"
    )
    assert tw2.tag_names == {1: "s"}


def test_empty_input():
    f = CASES["nested"]
    x = np.zeros((0, 3))
    assert f(x).shape == (0,)
    ev = f.eval_active(x, 1e-8)
    assert ev.act_g.shape == (0, 3, 3) and ev.ggen.shape == (0, 3)


# --- compile_domain on the benchmark cases --------------------------------------------------

BENCH = Path(__file__).resolve().parents[3] / "shared" / "bench"
BENCH_CASES = [f"D{i}" for i in range(1, 8)]


def _namespace(obj):
    if isinstance(obj, dict):
        return SimpleNamespace(**{k: _namespace(v) for k, v in obj.items()})
    if isinstance(obj, list):
        return [_namespace(v) for v in obj]
    return obj


def load_bench(case, as_spec=True):
    path = BENCH / f"{case}.json"
    if not path.exists():
        pytest.skip(f"benchmark file {path} not available")
    raw = json.loads(path.read_text())
    if as_spec:
        spec = pytest.importorskip("meshing.spec")
        return spec.parse_job(raw)
    return _namespace(raw)


@pytest.mark.parametrize("case", BENCH_CASES)
@pytest.mark.parametrize("as_spec", [True, False], ids=["spec", "namespace"])
def test_benchmarks_compile_and_bounds_contain_interior(case, as_spec):
    job = load_bench(case, as_spec)
    f = compile_domain(job.domain)
    lo, hi = f.bounds()
    assert np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)
    pad = 0.3 * (hi - lo)
    x = np.random.default_rng(8).uniform(lo - pad, hi + pad, size=(200_000, 3))
    inside = x[f(x) < 0]
    assert len(inside) > 1000
    assert np.all(inside >= lo) and np.all(inside <= hi)
    # the box is not much larger than the sampled interior
    assert np.all(inside.min(axis=0) - lo < 0.1 * (hi - lo))
    assert np.all(hi - inside.max(axis=0) < 0.1 * (hi - lo))


def test_compiled_dict_and_model_agree():
    raw = json.loads((BENCH / "D5.json").read_text()) if (BENCH / "D5.json").exists() else None
    if raw is None:
        pytest.skip("benchmark files not available")
    a = compile_domain(raw["domain"])
    b = compile_domain(load_bench("D5", as_spec=False).domain)
    x = np.random.default_rng(9).uniform(-1.2, 1.2, size=(1000, 3))
    np.testing.assert_array_equal(a(x), b(x))


def test_d2_leaf_tags():
    f = compile_domain(load_bench("D2").domain)
    assert f.tag_names == {1: "cube", 2: "cut"}
    x = np.array([[0.0, 0.0, -1.0], [0.1, 0.2, 0.3]])
    x[1] = [1, 1, 1] - 1.2 * np.array([1, 1, 1]) / np.sqrt(3)
    _, _, leaf = f.eval_leaf(x)
    np.testing.assert_array_equal(f.leaf_tags[leaf], [1, 2])


def test_d4_d7_names():
    assert [leaf.name for leaf in compile_domain(load_bench("D4").domain).leaves] == [
        "ellipsoid_a",
        "ellipsoid_b",
    ]
    f7 = compile_domain(load_bench("D7").domain)
    assert f7.n_leaves == 9 and len(f7.tag_names) == 9
    assert f7.tag_names[1] == "plate" and f7.tag_names[9] == "bore"


def test_compile_errors_name_the_path():
    bad = {"type": "union", "children": [{"type": "sphere", "center": [0, 0, 0], "radius": -1}]}
    with pytest.raises(SpecError) as err:
        compile_domain(bad)
    assert err.value.errors[0][0] == "domain.children[0]"
    with pytest.raises(SpecError) as err:
        compile_domain({"type": "twist", "axis": "z", "rate": 1, "child": {"type": "blob"}})
    assert err.value.errors[0][0] == "domain.child"
    with pytest.raises(SpecError) as err:
        compile_domain(
            {"type": "cylinder", "center": [0, 0, 0], "axis": [0, 0, 0], "radius": 1, "height": 1}
        )
    assert "axis" in str(err.value)
    with pytest.raises(SpecError) as err:
        compile_domain({"type": "box", "center": [0, 0, 0]})
    assert err.value.errors[0][0] == "domain.size"


@pytest.mark.parametrize("name", sorted(CASES))
def test_lipschitz_bound(name):
    f = CASES[name]
    lo, hi = np.full(3, -1.5), np.full(3, 1.5)
    lip = f.lipschitz(lo, hi)
    assert np.isfinite(lip) and lip >= 1.0
    rng = np.random.default_rng(10)
    x = rng.uniform(lo, hi, size=(20_000, 3))
    y = np.clip(x + rng.normal(scale=0.05, size=x.shape), lo, hi)
    _, g = f.eval(x)
    assert np.all(np.linalg.norm(g, axis=1) <= lip * (1 + 1e-12))
    assert np.all(np.abs(f(x) - f(y)) <= lip * np.linalg.norm(x - y, axis=1) + 1e-12)
    if name.startswith("twist"):
        assert lip > 1.0
