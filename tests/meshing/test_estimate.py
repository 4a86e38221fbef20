"""Pre-flight estimate: accuracy on the benchmark cases, limits and errors."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from meshing.errors import EmptyDomainError, LimitError, SpecError
from meshing.estimate import preflight
from meshing.spec import parse_job

BENCH = Path(__file__).resolve().parents[3] / "shared" / "bench"
EXACT_VOLUME = {
    "D1": 10.0357520,
    "D2": 7.0952213,
    "D3": 4.1599650,
    "D4": 1.4207892,
    "D5": 6.7366160,
    "D6": 1.9046306,
    "D7": 1.7469768,
}


def job(domain, h=0.1, **options):
    return parse_job({"version": 1, "domain": domain, "sizing": {"h": h}, "options": options})


SPHERE = {"type": "sphere", "center": [0, 0, 0], "radius": 1.0}


@pytest.mark.parametrize("case", sorted(EXACT_VOLUME))
def test_benchmarks(case):
    path = BENCH / f"{case}.json"
    if not path.exists():
        pytest.skip("benchmark files not available")
    j = parse_job(path)
    t0 = time.perf_counter()
    est = preflight(j)
    assert time.perf_counter() - t0 < 1.0
    np.testing.assert_allclose(est.volume, EXACT_VOLUME[case], rtol=0.03)
    h = j.sizing.h
    reference = 2 * EXACT_VOLUME[case] / h**3
    assert reference / 2 < est.vertices < 2 * reference
    lo, hi = est.bounds
    assert np.all(lo < hi) and est.max_vertices == 1_000_000


def test_volume_and_area_of_simple_solids():
    est = preflight(job(SPHERE, h=0.05))
    np.testing.assert_allclose(est.volume, 4 / 3 * np.pi, rtol=0.01)
    np.testing.assert_allclose(est.area, 4 * np.pi, rtol=0.03)
    torus = {"type": "torus", "center": [0, 0, 0], "axis": [1, 0, 1], "major": 1, "minor": 0.3}
    est = preflight(job(torus, h=0.05))
    np.testing.assert_allclose(est.volume, 2 * np.pi**2 * 0.09, rtol=0.01)
    np.testing.assert_allclose(est.area, 4 * np.pi**2 * 0.3, rtol=0.03)
    # D1: the cube faces outside the ball plus six spherical caps
    d1 = parse_job(BENCH / "D1.json") if (BENCH / "D1.json").exists() else None
    if d1 is not None:
        area = 6 * (4 - np.pi * (1.3**2 - 1)) + 6 * 2 * np.pi * 1.3 * 0.3
        np.testing.assert_allclose(preflight(d1).area, area, rtol=0.05)


def test_vertex_count_follows_the_sizing():
    base = preflight(job(SPHERE, h=0.1)).vertices
    assert 0.7 < base / (2 * 4 / 3 * np.pi / 0.1**3) < 1.0  # the removed seed layer
    finer = preflight(job(SPHERE, h=0.05)).vertices
    np.testing.assert_allclose(finer / base, 8, rtol=0.1)
    raw = {
        "version": 1,
        "domain": SPHERE,
        "sizing": {"h": 0.1, "fields": [{"region": SPHERE, "h": 0.05, "grading": 0.3}]},
    }
    np.testing.assert_allclose(preflight(raw).vertices, finer, rtol=0.01)  # a plain dict works


def test_deterministic():
    a, b = preflight(job(SPHERE)), preflight(job(SPHERE))
    assert a == b


def test_vertex_cap():
    with pytest.raises(LimitError) as err:
        preflight(job(SPHERE, h=0.02), max_vertices=10_000)
    msg = str(err.value)
    est = preflight(job(SPHERE, h=0.02), max_vertices=10**7)
    assert f"{est.vertices:,}" in msg and "10,000" in msg
    assert err.value.errors[0][0] == "sizing.h"


def test_h_too_fine():
    with pytest.raises(LimitError, match="h is too fine"):
        preflight(job(SPHERE, h=1e-5))


def test_unbounded_domain():
    half = {"type": "halfspace", "point": [0, 0, 0], "normal": [1, 1, 0]}
    with pytest.raises(SpecError) as err:
        preflight(job(half))
    assert err.value.errors[0][0] == "domain" and "unbounded" in str(err.value)
    est = preflight(job(half, bounds={"min": [-1, -1, -1], "max": [1, 1, 1]}))
    np.testing.assert_allclose(est.volume, 4.0, rtol=0.01)
    assert est.bounds == ((-1, -1, -1), (1, 1, 1))


def test_empty_domain():
    disjoint = {
        "type": "intersection",
        "children": [SPHERE, {"type": "sphere", "center": [3, 0, 0], "radius": 1.0}],
    }
    with pytest.raises(EmptyDomainError, match="nothing inside the bounds"):
        preflight(job(disjoint))
    with pytest.raises(EmptyDomainError, match="nothing inside the bounds") as err:
        preflight(job(SPHERE, bounds={"min": [0.9, 0.9, 0.9], "max": [1, 1, 1]}))
    assert err.value.errors[0][0] == "options.bounds"


def test_given_bounds_shrink_the_box():
    est = preflight(job(SPHERE, bounds={"min": [0, -5, -5], "max": [5, 5, 5]}))
    np.testing.assert_array_equal(est.bounds[0], [0, -1, -1])
    np.testing.assert_array_equal(est.bounds[1], [1, 1, 1])
    np.testing.assert_allclose(est.volume, 2 / 3 * np.pi, rtol=0.01)


def test_bench_json_is_the_same_through_dicts():
    path = BENCH / "D2.json"
    if not path.exists():
        pytest.skip("benchmark files not available")
    raw = json.loads(path.read_text())
    assert preflight(raw).vertices == preflight(parse_job(raw)).vertices
