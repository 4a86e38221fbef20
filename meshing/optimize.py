"""Variational mesh optimization with fixed connectivity (ALGORITHM.md section 7; paper, section 4).

The vertices ``Z`` move, the tetrahedra stay, to minimize the mesh distortion functional

    F(Z) = sum_k w_k phi(S_k),   S_k = Q_k H_k^-1,   H_k = s_k H1,   w_k = det H_k / 6,

where ``Q_k`` holds the edges ``y1 - y0, y2 - y0, y3 - y0`` of tet ``k`` as columns, ``H1`` those
of the regular tet with unit edges, and ``s_k = M' h(c_k)`` the target edge length at the centroid,
with ``M'`` matching the total target volume to the mesh volume (D20). The element measure is

    phi(S) = theta mu(S) + (1 - theta) nu(S),   theta = 0.8 weighting the VOLUME term (C9),
    nu(S) = tr(S^T S) / (3 chi(d)^(2/3)),        shape distortion (>= 1, = 1 for similarities),
    mu(S) = (d^2 + 1) / (2 chi(d)),              volume distortion (>= 1, = 1 for d = 1),

``d = det S`` and ``chi(d) = (d + sqrt(eps^2 + d^2)) / 2`` the regularized determinant of the
untangling method (C5); ``eps = 0`` gives the pure barrier (``F = +inf`` once a tet inverts).

Numbered as in the specification:

1. classify the boundary vertices from the CSG active set (smooth face: 2 tangent columns, sharp
   edge: 1 column along ``n_a x n_b``, corner: fixed; D22) and snap them onto their face or edge;
2. per Newton iteration: element gradients and PSD-projected Hessians, reduced to the sliding
   degrees of freedom with the basis ``Pr`` (13) (C6);
3. solve the Levenberg-Marquardt system, either the full sparse one or its block-diagonal part;
4. line search on ``F(V(Z + tau dZ))`` (14) with Armijo's rule, ``V`` the projection back onto
   the surface or the edge; steps that lose a vertex from its surface or edge are refused;
5. eps-continuation (D21) while tets are inverted, then ``eps = 0``.

Shapes: ``points (n, 3) float``, ``tets (m, 4) int`` (positive orientation), vertex coordinates of
a tet ``X (m, 4, 3)``, ``S (m, 3, 3)`` with ``vec(S)`` row-major (index ``3 i + j`` for ``S_ij``),
S-space Hessians ``(m, 9, 9)``, vertex-space element gradients ``(m, 4, 3)`` and Hessians
``(m, 12, 12)`` with index ``3 a + i`` for coordinate ``i`` of local vertex ``a``.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from meshing import kernels as _kernels
from meshing._typing import FloatArray
from meshing.flips import FlipStats, peel_slivers, remove_edges
from meshing.mend import CollapseStats, Stars, collapse_pinned_edges
from meshing.parallel import map_blocks, map_rows

THETA = 0.8
"""Weight of the volume term mu in phi (C9)."""

H1 = np.array(
    [
        [1.0, 0.5, 0.5],
        [0.0, np.sqrt(3.0) / 2.0, np.sqrt(3.0) / 6.0],
        [0.0, 0.0, np.sqrt(2.0 / 3.0)],
    ]
)
"""Edges of the regular tetrahedron with unit edges, as columns."""

UNIT_VOLUME = np.sqrt(2.0) / 12.0
"""Volume of the regular tetrahedron with unit edges (``det H1 / 6``)."""

_DM = np.array([[-1.0, -1.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
_BREF = _DM @ np.linalg.inv(H1)
"""(4, 3): ``S = X^T B`` with ``B = _BREF / s`` for the target of edge length ``s``."""

_JREF = np.einsum("ik,aj->ijak", np.eye(3), _BREF).reshape(9, 12)
"""(9, 12): ``d vec(S) / d vec(X) = _JREF / s`` (``S_ij = sum_a X_ai B_aj``)."""


def _levi_civita() -> FloatArray:
    e = np.zeros((3, 3, 3))
    e[0, 1, 2] = e[1, 2, 0] = e[2, 0, 1] = 1.0
    e[0, 2, 1] = e[2, 1, 0] = e[1, 0, 2] = -1.0
    return e


_EPS3 = _levi_civita()
_D2DET = np.einsum("ikl,jmn->lnijkm", _EPS3, _EPS3).reshape(9, 81)
"""(9, 81): ``d2 det / dS_ij dS_km = e_ikl e_jmn S_ln``, linear in ``vec(S)``."""


# ---------------------------------------------------------------------------------------------
# 1. the element measure phi in S space


def chi(d: FloatArray, eps: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The regularized determinant and its first two derivatives in ``d``.

    ``chi = (d + r) / 2`` with ``r = sqrt(eps^2 + d^2)``, written ``eps^2 / (2 (r - d))`` for
    ``d <= 0`` so that it does not cancel; ``chi' = chi / r``, ``chi'' = eps^2 / (2 r^3)``. At
    ``eps = 0`` it is ``max(d, 0)`` (derivatives are then only meaningful for ``d > 0``).

    d : (m,) float
    returns : chi, chi', chi'' each (m,) float
    """
    d = np.asarray(d, dtype=np.float64)
    r = np.sqrt(eps * eps + d * d)
    pos = d > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where(pos, 0.5 * (d + r), eps * eps / (2.0 * (r - d)))
        c = np.where(pos | (r > 0), c, 0.0)
        c1 = np.where(r > 0, c / r, 0.5)
        c2 = np.where(r > 0, eps * eps / (2.0 * r**3), 0.0)
    return c, c1, c2


