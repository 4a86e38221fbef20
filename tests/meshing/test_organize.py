"""Pieces of the self-organization loop: termination bookkeeping and surface refinement."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from meshing.implicit.primitives import Sphere
from meshing.organize import Criteria, OrganizeParams, _refinement_points, crease_points


def icosahedron() -> np.ndarray:
    g = (1 + 5**0.5) / 2
    v = []
    for a in (-1, 1):
        for b in (-g, g):
            v += [[0, a, b], [a, b, 0], [b, 0, a]]
    v = np.array(v, dtype=float)
    return v / np.linalg.norm(v, axis=1)[:, None]


def test_refinement_adds_surface_vertices_under_deep_faces_only():
    sphere = Sphere([0, 0, 0], 1.0)
    p = icosahedron()
    faces = ConvexHull(p).simplices
    # every face centroid lies 0.205 inside the unit sphere: with M f = 1, all 20 are deep
    new, snap, _ = _refinement_points(p, faces, sphere, lambda x: np.ones(len(x)), 0.08)
    assert len(snap) == 0  # a sphere has no creases
    assert len(new) == 20
    np.testing.assert_allclose(np.linalg.norm(new, axis=1), 1.0, atol=1e-3)
    # each new vertex sits over its own face (the dual dodecahedron), far from the old ones
    d = np.linalg.norm(new[:, None] - p[None], axis=2).min(axis=1)
    assert d.min() > 0.25
    # with a tolerance above the depth, nothing is added
    assert len(_refinement_points(p, faces, sphere, lambda x: np.ones(len(x)), 0.25)[0]) == 0
    # candidates closer than M f / 2 to one already taken are skipped: with M f = 3, one
    # point blocks everything within 1.5, and the vertices themselves are too close
    few, _, _ = _refinement_points(p, faces, sphere, lambda x: np.full(len(x), 3.0), 0.01)
    assert len(few) == 0


def test_criteria_verdict_and_failure_count():
    assert OrganizeParams().normal_share == 0.0  # (c) at every face, as in the paper
    base = dict(
        iteration=10,
        chi=1,
        chi_ok=True,
        proximity_fail=0,
        proximity_ok=True,
        normal_fail=3,
        normal_ok=True,
        slivers=4,
        needles=0,
        inverted=0,
        slivers_ok=True,
        min_dihedral=3.0,
        max_dihedral=170.0,
    )
    c = Criteria(**base)
    assert c.ok and c.failures == 7
    assert not Criteria(**{**base, "chi_ok": False}).ok
    assert not Criteria(**{**base, "normal_ok": False}).ok


def test_crease_points_find_box_edges_and_corners():
    from meshing.implicit.primitives import Box

    box = Box([0, 0, 0], [2, 2, 2])
    rng = np.random.default_rng(3)
    # near the edge x = y = 1: land on it (z kept within the face), two pieces active
    x = np.column_stack([1 - 0.2 * rng.random(50), 1 - 0.2 * rng.random(50), rng.random(50) - 0.5])
    y, ok = crease_points(box, x, np.full(50, 0.5))
    assert ok.all()
    np.testing.assert_allclose(y[:, :2], 1.0, atol=1e-6)
    # near the corner (1, 1, 1): land on it, three pieces
    xc = 1 - 0.15 * rng.random((20, 3))
    yc, ok = crease_points(box, xc, np.full(20, 0.5))
    assert ok.all()
    np.testing.assert_allclose(yc, 1.0, atol=1e-6)
    # in the middle of a face there is no crease to find
    xf = np.column_stack([1 - 0.05 * rng.random(10), 0.2 * rng.random(10), 0.2 * rng.random(10)])
    _, ok = crease_points(box, xf, np.full(10, 0.5))
    assert not ok.any()


def test_near_duplicates_drop_one_of_each_close_pair():
    from meshing.organize import near_duplicates

    p = np.array([[0, 0, 0], [1, 0, 0], [1.01, 0, 0], [2, 0, 0], [2, 0.001, 0], [2, 0, 0.001]])
    sv = np.ones(len(p))
    np.testing.assert_array_equal(near_duplicates(p, sv, 0.15), [2, 4, 5])
    # the tolerance is relative to the smaller size of the pair
    sv2 = sv.copy()
    sv2[2] = 0.05
    np.testing.assert_array_equal(near_duplicates(p, sv2, 0.15), [4, 5])
    assert len(near_duplicates(p[:2], sv[:2], 0.15)) == 0


def test_crease_vertices_merge_at_a_larger_distance():
    from meshing.organize import near_duplicates

    p = np.array([[0, 0, 0], [0.3, 0, 0], [5, 0, 0], [5.3, 0, 0]])
    sv = np.ones(4)
    crease = np.array([True, True, False, True])
    assert len(near_duplicates(p, sv, 0.15)) == 0
    # 0.3 apart: merged only where both are crease vertices
    np.testing.assert_array_equal(near_duplicates(p, sv, 0.15, crease, 0.35), [1])


def test_refinement_moves_a_vertex_next_to_a_cut_edge_onto_it():
    """A cube whose edge x = y = 1 (at z near 0) is cut off by a chamfer face: the vertex
    nearest to the missing edge moves onto it."""
    from meshing.implicit.primitives import Box

    box = Box([0, 0, 0], [2, 2, 2])
    # a strip of the two faces x = 1 and y = 1 near z = 0, the edge between them replaced by
    # a chamfer from (1, 0.8) to (0.8, 1); vertex 4 sits 0.2 from the edge on the face x = 1
    p = np.array(
        [
            [1.0, 0.8, -0.5],
            [1.0, 0.8, 0.5],
            [0.8, 1.0, -0.5],
            [0.8, 1.0, 0.5],
            [1.0, 0.6, 0.0],
            [0.6, 1.0, 0.0],
        ]
    )
    faces = np.array([[0, 2, 1], [1, 2, 3], [4, 0, 1], [5, 3, 2]])
    new, snap, to = _refinement_points(p, faces, box, lambda x: np.full(len(x), 0.5), 0.08)
    assert len(snap) + len(new) >= 1
    pts = np.concatenate([new, to])
    # everything proposed lies on the edge x = y = 1
    np.testing.assert_allclose(pts[:, :2], 1.0, atol=1e-6)


def test_refinement_takes_the_surface_point_under_a_face_bridging_a_concave_edge():
    """A face from the step z = 0 of an L-shaped body up to its wall x = 0 bridges the concave
    edge: its centroid is 0.4 M f outside. The surface point under it lies on another triangle
    of the step, so it is not far from the boundary mesh, yet the face misses the surface: the
    point is taken all the same (the way D5's spiral rim was bridged on a re-drawn seed)."""
    from meshing.compile import compile_domain
    from meshing.quality import _distance_to_triangles
    from meshing.spec import parse_job

    job = parse_job(
        {
            "version": 1,
            "domain": {
                "type": "difference",
                "children": [
                    {"type": "box", "center": [0, 0, 0], "size": [2, 2, 2]},
                    {"type": "box", "center": [1, 0, 1], "size": [2, 4, 2]},
                ],
            },
            "sizing": {"h": 0.4},
        }
    )
    f = compile_domain(job.domain)
    p = np.array(
        [[0.6, 0, 0], [0, 0, 0.6], [0.6, 0.6, 0], [0.1, -0.4, 0], [1.0, -0.4, 0], [0.6, 0.8, 0]]
    )
    faces = np.array([[0, 1, 2], [3, 4, 5]])  # the bridge, and a triangle of the step under it
    new, snap, _ = _refinement_points(p, faces, f, lambda x: np.full(len(x), 0.5), 0.08)
    assert len(snap) == 0
    np.testing.assert_allclose(f(new), 0.0, atol=1e-9)
    under = np.flatnonzero(np.linalg.norm(new - [0.4, 0.2, 0.0], axis=1) < 1e-9)
    assert len(under) == 1  # the centroid (0.4, 0.2, 0.2) projected onto the step
    # it lies on the step's triangle: the distance to the mesh alone would not have taken it
    assert _distance_to_triangles(new[under], p, faces, k=2)[0] < 0.08 * 0.5


def test_stuck_needs_every_failing_vertex_at_each_of_the_last_checks():
    from meshing.organize import _stuck

    ids = np.array([3, 5, 9])
    h: list = []
    # seven checks one iteration apart: not yet eight
    assert not any(_stuck(h, k, ids, 8) for k in range(10, 17))
    assert _stuck(h, 17, ids, 8)
    # fewer failures, all of them among the earlier ones: still held
    assert _stuck(h, 18, np.array([5, 9]), 8)
    # a vertex that did not fail before: not held (a defect that moves)
    assert not _stuck(h, 19, np.array([5, 9, 11]), 8)
    # ... and not again until vertex 11 has failed at eight checks in a row
    assert not any(_stuck(h, k, np.array([5, 11]), 8) for k in range(20, 26))
    assert _stuck(h, 26, np.array([5, 11]), 8)
    # a gap between checks clears the record
    assert not _stuck(h, 30, np.array([5, 11]), 8)
    assert len(h) == 1
    # nothing failing is never held; 0 turns the rule off
    h = []
    assert not any(_stuck(h, k, np.zeros(0, dtype=np.int64), 8) for k in range(20))
    assert not any(_stuck([], k, ids, 0) for k in range(20))


def test_criteria_return_the_failing_boundary_vertices():
    from meshing.delaunay import boundary_face_mask, delaunay, oriented_boundary_faces
    from meshing.organize import _criteria

    sphere = Sphere([0, 0, 0], 1.0)
    p = np.concatenate([icosahedron(), [[0.0, 0.0, 0.0]]])
    params = OrganizeParams()

    def check(P):
        T = delaunay(P)
        faces, _ = oriented_boundary_faces(T, boundary_face_mask(T, len(P)))
        uv, gv = sphere.eval(P)
        return _criteria(3, P, T, faces, sphere, uv, gv, np.ones(len(P)), 0.05, params, 1)

    crit, failing = check(p)
    assert crit.proximity_fail == 0 and crit.normal_fail == 0 and len(failing) == 0
    # vertex 0 lifted off the sphere: it fails (5), and its five faces tilt and fail (6)
    q = p.copy()
    q[0] *= 1.5
    crit, failing = check(q)
    ring = np.flatnonzero(np.abs(np.linalg.norm(p[:12] - p[0], axis=1) - 1.0515) < 0.01)
    assert len(ring) == 5
    assert crit.proximity_fail == 1 and crit.normal_fail == 5
    np.testing.assert_array_equal(failing, np.concatenate([[0], ring]))


def _d1(h: float, seed: int) -> dict:
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "examples" / "D1.json"
    job = json.loads(path.read_text())
    job["sizing"]["h"] = h
    job["options"] = {"seed": seed, "optimize": False}
    return job


def _held(caplog, job):
    import logging

    from meshing import generate

    caplog.clear()
    with caplog.at_level(logging.INFO, logger="meshing.organize"):
        result = generate(job)
    held = [
        r.getMessage()
        for r in caplog.records
        if "boundary vertices failed the last" in r.getMessage()
    ]
    return result, held


def test_a_defect_held_in_place_is_refined_before_the_patience_runs_out(caplog):
    """D1 (cube and ball) at h = 0.2, seed 1: the same few boundary vertices keep failing the
    normal criterion; the loop refines there after eight checks instead of waiting out the
    patience (30 iterations), and the relaxation then meets the criteria."""
    result, held = _held(caplog, _d1(0.2, 1))
    assert len(held) == 1 and "the last 8 checks" in held[0], held
    org = result.report["stages"]["organize"]
    assert org["converged"] and org["stop"] == "criteria" and org["refined_vertices"] > 0


@pytest.mark.slow
def test_refining_a_held_defect_early_saves_iterations_not_quality(caplog, monkeypatch):
    import functools

    import meshing.organize

    fast, held = _held(caplog, _d1(0.2, 1))
    assert held
    monkeypatch.setattr(
        meshing.organize,
        "OrganizeParams",
        functools.partial(meshing.organize.OrganizeParams, stuck_checks=0),
    )
    slow, held0 = _held(caplog, _d1(0.2, 1))
    assert not held0
    org, org0 = fast.report["stages"]["organize"], slow.report["stages"]["organize"]
    assert org["converged"] and org0["converged"]
    assert org["iterations"] <= org0["iterations"] - 15
    for rep in (fast.report, slow.report):
        assert rep["boundary_closed"] and rep["boundary_manifold"]
        assert rep["boundary_euler"] == 2 and rep["n_inverted_tets"] == 0
