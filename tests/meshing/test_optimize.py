"""Variational optimization (ALGORITHM.md section 7): the element functional and its derivatives,
slip boundary conditions, untangling and the two solvers."""

from __future__ import annotations

import numpy as np
import pytest

from meshing import optimize as opt
from meshing.quality import tet_volumes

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


def _fd_derivatives(X, s, eps, h=1e-6):
    """Central differences of the energy (gradient) and of the analytic gradient (Hessian)."""
    m = X.shape[0]
    G = np.zeros((m, 4, 3))
    H = np.zeros((m, 12, 12))
    for a in range(4):
        for i in range(3):
            Xp, Xm = X.copy(), X.copy()
            Xp[:, a, i] += h
            Xm[:, a, i] -= h
            G[:, a, i] = (opt.element_energy(Xp, s, eps) - opt.element_energy(Xm, s, eps)) / (2 * h)
            gp = opt.element_derivatives(Xp, s, eps, hessian="none")[1]
            gm = opt.element_derivatives(Xm, s, eps, hessian="none")[1]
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
