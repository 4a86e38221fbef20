"""Voxel estimate of the Euler characteristic of ``{u < 0}`` (ALGORITHM.md section 6(a), D18).

A cell of a regular grid is occupied when ``u`` at its centre is negative. The union of the
closed occupied cubes is a cubical complex whose Euler characteristic is ``V - E + F - C``, the
counts of lattice vertices, edges, faces and cells that touch an occupied cell. Each of the 8
kinds of lattice entity is identified by the axes it spans (none: vertex; one: edge; two: face;
three: cell); along a spanned axis it has one neighbouring cell, along the others two, so its
"touches an occupied cell" mask is an OR of shifted slices of the zero-padded occupancy grid.

Reference values (chi(solid) = chi(boundary)/2): ball 1, genus-g handlebody 1 - g, each inner
cavity +1.
"""

from __future__ import annotations

import itertools
import logging

import numpy as np
import numpy.typing as npt

from meshing.implicit import Implicit

__all__ = ["MAX_CELLS", "chi_of_cells", "estimate_chi", "euler_characteristic", "occupancy"]

log = logging.getLogger(__name__)

MAX_CELLS = 8_000_000
"""Default cap of the cells of both grids of :func:`estimate_chi` together."""

_CHUNK = 1_000_000
"""Points per evaluation of ``u`` when filling the occupancy grid."""


def _grid(lo: npt.ArrayLike, hi: npt.ArrayLike, spacing: float):
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo) & np.isfinite(hi)):
        raise ValueError("`lo` and `hi` must be finite 3-vectors")
    if not np.all(hi > lo):
        raise ValueError("`hi` must exceed `lo` in every component")
    if not (np.isfinite(spacing) and spacing > 0):
        raise ValueError(f"`spacing` must be > 0, got {spacing!r}")
    shape = np.maximum(np.ceil((hi - lo) / spacing - 1e-9), 1).astype(np.int64)
    origin = 0.5 * (lo + hi) - 0.5 * spacing * shape
    return origin, shape


_BLOCK = 4
"""Cells per block side for the Lipschitz shortcut of :func:`occupancy`."""


