"""Variational optimization (ALGORITHM.md section 7): the element functional and its derivatives,
slip boundary conditions, untangling and the two solvers."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from meshing import generate
from meshing import optimize as opt
from meshing.compile import compile_domain
from meshing.errors import MeshingError
from meshing.quality import dihedral_angles, tet_volumes
from meshing.sizing import sizing_from_spec

# ---------------------------------------------------------------------------------------------
# the element functional


def _random_tets(rng, m, inverted):
    """(m, 4, 3) random tets with sizes (m,); with ``inverted`` about half have det < 0."""
    X = rng.normal(size=(3 * m, 4, 3))
    s = rng.uniform(0.5, 2.0, 3 * m)
    d = np.linalg.det(opt.element_jacobians(X, s))
    # away from the barrier at eps = 0 (central differences need |d| well above h)
    keep = np.flatnonzero(np.abs(d) > 0.05)[:m]
    X, s, d = X[keep], s[keep], d[keep]
    if not inverted:
        X[d < 0] = X[d < 0][:, [1, 0, 2, 3]]
    return X, s


def _fd_derivatives(X, s, eps, h=1e-6, power=1.0):
    """Central differences of the energy (gradient) and of the analytic gradient (Hessian)."""
    m = X.shape[0]
    G = np.zeros((m, 4, 3))
    H = np.zeros((m, 12, 12))
    for a in range(4):
        for i in range(3):
            Xp, Xm = X.copy(), X.copy()
            Xp[:, a, i] += h
            Xm[:, a, i] -= h
            ep = opt.element_energy(Xp, s, eps, power=power)
            em = opt.element_energy(Xm, s, eps, power=power)
            G[:, a, i] = (ep - em) / (2 * h)
            gp = opt.element_derivatives(Xp, s, eps, hessian="none", power=power)[1]
            gm = opt.element_derivatives(Xm, s, eps, hessian="none", power=power)[1]
            H[:, :, 3 * a + i] = ((gp - gm) / (2 * h)).reshape(m, 12)
    return G, H


@pytest.mark.parametrize(("eps", "inverted"), [(0.0, False), (0.3, True), (1.0, True)])
def test_derivatives_match_finite_differences(eps, inverted):
    rng = np.random.default_rng(7)
    X, s = _random_tets(rng, 200, inverted)
    if inverted:
        d = np.linalg.det(opt.element_jacobians(X, s))
        assert np.count_nonzero(d < 0) > 50
    E, G, H = opt.element_derivatives(X, s, eps, hessian="exact")
    assert np.all(np.isfinite(E))
    G_fd, H_fd = _fd_derivatives(X, s, eps)
    # per-tet scale: the largest entry of each tet's gradient / Hessian
    gscale = np.abs(G).reshape(len(X), -1).max(axis=1)[:, None, None]
    hscale = np.abs(H).reshape(len(X), -1).max(axis=1)[:, None, None]
    np.testing.assert_allclose(G / gscale, G_fd / gscale, rtol=0, atol=5e-8)
    np.testing.assert_allclose(H / hscale, H_fd / hscale, rtol=0, atol=5e-8)
    np.testing.assert_allclose(H, H.transpose(0, 2, 1), rtol=0, atol=1e-9 * hscale.max())


@pytest.mark.parametrize("eps", [0.0, 0.3])
def test_element_gradients_sum_to_zero(eps):
    """Translation invariance: the four vertex gradients of every tet cancel."""
    rng = np.random.default_rng(3)
    X, s = _random_tets(rng, 300, eps > 0)
    _, G, H = opt.element_derivatives(X, s, eps)
    scale = np.abs(G).max(axis=(1, 2))[:, None]
    np.testing.assert_allclose(G.sum(axis=1) / scale, 0.0, rtol=0, atol=1e-12)
    # and a rigid translation is in the null space of the (projected) Hessian
    t = np.tile(rng.normal(size=3), 4)
    hs = np.abs(H).max(axis=(1, 2))[:, None]
    np.testing.assert_allclose(H @ t / hs, 0.0, rtol=0, atol=1e-10)


def test_regular_tet_is_the_minimum():
    S = np.eye(3)[None]
    np.testing.assert_allclose(opt.phi_value(S), [1.0], rtol=0, atol=1e-15)
    phi, grad = opt.phi_gradient(S)
    np.testing.assert_allclose(grad, 0.0, rtol=0, atol=1e-15)
    lam = np.linalg.eigvalsh(opt.phi_hessian(S))
    assert lam.min() >= -1e-14
    # in vertex space: the regular tet with edge s at the target s
    s = np.array([0.7])
    X = (s[0] * opt.H1.T @ np.eye(3))[None]
    X = np.concatenate([np.zeros((1, 1, 3)), X], axis=1)
    E, G, Hv = opt.element_derivatives(X, s)
    np.testing.assert_allclose(E, opt.UNIT_VOLUME * s**3, rtol=1e-14)
    np.testing.assert_allclose(G, 0.0, rtol=0, atol=1e-15)
    # any nearby tet, also rotated, scaled or sheared, is worse
    rng = np.random.default_rng(5)
    P = X + 0.01 * rng.normal(size=(500, 4, 3))
    assert np.all(opt.element_energy(P, np.full(500, s[0])) > E[0])


def test_phi_is_one_at_similarities_only_for_unit_volume():
    rng = np.random.default_rng(2)
    Q, _ = np.linalg.qr(rng.normal(size=(50, 3, 3)))
    Q[np.linalg.det(Q) < 0, :, 0] *= -1
    np.testing.assert_allclose(opt.phi_value(Q), 1.0, rtol=0, atol=1e-12)
    # a scaled rotation keeps nu = 1 but not mu
    phi = opt.phi_value(1.3 * Q)
    d = 1.3**3
    np.testing.assert_allclose(phi, opt.THETA * (d + 1 / d) / 2 + (1 - opt.THETA), rtol=1e-12)


def test_regularized_volume_term_is_bounded_below():
    """C5: (d^2 + 1) / (2 chi) stays positive where the literal (1/chi + d)/2 is not."""
    d = -np.logspace(-3, 4, 50)
    for eps in (0.1, 1.0, 3.0):
        c, c1, c2 = opt.chi(d, eps)
        assert np.all(c > 0) and np.all(c1 > 0) and np.all(c2 > 0)
        r = np.sqrt(eps**2 + d**2)
        np.testing.assert_allclose(c, (d + r) / 2, rtol=1e-6, atol=1e-300)
        S = np.cbrt(d)[:, None, None] * np.eye(3)
        assert np.all(opt.phi_value(S, eps) > 0)
    # the literal substitution (1/chi + d)/2 of the OCR text at eps = 3, d = -1e4
    c = opt.chi(np.array([-1e4]), 3.0)[0]
    assert (1 / c[0] - 1e4) / 2 < -2e3
    # eps = 0 is the barrier: no finite value at or below det = 0
    assert np.all(np.isinf(opt.phi_value(np.array([np.diag([1.0, 1.0, -1e-3]), np.zeros((3, 3))]))))


@pytest.mark.parametrize("eps", [0.0, 0.5])
def test_analytic_psd_projection_equals_eigh(eps):
    rng = np.random.default_rng(11)
    X, s = _random_tets(rng, 300, eps > 0)
    S = opt.element_jacobians(X, s)
    A = opt.phi_hessian_psd(S, eps)
    B = opt.psd_project_eigh(opt.phi_hessian(S, eps))
    scale = np.abs(B).max(axis=(1, 2))[:, None, None]
    np.testing.assert_allclose(A / scale, B / scale, rtol=0, atol=1e-11)
    assert np.linalg.eigvalsh(A).min() >= -1e-10 * scale.max()
    # the same in vertex space, reduced to random sliding bases (one with a zero column)
    L = np.linalg.qr(rng.normal(size=(300, 4, 3, 3)))[0]
    L[:, 1, :, 2] = 0.0
    H1 = opt.element_derivatives(X, s, eps, hessian="psd", bases=L)[2]
    H2 = opt.element_derivatives(X, s, eps, hessian="eigh", bases=L)[2]
    hs = np.abs(H2).max(axis=(1, 2))[:, None, None]
    np.testing.assert_allclose(H1 / hs, H2 / hs, rtol=0, atol=1e-11)


def test_target_sizes_match_the_volume():
    rng = np.random.default_rng(4)
    points = rng.normal(size=(30, 3))
    from scipy.spatial import Delaunay

    tets = Delaunay(points).simplices.astype(np.int64)
    vol6 = 6.0 * tet_volumes(points, tets)
    tets[vol6 < 0] = tets[vol6 < 0][:, [1, 0, 2, 3]]
    h = rng.uniform(0.5, 1.5, len(tets))
    s = opt.target_sizes(points, tets, h)
    np.testing.assert_allclose(opt.UNIT_VOLUME * np.sum(s**3), np.abs(vol6).sum() / 6, rtol=1e-12)
    np.testing.assert_allclose(s / h, s[0] / h[0], rtol=1e-12)


@pytest.mark.parametrize("power", [4.0, 16.0])
def test_powered_energy_derivatives_match_finite_differences(power):
    """The sharpening phase's ``w phi^p``: gradient and (exact) Hessian against differences."""
    rng = np.random.default_rng(5)
    X, s = _random_tets(rng, 100, False)
    # moderate distortion, so that phi^p stays in a range where differences are accurate
    S = opt.element_jacobians(X, s)
    keep = opt.phi_value(S) < 3.0
    X, s = X[keep], s[keep]
    assert len(X) > 10
    E, G, H = opt.element_derivatives(X, s, hessian="exact", power=power)
    np.testing.assert_allclose(E, opt.element_energy(X, s, power=power), rtol=1e-13)
    m = len(X)
    G_fd, H_fd = _fd_derivatives(X, s, 0.0, power=power)
    gscale = np.abs(G).reshape(m, -1).max(axis=1)[:, None, None]
    hscale = np.abs(H).reshape(m, -1).max(axis=1)[:, None, None]
    np.testing.assert_allclose(G / gscale, G_fd / gscale, rtol=0, atol=1e-7)
    np.testing.assert_allclose(H / hscale, H_fd / hscale, rtol=0, atol=1e-7)
    # the projected Hessian stays PSD
    Hp = opt.element_derivatives(X, s, power=power)[2]
    assert np.linalg.eigvalsh(Hp).min() >= -1e-9 * np.abs(Hp).max()


