"""bench/compare.py's table writer (no mesher runs, no gmsh or pygalmesh needed)."""

from __future__ import annotations

import pytest

from tests.bench_helpers import load_bench


@pytest.fixture(scope="module")
def compare():
    return load_bench("compare")


def _row(tool: str, n: int, wall: float, **kw) -> dict:
    row = {
        "tool": tool,
        "case": "D2",
        "status": "ok",
        "n_tets": n,
        "wall_s": wall,
        "cpu_s": wall,
        "peak_mb": 100.0,
        "dihedral_min_deg": 12.0,
        "dihedral_max_deg": 160.0,
        "n_slivers_10": 0,
        "recovered_pct": 50.0,
        "spurious_pct": 1.0,
        "volume_error_pct": -0.1,
        "two_sided_h": 0.2,
        "closed_manifold": True,
        "boundary_euler": 2,
        "euler_expected": 2,
    }
    return row | kw


def _meta() -> dict:
    return {
        "date": "2026-01-01 00:00 UTC",
        "commit": "abc1234",
        "machine": {"summary": "test machine"},
        "versions": {"meshgen": "0.1.0", "cgal": None, "gmsh": "gmsh 4.15"},
        "repeats": 3,
    }


def test_table_rows_ratio_and_missing_tools(compare):
    results = {
        "D2": {
            "meshgen": {"summary": _row("meshgen", 1000, 10.0, stages_s={"organize": 5.0})},
            "cgal": {"summary": _row("cgal", 1100, 20.0, callback_s=15.0, callback_calls=10**5)},
            "gmsh": {"summary": {"status": "not installed"}},
        },
        "D4": {
            "meshgen": {"summary": _row("meshgen", 900, 30.0)},
            "gmsh": {"summary": {"status": "n/a", "reason": "twist"}},
        },
    }
    text = compare.comparison_table(results, _meta())
    assert text.startswith("<!-- compare:start -->") and text.endswith("<!-- compare:end -->")
    assert "| D2 | CGAL Mesh_3 (pygalmesh) | 1100 | +10% | 20.0 |" in text
    assert "| D2 | Gmsh (OCC) | not installed |" in text
    assert "| D4 | Gmsh (OCC) | n/a (twist) |" in text
    # ratio 10 / 20 = 0.5 within 25 %: pass; net of the callback 10 / 5 = 2.0
    assert "| D2 | 0.50 | 0.50 | +10% | 15.0 (100000) | 2.00 | pass |" in text
    for line in text.splitlines():
        if line.startswith("| D"):
            assert line.count("|") in (15, 8, 9), line


def test_sections_kept_by_both_writers(compare, tmp_path):
    out = tmp_path / "RESULTS.md"
    out.write_text("# Benchmark results\n\n<!-- load:start -->\nload table\n<!-- load:end -->\n")
    compare.write_section(out, "compare", "<!-- compare:start -->\nA\n<!-- compare:end -->")
    compare.write_section(
        out, "compare-delaunay", "<!-- compare-delaunay:start -->\nD\n<!-- compare-delaunay:end -->"
    )
    compare.write_section(out, "compare", "<!-- compare:start -->\nB\n<!-- compare:end -->")
    text = out.read_text()
    assert "\nB\n" in text and "\nA\n" not in text and "load table" in text and "\nD\n" in text
    # bench/run.py rewrites the file and keeps every marked section
    load_bench("run").write_results([], out)
    text = out.read_text()
    assert "<!-- compare:start -->\nB\n<!-- compare:end -->" in text
    assert "<!-- compare-delaunay:start -->\nD\n<!-- compare-delaunay:end -->" in text
    assert "load table" in text
