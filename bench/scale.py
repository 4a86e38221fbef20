"""Scaling run (issue 6): one case meshed at h, h/1.26, h/1.59, h/2, ... down to ~10^6 tets.

Usage::

    python bench/scale.py                          # D3 from h = 0.09 until ~10^6 tets
    python bench/scale.py --case D3 --h 0.09 --steps 6 --max-size-min 25
    python bench/scale.py --h 0.3 --steps 2 --no-write   # a quick look, nothing written
    python bench/scale.py --rewrite                # rewrite the section from --json

Each size is meshed in a fresh subprocess (``--child``) through ``meshing.generate`` with the
job's default options and only ``sizing.h`` overridden (the pre-flight vertex cap is raised via
``generate``'s ``max_vertices``), so its peak memory is its own: the parent takes wall time,
CPU time and max RSS of the child from ``os.wait4`` (the child's own threads and any process it
waited for included). Sizes step by 2^(1/3) in h (about twice the tets per step). Before a size
is started its wall time is predicted from the last one (tets x2^k at the fitted exponent, at
least 1.2); a size predicted beyond ``--max-size-min`` minutes, or beyond ``--deadline``, is not
run and the table says so. The growth exponents of wall time, CPU time and peak memory against
the tetrahedron count are fitted by least squares on log-log over the sizes from ``--fit-from``
tets (50k) on.

Results: the section between ``<!-- scale:start -->`` and ``<!-- scale:end -->`` of
``bench/RESULTS.md``, raw figures (with every size's report stages) in ``bench/scale.json``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BENCH = ROOT.parent / "shared" / "bench"
DEFAULT_OUT = ROOT / "bench" / "RESULTS.md"
DEFAULT_JSON = ROOT / "bench" / "scale.json"
SECTION = "scale"

STEP = 2.0 ** (1.0 / 3.0)  # h / 1.26, h / 1.59, h / 2, ...: ~2x tets per step
MAX_VERTICES = 50_000_000  # the pre-flight cap, raised for the big sizes
MIN_EXPONENT = 1.2  # the prediction of the next size's time never assumes better growth

# acceptance of issue 6
TARGET_TETS = 1_000_000
TARGET_WALL_S = 15 * 60.0
TARGET_PEAK_MB = 8 * 1024.0
TARGET_EXPONENT = 1.2


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def sizes(h0: float, steps: int) -> list[float]:
    """h0, h0/2^(1/3), h0/2^(2/3), ... (``steps`` values, rounded to 5 digits)."""
    return [float(f"{h0 / STEP**k:.5g}") for k in range(steps)]


def fit_exponent(n: list[float], y: list[float]) -> tuple[float, float] | None:
    """Least-squares fit of log y = a + b log n; returns (b, exp(a)), None below two sizes."""
    pts = [(math.log(a), math.log(b)) for a, b in zip(n, y, strict=True) if a > 0 and b > 0]
    if len(pts) < 2 or len({p[0] for p in pts}) < 2:
        return None
    mx = sum(p[0] for p in pts) / len(pts)
    my = sum(p[1] for p in pts) / len(pts)
    sxx = sum((p[0] - mx) ** 2 for p in pts)
    sxy = sum((p[0] - mx) * (p[1] - my) for p in pts)
    b = sxy / sxx
    return b, math.exp(my - b * mx)


def fits(rows: list[dict], fit_from: int) -> dict:
    """Exponents of wall s, CPU s and peak MB against tets, over rows with >= fit_from tets."""
    ok = [r for r in rows if r.get("status") == "ok" and r["n_tets"] >= fit_from]
    out = {"from_tets": fit_from, "sizes": len(ok)}
    for key in ("wall_s", "cpu_s", "peak_mb"):
        f = fit_exponent([r["n_tets"] for r in ok], [r[key] for r in ok])
        out[key] = None if f is None else {"exponent": f[0], "coefficient": f[1]}
    return out


def predict_wall(rows: list[dict], n_next: float, fit_from: int) -> float | None:
    """Wall time of a size with ``n_next`` tets from the last measured size."""
    ok = [r for r in rows if r.get("status") == "ok"]
    if not ok:
        return None
    last = ok[-1]
    f = fits(rows, fit_from).get("wall_s")
    b = max(MIN_EXPONENT, f["exponent"] if f else MIN_EXPONENT)
    return last["wall_s"] * (n_next / last["n_tets"]) ** b


# ---------------------------------------------------------------------------------------------
# one size (child process)


def run_child(case: str, h: float, bench_dir: Path) -> dict:
    """Mesh the case at h in this process; the figures of the report."""
    from meshing import generate

    job = json.loads((bench_dir / f"{case}.json").read_text())
    job["sizing"]["h"] = h
    t0 = time.perf_counter()
    result = generate(job, max_vertices=MAX_VERTICES)
    wall = time.perf_counter() - t0
    rep = result.report
    st = rep.get("stages", {})
    org = st.get("organize", {})
    status = Path("/proc/self/status").read_text()
    hwm = next((int(x.split()[1]) for x in status.splitlines() if x.startswith("VmHWM:")), 0)
    return {
        "status": "ok",
        "case": case,
        "h": h,
        "wall_s_inner": wall,
        "n_vertices": rep["n_vertices"],
        "n_tets": rep["n_tets"],
        "dihedral_min_deg": rep["dihedral_min_deg"],
        "dihedral_max_deg": rep["dihedral_max_deg"],
        "optimized": rep.get("optimized"),
        "stages_s": {k: v.get("time_s") for k, v in st.items() if isinstance(v, dict)},
        "organize_timings_s": org.get("timings_s") or {},
        "iterations": org.get("iterations"),
        "retriangulations": org.get("retriangulations"),
        "stop": org.get("stop"),
        "vm_hwm_mb": hwm / 1024.0,
        "peak_rss_kb_per_vertex": rep.get("peak_rss_kb_per_vertex"),
    }


def spawn(case: str, h: float, bench_dir: Path, timeout_s: float) -> dict:
    """Run one size in a subprocess; wall, CPU and max RSS of the child from os.wait4."""
    with tempfile.TemporaryFile("w+") as out, tempfile.TemporaryFile("w+") as err:
        t0 = time.perf_counter()
        proc = subprocess.Popen(
            [sys.executable, __file__, "--child", case, "--h", repr(h)]
            + ["--bench-dir", str(bench_dir)],
            stdout=out,
            stderr=err,
            cwd=ROOT,
        )
        deadline = t0 + timeout_s
        while True:
            pid, status, ru = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() > deadline:
                proc.kill()
                pid, status, ru = os.wait4(proc.pid, 0)
                break
            time.sleep(0.5)
        wall = time.perf_counter() - t0
        proc.returncode = os.waitstatus_to_exitcode(status)
        fig = {
            "wall_s": wall,
            "cpu_s": ru.ru_utime + ru.ru_stime,
            "user_s": ru.ru_utime,
            "sys_s": ru.ru_stime,
            "peak_mb": ru.ru_maxrss / 1024.0,
        }
        if time.perf_counter() > deadline and proc.returncode != 0:
            return {"status": "timeout", "h": h, **fig}
        out.seek(0)
        err.seek(0)
        if proc.returncode != 0:
            tail = (err.read().strip().splitlines() or ["unknown error"])[-1]
            return {"status": "error", "h": h, "error": tail[:300], **fig}
        return {**json.loads(out.read().strip().splitlines()[-1]), **fig}


# ---------------------------------------------------------------------------------------------
# the section


def _dirty() -> list[str]:
    """Tracked files of the mesher with uncommitted changes (the run measured them)."""
    try:
        r = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "meshing"],
            capture_output=True,
            text=True,
            cwd=ROOT,
        )
        return [line[3:] for line in r.stdout.splitlines() if line.strip()]
    except OSError:
        return []


def _meta() -> dict:
    run = _load("run")
    return {
        "date": f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC",
        "commit": run.commit(),
        "dirty": _dirty(),
        "machine": run.machine(),
        "cores": os.cpu_count(),
        "load_start": None,
        "load_end": None,
    }


def _stage_cell(r: dict) -> str:
    st = {k: v for k, v in (r.get("stages_s") or {}).items() if v is not None}
    return ", ".join(f"{k} {v:.0f}" for k, v in st.items())


def _organize_cell(r: dict, top: int = 4) -> str:
    t = {k: v for k, v in (r.get("organize_timings_s") or {}).items() if k != "total" and v}
    best = sorted(t.items(), key=lambda kv: -kv[1])[:top]
    return ", ".join(f"{k} {v:.0f}" for k, v in best)


def _load_cell(r: dict) -> str:
    a, b = r.get("load_before"), r.get("load_after")
    return " / ".join("-" if x is None else f"{x:.1f}" for x in (a, b))


def dominant(r: dict) -> str:
    """The stage (and organize sub-step) that took the most time at one size."""
    st = {k: v for k, v in (r.get("stages_s") or {}).items() if v}
    if not st:
        return "-"
    name, t = max(st.items(), key=lambda kv: kv[1])
    total = sum(st.values())
    s = f"{name} ({t:.0f} s, {100 * t / total:.0f} % of the stages)"
    if name == "organize":
        sub = {k: v for k, v in (r.get("organize_timings_s") or {}).items() if k != "total" and v}
        if sub:
            k, v = max(sub.items(), key=lambda kv: kv[1])
            s += f"; within it {k} ({v:.0f} s, {100 * v / t:.0f} %)"
    return s


def table(data: dict) -> str:
    meta, rows, fit = data["meta"], data["rows"], data["fit"]
    ok = [r for r in rows if r.get("status") == "ok"]
    lines = [
        f"<!-- {SECTION}:start -->",
        "## Scaling run (issue 6)",
        "",
        f"`python bench/scale.py` ({meta['date']}, commit {meta['commit']}"
        + (f" with uncommitted changes in {', '.join(meta['dirty'])}" if meta.get("dirty") else "")
        + (
            f"; sizes re-measured with `--only` on {meta['remeasured']}, each row's commit in "
            "its last column"
            if meta.get("remeasured")
            else ""
        )
        + f"): {data['case']} "
        f"at h = {data['h0']:g} / 2^(k/3), each size in its own process through "
        "`meshing.generate` (default options, so optimized; only `sizing.h` overridden). "
        f"Machine: {meta['machine']}; the {meta['cores']} cores are shared with other agents' "
        f"runs, load average {meta['load_start']:.1f} at the start, {meta['load_end']:.1f} at "
        "the end, so wall times carry their load. Peak MB is the child's max RSS (`os.wait4`), "
        "kB / vertex that peak over the final vertices.",
        "",
        "| h | vertices | tets | wall s | CPU s | peak MB | kB / vertex | min / max dihedral | "
        "stages s | organize's largest steps s | load before / after | commit |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        if r.get("status") != "ok":
            why = r.get("reason") or r.get("error") or r.get("status")
            lines.append(f"| {r['h']:g} | | | | | | | not run: {why} | | | | |")
            continue
        per_vertex = 1024.0 * r["peak_mb"] / max(r["n_vertices"], 1)
        lines.append(
            f"| {r['h']:g} | {r['n_vertices']} | {r['n_tets']} | {r['wall_s']:.0f} | "
            f"{r['cpu_s']:.0f} | {r['peak_mb']:.0f} | {per_vertex:.1f} | "
            f"{r['dihedral_min_deg']:.1f} / "
            f"{r['dihedral_max_deg']:.1f} | {_stage_cell(r)} | {_organize_cell(r)} | "
            f"{_load_cell(r)} | {r.get('commit') or meta['commit']} |"
        )
    lines.append("")

    def ex(key: str) -> str:
        f = fit.get(key)
        return "n/a (fewer than two sizes)" if f is None else f"n^{f['exponent']:.2f}"

    elsewhere = [r for r in ok if r.get("machine", meta["machine"]) != meta["machine"]]
    if elsewhere:
        lines.append(
            "Measured on another machine than the run's: "
            + "; ".join(f"h = {r['h']:g} on {r['machine']}" for r in elsewhere)
            + ". Machines of one kind differ in speed, so the fits below mix them."
        )
        lines.append("")
    lines.append(
        f"Growth fitted by least squares on log-log over the {fit['sizes']} sizes from "
        f"{fit['from_tets'] // 1000}k tets on: wall time {ex('wall_s')}, CPU time "
        f"{ex('cpu_s')}, peak memory {ex('peak_mb')}."
    )
    if ok:
        big = max(ok, key=lambda r: r["n_tets"])
        lines.append(
            f"At the largest size ({big['n_tets']} tets) the dominant stage is {dominant(big)}."
        )
        f = fit.get("wall_s")
        if f is not None:
            t1m = f["coefficient"] * TARGET_TETS ** f["exponent"]
            m = fit.get("peak_mb")
            m1m = m["coefficient"] * TARGET_TETS ** m["exponent"] if m else float("nan")
            lines.append(
                f"Extrapolated by the fits to {TARGET_TETS:,} tets: about {t1m / 60:.0f} min "
                f"and {m1m:.0f} MB."
            )
        # the bars are judged at about a million tets (the range is 50k-1M), also
        # when the run went on to larger sizes
        near = [r for r in ok if r["n_tets"] >= 0.9 * TARGET_TETS]
        one_m = min(near, key=lambda r: abs(math.log(r["n_tets"] / TARGET_TETS)), default=None)
        verdict = []
        if one_m is not None:
            verdict.append(
                f"1M tets ({one_m['n_tets']}) in {one_m['wall_s'] / 60:.1f} min "
                f"({'met' if one_m['wall_s'] <= TARGET_WALL_S else 'NOT met'}, <= 15 min) and "
                f"{one_m['peak_mb']:.0f} MB "
                f"({'met' if one_m['peak_mb'] <= TARGET_PEAK_MB else 'NOT met'}, <= 8 GB)"
            )
        else:
            msg = f"1M tets not reached (largest measured: {big['n_tets']})"
            if f is not None:
                msg += (
                    f", by the fits ~{t1m / 60:.0f} min "
                    f"({'met' if t1m <= TARGET_WALL_S else 'NOT met'}, <= 15 min) and "
                    f"~{m1m:.0f} MB ({'met' if m1m <= TARGET_PEAK_MB else 'NOT met'}, <= 8 GB)"
                )
            verdict.append(msg)
        top = one_m["n_tets"] if one_m is not None else big["n_tets"]
        upto = fits([r for r in ok if r["n_tets"] <= top], fit["from_tets"])
        f, c = upto.get("wall_s"), upto.get("cpu_s")
        if f is not None:
            small = min((r["n_tets"] for r in ok if r["n_tets"] >= fit["from_tets"]), default=0)
            verdict.append(
                f"time growth over {small // 1000}k-{top // 1000}k tets ({upto['sizes']} sizes) "
                f"n^{f['exponent']:.2f} wall, n^{c['exponent']:.2f} CPU "
                f"({'met' if f['exponent'] <= TARGET_EXPONENT + 0.05 else 'NOT met'}, "
                "about n^1.2 or better)"
            )
        lines.append("Acceptance (issue 6): " + "; ".join(verdict) + ".")
    if meta.get("note"):
        lines += ["", meta["note"]]
    lines += [
        "",
        "Raw figures and every size's stages: `bench/scale.json`.",
        f"<!-- {SECTION}:end -->",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", default="D3")
    ap.add_argument("--h", type=float, default=0.09, help="the first (coarsest) size")
    ap.add_argument("--steps", type=int, default=14, help="at most this many sizes")
    ap.add_argument("--max-tets", type=int, default=1_100_000, help="stop past this many tets")
    ap.add_argument(
        "--max-size-min",
        type=float,
        default=25.0,
        help="skip a size predicted to take longer (minutes)",
    )
    ap.add_argument("--deadline", help="UTC HH:MM: no size predicted to end after it")
    ap.add_argument("--fit-from", type=int, default=40_000, help="fit over sizes from n tets")
    ap.add_argument("--bench-dir", type=Path, default=DEFAULT_BENCH)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON)
    ap.add_argument("--no-write", action="store_true", help="print, write nothing")
    ap.add_argument("--rewrite", action="store_true", help="rewrite the section from --json")
    ap.add_argument(
        "--only",
        type=float,
        nargs="+",
        metavar="H",
        help="re-measure these sizes of --json's run (rows of other sizes kept)",
    )
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    log = lambda s: print(s, file=sys.stderr, flush=True)
    if args.child:
        row = run_child(args.child, args.h, args.bench_dir)
        sys.stdout.write(json.dumps(row, default=float) + "\n")
        return 0
    write_section = _load("compare").write_section
    if args.rewrite:
        data = json.loads(args.json.read_text())
        data["fit"] = fits(data["rows"], data["fit"]["from_tets"])
        write_section(args.out, SECTION, table(data))
        return 0

    end_by = None
    if args.deadline:
        now = datetime.now(UTC)
        hh, mm = (int(x) for x in args.deadline.split(":"))
        end_by = now.replace(hour=hh, minute=mm, second=0, microsecond=0).timestamp()
    meta = _meta()
    meta["load_start"] = os.getloadavg()[0]
    rows: list[dict] = []
    stop_reason = None

    def snapshot() -> dict:
        meta["load_end"] = os.getloadavg()[0]
        return {
            "case": args.case,
            "h0": args.h,
            "meta": meta,
            "rows": rows,
            "fit": fits(rows, args.fit_from),
        }

    def save(data: dict) -> None:
        args.json.write_text(json.dumps(data, indent=1, default=float))
        write_section(args.out, SECTION, table(data))

    old = json.loads(args.json.read_text()) if args.only and args.json.exists() else None
    if old is not None:  # re-measure some sizes of the last run, keep the others
        rows = old["rows"]
        meta = {**old["meta"], "remeasured": f"{meta['date']} at {meta['commit']}"}
        args.h, args.case = old["h0"], old["case"]
    for h in args.only or sizes(args.h, args.steps):
        ok = [r for r in rows if r.get("status") == "ok"]
        if ok and ok[-1]["n_tets"] >= args.max_tets and not args.only:
            break
        n_next = ok[-1]["n_tets"] * (ok[-1]["h"] / h) ** 3 if ok else None
        if stop_reason:
            if n_next and n_next > args.max_tets:
                break
            rows.append({"status": "skipped", "h": h, "reason": stop_reason})
            continue
        if args.only:
            n_next = None  # a re-measurement is not predicted
        pred = predict_wall(rows, n_next, args.fit_from) if n_next else None
        if pred is not None and pred > 60 * args.max_size_min:
            stop_reason = (
                f"predicted {pred / 60:.0f} min for ~{n_next / 1000:.0f}k tets "
                f"> {args.max_size_min:g} min"
            )
        elif pred is not None and end_by is not None and time.time() + pred > end_by:
            stop_reason = (
                f"predicted {pred / 60:.0f} min for ~{n_next / 1000:.0f}k tets, past the "
                f"session's deadline {args.deadline} UTC"
            )
        if stop_reason:
            log(f"h={h:g}: not run ({stop_reason})")
            rows.append({"status": "skipped", "h": h, "reason": stop_reason})
            continue
        log(f"h={h:g}: meshing (predicted {pred or 0:.0f} s, load {os.getloadavg()[0]:.1f})")
        timeout = 60 * args.max_size_min * 1.6
        if end_by is not None:
            timeout = min(timeout, max(60.0, end_by - time.time()))
        load_before = os.getloadavg()[0]
        r = spawn(args.case, h, args.bench_dir, timeout)
        run = _load("run")
        r.update(load_before=load_before, load_after=os.getloadavg()[0], commit=run.commit())
        r["machine"] = run.machine()
        r["date"] = f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC"
        rows = [x for x in rows if x["h"] != h] + [r]
        rows.sort(key=lambda x: -x["h"])
        if r.get("status") == "ok":
            log(
                f"  {r['n_vertices']} vertices, {r['n_tets']} tets, {r['wall_s']:.0f} s wall, "
                f"{r['cpu_s']:.0f} s CPU, {r['peak_mb']:.0f} MB; {_stage_cell(r)}"
            )
        else:
            log(f"  {r['status']}: {r.get('error', '')}")
            stop_reason = f"the size before ended with {r['status']}"
        if not args.no_write:  # keep what we have after every size
            save(snapshot())
    data = snapshot()
    print(table(data))
    if not args.no_write:
        save(data)
        log(f"wrote {args.out} and {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