def _invariants(S: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``t = tr(S^T S)``, ``d = det S`` and the cofactor matrix ``dd/dS``.

    S : (m, 3, 3)
    returns : t (m,), d (m,), cof (m, 3, 3)
    """
    c0, c1, c2 = S[:, :, 0], S[:, :, 1], S[:, :, 2]
    cof = np.stack([np.cross(c1, c2), np.cross(c2, c0), np.cross(c0, c1)], axis=2)
    d = np.einsum("mi,mi->m", c0, cof[:, :, 0])
    t = np.einsum("mij,mij->m", S, S)
    return t, d, cof


def _phi_scalars(
    t: FloatArray, d: FloatArray, eps: float, theta: float, order: int
) -> tuple[FloatArray, ...]:
    """phi as a function ``F(t, d)`` and its partial derivatives.

    ``phi = theta (d^2 + 1) / (2 chi) + (1 - theta) t g(d)`` with ``g = chi^(-2/3) / 3``.
    Returns ``phi`` (``+inf`` where ``chi <= 0``), and with ``order >= 1`` also ``F_t, F_d``,
    with ``order >= 2`` also ``F_td, F_dd`` (``F_tt = 0``), each (m,) float.
    """
    c, c1, c2 = chi(d, eps)
    ok = c > 0
    cs = np.where(ok, c, 1.0)
    g = cs ** (-2.0 / 3.0) / 3.0
    n = d * d + 1.0
    phi = np.where(ok, theta * n / (2.0 * cs) + (1.0 - theta) * t * g, np.inf)
    if order == 0:
        return (phi,)
    g1 = -(2.0 / 9.0) * cs ** (-5.0 / 3.0) * c1
    a = 2.0 * d * cs - n * c1
    mu1 = a / (2.0 * cs * cs)
    f_t = (1.0 - theta) * g
    f_d = theta * mu1 + (1.0 - theta) * t * g1
    if order == 1:
        return phi, f_t, f_d
    g2 = -(2.0 / 9.0) * (cs ** (-5.0 / 3.0) * c2 - (5.0 / 3.0) * cs ** (-8.0 / 3.0) * c1 * c1)
    mu2 = ((2.0 * cs - n * c2) * cs - 2.0 * c1 * a) / (2.0 * cs**3)
    f_td = (1.0 - theta) * g1
    f_dd = theta * mu2 + (1.0 - theta) * t * g2
    return phi, f_t, f_d, f_td, f_dd


def phi_value(S: FloatArray, eps: float = 0.0, theta: float = THETA) -> FloatArray:
    """phi at each ``S : (m, 3, 3)``; ``+inf`` where ``chi(det S) <= 0``. returns : (m,) float"""
    t, d, _ = _invariants(S)
    return _phi_scalars(t, d, eps, theta, 0)[0]


def phi_gradient(
    S: FloatArray, eps: float = 0.0, theta: float = THETA
) -> tuple[FloatArray, FloatArray]:
    """phi and ``dphi/dS = 2 F_t S + F_d cof``.

    S : (m, 3, 3)
    returns : phi (m,), grad (m, 3, 3)
    """
    t, d, cof = _invariants(S)
    phi, f_t, f_d = _phi_scalars(t, d, eps, theta, 1)
    return phi, 2.0 * f_t[:, None, None] * S + f_d[:, None, None] * cof


def phi_hessian(S: FloatArray, eps: float = 0.0, theta: float = THETA) -> FloatArray:
    """The exact (indefinite) S-space Hessian of phi, the formulas of ALGORITHM.md section 7.

    ``hess = 2 F_t I9 + 2 F_td (vecS cof^T + cof vecS^T) + F_dd cof cof^T + F_d d2det``.

    S : (m, 3, 3)
    returns : (m, 9, 9) float
    """
    m = S.shape[0]
    t, d, cof = _invariants(S)
    _, f_t, f_d, f_td, f_dd = _phi_scalars(t, d, eps, theta, 2)
    s9, c9 = S.reshape(m, 9), cof.reshape(m, 9)
    sc = s9[:, :, None] * c9[:, None, :]
    hess = (2.0 * f_t)[:, None, None] * np.eye(9)
    hess = hess + (2.0 * f_td)[:, None, None] * (sc + sc.transpose(0, 2, 1))
    hess += f_dd[:, None, None] * (c9[:, :, None] * c9[:, None, :])
    hess += f_d[:, None, None] * (s9 @ _D2DET).reshape(m, 9, 9)
    return hess


def psd_project_eigh(hess: FloatArray) -> FloatArray:
    """Clamp the eigenvalues of symmetric ``(m, k, k)`` matrices at 0 (batched ``eigh``)."""
    lam, vec = np.linalg.eigh(hess)
    return (vec * np.maximum(lam, 0.0)[:, None, :]) @ vec.transpose(0, 2, 1)


def _rotation_svd(S: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``S = U diag(sig) V^T`` with ``U, V`` rotations; ``sig[:, 2]`` carries the sign of det S."""
    U, sig, Vt = np.linalg.svd(S)
    V = Vt.transpose(0, 2, 1).copy()
    sig = sig.copy()
    for W in (U, V):
        flip = np.linalg.det(W) < 0
        W[flip, :, 2] *= -1.0
        sig[flip, 2] *= -1.0
    return U, sig, V


_PAIRS = ((1, 2, 0), (0, 2, 1), (0, 1, 2))
"""``(i, j, k)``: the index pairs of the twist and flip modes and the third index."""


def _eigensystem(S: FloatArray, eps: float, theta: float):
    """Analytic eigen-decomposition of the S-space Hessian of phi.

    phi depends on S only through ``t = |S|^2`` and ``d = det S``, so with the rotation SVD
    ``S = U diag(sig) V^T`` its Hessian has the nine eigenvectors (vec of)

    - ``U diag(q) V^T`` for the eigenvectors ``q`` of the 3x3 Hessian ``K`` of
      ``F(|sig|^2, sig_1 sig_2 sig_3)`` in ``sig`` (scaling modes),
    - ``(u_i v_j^T + u_j v_i^T)/sqrt 2`` with eigenvalue ``2 F_t - F_d sig_k`` (flip),
    - ``(u_i v_j^T - u_j v_i^T)/sqrt 2`` with eigenvalue ``2 F_t + F_d sig_k`` (twist),

    for the three pairs ``i < j`` (``k`` the third index). No eigenvalue formula divides by a
    difference of singular values, so repeated ones need no care.

    S : (m, 3, 3)
    returns : U (m, 3, 3), V (m, 3, 3), q (m, 3, 3) (columns), lam (m, 9) in the mode order
    scaling 0-2, flip 3-5, twist 6-8 (not clamped)
    """
    U, sig, V = _rotation_svd(S)
    t = np.einsum("mi,mi->m", sig, sig)
    d = sig[:, 0] * sig[:, 1] * sig[:, 2]
    _, f_t, f_d, f_td, f_dd = _phi_scalars(t, d, eps, theta, 2)
    # K = 2 F_t I + 2 F_td (sig c^T + c sig^T) + F_dd c c^T + F_d (d2 d / dsig2)
    c = np.stack([sig[:, 1] * sig[:, 2], sig[:, 0] * sig[:, 2], sig[:, 0] * sig[:, 1]], axis=1)
    sc = sig[:, :, None] * c[:, None, :]
    K = (2.0 * f_t)[:, None, None] * np.eye(3)
    K = K + (2.0 * f_td)[:, None, None] * (sc + sc.transpose(0, 2, 1))
    K += f_dd[:, None, None] * (c[:, :, None] * c[:, None, :])
    lam = np.empty((S.shape[0], 9))
    for p, (i, j, k) in enumerate(_PAIRS):
        K[:, i, j] += f_d * sig[:, k]
        K[:, j, i] += f_d * sig[:, k]
        lam[:, 3 + p] = 2.0 * f_t - f_d * sig[:, k]
        lam[:, 6 + p] = 2.0 * f_t + f_d * sig[:, k]
    lam[:, 0:3], q = np.linalg.eigh(K)
    return U, V, q, lam


def _modes(A: FloatArray, B: FloatArray, q: FloatArray) -> FloatArray:
    """The nine modes of :func:`_eigensystem` as columns, for rank-one images ``A_a (x) B_b``.

    ``u_a v_b^T`` maps to the outer product of column ``a`` of ``A (m, p, 3)`` and column ``b``
    of ``B (m, r, 3)`` (vec index ``x r + y``); the flip and twist modes are symmetric and
    antisymmetric in ``(a, b)``, so swapping the roles of A and B changes only signs.

    returns : (m, p r, 9)
    """
    m, p, r = A.shape[0], A.shape[1], B.shape[1]

    def outer(a: int, b: int) -> FloatArray:
        return (A[:, :, a, None] * B[:, None, :, b]).reshape(m, p * r)

    W = np.empty((m, p * r, 9))
    diag = np.stack([outer(c, c) for c in range(3)], axis=1)  # (m, 3, p r)
    W[:, :, 0:3] = np.einsum("mcd,mcx->mxd", q, diag)
    r2 = np.sqrt(0.5)
    for k, (i, j, _) in enumerate(_PAIRS):
        oij, oji = outer(i, j), outer(j, i)
        W[:, :, 3 + k] = r2 * (oij + oji)
        W[:, :, 6 + k] = r2 * (oij - oji)
    return W


_FLIP_I, _FLIP_J = np.array([1, 0, 0]), np.array([2, 2, 1])
"""The pairs ``(i, j)`` of :data:`_PAIRS` as index arrays."""


def _vertex_modes(P: FloatArray, U: FloatArray, q: FloatArray) -> FloatArray:
    """The nine modes of :func:`_eigensystem` in vertex space, as rows (the fast path of
    :func:`element_derivatives`; same modes as :func:`_modes` with ``A = P``, ``B = U``).

    P : (m, 4, 3) ``B V`` (vertex a, column b); U : (m, 3, 3); q : (m, 3, 3)
    returns : (m, 9, 4, 3), mode order scaling 0-2, flip 3-5, twist 6-8
    """
    m = P.shape[0]
    O = np.einsum("mxa,myb->mabxy", P, U).reshape(m, 3, 3, 12)
    out = np.empty((m, 9, 12))
    diag = O[:, [0, 1, 2], [0, 1, 2]]  # (m, 3, 12)
    out[:, 0:3] = np.einsum("mcd,mcx->mdx", q, diag)
    oij, oji = O[:, _FLIP_I, _FLIP_J], O[:, _FLIP_J, _FLIP_I]
    r2 = np.sqrt(0.5)
    out[:, 3:6] = r2 * (oij + oji)
    out[:, 6:9] = r2 * (oij - oji)
    return out.reshape(m, 9, 4, 3)


def phi_hessian_psd(S: FloatArray, eps: float = 0.0, theta: float = THETA) -> FloatArray:
    """The S-space Hessian of phi with its negative eigenvalues clamped at 0, analytically.

    Uses the eigensystem of :func:`_eigensystem`; equals :func:`psd_project_eigh` of
    :func:`phi_hessian` (tested).

    S : (m, 3, 3)
    returns : (m, 9, 9) float, symmetric positive semidefinite
    """
    U, V, q, lam = _eigensystem(S, eps, theta)
    W = _modes(U, V, q)
    return (W * np.maximum(lam, 0.0)[:, None, :]) @ W.transpose(0, 2, 1)


# ---------------------------------------------------------------------------------------------
# 2. the element energy w phi(S) in vertex space


def target_sizes(points: FloatArray, tets: FloatArray, h_centroid: FloatArray) -> FloatArray:
    """Target edge lengths ``s_k = M' h(c_k)`` with the volume-matched ``M'`` (D20).

    ``sum_k UNIT_VOLUME s_k^3`` equals the (signed) mesh volume.

    points : (n, 3) float; tets : (m, 4) int; h_centroid : (m,) float, ``h`` at the centroids
    returns : (m,) float
    """
    X = points[tets]
    q = X[:, 1:] - X[:, :1]
    vol = np.einsum("mi,mi->m", np.cross(q[:, 0], q[:, 1]), q[:, 2]).sum() / 6.0
    scale = (abs(vol) / (UNIT_VOLUME * np.sum(h_centroid**3))) ** (1.0 / 3.0)
    return scale * h_centroid


def element_jacobians(X: FloatArray, s: FloatArray) -> FloatArray:
    """``S = Q H^-1`` for vertex coordinates ``X : (m, 4, 3)`` and target sizes ``s : (m,)``.

    returns : (m, 3, 3)
    """
    # einsum, not tensordot: a threaded BLAS GEMM wastes a core on a loaded machine
    return np.einsum("mai,aj->mij", X, _BREF) / s[:, None, None]


def element_energy(
    X: FloatArray, s: FloatArray, eps: float = 0.0, theta: float = THETA, power: float = 1.0
):
    """Element energies ``E_k = w_k phi(S_k)^power`` with ``w_k = UNIT_VOLUME s_k^3``.

    ``power = 1`` is the functional of the paper; ``power > 1`` weights the worst elements
    more (the sharpening phase of :func:`optimize_mesh`). The numba kernel
    :func:`meshing.kernels.tet_energies`, equal bit for bit to :func:`element_energy_numpy`.

    X : (m, 4, 3); s : (m,)
    returns : (m,) float (``+inf`` for a tet with ``chi <= 0``)
    """
    X, s = _f64(X), _f64(s)
    eps, theta, power = float(eps), float(theta), float(power)
    return map_blocks(
        lambda X, s: _kernels.tet_energies(X, s, _BREF, UNIT_VOLUME, eps, theta, power), (X, s)
    )


def element_energy_numpy(
    X: FloatArray, s: FloatArray, eps: float = 0.0, theta: float = THETA, power: float = 1.0
):
    """The numpy reference of :func:`element_energy`."""
    phi = phi_value(element_jacobians(X, s), eps, theta)
    return UNIT_VOLUME * s**3 * (phi if power == 1.0 else phi**power)


def _f64(a) -> FloatArray:
    return np.ascontiguousarray(a, dtype=np.float64)


def _reduce_hessians(H: FloatArray, bases: FloatArray) -> FloatArray:
    """``L_b^T H L_b`` with ``L_b = diag(L_0, .., L_3)``: H (m, 12, 12), bases (m, 4, 3, 3)."""
    m = H.shape[0]
    H = np.einsum("makc,makbl->macbl", bases, H.reshape(m, 4, 3, 4, 3))
    return np.einsum("macbl,mbld->macbd", H, bases).reshape(m, 12, 12)


def element_derivatives(
    X: FloatArray,
    s: FloatArray,
    eps: float = 0.0,
    theta: float = THETA,
    hessian: str = "psd",
    bases: FloatArray | None = None,
    power: float = 1.0,
) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    """Element energies, vertex gradients and vertex Hessians: :func:`element_derivatives_numpy`
    by the numba kernels of :mod:`meshing.kernels` for ``hessian="psd"`` and ``"none"``.

    Everything is equal bit for bit to the numpy reference: energies and gradients
    (:func:`meshing.kernels.tet_gradients`) and the PSD Hessians, whose SVD and 3 x 3 ``eigh``
    are LAPACK's batched calls as in the reference, with the rest in numba
    (:func:`meshing.kernels.tet_scaling_systems`, :func:`meshing.kernels.tet_psd_hessians`,
    numpy's ``W^T @ W`` as the fused multiply-adds of OpenBLAS's SYRK). The other Hessians
    (``"eigh"``, ``"exact"``) are the numpy reference's.

    X : (m, 4, 3); s : (m,); bases : (m, 4, 3, 3), optional
    returns : E (m,), G (m, 4, 3) (not reduced), H (m, 12, 12) or None
    """
    if hessian not in ("psd", "none"):
        return element_derivatives_numpy(X, s, eps, theta, hessian, bases, power)
    X, s = _f64(X), _f64(s)
    eps, theta, power = float(eps), float(theta), float(power)
    # per-tet kernels and batched LAPACK in row blocks on both cores (the same bits)
    E, G, phi = map_blocks(
        lambda X, s: _kernels.tet_gradients(X, s, _BREF, UNIT_VOLUME, eps, theta, 1.0), (X, s)
    )
    w = UNIT_VOLUME * s**3
    scale = None
    if power != 1.0:
        with np.errstate(over="ignore", invalid="ignore"):
            E = w * phi**power
            scale = power * phi ** (power - 1.0)
    H = None
    if hessian == "psd":
        # LAPACK's SVD and 3 x 3 eigh as in the reference, everything around them in numba
        m = X.shape[0]
        J = map_blocks(lambda X, s: _kernels.tet_jacobians(X, s, _BREF), (X, s))
        U, sig, Vt = map_rows(np.linalg.svd, J)
        U, V, sig, K, lam = map_blocks(
            lambda U, sig, Vt: _kernels.tet_scaling_systems(U, sig, Vt, eps, theta), (U, sig, Vt)
        )
        lam[:, 0:3], q = map_rows(np.linalg.eigh, K)
        if bases is None:
            L, red = np.zeros((0, 4, 3, 3)), np.zeros(m, dtype=bool)
        else:
            L = _f64(bases)
            red = ~(L == np.eye(3)).all(axis=(1, 2, 3))
        correct = scale is not None and bool(np.all(np.isfinite(phi)))

        def psd(U, V, q, lam, s, w, red, G, phi, L=L):
            return _kernels.tet_psd_hessians(
                U, V, q, lam, s, w, _BREF, L, red, G, phi, power, correct
            )

        # bases split with the tets when there are any (none: the kernel's g = G)
        H = map_blocks(psd, (U, V, q, lam, s, w, red, G, phi, *([L] if L.shape[0] else [])))
    if scale is not None:
        G = scale[:, None, None] * G
    return E, G, H


def element_derivatives_numpy(
    X: FloatArray,
    s: FloatArray,
    eps: float = 0.0,
    theta: float = THETA,
    hessian: str = "psd",
    bases: FloatArray | None = None,
    power: float = 1.0,
) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    """Element energies, vertex gradients and vertex Hessians (chain rule through ``S = X^T B``);
    the numpy reference of :func:`element_derivatives`.

    ``dE/dX_ai = w sum_j B_aj (dphi/dS)_ij`` and ``d2E/dX_ai dX_bk = w J^T H9 J`` with
    ``J = _JREF / s``. For ``hessian="psd"`` the modes of the analytic eigensystem are mapped to
    vertex space directly (``u_a v_b^T`` becomes ``(B v_b) (x) u_a``) and, with ``bases``, reduced
    to the vertices' sliding bases, so neither the 9 x 9 nor the 12 x 12 matrix is formed first.

    With ``power = p != 1`` the energy is ``w phi^p``: the gradient is ``p phi^(p-1) G`` and the
    Hessian ``p phi^(p-1) H + p (p-1) phi^(p-2) G G^T / w``, PSD whenever H is (p >= 1).

    X : (m, 4, 3); s : (m,)
    hessian : ``"psd"`` (projected analytically), ``"eigh"`` (projected by ``eigh``), ``"exact"``
        (indefinite) or ``"none"``
    bases : (m, 4, 3, 3), optional: the basis ``L`` of each tet vertex; the Hessian returned is
        then ``L_b^T H L_b`` with ``L_b = diag(L_0, .., L_3)``
    returns : E (m,), G (m, 4, 3) (not reduced), H (m, 12, 12) or None
    """
    m = X.shape[0]
    S = element_jacobians(X, s)
    phi, dphi = phi_gradient(S, eps, theta)
    w = UNIT_VOLUME * s**3
    G = (w / s)[:, None, None] * np.einsum("aj,mij->mai", _BREF, dphi)
    if power == 1.0:
        E, scale = w * phi, None
    else:
        with np.errstate(over="ignore", invalid="ignore"):
            E = w * phi**power
            scale = power * phi ** (power - 1.0)
    if hessian == "none":
        H = None
    elif hessian == "psd":
        U, V, q, lam = _eigensystem(S, eps, theta)
        P = np.einsum("aj,mjc->mac", _BREF, V) / s[:, None, None]
        W = _vertex_modes(P, U, q)  # (m, 9, 4, 3): mode, vertex a, coordinate i
        if bases is not None:
            red = np.flatnonzero(~(bases == np.eye(3)).all(axis=(1, 2, 3)))
            W[red] = np.einsum("mdai,maic->mdac", W[red], bases[red])
        W = W.reshape(m, 9, 12) * np.sqrt(w[:, None] * np.maximum(lam, 0.0))[:, :, None]
        H = W.transpose(0, 2, 1) @ W
    else:
        if hessian == "eigh":
            h9 = psd_project_eigh(phi_hessian(S, eps, theta))
        elif hessian == "exact":
            h9 = phi_hessian(S, eps, theta)
        else:
            raise ValueError(f"`hessian` must be psd, eigh, exact or none, got {hessian!r}")
        H = np.matmul(_JREF.T, np.matmul(h9, _JREF)) * (w / (s * s))[:, None, None]
        if bases is not None:
            H = _reduce_hessians(H, bases)
    if scale is not None:
        if H is not None and np.all(np.isfinite(phi)):
            g = G if bases is None else np.einsum("makc,mak->mac", bases, G)
            g = g.reshape(m, 12)
            c2 = (power - 1.0) * scale / (phi * w)
            H = scale[:, None, None] * H + c2[:, None, None] * (g[:, :, None] * g[:, None, :])
        G = scale[:, None, None] * G
    return E, G, H


# ---------------------------------------------------------------------------------------------
# 3. boundary vertices: classification (D22), projection onto their pieces (V of (14))

INTERIOR, FACE, EDGE, FIXED = 0, 1, 2, 3
"""Vertex kinds: free interior vertex, sliding on a smooth face, sliding along a sharp edge,
fixed (a corner, a Dirichlet vertex or a vertex that could not be placed)."""

KIND_NAMES = ("interior", "face", "edge", "fixed")
_NCOL = np.array([3, 2, 1, 0])
"""Columns of the reduced basis per kind."""

CLASSIFY_REL = 1e-3
"""Active-set tolerance of the classification, times ``M f`` (D22)."""

CREASE_REL = 0.1
"""A vertex on a sharp edge of the boundary mesh is put on the true edge (or corner) when the
second (third) piece is within this many ``M f`` of its surface. The self-organization leaves
about half of the crease vertices farther than ``CLASSIFY_REL`` from the edge (up to 0.05 M f
on the benchmark cases); classified as face vertices they would slide off the crease."""

SHARP_ANGLE = 30.0
"""Normal jump (degrees) across a boundary-mesh edge that makes it sharp (as the referee)."""

NEAR_CREASE_REL = 0.02
"""A boundary vertex NOT on a sharp mesh edge is still put on the true edge when the second
piece is within this many ``M f`` (about 0.03 M f from the edge at a 45 degree crease). Near
the tips of D4 the ridges fade and the self-organization leaves ridge vertices 0.005 M f off
them without a 30 degree mesh crease; held as face vertices they slid off the ridge and the
referee's sharp-edge recovery dropped. On the benchmark cases no vertex away from a crease
has its second piece closer than 0.05 M f."""

CHAIN_REL = 0.25
"""A vertex on a sharp mesh edge whose second piece is within this many ``M f`` (but not within
``CREASE_REL``) is still put on the true edge when at least two of its sharp-edge neighbours are
edge vertices of the same two pieces: it lies on a chain of the crease, and held as a face vertex
it slides off and takes the chain's two edges away from the crease (D7's bolt-hole rims: a rim
vertex 0.108 M f from the edge between two edge vertices slid 0.14 h off it, and seven of the
referee's rim points with it)."""

CORNER_REL = 0.5
"""The boundary vertex nearest to a true corner (three pieces with independent normals) is put
on it when it lies on a sharp mesh edge within this many ``M f`` of the corner; otherwise
the edge vertex next to the corner slides away and the corner is cut off."""

_SEARCH_REL = 0.5
"""delta (times ``M``) of the active sets used to find a vertex's own pieces again."""

_MATCH_COS = 0.5
"""A piece at a new point is the vertex's piece if it has the same leaf and normals within 60°."""

_PARALLEL_COS = np.cos(np.radians(15.0))
"""Pieces whose normals are within 15° count as one surface (tangent contact, not a crease).
D4's ridges fade into its tips, where both ellipsoids have the same tangent plane: with 10°,
the ridge vertices next to a tip were held on ridges that barely turn and left tets of 11.9 and
15.6 degrees there on two of five seeds; with 15° the four seeds measured gave 22.5-24.8 degrees
and higher sharp-edge recovery (20° lost recovery on one seed)."""


def _unit(v: FloatArray) -> FloatArray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def _tangent_plane(n: FloatArray) -> FloatArray:
    """Orthonormal tangent vectors ``l1, l2`` of unit normals ``n : (p, 3)``: returns (p, 3, 2)."""
    a = np.eye(3)[np.argmin(np.abs(n), axis=1)]
    l1 = _unit(a - np.einsum("pi,pi->p", a, n)[:, None] * n)
    l2 = np.cross(n, l1)
    return np.stack([l1, l2], axis=2)


def _sharp_vertices(points: FloatArray, faces: FloatArray, n: int) -> np.ndarray:
    """(n,) bool: vertices on an edge of the boundary mesh whose faces meet at > SHARP_ANGLE."""
    from meshing.quality import sharp_edges

    out = np.zeros(n, dtype=bool)
    if len(faces):
        out[sharp_edges(points, faces, SHARP_ANGLE).ravel()] = True
    return out


def _distinct_pieces(ev, tol: FloatArray) -> tuple[np.ndarray, FloatArray, np.ndarray, FloatArray]:
    """Pieces within ``tol`` of the extreme value, dropping near-duplicates of a normal.

    returns : count (p,) int, normals (p, 3, 3) (rows, unit, closest first), leaves (p, 3) int32,
    gaps (p, 3) ``|u_piece - u|`` (inf where unused)
    """
    p = ev.u.shape[0]
    nrm = _unit(ev.act_g)
    gap_all = np.abs(ev.act_u - ev.u[:, None])
    close = (ev.act_leaf >= 0) & (gap_all <= tol[:, None])
    count = np.zeros(p, dtype=np.int64)
    out_n = np.zeros((p, 3, 3))
    out_l = np.full((p, 3), -1, dtype=np.int32)
    gaps = np.full((p, 3), np.inf)
    for k in range(ev.act_u.shape[1]):
        new = close[:, k].copy()
        for j in range(3):
            dup = (count > j) & (np.einsum("pi,pi->p", out_n[:, j], nrm[:, k]) > _PARALLEL_COS)
            new &= ~dup
        rows = np.flatnonzero(new)
        slot = count[rows]
        out_n[rows, slot] = nrm[rows, k]
        out_l[rows, slot] = ev.act_leaf[rows, k]
        gaps[rows, slot] = gap_all[rows, k]
        count[rows] += 1
    return count, out_n, out_l, gaps


def _match(ev, leaf_ref: np.ndarray, nrm_ref: FloatArray, nref: np.ndarray):
    """Find a vertex's own pieces among the active pieces at its new position.

    A reference piece ``r`` (leaf ``leaf_ref[:, r]``, unit normal ``nrm_ref[:, r]``) is matched by
    the candidate of the same leaf with the largest normal agreement, which must exceed
    ``_MATCH_COS``; two references may not take the same candidate.

    returns : u (p, 3), g (p, 3, 3) of the matched pieces (0 for unused rows), ok (p,) bool
    """
    p, kk = ev.act_leaf.shape
    nrm = _unit(ev.act_g)
    u = np.zeros((p, 3))
    g = np.zeros((p, 3, 3))
    ok = np.ones(p, dtype=bool)
    taken = np.full((p, 3), -1)
    rows = np.arange(p)
    for r in range(3):
        use = nref > r
        score = np.einsum("pki,pi->pk", nrm, nrm_ref[:, r])
        score = np.where(ev.act_leaf == leaf_ref[:, r, None], score, -np.inf)
        for j in range(r):
            has = taken[:, j] >= 0
            score[rows[has], taken[has, j]] = -np.inf
        best = np.argmax(score, axis=1)
        good = score[rows, best] >= _MATCH_COS
        ok &= good | ~use
        sel = use & good
        taken[sel, r] = best[sel]
        u[sel, r] = ev.act_u[sel, best[sel]]
        g[sel, r] = ev.act_g[sel, best[sel]]
    return u, g, ok


def project_to_pieces(
    f,
    x: FloatArray,
    leaf_ref: np.ndarray,
    nrm_ref: FloatArray,
    nref: np.ndarray,
    size: FloatArray,
    delta: float,
    tol_rel: float = 1e-3,
    max_steps: int = 12,
) -> tuple[FloatArray, np.ndarray, FloatArray]:
    """Put each point back on the intersection of its own pieces, and check it is on u = 0.

    Gauss-Newton steps ``x -= G^T (G G^T)^-1 u`` on the ``nref`` (1: a face, 2: an edge,
    3: a corner) matched pieces, each capped at ``size``. A point is accepted when all its pieces
    found again, each satisfies ``|u_r| <= tol_rel size |g_r|`` and the whole function does too:
    a vertex pushed across a crease stays on the zero set of its piece but leaves ``u = 0``
    (``u > 0`` beyond a convex crease, ``u < 0`` beyond a concave one), and is refused.

    x : (p, 3); leaf_ref : (p, 3) int; nrm_ref : (p, 3, 3); nref : (p,) int in 1..3
    size : (p,) local ``M f``; delta : active-set width for finding the pieces
    returns : x_new (p, 3), ok (p,) bool, unit normals of the matched pieces (p, 3, 3)
    """
    x = x.copy()
    p = x.shape[0]
    ok = np.ones(p, dtype=bool)
    done = np.zeros(p, dtype=bool)
    nrm = nrm_ref.copy()
    unused = np.arange(3)[None, :] >= nref[:, None]
    fine = 1e-3 * tol_rel
    for step in range(max_steps + 1):
        run = np.flatnonzero(ok & ~done)
        if run.size == 0:
            break
        ev = f.eval_active(x[run], delta)
        u, g, found = _match(ev, leaf_ref[run], nrm_ref[run], nref[run])
        gn = np.linalg.norm(g, axis=2)
        res = np.where(unused[run], 0.0, np.abs(u) / np.where(gn > 0, gn, 1.0))
        worst = res.max(axis=1)
        nrm[run] = np.where(unused[run, :, None], nrm[run], _unit(g))
        total = np.abs(ev.u) / np.maximum(np.linalg.norm(ev.g, axis=1), 1e-300)
        settled = found & (worst <= fine * size[run])
        last = step == max_steps
        accept = found & (worst <= tol_rel * size[run]) & (total <= tol_rel * size[run])
        finish = settled | last | ~found
        ok[run[finish]] = accept[finish]
        done[run[finish]] = True
        go = ~finish
        if not np.any(go):
            break
        ids = run[go]
        G = g[go]
        gram = G @ G.transpose(0, 2, 1) + np.where(unused[ids], 1.0, 0.0)[:, :, None] * np.eye(3)
        lam = np.linalg.solve(gram, np.where(unused[ids], 0.0, u[go])[:, :, None])[:, :, 0]
        dx = -np.einsum("pr,pri->pi", lam, G)
        length = np.linalg.norm(dx, axis=1)
        dx *= np.minimum(1.0, size[ids] / np.maximum(length, 1e-300))[:, None]
        x[ids] += dx
    return x, ok, nrm


def boundary_vertices(tets: np.ndarray, faces: np.ndarray | None, n: int):
    """Outward boundary faces (computed from ``tets`` when None) and (n,) bool boundary mask."""
    if faces is None:
        from meshing.quality import boundary_faces

        faces = boundary_faces(tets)[0]
    mask = np.zeros(n, dtype=bool)
    mask[np.asarray(faces).ravel()] = True
    return np.asarray(faces, dtype=np.int64), mask


@dataclass
class Constraints:
    """How each vertex may move.

    kind : (n,) int, INTERIOR / FACE / EDGE / FIXED
    nref : (n,) int, the number of pieces a boundary vertex is held on (1 face, 2 edge,
        3 corner; 0 for interior and Dirichlet vertices)
    leaf : (n, 3) int32, leaf ids of those pieces (-1 where unused)
    nrm : (n, 3, 3) float, their unit normals (rows) at the current position
    """

    kind: np.ndarray
    nref: np.ndarray
    leaf: np.ndarray
    nrm: FloatArray

    @property
    def ncol(self) -> np.ndarray:
        """(n,) int: degrees of freedom per vertex (3, 2, 1 or 0)."""
        return _NCOL[self.kind]

    def subset(self, keep: np.ndarray) -> Constraints:
        """The constraints of the vertices ``keep`` (an index array), in that order."""
        return Constraints(self.kind[keep], self.nref[keep], self.leaf[keep], self.nrm[keep])

    def counts(self) -> dict[str, int]:
        corner = (self.kind == FIXED) & (self.nref == 3)
        out = {name: int(np.count_nonzero(self.kind == k)) for k, name in enumerate(KIND_NAMES)}
        out["corner"] = int(np.count_nonzero(corner))
        return out

    def bases(self) -> FloatArray:
        """Reduced basis ``L (n, 3, 3)``: the columns of ``Pr`` per vertex, zero-padded.

        Interior: I3; face: the tangent plane ``[l1 l2]`` of the piece normal (C6); edge: the
        tangent ``n_a x n_b`` (D22); fixed: none.
        """
        n = self.kind.shape[0]
        L = np.zeros((n, 3, 3))
        L[self.kind == INTERIOR] = np.eye(3)
        face = np.flatnonzero(self.kind == FACE)
        L[face, :, :2] = _tangent_plane(self.nrm[face, 0])
        edge = np.flatnonzero(self.kind == EDGE)
        L[edge, :, 0] = _unit(np.cross(self.nrm[edge, 0], self.nrm[edge, 1]))
        return L


def _signed_volumes6(points: FloatArray, tets: np.ndarray) -> FloatArray:
    return _volumes6_of(points[tets])


def _volumes6_of(X: FloatArray) -> FloatArray:
    """Six times the signed volumes of the tets with corners ``X (m, 4, 3)``."""
    q = X[:, 1:] - X[:, :1]
    return np.einsum("mi,mi->m", np.cross(q[:, 0], q[:, 1]), q[:, 2])


FLIP_FLOOR = 15.0
"""Before the optimization, interior edges of tets whose quality (min dihedral, 180 - max
dihedral) is below this many degrees are removed when that improves the worst tet around them
(:func:`meshing.flips.remove_edges`)."""
PEEL_CUT_REL = 0.08
"""A boundary sliver that caps a sharp edge is peeled only when that cuts the edge by at most
this many ``M f`` (:func:`meshing.flips.peel_slivers`): measured cuts were 0.04-0.05 M f on D5's
spiral ridges, where the kept caps stayed slivers (13.4 -> 5.6 and 24.5 -> 8.8 degrees on seeds
2 and 3), and 0.14 M f on D7's plate rim on seed 3, where the peel lost 15 referee points."""

FINAL_FLIP_FLOOR = 30.0
"""After the last iteration, interior edges of tets of quality below this are removed where
that raises the worst quality around them: a sliver the moves left at 15-18 degrees is often
two edge removals from 22 (D5 and D7 with jittered seeds). 30 (not 20) also takes the tets
whose quality is set by a large angle, 180 - 150: D7 on seed 4 went from 150.0 to 145.7
degrees."""
FINAL_FLIP_MAX_DEG = 150.0
"""... and none that makes a dihedral angle above this and above the ring's largest: the quality
counts a 12-degree angle like a 168-degree one, and traded D6's 151 for 160."""

SNAP_KEEP_VOLUME = 0.05
"""A snap may not shrink a tet below this share of its volume: three vertices of one tet
snapped onto one crease line make it flat (measured on D6: volume ratio 4e-14, 0/180 degrees,
which no move of the other vertex can repair)."""


def _collapsed(vol6: FloatArray, vol0: FloatArray) -> np.ndarray:
    """Tets that the snap flipped or flattened: ``vol6 <= SNAP_KEEP_VOLUME * vol0``."""
    return (vol6 <= SNAP_KEEP_VOLUME * vol0) & (vol0 > 0)


def _crease_chains(
    points: FloatArray,
    faces: np.ndarray,
    bverts: np.ndarray,
    count: np.ndarray,
    leaves: np.ndarray,
    gaps: FloatArray,
    size: FloatArray,
) -> np.ndarray:
    """Promote face vertices lying on a chain of the crease to edge vertices (:data:`CHAIN_REL`).

    points : (n, 3); faces : (k, 3); bverts : (b,) boundary vertex ids; count : (b,) pieces
    held per boundary vertex; leaves, gaps : (b, 3) of :func:`_distinct_pieces` (closest
    first); size : (b,) local ``M f``
    returns : the new count (b,) (a copy)
    """
    from meshing.quality import sharp_edges

    count = count.copy()
    if len(faces) == 0 or bverts.size == 0:
        return count
    pos = np.full(points.shape[0], -1, dtype=np.int64)
    pos[bverts] = np.arange(bverts.size)
    e = pos[sharp_edges(points, faces, SHARP_ANGLE)]
    e = e[(e >= 0).all(axis=1)]
    i = np.concatenate([e[:, 0], e[:, 1]])
    j = np.concatenate([e[:, 1], e[:, 0]])
    pair_i = np.sort(leaves[i, :2], axis=1)
    pair_j = np.sort(leaves[j, :2], axis=1)
    ok = (
        (count[i] == 1)
        & (count[j] == 2)
        & (gaps[i, 1] <= CHAIN_REL * size[i])
        & (pair_i == pair_j).all(axis=1)
        & (pair_i[:, 0] >= 0)
    )
    support = np.bincount(i[ok], minlength=bverts.size)
    count[support >= 2] = 2
    return count


SNAP_ROUNDS = 16
"""Rounds of snapping and demotion in :func:`classify_boundary` (one culprit per flipped tet and
round, each demoted one rank)."""


def classify_boundary(
    f,
    points: FloatArray,
    tets: np.ndarray,
    faces: np.ndarray,
    bmask: np.ndarray,
    size: FloatArray,
    boundary: str = "slip",
) -> tuple[FloatArray, Constraints, dict]:
    """Classify the boundary vertices and snap them onto their face, edge or corner (D22).

    A boundary vertex is held on the distinct pieces of the CSG active set within
    ``NEAR_CREASE_REL M f`` of its value, or within ``CREASE_REL M f`` if it lies on a sharp edge
    of the boundary mesh: one piece makes a face vertex (2 tangent DOF), two an edge vertex
    (1 DOF along ``n_a x n_b``), three with independent normals a corner (fixed). Each is then
    projected onto its pieces (:func:`project_to_pieces`). A vertex whose projection fails, or
    whose move inverts a tet, is put back and demoted (corner -> edge -> face -> fixed).
    With ``boundary="fixed"`` every boundary vertex is fixed (Dirichlet).

    points : (n, 3); tets : (m, 4); faces : (k, 3) outward; bmask : (n,) bool; size : (n,) M f
    returns : snapped points (n, 3), Constraints, info dict (counts, snapped, demoted) and the
    true corners it put a vertex on (:class:`Corners`)
    """
    n = points.shape[0]
    kind = np.zeros(n, dtype=np.int64)
    nref = np.zeros(n, dtype=np.int64)
    leaf = np.full((n, 3), -1, dtype=np.int32)
    nrm = np.zeros((n, 3, 3))
    bverts = np.flatnonzero(bmask)
    points = points.copy()
    info = {"snapped": 0, "demoted": 0, "max_snap_rel": 0.0}
    corners = Corners(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int32), np.zeros((0, 3, 3)))
    if boundary == "fixed" or bverts.size == 0:
        kind[bverts] = FIXED
        return points, Constraints(kind, nref, leaf, nrm), info, corners

    sb = size[bverts]
    ev = f.eval_active(points[bverts], CORNER_REL * float(sb.max()))
    _, ln, ll, gaps = _distinct_pieces(ev, CORNER_REL * sb)
    strict = np.count_nonzero(gaps <= max(CLASSIFY_REL, NEAR_CREASE_REL) * sb[:, None], axis=1)
    loose = np.count_nonzero(gaps <= CREASE_REL * sb[:, None], axis=1)
    sharp = _sharp_vertices(points, faces, n)[bverts]
    count = np.clip(np.where(sharp, loose, strict), 1, 3)
    count = _crease_chains(points, faces, bverts, count, ll, gaps, sb)
    vol3 = np.abs(np.einsum("pi,pi->p", np.cross(ln[:, 0], ln[:, 1]), ln[:, 2]))
    # corners: only the vertex nearest to each true corner (within CORNER_REL) goes there
    corner_like = (count == 3) | (sharp & (count == 2) & np.isfinite(gaps[:, 2]))
    count = np.minimum(count, 2)
    cand = np.flatnonzero(corner_like & (vol3 >= 0.05))
    if cand.size:
        three = np.full(cand.size, 3)
        xc, ok, _ = project_to_pieces(
            f, points[bverts[cand]], ll[cand], ln[cand], three, sb[cand], CORNER_REL * sb.max()
        )
        dist = np.linalg.norm(xc - points[bverts[cand]], axis=1) / sb[cand]
        keep = ok & (dist <= CORNER_REL)
        taken: list[FloatArray] = []
        first: list[int] = []
        for j in np.flatnonzero(keep)[np.argsort(dist[keep])]:
            if all(np.linalg.norm(xc[j] - c) > CREASE_REL * sb[cand[j]] for c in taken):
                taken.append(xc[j])
                first.append(j)
                count[cand[j]] = 3
        if first:
            sel = np.asarray(first)
            corners = Corners(xc[sel], ll[cand[sel]], ln[cand[sel]])
    nref[bverts] = count
    leaf[bverts] = np.where(np.arange(3)[None, :] < count[:, None], ll, -1)
    nrm[bverts] = ln

    x0 = points.copy()
    vol0 = _signed_volumes6(points, tets)
    todo = bverts.copy()
    delta = _SEARCH_REL * float(sb.max())
    for _ in range(SNAP_ROUNDS):
        if todo.size == 0:
            break
        held = todo[nref[todo] > 0]
        points[todo] = x0[todo]
        bad = held[:0]
        if held.size:
            x, ok, nn = project_to_pieces(
                f, x0[held], leaf[held], nrm[held], nref[held], size[held], delta
            )
            points[held[ok]] = x[ok]
            nrm[held[ok]] = nn[ok]
            bad = held[~ok]
        # the culprit of a tet that flipped or collapsed is its vertex that the snap moved the
        # farthest, whichever round moved it (demoting all its moved vertices took crease
        # vertices 0.0005 M f from their edge off it, next to one that moved 0.3 M f: D6)
        flipped = np.flatnonzero(_collapsed(_signed_volumes6(points, tets), vol0))
        todo = bad
        if flipped.size:
            tf = tets[flipped]
            dist = np.linalg.norm(points[tf] - x0[tf], axis=2) / size[tf]
            worst = np.argmax(dist, axis=1)
            rows = np.arange(tf.shape[0])
            culprits = tf[rows, worst][dist[rows, worst] > 0]
            todo = np.union1d(bad, culprits)
        todo = todo[nref[todo] > 0]
        nref[todo] -= 1
        info["demoted"] += int(todo.size)
        leaf[todo] = np.where(np.arange(3)[None, :] < nref[todo, None], leaf[todo], -1)
    points[todo] = x0[todo]
    nref[todo] = 0
    leaf[todo] = -1
    while True:
        flipped = _collapsed(_signed_volumes6(points, tets), vol0)
        culprits = np.unique(tets[flipped].ravel())
        culprits = culprits[np.any(points[culprits] != x0[culprits], axis=1)]
        if culprits.size == 0:
            break
        points[culprits] = x0[culprits]
        nref[culprits] = 0
        leaf[culprits] = -1
    nb = nref[bverts]
    kind[bverts] = np.select([nb == 1, nb == 2], [FACE, EDGE], FIXED)
    kind[bverts[nb == 0]] = FIXED
    move = np.linalg.norm(points - x0, axis=1) / size
    info["snapped"] = int(np.count_nonzero(move > 0))
    info["max_snap_rel"] = float(move.max(initial=0.0))
    return points, Constraints(kind, nref, leaf, nrm), info, corners