def _signs(f: Implicit, pts: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """``u`` at ``pts (m, 3)``, evaluated in chunks."""
    out = np.zeros(pts.shape[0])
    for k in range(0, pts.shape[0], _CHUNK):
        out[k : k + _CHUNK] = f(pts[k : k + _CHUNK])
    return out


def _lattice(origin, spacing, shape, offset):
    """Points ``origin + (index + offset) * spacing`` of a ``shape`` lattice, ``(prod, 3)``."""
    axes = [origin[a] + (np.arange(shape[a]) + offset) * spacing for a in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _plain_occupancy(f, origin, spacing, shape):
    """Cell-by-cell occupancy, evaluated in slabs of about ``_CHUNK`` points."""
    nx, ny, nz = (int(v) for v in shape)
    occ = np.zeros((nx, ny, nz), dtype=bool)
    yz = _lattice(origin, spacing, (1, ny, nz), 0.5)[:, 1:]
    per = max(1, _CHUNK // (ny * nz))
    for i0 in range(0, nx, per):
        xs = origin[0] + (np.arange(i0, min(i0 + per, nx)) + 0.5) * spacing
        pts = np.concatenate([np.repeat(xs, yz.shape[0])[:, None], np.tile(yz, (xs.size, 1))], 1)
        occ[i0 : i0 + xs.size] = (f(pts) < 0).reshape(xs.size, ny, nz)
    return occ


def occupancy(
    f: Implicit,
    lo: npt.ArrayLike,
    hi: npt.ArrayLike,
    spacing: float,
    accelerate: bool = True,
) -> npt.NDArray[np.bool_]:
    """Grid ``(nx, ny, nz) bool`` of the cells of side ``spacing`` with ``u(centre) < 0``.

    The grid is centred on the box. With ``accelerate``, ``u`` is first evaluated at the centres
    of blocks of 4^3 cells; a block whose value exceeds ``L`` times the distance to its farthest
    cell centre (``L = f.lipschitz`` on the grid box) takes that sign for all its cells, and only
    the other blocks are evaluated cell by cell. The result equals the plain evaluation.
    """
    origin, shape = _grid(lo, hi, spacing)
    b = _BLOCK
    nb = -(-shape // b)
    lip = f.lipschitz(origin, origin + nb * b * spacing) if accelerate else np.inf
    if not np.isfinite(lip) or np.prod(nb) < 8:
        return _plain_occupancy(f, origin, spacing, shape)

    centres = _lattice(origin, b * spacing, nb, 0.5)
    u_block = _signs(f, centres)
    reach = lip * np.sqrt(3.0) * 0.5 * (b - 1) * spacing
    undecided = np.flatnonzero(np.abs(u_block) <= reach * (1.0 + 1e-9) + 1e-300)
    blocks = np.broadcast_to((u_block < 0)[:, None], (u_block.size, b**3)).copy()
    local = _lattice(np.zeros(3), spacing, (b, b, b), 0.5) - 0.5 * b * spacing
    per = max(1, _CHUNK // b**3)
    for k in range(0, undecided.size, per):
        ids = undecided[k : k + per]
        pts = (centres[ids][:, None, :] + local[None, :, :]).reshape(-1, 3)
        blocks[ids] = (f(pts) < 0).reshape(-1, b**3)
    full = blocks.reshape(nb[0], nb[1], nb[2], b, b, b).transpose(0, 3, 1, 4, 2, 5)
    full = full.reshape(nb[0] * b, nb[1] * b, nb[2] * b)
    return np.ascontiguousarray(full[: shape[0], : shape[1], : shape[2]])


def chi_of_cells(occ: npt.NDArray[np.bool_]) -> int:
    """Euler characteristic of the union of the closed cubes marked in ``occ (nx, ny, nz) bool``."""
    pad = np.pad(occ, 1)
    n = occ.shape
    chi = 0
    for span in itertools.product((0, 1), repeat=3):
        # along a spanned axis an entity has one neighbouring cell (padded offset 1), else two
        offsets = [(1,) if s else (0, 1) for s in span]
        extent = [n[a] if span[a] else n[a] + 1 for a in range(3)]
        touched = np.zeros(extent, dtype=bool)
        for o in itertools.product(*offsets):
            touched |= pad[
                o[0] : o[0] + extent[0], o[1] : o[1] + extent[1], o[2] : o[2] + extent[2]
            ]
        chi += (-1) ** sum(span) * int(np.count_nonzero(touched))
    return chi


def euler_characteristic(f: Implicit, lo: npt.ArrayLike, hi: npt.ArrayLike, spacing: float) -> int:
    """Voxel Euler characteristic of ``{u < 0}`` within the box ``[lo, hi]`` at ``spacing``."""
    return chi_of_cells(occupancy(f, lo, hi, spacing))


def estimate_chi(
    f: Implicit,
    lo: npt.ArrayLike,
    hi: npt.ArrayLike,
    h: float,
    max_cells: int = MAX_CELLS,
    fine: float = 1.0 / 8.0,
) -> tuple[int, bool]:
    """Euler characteristic of ``{u < 0}`` at spacings ``2 fine h`` and ``fine h`` (default
    ``h/4`` and ``h/8``; the pipeline uses ``h/2`` and ``h/4`` for costly data nodes).

    When the two grids together would exceed ``max_cells`` cells, both spacings are coarsened
    by the same factor (keeping their ratio 2) and a warning says so.

    Returns
    -------
    chi : int
        The value on the finer grid.
    consistent : bool
        Whether both grids agree; a warning is logged when they do not.
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    fine = h * fine
    cells = float(np.prod(np.ceil((hi - lo) / fine))) * (1.0 + 1.0 / 8.0)
    if cells > max_cells:
        coarsened = fine * (cells / max_cells) ** (1.0 / 3.0)
        log.warning(
            "Euler characteristic: h/8 = %.4g needs %.3g cells; coarsened to spacings %.4g "
            "and %.4g (%.2f h and %.2f h) to stay within %d cells",
            fine, cells, coarsened, 2 * coarsened, coarsened / h, 2 * coarsened / h, max_cells,
        )  # fmt: skip
        fine = coarsened
    chi_coarse = euler_characteristic(f, lo, hi, 2.0 * fine)
    chi_fine = euler_characteristic(f, lo, hi, fine)
    consistent = chi_coarse == chi_fine
    if not consistent:
        log.warning(
            "Euler characteristic estimate differs between spacing %.4g (%d) and %.4g (%d)",
            2.0 * fine, chi_coarse, fine, chi_fine,
        )  # fmt: skip
    return chi_fine, consistent
