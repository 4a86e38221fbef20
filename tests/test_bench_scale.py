"""bench/scale.py's exponent fit, size steps, prediction and table, and bench/throughput.py's
summary (synthetic figures: no mesher runs, no service)."""

from __future__ import annotations

import math

import pytest

from tests.bench_helpers import load_bench


@pytest.fixture(scope="module")
def scale():
    return load_bench("scale")


def _row(h: float, n: int, wall: float, peak: float) -> dict:
    return {
        "status": "ok",
        "h": h,
        "n_vertices": n // 5,
        "n_tets": n,
        "wall_s": wall,
        "cpu_s": 1.1 * wall,
        "peak_mb": peak,
        "dihedral_min_deg": 20.0,
        "dihedral_max_deg": 150.0,
        "stages_s": {"seed": 1.0, "organize": 0.7 * wall, "optimize": 0.2 * wall},
        "organize_timings_s": {"total": 0.7 * wall, "delaunay": 0.4 * wall, "forces": 0.1},
    }


def test_fit_recovers_exponent_of_noisy_power_law(scale):
    n = [5e4 * 2**k for k in range(5)]
    noise = [1.03, 0.97, 1.02, 0.99, 1.0]
    y = [3e-4 * x**1.17 * e for x, e in zip(n, noise, strict=True)]
    b, a = scale.fit_exponent(n, y)
    assert b == pytest.approx(1.17, abs=0.03)
    assert a * 1e6**b == pytest.approx(3e-4 * 1e6**1.17, rel=0.1)
    assert scale.fit_exponent([1e5], [10.0]) is None
    assert scale.fit_exponent([1e5, 1e5], [10.0, 12.0]) is None


def test_sizes_step_by_cube_root_of_two(scale):
    hs = scale.sizes(0.09, 4)
    assert hs[0] == 0.09
    assert hs[3] == pytest.approx(0.045, rel=1e-4)
    assert hs[1] == pytest.approx(0.09 / 1.26, rel=0.01)


def test_fits_only_over_sizes_from_threshold_and_prediction(scale):
    rows = [_row(0.2, 5_000, 100.0, 300.0)]  # below the fit range: ignored by the fit
    rows += [_row(0.09 / 2 ** (k / 3), int(5e4 * 2**k), 150.0 * 2 ** (1.3 * k), 600 * 2**k)
             for k in range(3)]  # fmt: skip
    rows.append({"status": "skipped", "h": 0.045, "reason": "predicted 40 min"})
    f = scale.fits(rows, 40_000)
    assert f["sizes"] == 3
    assert f["wall_s"]["exponent"] == pytest.approx(1.3)
    assert f["peak_mb"]["exponent"] == pytest.approx(1.0)
    # the next size (twice the tets) at the fitted 1.3, never better than 1.2
    assert scale.predict_wall(rows, 4e5, 40_000) == pytest.approx(150 * 2 ** (1.3 * 3), rel=1e-6)
    flat = [_row(0.09, 50_000, 100.0, 1.0), _row(0.07, 100_000, 150.0, 1.0)]
    assert scale.predict_wall(flat, 2e5, 40_000) == pytest.approx(150 * 2**1.2)


def test_table_names_skipped_sizes_and_dominant_stage(scale):
    rows = [_row(0.09, 50_000, 150.0, 600.0), _row(0.0714, 100_000, 330.0, 1100.0)]
    rows.append({"status": "skipped", "h": 0.0567, "reason": "predicted 30 min > 25 min"})
    meta = {"date": "d", "commit": "c", "machine": "m", "cores": 2, "load_start": 2.0,
            "load_end": 3.0}  # fmt: skip
    data = {"case": "D3", "h0": 0.09, "meta": meta, "rows": rows, "fit": scale.fits(rows, 40_000)}
    text = scale.table(data)
    assert text.startswith("<!-- scale:start -->") and text.endswith("<!-- scale:end -->")
    assert "not run: predicted 30 min > 25 min" in text
    assert f"n^{math.log(330 / 150, 2):.2f}" in text
    assert "organize (231 s" in text and "within it delaunay" in text
    assert "1M tets not reached (largest measured: 100000)" in text


def test_throughput_ratio_of_medians():
    tp = load_bench("throughput")
    assert tp.jobs_per_min(20, 100.0, 160.0) == pytest.approx(20.0)
    runs = [{"workers": 1, "jobs_per_min": v} for v in (10.0, 12.0, 11.0)]
    runs += [{"workers": 2, "jobs_per_min": v} for v in (19.0, 20.0)]
    s = tp.summarize(runs)
    assert s["median_jobs_per_min"] == {1: 11.0, 2: 19.5}
    assert s["ratio"] == pytest.approx(19.5 / 11.0)


def test_table_names_rows_measured_on_another_machine(scale):
    rows = [_row(0.09, 50_000, 150.0, 600.0), _row(0.0714, 100_000, 330.0, 1100.0)]
    meta = {"date": "d", "commit": "c", "machine": "m1", "cores": 2, "load_start": 2.0,
            "load_end": 3.0}  # fmt: skip
    rows[0]["machine"] = "m1"
    data = {"case": "D3", "h0": 0.09, "meta": meta, "rows": rows, "fit": scale.fits(rows, 40_000)}
    assert "another machine" not in scale.table(data)
    rows[1]["machine"] = "m2"
    text = scale.table(data)
    assert "Measured on another machine than the run's: h = 0.0714 on m2." in text
    assert "h = 0.09 on" not in text


def test_the_bars_are_judged_at_a_million_tets_when_the_run_goes_beyond(scale):
    # 50k, 100k, ..., 800k at n^1.0, then 1.03M at n^1.0 and 2M far slower (n^1.5 there)
    ns = [50_000 * 2**k for k in range(5)] + [1_030_000, 2_000_000]
    walls = [0.6 * n / 1000 for n in ns[:-1]] + [0.6 * 1_030 * (2_000 / 1_030) ** 1.5]
    peaks = [6.5e-3 * n for n in ns[:-1]] + [13_000.0]
    rows = [_row(0.09 / 2 ** (k / 3), n, w, p) for k, (n, w, p) in
            enumerate(zip(ns, walls, peaks, strict=True))]  # fmt: skip
    meta = {"date": "d", "commit": "c", "machine": "m", "cores": 2, "load_start": 1.0,
            "load_end": 1.0}  # fmt: skip
    data = {"case": "D3", "h0": 0.09, "meta": meta, "rows": rows, "fit": scale.fits(rows, 40_000)}
    text = scale.table(data)
    # the 2M size fails both bars; the 1.03M size meets them and is the one judged
    assert "1M tets (1030000) in 10.3 min (met, <= 15 min) and 6695 MB (met, <= 8 GB)" in text
    assert "time growth over 50k-1030k tets (6 sizes) n^1.00 wall" in text
    assert "At the largest size (2000000 tets)" in text