@dataclass
class Corners:
    """The true corners :func:`classify_boundary` put a vertex on.

    x : (c, 3) the corner points; leaf : (c, 3) int32 their three pieces; nrm : (c, 3, 3) the
    pieces' unit normals (rows)
    """

    x: FloatArray
    leaf: np.ndarray
    nrm: FloatArray


RESTORE_REL = 0.03
"""How near (times ``M f``) a crease vertex must be to a corner that lost its vertex to be put
on it by :func:`restore_corners`: as near as the twins whose snap demoted the corner vertex
(0.012-0.02 M f on D6). Farther moves disturb the optimization around them: with 0.1 M f, four
corners were restored on D6 and its smallest dihedral angle fell from 12 to 9.6 degrees."""


def restore_corners(
    points: FloatArray, tets: np.ndarray, cons: Constraints, corners: Corners, size: FloatArray
) -> tuple[FloatArray, Constraints, int]:
    """Put a vertex back on every true corner that has lost its corner vertex.

    A snap that inverts a tet demotes the corner vertex when a twin of it sits a few hundredths
    of ``h`` away on one of the corner's creases (D6: 0.024 h); the collapse that removes the
    twin then leaves the corner without a vertex, and the crease chains cut across it (D6: 17
    of the referee's edge points lost at four corners). The crease vertex nearest to such a
    corner is moved onto it and held there when it is within ``RESTORE_REL M f`` of it, unless
    that move would invert a tet.

    points : (n, 3); tets : (m, 4); cons : Constraints (n); corners : from classify_boundary;
    size : (n,) local ``M f``
    returns : points (n, 3), Constraints, the number of corners restored
    """
    from scipy.spatial import cKDTree

    held = np.flatnonzero(cons.nref >= 2)
    if corners.x.shape[0] == 0 or held.size == 0:
        return points, cons, 0
    points = points.copy()
    cons = cons.subset(np.arange(points.shape[0]))
    dist, near = cKDTree(points[held]).query(corners.x, k=1)
    stars = Stars(tets, points.shape[0])
    done = 0
    for c in np.argsort(dist, kind="stable"):
        v = int(held[near[c]])
        if dist[c] > RESTORE_REL * size[v] or cons.nref[v] == 3:
            continue  # the corner has its vertex, or none is near enough to go there
        star = stars(v)
        old = points[v].copy()
        points[v] = corners.x[c]
        if (_signed_volumes6(points, tets[star]) <= 0).any():
            points[v] = old
            continue
        cons.kind[v], cons.nref[v] = FIXED, 3
        cons.leaf[v], cons.nrm[v] = corners.leaf[c], corners.nrm[c]
        done += 1
    return points, cons, done