def test_regular_tet_is_a_stationary_point_with_only_rotations_free():
    """At S = I the gradient vanishes and the Hessian is PSD with exactly the three rotations
    (twists) in its null space; any other small change of S raises phi."""
    S = np.eye(3)[None]
    _, grad = opt.phi_gradient(S)
    np.testing.assert_allclose(grad, 0.0, atol=1e-14)
    lam = np.linalg.eigvalsh(opt.phi_hessian(S)[0])
    assert np.count_nonzero(np.abs(lam) < 1e-12) == 3
    assert lam.min() > -1e-12 and np.sort(lam)[3] > 0.1
    rng = np.random.default_rng(2)
    D = rng.normal(size=(500, 3, 3)) * 1e-2
    sym = 0.5 * (D + D.transpose(0, 2, 1))
    assert np.all(opt.phi_value(np.eye(3) + sym) > 1.0)
    # and in vertex space: the regular tet of the target size is where a free vertex goes
    s = 0.7
    reg = np.array(
        [[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0], [0.5, np.sqrt(3) / 6, np.sqrt(2 / 3)]]
    )
    X = (s * reg)[None]
    _, G, _ = opt.element_derivatives(X, np.array([s]))
    np.testing.assert_allclose(G, 0.0, atol=1e-13)


def test_free_vertex_of_a_symmetric_star_returns_to_the_centre():
    """Four tets around one interior vertex of a regular tet (boundary fixed): the optimizer
    brings the displaced interior vertex back to the centroid, the minimum by symmetry."""
    reg = np.array(
        [[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0], [0.5, np.sqrt(3) / 6, np.sqrt(2 / 3)]]
    )
    centre = reg.mean(axis=0)
    points = np.vstack([reg, centre + [0.08, -0.05, 0.06]])
    tets = np.array([[4, 1, 2, 3], [0, 4, 2, 3], [0, 1, 4, 3], [0, 1, 2, 4]])
    assert np.all(tet_volumes(points, tets) > 0)
    res = opt.optimize_mesh(points, tets, None, 0.6, boundary="fixed", sharpen=False)
    np.testing.assert_allclose(res.points[:4], reg, atol=0)
    np.testing.assert_allclose(res.points[4], centre, atol=1e-6)
    assert res.stats["F_after"] < res.stats["F_before"]


