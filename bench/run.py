"""Benchmark: mesh the seven benchmark cases at their h and write bench/RESULTS.md.

Usage::

    python bench/run.py                 # all of ../shared/bench/D*.json
    python bench/run.py D2 D4           # some cases
    python bench/run.py --bench-dir DIR --out bench/RESULTS.md

Each case runs in its own process so its peak memory (max RSS) is measured alone. The referee
figures (sharp-edge recovery against the true edge points, two-sided surface distance, volume
error against the exact volume, boundary Euler characteristic) are computed from the mesh and
the reference data in the benchmark folder; the mesher never sees the reference data.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BENCH = ROOT.parent / "shared" / "bench"

# Acceptance of issue 2 (before optimization): the figure, the comparison, the bound.
CHECKS = [
    ("inverted tets", "n_inverted_tets", "==", 0),
    ("closed 2-manifold", "closed_manifold", "==", True),
    ("boundary Euler = listed", "euler_ok", "==", True),
    ("boundary vertices to u=0 (h)", "vertex_proximity_h", "<=", 0.05),
    ("two-sided distance (h)", "two_sided_h", "<=", 0.15),
    ("volume error (%)", "volume_error_pct_abs", "<=", 0.5),
    ("sharp-edge recovery (%)", "recovered_pct", ">=", 90.0),
    ("spurious sharp length (%)", "spurious_pct", "<=", 5.0),
]


ROW = r"\|\s*(D\d)\s*\|.*\|\s*([\d.]+)\s*\|\s*([\d.]+)\s*\|\s*(-?\d+)\s*\|\s*$"
"""A row of the benchmark README table: case, ..., h, exact volume, boundary Euler."""


def reference_table(bench_dir: Path) -> dict[str, dict]:
    """Exact volume and boundary Euler characteristic per case, from the benchmark README."""
    readme = bench_dir / "README.md"
    if not readme.is_file():
        raise SystemExit(
            f"bench: no benchmark cases at {bench_dir} ({readme.name} is missing); "
            "pass --bench-dir DIR, the folder of D1.json .. D7.json and their README.md"
        )
    ref = {}
    for line in readme.read_text().splitlines():
        m = re.match(ROW, line)
        if m:
            ref[m.group(1)] = {
                "h": float(m.group(2)),
                "volume": float(m.group(3)),
                "euler": int(m.group(4)),
            }
    return ref


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem = ""
    try:
        kb = int(Path("/proc/meminfo").read_text().split()[1])
        mem = f", {kb / 2**20:.0f} GiB RAM"
    except (OSError, ValueError, IndexError):
        pass
    return (
        f"{cpu}, {os.cpu_count()} cores{mem}; Python {platform.python_version()}, "
        f"{platform.system()} {platform.release()}"
    )


def commit() -> str:
    """The short commit of this checkout (the one measured), ``"?"`` when git cannot tell.

    The benches name it in their sections; it is read in the repository of this file, not in
    the current directory.
    """
    try:
        r = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT
        )
    except OSError:
        return "?"
    return r.stdout.strip() or "?"


def run_one(case: str, bench_dir: Path, ref: dict, seed: int | None = None) -> dict:
    """Mesh one case in this process and return its figures (called in a child process).

    seed : the job's ``options.seed`` instead of the case file's (``bench/seeds.py``)
    """
    import numpy as np

    from meshing import generate
    from meshing.compile import compile_domain
    from meshing.pipeline import peak_rss_mb

    job = json.loads((bench_dir / f"{case}.json").read_text())
    if seed is not None:
        job.setdefault("options", {})["seed"] = seed
    t0 = time.perf_counter()
    result = generate(job)
    wall = time.perf_counter() - t0
    rep = result.report
    h = result.job.sizing.h
    f = compile_domain(result.job.domain)
    feats = np.load(bench_dir / "features" / f"{case}.npy").astype(np.float64)
    after = referee(result.points, result.tets, result.faces, f, feats, h, ref)
    before = after
    if result.organized_points is not None and result.organized_points is not result.points:
        before = referee(
            result.organized_points,
            result.organized_tets,
            result.organized_faces,
            f,
            feats,
            h,
            ref,
        )
    org = rep["stages"].get("organize", {})
    return {
        "case": case,
        "h": h,
        "wall_s": wall,
        "n_vertices": rep["n_vertices"],
        "n_tets": rep["n_tets"],
        "dihedral_min_deg": rep["dihedral_min_deg"],
        "dihedral_max_deg": rep["dihedral_max_deg"],
        "n_slivers_10": rep["n_tets_min_dihedral_below_10"],
        "n_inverted_tets": rep["n_inverted_tets"],
        **after,
        "proximity_max_h": rep["proximity_max_h"],
        "volume_exact": ref["volume"],
        "before": before,
        "iterations": org.get("iterations"),
        "converged": org.get("converged"),
        "stop": org.get("stop"),
        "refined": org.get("refined_vertices"),
        "organize_s": org.get("time_s"),
        **_optimization_figures(rep),
        "peak_mb": peak_rss_mb(),
        "report": rep,
    }


# Acceptance of issue 3 (variational optimization): min and max dihedral bounds per case.
ANGLE_TARGETS = {"D6": (10.0, 160.0)}
ANGLE_DEFAULT = (18.0, 150.0)


def referee(points, tets, faces, f, feats, h: float, ref: dict) -> dict:
    """The referee figures of one mesh against the true surface and the reference data."""
    import numpy as np

    from meshing.quality import feature_recovery, surface_check, surface_distance, tet_volumes

    bverts = np.unique(faces)
    u, g = f.eval(points[bverts])
    vol = tet_volumes(points, tets)
    fr = feature_recovery(points, faces, feats, h, implicit=f)
    sd = surface_distance(points, faces, f, h)
    sc = surface_check(faces, len(points))
    volume = float(vol.sum())
    vol_err = 100.0 * (volume - ref["volume"]) / ref["volume"]
    return {
        "n_inverted_tets": int(np.count_nonzero(vol <= 0)),
        "closed_manifold": bool(sc["closed"] and sc["manifold"]),
        "boundary_euler": sc["euler"],
        "euler_expected": ref["euler"],
        "euler_ok": sc["euler"] == ref["euler"],
        "vertex_proximity_h": float((np.abs(u) / np.linalg.norm(g, axis=1)).max() / h),
        "two_sided_h": sd["two_sided_max"],
        "volume": volume,
        "volume_error_pct": vol_err,
        "volume_error_pct_abs": abs(vol_err),
        "recovered_pct": 100.0 * fr["recovered"],
        "spurious_pct": 100.0 * fr["spurious_length_share"],
        "excused_pct": 100.0 * fr["excused_length"] / max(fr["sharp_length"], 1e-300),
    }


def _optimization_figures(rep: dict) -> dict:
    """The optimizer's before/after figures from the report (None when it did not run)."""
    o = rep.get("optimization") or {}
    return {
        "optimized": rep.get("optimized"),
        "opt_min_before": o.get("dihedral_min_before_deg"),
        "opt_max_before": o.get("dihedral_max_before_deg"),
        "opt_iterations": o.get("iterations"),
        "opt_stop": o.get("stop"),
        "opt_rejected": o.get("rejected"),
        "optimize_s": o.get("time_s"),
    }