CHORD_REL = 0.08
"""A boundary edge between two vertices held on the same true edge (a corner counts for each of
its edges) is split at the crease point nearest its midpoint when that point is farther than
this many ``M f`` from the midpoint (the tolerance of the boundary mending,
:data:`meshing.organize.OrganizeParams.mend_tol`). On a tight circle the chord's sagitta
``L^2 / 8R`` exceeds it: on D7's bolt-hole rims (R = 1.7 h) an edge of 1.18 h misses the rim
by 0.104 h at its midpoint, once its ends sit exactly on the rim."""


CHORD_MIN_DEG = 10.0
"""A chord is not split when a new tet would hold three crease vertices (the new one and two
more) and have a dihedral angle below this: where the crease runs through a boundary triangle
of three crease vertices, the split leaves them nearly collinear in one tet, which no move
along the crease opens (D4 with a jittered seed: 10.1 degrees before, 3.5 after). Slivers of
the split with fewer crease vertices are left to the optimizer (D3: 0.9 degrees, fixed)."""


def _min_dihedrals(X: FloatArray) -> FloatArray:
    """Smallest dihedral angle in degrees of each tet with corners ``X`` (r, 4, 3); (r,)."""
    from meshing.quality import dihedral_angles

    r = X.shape[0]
    return dihedral_angles(X.reshape(-1, 3), np.arange(4 * r).reshape(r, 4)).min(axis=1)