# ---------------------------------------------------------------------------------------------
# optimize_mesh on a real mesh: D2 (cube minus ball) at a coarse h

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"
H_COARSE = 0.2


def _job(case: str, h: float) -> dict:
    path = EXAMPLES / f"{case}.json"
    if not path.exists():
        path = next(EXAMPLES.glob(f"{case}_*.json"))
    job = json.loads(path.read_text())
    job.setdefault("options", {})
    job["sizing"]["h"] = h
    job["options"]["optimize"] = False
    return job


@pytest.fixture(scope="module")
def d2():
    """The self-organized, not optimized, D2 mesh at h = 0.2 with its implicit function."""
    result = generate(_job("D2", H_COARSE))
    assert result.report["optimized"] is False
    f = compile_domain(result.job.domain)
    sizing = sizing_from_spec(result.job.sizing)
    return result, f, sizing


@pytest.fixture(scope="module")
def d2_slip(d2):
    result, f, sizing = d2
    calls = []
    res = opt.optimize_mesh(
        result.points,
        result.tets,
        f,
        sizing,
        faces=result.faces,
        progress=lambda k, total, info: calls.append((k, total, dict(info))),
    )
    return res, calls


def _distance_to_u0(f, x):
    u, g = f.eval(x)
    return np.abs(u) / np.linalg.norm(g, axis=1)


