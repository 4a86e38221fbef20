"""Pre-flight estimate of a job: volume, boundary area, vertex count, and the limits.

Runs before any meshing, in well under a second for the benchmark cases: the domain is sampled at
the first ``2^16`` points of the R3 low-discrepancy sequence (Roberts' generalized golden ratio:
``frac(1/2 + n alpha)`` with ``alpha_k = phi^-k``, ``phi^4 = phi + 1``) in its box grown by the
band half-width ``b`` (the same points every time, so the estimate of a job never changes; the
scrambled Sobol points of ``scipy.stats`` used before gave the same volumes within 1 % and areas
and vertex counts within 2.5 % on the benchmark and reference shapes, but importing
``scipy.stats`` took 0.8 s of every worker's warm-up). From the samples:

- ``volume = |sampled box| * share of samples inside the bounds with u < 0``;
- ``area = |sampled box| * share of samples with |u|/|g| < b``, divided by ``2 b``, where
  ``b = max(h_min, diameter / 100) / 2``;
- ``vertices``: the expected size of the seed lattice of ALGORITHM.md section 5 (BCC with density
  ``2 / h(x)^3``, points closer than ``2 eps_b = 2 eps_hat F_scale h(x)`` to the boundary removed),
  i.e. ``N = 2 * integral over Omega of h^-3`` plus the (negative) boundary term of the removed
  layer, about ``-2 * 0.24 * integral over the boundary of h^-2 dA``; both are sampled at once
  as ``2 * integral of h^-3`` over the samples deeper than the layer. The self-organization
  moves these points, and its surface refinement adds some where the boundary mesh misses the
  surface by more than ``0.08 h`` (organize.py): on chords of surfaces curved on the scale of
  ``h``. That is the term ``integral over the boundary of psi(c) h^-2 dA`` with
  ``c = h (|k1| + |k2|) / 2`` (the mean absolute principal curvature times h) and the ramp
  ``psi(c) = clip(3.5 (c - 0.2), 0, 1.1)``, fitted on spheres and cylinders meshed at h = 0.2
  to 0.75 of their radius (a sphere at h = R/2 gains 1.2 vertices per h^2 of its area, one at
  h = R/5 none). It is sampled on at most 2048 of the band samples, each moved onto ``u = 0``
  by one Newton step, with the curvatures from central differences of the unit normal (step
  ``0.05 h``). Without it a sphere of radius 2 h was estimated at 46 vertices and meshed with
  103; with it, the 24 reference shapes of ``tests/reliability/shapes.py`` meshed at coarse h
  have 0.80 to 1.03 times the estimated count (S5 of RELIABILITY.md asks for 0.5 to 2).

Limits: an unbounded domain without ``options.bounds`` is refused (``SpecError`` at ``domain``),
``h`` below ``1e-4`` of the box diameter is refused (``LimitError``, "h is too fine"), a box
without any inside sample is refused (``EmptyDomainError``), and so is an estimate above
``max_vertices`` (``LimitError``).
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from typing import Any

import numpy as np

from meshing._typing import FloatArray
from meshing.compile import compile_domain
from meshing.errors import EmptyDomainError, LimitError, SpecError
from meshing.sizing import sizing_from_spec

__all__ = ["DEFAULT_MAX_VERTICES", "Estimate", "preflight"]

log = logging.getLogger(__name__)

DEFAULT_MAX_VERTICES = 1_000_000
"""Default vertex cap."""
SAMPLES_LOG2 = 16
"""log2 of the number of samples."""
MIN_H_REL = 1e-4
"""Smallest accepted h relative to the diameter of the bounds."""
SEED_LAYER = 2 * 0.1 * 1.2
"""Removed seed layer ``2 eps_hat F_scale`` in units of h (ALGORITHM.md sections 0 and 5)."""
LATTICE_DENSITY = 2.0
"""Seed points per h^3 of a BCC lattice of spacing h."""
REFINE_RAMP = (0.2, 3.5, 1.1)
"""Surface refinement: ``(c0, slope, cap)`` of ``psi(c) = clip(slope (c - c0), 0, cap)``, the
vertices added per h^2 of boundary where the mean absolute principal curvature times h is
``c``."""
CURVATURE_SAMPLES = 2048
"""Band samples at most at which the curvature is evaluated."""
CURVATURE_STEP = 0.05
"""Step of the central differences of the normal, in units of h."""


@dataclass(frozen=True)
class Estimate:
    """Pre-flight figures of a job.

    ``bounds = (min, max)`` is the box the mesher should use: ``options.bounds`` intersected with
    the domain's own box, as two 3-tuples of floats.
    """

    volume: float
    area: float
    vertices: int
    max_vertices: int
    bounds: tuple[tuple[float, float, float], tuple[float, float, float]]


def _get(obj: Any, key: str, default: Any = None) -> Any:
    if obj is None:
        return default
    return obj.get(key, default) if isinstance(obj, dict) else getattr(obj, key, default)


def _bounds(f, options) -> tuple[FloatArray, FloatArray, bool]:
    lo, hi = f.bounds()
    given = _get(options, "bounds")
    if given is not None:
        glo = np.asarray(_get(given, "min"), dtype=np.float64)
        ghi = np.asarray(_get(given, "max"), dtype=np.float64)
        lo, hi = np.maximum(lo, glo), np.minimum(hi, ghi)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        msg = (
            "the domain is unbounded (a halfspace not bounded by an intersection or difference); "
            "bound it or give options.bounds"
        )
        raise SpecError(f"domain: {msg}", errors=[("domain", msg)])
    return lo, hi, given is not None


@functools.cache
def _unit_samples() -> FloatArray:
    """The first 2^SAMPLES_LOG2 points of the R3 sequence in the unit cube, (n, 3) (read-only)."""
    phi = 1.2207440846057596  # the real root of x^4 = x + 1
    alpha = phi ** -np.arange(1.0, 4.0)
    n = np.arange(1, 2**SAMPLES_LOG2 + 1, dtype=np.float64)[:, None]
    unit = np.mod(0.5 + n * alpha, 1.0)
    unit.flags.writeable = False
    return unit


def _refined_per_area(f, x: FloatArray, u: FloatArray, g: FloatArray, sizing) -> FloatArray:
    """Vertices the surface refinement adds per unit of boundary area near the samples ``x``.

    x : (m, 3) samples near the surface with their values u (m,) and gradients g (m, 3)
    returns : (m,) ``psi(c) / h^2`` at the samples' foot points
    """
    gn2 = np.maximum(np.einsum("ij,ij->i", g, g), 1e-300)
    foot = x - (u / gn2)[:, None] * g  # one Newton step onto u = 0
    hs = sizing(foot)
    step = CURVATURE_STEP * hs
    m = len(foot)
    offsets = np.zeros((7, m, 3))
    for k in range(3):
        offsets[1 + 2 * k, :, k] = step
        offsets[2 + 2 * k, :, k] = -step
    _, gs = f.eval((foot[None] + offsets).reshape(-1, 3))
    gs = gs.reshape(7, m, 3)
    nrm = gs / np.maximum(np.linalg.norm(gs, axis=2, keepdims=True), 1e-300)
    n0 = nrm[0]
    # jac[:, i, k] = d n_i / d x_k; only the tangential directions count
    jac = np.stack([(nrm[1 + 2 * k] - nrm[2 + 2 * k]) / (2.0 * step)[:, None] for k in range(3)],
                   axis=2)  # fmt: skip
    shape = jac - np.einsum("mik,mk->mi", jac, n0)[:, :, None] * n0[:, None, :]
    # principal curvatures from the trace (k1 + k2) and the squared norm (k1^2 + k2^2)
    trace = np.einsum("mii->m", shape)
    split = np.sqrt(np.maximum(2.0 * np.einsum("mik,mik->m", shape, shape) - trace**2, 0.0))
    k_mean_abs = 0.25 * (np.abs(trace + split) + np.abs(trace - split))
    c0, slope, cap = REFINE_RAMP
    psi = np.clip(slope * (hs * k_mean_abs - c0), 0.0, cap)
    return np.where(np.isfinite(psi), psi, 0.0) / hs**2


def preflight(
    job: Any, max_vertices: int = DEFAULT_MAX_VERTICES, implicit: Any = None
) -> Estimate:
    """Estimate a job's size and refuse it early when it cannot or should not be meshed.

    Parameters
    ----------
    job : MeshJob (or any object/dict with ``domain``, ``sizing`` and ``options``)
    max_vertices : int
        Cap of the expected vertex count.
    implicit : Implicit, optional
        The compiled domain, when the caller has it (data nodes are costly to compile twice).

    Raises
    ------
    SpecError
        Unbounded domain without ``options.bounds`` (path ``domain``); invalid nodes.
    LimitError
        ``h`` below 1e-4 of the diameter of the bounds, or the estimate above ``max_vertices``.
    EmptyDomainError
        No sample of the bounds lies inside the domain.
    """
    domain, sizing_spec, options = (_get(job, k) for k in ("domain", "sizing", "options"))
    f = compile_domain(domain) if implicit is None else implicit
    sizing = sizing_from_spec(sizing_spec)
    lo, hi, given = _bounds(f, options)
    where = "options.bounds" if given else "domain"
    if not np.all(hi > lo):
        msg = "nothing inside the bounds (the domain's box is empty)"
        raise EmptyDomainError(f"{where}: {msg}", errors=[(where, msg)])

    diameter = float(np.linalg.norm(hi - lo))
    h_min = sizing.h_min
    if h_min < MIN_H_REL * diameter:
        msg = (
            f"h is too fine: {h_min:.4g} is below {MIN_H_REL:g} of the domain's diameter "
            f"{diameter:.4g}"
        )
        raise LimitError(f"sizing.h: {msg}", errors=[("sizing.h", msg)])

    # sample the box grown by the band, so the band around a surface touching the box is whole
    band = 0.5 * max(h_min, 0.01 * diameter)
    slo, shi = lo - band, hi + band
    box_volume = float(np.prod(shi - slo))
    unit = _unit_samples()
    x = slo + unit * (shi - slo)
    u, g = f.eval(x)
    dist = u / np.maximum(np.linalg.norm(g, axis=1), 1e-300)
    in_box = np.all((x >= lo) & (x <= hi), axis=1)
    inside = (u < 0) & in_box
    if not np.any(inside):
        msg = "nothing inside the bounds (no sample of the box has u < 0)"
        raise EmptyDomainError(f"{where}: {msg}", errors=[(where, msg)])

    h = sizing(x)
    volume = box_volume * float(np.mean(inside))
    area = box_volume * float(np.mean(np.abs(dist) < band)) / (2.0 * band)
    seeded = (dist < -SEED_LAYER * h) & in_box
    seeds = LATTICE_DENSITY * box_volume * float(np.mean(seeded / h**3))
    near = np.flatnonzero(np.abs(dist) < band)
    refined = 0.0
    if len(near):
        sub = near[:: -(-len(near) // CURVATURE_SAMPLES)]  # every k-th: at most 2048
        per_area = _refined_per_area(f, x[sub], u[sub], g[sub], sizing)
        refined = box_volume / (2.0 * band) * float(np.sum(per_area)) * len(near) / len(sub)
        refined /= len(x)
    vertices = int(round(seeds + refined))
    if seeds < 0.5:
        log.warning("no seed point survives: the domain is thinner than about %.2f h", SEED_LAYER)

    est = Estimate(
        volume=volume, area=area, vertices=vertices, max_vertices=int(max_vertices),
        bounds=(tuple(float(v) for v in lo), tuple(float(v) for v in hi)),
    )  # fmt: skip
    if vertices > max_vertices:
        msg = (
            f"the mesh would have about {vertices:,} vertices, above the cap of "
            f"{int(max_vertices):,}; increase h or the cap"
        )
        raise LimitError(f"sizing.h: {msg}", errors=[("sizing.h", msg)])
    return est