def split_crease_chords(
    points: FloatArray,
    tets: np.ndarray,
    faces: np.ndarray,
    cons: Constraints,
    f,
    size: FloatArray,
    delta: float,
    tol: float = CHORD_REL,
    passes: int = 2,
) -> tuple[FloatArray, np.ndarray, np.ndarray, Constraints, FloatArray, int]:
    """Split the crease chords that miss their crease by more than ``tol * M f``
    (:data:`CHORD_REL`).

    The new vertex is the crease point found from the midpoint by :func:`project_to_pieces` on
    the two pieces of the chord; it becomes an edge vertex of those pieces. Every tet around
    the chord is cut in two through it (``b -> q`` and ``a -> q``). A chord is split only when
    that point lies in the middle half of it, no farther from the midpoint than a quarter of
    its length (the ends are on one branch of the crease), when every new tet keeps at least
    1 % of its parent's volume and none with three crease vertices is a sliver
    (:data:`CHORD_MIN_DEG`), and when none of its tets was cut by another chord in the same
    pass, the farthest chords first.

    points : (n, 3); tets : (m, 4) positively oriented; faces : (k, 3) outward boundary faces;
    cons : Constraints of the n vertices; size : (n,) local ``M f``; delta : active-set width
    returns : points (n', 3) (the new ones last), tets (m', 4), their boundary faces, Constraints
    (n'), size (n'), the number of chords split (n' - n)
    """
    split = 0
    for _ in range(passes):
        if len(faces) == 0:
            break
        e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        e = np.unique(e, axis=0)
        a, b = e[:, 0], e[:, 1]
        ref = np.where(cons.kind[a] == EDGE, a, b)
        oth = np.where(cons.kind[a] == EDGE, b, a)
        pair = cons.leaf[ref, :2]
        held = np.where(np.arange(3)[None, :] < cons.nref[oth][:, None], cons.leaf[oth], -2)
        same = (held[:, :, None] == pair[:, None, :]).any(axis=1).all(axis=1)
        cand = np.flatnonzero((cons.kind[ref] == EDGE) & (cons.nref[oth] >= 2) & same)
        if cand.size == 0:
            break
        a, b, ref = a[cand], b[cand], ref[cand]
        mid = 0.5 * (points[a] + points[b])
        sz = 0.5 * (size[a] + size[b])
        x, ok, nn = project_to_pieces(f, mid, cons.leaf[ref], cons.nrm[ref], cons.nref[ref],
                                      sz, delta)  # fmt: skip
        d = points[b] - points[a]
        length2 = np.einsum("ij,ij->i", d, d)
        t = np.einsum("ij,ij->i", x - points[a], d) / length2
        dev = np.linalg.norm(x - mid, axis=1)
        good = ok & (dev > tol * sz) & (dev <= 0.25 * np.sqrt(length2))
        good &= (t >= 0.25) & (t <= 0.75)
        order = np.flatnonzero(good)[np.argsort(-dev[good], kind="stable")]
        if order.size == 0:
            break
        stars = Stars(tets, points.shape[0])  # to find the ring of each chord
        used = np.zeros(tets.shape[0], dtype=bool)
        drop: list[np.ndarray] = []
        new_tets: list[np.ndarray] = []
        new_x: list[FloatArray] = []
        new_of: list[int] = []
        n = points.shape[0]
        for c in order:
            ring = np.intersect1d(stars(a[c]), stars(b[c]))
            if ring.size == 0 or used[ring].any():
                continue
            q = n + len(new_x)
            t1, t2 = tets[ring].copy(), tets[ring].copy()
            X0 = points[t1]  # (r, 4, 3): the ring's corners; q replaces b in t1, a in t2
            X1, X2 = X0.copy(), X0.copy()
            X1[t1 == b[c]] = x[c]
            X2[t2 == a[c]] = x[c]
            t1[t1 == b[c]] = q
            t2[t2 == a[c]] = q
            v_old = _volumes6_of(X0)
            if (np.minimum(_volumes6_of(X1), _volumes6_of(X2)) <= 0.01 * v_old).any():
                continue
            # a sliver with three crease vertices (q and two more) is locked: refuse the split
            held = np.concatenate([t1, t2])
            held = np.where(held == q, 2, cons.nref[np.minimum(held, n - 1)]) >= 2
            locked = (held.sum(axis=1) >= 3) & (
                _min_dihedrals(np.concatenate([X1, X2])) < CHORD_MIN_DEG
            )
            if locked.any():
                continue
            used[ring] = True
            drop.append(ring)
            new_tets.extend([t1, t2])
            new_x.append(x[c])
            new_of.append(c)
        if not new_x:
            break
        k = len(new_x)
        src = ref[np.asarray(new_of)]
        points = np.concatenate([points, np.asarray(new_x)])
        tets = np.concatenate([np.delete(tets, np.concatenate(drop), axis=0), *new_tets])
        cons = Constraints(
            np.concatenate([cons.kind, np.full(k, EDGE, dtype=cons.kind.dtype)]),
            np.concatenate([cons.nref, np.full(k, 2, dtype=cons.nref.dtype)]),
            np.concatenate([cons.leaf, np.where(np.arange(3) < 2, cons.leaf[src], -1)]),
            np.concatenate([cons.nrm, nn[np.asarray(new_of)]]),
        )
        size = np.concatenate([size, sz[np.asarray(new_of)]])
        faces, _ = boundary_vertices(tets, None, points.shape[0])
        split += k
    return points, tets, faces, cons, size, split


# ---------------------------------------------------------------------------------------------
# 4. the reduced system (13): assembly and the two solvers


