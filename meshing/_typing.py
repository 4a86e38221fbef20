"""Array conventions and the one tolerance object of the numerical core.

Points are rows ``(n, 3) float64``; tetrahedra ``(m, 4) int64``; triangles ``(k, 3) int64``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class Tolerance:
    """Relative tolerances used across the core (ALGORITHM.md section 0 and 12)."""

    active_rel: float = 1e-8
    """delta_k / M: children within this of the extreme value are active (D6)."""
    proj_rel: float = 1e-3
    """eps_proj / (M f): stop rule (5) of the projection (D3)."""
    fd_rel: float = 1e-4
    """delta_FD / M for finite-difference gradients of black-box functions (D7)."""
    grad_min: float = 1e-12
    """|grad u| below this stops the projection and flags the point."""


tol = Tolerance()


def as_points(x: npt.ArrayLike, name: str = "points") -> FloatArray:
    """Return ``x`` as a C-contiguous ``(n, 3) float64`` array, or raise ``ValueError``."""
    arr = np.asarray(x, dtype=np.float64, order="C")
    if arr.ndim == 1 and arr.shape[0] == 3:
        arr = arr.reshape(1, 3)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"`{name}` must have shape (n, 3), got {arr.shape}")
    return arr


def as_cells(c: npt.ArrayLike, k: int, name: str = "cells") -> IntArray:
    """Return ``c`` as a C-contiguous ``(m, k) int64`` array, or raise ``ValueError``."""
    arr = np.asarray(c, dtype=np.int64, order="C")
    if arr.ndim != 2 or arr.shape[1] != k:
        raise ValueError(f"`{name}` must have shape (m, {k}), got {arr.shape}")
    return arr