def optimization_table(rows: list[dict]) -> list[str]:
    """The section on the variational optimization (issue 3)."""
    lines = [
        "",
        "## Variational optimization (issue 3)",
        "",
        "Dihedral angles before and after the optimize stage; its wall time against the",
        "self-organization's. Targets: min >= 18 and max <= 150 degrees (D6: 10 and 160).",
        "",
        "| case | min / max before | min / max after | iterations (stop) | optimize s | "
        "organize s | angles | time |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r or r.get("opt_min_before") is None:
            lines.append(f"| {r['case']} | not optimized | | | | | | |")
            continue
        lo, hi = ANGLE_TARGETS.get(r["case"], ANGLE_DEFAULT)
        ok = r["dihedral_min_deg"] >= lo and r["dihedral_max_deg"] <= hi
        fast = (r["optimize_s"] or 0.0) <= (r["organize_s"] or 0.0)
        lines.append(
            f"| {r['case']} | {r['opt_min_before']:.1f} / {r['opt_max_before']:.1f} | "
            f"{r['dihedral_min_deg']:.1f} / {r['dihedral_max_deg']:.1f} | "
            f"{r['opt_iterations']} ({r['opt_stop']}"
            f"{', rejected: ' + r['opt_rejected'] if r.get('opt_rejected') else ''}) | "
            f"{r['optimize_s']:.1f} | {r['organize_s']:.1f} | {'pass' if ok else 'FAIL'} | "
            f"{'pass' if fast else 'FAIL'} |"
        )
    return lines


FIDELITY = [
    ("inverted tets", "n_inverted_tets", "==", 0),
    ("boundary vertices to u=0 (h)", "vertex_proximity_h", "<=", 0.05),
    ("sharp-edge recovery (%) >= before", "recovered_pct", ">=", "before"),
    ("sharp-edge recovery (%) >= 90", "recovered_pct", ">=", 90.0),
    ("volume error (%)", "volume_error_pct_abs", "<=", 0.5),
]


def acceptance_table(title: str, checks: list, rows: list[dict], before: bool = False):
    """A pass/fail table: each cell the figure and its verdict. With ``before`` the figures
    of the self-organized mesh are judged, else the final ones; a bound ``"before"`` means
    the self-organized mesh's own figure."""
    lines = [
        "",
        f"## {title}",
        "",
        "| case | " + " | ".join(c[0] for c in checks) + " |",
        "|---|" + "---|" * len(checks),
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['case']} | " + " | ".join("error" for _ in checks) + " |")
            continue
        b4 = r.get("before", r)
        row = b4 if before else r
        cells = []
        for _, k, op, b in checks:
            bound = b4.get(k) if b == "before" else b
            cells.append(f"{_fmt(row.get(k))} {_mark(row, k, op, bound)}")
        lines.append(f"| {r['case']} | " + " | ".join(cells) + " |")
    return lines


def _fmt(v) -> str:
    if isinstance(v, bool) or v is None:
        return {True: "yes", False: "no", None: "-"}[v]
    if isinstance(v, float):
        return f"{v:.3g}"
    return str(v)


def _mark(row: dict, key: str, op: str, bound) -> str:
    return "pass" if _passes(row, key, op, bound) else "**FAIL**"


def _passes(row: dict, key: str, op: str, bound) -> bool:
    v = row.get(key)
    if v is None:
        return False
    return {"==": v == bound, "<=": v <= bound, ">=": v >= bound}[op]


def write_results(rows: list[dict], out: Path) -> None:
    lines = [
        "# Benchmark results",
        "",
        f"Written by `python bench/run.py` on {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, "
        f"at commit {commit()}.",
        f"Machine: {machine()}.",
        "",
        "The final meshes (default options, so optimized). Referee: sharp-edge points",
        "of `shared/bench/features` within 0.1 h of a sharp mesh edge (faces meeting at more",
        "than 30 degrees), two-sided distance to the true surface, volume against the exact",
        "volume. Sharp mesh edges far from the true edges are spurious unless the true surface",
        "itself turns by 15 degrees or more across them (a hole a couple of h wide); those are",
        "listed as excused.",
        "",
        "| case | h | vertices | tets | wall s | peak MB | min / max dihedral | slivers < 10 | "
        "inverted | closed manifold | Euler (listed) | vertex prox. h | two-sided h | "
        "volume err % | edges recovered % | spurious % (excused) | iterations |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(
                f"| {r['case']} | | | | {r.get('wall_s', 0):.1f} | | error: "
                f"{r['error']} | | | | | | | | | | |"
            )
            continue
        lines.append(
            f"| {r['case']} | {r['h']:g} | {r['n_vertices']} | {r['n_tets']} | "
            f"{r['wall_s']:.1f} | {r['peak_mb']:.0f} | {r['dihedral_min_deg']:.1f} / "
            f"{r['dihedral_max_deg']:.1f} | {r['n_slivers_10']} | {r['n_inverted_tets']} | "
            f"{'yes' if r['closed_manifold'] else 'NO'} | {r['boundary_euler']} "
            f"({r['euler_expected']}) | {r['vertex_proximity_h']:.4f} | "
            f"{r['two_sided_h']:.3f} | {r['volume_error_pct']:+.3f} | "
            f"{r['recovered_pct']:.1f} | {r['spurious_pct']:.2f} ({r.get('excused_pct', 0):.1f}) | "
            f"{r['iterations']}"
            f" ({r.get('stop') or ('criteria' if r['converged'] else 'cap')}) |"
        )
    lines += optimization_table(rows)
    lines += acceptance_table("Acceptance of the core mesher (issue 2)", CHECKS, rows, before=True)
    lines += ["", "Figures of the self-organized mesh, before the optimize stage."]
    lines += acceptance_table("Fidelity after optimization (issue 3)", FIDELITY, rows)
    lines += [
        "",
        "Peak memory is the maximum resident set size of the process that meshed the "
        "case. Detailed reports: `bench/results.json`.",
        "",
    ]
    text = "\n".join(lines)
    if out.exists():
        # keep the sections other benchmarks own (bench/load.py, bench/reconstruct.py write
        # between their <!-- name:start --> and <!-- name:end --> markers)
        old = out.read_text()
        for m in re.finditer(r"<!-- ([\w-]+):start -->.*?<!-- \1:end -->", old, flags=re.S):
            head = "\n\n## Job service load run\n\n" if m.group(1) == "load" else "\n\n"
            text += head + m.group(0) + "\n"
    out.write_text(text)


README_START = "<!-- bench:start -->"
README_END = "<!-- bench:end -->"


def summary_table(rows: list[dict]) -> str:
    """The short table of the README."""
    lines = [
        "| case | tets | wall s | min / max dihedral | edges recovered % | volume err % | "
        "two-sided h | closed manifold, Euler |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['case']} | error: {r['error']} | | | | | | |")
            continue
        lines.append(
            f"| {r['case']} | {r['n_tets']} | {r['wall_s']:.0f} | {r['dihedral_min_deg']:.1f} / "
            f"{r['dihedral_max_deg']:.1f} | {r['recovered_pct']:.1f} | "
            f"{r['volume_error_pct']:+.2f} | {r['two_sided_h']:.3f} | "
            f"{'yes' if r['closed_manifold'] else 'NO'}, {r['boundary_euler']} |"
        )
    return "\n".join(lines)


def update_readme(rows: list[dict], readme: Path, results: Path) -> None:
    """Replace the table between the README's bench markers."""
    if not readme.exists():
        return
    text = readme.read_text()
    if README_START not in text or README_END not in text:
        return
    head, rest = text.split(README_START, 1)
    _, tail = rest.split(README_END, 1)
    when = datetime.now(UTC).strftime("%Y-%m-%d")
    body = (
        f"\n{summary_table(rows)}\n\nMeasured {when} on {machine()}; details in "
        f"`{results.relative_to(ROOT) if results.is_relative_to(ROOT) else results}`.\n"
    )
    readme.write_text(head + README_START + body + README_END + tail)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("cases", nargs="*", help="case names (default: every D*.json)")
    ap.add_argument("--bench-dir", type=Path, default=DEFAULT_BENCH)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "RESULTS.md")
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    ref = reference_table(args.bench_dir)
    if args.one:
        row = run_one(args.one, args.bench_dir, ref[args.one], seed=args.seed)
        sys.stdout.write(json.dumps(row) + "\n")
        return 0
    cases = args.cases or sorted(p.stem for p in args.bench_dir.glob("D*.json"))
    rows = []
    for case in cases:
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            [sys.executable, __file__, "--one", case, "--bench-dir", str(args.bench_dir)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        out, err = proc.communicate()
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            tail = (err.strip().splitlines() or ["unknown error"])[-1]
            rows.append({"case": case, "error": tail, "wall_s": wall})
            sys.stderr.write(f"{case}: failed: {tail}\n")
            continue
        row = json.loads(out.strip().splitlines()[-1])
        rows.append(row)
        sys.stderr.write(
            f"{case}: {row['n_tets']} tets in {row['wall_s']:.1f} s, recovered "
            f"{row['recovered_pct']:.1f} %, volume {row['volume_error_pct']:+.3f} %\n"
        )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_results(rows, args.out)
    (args.out.parent / "results.json").write_text(json.dumps(rows, indent=1))
    if args.out.resolve() == (ROOT / "bench" / "RESULTS.md").resolve() and not args.cases:
        update_readme(rows, ROOT / "README.md", args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