class ReducedSystem:
    """The reduced system (13) in padded form, with the fixed 3x3 block pattern of the mesh.

    Every vertex keeps three unknowns, the coefficients of the columns of its basis ``L_v``
    (:meth:`Constraints.bases`); unknowns past ``ncol[v]`` (zero columns) get an identity
    diagonal and a zero right-hand side, so they stay 0 and ``Pr^T H Pr`` is exactly the
    submatrix of the other unknowns. Element matrices are reduced tet by tet,
    ``L_b^T H_k L_b`` with ``L_b = diag(L_v0, .., L_v3)`` (12 x 12), and summed into the vertex
    block pattern (BSR, blocks ``(3, 3)``) with one ``bincount`` per iteration.

    tets : (m, 4) int; ncol : (n,) int in 0..3
    """

    def __init__(self, tets: np.ndarray, ncol: np.ndarray) -> None:
        n, m = ncol.shape[0], tets.shape[0]
        self.n, self.m, self.tets = n, m, tets
        self.pad = np.arange(3)[None, :] >= ncol[:, None]
        self.ndof = int(np.count_nonzero(~self.pad))
        key, inv = np.unique((tets[:, :, None] * n + tets[:, None, :]).ravel(), return_inverse=True)
        rows = key // n
        self.indices = (key % n).astype(np.int32)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=n))])
        self.nblocks = key.shape[0]
        self.diag_pos = np.flatnonzero(rows == self.indices)
        self.blk_idx = (inv.reshape(m, 16)[:, :, None] * 9 + np.arange(9)).reshape(m, 144)
        self.vtx_idx = (tets[:, :, None] * 3 + np.arange(3)).ravel()
        self.dia_idx = (tets[:, :, None] * 9 + np.arange(9)).reshape(m, 36)

    def vertex_sum(self, G: FloatArray) -> FloatArray:
        """Sum element vectors ``(m, 4, 3)`` into vertex vectors ``(n, 3)``."""
        r = np.bincount(self.vtx_idx, weights=G.ravel(), minlength=3 * self.n)
        return r.reshape(self.n, 3)

    def gradient(self, G: FloatArray, L: FloatArray) -> FloatArray:
        """Reduced gradient ``Pr^T R`` as (n, 3), zero at padded unknowns.

        G : (n, 3) vertex gradient; L : (n, 3, 3) bases
        """
        return np.where(self.pad, 0.0, np.einsum("nic,ni->nc", L, G))

    def blocks(
        self, Hr: FloatArray, rows: np.ndarray | None = None, old: FloatArray | None = None
    ) -> FloatArray:
        """(nblocks, 3, 3) blocks ``L_i^T H_ij L_j`` in the BSR pattern, summed over the tets
        ``rows`` (all when None) whose reduced Hessians are ``Hr (len(rows), 12, 12)``; with
        ``old (m, 12, 12)``, of the change ``Hr - old[rows]``. The scatter is
        :func:`meshing.kernels.scatter_blocks`, equal bit for bit to :meth:`blocks_numpy`."""
        rows = np.arange(Hr.shape[0]) if rows is None else np.asarray(rows, dtype=np.int64)
        old = np.zeros((0, 12, 12)) if old is None else old
        out = _kernels.scatter_blocks(self.blk_idx, rows, _f64(Hr), old, 9 * self.nblocks)
        return out.reshape(self.nblocks, 3, 3)

    def blocks_numpy(self, Hr: FloatArray, rows: np.ndarray | None = None) -> FloatArray:
        """The numpy reference of :meth:`blocks` (without ``old``)."""
        k = Hr.shape[0]
        idx = self.blk_idx if rows is None else self.blk_idx[rows]
        h = Hr.reshape(k, 4, 3, 4, 3).transpose(0, 1, 3, 2, 4)
        out = np.bincount(idx.ravel(), weights=h.ravel(), minlength=9 * self.nblocks)
        return out.reshape(self.nblocks, 3, 3)

    def vertex_blocks(self, Hr: FloatArray, rows: np.ndarray | None = None) -> FloatArray:
        """(n, 3, 3) diagonal blocks ``L_i^T H_ii L_i`` only (block-diagonal method), summed
        over the tets ``rows`` as :meth:`blocks`."""
        idx = self.dia_idx if rows is None else self.dia_idx[rows]
        d = np.stack([Hr[:, 3 * a : 3 * a + 3, 3 * a : 3 * a + 3] for a in range(4)], axis=1)
        out = np.bincount(idx.ravel(), weights=d.ravel(), minlength=9 * self.n)
        return out.reshape(self.n, 3, 3)

    def expand(self, a: FloatArray, L: FloatArray) -> FloatArray:
        """Vertex displacements ``dZ = Pr a`` (n, 3) from the coefficients ``a (n, 3)``."""
        return np.einsum("nic,nc->ni", L, np.where(self.pad, 0.0, a))


SPLU_MAX_DOF = 3_000
"""Reduced systems up to this size are factorized by ``splu``, larger ones solved by CG
preconditioned with the inverse vertex blocks (block Jacobi). SuperLU fills in heavily on
3-D meshes (14 x the nonzeros at 4.5k unknowns, 0.3-0.5 s), while CG reaches a relative
residual of 1e-3 in about 60 iterations (10 ms) there."""

CG_RTOL, CG_MAXITER = 1e-3, 300
"""Inexact Newton: CG stops at this relative residual (any CG iterate is a descent direction)."""

FULL_MAX_TETS = 1_000_000
"""``method="auto"`` uses the full Newton method up to this many tets, then the block-diagonal
method."""

_LM_START, _LM_UP, _LM_DOWN, _LM_MAX = 1e-4, 10.0, 3.0, 1e6
"""Levenberg-Marquardt: start, factor on a failed line search, divisor on success, give-up."""


def _damped(blocks: FloatArray, pad: np.ndarray, lam: float) -> FloatArray:
    """Vertex blocks with ``lam diag`` added and the identity on padded unknowns.

    blocks : (n, 3, 3); pad : (n, 3) bool
    """
    dg = np.einsum("nii->ni", blocks)
    floor = 1e-12 * max(float(dg.max(initial=0.0)), 1e-300)
    out = blocks.copy()
    out[:, [0, 1, 2], [0, 1, 2]] = np.where(pad, 1.0, dg + lam * np.maximum(dg, floor) + floor)
    return out


def _solve_full(sys_: ReducedSystem, blocks: FloatArray, rhs: FloatArray, lam: float):
    """Solve ``(Pr^T H Pr + lam diag) a = rhs`` (padded form); returns ``a (n, 3)``.

    blocks : (nblocks, 3, 3) from :meth:`ReducedSystem.blocks`; rhs : (n, 3)
    """
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    data = blocks.copy()
    data[sys_.diag_pos] = _damped(blocks[sys_.diag_pos], sys_.pad, lam)
    n3 = 3 * sys_.n
    b = rhs.ravel()
    if sys_.ndof <= SPLU_MAX_DOF:
        A = sp.bsr_matrix((data, sys_.indices, sys_.indptr), shape=(n3, n3))
        return spla.splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A").solve(b).reshape(-1, 3)
    dinv = np.linalg.inv(data[sys_.diag_pos])
    # _pcg with this preconditioner, in numba (kernels.pcg_bsr3: the same iterates bit for bit)
    indptr, indices = sys_.indptr.astype(np.int64), sys_.indices.astype(np.int64)
    a, _ = _kernels.pcg_bsr3(indptr, indices, data, _f64(b), dinv, CG_RTOL, CG_MAXITER)
    return a.reshape(-1, 3)


def _dot(a: FloatArray, b: FloatArray) -> float:
    # einsum, not BLAS: a threaded BLAS ddot on a loaded machine costs 10-100 x more here
    return float(np.einsum("i,i->", a, b))