def _d2_constraints(x, tol):
    """(p, 5) bool: which of the D2 surfaces x lies on (x=+-1, y=+-1, z=+-1, the ball)."""
    on = [np.isclose(np.abs(x[:, i]), 1.0, atol=tol, rtol=0) for i in range(3)]
    on.append(np.isclose(np.linalg.norm(x - 1.0, axis=1), 1.2, atol=tol, rtol=0))
    return np.stack(on, axis=1)


def test_slip_keeps_vertices_on_their_surface_edge_and_corner(d2, d2_slip):
    result, f, _ = d2
    res, _ = d2_slip
    h = H_COARSE
    Z, kind = res.points, res.kind
    b = np.unique(result.faces)
    # every boundary vertex ends on u = 0 (projection tolerance 1e-3 M f)
    assert _distance_to_u0(f, Z[b]).max() < 2e-3 * h
    face, edge, fixed = (np.flatnonzero(kind == k) for k in (opt.FACE, opt.EDGE, opt.FIXED))
    assert len(face) > 100 and len(edge) > 30 and len(fixed) >= 4
    assert set(np.flatnonzero(kind != opt.INTERIOR)) == set(b)
    # sliding happened: face and edge vertices moved a fair share of h
    moved = np.linalg.norm(Z - result.points, axis=1) / h
    assert np.percentile(moved[face], 90) > 0.02 and np.percentile(moved[edge], 90) > 0.02
    # edge vertices end on two of the surfaces, corners on three, and corners stay where the
    # classification snapped them
    on = _d2_constraints(Z, 2e-3 * h).sum(axis=1)
    assert np.all(on[edge] >= 2)
    size = opt.F_SCALE * h * np.ones(len(Z))
    mask = np.zeros(len(Z), dtype=bool)
    mask[b] = True
    snapped, cons, _, _ = opt.classify_boundary(
        f, result.points, result.tets, result.faces, mask, size
    )
    np.testing.assert_array_equal(cons.kind, kind)
    corners = np.flatnonzero((kind == opt.FIXED) & (cons.nref == 3))
    assert len(corners) == res.stats["vertices"]["corner"] >= 4
    assert np.all(on[corners] >= 3)
    np.testing.assert_array_equal(Z[fixed], snapped[fixed])


