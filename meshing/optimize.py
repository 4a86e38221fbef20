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

import numpy as np

from meshing._typing import FloatArray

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
    return np.einsum("mai,aj->mij", X, _BREF) / s[:, None, None]


def element_energy(X: FloatArray, s: FloatArray, eps: float = 0.0, theta: float = THETA):
    """Element energies ``E_k = w_k phi(S_k)`` with ``w_k = UNIT_VOLUME s_k^3``.

    X : (m, 4, 3); s : (m,)
    returns : (m,) float (``+inf`` for a tet with ``chi <= 0``)
    """
    return UNIT_VOLUME * s**3 * phi_value(element_jacobians(X, s), eps, theta)


def element_derivatives(
    X: FloatArray,
    s: FloatArray,
    eps: float = 0.0,
    theta: float = THETA,
    hessian: str = "psd",
    bases: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray | None]:
    """Element energies, vertex gradients and vertex Hessians (chain rule through ``S = X^T B``).

    ``dE/dX_ai = w sum_j B_aj (dphi/dS)_ij`` and ``d2E/dX_ai dX_bk = w J^T H9 J`` with
    ``J = _JREF / s``. For ``hessian="psd"`` the modes of the analytic eigensystem are mapped to
    vertex space directly (``u_a v_b^T`` becomes ``(B v_b) (x) u_a``) and, with ``bases``, reduced
    to the vertices' sliding bases, so neither the 9 x 9 nor the 12 x 12 matrix is formed first.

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
    E = w * phi
    G = (w / s)[:, None, None] * np.einsum("aj,mij->mai", _BREF, dphi)
    if hessian == "none":
        return E, G, None
    if hessian == "psd":
        U, V, q, lam = _eigensystem(S, eps, theta)
        P = np.einsum("aj,mjc->mac", _BREF, V) / s[:, None, None]
        W = _modes(P, U, q)  # (m, 12, 9), index 3 a + i
        if bases is not None:
            W = np.einsum("makc,makd->macd", bases, W.reshape(m, 4, 3, 9)).reshape(m, 12, 9)
        return E, G, (W * (w[:, None] * np.maximum(lam, 0.0))[:, None, :]) @ W.transpose(0, 2, 1)
    if hessian == "eigh":
        h9 = psd_project_eigh(phi_hessian(S, eps, theta))
    elif hessian == "exact":
        h9 = phi_hessian(S, eps, theta)
    else:
        raise ValueError(f"`hessian` must be psd, eigh, exact or none, got {hessian!r}")
    H = np.matmul(_JREF.T, np.matmul(h9, _JREF)) * (w / (s * s))[:, None, None]
    if bases is not None:
        Lb = np.zeros((m, 12, 12))
        for a in range(4):
            Lb[:, 3 * a : 3 * a + 3, 3 * a : 3 * a + 3] = bases[:, a]
        H = np.matmul(Lb.transpose(0, 2, 1), np.matmul(H, Lb))
    return E, G, H
