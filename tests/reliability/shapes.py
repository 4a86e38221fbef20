"""S5's reference shapes: jobs at a coarse ``h`` whose real vertex count is compared with
the pre-flight estimate (``meshing.estimate.preflight``).

They cover primitives, Booleans, transforms, thin parts (a plate and a shell 2.5 ``h`` thick, a
rod and a ring of radius ``h``), surfaces curved on the scale of ``h`` (a ball of radius 2 ``h``),
a graded sizing field, a triangle soup, and the benchmark cases ``D1``-``D7`` at about twice
their ``h`` and the two small examples of ``examples/`` at theirs: 24 in all.
``reference_jobs()`` gives ``(name, job dict)`` pairs; ``measure(name, job)`` meshes one and
returns its figures.
Used by ``test_estimate_accuracy.py`` (CI profile) and ``bench/reliability.py`` (full profile).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"

RATIO_RANGE = (0.5, 2.0)
"""S5: real vertex count / estimate must lie in this range."""

COARSE = {
    "D1": 0.26,
    "D2": 0.24,
    "D3": 0.18,
    "D4": 0.14,
    "D5": 0.24,
    "D6": 0.14,
    "D7": 0.14,
    "torus": 0.2,
    "tilted_cylinder_minus_box": 0.15,
}
"""The examples' coarse h (about twice the benchmark's h; the two small examples at their own)."""


def _sphere(c=(0, 0, 0), r=1.0, **kw) -> dict:
    return {"type": "sphere", "center": list(c), "radius": r, **kw}


def _box(c=(0, 0, 0), s=(2, 2, 2), **kw) -> dict:
    return {"type": "box", "center": list(c), "size": list(s), **kw}


def _cylinder(c=(0, 0, 0), axis=(0, 0, 1), r=0.5, height=2.0, **kw) -> dict:
    return {"type": "cylinder", "center": list(c), "axis": list(axis), "radius": r,
            "height": height, **kw}  # fmt: skip


def icosphere_soup(radius: float = 1.0, subdivisions: int = 2) -> dict:
    """A closed triangle soup of a sphere (an icosahedron subdivided ``subdivisions`` times)."""
    t = (1 + 5**0.5) / 2
    v = [[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t], [0, -1, -t],
         [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]]  # fmt: skip
    f = [[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
         [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
         [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]]  # fmt: skip
    pts = [np.array(p, dtype=float) / np.linalg.norm(p) for p in v]

    def mid(a: int, b: int, cache: dict[tuple[int, int], int]) -> int:
        key = (min(a, b), max(a, b))
        if key not in cache:
            m = pts[a] + pts[b]
            pts.append(m / np.linalg.norm(m))
            cache[key] = len(pts) - 1
        return cache[key]

    for _ in range(subdivisions):
        cache: dict[tuple[int, int], int] = {}
        nf = []
        for a, b, c in f:
            ab, bc, ca = mid(a, b, cache), mid(b, c, cache), mid(c, a, cache)
            nf += [[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]
        f = nf
    verts = [[round(float(x) * radius, 12) for x in p] for p in pts]
    return {"type": "soup", "vertices": verts, "faces": f, "name": "soup"}


def _job(domain: dict, h: float, fields: list | None = None) -> dict:
    sizing = {"h": h} if not fields else {"h": h, "fields": fields}
    return {"version": 1, "domain": domain, "sizing": sizing, "options": {"seed": 0}}


def _example(name: str) -> dict | None:
    path = EXAMPLES / f"{name}.json"
    if not path.exists():
        return None
    job = json.loads(path.read_text())
    job["sizing"] = {**job["sizing"], "h": COARSE[name]}
    job.pop("outputs", None)
    return job


def reference_jobs() -> list[tuple[str, dict]]:
    """The reference shapes as ``(name, job)``: 14 of their own and the 9 examples (when
    ``examples/`` is there)."""
    own = [
        # the service's sample job: a ball of radius 2 h, where refinement adds half the mesh
        ("sphere", _job(_sphere(), 0.5)),
        ("cube", _job(_box(), 0.25)),
        ("ellipsoid", _job({"type": "ellipsoid", "center": [0, 0, 0], "radii": [1.5, 0.8, 0.5]},
                           0.16)),  # fmt: skip
        ("cone", _job({"type": "cone", "base": [0, 0, -1], "axis": [0, 0, 1], "radius": 1.0,
                       "height": 2.0}, 0.2)),  # fmt: skip
        ("union_two_spheres", _job({"type": "union", "children": [
            _sphere((-0.5, 0, 0), 0.8), _sphere((0.5, 0, 0), 0.8)]}, 0.2)),  # fmt: skip
        ("rounded_cube", _job({"type": "intersection", "children": [
            _box(), _sphere(r=1.3)]}, 0.2)),  # fmt: skip
        ("bored_block", _job({"type": "difference", "children": [
            _box(s=(2, 1.2, 1.2)), _cylinder(axis=(1, 0, 0), r=0.35, height=3)]}, 0.15)),
        ("rotated_scaled_bar", _job({"type": "rotate", "axis": [1, 1, 0], "angle": 40,
            "child": {"type": "scale", "factor": 0.6, "child": _box(s=(4, 1.5, 1.5))}}, 0.15)),
        ("twisted_bar", _job({"type": "twist", "axis": "z", "rate": 45,
                              "child": _box(s=(1.2, 0.6, 3))}, 0.15)),  # fmt: skip
        # thin parts: 2.5 h thick, a shell 2.5 h thick, a rod and a ring of radius h
        ("thin_plate", _job(_box(s=(1.5, 1.5, 0.25)), 0.1)),
        ("thin_shell", _job({"type": "difference", "children": [
            _sphere(r=0.8), _sphere(r=0.55)]}, 0.1)),  # fmt: skip
        ("thin_rod", _job(_cylinder(r=0.1, height=2.4), 0.1)),
        ("thin_ring", _job({"type": "torus", "center": [0, 0, 0], "axis": [0, 0, 1],
                            "major": 1.0, "minor": 0.15}, 0.15)),  # fmt: skip
        ("graded_block", _job(_box(s=(2, 1.4, 1.0)), 0.25, fields=[
            {"region": _sphere((1, 0.7, 0.5), 0.1), "h": 0.08, "grading": 0.3}])),  # fmt: skip
        ("soup_ball", _job(icosphere_soup(1.0, 2), 0.3)),
    ]  # fmt: skip
    return own + [(n, j) for n in COARSE if (j := _example(n)) is not None]


QUICK = (
    "sphere", "cube", "ellipsoid", "cone", "union_two_spheres", "bored_block",
    "rotated_scaled_bar", "thin_rod", "thin_ring", "graded_block", "D2", "D4", "torus",
)  # fmt: skip
"""The shapes of the default test run (about 20 s on 2 cores); the slow test and
``bench/reliability.py`` mesh all of them."""


def measure(name: str, job: dict) -> dict:
    """Mesh ``job`` (optimization off: it keeps the connectivity and so the vertex count) and
    return ``name, estimate, vertices, ratio, seconds``."""
    from meshing import generate
    from meshing.estimate import preflight
    from meshing.spec import parse_job

    job = {**job, "options": {**job.get("options", {}), "optimize": False}}
    spec = parse_job(job)
    est = preflight(spec).vertices
    t0 = time.perf_counter()
    result = generate(spec)
    seconds = time.perf_counter() - t0
    n = len(result.points)
    return {"name": name, "estimate": est, "vertices": n, "ratio": n / max(est, 1),
            "seconds": seconds}  # fmt: skip