def test_slip_reaches_a_valid_better_mesh_and_reports_progress(d2, d2_slip):
    result, _, _ = d2
    res, calls = d2_slip
    st = res.stats
    assert st["inverted_after"] == 0
    # at this coarse h (5 tets across the cube) the fidelity guards leave some angles out of
    # the benchmark's 18 / 150 band; the benchmark h is measured by bench/run.py
    assert st["min_dihedral_after"] > max(st["min_dihedral_before"], 15.0)
    assert st["max_dihedral_after"] < min(st["max_dihedral_before"], 160.0)
    assert st["F_after"] < st["F_before"]
    dih = dihedral_angles(res.points, res.tets)
    assert dih.min() == pytest.approx(st["min_dihedral_after"])
    # progress: once per iteration, in order, with the documented fields
    assert [c[0] for c in calls] == list(range(1, st["iterations"] + 1))
    assert all(c[1] >= st["iterations"] for c in calls)
    info = calls[-1][2]
    assert {"phase", "F", "eps", "min_dihedral", "max_dihedral", "inverted", "tau"} <= set(info)
    assert info["inverted"] == 0
    # the final edge removal ran: no interior edge of a tet below its floor is left to remove
    from meshing.flips import FlipStats, remove_edges

    assert st["edges_removed_after"]["tets_before"] == len(res.tets) + (
        st["edges_removed_after"]["tets_before"] - st["edges_removed_after"]["tets_after"]
    )
    again = FlipStats()
    remove_edges(res.points, res.tets, opt.FINAL_FLIP_FLOOR, stats=again)
    assert again.removed == 0
    # volume and boundary are kept
    v0, v1 = (
        tet_volumes(result.points, result.tets).sum(),
        tet_volumes(res.points, res.tets).sum(),
    )
    assert abs(v1 - v0) / v0 < 0.005


def test_fixed_boundary_does_not_move(d2):
    result, f, sizing = d2
    res = opt.optimize_mesh(
        result.points, result.tets, f, sizing, boundary="fixed", faces=result.faces
    )
    b = np.unique(result.faces)
    np.testing.assert_array_equal(res.points[b], result.points[b])
    assert np.all(res.kind[b] == opt.FIXED)
    inner = np.setdiff1d(np.arange(len(result.points)), b)
    assert np.abs(res.points[inner] - result.points[inner]).max() > 1e-3
    st = res.stats
    assert st["inverted_after"] == 0 and st["F_after"] < st["F_before"]
    assert st["min_dihedral_after"] > st["min_dihedral_before"]


@pytest.mark.parametrize("method", ["newton", "block"])
def test_both_solvers_reduce_F_to_a_valid_mesh(d2, method):
    result, f, sizing = d2
    res = opt.optimize_mesh(
        result.points, result.tets, f, sizing, faces=result.faces, method=method, sharpen=False
    )
    st = res.stats
    assert st["method"] == method
    assert st["inverted_after"] == 0
    assert st["F_after"] < st["F_before"]
    assert st["min_dihedral_after"] > max(st["min_dihedral_before"], 10.0)
    assert st["iterations"] >= 2


def test_cancel_raises_canceled(d2):
    result, f, sizing = d2
    with pytest.raises(MeshingError) as err:
        opt.optimize_mesh(result.points, result.tets, f, sizing, cancel=lambda: True)
    assert err.value.code == "canceled"


