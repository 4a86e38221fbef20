"""Voxel Euler characteristic of {u < 0}: reference solids and the benchmark cases."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from meshing.compile import compile_domain
from meshing.implicit import Box, Difference, Ellipsoid, Intersection, Sphere, Torus, Twist, Union
from meshing.topology import chi_of_cells, estimate_chi, euler_characteristic, occupancy

BENCH = Path(__file__).resolve().parents[3] / "shared" / "bench"


def test_cubical_complexes():
    assert chi_of_cells(np.ones((1, 1, 1), bool)) == 1
    assert chi_of_cells(np.zeros((3, 3, 3), bool)) == 0
    shell = np.ones((3, 3, 3), bool)
    shell[1, 1, 1] = False
    assert chi_of_cells(shell) == 2
    ring = np.ones((3, 3, 1), bool)
    ring[1, 1, 0] = False
    assert chi_of_cells(ring) == 0
    two = np.zeros((3, 1, 1), bool)
    two[[0, 2]] = True
    assert chi_of_cells(two) == 2
    diagonal = np.zeros((2, 2, 2), bool)
    diagonal[0, 0, 0] = diagonal[1, 1, 1] = True  # closed cubes meeting in one vertex
    assert chi_of_cells(diagonal) == 1


@pytest.mark.parametrize(
    ("name", "f", "chi"),
    [
        ("ball", Sphere([0.1, 0, 0], 0.8), 1),
        ("solid torus", Torus([0, 0, 0], [1, 1, 0], 0.8, 0.25), 0),
        ("cube with cavity", Difference([Box([0, 0, 0], [2, 2, 2]), Sphere([0.1, 0, 0], 0.6)]), 2),
        (
            "two disjoint tori",
            Union([Torus([-1, 0, 0], [0, 0, 1], 0.6, 0.2), Torus([1, 0, 0], [0, 1, 0], 0.6, 0.2)]),
            0,
        ),
        ("two balls", Union([Sphere([-1, 0, 0], 0.5), Sphere([1, 0, 0], 0.5)]), 2),
    ],
)
def test_reference_solids(name, f, chi):
    lo, hi = f.bounds()
    value, consistent = estimate_chi(f, lo, hi, 0.2)
    assert (value, consistent) == (chi, True), name
    assert euler_characteristic(f, lo, hi, 0.05) == chi


def test_accelerated_occupancy_equals_plain():
    pair = Intersection(
        [Ellipsoid([0, 0, 0], [1.0, 0.45, 1.4]), Ellipsoid([0, 0, 0], [0.45, 1.0, 1.4])]
    )
    for f in (Twist(pair, "z", 64.28571428571429), Torus([0, 0, 0], [1, 2, 3], 0.7, 0.2)):
        lo, hi = f.bounds()
        fast = occupancy(f, lo, hi, 0.02)
        np.testing.assert_array_equal(fast, occupancy(f, lo, hi, 0.02, accelerate=False))
        assert fast.any()


@pytest.mark.parametrize(("case", "chi_boundary"), [("D3", -8), ("D7", -12)])
def test_benchmarks(case, chi_boundary, caplog):
    path = BENCH / f"{case}.json"
    if not path.exists():
        pytest.skip("benchmark files not available")
    job = json.loads(path.read_text())
    f = compile_domain(job["domain"])
    lo, hi = f.bounds()
    with caplog.at_level(logging.WARNING, logger="meshing.topology"):
        value, consistent = estimate_chi(f, lo, hi, job["sizing"]["h"])
    assert value == chi_boundary // 2 and consistent
    if case == "D7":  # h/8 would need 1.2e7 cells: coarsened, and said so
        assert "coarsened" in caplog.text


def test_bad_box():
    with pytest.raises(ValueError, match="finite"):
        euler_characteristic(Sphere([0, 0, 0], 1), [-np.inf, 0, 0], [1, 1, 1], 0.1)
    with pytest.raises(ValueError, match="spacing"):
        euler_characteristic(Sphere([0, 0, 0], 1), [-1, -1, -1], [1, 1, 1], 0.0)
