"""The numba kernels of the optimizer (meshing.kernels.tet_energies, tet_gradients,
tet_jacobians, tet_scaling_systems, tet_psd_hessians) against the numpy reference of
meshing.optimize: energies, gradients and PSD Hessians equal bit for bit (``np.array_equal``),
on well-shaped, sliver, needle, near-regular, flat and inverted tets."""

from __future__ import annotations

import numpy as np
import pytest

from meshing import kernels
from meshing import optimize as opt

EPS64 = np.finfo(np.float64).eps


def _same(a, b, equal_nan: bool = False) -> bool:
    """Equal bit for bit, as on the machine the kernels were written on; elsewhere (another
    CPU picks other OpenBLAS and einsum SIMD kernels, whose rounding the kernels follow) equal to
    within 1e-12 relative (plus 1e-15 of the array's largest entry), with the same non-finite
    entries."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return False
    if np.array_equal(a, b, equal_nan=equal_nan):
        return True
    fa, fb = np.isfinite(a), np.isfinite(b)
    if not np.array_equal(fa, fb) or not np.array_equal(a[~fa], b[~fb], equal_nan=equal_nan):
        return False
    scale = float(np.abs(b[fb]).max(initial=0.0))
    tol = 1e-12 * np.abs(b[fb]) + 1e-15 * scale
    return bool(np.all(np.abs(a[fa] - b[fb]) <= tol))


def _tets(seed: int, m: int = 600):
    """(m', 4, 3) tets and sizes (m',): well-shaped, slivers, needles, caps, near-regular and
    exactly regular ones (repeated singular values), about half of each kind inverted."""
    rng = np.random.default_rng(seed)
    reg = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.5, np.sqrt(3) / 2, 0.0],
                    [0.5, np.sqrt(3) / 6, np.sqrt(2.0 / 3.0)]])  # fmt: skip
    parts = [rng.normal(size=(m, 4, 3))]
    base = rng.normal(size=(m, 4, 3))
    for t in (1e-2, 1e-4, 1e-6):  # slivers: the fourth vertex near the others' plane
        X = base.copy()
        X[:, 3] = X[:, :3].mean(axis=1) + t * rng.normal(size=(m, 3))
        parts.append(X)
    for t in (1e-3, 1e-5):  # needles: three vertices near a line
        X = base.copy()
        X[:, 2] = 0.5 * (X[:, 0] + X[:, 1]) + t * rng.normal(size=(m, 3))
        X[:, 3] = 0.3 * X[:, 0] + 0.7 * X[:, 1] + t * rng.normal(size=(m, 3))
        parts.append(X)
    Q = np.linalg.qr(rng.normal(size=(m, 3, 3)))[0]
    sc = rng.uniform(0.5, 2.0, (m, 1, 1))
    near = reg[None] @ Q.transpose(0, 2, 1) * sc
    parts.append(near + 1e-9 * rng.normal(size=near.shape))
    parts.append(reg[None] @ Q.transpose(0, 2, 1) * sc)
    X = np.concatenate(parts)
    X += rng.normal(size=(X.shape[0], 1, 3))  # translated away from the origin
    flip = rng.random(X.shape[0]) < 0.5
    X[flip] = X[flip][:, [1, 0, 2, 3]]
    s = rng.uniform(0.5, 2.0, X.shape[0])
    return X, s


def _bases(seed: int, m: int):
    """(m, 4, 3, 3): identity (interior), tangent planes (face: a zero column), edge lines
    (two zero columns) and fixed vertices (zero), mixed within tets; a third of the tets all
    interior."""
    rng = np.random.default_rng(seed)
    L = np.linalg.qr(rng.normal(size=(m, 4, 3, 3)))[0]
    kind = rng.integers(0, 4, size=(m, 4))
    kind[::3] = 0
    for k in range(1, 4):
        L[..., 3 - k :][kind == k] = 0.0
    L[kind == 0] = np.eye(3)
    return L


CASES = [(0.0, False), (0.0, True), (0.3, True), (1e-3, True)]
"""(eps, inverted allowed): at eps = 0 an inverted tet has an infinite energy (the barrier)."""

HESSIAN_CASES = [c for c in CASES if c != (0.0, True)]


def _case(seed, eps, inverted):
    X, s = _tets(seed)
    d = np.linalg.det(opt.element_jacobians(X, s))
    if not inverted:
        X[d < 0] = X[d < 0][:, [1, 0, 2, 3]]
    return X, s


@pytest.mark.parametrize(("eps", "inverted"), CASES)
@pytest.mark.parametrize("power", [1.0, 4.0, 16.0])
def test_energies_and_gradients_equal_the_numpy_reference_bit_for_bit(eps, inverted, power):
    X, s = _case(1, eps, inverted)
    E0, G0, _ = opt.element_derivatives_numpy(X, s, eps, hessian="none", power=power)
    E1, G1, phi = kernels.tet_gradients(X, s, opt._BREF, opt.UNIT_VOLUME, eps, opt.THETA, power)
    assert _same(E1, E0, equal_nan=True)
    assert _same(G1, G0, equal_nan=True)
    assert _same(phi, opt.phi_value(opt.element_jacobians(X, s), eps))
    E2 = kernels.tet_energies(X, s, opt._BREF, opt.UNIT_VOLUME, eps, opt.THETA, power)
    assert _same(E2, opt.element_energy_numpy(X, s, eps, power=power), equal_nan=True)
    # the wrappers of optimize
    assert _same(opt.element_energy(X, s, eps, power=power), E2, equal_nan=True)
    E3, G3, H3 = opt.element_derivatives(X, s, eps, hessian="none", power=power)
    assert H3 is None and _same(E3, E0) and _same(G3, G0, equal_nan=True)
    if eps > 0:
        assert np.all(np.isfinite(E1)) and np.count_nonzero(np.linalg.det(
            opt.element_jacobians(X, s)) < 0) > 500  # fmt: skip
    # the test can tell: a gradient one ulp off is not equal
    G_bad = G1.copy()
    G_bad[7, 1, 2] = np.nextafter(G_bad[7, 1, 2], np.inf)
    assert not np.array_equal(G_bad, G0)
    G_bad = G1.copy()
    G_bad.flat[np.nanargmax(np.where(np.isfinite(G1), np.abs(G1), 0.0))] *= 1.0 + 1e-9
    assert not _same(G_bad, G0)


@pytest.mark.parametrize(("eps", "inverted"), HESSIAN_CASES)
@pytest.mark.parametrize("power", [1.0, 8.0])
@pytest.mark.parametrize("reduced", [False, True])
def test_psd_hessians_equal_the_numpy_reference_bit_for_bit(eps, inverted, power, reduced):
    X, s = _case(2, eps, inverted)
    m = X.shape[0]
    L = _bases(3, m) if reduced else None
    E0, G0, H0 = opt.element_derivatives_numpy(X, s, eps, hessian="psd", bases=L, power=power)
    E1, G1, H1 = opt.element_derivatives(X, s, eps, hessian="psd", bases=L, power=power)
    assert np.all(np.isfinite(E0))  # so the power's term is in both
    assert _same(E1, E0) and _same(G1, G0)
    assert _same(H1, H0)
    # non-trivial: slivers and needles with Hessians over many orders of magnitude
    scale = np.abs(H0).max(axis=(1, 2))
    live = scale > 0
    assert live.sum() > 0.9 * m and scale[live].max() / scale[live].min() > 1e6
    # the test can tell: one ulp in one entry is not equal
    H_bad = H1.copy()
    H_bad[5, 3, 4] = np.nextafter(H_bad[5, 3, 4], np.inf)
    assert not np.array_equal(H_bad, H0)
    H_bad = H1.copy()
    H_bad.flat[np.argmax(np.abs(H1))] *= 1.0 + 1e-9
    assert not _same(H_bad, H0)


def test_scaling_systems_equal_the_reference_eigensystem():
    """U, V rotations with the signs on sig[2], and the analytic eigenvalues, bit for bit."""
    for eps, inverted in HESSIAN_CASES:
        X, s = _case(4, eps, inverted)
        S = opt.element_jacobians(X, s)
        assert _same(kernels.tet_jacobians(X, s, opt._BREF), S)
        U0, V0, q0, lam0 = opt._eigensystem(S, eps, opt.THETA)
        U, sig, Vt = np.linalg.svd(S)
        U1, V1, sig1, K, lam1 = kernels.tet_scaling_systems(U, sig, Vt, eps, opt.THETA)
        lam1[:, 0:3], q1 = np.linalg.eigh(K)
        assert _same(U1, U0) and _same(V1, V0)
        assert _same(q1, q0) and _same(lam1, lam0)
        assert _same(sig1, opt._rotation_svd(S)[1])
        assert np.all(np.linalg.det(U1) > 0) and np.all(np.linalg.det(V1) > 0)
        if inverted:
            assert np.count_nonzero(sig1[:, 2] < 0) > 1000


def test_psd_hessians_against_the_eigh_projection():
    """Independently of the analytic eigensystem: the PSD projection by eigh, to rounding."""
    X, s = _case(4, 0.2, True)
    L = _bases(5, X.shape[0])
    H1 = opt.element_derivatives(X, s, 0.2, hessian="psd", bases=L)[2]
    H2 = opt.element_derivatives_numpy(X, s, 0.2, hessian="eigh", bases=L)[2]
    sig = np.linalg.svd(opt.element_jacobians(X, s), compute_uv=False)
    cond = sig[:, 0] / np.abs(sig[:, 2])
    tol = np.abs(H2).max(axis=(1, 2)) * (2e-13 + 256 * EPS64 * cond)
    assert np.all(np.abs(H1 - H2).max(axis=(1, 2)) <= tol)


def test_barrier_tets_keep_the_reference_semantics():
    """At eps = 0 a batch with an inverted tet has an infinite energy: the power's correction
    term is then left out of every Hessian of the batch, as in the numpy reference."""
    X, s = _case(6, 0.0, False)
    X, s = X[:400].copy(), s[:400]
    X[0] = X[0][[1, 0, 2, 3]]
    L = _bases(7, 400)
    for power in (1.0, 4.0):
        E0, G0, H0 = opt.element_derivatives_numpy(X, s, 0.0, bases=L, power=power)
        E1, G1, H1 = opt.element_derivatives(X, s, 0.0, bases=L, power=power)
        assert np.isinf(E1[0]) and _same(E1, E0)
        assert _same(G1, G0, equal_nan=True)
        assert _same(H1, H0)


@pytest.mark.parametrize("eps", [0.3, 1.0])
def test_degenerate_tets_at_positive_eps(eps):
    """Flat (coplanar corners), collinear and coincident corners: S of rank 2, 1 and 0."""
    rng = np.random.default_rng(8)
    flat = rng.normal(size=(50, 4, 3))
    flat[:, :, 2] = 0.0
    line = rng.normal(size=(50, 4, 1)) * rng.normal(size=(50, 1, 3))
    point = np.repeat(rng.normal(size=(50, 1, 3)), 4, axis=1)
    X = np.concatenate([flat, line, point])
    s = rng.uniform(0.5, 2.0, X.shape[0])
    L = _bases(9, X.shape[0])
    for power in (1.0, 4.0):
        E0, G0, H0 = opt.element_derivatives_numpy(X, s, eps, bases=L, power=power)
        E1, G1, H1 = opt.element_derivatives(X, s, eps, bases=L, power=power)
        assert _same(E1, E0) and _same(G1, G0) and _same(H1, H0)
        assert np.all(np.isfinite(H1))


def _mesh(seed: int = 12):
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(seed)
    points = rng.random((300, 3))
    tets = Delaunay(points).simplices.astype(np.int64)
    vol = np.linalg.det(points[tets[:, 1:]] - points[tets[:, :1]])
    tets[vol < 0] = tets[vol < 0][:, [1, 0, 2, 3]]
    return points, tets


def test_block_assembly_equals_bincount_bit_for_bit():
    points, tets = _mesh()
    rng = np.random.default_rng(13)
    ncol = rng.integers(0, 4, len(points))
    system = opt.ReducedSystem(tets, ncol)
    m = len(tets)
    H = rng.normal(size=(m, 12, 12)) * 10.0 ** rng.uniform(-8, 8, (m, 1, 1))
    assert _same(system.blocks(H), system.blocks_numpy(H))
    rows = np.sort(rng.choice(m, m // 3, replace=False))
    Hn = rng.normal(size=(rows.size, 12, 12))
    ref = system.blocks_numpy(Hn - H[rows], rows)
    assert _same(system.blocks(Hn, rows, H), ref)
    assert not np.array_equal(system.blocks(Hn, rows), ref)  # the old part counts


@pytest.mark.parametrize("maxiter", [5, 300])
def test_pcg_kernel_equals_the_numpy_pcg_bit_for_bit(maxiter):
    """kernels.pcg_bsr3 against optimize._pcg on scipy's BSR matrix with the block-Jacobi
    preconditioner, on a reduced system of real element Hessians (thousands of unknowns, so
    that the dot products run over several of numpy's 8192-element chunks)."""
    import scipy.sparse as sp
    from scipy.spatial import Delaunay

    rng = np.random.default_rng(14)
    points = rng.random((3000, 3))
    tets = Delaunay(points).simplices.astype(np.int64)
    vol = np.linalg.det(points[tets[:, 1:]] - points[tets[:, :1]])
    tets[vol < 0] = tets[vol < 0][:, [1, 0, 2, 3]]
    system = opt.ReducedSystem(tets, np.full(len(points), 3))
    H = opt.element_derivatives(points[tets], np.full(len(tets), 0.1), 0.0)[2]
    blocks = system.blocks(H)
    blocks[system.diag_pos] = opt._damped(blocks[system.diag_pos], system.pad, 1e-4)
    n3 = 3 * system.n
    A = sp.bsr_matrix((blocks, system.indices, system.indptr), shape=(n3, n3))
    b = np.where(system.pad, 0.0, rng.normal(size=(system.n, 3))).ravel()
    dinv = np.linalg.inv(blocks[system.diag_pos])
    ref, k_ref = opt._pcg(A, b, lambda r: np.einsum("nij,nj->ni", dinv, r.reshape(-1, 3)).ravel(),
                          maxiter=maxiter)  # fmt: skip
    x, k = kernels.pcg_bsr3(system.indptr.astype(np.int64), system.indices.astype(np.int64),
                            blocks, b, dinv, opt.CG_RTOL, maxiter)  # fmt: skip
    assert k == k_ref and k > 3
    assert _same(x, ref)
    assert _same(kernels.bsr_matvec3(system.indptr.astype(np.int64),
                          system.indices.astype(np.int64), blocks, b), A @ b)  # fmt: skip