def _displaced(result, h, seed=1):
    """Interior vertices moved at random by up to 0.6 h."""
    rng = np.random.default_rng(seed)
    inner = np.setdiff1d(np.arange(len(result.points)), np.unique(result.faces))
    d = rng.normal(size=(len(inner), 3))
    d *= (0.6 * h * rng.uniform(0.0, 1.0, len(inner)) / np.linalg.norm(d, axis=1))[:, None]
    points = result.points.copy()
    points[inner] += d
    return points


def _untangle(result, f, sizing, h, at_least):
    points = _displaced(result, h)
    inverted = np.count_nonzero(tet_volumes(points, result.tets) <= 0)
    assert inverted >= at_least
    res = opt.optimize_mesh(points, result.tets, f, sizing, faces=result.faces)
    st = res.stats
    assert st["inverted_before"] == inverted
    assert st["eps_schedule"][0] > 0  # the continuation ran
    assert st["inverted_after"] == 0
    assert np.all(tet_volumes(res.points, res.tets) > 0)
    assert st["min_dihedral_after"] >= 15.0
    return st


def test_untangles_randomly_displaced_interior_vertices(d2):
    result, f, sizing = d2
    _untangle(result, f, sizing, H_COARSE, at_least=30)


@pytest.mark.slow
def test_untangles_randomly_displaced_interior_vertices_at_benchmark_h():
    result = generate(_job("D2", 0.12))
    f = compile_domain(result.job.domain)
    _untangle(result, f, sizing_from_spec(result.job.sizing), 0.12, at_least=200)


def test_pipeline_optimizes_by_default_and_reports_before_after():
    job = _job("D2", 0.25)
    del job["options"]["optimize"]
    events = []
    result = generate(job, progress=events.append)
    rep = result.report
    assert rep["optimized"] is True
    o = rep["optimization"]
    assert o["accepted"] and o["rejected"] is None
    assert o["dihedral_min_after_deg"] > o["dihedral_min_before_deg"]
    assert rep["dihedral_min_deg"] == pytest.approx(o["dihedral_min_after_deg"])
    assert o["iterations"] >= 1 and o["time_s"] > 0 and o["method"] == "newton"
    assert rep["stages"]["optimize"]["time_s"] == o["time_s"]
    assert rep["n_inverted_tets"] == 0
    after = o["fidelity_after"]
    assert after["inverted"] == 0 and after["proximity_max_h"] < 0.05
    opt_events = [e for e in events if e.stage == "optimize"]
    assert len(opt_events) >= 3
    assert all(0.85 <= e.fraction <= 0.95 for e in opt_events)
    fractions = [e.fraction for e in events]
    assert fractions == sorted(fractions)


# ---------------------------------------------------------------------------------------------
# crease chains, chord splits and corners (the referee's sharp-edge recovery after optimizing)

CYLINDER = {"type": "cylinder", "center": [0, 0, 0], "axis": [0, 0, 1], "radius": 0.3,
            "height": 0.6}  # fmt: skip
H_CYL = 0.12


@pytest.fixture(scope="module")
def cylinder():
    """A self-organized cylinder (two circular creases of radius 2.5 h), classified."""
    job = {"version": 1, "domain": CYLINDER, "sizing": {"h": H_CYL}, "options": {"optimize": False}}
    result = generate(job)
    f = compile_domain(result.job.domain)
    size = opt.F_SCALE * H_CYL * np.ones(len(result.points))
    mask = np.zeros(len(result.points), dtype=bool)
    mask[result.faces.ravel()] = True
    Z, cons, _, corners = opt.classify_boundary(
        f, result.points, result.tets, result.faces, mask, size
    )
    return result, f, Z, cons, size


