"""S5, second half: the pre-flight vertex estimate stays within 0.5x to 2x of the real vertex
count on the reference shapes of ``shapes.py``, each meshed at a coarse h (optimization off: it
keeps the connectivity, so the count is the same)."""

from __future__ import annotations

import time

import pytest

from tests.reliability.shapes import QUICK, RATIO_RANGE, measure, reference_jobs


def check(jobs: list[tuple[str, dict]]) -> str:
    """Mesh ``jobs``, assert every real / estimated vertex ratio is in RATIO_RANGE; the figure."""
    t0 = time.monotonic()
    rows = [measure(name, job) for name, job in jobs]
    lo, hi = RATIO_RANGE
    table = "\n".join(
        f"{r['name']:28s} estimate {r['estimate']:6d} real {r['vertices']:6d} "
        f"ratio {r['ratio']:.2f} ({r['seconds']:.1f} s)"
        for r in rows
    )
    bad = [r["name"] for r in rows if not lo <= r["ratio"] <= hi]
    assert not bad, f"real / estimated vertices outside [{lo}, {hi}] for {bad}:\n{table}"
    low = min(rows, key=lambda r: r["ratio"])
    high = max(rows, key=lambda r: r["ratio"])
    return (
        f"real / estimated vertex count over {len(rows)} reference shapes at coarse h: "
        f"{low['ratio']:.2f} ({low['name']}) to {high['ratio']:.2f} ({high['name']}), "
        f"{time.monotonic() - t0:.0f} s"
    )


def test_s5_estimate_within_half_and_twice_the_real_count_quick():
    """The quick part of the reference shapes (the curved ones among them: a ball of radius
    2 h, a rod and a ring of radius h), in about 20 s."""
    jobs = [(n, j) for n, j in reference_jobs() if n in QUICK]
    assert len(jobs) == len(QUICK)
    print(f"estimate accuracy (quick set): {check(jobs)}")


@pytest.mark.slow
def test_s5_estimate_within_half_and_twice_the_real_count():
    """All reference shapes (at least 20 of them), about 100 s."""
    jobs = reference_jobs()
    assert len(jobs) >= 20
    print(f"S5: {check(jobs)}")