def _pcg(A, b: FloatArray, precond, rtol: float = CG_RTOL, maxiter: int = CG_MAXITER):
    """Preconditioned conjugate gradients from ``x = 0`` for SPD ``A``; returns (x, iterations).

    Every iterate is a descent direction of the quadratic model, so stopping early is safe.
    """
    x = np.zeros_like(b)
    r = b.copy()
    z = precond(r)
    p = z.copy()
    rz = _dot(r, z)
    stop = rtol * np.sqrt(_dot(b, b))
    k = 0
    while k < maxiter:
        k += 1
        Ap = A @ p
        pAp = _dot(p, Ap)
        if not pAp > 0:
            break
        alpha = rz / pAp
        x += alpha * p
        r -= alpha * Ap
        if np.sqrt(_dot(r, r)) <= stop:
            break
        z = precond(r)
        rz_new = _dot(r, z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x, k


def _solve_blocks(sys_: ReducedSystem, vblocks: FloatArray, rhs: FloatArray, lam: float):
    """Independent per-vertex systems ``(B_i + lam diag B_i) a_i = r_i`` (Ivanenko-Charakhch'yan:
    the off-diagonal blocks of (13) dropped). vblocks : (n, 3, 3); rhs : (n, 3)."""
    B = _damped(vblocks, sys_.pad, lam)
    return np.linalg.solve(B, np.where(sys_.pad, 0.0, rhs)[:, :, None])[:, :, 0]


# ---------------------------------------------------------------------------------------------
# 5. the optimization loop: Newton iterations, line search (14), eps-continuation (D21)

F_SCALE = 1.2
"""``M f(x) = F_SCALE h(x)``: the strut scale of the self-organization (D2), the unit of the
boundary tolerances here."""

ARMIJO = 1e-4
TAU_MIN = 1e-3
FTOL = 1e-9
"""Stop when the relative decrease of F in an iteration falls below this (ALGORITHM.md 7)."""

EPS_START = 1.0
"""First eps of the continuation, in units of the target volume (D21)."""

EXPAND = 3
"""After an accepted full step, up to this many doublings of it are tried (a sliver's vertex
moves only about half its distance to the barrier per Newton step)."""

FACE_DEV_REL = 0.05
"""A line-search step may not move a boundary face's centroid farther from u = 0 than it was in
the input or than this many ``M f``, whichever is larger: vertices next to a crease that slide
away from it would otherwise deepen the chamfer of a face bridging the crease (D2 at h = 0.25:
0.08 h -> 0.17 h)."""

UNTANGLE_BELOW = 0.0
"""The eps-continuation starts when the smallest ``det S`` is at most this."""

METHODS = ("auto", "newton", "block")
BOUNDARY = ("slip", "fixed")


@dataclass
class OptimizeResult:
    """The optimized points, their tets, JSON-ready statistics and how each vertex was allowed
    to move. Points and tets are the input's (in the same order) unless pinned short edges were
    collapsed or crease chords split; ``kept`` maps them back.

    points : (n', 3) float; kind : (n',) int, INTERIOR / FACE / EDGE / FIXED; stats : dict
    """

    points: FloatArray
    stats: dict[str, Any]
    kind: np.ndarray | None = None
    tets: np.ndarray | None = None
    """The tets over ``points``: the input's unless the connectivity was improved."""
    faces: np.ndarray | None = None
    """Their outward boundary faces."""
    kept: np.ndarray | None = None
    """(n',) the input index of each point (-1: a point added on a crease chord)."""


def _search_delta(size: FloatArray, bmask: np.ndarray) -> float:
    """The active-set width of the projections: ``_SEARCH_REL`` times the largest boundary
    ``M f`` (of any vertex when there is no boundary)."""
    return _SEARCH_REL * float(size[bmask].max(initial=size.max(initial=1.0)))


def _sizes(sizing, x: FloatArray) -> FloatArray:
    """Target edge length ``h(x)`` from a SizingField, a callable or a number."""
    if callable(sizing):
        return np.asarray(sizing(x), dtype=np.float64)
    return np.full(x.shape[0], float(sizing))


def _min_det(X: FloatArray, s: FloatArray) -> float:
    S = _kernels.tet_jacobians(_f64(X), _f64(s), _BREF)  # element_jacobians, bit for bit
    return float(np.linalg.det(S).min(initial=np.inf))


def _dihedral_extremes(points: FloatArray, tets: np.ndarray) -> tuple[float, float]:
    from meshing.quality import dihedral_angles

    if len(tets) == 0:
        return float("nan"), float("nan")
    dih = dihedral_angles(points, tets)
    return float(dih.min()), float(dih.max())


SHARP_KEEP_MARGIN = 2.0
"""A boundary edge sharper than ``SHARP_ANGLE`` in the input must stay sharper than
``min(its input angle, SHARP_ANGLE + SHARP_KEEP_MARGIN)`` degrees (the referee's sharp-edge
recovery must not drop: D1's concave circles turn by only 40 degrees)."""


def _normal_jump(points: FloatArray, pair: np.ndarray) -> FloatArray:
    """Angle (degrees) between the normals of the face pairs ``pair (e, 2, 3)``."""
    X = points[pair]  # (e, 2, 3, 3)
    n = _unit(np.cross(X[:, :, 1] - X[:, :, 0], X[:, :, 2] - X[:, :, 0]))
    return np.degrees(np.arccos(np.clip(np.einsum("ei,ei->e", n[:, 0], n[:, 1]), -1.0, 1.0)))


def _sharp_edge_faces(points: FloatArray, faces: np.ndarray) -> tuple[np.ndarray, FloatArray]:
    """The face pairs ``(e, 2)`` of the boundary edges whose normals jump by more than
    ``SHARP_ANGLE`` and the angle each must keep (:data:`SHARP_KEEP_MARGIN`)."""
    if len(faces) == 0:
        return np.zeros((0, 2), dtype=np.int64), np.zeros(0)
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    owner = np.repeat(np.arange(len(faces)), 3)
    key = e[:, 0] * (int(faces.max()) + 1) + e[:, 1]
    order = np.argsort(key, kind="stable")
    k = key[order]
    first = np.flatnonzero((k[:-1] == k[1:]) & np.r_[True, k[1:-1] != k[:-2]])
    single = np.r_[k[1:-1] != k[2:], True][first] if len(k) > 2 else np.ones(len(first), bool)
    first = first[single]  # edges in exactly two faces
    pairs = np.stack([owner[order[first]], owner[order[first + 1]]], axis=1)
    ang = _normal_jump(points, faces[pairs])
    keep = ang > SHARP_ANGLE
    return pairs[keep], np.minimum(ang[keep], SHARP_ANGLE + SHARP_KEEP_MARGIN)


class _LineSearch:
    """Trial points ``V(Z + tau dZ)`` and the Armijo test (14).

    Face and edge vertices are projected back onto their pieces (:func:`project_to_pieces`);
    a vertex whose projection fails (it left its surface or edge, or slid across a crease) is
    frozen for the rest of this line search and the trial is repeated without its move.
    """

    def __init__(
        self,
        f,
        tets,
        cons: Constraints,
        size: FloatArray,
        delta: float,
        faces: np.ndarray,
        face_dev0: FloatArray,
        points0: FloatArray,
    ) -> None:
        self.f, self.tets, self.cons, self.size, self.delta = f, tets, cons, size, delta
        self.slide = np.flatnonzero((cons.kind == FACE) | (cons.kind == EDGE))
        self.faces = faces
        fsize = size[faces].mean(axis=1)
        self.face_allowed = np.maximum(face_dev0, FACE_DEV_REL * fsize)
        self.sharp_faces, self.sharp_min = _sharp_edge_faces(points0, faces)

    def face_deviation(self, Z: FloatArray, which: np.ndarray) -> FloatArray:
        """|u| / |grad u| at the centroids of the boundary faces ``which``."""
        u, g = self.f.eval(Z[self.faces[which]].mean(axis=1))
        return np.abs(u) / np.maximum(np.linalg.norm(g, axis=1), 1e-300)

    def trial(self, Z: FloatArray, step: FloatArray, frozen: np.ndarray):
        """Returns the trial points, the unit normals of the moved sliding vertices (their ids)
        and the ids of sliding vertices that failed: their projection failed, or a boundary
        face of theirs moved its centroid farther from u = 0 than allowed (its distance in
        the input or ``FACE_DEV_REL M f``, whichever is larger)."""
        Zt = Z + step
        mv = self.slide[~frozen[self.slide] & np.any(step[self.slide] != 0, axis=1)]
        if mv.size == 0:
            return Zt, mv, np.zeros((0, 3, 3)), mv
        c = self.cons
        x, ok, nrm = project_to_pieces(
            self.f, Zt[mv], c.leaf[mv], c.nrm[mv], c.nref[mv], self.size[mv], self.delta
        )
        Zt[mv] = x
        bad = mv[~ok]
        moved = np.zeros(Z.shape[0], dtype=bool)
        moved[mv[ok]] = True
        which = np.flatnonzero(moved[self.faces].any(axis=1))
        if which.size:
            far = which[self.face_deviation(Zt, which) > self.face_allowed[which]]
            if far.size:
                culprits = self.faces[far].ravel()
                bad = np.union1d(bad, culprits[moved[culprits]])
        if self.sharp_faces.size:
            pair = self.faces[self.sharp_faces]  # (e, 2, 3)
            near = np.flatnonzero(moved[pair.reshape(-1, 6)].any(axis=1))
            if near.size:
                ang = _normal_jump(Zt, pair[near])
                dull = near[ang < self.sharp_min[near]]
                if dull.size:
                    culprits = pair[dull].ravel()
                    bad = np.union1d(bad, culprits[moved[culprits]])
        return Zt, mv, nrm, bad

    def search(self, Z, dZ, F0, grad_v, energy, tau0):
        """Armijo backtracking: (Z_new, F_new, tau, (ids, normals), frozen count) or None."""
        frozen = np.zeros(Z.shape[0], dtype=bool)
        tau = tau0
        while tau >= TAU_MIN * tau0:
            for _ in range(4):
                step = tau * dZ
                step[frozen] = 0.0
                Zt, mv, nrm, bad = self.trial(Z, step, frozen)
                if bad.size == 0:
                    break
                frozen[bad] = True
            else:
                tau *= 0.5
                continue
            slope = float(np.einsum("ni,ni->", grad_v, step))
            if slope >= 0:
                return None
            Ft = energy(Zt)
            if Ft <= F0 + ARMIJO * slope:
                best = (Zt, Ft, tau, (mv, nrm), int(frozen.sum()))
                if tau == tau0 == 1.0 and EXPAND > 1:
                    best = self._expand(Z, dZ, frozen, energy, best)
                return best
            tau *= 0.5
        return None

    def _expand(self, Z, dZ, frozen, energy, best):
        """After a full step is accepted, try 2, 4, .. times it while F keeps decreasing."""
        tau = 1.0
        for _ in range(EXPAND):
            tau *= 2.0
            step = tau * dZ
            step[frozen] = 0.0
            Zt, mv, nrm, bad = self.trial(Z, step, frozen)
            if bad.size:
                break
            Ft = energy(Zt)
            if not Ft < best[1]:
                break
            best = (Zt, Ft, tau, (mv, nrm), best[4])
        return best


SHARPEN_POWERS = (4.0, 8.0, 16.0)
"""After the functional F of the paper has converged, the optimizer minimizes
``sum_k w_k phi_k^p`` from there for these powers in turn (same constraints, solver and line
search): the power weights the few worst tets, whose vertices the minimum of F trades against
their many good neighbours, ever more like a max-norm. On the benchmark cases F's minimum leaves
the worst tets at 14-18 degrees; the powers lift them to 17-22 degrees in 10-18 iterations."""

SWITCH_FTOL = 1e-6
"""Relative decrease of F below which the first phase hands over to the sharpening phase (its
last iterations before the 1e-9 of ALGORITHM.md change angles by < 0.01 degree)."""

SHARPEN_FTOL = 1e-7
"""Stop rule of the sharpening phase (relative decrease of its functional)."""

SHARPEN_ITERATIONS = 6
"""Most iterations of the sharpening phase."""

REUSE_REL, REUSE_DET = 3e-2, 0.1
"""Element Hessians are reused from an earlier iteration while none of the tet's vertices has
moved more than ``REUSE_REL`` target sizes since, its ``det S`` has not changed by more than
``REUSE_DET`` relatively (a sliver's Hessian changes fast), and ``eps``, the power and the
target size are unchanged (the latter within ``REUSE_REL``): after the first iterations only
the tets around the worst ones still move, and the Hessians are the dominant cost. The
gradient is always exact, and any SPD approximation of the Hessian still gives a descent
direction for the line search."""


class _ElementCache:
    """Reduced element Hessians ``(m, 12, 12)``, their assembled system blocks and the tets'
    dihedral extremes, recomputed only for the tets that moved (:data:`REUSE_REL`).

    The blocks are updated by adding the assembled change of the recomputed tets, so an
    iteration late in the run costs little more than its gradient. The dihedral extremes
    serve the progress reports; the final figures are computed afresh.
    """

    def __init__(self, system: ReducedSystem, method: str, tets: np.ndarray) -> None:
        self.system, self.method, self.tets = system, method, tets
        self.X: FloatArray = np.zeros((0, 4, 3))
        self.s: FloatArray = np.zeros(0)
        self.d: FloatArray = np.zeros(0)
        self.H: FloatArray | None = None
        self.blocks: FloatArray | None = None
        self.Xa: FloatArray | None = None
        self.dmin: FloatArray = np.zeros(0)
        self.dmax: FloatArray = np.zeros(0)
        self.key: tuple[float, float] | None = None
        self.computed = 0
        self.last = 0

    def _assemble(self, H: FloatArray, rows: np.ndarray | None) -> FloatArray:
        if self.method == "newton":
            return self.system.blocks(H, rows)
        return self.system.vertex_blocks(H, rows)

    def update(
        self, X: FloatArray, s: FloatArray, bases: FloatArray, eps: float, power: float
    ) -> FloatArray:
        """Bring the cache up to date; returns the assembled blocks (``(nblocks, 3, 3)`` for
        Newton, ``(n, 3, 3)`` for the block-diagonal method).

        X : (m, 4, 3); s : (m,); bases : (m, 4, 3, 3)
        """
        d = np.linalg.det(_kernels.tet_jacobians(_f64(X), _f64(s), _BREF))
        full = self.H is None or self.key != (eps, power)
        if full:
            redo = np.arange(X.shape[0])
        else:
            move = np.abs(X - self.X).max(axis=(1, 2)) / s
            stale = (move > REUSE_REL) | (np.abs(s / self.s - 1.0) > REUSE_REL)
            stale |= np.abs(d - self.d) > REUSE_DET * np.minimum(np.abs(d), np.abs(self.d))
            redo = np.flatnonzero(stale)
        self.key = (eps, power)
        self.last = int(redo.size)
        self.computed += self.last
        if full:
            _, _, self.H = element_derivatives(X, s, eps, bases=bases, power=power)
            self.X, self.s, self.d = X.copy(), s.copy(), d
            self.blocks = self._assemble(self.H, None)
        elif redo.size:
            _, _, H = element_derivatives(X[redo], s[redo], eps, bases=bases[redo], power=power)
            if self.method == "newton":
                self.blocks += self.system.blocks(H, redo, self.H)
            else:
                self.blocks += self._assemble(H - self.H[redo], redo)
            self.H[redo], self.X[redo], self.s[redo], self.d[redo] = H, X[redo], s[redo], d[redo]
        return self.blocks

    def angles(self, X: FloatArray, s: FloatArray) -> tuple[float, float]:
        """Min and max dihedral angle (degrees) of the tets ``X (m, 4, 3)``, recomputing only
        the tets whose vertices moved more than ``1e-3 s`` since their last evaluation."""
        from meshing.quality import dihedral_angles

        if self.Xa is None:
            redo = np.arange(X.shape[0])
            self.Xa = X.copy()
            self.dmin, self.dmax = np.empty(X.shape[0]), np.empty(X.shape[0])
        else:
            redo = np.flatnonzero(np.abs(X - self.Xa).max(axis=(1, 2)) > 1e-3 * s)
        if redo.size:
            Xr = X[redo].reshape(-1, 3)
            dih = dihedral_angles(Xr, np.arange(Xr.shape[0]).reshape(-1, 4))
            self.dmin[redo], self.dmax[redo] = dih.min(axis=1), dih.max(axis=1)
            self.Xa[redo] = X[redo]
        return float(self.dmin.min(initial=np.inf)), float(self.dmax.max(initial=-np.inf))


def optimize_mesh(
    points: FloatArray,
    tets: np.ndarray,
    f,
    sizing,
    *,
    boundary: str = "slip",
    faces: np.ndarray | None = None,
    method: str = "auto",
    max_iterations: int = 50,
    sharpen: bool = True,
    collapse: bool = True,
    progress: Callable[[int, int, dict], None] | None = None,
    cancel: Callable[[], bool] | None = None,
) -> OptimizeResult:
    """Move the vertices, connectivity fixed, to minimize the distortion functional F.

    With ``collapse``, the connectivity is first improved where no vertex move can help: with
    slip boundaries, short edges from a crease or corner vertex to another boundary vertex are
    collapsed (:func:`meshing.mend.collapse_pinned_edges`: no move of a vertex held on its
    crease repairs the needles they make); then interior edges of slivers are removed
    (:func:`meshing.flips.remove_edges`, the boundary unchanged). The result carries the tets
    it was optimized on.

    Phase 1 minimizes F of the paper (with the eps-continuation while tets are inverted) until
    its relative decrease falls below ``SWITCH_FTOL`` (``FTOL`` without sharpening); phase 2
    (``sharpen``) then minimizes ``sum w phi^p`` for each p of ``SHARPEN_POWERS`` until
    ``SHARPEN_FTOL`` or ``SHARPEN_ITERATIONS``.

    Parameters
    ----------
    points : (n, 3) float
        Vertices (not modified).
    tets : (m, 4) int
        Tetrahedra; inverted ones are allowed (they are untangled by the eps-continuation).
    f : Implicit
        The domain's implicit function (``eval_active`` is used to classify and project the
        boundary vertices).
    sizing : SizingField, callable ``h(x)`` or float
        Target edge length; the targets are ``M' h(c_k)`` with the volume-matched ``M'`` (D20).
    boundary : ``"slip"`` or ``"fixed"``
        Slip: boundary vertices slide on their face or sharp edge, corners stay (D22);
        fixed: boundary vertices do not move (Dirichlet).
    faces : (k, 3) int, optional
        Outward boundary triangles (computed from ``tets`` when omitted).
    method : ``"auto"``, ``"newton"`` (full sparse Newton) or ``"block"`` (block-diagonal)
        ``auto`` picks Newton up to ``FULL_MAX_TETS`` tets.
    max_iterations : int
        Most Newton iterations of phase 1 (all eps stages together); phase 2 adds at most
        ``SHARPEN_ITERATIONS``.
    sharpen : bool
        Run phase 2.
    collapse : bool
        Collapse pinned short edges (slip boundaries only) and remove sliver edges first.
    progress : callable ``(iteration, total, info)``, optional
        Called after every iteration; ``info`` has ``phase``, ``min_dihedral``,
        ``max_dihedral``, ``F``, ``eps``, ``inverted``, ``tau``, ``lambda``, ``frozen``.
    cancel : callable returning bool, optional
        Polled every iteration; True raises ``MeshingError`` with code ``canceled``.

    Returns
    -------
    OptimizeResult
        ``points (n', 3)``, ``tets (m', 4)`` over them (``kept`` (n',): the input index of
        each point; n' < n only after collapses) and ``stats``: method, iterations, time_s, F
        and dihedral extremes and inverted counts before and after, the eps schedule, vertex
        kinds, collapses, stop reason.
    """
    from meshing._typing import as_cells, as_points
    from meshing.errors import MeshingError

    t_start = time.perf_counter()
    if boundary not in BOUNDARY:
        raise ValueError(f"`boundary` must be one of {BOUNDARY}, got {boundary!r}")
    if method not in METHODS:
        raise ValueError(f"`method` must be one of {METHODS}, got {method!r}")
    points_in = as_points(points)
    Z = points_in.copy()
    tets = as_cells(tets, 4, "tets")
    n, m = Z.shape[0], tets.shape[0]
    if method == "auto":
        method = "newton" if m <= FULL_MAX_TETS else "block"
    faces, bmask = boundary_vertices(tets, faces, n)

    size_v = F_SCALE * _sizes(sizing, Z)
    dmin_before, dmax_before = _dihedral_extremes(Z, tets)
    inverted_before = int(np.count_nonzero(_signed_volumes6(Z, tets) <= 0))
    Z, cons, snap, corners = classify_boundary(f, Z, tets, faces, bmask, size_v, boundary)
    kept = np.arange(n)
    collapsed = CollapseStats()
    # on a valid mesh only: a tangled one is untangled first, connectivity as given
    collapse = collapse and inverted_before == 0
    restored = chords = 0
    if collapse and boundary == "slip" and len(faces):
        # corners first, so that the collapse takes their twins into them (and again after it,
        # for the corners whose move a twin blocked)
        Z, cons, restored = restore_corners(Z, tets, cons, corners, size_v)
        Z, tets, kept = collapse_pinned_edges(
            Z, tets, cons.nref, f, lambda x: F_SCALE * _sizes(sizing, x), stats=collapsed
        )
        if len(kept) < n:
            cons = cons.subset(kept)
            points_in, size_v = points_in[kept], size_v[kept]
            faces, bmask = boundary_vertices(tets, None, len(kept))
        Z, cons, again = restore_corners(Z, tets, cons, corners, size_v)
        restored += again
        Z, tets, faces, cons, size_v, chords = split_crease_chords(
            Z, tets, faces, cons, f, size_v, _search_delta(size_v, bmask)
        )
        if chords:
            points_in = np.concatenate([points_in, Z[-chords:]])
            kept = np.concatenate([kept, np.full(chords, -1, dtype=kept.dtype)])
            bmask = boundary_vertices(tets, faces, Z.shape[0])[1]
        n, m = Z.shape[0], tets.shape[0]
    flipped = FlipStats()
    if collapse:
        # interior edges only: the boundary faces and the constraints stay as they are
        tets = remove_edges(Z, tets, FLIP_FLOOR, stats=flipped)
        if boundary == "slip":
            # slivers of four surface points: what a crack filler left that no flip repairs
            m_before = tets.shape[0]
            cut = PEEL_CUT_REL * float(np.median(size_v))
            tets = peel_slivers(Z, tets, FLIP_FLOOR, bmask, stats=flipped, sharp_cut=cut)
            if tets.shape[0] < m_before:
                faces, _ = boundary_vertices(tets, None, n)
        m = tets.shape[0]
    system = ReducedSystem(tets, cons.ncol)
    delta = _search_delta(size_v, bmask)
    u0, g0 = (
        f.eval(points_in[faces].mean(axis=1))
        if len(faces) and boundary == "slip"
        else (
            np.zeros(len(faces)),
            np.ones((len(faces), 3)),
        )
    )
    face_dev0 = np.abs(u0) / np.maximum(np.linalg.norm(g0, axis=1), 1e-300)
    search = _LineSearch(f, tets, cons, size_v, delta, faces, face_dev0, points_in)
    cache = _ElementCache(system, method, tets)

    def targets(Zc: FloatArray) -> FloatArray:
        return target_sizes(Zc, tets, _sizes(sizing, Zc[tets].mean(axis=1)))

    s = targets(Z)
    d_min = _min_det(Z[tets], s)
    eps = 0.0 if d_min > UNTANGLE_BELOW else EPS_START
    F_before = float(element_energy(Z[tets], s, 0.0).sum()) if d_min > 0 else float("inf")
    w_total = float(UNIT_VOLUME * np.sum(s**3))
    lam = _LM_START
    power, phase, phase_it = 1.0, 1, 0
    total = max_iterations + (SHARPEN_ITERATIONS * len(SHARPEN_POWERS) if sharpen else 0)
    history: list[dict[str, Any]] = []
    eps_schedule: list[float] = []
    reason = "max_iterations"
    it = 0

    def next_phase() -> bool:
        """Switch to the next sharpening power; False when there is none left."""
        nonlocal power, phase, phase_it, lam
        if phase > len(SHARPEN_POWERS) or not sharpen or eps > 0:
            return False
        power, phase, phase_it, lam = SHARPEN_POWERS[phase - 1], phase + 1, 0, _LM_START
        return True

    while True:
        limit = max_iterations if phase == 1 else SHARPEN_ITERATIONS
        if phase_it >= limit:
            if next_phase():
                continue
            break
        if cancel is not None and cancel():
            raise MeshingError("the job was canceled", code="canceled")
        it += 1
        phase_it += 1
        s = targets(Z)
        X = Z[tets]
        L = cons.bases()
        Lt = L[tets]
        E, G, _ = element_derivatives(X, s, eps, hessian="none", power=power)
        blocks = cache.update(X, s, Lt, eps, power)
        F0 = float(E.sum())
        grad_v = system.vertex_sum(G)
        R = system.gradient(grad_v, L)

        def energy(Zt: FloatArray, s=s, eps=eps, power=power) -> float:
            return float(element_energy(Zt[tets], s, eps, power=power).sum())

        found = None
        while lam <= _LM_MAX:
            if method == "newton":
                a = _solve_full(system, blocks, -R, lam)
            else:
                a = _solve_blocks(system, blocks, -R, lam)
            dZ = system.expand(a, L)
            move = np.linalg.norm(dZ, axis=1) / size_v
            tau0 = min(1.0, 1.0 / max(float(move.max(initial=0.0)), 1e-300))
            found = search.search(Z, dZ, F0, grad_v, energy, tau0)
            if found is not None:
                break
            lam *= _LM_UP
        eps_schedule.append(float(eps))
        if found is None:
            lam = _LM_START
            if next_phase():
                continue
            reason = "line_search"
            break
        Z, F1, tau, (mv, nrm), frozen = found
        cons.nrm[mv] = np.where(
            (np.arange(3)[None, :] < cons.nref[mv, None])[:, :, None], nrm, cons.nrm[mv]
        )
        lam = max(lam / _LM_DOWN, 1e-12)
        dec = (F0 - F1) / max(abs(F0), 1e-300)
        d_min = _min_det(Z[tets], s)
        eps_used = eps
        if eps > 0:
            # D21: sigma from the decrease, target mu_t, then the next eps (0 once valid)
            sigma = max(dec, 0.1)
            mu_t = (1.0 - sigma) * float(chi(np.array([d_min]), eps)[0][0])
            eps = float(2.0 * np.sqrt(mu_t * (mu_t - d_min))) if d_min < mu_t else 0.0
        dmn, dmx = cache.angles(Z[tets], s)
        info = {
            "iteration": it,
            "phase": phase,
            "F": F1 / w_total,
            "eps": eps_used,
            "tau": tau,
            "lambda": lam,
            "frozen": frozen,
            "hessians": cache.last,
            "min_dihedral": dmn,
            "max_dihedral": dmx,
            "inverted": int(np.count_nonzero(_signed_volumes6(Z, tets) <= 0)),
        }
        history.append(info)
        if progress is not None:
            progress(it, total, info)
        if eps_used == 0.0 and eps == 0.0:
            tol = SHARPEN_FTOL if phase > 1 else (SWITCH_FTOL if sharpen else FTOL)
            if dec < tol:
                if next_phase():
                    continue
                reason = "converged"
                break

    flipped_after = FlipStats()
    if collapse:
        # the moves are done: the interior edges of the tets they left worst, if that helps
        tets = remove_edges(
            Z, tets, FINAL_FLIP_FLOOR, stats=flipped_after, max_dihedral=FINAL_FLIP_MAX_DEG
        )
    s = targets(Z)
    vol6 = _signed_volumes6(Z, tets)
    inverted_after = int(np.count_nonzero(vol6 <= 0))
    F_after = float(element_energy(Z[tets], s, 0.0).sum()) if inverted_after == 0 else np.inf
    dmin_after, dmax_after = _dihedral_extremes(Z, tets)
    stats = {
        "method": method,
        "boundary": boundary,
        "iterations": len(history),
        "iterations_sharpen": sum(1 for h in history if h["phase"] > 1),
        "stop": reason,
        "time_s": time.perf_counter() - t_start,
        "F_before": _finite(F_before / w_total),
        "F_after": _finite(F_after / float(UNIT_VOLUME * np.sum(s**3))),
        "min_dihedral_before": dmin_before,
        "max_dihedral_before": dmax_before,
        "min_dihedral_after": dmin_after,
        "max_dihedral_after": dmax_after,
        "inverted_before": inverted_before,
        "inverted_after": inverted_after,
        "eps_schedule": eps_schedule,
        "vertices": cons.counts(),
        "snapping": snap,
        "collapsed": dataclasses.asdict(collapsed),
        "chords_split": int(chords),
        "corners_restored": int(restored),
        "edges_removed": dataclasses.asdict(flipped),
        "edges_removed_after": dataclasses.asdict(flipped_after),
        "reduced_dof": system.ndof,
        "hessians_computed": cache.computed,
        "history": history,
    }
    return OptimizeResult(
        points=Z, stats=stats, kind=cons.kind.copy(), tets=tets, faces=faces, kept=kept
    )


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None