def _rim_chords(Z, faces, cons):
    """Boundary edges between two edge vertices, their midpoints' distance to the rim (z = +-0.3,
    r = 0.3) and the edges."""
    e = np.unique(np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    e = e[(cons.kind[e] == opt.EDGE).all(axis=1)]
    mid = Z[e].mean(axis=1)
    r = np.hypot(mid[:, 0], mid[:, 1])
    return np.hypot(r - 0.3, np.abs(mid[:, 2]) - 0.3), e


def test_chords_that_miss_their_crease_are_split_onto_it(cylinder, monkeypatch):
    result, f, Z, cons, size = cylinder
    from meshing.quality import boundary_faces, surface_check

    dev0, e0 = _rim_chords(Z, result.faces, cons)
    assert len(e0) > 20
    tol = 0.02  # below the sagitta of most rim chords (about 0.04 M f at this h)
    delta = 0.5 * float(size.max())
    Z2, tets2, faces2, cons2, size2, k = opt.split_crease_chords(
        Z, result.tets, result.faces, cons, f, size, delta, tol=tol
    )
    n = len(Z)
    assert k == len(Z2) - n >= 10 and len(cons2.kind) == len(size2) == len(Z2)
    np.testing.assert_array_equal(Z2[:n], Z)  # the old points stay, the new ones come last
    x_new = Z2[n:]
    # the new points are edge vertices exactly on the rim (both pieces: wall and cap)
    r = np.hypot(x_new[:, 0], x_new[:, 1])
    assert np.abs(r - 0.3).max() < 1e-3 * H_CYL and np.abs(np.abs(x_new[:, 2]) - 0.3).max() < 1e-3
    assert np.all(cons2.kind[n:] == opt.EDGE) and np.all(cons2.nref[n:] == 2)
    # each split chord became two tets per tet around it; all positive, the surface still closed
    assert len(tets2) > len(result.tets)
    assert (tet_volumes(Z2, tets2) > 0).all()
    # no new tet with three crease vertices is a sliver (no crease move could open it); the
    # others are the optimizer's: here no split makes one, so no floor refuses any
    new = tets2[(tets2 >= n).any(axis=1)]
    three = (cons2.nref[new] >= 2).sum(axis=1) >= 3
    assert (dihedral_angles(Z2, new[three]).min(axis=1, initial=90.0) >= opt.CHORD_MIN_DEG).all()
    assert dihedral_angles(Z2, new[~three]).min() < 90.0
    monkeypatch.setattr(opt, "CHORD_MIN_DEG", 90.0)
    *_, k90 = opt.split_crease_chords(Z, result.tets, result.faces, cons, f, size, delta, tol=tol)
    assert k90 == k
    # the faces returned are the boundary of the new tets
    np.testing.assert_array_equal(
        np.unique(np.sort(faces2, axis=1), axis=0),
        np.unique(np.sort(boundary_faces(tets2)[0], axis=1), axis=0),
    )
    sc = surface_check(faces2, len(Z2))
    assert sc["closed"] and sc["manifold"] and sc["euler"] == 2
    # the rim is followed better: the worst chord misses it by less, and the volume came closer
    dev2, _ = _rim_chords(Z2, faces2, cons2)
    assert dev2.max() < dev0.max()
    exact = np.pi * 0.3**2 * 0.6
    assert abs(tet_volumes(Z2, tets2).sum() - exact) < abs(
        tet_volumes(Z, result.tets).sum() - exact
    )
    # with the default tolerance (0.08 M f) no chord of this mesh is split: they all lie closer
    *_, k0 = opt.split_crease_chords(Z, result.tets, result.faces, cons, f, size, delta)
    assert k0 == 0 and dev0.max() < opt.CHORD_REL * opt.F_SCALE * H_CYL


def test_a_vertex_on_a_crease_chain_is_held_on_the_crease(d2):
    """A crease vertex pushed off its edge by more than CREASE_REL (along its face) stays an edge
    vertex when its two sharp-edge neighbours are edge vertices of the same two pieces."""
    result, f, _ = d2
    h = H_COARSE
    size = opt.F_SCALE * h * np.ones(len(result.points))
    mask = np.zeros(len(result.points), dtype=bool)
    mask[result.faces.ravel()] = True
    P, cons, _, _ = opt.classify_boundary(f, result.points, result.tets, result.faces, mask, size)
    from meshing.quality import sharp_edges

    se = sharp_edges(P, result.faces, opt.SHARP_ANGLE)
    # an edge vertex of a crease x = +-1, y = +-1 of the cube (away from the ball and the
    # corners) between two edge vertices
    on = _d2_constraints(P, 1e-3 * h)
    nbrs = {v: set() for v in range(len(P))}
    for a, b in se:
        nbrs[a].add(b)
        nbrs[b].add(a)
    cand = [
        v
        for v in np.flatnonzero((cons.kind == opt.EDGE) & on[:, 0] & on[:, 1] & ~on[:, 3])
        if len(nbrs[v]) == 2 and all(cons.kind[w] == opt.EDGE for w in nbrs[v])
        and abs(P[v, 2]) < 0.7
    ]  # fmt: skip
    assert cand
    v = cand[0]
    sx, sy = np.sign(P[v, 0]), np.sign(P[v, 1])
    # push it off the crease along the face x = sx by 0.15 M f
    P = P.copy()
    P[v, 1] -= sy * 0.15 * size[v]
    X, cons2, _, _ = opt.classify_boundary(f, P, result.tets, result.faces, mask, size)
    assert cons2.kind[v] == opt.EDGE
    assert abs(X[v, 0] - sx) < 1e-3 * h and abs(X[v, 1] - sy) < 1e-3 * h
    # without the chain rule the 0.15 M f gap (over CREASE_REL) leaves it a face vertex
    saved = opt.CHAIN_REL
    try:
        opt.CHAIN_REL = 0.0
        _, cons3, _, _ = opt.classify_boundary(f, P, result.tets, result.faces, mask, size)
    finally:
        opt.CHAIN_REL = saved
    assert cons3.kind[v] == opt.FACE


def test_a_corner_that_lost_its_vertex_gets_the_nearest_crease_vertex_back(d2):
    """restore_corners puts a demoted corner vertex 0.02 M f along its crease back on the corner,
    and leaves one 0.2 M f away (over RESTORE_REL) where it is."""
    result, f, _ = d2
    h = H_COARSE
    P = result.points
    size = opt.F_SCALE * h * np.ones(len(P))
    mask = np.zeros(len(P), dtype=bool)
    mask[result.faces.ravel()] = True
    Z, cons, _, corners = opt.classify_boundary(f, P, result.tets, result.faces, mask, size)
    assert corners.x.shape[0] >= 4
    held = np.flatnonzero((cons.kind == opt.FIXED) & (cons.nref == 3))
    c = held[0]
    k = int(np.argmin(np.linalg.norm(corners.x - Z[c], axis=1)))
    np.testing.assert_allclose(corners.x[k], Z[c])
    # demote it to an edge vertex a little way along one of its creases, as a twin's snap does
    lost = cons.subset(np.arange(len(Z)))
    lost.kind[c], lost.nref[c] = opt.EDGE, 2
    lost.leaf[c, 2] = -1
    direction = opt._unit(np.cross(cons.nrm[c, 0], cons.nrm[c, 1]))
    for step, back in ((0.02, True), (0.2, False)):
        # along the crease into the body (the other way leaves the domain: u > 0)
        plus, minus = Z[c] + step * size[c] * direction, Z[c] - step * size[c] * direction
        Zl = Z.copy()
        Zl[c] = plus if f(plus[None])[0] < f(minus[None])[0] else minus
        Zr, cr, done = opt.restore_corners(Zl, result.tets, lost, corners, size)
        assert done == int(back)
        if back:
            np.testing.assert_allclose(Zr[c], corners.x[k])
            assert cr.kind[c] == opt.FIXED and cr.nref[c] == 3
            assert lost.kind[c] == opt.EDGE  # the input is not modified
        else:
            np.testing.assert_array_equal(Zr, Zl)
