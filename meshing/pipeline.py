"""``generate``: a job description in, a tagged tetrahedral mesh and its quality report out.

Stages, each reported through the ``progress`` callback:
``seed`` (validation, pre-flight estimate, Euler characteristic target), ``organize``
(self-organization with sculpting and sharpening), ``optimize`` (variational optimization,
``options.optimize``, default on), ``report`` (quality measures).
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from meshing._typing import FloatArray, IntArray
from meshing.errors import MeshingError
from meshing.spec import MeshJob, parse_job

log = logging.getLogger(__name__)

DEFAULT_MAX_VERTICES = 1_000_000


@dataclass(frozen=True)
class Progress:
    """One progress event of a running job."""

    stage: str
    iteration: int = 0
    total: int | None = None
    fraction: float = 0.0
    min_dihedral: float | None = None
    message: str = ""
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class MeshResult:
    """A tagged tetrahedral mesh (see DEVELOPERS.md, "Contract: the result")."""

    points: FloatArray
    tets: IntArray
    tet_subdomain: np.ndarray
    faces: IntArray
    face_tags: np.ndarray
    tag_names: dict[int, str]
    report: dict[str, Any]
    job: MeshJob
    organized_points: FloatArray | None = None
    """The self-organized mesh, before the optimize stage (which moves the vertices and may
    collapse pinned short edges): its points, tets and boundary faces."""
    organized_tets: IntArray | None = None
    organized_faces: IntArray | None = None

    @property
    def n_vertices(self) -> int:
        return len(self.points)

    @property
    def n_tets(self) -> int:
        return len(self.tets)


# Share of the progress bar each stage takes (for the overall fraction).
_STAGE_SPAN = {
    "seed": (0.0, 0.05),
    "organize": (0.05, 0.85),
    "optimize": (0.85, 0.95),
    "report": (0.95, 1.0),
}


def _load(job: MeshJob | dict | str | Path) -> MeshJob:
    """A job from a model, a dict, JSON text, or a path (``Path``, or a string that is not
    JSON text); every error becomes a :class:`SpecError`."""
    if isinstance(job, str) and job.lstrip()[:1] not in ("{", "["):
        job = Path(job)
    return parse_job(job)


def face_tags(f, points: FloatArray, faces: IntArray) -> np.ndarray:
    """Tag of each boundary face: the tag of the leaf active at its centroid.

    returns : (k,) int32 >= 1
    """
    if len(faces) == 0:
        return np.zeros(0, dtype=np.int32)
    c = points[faces].mean(axis=1)
    _, _, leaf = f.eval_leaf(c)
    return np.asarray(f.leaf_tags, dtype=np.int32)[leaf]


OPT_PROXIMITY_H = 0.05
"""Boundary vertices must stay within this many h of u = 0 (|u| / |grad u|) after optimization."""

OPT_VOLUME_REL = 0.005
"""The optimized mesh's volume must stay within this share of the input's."""


def _fidelity(f, points: FloatArray, tets: IntArray, faces: IntArray, h: float) -> dict:
    """The figures the optimizer must not worsen: inverted tets, boundary proximity (in h),
    volume, the number of sharp boundary edges (faces meeting at more than 30 degrees)."""
    from meshing.quality import sharp_edges, tet_volumes

    vol = tet_volumes(points, tets)
    b = np.unique(faces)
    u, g = f.eval(points[b])
    prox = np.abs(u) / np.maximum(np.linalg.norm(g, axis=1), 1e-300) / h
    return {
        "inverted": int(np.count_nonzero(vol <= 0)),
        "proximity_max_h": float(prox.max(initial=0.0)),
        "volume": float(vol.sum()),
        "sharp_edges": int(len(sharp_edges(points, faces, 30.0))),
    }


def _optimize(f, sizing, points, tets, faces, h, boundary, emit, cancel):
    """The ``optimize`` stage: variational optimization with the fidelity guard.

    The optimized points are kept only if they have no inverted tet, every boundary vertex
    within ``OPT_PROXIMITY_H`` h of u = 0 (or no farther than before) and the volume within
    ``OPT_VOLUME_REL`` of the input's; otherwise the input is kept and the report says why
    (``optimization.rejected``), with a warning in the log.

    returns : points (n', 3), tets (m', 4) and boundary faces (k', 3) over them (the input's
    unless the optimizer collapsed pinned short edges), the report's ``optimization`` section
    """
    from meshing.optimize import optimize_mesh

    emit("optimize", message="optimizing")

    def on_iter(k: int, total: int, info: dict) -> None:
        emit(
            "optimize",
            k,
            total,
            k / max(total, 1),
            info.get("min_dihedral"),
            f"phase {info['phase']}, F {info['F']:.5f}",
            max_dihedral=info.get("max_dihedral"),
            inverted=info.get("inverted"),
            phase=info.get("phase"),
        )

    before = _fidelity(f, points, tets, faces, h)
    res = optimize_mesh(
        points, tets, f, sizing, boundary=boundary, faces=faces, progress=on_iter, cancel=cancel
    )
    # collapses, edge removals and peels change the tets and their boundary faces
    new_tets, new_faces = res.tets, res.faces
    after = _fidelity(f, res.points, new_tets, new_faces, h)
    st = res.stats
    problems = []
    if after["inverted"] > 0:
        problems.append(f"{after['inverted']} inverted tets")
    if after["proximity_max_h"] > max(OPT_PROXIMITY_H, before["proximity_max_h"]):
        problems.append(f"boundary vertex {after['proximity_max_h']:.3g} h off u = 0")
    if abs(after["volume"] - before["volume"]) > OPT_VOLUME_REL * abs(before["volume"]):
        problems.append(f"volume {after['volume']:.6g} against {before['volume']:.6g}")
    accepted = not problems
    if problems:
        log.warning("optimization rejected, keeping the input mesh: %s", "; ".join(problems))
    section = {
        "accepted": accepted,
        "rejected": "; ".join(problems) or None,
        "method": st["method"],
        "boundary": st["boundary"],
        "iterations": st["iterations"],
        "iterations_sharpen": st["iterations_sharpen"],
        "stop": st["stop"],
        "time_s": st["time_s"],
        "dihedral_min_before_deg": st["min_dihedral_before"],
        "dihedral_max_before_deg": st["max_dihedral_before"],
        "dihedral_min_after_deg": st["min_dihedral_after"],
        "dihedral_max_after_deg": st["max_dihedral_after"],
        "inverted_before": st["inverted_before"],
        "inverted_after": st["inverted_after"],
        "F_before": st["F_before"],
        "F_after": st["F_after"],
        "vertices": st["vertices"],
        "collapsed": st["collapsed"],
        "edges_removed": st["edges_removed"],
        "fidelity_before": before,
        "fidelity_after": after,
    }
    emit("optimize", local=1.0, min_dihedral=st["min_dihedral_after"], message="optimized")
    if accepted:
        return res.points, new_tets, new_faces, section
    return points, tets, faces, section


DATA_TYPES = ("contours", "points", "soup")
"""Leaf types reconstructed from data (meshing.reconstruct)."""


def _data_report(f) -> list[dict[str, Any]]:
    """Per data node: how far the zero level lies from the input points, and the repairs."""
    out = []
    for leaf in f.leaves:
        if leaf.type not in DATA_TYPES:
            continue
        node = leaf.primitive
        entry: dict[str, Any] = {
            "name": leaf.name,
            "type": leaf.type,
            "epsilon": node.epsilon,
            "distance_to_data": node.data_distance(),
        }
        if getattr(node, "repair_stats", None):
            entry["repair"] = dict(node.repair_stats)
        out.append(entry)
    return out


def peak_rss_mb() -> float | None:
    """The peak resident memory of this process so far, in MB (``getrusage``'s ``ru_maxrss``;
    None where the platform has no ``resource`` module).

    It includes the interpreter and the imports (about 150 MB with numba's kernels loaded), and
    in a long-lived process it is the peak of all jobs so far; a worker's job runs in a fresh
    work horse, forked from the worker, so there it is that job's peak plus the worker's pages.
    """
    try:
        import resource
    except ImportError:
        return None
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return kb / (1024.0 * 1024.0) if sys.platform == "darwin" else kb / 1024.0  # macOS: bytes


def generate(
    job: MeshJob | dict | str | Path,
    progress: Callable[[Progress], None] | None = None,
    *,
    max_vertices: int = DEFAULT_MAX_VERTICES,
    cancel: Callable[[], bool] | None = None,
) -> MeshResult:
    """Mesh a job description.

    job : a :class:`MeshJob`, its JSON-like dict, a JSON string or a path to a JSON file
    progress : called with :class:`Progress` events (stage, iteration, fraction, min dihedral)
    max_vertices : the pre-flight vertex cap; larger jobs are refused before any work
    cancel : polled between iterations; returning True stops the job (MeshingError 'canceled')
    """
    from meshing.compile import compile_domain
    from meshing.delaunay import boundary_face_mask, oriented_boundary_faces
    from meshing.estimate import preflight
    from meshing.organize import OrganizeParams, organize
    from meshing.quality import quality_report
    from meshing.sizing import sizing_from_spec
    from meshing.topology import estimate_chi

    t_start = time.perf_counter()
    job = _load(job)

    def emit(
        stage: str,
        iteration: int = 0,
        total: int | None = None,
        local: float = 0.0,
        min_dihedral: float | None = None,
        message: str = "",
        **extra: Any,
    ) -> None:
        if progress is None:
            return
        a, b = _STAGE_SPAN[stage]
        progress(
            Progress(
                stage,
                iteration,
                total,
                a + (b - a) * min(max(local, 0.0), 1.0),
                min_dihedral,
                message,
                extra,
            )
        )

    emit("seed", message="estimating")
    t0 = time.perf_counter()
    f = compile_domain(job.domain)
    est = preflight(job, max_vertices=max_vertices, implicit=f)
    sizing = sizing_from_spec(job.sizing)
    lo, hi = (np.asarray(b, dtype=np.float64) for b in est.bounds)
    # data nodes cost 10-25 us per evaluation: their voxel estimate runs at h/2 and h/4
    costly = any(leaf.type in DATA_TYPES for leaf in f.leaves)
    chi_target, chi_consistent = estimate_chi(
        f, lo, hi, sizing.h_min, fine=0.25 if costly else 0.125
    )
    if not chi_consistent:
        log.warning("the voxel Euler characteristic estimate is not stable; using %d", chi_target)
    t_seed = time.perf_counter() - t0
    emit("seed", local=1.0, message=f"~{est.vertices:.0f} vertices, chi target {chi_target}")

    params = OrganizeParams()
    if job.options.max_iterations is not None:
        params = OrganizeParams(max_iterations=job.options.max_iterations)
    rng = np.random.default_rng(job.options.seed)

    def on_iter(k: int, total: int, stats: dict) -> None:
        emit(
            "organize",
            k,
            total,
            k / max(total, 1),
            stats.get("min_dihedral"),
            f"{stats['vertices']} vertices, {stats['tets']} tets",
            **{key: stats[key] for key in ("vertices", "tets", "fmax")},
        )

    org = organize(
        f, sizing, lo, hi, rng, params, chi_target=chi_target, progress=on_iter, cancel=cancel
    )
    if len(org.tets) == 0:
        raise MeshingError("the mesher produced no tetrahedra", code="empty_mesh")

    points, tets = org.points, org.tets
    isb = boundary_face_mask(tets, len(points))
    faces, _ = oriented_boundary_faces(tets, isb)
    organized_faces = faces

    optimization = None
    if job.options.optimize:
        points, tets, faces, optimization = _optimize(
            f, sizing, points, tets, faces, job.sizing.h, job.options.boundary, emit, cancel
        )
    tags = face_tags(f, points, faces)

    emit("report", message="measuring quality")
    t0 = time.perf_counter()
    stats = {
        "seed": {
            "time_s": t_seed,
            "estimated_vertices": est.vertices,
            "estimated_volume": est.volume,
            "chi_target": chi_target,
            "chi_estimate_consistent": chi_consistent,
        },
        "organize": {
            "time_s": org.timings.get("total"),
            "iterations": org.iterations,
            "retriangulations": org.retriangulations,
            "converged": org.converged,
            "stop": org.stop,
            "refined_vertices": org.refined,
            "snapped_vertices": org.snapped,
            "final_refined_vertices": org.final_refined,
            "eps_hat_halved": org.halved,
            "timings_s": org.timings,
            "sculpt_removed": org.sculpt,
            "last_criteria": org.criteria[-1].__dict__ if org.criteria else None,
        },
    }
    if optimization is not None:
        stats["optimize"] = {"time_s": optimization["time_s"]}
    report = quality_report(
        points, tets, faces, f, sizing, h=job.sizing.h, stats=stats, chi_target=chi_target
    )
    rep = report.model_dump(mode="json")
    rep["stages"]["report"] = {"time_s": time.perf_counter() - t0}
    rep["time_total_s"] = time.perf_counter() - t_start
    peak = peak_rss_mb()
    rep["peak_rss_mb"] = peak
    rep["peak_rss_kb_per_vertex"] = None if peak is None else 1024.0 * peak / max(len(points), 1)
    rep["seed"] = job.options.seed
    rep["optimized"] = optimization is not None and optimization["accepted"]
    if optimization is not None:
        rep["optimization"] = optimization
    data = _data_report(f)
    if data:
        rep["data"] = data
    emit("report", local=1.0, min_dihedral=rep.get("dihedral_min_deg"), message="done")
    return MeshResult(
        points=points,
        tets=tets,
        tet_subdomain=np.ones(len(tets), dtype=np.int32),
        faces=faces,
        face_tags=tags,
        tag_names=dict(f.tag_names),
        report=rep,
        job=job,
        organized_points=org.points,
        organized_tets=org.tets,
        organized_faces=organized_faces,
    )
