"""End to end: job description -> tagged mesh, on coarse versions of the benchmark cases."""

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from meshing import generate
from meshing.errors import EmptyDomainError, LimitError
from meshing.quality import surface_check

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def coarse(name: str, h: float) -> dict:
    path = EXAMPLES / f"{name}.json"
    job = json.loads(path.read_text())
    job["sizing"]["h"] = h
    return job


@pytest.fixture(scope="module")
def d2():
    events = []
    result = generate(coarse("D2", 0.25), progress=events.append)
    return result, events


def test_d2_coarse_is_a_valid_tagged_mesh(d2):
    result, _ = d2
    rep = result.report
    assert rep["n_inverted_tets"] == 0
    check = surface_check(result.faces, len(result.points))
    assert check["closed"] and check["manifold"] and check["euler"] == 2
    assert rep["solid_euler"] == rep["chi_target"] == 1
    assert abs(rep["volume"] - 7.0952213) / 7.0952213 < 0.01
    # boundary vertices lie on u = 0
    assert rep["proximity_max_h"] < 0.15
    names = {result.tag_names[t] for t in np.unique(result.face_tags)}
    assert names == {"cube", "cut"}
    # faces tagged 'cut' lie on the sphere, faces tagged 'cube' on the cube
    c = result.points[result.faces].mean(axis=1)
    cut = result.face_tags == next(t for t, n in result.tag_names.items() if n == "cut")
    r = np.linalg.norm(c[cut] - 1.0, axis=1)
    assert np.abs(r - 1.2).max() < 0.05
    assert (np.abs(c[~cut]).max(axis=1) > 0.95).all()


def test_report_states_peak_memory_and_memory_per_vertex(d2):
    result, _ = d2
    rep = result.report
    # the kernel's own high-water mark, read after the job: never below what the report saw
    status = Path("/proc/self/status").read_text()
    hwm_mb = (
        int(next(ln for ln in status.splitlines() if ln.startswith("VmHWM:")).split()[1]) / 1024
    )
    assert 50.0 < rep["peak_rss_mb"] <= hwm_mb
    assert rep["peak_rss_kb_per_vertex"] == pytest.approx(
        1024.0 * rep["peak_rss_mb"] / len(result.points)
    )


def test_progress_is_reported_in_order(d2):
    _, events = d2
    stages = [e.stage for e in events]
    assert stages[0] == "seed" and stages[-1] == "report"
    assert "organize" in stages
    fractions = [e.fraction for e in events]
    assert fractions == sorted(fractions) and fractions[-1] == 1.0
    organize = [e for e in events if e.stage == "organize"]
    assert [e.iteration for e in organize] == list(range(1, len(organize) + 1))


def test_same_seed_same_mesh_bit_for_bit(d2):
    result, _ = d2
    again = generate(coarse("D2", 0.25))
    np.testing.assert_array_equal(again.points, result.points)
    np.testing.assert_array_equal(again.tets, result.tets)
    np.testing.assert_array_equal(again.face_tags, result.face_tags)


def test_other_seed_other_mesh_same_quality(d2):
    result, _ = d2
    job = coarse("D2", 0.25)
    job["options"]["seed"] = 7
    other = generate(job)
    assert len(other.points) != len(result.points) or not np.array_equal(
        other.points, result.points
    )
    a, b = result.report, other.report
    assert abs(a["volume"] - b["volume"]) / a["volume"] < 0.01
    assert abs(a["n_tets"] - b["n_tets"]) / a["n_tets"] < 0.1
    assert other.report["n_inverted_tets"] == 0


def test_empty_domain_is_refused():
    job = coarse("D2", 0.25)
    job["options"]["bounds"] = {"min": [5, 5, 5], "max": [6, 6, 6]}
    with pytest.raises(EmptyDomainError, match="nothing inside"):
        generate(job)


def test_vertex_cap_is_enforced_before_work():
    job = copy.deepcopy(coarse("D2", 0.02))
    with pytest.raises(LimitError) as err:
        generate(job, max_vertices=100_000)
    assert "100000" in str(err.value).replace(",", "")


def test_sizing_field_grades_the_mesh():
    job = {
        "version": 1,
        "domain": {"type": "box", "center": [0, 0, 0], "size": [2, 1, 1], "name": "bar"},
        "sizing": {
            "h": 0.25,
            "fields": [
                {
                    "region": {"type": "sphere", "center": [-1, 0, 0], "radius": 0.3},
                    "h": 0.1,
                    "grading": 0.3,
                }
            ],
        },
    }
    result = generate(job)
    assert result.report["n_inverted_tets"] == 0
    p, t = result.points, result.tets
    e = np.concatenate([t[:, [0, 1]], t[:, [2, 3]], t[:, [0, 2]], t[:, [1, 3]]])
    mid = p[e].mean(axis=1)
    length = np.linalg.norm(p[e[:, 0]] - p[e[:, 1]], axis=1)
    fine = length[mid[:, 0] < -0.8].mean()
    coarse_ = length[mid[:, 0] > 0.6].mean()
    assert fine < 0.6 * coarse_
    uniform = generate({**job, "sizing": {"h": 0.25}})
    assert len(result.points) > 1.3 * len(uniform.points)


def test_the_result_is_the_optimized_connectivity():
    """The optimize stage may change tets (collapses, edge removals, peels): the result, its
    boundary faces and its report describe the tets it optimized."""
    from meshing.quality import boundary_faces, dihedral_angles, tet_volumes

    result = generate(coarse("D2", 0.2))  # 7 sliver edges removed before the optimization
    opt = result.report["optimization"]
    assert opt["accepted"]
    changed = opt["edges_removed"]["removed"] + opt["collapsed"]["collapsed"]
    changed += opt["edges_removed"]["peeled"]
    assert changed > 0  # this case exercises the connectivity change
    assert len(result.organized_tets) != len(result.tets) or not np.array_equal(
        result.organized_tets, result.tets
    )
    assert (tet_volumes(result.points, result.tets) > 0).all()
    faces = {tuple(sorted(f)) for f in boundary_faces(result.tets)[0].tolist()}
    assert faces == {tuple(sorted(f)) for f in result.faces.tolist()}
    dih = dihedral_angles(result.points, result.tets)
    assert dih.min() == pytest.approx(result.report["dihedral_min_deg"])
