"""Projection V (4) with stop rule (5): convergence, feature landing, safeguards."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from meshing.compile import compile_domain
from meshing.implicit import Box, Ellipsoid, Implicit, Intersection, Sphere, Twist
from meshing.implicit.project import project

SIZE = 0.1
TOL = 1e-3 * SIZE


def _check(f, x0, atol=TOL):
    x, ok = project(f, x0, SIZE)
    assert ok.all()
    u, g = f.eval(x)
    assert np.all(np.abs(u) <= atol * np.linalg.norm(g, axis=1))
    return x


def test_sphere():
    f = Sphere([0.1, 0.2, -0.3], 0.8)
    rng = np.random.default_rng(0)
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(0.3, 1.3, size=(2000, 1))
    x = _check(f, f.center + r * d)
    # the projection is radial: the direction from the centre is kept
    e = (x - f.center) / np.linalg.norm(x - f.center, axis=1, keepdims=True)
    np.testing.assert_allclose(e, d, rtol=0, atol=1e-12)


def test_cube_faces_edges_corners():
    f = Box([0, 0, 0], [2, 2, 2])
    rng = np.random.default_rng(1)
    x = _check(f, rng.uniform(-1.3, 1.3, size=(3000, 3)))
    assert np.all(np.abs(x) <= 1 + TOL)
    # outside near an edge: lands exactly on the edge x = y = 1
    a = rng.uniform(0.0, 0.1, size=(500, 2))
    z = rng.uniform(-0.8, 0.8, size=500)
    x = _check(f, np.c_[1 + a[:, 0], 1 + a[:, 1], z])
    np.testing.assert_allclose(x[:, :2], 1.0, rtol=0, atol=TOL)
    np.testing.assert_allclose(x[:, 2], z, rtol=0, atol=1e-12)
    # outside near a corner: lands on the corner
    c = 1 + rng.uniform(0.0, 0.1, size=(500, 3))
    x = _check(f, c * [1, -1, 1])
    np.testing.assert_allclose(x, np.broadcast_to([1, -1, 1], x.shape), rtol=0, atol=TOL)


def test_d4_twist():
    pair = Intersection(
        [Ellipsoid([0, 0, 0], [1.0, 0.45, 1.4]), Ellipsoid([0, 0, 0], [0.45, 1.0, 1.4])]
    )
    f = Twist(pair, "z", 64.28571428571429)
    rng = np.random.default_rng(2)
    x0 = rng.uniform([-0.7, -0.7, -1.5], [0.7, 0.7, 1.5], size=(3000, 3))
    x0 = x0[np.abs(f(x0)) < 0.2]
    x, ok = project(f, x0, SIZE)
    assert ok.mean() == 1.0
    u, g = f.eval(x)
    assert np.all(np.abs(u) <= TOL * np.linalg.norm(g, axis=1))
    assert np.max(np.abs(u)) <= TOL


def test_step_cap_and_max_move():
    f = Sphere([0, 0, 0], 1.0)
    x0 = np.array([[3.0, 0, 0], [1.05, 0, 0]])
    # capped steps of 0.5: the far point needs 4 sweeps, 2 are allowed
    x, ok = project(f, x0, 0.5, max_sweeps=2)
    np.testing.assert_allclose(x[0], [2.0, 0, 0], atol=1e-14)
    np.testing.assert_array_equal(ok, [False, True])
    x, ok = project(f, x0, 0.5, max_move=0.25)
    np.testing.assert_allclose(x, [[2.75, 0, 0], [1.0, 0, 0]], atol=1e-12)
    np.testing.assert_array_equal(ok, [False, True])


class _Flat(Implicit):
    """u = 1 with a zero gradient: the projection must stop and flag it."""

    def _grad(self, x):
        return np.ones(len(x)), np.zeros((len(x), 3)), np.zeros(len(x), np.int32)


def test_vanishing_gradient_is_flagged():
    x0 = np.zeros((3, 3))
    x, ok = project(_Flat(), x0, 0.1)
    assert not ok.any()
    np.testing.assert_array_equal(x, x0)


class _Overshoot(Implicit):
    """u = x^(1/3)-like: plain Newton overshoots (|u| grows); tau halving rescues it."""

    def _grad(self, x):
        t = x[:, 0]
        u = np.sign(t) * np.abs(t) ** (1 / 3)
        g = np.zeros_like(x)
        g[:, 0] = np.abs(t) ** (-2 / 3) / 3
        return u, g, np.zeros(len(x), np.int32)


def test_tau_halving_on_divergent_newton():
    x0 = np.array([[0.01, 0, 0]])
    x, ok = project(_Overshoot(), x0, 1.0, tol_rel=1e-3, max_sweeps=60)
    assert abs(x[0, 0]) < abs(x0[0, 0])
    # without damping Newton on t^(1/3) doubles |t| at every step; with it the iterate shrinks
    assert ok[0] or abs(x[0, 0]) < 1e-4


def test_bad_arguments():
    f = Sphere([0, 0, 0], 1)
    with pytest.raises(ValueError, match="size"):
        project(f, np.zeros((2, 3)), [0.1, 0.1, 0.1])
    with pytest.raises(ValueError, match="size"):
        project(f, np.zeros((2, 3)), 0.0)


BENCH = Path(__file__).resolve().parents[3] / "shared" / "bench"


@pytest.mark.parametrize("case", [f"D{i}" for i in range(1, 8)])
def test_benchmarks_from_half_a_size(case):
    path = BENCH / f"{case}.json"
    if not path.exists():
        pytest.skip("benchmark files not available")
    job = json.loads(path.read_text())
    f = compile_domain(job["domain"])
    size = 1.2 * job["sizing"]["h"]
    lo, hi = f.bounds()
    x0 = np.random.default_rng(3).uniform(lo - size, hi + size, size=(40_000, 3))
    x0 = x0[np.abs(f(x0)) < 0.5 * size]
    x, ok = project(f, x0, size)
    assert len(x0) > 1000 and ok.all()
    assert np.max(np.abs(f(x))) <= 1e-3 * size * 1.6  # |g| <= 1.6 for the D4/D5 twist
