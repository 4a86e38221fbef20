"""Seed robustness: every benchmark case at several seeds, each run judged by the bars of issues 2
and 3, written to bench/RESULTS.md.

Usage::

    python bench/seeds.py                     # D1-D7 at seeds 0-4, two runs at a time
    python bench/seeds.py --seeds 3 D4 D6     # some cases, seeds 0-2
    python bench/seeds.py --jobs 1            # one run at a time
    python bench/seeds.py --keep D1 D4        # rerun D1 and D4, keep the other cases' rows

The seed places the initial lattice (and its jitter), so each seed is another draw of the
self-organization: "different seeds, same quality within noise" (issue 2) holds when every
draw meets the bars, not only the draw of the case file's seed. Each run is ``bench/run.py
--one CASE --seed S`` in its own process (the same referee figures as ``bench/run.py``);
wall times are not the point here, so runs may share the machine (``--jobs``).

Results: the section between ``<!-- seeds:start -->`` and ``<!-- seeds:end -->`` of
``bench/RESULTS.md`` (``bench/run.py`` keeps it) and ``bench/seeds.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import compare as bench_compare  # noqa: E402  (bench/ is no package)
import run as bench_run  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
START, END = "<!-- seeds:start -->", "<!-- seeds:end -->"


def failures(row: dict) -> list[str]:
    """The bars a run misses: issue 2's on the self-organized mesh, issue 3's angle targets and
    fidelity on the final one. ``[]`` when it meets them all."""
    if "error" in row:
        return ["error"]
    out = []
    before = row.get("before", row)
    for name, key, op, bound in bench_run.CHECKS:
        if not bench_run._passes(before, key, op, bound):
            out.append(name)
    lo, hi = bench_run.ANGLE_TARGETS.get(row["case"], bench_run.ANGLE_DEFAULT)
    if row["dihedral_min_deg"] < lo:
        out.append(f"min dihedral >= {lo:g}")
    if row["dihedral_max_deg"] > hi:
        out.append(f"max dihedral <= {hi:g}")
    for name, key, op, bound in bench_run.FIDELITY:
        b = before.get(key) if bound == "before" else bound
        if not bench_run._passes(row, key, op, b):
            out.append(f"after: {name}")
    return out


def run_case(case: str, seed: int, bench_dir: Path) -> dict:
    """One run in a child process: ``bench/run.py --one CASE --seed SEED``."""
    t0 = time.perf_counter()
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "bench" / "run.py"),
            "--one",
            case,
            "--seed",
            str(seed),
            "--bench-dir",
            str(bench_dir),
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or ["unknown error"])[-1]
        return {"case": case, "seed": seed, "error": tail, "wall_s": time.perf_counter() - t0}
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    row["seed"] = seed
    row.pop("report", None)
    return row


def section(
    rows: list[dict], seeds: list[int], jobs: int, kept: list[dict] | None = None
) -> list[str]:
    """The markdown section: one line per run, then the count of runs meeting every bar.

    kept : rows of other cases taken over from an earlier run (``--keep``), listed with them
    """
    kept = kept or []
    ok = [r for r in rows + kept if not failures(r)]
    lines = [
        START,
        "",
        "## Seeds (issue 2: different seeds, same quality)",
        "",
        f"Written by `python bench/seeds.py` on {datetime.now(UTC):%Y-%m-%d %H:%M} UTC"
        f" at {bench_run.commit()}, "
        f"seeds {seeds[0]}-{seeds[-1]}, {jobs} run(s) at a time (wall times shared the machine).",
        f"Machine: {bench_run.machine()}.",
    ]
    if kept:
        cases = sorted({r["case"] for r in kept})
        when = sorted({r.get("written", "an earlier run") for r in kept})
        lines.append(
            f"The rows of {', '.join(cases)} are kept from {'; '.join(when)} (`--keep`, "
            "`bench/seeds.json`)."
        )
    lines += [
        "",
        "Each run is judged by issue 2's bars on the self-organized mesh (two-sided distance,",
        "recovery, ...) and by issue 3's on the final one (angles; recovery not lower than",
        "before, proximity, volume).",
        "",
        "| case | seed | tets | iterations | min / max dihedral | two-sided h before | "
        "recovered % before -> after | wall s | bars missed |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows + kept, key=lambda r: (r["case"], r["seed"])):
        if "error" in r:
            lines.append(f"| {r['case']} | {r['seed']} | | | | | | | error: {r['error']} |")
            continue
        b = r.get("before", r)
        miss = failures(r)
        lines.append(
            f"| {r['case']} | {r['seed']} | {r['n_tets']} | {r['iterations']} | "
            f"{r['dihedral_min_deg']:.1f} / {r['dihedral_max_deg']:.1f} | "
            f"{b['two_sided_h']:.3f} | {b['recovered_pct']:.2f} -> {r['recovered_pct']:.2f} | "
            f"{r['wall_s']:.1f} | {', '.join(miss) if miss else '-'} |"
        )
    lines += ["", f"Runs meeting every bar: {len(ok)} of {len(rows) + len(kept)}.", "", END]
    return lines


def write_section(lines: list[str], out: Path) -> None:
    """Put the section into ``out``, replacing an earlier one."""
    bench_compare.write_section(out, "seeds", "\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", help="case names (default: every D*.json)")
    ap.add_argument("--seeds", type=int, default=5, help="seeds 0..N-1 (default 5)")
    ap.add_argument("--jobs", type=int, default=2, help="runs at a time (default 2)")
    ap.add_argument("--bench-dir", type=Path, default=bench_run.DEFAULT_BENCH)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "RESULTS.md")
    ap.add_argument(
        "--keep",
        action="store_true",
        help="keep the rows of the cases not run now from seeds.json next to --out",
    )
    args = ap.parse_args(argv)
    cases = args.cases or sorted(p.stem for p in args.bench_dir.glob("D*.json"))
    seeds = list(range(args.seeds))
    store = args.out.parent / "seeds.json"
    kept = []
    if args.keep and store.exists():
        kept = [r for r in json.loads(store.read_text()) if r["case"] not in cases]
    written = f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC at {bench_run.commit()}"
    todo = [(c, s) for s in seeds for c in cases]
    rows = []
    with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        for row in pool.map(lambda cs: run_case(cs[0], cs[1], args.bench_dir), todo):
            row["written"] = written
            rows.append(row)
            miss = failures(row)
            sys.stderr.write(
                f"{row['case']} seed {row['seed']}: {'ok' if not miss else ', '.join(miss)}\n"
            )
    write_section(section(rows, seeds, args.jobs, kept), args.out)
    store.write_text(json.dumps(rows + kept, indent=1))
    return 0 if all(not failures(r) for r in rows + kept) else 1


if __name__ == "__main__":
    sys.exit(main())
