"""``generate``: a job description in, a tagged tetrahedral mesh and its quality report out.

Stages, each reported through the ``progress`` callback:
``seed`` (validation, pre-flight estimate, Euler characteristic target), ``organize``
(self-organization with sculpting and sharpening), ``optimize`` (variational optimization,
when available), ``report`` (quality measures).
"""

from __future__ import annotations

import logging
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
    est = preflight(job, max_vertices=max_vertices)
    f = compile_domain(job.domain)
    sizing = sizing_from_spec(job.sizing)
    lo, hi = (np.asarray(b, dtype=np.float64) for b in est.bounds)
    chi_target, chi_consistent = estimate_chi(f, lo, hi, sizing.h_min)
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
            "eps_hat_halved": org.halved,
            "timings_s": org.timings,
            "sculpt_removed": org.sculpt,
            "last_criteria": org.criteria[-1].__dict__ if org.criteria else None,
        },
    }
    report = quality_report(
        points, tets, faces, f, sizing, h=job.sizing.h, stats=stats, chi_target=chi_target
    )
    rep = report.model_dump(mode="json")
    rep["stages"]["report"] = {"time_s": time.perf_counter() - t0}
    rep["time_total_s"] = time.perf_counter() - t_start
    rep["seed"] = job.options.seed
    rep["optimized"] = False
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
    )
