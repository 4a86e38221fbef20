"""bench/seeds.py's verdicts and section (synthetic figures: no mesher runs)."""

from __future__ import annotations

import pytest

from tests.bench_helpers import load_bench


@pytest.fixture(scope="module")
def seeds():
    return load_bench("seeds")


def _figures(**over) -> dict:
    fig = {
        "n_inverted_tets": 0,
        "closed_manifold": True,
        "euler_ok": True,
        "vertex_proximity_h": 0.001,
        "two_sided_h": 0.09,
        "volume_error_pct_abs": 0.1,
        "recovered_pct": 99.0,
        "spurious_pct": 0.1,
    }
    fig.update(over)
    return fig


def _row(case="D2", seed=0, before=None, **over) -> dict:
    row = {
        "case": case,
        "seed": seed,
        "n_tets": 40000,
        "iterations": 40,
        "wall_s": 12.0,
        "dihedral_min_deg": 21.0,
        "dihedral_max_deg": 143.0,
        **_figures(recovered_pct=99.5),
        "before": before or _figures(),
    }
    row.update(over)
    return row


def test_a_run_within_every_bar_misses_none(seeds):
    assert seeds.failures(_row()) == []


def test_each_bar_is_judged_where_its_issue_puts_it(seeds):
    # issue 2: the self-organized mesh's two-sided distance, not the final one's
    assert seeds.failures(_row(before=_figures(two_sided_h=0.16))) == ["two-sided distance (h)"]
    assert seeds.failures(_row(two_sided_h=0.3)) == []
    # issue 3: angles of the final mesh, D6 with its own bounds
    assert seeds.failures(_row(dihedral_min_deg=17.9)) == ["min dihedral >= 18"]
    assert seeds.failures(_row(case="D6", dihedral_min_deg=12.0, dihedral_max_deg=155.0)) == []
    assert seeds.failures(_row(case="D6", dihedral_max_deg=160.5)) == ["max dihedral <= 160"]
    # recovery after optimization not lower than before
    assert seeds.failures(_row(recovered_pct=98.9)) == ["after: sharp-edge recovery (%) >= before"]
    assert seeds.failures({"case": "D1", "seed": 3, "error": "boom"}) == ["error"]


def test_section_lists_every_run_and_counts_those_within_the_bars(seeds, tmp_path):
    rows = [_row(seed=1), _row(seed=0, dihedral_max_deg=151.0), _row(case="D1", seed=0)]
    lines = seeds.section(rows, [0, 1], 2)
    text = "\n".join(lines)
    assert lines[0] == seeds.START and lines[-1] == seeds.END
    assert "Runs meeting every bar: 2 of 3." in text
    body = [ln for ln in lines if ln.startswith("| D")]
    assert [ln.split("|")[1:3] for ln in body] == [
        [" D1 ", " 0 "],
        [" D2 ", " 0 "],
        [" D2 ", " 1 "],
    ]
    assert "max dihedral <= 150" in body[1] and body[2].endswith("| - |")
    # written into RESULTS.md, and replaced (not repeated) by the next run
    out = tmp_path / "RESULTS.md"
    out.write_text("# Benchmark results\n\ntable\n")
    seeds.write_section(lines, out)
    seeds.write_section(seeds.section(rows[:1], [1], 1), out)
    text = out.read_text()
    assert text.startswith("# Benchmark results") and text.count(seeds.START) == 1
    assert "Runs meeting every bar: 1 of 1." in text


def test_kept_rows_of_other_cases_are_listed_counted_and_named(seeds):
    # --keep: a rerun of D1 keeps the earlier rows of D2 (one of them missing a bar)
    new = [_row(case="D1", seed=0, written="2026-12-22 02:00 UTC at abc1234")]
    kept = [_row(seed=0, written="2026-12-21 01:00 UTC at 1234abc"), _row(seed=1)]
    kept[1]["dihedral_min_deg"] = 17.0
    lines = seeds.section(new, [0, 1], 2, kept)
    text = "\n".join(lines)
    assert "Runs meeting every bar: 2 of 3." in text
    assert "The rows of D2 are kept from 2026-12-21 01:00 UTC at 1234abc; an earlier run" in text
    body = [ln.split("|")[1:3] for ln in lines if ln.startswith("| D")]
    assert body == [[" D1 ", " 0 "], [" D2 ", " 0 "], [" D2 ", " 1 "]]
