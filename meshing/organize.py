"""Self-organization of the mesh vertices (ALGORITHM.md sections 5 and 6; paper, section 2).

The loop, numbered as in the specification:

1. seed a BCC lattice inside the domain, thinned by the sizing field (D16, C3);
2. Delaunay-triangulate when displacements call for it (D4), orient, sculpt (rules I-V);
3. compute the forces F = U(w_e F_e + w_ee F_ee + w_vf F_vf) + w_b F_b;
4. step ``tau = min(1/2, 1/(2 F_max))`` and project back: p <- V(p + tau F) (D8, D11);
5. every 10 iterations (and every iteration once F_max < 0.3) test the termination criteria
   (a)-(d) on a fresh triangulation; when they hold, halve eps_hat once (D17), then stop.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from meshing import kernels
from meshing._typing import FloatArray, IntArray
from meshing.delaunay import (
    boundary_face_mask,
    delaunay,
    oriented_boundary_faces,
    signed_volumes6,
    tet_neighbors,
    unique_edges,
)
from meshing.errors import MeshingError
from meshing.forces import (
    W_B,
    W_E,
    W_EE,
    W_VF,
    edge_edge_force,
    edge_force,
    sharpening_force,
    tangential_cone,
    vertex_face_force,
)
from meshing.implicit.project import project
from meshing.mend import MendStats, mend_boundary
from meshing.parallel import map_rows, pair
from meshing.sculpt import SculptStats, dihedral_extremes, sculpt, sculpt_adjacency

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OrganizeParams:
    """Parameters of the self-organization (ALGORITHM.md section 0)."""

    f_scale: float = 1.2
    """Strut pre-compression: M = f_scale * h (D2)."""
    eps_hat: float = 0.1
    """Relative geometric tolerance eps_b / (M f), halved once at the end (D1, D17)."""
    ttol: float = 0.1
    """Retriangulate when a vertex moved more than ttol * M f since the last one (D4)."""
    c_b: float = 1.0
    """Normal criterion (6): cos >= 1 - c_b * eps_hat (D5)."""
    proj_cap: float = 0.25
    """Cap of the projection move per iteration, in units of M f (D8)."""
    kink_band: float = 0.2
    """Pieces of u within kink_band * M of the extreme count as active for U (units of M)."""
    w_b: float = W_B
    """Weight of the sharpening force (C1: 5)."""
    final_rounds: int = 6
    """Final retriangulations that may still move exposed vertices onto the surface."""
    final_tol: float = 2e-3
    """Boundary vertices of the result lie within final_tol * M f of u = 0."""
    final_drop: float = 0.5
    """Vertices exposed deeper than this (units of M f) at the end are dropped, not projected."""
    refine: bool = True
    """When the loop would stop, add vertices where the true surface is farther than
    refine_tol * M f from the boundary (cut-off edges and corners, chords of narrow holes)
    and go on for relax_iterations more iterations (up to refine_passes times)."""
    refine_tol: float = 0.08
    relax_iterations: int = 20
    relax_stop_ok: bool = True
    """End a relaxation at the first check after relax_min iterations that meets the criteria
    (a)-(d) at the halved tolerance (the loop's own stop rule) instead of running all
    relax_iterations. Measured over seeds 0-4 of D1-D7: the same 31 of 35 runs meet every
    bar; D4 takes 10-30 fewer iterations and D7 up to 20, D1 from 2 more to 17 fewer; D7's
    worst minimum dihedral went from 19.1 to 20.3 degrees."""
    relax_min: int = 10
    """Ending at the first check that met the criteria (relax_min = 0) left the inserted
    vertices unsettled: D7 seed 4 came out at 14.6 degrees, D4 seed 4 at 18.1 (28.4 before)."""
    refine_passes: int = 2
    """How many times refine-and-relax may run: the relaxation after a refinement can cut a
    corner or an edge off again (measured on re-drawn seeds: D3, D5, D6 and D7 up to 0.19 h)."""
    final_refine_passes: int = 4
    """After the final rounds, how many times the refinement may insert the surface points
    the boundary still misses by more than refine_tol M f and redo the final rounds (0: off)."""
    mend_tol: float = 0.08
    """Final rounds: boundary faces farther than mend_tol * M f from u = 0 are mended by
    adding the inside tet across them or removing them (:mod:`meshing.mend`; 0: off)."""
    merge_tol: float = 0.0
    """Final rounds: of two vertices closer than merge_tol * M f, one is dropped (0: off)."""
    crease_merge_tol: float | None = None
    """... and of two vertices on sharp edges or corners closer than this (units of M f).
    Both are off by default: with 0.15 / 0.35 the optimized D6 went from 0.9 to 5.5 degrees,
    but a drop at a corner of D6 let sculpting expose an interior vertex 2.2 h deep."""
    max_iterations: int = 200
    check_every: int = 10
    check_below_fmax: float = 0.3
    sliver_angle: float = 10.0
    sliver_share: float = 0.01
    needle_radius_edge: float = 3.0
    proximity_share: float = 0.0
    """(b) holds when at most this share of the boundary vertices fails (5); 0 as in the paper
    (measured: tolerating 0.2 % of the faces in (c) stops D4 at 43 instead of 69 iterations,
    and the optimizer then reaches 15 instead of 23 degrees)."""
    normal_share: float = 0.0
    """(c) holds when at most this share of the boundary faces fails (6)."""
    needle_share: float = 0.0
    """(d) tolerates needles up to this share of the tets."""
    patience: int = 30
    """Stop when (a) holds and the failure count of (b)-(d) has not reached a new minimum in
    this many iterations (the connectivity oscillates; the paper notes no equilibrium). The loop
    then goes on from the positions of that minimum, so waiting longer only pays when a later
    check beats it. Measured with 50 on the benchmark cases that stagnate: the minimum came at
    iteration 61 (D5), 70 (D6), 74 (D3) and 80 (D7), and no check of the next 50 iterations beat
    it; 30 gives the same meshes 10-20 iterations sooner. 20 is too short: D7 stopped at 68 from
    a minimum of 11 at iteration 47 (50 finds 8 at 80), its mesh came out worse (max dihedral
    149.8 instead of 145.5 degrees, two-sided distance 0.137 h instead of 0.119 h)."""
    stuck_checks: int = 8
    """Take the stagnation path before the patience runs out when every boundary vertex failing
    (b) or (c) (the vertices of the faces failing (6)) has failed at each of the last
    stuck_checks checks, one iteration apart: a defect the forces hold in place (D1: the same
    14 vertices from iteration 85 to 115, which the refinement mends at once). When the
    refinement has nothing to add there, the loop goes on (0: off)."""


@dataclass
class Criteria:
    """The termination criteria (a)-(d) of ALGORITHM.md section 6 at one check."""

    iteration: int
    chi: int
    chi_ok: bool
    proximity_fail: int
    proximity_ok: bool
    normal_fail: int
    normal_ok: bool
    slivers: int
    needles: int
    inverted: int
    slivers_ok: bool
    min_dihedral: float
    max_dihedral: float

    @property
    def ok(self) -> bool:
        return self.chi_ok and self.proximity_ok and self.normal_ok and self.slivers_ok

    @property
    def failures(self) -> int:
        """How many vertices, faces and tets fail (b)-(d): the stagnation test's score."""
        return self.proximity_fail + self.normal_fail + self.slivers + self.needles


@dataclass
class Organized:
    """Result of the self-organization."""

    points: FloatArray
    tets: IntArray
    iterations: int
    converged: bool
    halved: bool
    retriangulations: int
    stop: str = "max_iterations"
    refined: int = 0
    snapped: int = 0
    final_refined: int = 0
    """Of refined and snapped, the vertices added or moved after the final rounds."""
    criteria: list[Criteria] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    sculpt: dict[str, int] = field(default_factory=dict)


SEED_JITTER = 1e-6
"""Largest move of a seed point off the lattice, in units of h_min (:func:`initial_points`);
0 keeps the exact lattice. The Bowyer-Watson backend wants about 1e-6: on the exact lattice
most of its predicates are exactly zero and fall through to exact arithmetic, which makes the
first retriangulations of a job 3 to 15 times slower."""


def bcc_lattice(lo: FloatArray, hi: FloatArray, spacing: float) -> FloatArray:
    """Body-centred cubic lattice covering the box [lo, hi] (D16).

    returns : (n, 3) float
    """
    axes = [np.arange(lo[k], hi[k] + 0.5 * spacing, spacing) for k in range(3)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    return np.concatenate([grid, grid + 0.5 * spacing])


def initial_points(f, sizing, lo, hi, params: OrganizeParams, rng) -> FloatArray:
    """Seed points: BCC at spacing h_min shifted by a random offset within one cell, points
    within 2 eps_b of the boundary or outside removed, the rest kept with probability
    (h_min / h(p))^3 (C3).

    With SEED_JITTER > 0 each point is moved by up to SEED_JITTER h_min: the lattice has
    cospherical points in every cell, so its Delaunay tetrahedralization is not unique, and the
    interior of the lattice stays in place for the first iterations; jittered, the points are
    in general position and a floating-point filter decides every Delaunay predicate.
    """
    h_min = sizing.h_min
    pad = sizing.h_max
    # the seed places the lattice: a random offset within one cell
    shift = rng.random(3) * h_min
    p = bcc_lattice(np.asarray(lo) - pad - shift, np.asarray(hi) + pad, h_min)
    if SEED_JITTER > 0:
        p += (rng.random(p.shape) - 0.5) * (2.0 * SEED_JITTER * h_min)
    chunks = []
    for part in np.array_split(p, max(1, len(p) // 200_000)):
        u, g = f.eval(part)
        gn = np.sqrt(np.einsum("ij,ij->i", g, g))
        hloc = sizing(part)
        keep = u < -2.0 * params.eps_hat * params.f_scale * hloc * gn
        keep &= rng.random(len(part)) < (h_min / hloc) ** 3
        chunks.append(part[keep])
    return np.concatenate(chunks)


def _solid_euler(
    tets: IntArray, n: int, edges: IntArray | None = None, neighbors: IntArray | None = None
) -> int:
    """V - E + F - T over the entities of the kept tets.

    edges, neighbors : ``unique_edges(tets, n)[0]`` and the face adjacency, when at hand
    """
    if len(tets) == 0:
        return 0
    nv = int(np.count_nonzero(np.bincount(tets.ravel(), minlength=n)))
    ne = len(unique_edges(tets, n)[0] if edges is None else edges)
    if neighbors is None:
        neighbors = tet_neighbors(tets)
    # a boundary face belongs to one tet, every other face to two
    n_bnd = int(np.count_nonzero(neighbors < 0))
    nf = n_bnd + (4 * len(tets) - n_bnd) // 2
    return int(nv - ne + nf - len(tets))


def _radius_edge(points: FloatArray, tets: IntArray) -> FloatArray:
    """Circumradius over shortest edge of every tet (numba; :func:`_radius_edge_numpy` is the
    reference)."""
    points = np.ascontiguousarray(points, dtype=np.float64)
    return map_rows(
        lambda t: kernels.radius_edge(points, t), np.ascontiguousarray(tets, dtype=np.int64)
    )


def _radius_edge_numpy(points: FloatArray, tets: IntArray) -> FloatArray:
    """Circumradius over shortest edge of every tet."""
    p = points[tets]
    a, b, c = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]
    vol6 = np.einsum("ij,ij->i", a, np.cross(b, c))
    num = (
        np.einsum("ij,ij->i", a, a)[:, None] * np.cross(b, c)
        + np.einsum("ij,ij->i", b, b)[:, None] * np.cross(c, a)
        + np.einsum("ij,ij->i", c, c)[:, None] * np.cross(a, b)
    )
    R = np.sqrt(np.einsum("ij,ij->i", num, num)) / np.maximum(2.0 * np.abs(vol6), 1e-300)
    d = p[:, [1, 2, 3, 2, 3, 3]] - p[:, [0, 0, 0, 1, 1, 2]]
    lmin = np.sqrt(np.einsum("mki,mki->mk", d, d)).min(axis=1)
    return R / np.maximum(lmin, 1e-300)


class ScaledSize:
    """The local target ``M f(x) = scale * h(x)`` of the self-organization, callable on
    ``(n, 3)`` points; ``constant`` is its value when the sizing is uniform (else None), so
    that callers can skip the points where it would be evaluated."""

    def __init__(self, sizing, scale: float) -> None:
        self.sizing = sizing
        self.scale = scale
        # the same float as every entry of scale * sizing(x) when no field lowers h
        self.constant = scale * sizing.h if getattr(sizing, "uniform", False) else None

    def __call__(self, x: FloatArray) -> FloatArray:
        return self.scale * self.sizing(x)


def organize(
    f,
    sizing,
    lo: FloatArray,
    hi: FloatArray,
    rng: np.random.Generator,
    params: OrganizeParams = OrganizeParams(),
    chi_target: int | None = None,
    progress: Callable[..., None] | None = None,
    cancel: Callable[[], bool] | None = None,
) -> Organized:
    """Run the self-organization and return the sculpted mesh.

    f : implicit function (``eval``, ``eval_active``, ``__call__``)
    sizing : sizing field (``__call__(x) -> h(x)``, ``h_min``, ``h_max``)
    lo, hi : (3,) float, a box that contains the domain
    chi_target : Euler characteristic of the solid, criterion (a); ``None`` skips (a)
    progress : called as ``progress(iteration, total, stats: dict)``
    cancel : polled once per iteration; when it returns True, MeshingError('canceled')
    """
    t_start = time.perf_counter()
    timings = {
        "seed": 0.0,
        "delaunay": 0.0,
        "sculpt": 0.0,
        "forces": 0.0,
        "project": 0.0,
        "criteria": 0.0,
    }

    size = ScaledSize(sizing, params.f_scale)

    t0 = time.perf_counter()
    P = initial_points(f, sizing, lo, hi, params, rng)
    timings["seed"] = time.perf_counter() - t0
    if len(P) < 4:
        raise MeshingError(
            f"the domain is too thin for h = {sizing.h_min:g}: only {len(P)} seed points fit "
            "inside it; use a smaller h",
            code="domain_too_thin",
        )
    log.info("seeded %d points", len(P))

    eps_hat = params.eps_hat
    halved = False
    converged = False
    stop = "max_iterations"
    best_failures, best_at, P_best = None, 0, None
    refined, snapped, relax_until, relax_verdict, relax_best = 0, 0, None, None, None
    relax_passes = 1
    stuck: list[tuple[int, IntArray]] = []  # (iteration, failing vertices) of the last checks
    criteria: list[Criteria] = []
    sstats = SculptStats()
    P_tri: FloatArray | None = None
    T = np.zeros((0, 4), dtype=np.int64)
    n_tri = 0
    fmax = np.inf
    min_dih = None
    k = 0
    for k in range(params.max_iterations):
        if cancel is not None and cancel():
            raise MeshingError("the job was canceled", code="canceled")
        sv = size(P)
        check_now = (
            k % params.check_every == 0 or fmax < params.check_below_fmax or relax_until is not None
        )
        need = P_tri is None or check_now
        if not need:
            moved = np.sqrt(np.einsum("ij,ij->i", P - P_tri, P - P_tri)) / sv
            need = moved.max() > params.ttol or (signed_volumes6(P, T) <= 0.0).any()
        if need:
            t0 = time.perf_counter()
            # u and grad u at the vertices (for sculpting and the criteria) on the other core
            (uv, gv), (T_all, N_all) = pair(
                lambda P=P: f.eval(P),
                lambda P=P: delaunay(P, min_volume=1e-12 * sizing.h_min**3, neighbors=True),
            )
            timings["delaunay"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            T, T_nbr = sculpt_adjacency(P, T_all, f, size, eps_hat, uv, gv, sv, sstats, N_all)
            timings["sculpt"] += time.perf_counter() - t0
            P_tri = P.copy()
            n_tri += 1
            if len(T) == 0:
                raise MeshingError(
                    "sculpting removed every tetrahedron: the domain is thinner than the "
                    f"mesh size h = {sizing.h_min:g}",
                    code="domain_too_thin",
                )
            faces, _ = oriented_boundary_faces(T, T_nbr < 0)
            edges, _ = unique_edges(T, len(P), inverse=False)
            if check_now:
                t0 = time.perf_counter()
                crit, failing = _criteria(
                    k, P, T, faces, f, uv, gv, sv, eps_hat, params, chi_target, edges, T_nbr
                )
                criteria.append(crit)
                min_dih = crit.min_dihedral
                timings["criteria"] += time.perf_counter() - t0
                verdict = None
                if relax_until is not None:
                    # settling in after refinement: remember the state that fails the least
                    if crit.chi_ok and (relax_best is None or crit.failures < relax_best[0]):
                        relax_best = (crit.failures, P.copy())
                    settled = k - (relax_until - params.relax_iterations) >= params.relax_min
                    if params.relax_stop_ok and settled and crit.ok and halved:
                        # the refined state meets (a)-(d) at the halved tolerance: settled
                        relax_best, relax_until, relax_verdict = (
                            (crit.failures, P.copy()),
                            k,
                            "criteria",
                        )
                elif crit.ok:
                    if halved:
                        verdict = "criteria"
                    else:
                        eps_hat *= 0.5
                        halved = True
                        best_failures = None  # the halved tolerance starts a new count
                if verdict is None and relax_until is None:
                    held = _stuck(stuck, k, failing, params.stuck_checks)
                    if crit.chi_ok and (best_failures is None or crit.failures < best_failures):
                        best_failures, best_at, P_best = crit.failures, k, P.copy()
                    elif crit.chi_ok and k - best_at >= params.patience:
                        verdict = "stagnation"
                    elif crit.chi_ok and held:
                        verdict = "stuck"
                        log.info(
                            "the same %d boundary vertices failed the last %d checks",
                            len(failing),
                            params.stuck_checks,
                        )
                if verdict is not None and relax_until is None:
                    # go on from the positions that failed the least, or from the state that
                    # met the criteria (triangulated: its boundary faces are at hand)
                    start = P if verdict == "criteria" else P_best
                    new, snap_idx = np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
                    if params.refine and verdict == "criteria":
                        new, snap_idx, snap_x = _refinement_points(
                            P, faces, f, size, params.refine_tol
                        )
                    elif params.refine:
                        new, snap_idx, snap_x = _surface_refinement(
                            start, f, size, eps_hat, sizing, params, sstats
                        )
                    if len(new) == 0 and len(snap_idx) == 0:
                        if verdict == "stuck":
                            # nothing to mend there: wait for the patience after all
                            verdict = None
                            stuck.clear()
                        else:
                            P = start
                            converged, stop = verdict == "criteria", verdict
                            break
                if verdict is not None and relax_until is None:
                    # vertices where the surface is still missed; let them settle in
                    P = _apply_refinement(start, new, snap_idx, snap_x)
                    refined += len(new)
                    snapped += len(snap_idx)
                    P_tri = None
                    relax_until, relax_verdict = k + params.relax_iterations, verdict
                    log.info(
                        "added %d vertices and moved %d onto creases where the boundary misses "
                        "the surface",
                        len(new),
                        len(snap_idx),
                    )
                    if progress is not None:
                        progress(
                            k + 1,
                            params.max_iterations,
                            _progress_stats(P, T, fmax, min_dih, eps_hat),
                        )
                    continue
        if relax_until is not None and k >= relax_until:
            if relax_best is not None:
                P = relax_best[1]
            if relax_passes < params.refine_passes:
                # the relaxation can cut a corner or an edge off again: refine once more
                new, snap_idx, snap_x = _surface_refinement(
                    P, f, size, eps_hat, sizing, params, sstats
                )
                if len(new) or len(snap_idx):
                    P = _apply_refinement(P, new, snap_idx, snap_x)
                    refined += len(new)
                    snapped += len(snap_idx)
                    P_tri, relax_best = None, None
                    relax_until = k + params.relax_iterations
                    relax_passes += 1
                    log.info(
                        "refinement pass %d: added %d vertices and moved %d onto creases",
                        relax_passes,
                        len(new),
                        len(snap_idx),
                    )
                    if progress is not None:
                        progress(
                            k + 1,
                            params.max_iterations,
                            _progress_stats(P, T, fmax, min_dih, eps_hat),
                        )
                    continue
            converged, stop = relax_verdict == "criteria", relax_verdict
            break

        t0 = time.perf_counter()
        bmask = np.zeros(len(P), dtype=bool)
        bmask[faces.ravel()] = True
        bidx = np.flatnonzero(bmask)
        if size.constant is not None:
            rest_c, rest_e = np.full(len(T), size.constant), np.full(len(edges), size.constant)
        else:
            rest_c = size(kernels.tet_centroids(P, T))
            rest_e = size(0.5 * (P[edges[:, 0]] + P[edges[:, 1]]))

        def tet_forces(P=P, T=T, rest_c=rest_c):
            return edge_edge_force(P, T, rest_c), vertex_face_force(P, T, rest_c)

        def surface_terms(P=P, edges=edges, rest_e=rest_e, bidx=bidx, faces=faces):
            ev = None
            if len(bidx):
                ev = f.eval_active(P[bidx], params.kink_band * params.f_scale * sizing.h_min)
            return ev, edge_force(P, edges, rest_e), f.eval(P[faces].mean(axis=1))[1]

        # the two per-tet force sums on a pool thread, the rest here (meshing.parallel.pair)
        (F_ee, F_vf), (ev, F_e, g_fc) = pair(tet_forces, surface_terms)
        F_rep = W_E * F_e + W_EE * F_ee + W_VF * F_vf
        F = F_rep.copy()
        if len(bidx):
            F[bidx] = tangential_cone(F_rep[bidx], ev.act_g, ev.act_leaf >= 0)
        F += params.w_b * sharpening_force(P, faces, g_fc)
        fmax = float((np.sqrt(np.einsum("ij,ij->i", F, F)) / sv).max())
        tau = min(0.5, 0.5 / max(fmax, 1e-300))
        P_new = P + tau * F
        timings["forces"] += time.perf_counter() - t0

        t0 = time.perf_counter()
        u_new = f(P_new)
        pmask = bmask | (u_new > 0.0)
        pidx = np.flatnonzero(pmask)
        if len(pidx):
            sp = size(P_new[pidx])
            P_new[pidx], _ = project(f, P_new[pidx], sp, max_move=params.proj_cap * sp)
        P = P_new
        timings["project"] += time.perf_counter() - t0

        if progress is not None:
            progress(k + 1, params.max_iterations, _progress_stats(P, T, fmax, min_dih, eps_hat))

    if stop == "max_iterations" and relax_until is None and P_best is not None:
        P = P_best  # the cap: go on from the positions that failed the least
    elif stop == "max_iterations" and relax_best is not None:
        P = relax_best[1]  # the cap came during a relaxation

    mstats = MendStats()
    timings["mend"] = 0.0
    final_refined = 0
    # Final state, redone while the boundary still misses the true surface somewhere (up to
    # final_refine_passes times): the relaxation after the refinement, or the final rounds'
    # projections and drops, can leave a corner or a stretch of sharp edge cut off by more than
    # refine_tol M f. The missing crease and surface points are then inserted (or a vertex close
    # by is moved onto them) and the final rounds are redone; the optimizer settles them in.
    for fix in range(params.final_refine_passes + 1):
        # Final state: a fresh triangulation of the last positions. Vertices that it exposes
        # off the surface are projected onto it (or, when deeper than FINAL_DROP M f, dropped),
        # and the triangulation is redone, until every boundary vertex meets the final tolerance.
        for attempt in range(params.final_rounds + 1):
            uv, gv = f.eval(P)
            sv = size(P)
            t0 = time.perf_counter()
            T_all, N_all = delaunay(P, min_volume=1e-12 * sizing.h_min**3, neighbors=True)
            timings["delaunay"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            T = sculpt(P, T_all, f, size, eps_hat, uv, gv, sv, sstats, N_all)
            timings["sculpt"] += time.perf_counter() - t0
            if params.mend_tol > 0:
                t0 = time.perf_counter()
                T = mend_boundary(
                    P, T_all, T, f, size, tol=params.mend_tol, stats=mstats, neighbors=N_all
                )
                timings["mend"] += time.perf_counter() - t0
            isb = boundary_face_mask(T, len(P))
            faces, _ = oriented_boundary_faces(T, isb)
            bverts = np.unique(faces)
            gn = np.sqrt(np.einsum("ij,ij->i", gv[bverts], gv[bverts]))
            off = np.abs(uv[bverts]) / np.maximum(gn, 1e-300) / sv[bverts]
            move = bverts[off > params.final_tol]
            twins = np.zeros(0, dtype=np.int64)
            if attempt < 2 and (params.merge_tol > 0 or params.crease_merge_tol):
                # early rounds only: the later ones must still be free to repair what a drop exposes
                crease = np.zeros(len(P), dtype=bool)
                ev_b = f.eval_active(P[bverts], 0.05 * params.f_scale * sizing.h_min)
                crease[bverts] = _independent_normals(ev_b.act_g, ev_b.act_leaf >= 0) >= 2
                twins = near_duplicates(P, sv, params.merge_tol, crease, params.crease_merge_tol)
            if (len(move) == 0 and len(twins) == 0) or attempt == params.final_rounds:
                break
            drop = move[off[off > params.final_tol] > params.final_drop]
            move = np.setdiff1d(move, np.union1d(drop, twins))
            drop = np.union1d(drop, twins)
            if len(move):
                P[move], _ = project(f, P[move], sv[move])
            if len(drop):
                P = np.delete(P, drop, axis=0)
                log.info("dropped %d vertices (exposed deep under the surface or twins)", len(drop))
        if not params.refine or fix == params.final_refine_passes:
            break
        t0 = time.perf_counter()
        new, snap_idx, snap_x = _refinement_points(P, faces, f, size, params.refine_tol)
        timings["refine"] = timings.get("refine", 0.0) + time.perf_counter() - t0
        if len(new) == 0 and len(snap_idx) == 0:
            break
        log.info(
            "final pass %d: added %d vertices and moved %d onto creases where the boundary "
            "misses the surface",
            fix + 1,
            len(new),
            len(snap_idx),
        )
        P = _apply_refinement(P, new, snap_idx, snap_x)
        refined += len(new)
        snapped += len(snap_idx)
        final_refined += len(new) + len(snap_idx)
    criteria.append(_criteria(k + 1, P, T, faces, f, uv, gv, sv, eps_hat, params, chi_target)[0])

    # Drop orphans and re-index.
    used = np.unique(T)
    remap = np.full(len(P), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    timings["total"] = time.perf_counter() - t_start
    return Organized(
        points=P[used],
        tets=remap[T],
        iterations=k + 1,
        converged=converged,
        halved=halved,
        retriangulations=n_tri,
        stop=stop,
        refined=refined,
        snapped=snapped,
        final_refined=final_refined,
        criteria=criteria,
        timings=timings,
        sculpt={
            "outside": sstats.outside,
            "bridge": sstats.bridge,
            "shallow": sstats.shallow,
            "flat": sstats.flat,
            "manifold_repair": sstats.manifold_repair,
            "passes": sstats.passes,
            "mend_added": mstats.added,
            "mend_removed": mstats.removed,
        },
    )


CREASE_SV = 0.3
"""Active pieces count as independent when their singular value exceeds this share of the
largest: two unit normals at angle a give tan(a / 2), so creases sharper than about 33 deg."""


def crease_points(
    f, x: FloatArray, size: FloatArray, iters: int = 12, reach: float = 0.6
) -> tuple[FloatArray, IntArray]:
    """Points where two or three pieces of u meet (a sharp edge or corner), near ``x``.

    Gauss-Newton on the active pieces: ``dx = -J^+ u_act`` with ``J`` the gradients of the
    pieces active within ``reach M f`` (up to three, nearly parallel ones dropped by the
    pseudo-inverse's cut-off), repeated ``iters`` times. A point converges when every active
    piece vanishes within ``1e-3 M f``, at least two independent pieces are active, and it
    moved less than ``M f``.

    x : (j, 3); size : (j,) M f; returns : points (j, 3), converged (j,) bool
    """
    x0 = x.copy()
    delta = reach * float(np.median(size)) if len(size) else 0.0
    rank = np.zeros(len(x), dtype=np.int64)
    for _ in range(iters):
        ev = f.eval_active(x, delta)
        ok = ev.act_leaf >= 0
        r = np.where(ok, ev.act_u, 0.0)  # (j, K)
        J = np.where(ok[:, :, None], ev.act_g, 0.0)  # (j, K, 3)
        U, sig, Vt = np.linalg.svd(J, full_matrices=False)  # (j,K,K'), (j,K'), (j,K',3)
        keep = sig > CREASE_SV * sig[:, :1]
        rank = keep.sum(axis=1)
        inv = np.where(keep, 1.0 / np.where(keep, sig, 1.0), 0.0)
        coef = np.einsum("jka,jk->ja", U, r) * inv  # (j, K')
        x = x - np.einsum("ja,jai->ji", coef, Vt)
    ev = f.eval_active(x, delta)
    ok = ev.act_leaf >= 0
    resid = np.where(ok, np.abs(ev.act_u), 0.0).max(axis=1)
    moved = np.sqrt(np.einsum("ij,ij->i", x - x0, x - x0))
    good = (rank >= 2) & (resid <= 1e-3 * size) & (np.abs(ev.u) <= 1e-3 * size) & (moved < size)
    return x, good


def near_duplicates(
    P: FloatArray,
    sv: FloatArray,
    tol: float,
    crease: np.ndarray | None = None,
    crease_tol: float | None = None,
) -> IntArray:
    """Vertices to drop so that no two are closer than ``tol`` times their smaller ``M f``.

    With ``crease`` (n,) bool and ``crease_tol``, two crease vertices (on a sharp edge or a
    corner) are also too close below ``crease_tol`` times their smaller ``M f``: they cannot
    move apart in the optimization (corners are fixed, edge vertices slide on one line).
    Of each close pair the vertex with the larger index goes (greedy, in index order).

    P : (n, 3); sv : (n,) M f at the vertices; returns : sorted indices (j,)
    """
    from scipy.spatial import cKDTree

    if len(P) < 2:
        return np.zeros(0, dtype=np.int64)
    reach = max(tol, crease_tol or 0.0) * float(sv.max())
    pairs = cKDTree(P).query_pairs(reach, output_type="ndarray")
    if len(pairs) == 0:
        return np.zeros(0, dtype=np.int64)
    a, b = pairs[:, 0], pairs[:, 1]
    d = np.sqrt(np.einsum("ij,ij->i", P[a] - P[b], P[a] - P[b]))
    smin = np.minimum(sv[a], sv[b])
    close = d < tol * smin
    if crease is not None and crease_tol is not None:
        close |= crease[a] & crease[b] & (d < crease_tol * smin)
    pairs = np.sort(pairs[close], axis=1)
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    gone = np.zeros(len(P), dtype=bool)
    for i, j in pairs:
        if not gone[i]:
            gone[j] = True
    return np.flatnonzero(gone)


def _independent_normals(act_g: FloatArray, valid: np.ndarray) -> IntArray:
    """How many of the active pieces' normals are independent (singular values of the unit
    normals above 0.3 of the largest, i.e. creases sharper than about 33 degrees).

    act_g : (j, K, 3); valid : (j, K) bool; returns : (j,) int
    """
    g = np.where(valid[:, :, None], act_g, 0.0)
    g = g / np.maximum(np.sqrt(np.einsum("jki,jki->jk", g, g)), 1e-300)[:, :, None]
    sig = np.linalg.svd(g, compute_uv=False)
    return (sig > CREASE_SV * sig[:, :1]).sum(axis=1)


def _progress_stats(P, T, fmax, min_dih, eps_hat) -> dict:
    return {
        "vertices": len(P),
        "tets": len(T),
        "fmax": fmax,
        "min_dihedral": min_dih,
        "eps_hat": eps_hat,
    }


def _surface_refinement(P, f, size, eps_hat, sizing, params, sstats):
    """:func:`_refinement_points` on a fresh triangulation of P (a state kept from earlier)."""
    uv, gv = f.eval(P)
    T = sculpt(
        P,
        delaunay(P, min_volume=1e-12 * sizing.h_min**3),
        f,
        size,
        eps_hat,
        uv,
        gv,
        size(P),
        sstats,
    )
    faces, _ = oriented_boundary_faces(T, boundary_face_mask(T, len(P)))
    return _refinement_points(P, faces, f, size, params.refine_tol)


def _apply_refinement(
    P: FloatArray, new: FloatArray, snap_idx: IntArray, snap_x: FloatArray
) -> FloatArray:
    """What :func:`_refinement_points` proposed, done on a copy of ``P``: the vertices
    ``snap_idx`` moved to ``snap_x`` (onto their creases), the points ``new`` appended.

    returns : (n + len(new), 3)
    """
    P = P.copy()
    P[snap_idx] = snap_x
    return np.concatenate([P, new])


def _refinement_points(
    P: FloatArray,
    faces: IntArray,
    f,
    size: Callable[[FloatArray], FloatArray],
    tol: float,
) -> tuple[FloatArray, IntArray, FloatArray]:
    """New surface vertices where the true surface is still far from the boundary mesh.

    Candidates are points of the true surface under the boundary: the crease points (sharp
    edge or corner, :func:`crease_points` within 0.6 and 0.3 M f) near each face centroid, and
    ``V(x)`` for face centroids and boundary-edge midpoints ``x`` off the surface by more than
    ``tol / 2 M f``. A candidate farther than ``tol * M f`` from every boundary triangle marks a
    cut-off edge, a missing corner or the chord of a hole under two h wide; so does ``V(x)``
    of a face point ``x`` itself off by more than ``tol * M f`` (a face bridging a concave rim,
    whose surface point lies on another triangle). Crease points come first, then
    the others farthest first; one closer than ``M f / 2`` to a candidate already taken, or
    than ``M f / 4`` to a vertex, is skipped.

    A crease point closer than ``M f / 4`` to a boundary vertex moves that vertex onto it
    instead (the vertex sat just off the edge).

    P : (n, 3); faces : (k, 3) outward boundary triangles
    returns : new points (j, 3), ids of vertices to move (i,), their new positions (i, 3)
    """
    from scipy.spatial import cKDTree

    from meshing.quality import _distance_to_triangles

    cen = P[faces].mean(axis=1)
    e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
    e = np.unique(e, axis=0)
    x0 = np.concatenate([cen, 0.5 * (P[e[:, 0]] + P[e[:, 1]])])
    u0, g0 = f.eval(x0)
    s0 = size(x0)
    gn = np.maximum(np.sqrt(np.einsum("ij,ij->i", g0, g0)), 1e-300)
    off = np.flatnonzero(np.abs(u0) / gn / s0 > 0.5 * tol)
    # from each centroid, the crease point within 0.6 M f, and within 0.3 M f: the wider reach
    # finds corners, the narrower the stretch of edge next to a corner, which the wider one
    # takes into the corner (D6: a crease cut off by 0.16 h beside a corner that had its vertex)
    xc6, good6 = crease_points(f, cen, s0[: len(faces)])
    xc3, good3 = crease_points(f, cen, s0[: len(faces)], reach=0.3)
    xc, good = np.concatenate([xc6, xc3]), np.concatenate([good6, good3])
    xv, okv = project(f, x0[off], s0[off])
    x = np.concatenate([xc[good], xv[okv]])
    s = np.concatenate([np.tile(s0[: len(faces)], 2)[good], s0[off][okv]])
    first = np.concatenate([np.ones(int(good.sum()), bool), np.zeros(int(okv.sum()), bool)])
    # how far the face point that a candidate came from is off the surface (0 for crease points)
    d_src = np.concatenate([np.zeros(int(good.sum())), (np.abs(u0) / gn / s0)[off][okv]])
    if len(x) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    d_mesh = _distance_to_triangles(x, P, faces, k=4) / s
    # a face bridging a concave rim is off by more than tol though its surface point is close
    # to another triangle (the wall under it): its surface point is taken too
    far = (d_mesh > tol) | (d_src > tol)
    x, s, first = x[far], s[far], first[far]
    d_mesh = np.maximum(d_mesh, d_src)[far]
    if len(x) == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64), np.zeros((0, 3))
    d_vert, near = cKDTree(P).query(x, k=1)
    keep = d_vert > 0.25 * s
    # a crease point with a boundary vertex close by: that vertex moves onto the crease
    on_b = np.zeros(len(P), dtype=bool)
    on_b[faces.ravel()] = True
    sn = np.flatnonzero(~keep & first & on_b[near])
    sn = sn[np.argsort(-d_mesh[sn], kind="stable")]
    snap_idx, pick = np.unique(near[sn], return_index=True)
    snap_x = x[sn[pick]]
    x, s, first, d_mesh = x[keep], s[keep], first[keep], d_mesh[keep]
    if len(x) == 0:
        return np.zeros((0, 3)), snap_idx, snap_x
    order = np.lexsort((-d_mesh, ~first))
    x, s = x[order], s[order]
    taken: list[int] = []
    tree = cKDTree(x)
    blocked = np.zeros(len(x), dtype=bool)
    for i in range(len(x)):
        if blocked[i]:
            continue
        taken.append(i)
        blocked[tree.query_ball_point(x[i], 0.5 * s[i])] = True
    return x[taken], snap_idx, snap_x


def _stuck(history: list, k: int, failing: IntArray, checks: int) -> bool:
    """Record this check's failing boundary vertices in ``history`` (kept to the last
    ``checks``, one iteration apart) and say whether every one of them failed at all of them.

    history : list of (iteration, (j,) int sorted vertex ids), updated in place
    """
    if checks <= 0:
        return False
    if history and history[-1][0] != k - 1:
        history.clear()  # checks further apart: a gap in the record
    history.append((k, failing))
    del history[:-checks]
    if len(history) < checks or len(failing) == 0:
        return False
    return all(np.isin(failing, ids, assume_unique=True).all() for _, ids in history[:-1])


def _criteria(
    k, P, T, faces, f, uv, gv, sv, eps_hat, params, chi_target, edges=None, neighbors=None
) -> tuple[Criteria, IntArray]:
    """Evaluate the termination criteria (a)-(d) of ALGORITHM.md section 6.

    edges, neighbors : the unique edges and the face adjacency of T, when at hand
    returns : the criteria, and the sorted ids of the boundary vertices failing (5) or lying on
    a face failing (6)
    """
    n = len(P)
    chi = _solid_euler(T, n, edges, neighbors)
    bverts = np.unique(faces)
    gn = np.sqrt(np.einsum("ij,ij->i", gv, gv))
    prox_bad = np.abs(uv[bverts]) > eps_hat * sv[bverts] * gn[bverts]
    prox_fail = int(prox_bad.sum())
    pa, pb, pc = P[faces[:, 0]], P[faces[:, 1]], P[faces[:, 2]]
    nf = np.cross(pb - pa, pc - pa)
    _, gc = f.eval((pa + pb + pc) / 3.0)
    cosang = np.einsum("ij,ij->i", nf, gc) / np.maximum(
        np.sqrt(np.einsum("ij,ij->i", nf, nf) * np.einsum("ij,ij->i", gc, gc)), 1e-300
    )
    normal_bad = cosang < 1.0 - params.c_b * eps_hat
    normal_fail = int(normal_bad.sum())
    failing = np.union1d(bverts[prox_bad], faces[normal_bad].ravel())
    dmin, dmax = dihedral_extremes(P, T)
    sliver = dmin < params.sliver_angle
    needles = int((sliver & (_radius_edge(P, T) > params.needle_radius_edge)).sum())
    inverted = int((map_rows(lambda t: signed_volumes6(P, t), T) <= 0.0).sum())
    n_sliver = int(sliver.sum())
    crit = Criteria(
        iteration=k,
        chi=chi,
        chi_ok=chi_target is None or chi == chi_target,
        proximity_fail=prox_fail,
        proximity_ok=prox_fail <= params.proximity_share * len(bverts),
        normal_fail=normal_fail,
        normal_ok=normal_fail <= params.normal_share * len(faces),
        slivers=n_sliver,
        needles=needles,
        inverted=inverted,
        slivers_ok=n_sliver <= max(1, params.sliver_share * len(T))
        and needles <= params.needle_share * len(T)
        and inverted == 0,
        min_dihedral=float(dmin.min()),
        max_dihedral=float(dmax.max()),
    )
    return crit, failing
