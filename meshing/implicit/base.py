"""Implicit functions: the base class, the evaluation record and the generalized gradient.

Convention (ALGORITHM.md section 1): ``u < 0`` inside the domain, ``u > 0`` outside, ``u`` close
to a signed distance near ``{u = 0}``. Every node of an implicit tree evaluates, vectorized over
points ``x : (n, 3) float``,

- ``_value(x) -> u (n,)``
- ``_grad(x) -> (u (n,), g (n, 3), leaf (n,) int32)``: the gradient of the active branch and the
  local id of the primitive it comes from,
- ``_active(x, delta) -> (u, g, leaf, act_u (n, K), act_g (n, K, 3), act_leaf (n, K))``: up to
  ``K = 3`` smooth pieces whose value is within ``delta`` of ``u``, closest first, unused slots with
  ``act_leaf = -1``, ``act_u = nan`` and ``act_g = 0``.

Leaf ids are local to a node (``0 .. n_leaves - 1`` in depth-first order); a Boolean offsets the ids
of its children. A primitive that is itself a maximum of smooth pieces (box, cylinder, cone) reports
each active piece with its own gradient and the primitive's id, so edges and corners of one box have
several active entries.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import numpy.typing as npt

from meshing._typing import FloatArray, as_points, tol
from meshing.parallel import map_rows

K_ACTIVE = 3
"""Number of active pieces kept per point (ALGORITHM.md section 1, D6)."""

_FEAS_TOL = 1e-9
"""Relative slack of the constraints ``n_i . g >= 1`` when a candidate is checked."""


@dataclass(frozen=True)
class Leaf:
    """One primitive of an implicit tree.

    ``index`` is the leaf id returned by ``eval_leaf``; ``name`` is the tag name (its own name,
    else the nearest named ancestor, else ``"<type>_<index>"``); ``tag >= 1`` is shared by all
    leaves with the same name.
    """

    index: int
    name: str
    tag: int
    type: str
    primitive: Implicit = field(repr=False, compare=False)


@dataclass
class Evaluation:
    """Everything a mesher needs at a batch of points.

    Attributes
    ----------
    u : (n,) float
        Function values (exact).
    g : (n, 3) float
        Gradient of the active branch.
    leaf : (n,) int32
        Id of the primitive of the active branch.
    act_u : (n, K) float
        Values of the active pieces (``nan`` where unused).
    act_g : (n, K, 3) float
        Gradients of the active pieces, carried through transforms and sign flips (0 where unused).
    act_leaf : (n, K) int32
        Leaf id of each active piece, ``-1`` where unused. One leaf can appear several times
        (the faces of one box).
    ggen : (n, 3) float
        Generalized gradient: minimum-norm ``g`` with ``n_i . g >= 1`` over the active unit normals,
        scaled by the mean ``|g_i|``; equal to ``g`` where one piece is active.
    """

    u: FloatArray
    g: FloatArray
    leaf: npt.NDArray[np.int32]
    act_u: FloatArray
    act_g: FloatArray
    act_leaf: npt.NDArray[np.int32]
    ggen: FloatArray

    @property
    def n_active(self) -> npt.NDArray[np.int64]:
        """(n,) int: number of active pieces at each point."""
        return np.count_nonzero(self.act_leaf >= 0, axis=1)


class Implicit:
    """Base class of the nodes of an implicit tree (see the module docstring for the protocol)."""

    type: str = "implicit"
    name: str | None = None

    # --- protocol implemented by subclasses -------------------------------------------------
    def _value(self, x: FloatArray) -> FloatArray:
        raise NotImplementedError

    def _grad(self, x: FloatArray) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int32]]:
        raise NotImplementedError

    def _active(self, x: FloatArray, delta: float) -> tuple:
        raise NotImplementedError

    def bounds(self) -> tuple[FloatArray, FloatArray]:
        """Axis-aligned box ``(lo (3,), hi (3,))`` containing ``{u <= 0}``, ``inf`` if unbounded."""
        raise NotImplementedError

    @property
    def _leaf_specs(self) -> list[tuple[Implicit, str | None]]:
        """Depth-first list of ``(primitive, resolved name or None)``."""
        raise NotImplementedError

    def lipschitz(self, lo: FloatArray, hi: FloatArray) -> float:
        """Upper bound of ``|grad u|`` on the box ``[lo, hi]`` (``inf`` when unknown).

        ``|u(x) - u(y)| <= L |x - y|`` inside the box; the voxel topology estimate uses it to
        decide the sign of whole blocks of cells from one value.
        """
        return np.inf

    # --- public API ---------------------------------------------------------------------------
    @property
    def n_leaves(self) -> int:
        return len(self._leaf_specs)

    # Every evaluation treats points independently, so large arrays are evaluated in blocks
    # on both cores (meshing.parallel.map_rows: the same bits as one call).
    def __call__(self, x: npt.ArrayLike) -> FloatArray:
        """Values ``u : (n,) float`` at ``x : (n, 3) float``."""
        return map_rows(self._value, as_points(x, "x"))

    def eval(self, x: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """``(u (n,), g (n, 3))``: value and gradient of the active branch."""
        u, g, _ = map_rows(self._grad, as_points(x, "x"))
        return u, g

    def eval_leaf(self, x: npt.ArrayLike) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int32]]:
        """``(u (n,), g (n, 3), leaf (n,) int32)``: also the id of the active primitive."""
        return map_rows(self._grad, as_points(x, "x"))

    def eval_active(self, x: npt.ArrayLike, delta: float | None = None) -> Evaluation:
        """Full evaluation with the active sets within ``delta`` and the generalized gradient.

        ``delta`` defaults to ``tol.active_rel`` times the diameter of the bounding box (1 when the
        box is unbounded); the mesher passes ``1e-8 * M``.
        """
        x = as_points(x, "x")
        if delta is None:
            delta = tol.active_rel * self.diameter()
        return map_rows(self._evaluation, x, float(delta))

    def _evaluation(self, x: FloatArray, delta: float) -> Evaluation:
        u, g, leaf, au, ag, al = self._active(x, delta)
        ggen = generalized_gradient(ag, al, g)
        return Evaluation(u=u, g=g, leaf=leaf, act_u=au, act_g=ag, act_leaf=al, ggen=ggen)

    def diameter(self) -> float:
        """Diagonal of the bounding box, or 1.0 when the box is unbounded or empty."""
        lo, hi = self.bounds()
        d = float(np.linalg.norm(hi - lo))
        return d if np.isfinite(d) and d > 0 and np.all(hi >= lo) else 1.0

    @cached_property
    def leaves(self) -> list[Leaf]:
        """The primitives of the tree; the list index is the leaf id."""
        tags: dict[str, int] = {}
        out = []
        for k, (prim, name) in enumerate(self._leaf_specs):
            label = name if name is not None else f"{prim.type}_{k}"
            tag = tags.setdefault(label, len(tags) + 1)
            out.append(Leaf(index=k, name=label, tag=tag, type=prim.type, primitive=prim))
        return out

    @property
    def tag_names(self) -> dict[int, str]:
        """``{tag: name}`` for the tags ``1..T``."""
        return {leaf.tag: leaf.name for leaf in self.leaves}

    @property
    def leaf_tags(self) -> npt.NDArray[np.int32]:
        """(L,) int32: the tag of each leaf id, so ``leaf_tags[leaf]`` tags faces."""
        return np.array([leaf.tag for leaf in self.leaves], dtype=np.int32)

    # --- operators, for notebooks and tests ---------------------------------------------------
    def __or__(self, other: Implicit) -> Implicit:
        from meshing.implicit.csg import Union

        return Union([self, other])

    def __and__(self, other: Implicit) -> Implicit:
        from meshing.implicit.csg import Intersection

        return Intersection([self, other])

    def __sub__(self, other: Implicit) -> Implicit:
        from meshing.implicit.csg import Difference

        return Difference([self, other])


def select_active(
    u: FloatArray,
    vals: FloatArray,
    grads: FloatArray,
    leaf_ids: npt.NDArray[np.int32],
    delta: float,
    k: int = K_ACTIVE,
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int32]]:
    """Keep the ``k`` candidate pieces closest to ``u`` among those within ``delta``.

    Parameters
    ----------
    u : (n,) float
        The node value (the extreme of the candidates).
    vals : (n, m) float
        Candidate values (``nan`` for unused slots).
    grads : (n, m, 3) float
        Candidate gradients.
    leaf_ids : (n, m) int32
        Candidate leaf ids, ``-1`` for unused slots.

    Returns
    -------
    act_u : (n, k) float, act_g : (n, k, 3) float, act_leaf : (n, k) int32
    """
    n, m = vals.shape
    dist = np.abs(vals - u[:, None])
    dist = np.where((leaf_ids >= 0) & (dist <= delta), dist, np.inf)
    order = np.argsort(dist, axis=1, kind="stable")[:, :k]
    flat = (order + (m * np.arange(n))[:, None]).ravel()  # linear indices into the (n, m) rows
    kk = order.shape[1]
    used = np.isfinite(dist.ravel()[flat]).reshape(n, kk)
    act_u = np.where(used, vals.ravel()[flat].reshape(n, kk), np.nan)
    act_g = np.where(used[:, :, None], grads.reshape(-1, 3)[flat].reshape(n, kk, 3), 0.0)
    act_leaf = np.where(used, leaf_ids.ravel()[flat].reshape(n, kk), -1).astype(np.int32)
    if m < k:
        pad = k - m
        act_u = np.concatenate([act_u, np.full((n, pad), np.nan)], axis=1)
        act_g = np.concatenate([act_g, np.zeros((n, pad, 3))], axis=1)
        act_leaf = np.concatenate([act_leaf, np.full((n, pad), -1, np.int32)], axis=1)
    return act_u, act_g, act_leaf


_SUBSETS = [s for r in (1, 2, 3) for s in itertools.combinations(range(K_ACTIVE), r)]


def generalized_gradient(
    act_g: FloatArray, act_leaf: npt.NDArray[np.int32], g: FloatArray | None = None
) -> FloatArray:
    """Minimum-norm cone rule of ALGORITHM.md section 1 (D6).

    With the unit normals ``n_i = g_i/|g_i|`` of the active pieces, return the ``g`` of minimum
    norm with ``n_i . g >= 1`` for all i, times the mean ``|g_i|``. The quadratic program is solved
    exactly by its KKT conditions: the optimum is ``N_S^T (N_S N_S^T)^-1 1`` for the subset S of
    constraints that are tight, with non-negative multipliers; all 7 subsets of at most 3 pieces
    are tried and the feasible candidate of least norm wins. One piece gives ``n``, two give the
    bisector ``(n_1 + n_2)/(1 + n_1.n_2)``, three independent ones ``N^-1 1`` unless a multiplier
    is negative (active-set elimination). If no candidate is feasible (normals not in an open
    half-space) the normalized mean of the normals is used, and failing that the primary normal.

    Parameters
    ----------
    act_g : (n, K, 3) float
    act_leaf : (n, K) int32, ``-1`` where unused.
    g : (n, 3) float, optional
        Gradient of the active branch, used where no piece is usable.

    Returns
    -------
    ggen : (n, 3) float
    """
    n = act_g.shape[0]
    norms = np.linalg.norm(act_g, axis=2)
    valid = (act_leaf >= 0) & (norms > tol.grad_min)
    nrm = np.where(valid[:, :, None], act_g / np.where(valid, norms, 1.0)[:, :, None], 0.0)
    count = valid.sum(axis=1)
    mean_norm = np.where(count > 0, (norms * valid).sum(axis=1) / np.maximum(count, 1), 0.0)

    best = np.zeros((n, 3))
    best_norm = np.full(n, np.inf)
    multi = count > 1
    if np.any(multi):
        for subset in _SUBSETS:
            idx = list(subset)
            ok = multi & valid[:, idx].all(axis=1)
            if not np.any(ok):
                continue
            cand = np.zeros((n, 3))
            if len(idx) == 1:
                cand[ok] = nrm[ok, idx[0]]
            elif len(idx) == 2:
                c = np.einsum("ij,ij->i", nrm[:, idx[0]], nrm[:, idx[1]])
                ok &= 1.0 + c > 1e-9
                cand[ok] = (nrm[ok, idx[0]] + nrm[ok, idx[1]]) / (1.0 + c[ok])[:, None]
            else:
                sub = nrm[ok][:, idx]  # (p, 3, 3), rows are normals
                gram = sub @ sub.transpose(0, 2, 1)
                det = np.linalg.det(gram)
                good = np.abs(det) > 1e-12
                lam = np.zeros((sub.shape[0], 3))
                if np.any(good):
                    rhs = np.ones((int(good.sum()), 3, 1))
                    lam[good] = np.linalg.solve(gram[good], rhs)[..., 0]
                good &= np.all(lam >= -1e-12, axis=1)
                cand_ok = np.einsum("pk,pkj->pj", lam, sub)
                where_ok = np.flatnonzero(ok)
                ok[where_ok[~good]] = False
                cand[where_ok[good]] = cand_ok[good]
            dots = np.einsum("nkj,nj->nk", nrm, cand)
            feasible = np.all((dots >= 1.0 - _FEAS_TOL) | ~valid, axis=1)
            cn = np.linalg.norm(cand, axis=1)
            take = ok & feasible & (cn < best_norm)
            best[take] = cand[take]
            best_norm[take] = cn[take]

    single = count == 1
    if np.any(single):
        first = np.argmax(valid, axis=1)
        best[single] = nrm[single, first[single]]
        best_norm[single] = 1.0

    missing = ~np.isfinite(best_norm) & (count > 0)
    if np.any(missing):
        mean = nrm[missing].sum(axis=1)
        mn = np.linalg.norm(mean, axis=1)
        first = nrm[missing, np.argmax(valid[missing], axis=1)]
        best[missing] = np.where(
            (mn > 1e-12)[:, None], mean / np.where(mn > 1e-12, mn, 1.0)[:, None], first
        )
    ggen = best * mean_norm[:, None]
    none = count == 0
    if np.any(none) and g is not None:
        ggen[none] = g[none]
    return ggen
