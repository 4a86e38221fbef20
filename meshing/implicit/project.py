"""Projection V onto ``{u = 0}``: iteration (4) with stop rule (5) (ALGORITHM.md section 1).

``p <- p - tau u(p) g / |g|^2`` with ``tau = 1``, stopped when ``|u| <= eps_proj |g|`` with
``eps_proj = tol_rel * size`` (D3). Safeguards, per point:

1. each step is capped at the local size ``M f(p)``;
2. ``tau`` is halved when ``|u|`` has grown in two consecutive steps;
3. a point with ``|g| < tol.grad_min`` is stopped and reported as not converged;
4. optionally, the total move of one call is capped (``max_move``, 0.25 M f inside the
   self-organization loop, D8); a point that reaches the cap stops there, not converged.

For a max-type ``u`` near a convex edge the active branches alternate and the Newton steps land
exactly on the edge (and on the corner near a corner), which lets vertices settle on features.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from meshing._typing import FloatArray, as_points, tol
from meshing.implicit.base import Implicit

__all__ = ["project"]


def _per_point(value: npt.ArrayLike, n: int, name: str) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim > 1 or (arr.ndim == 1 and arr.shape[0] != n):
        raise ValueError(f"`{name}` must be a scalar or have shape ({n},), got {arr.shape}")
    out = np.broadcast_to(arr, (n,)).copy()
    if not np.all(out > 0):
        raise ValueError(f"`{name}` must be > 0")
    return out


def project(
    f: Implicit,
    x: npt.ArrayLike,
    size: npt.ArrayLike,
    tol_rel: float = tol.proj_rel,
    max_sweeps: int = 30,
    max_move: npt.ArrayLike | None = None,
) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """Project points onto ``{u = 0}`` with the damped Newton iteration (4).

    Parameters
    ----------
    f : Implicit
        The implicit function (its ``eval`` gives ``u`` and the active-branch gradient).
    x : (n, 3) float
        Start points (not modified).
    size : (n,) float or float
        Local target size ``M f(x)``: the step cap and the scale of the tolerance.
    tol_rel : float
        Stop when ``|u| <= tol_rel * size * |g|`` (rule (5)).
    max_sweeps : int
        Most Newton steps per point.
    max_move : (n,) float or float, optional
        Cap of the total displacement of each point in this call.

    Returns
    -------
    x_new : (n, 3) float
    converged : (n,) bool
        False for points that ran out of sweeps, hit ``max_move`` or have a vanishing gradient.
    """
    x = as_points(x, "x").copy()
    n = x.shape[0]
    size = _per_point(size, n, "size")
    cap = None if max_move is None else _per_point(max_move, n, "max_move")
    start = x.copy()
    tau = np.ones(n)
    growth = np.zeros(n, dtype=np.int64)
    prev = np.full(n, np.inf)
    converged = np.zeros(n, dtype=bool)
    running = np.ones(n, dtype=bool)

    for sweep in range(max_sweeps + 1):
        ids = np.flatnonzero(running)
        if ids.size == 0:
            break
        u, g = f.eval(x[ids])
        gn = np.linalg.norm(g, axis=1)
        au = np.abs(u)
        done = au <= tol_rel * size[ids] * gn
        flat = ~done & (gn < tol.grad_min)
        converged[ids[done]] = True
        running[ids[done | flat]] = False
        if sweep == max_sweeps:
            break
        go = ~(done | flat)
        ids, u, g, gn, au = ids[go], u[go], g[go], gn[go], au[go]

        grew = au > prev[ids]
        growth[ids] = np.where(grew, growth[ids] + 1, 0)
        halve = growth[ids] >= 2
        tau[ids[halve]] *= 0.5
        growth[ids[halve]] = 0
        prev[ids] = au

        step = (-tau[ids] * u / (gn * gn))[:, None] * g
        length = np.linalg.norm(step, axis=1)
        shrink = np.minimum(1.0, size[ids] / np.maximum(length, 1e-300))
        new = x[ids] + step * shrink[:, None]

        if cap is not None:
            total = new - start[ids]
            dist = np.linalg.norm(total, axis=1)
            over = dist > cap[ids]
            if np.any(over):
                new[over] = start[ids[over]] + total[over] * (cap[ids[over]] / dist[over])[:, None]
                running[ids[over]] = False
        x[ids] = new
    return x, converged
