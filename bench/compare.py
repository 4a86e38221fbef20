"""Comparison benchmark (issue 6): meshgen against CGAL Mesh_3 (pygalmesh) and Gmsh (OpenCASCADE).

Usage::

    python bench/compare.py                         # D1..D7, every installed tool, 3 repeats
    python bench/compare.py --cases D2 --repeats 1  # a quick run
    python bench/compare.py --tools meshgen,cgal    # some tools only
    python bench/compare.py --delaunay              # the Delaunay backends section only

Each run of each tool is a fresh subprocess (``--child``), so its peak memory (max RSS) and its
CPU time are its own. The tools of one case run back to back, repeat after repeat, so they see
a similar machine load. Every mesh is judged by meshgen's own referee (``bench/run.py``'s
``referee``: ``meshing.quality.feature_recovery`` against the bench's feature-curve points,
two-sided surface distance, volume) and ``meshing.quality.dihedral_angles``, on the tets each
tool returns (boundary faces recomputed from the tets the same way for all).

- meshgen: ``meshing.generate`` on the case's job (default options, so optimized).
- CGAL Mesh_3 through pygalmesh: the implicit function is meshgen's compiled domain
  (``meshing.compile.compile_domain``) called on one point at a time from a
  ``pygalmesh.DomainBase`` subclass; pygalmesh's defaults (perturb and exude on, no Lloyd/ODT,
  no facet criteria, no feature protection: an implicit domain has no feature curves), seed 0,
  with only ``max_cell_circumradius = s`` (``--cgal-criteria example`` uses the criteria of
  CGAL's implicit-domain example instead: facet angle 30, facet size s, facet distance s/4,
  radius-edge ratio 2, cell size s). The scale s is calibrated per case so the tetrahedron
  count is within 25 % of meshgen's (the calibration run that lands counts as the first
  repeat). The time spent in the Python callback is measured and reported, so CGAL's own time
  can be told apart from the callback's.
- Gmsh: the CSG tree rebuilt with OpenCASCADE Booleans (boxes, spheres, cylinders, cones, tori,
  ellipsoids as dilated spheres, translations, rotations, scalings; twists and data nodes are
  not expressible: n/a), ``Mesh.MeshSizeMax`` = s calibrated like CGAL's, Gmsh's default 3-D
  Delaunay with its default optimizer plus the Netgen optimizer (``Mesh.OptimizeNetgen``).

Results: the section between ``<!-- compare:start -->`` and ``<!-- compare:end -->`` of
``bench/RESULTS.md`` (``bench/run.py`` keeps it), raw figures in ``bench/compare.json``. The
Delaunay section (``--delaunay``) is kept between ``<!-- compare-delaunay:start -->`` and
``<!-- compare-delaunay:end -->``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import re
import resource
import statistics
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BENCH = ROOT.parent / "shared" / "bench"
DEFAULT_OUT = ROOT / "bench" / "RESULTS.md"
DEFAULT_JSON = ROOT / "bench" / "compare.json"
CACHE = ROOT / "bench" / "out" / "compare-cache"  # meshgen vertices for --delaunay (ignored)

TOOLS = ("meshgen", "cgal", "gmsh")
TOOL_NAMES = {"meshgen": "meshgen", "cgal": "CGAL Mesh_3 (pygalmesh)", "gmsh": "Gmsh (OCC)"}
TOOL_MODULES = {"meshgen": "meshing", "cgal": "pygalmesh", "gmsh": "gmsh"}

SECTION = "compare"
DELAUNAY_SECTION = "compare-delaunay"

TET_TOL = 0.25  # acceptance: tetrahedron counts within 25 % of meshgen's
CAL_TOL = 0.10  # calibration aims closer, so the count stays inside 25 %
CAL_MAX = 6  # at most this many calibration runs per tool and case
CHILD_TIMEOUT = 3600.0

# First guesses of the size parameter s as a multiple of the case's h (CGAL: cell size and
# facet size; Gmsh: MeshSizeMax); the calibration corrects them with n ~ s^-3. A previous
# compare.json's calibrated sizes are preferred when present.
S_GUESS = {"cgal": 0.78, "gmsh": 0.8}


class NotExpressible(Exception):
    """The case cannot be written with the tool's geometry kernel."""


# ---------------------------------------------------------------------------------------------
# machine, helpers


def _load_run():
    """bench/run.py as a module (its referee, reference table and machine string)."""
    spec = importlib.util.spec_from_file_location("bench_run", ROOT / "bench" / "run.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def machine() -> dict:
    run = _load_run()
    cpu, cores, mem = "", os.cpu_count(), None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
        mem = int(Path("/proc/meminfo").read_text().split()[1]) / 2**20
    except (OSError, ValueError, IndexError):
        pass
    return {"cpu": cpu, "cores": cores, "memory_gib": mem, "summary": run.machine()}


def tool_versions() -> dict[str, str | None]:
    out = {}
    for tool in TOOL_MODULES:
        try:
            if tool == "meshgen":
                from importlib.metadata import version

                out[tool] = version("meshgen")
            elif tool == "cgal":
                import pygalmesh

                out[tool] = f"pygalmesh {pygalmesh.__version__}"
            else:
                import gmsh

                out[tool] = f"gmsh {gmsh.__version__}"
        except Exception:  # noqa: BLE001 - any import failure means "not installed"
            out[tool] = None
    return out


def installed(tool: str) -> bool:
    return importlib.util.find_spec(TOOL_MODULES[tool]) is not None


def _rss_mb() -> float:
    """Current resident set size of this process in MB (from /proc)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


# ---------------------------------------------------------------------------------------------
# the tools (each called in a child process)


def mesh_meshgen(job: dict, size: float | None):
    """meshgen's default pipeline; returns points, tets and extra figures."""
    import meshing.delaunay as mdel
    from meshing import generate

    # count the Delaunay calls and their time (a wrapper, same numerics)
    orig = mdel.delaunay
    stat = {"calls": 0, "time_s": 0.0, "points": 0}

    def timed(points, *a, **k):
        t0 = time.perf_counter()
        try:
            return orig(points, *a, **k)
        finally:
            stat["calls"] += 1
            stat["time_s"] += time.perf_counter() - t0
            stat["points"] = max(stat["points"], len(points))

    for mod in list(sys.modules.values()):
        if getattr(mod, "__name__", "").startswith("meshing") and (
            getattr(mod, "delaunay", None) is orig
        ):
            mod.delaunay = timed
    try:
        result = generate(job)
    finally:
        for mod in list(sys.modules.values()):
            if getattr(mod, "delaunay", None) is timed:
                mod.delaunay = orig
    stages = {k: v.get("time_s") for k, v in result.report.get("stages", {}).items()}
    extra = {"stages_s": stages, "delaunay": stat}
    return result.points, result.tets, extra


CGAL_CRITERIA = os.environ.get("MESHGEN_COMPARE_CGAL", "defaults")
"""``defaults``: pygalmesh's defaults, only ``max_cell_circumradius = s``; ``example``: the
criteria of CGAL's implicit-domain example scaled by s (facet angle 30, facet size s, facet
distance s/4, radius-edge 2, cell size s). Set by ``--cgal-criteria`` (passed to children)."""


def cgal_criteria(size: float) -> dict:
    if CGAL_CRITERIA == "example":
        return {
            "min_facet_angle": 30.0,
            "max_radius_surface_delaunay_ball": size,
            "max_facet_distance": 0.25 * size,
            "max_circumradius_edge_ratio": 2.0,
            "max_cell_circumradius": size,
        }
    return {"max_cell_circumradius": size}


def mesh_cgal(job: dict, size: float):
    """CGAL Mesh_3 on meshgen's implicit function as a per-point Python callback."""
    import numpy as np
    import pygalmesh

    from meshing.compile import compile_domain
    from meshing.spec import MeshJob

    f = compile_domain(MeshJob.model_validate(job).domain)
    lo, hi = f.bounds()
    r2 = float(np.max(np.sum(np.maximum(np.abs(lo), np.abs(hi)) ** 2))) * 1.1**2

    class Domain(pygalmesh.DomainBase):
        def __init__(self):
            super().__init__()
            self.buf = np.zeros((1, 3))
            self.calls = 0
            self.time_s = 0.0

        def eval(self, x):
            t0 = time.perf_counter()
            self.buf[0] = x
            v = float(f(self.buf)[0])
            self.time_s += time.perf_counter() - t0
            self.calls += 1
            return v

        def get_bounding_sphere_squared_radius(self):
            return r2

    d = Domain()
    mesh = pygalmesh.generate_mesh(d, **cgal_criteria(size), verbose=False, seed=0)
    tets = np.asarray(mesh.cells_dict["tetra"], dtype=np.int64)
    extra = {"callback_calls": d.calls, "callback_s": d.time_s}
    return np.asarray(mesh.points, dtype=np.float64), tets, extra


def _occ_build(node: dict, occ) -> list[tuple[int, int]]:
    """The OpenCASCADE solids of one spec node (dim tags), or NotExpressible."""
    import numpy as np

    t = node["type"]
    if t == "box":
        c, s = np.asarray(node["center"], float), np.asarray(node["size"], float)
        lo = c - s / 2
        return [(3, occ.addBox(*lo, *s))]
    if t == "sphere":
        return [(3, occ.addSphere(*node["center"], node["radius"]))]
    if t == "ellipsoid":
        c = node["center"]
        tag = occ.addSphere(*c, 1.0)
        occ.dilate([(3, tag)], *c, *node["radii"])
        return [(3, tag)]
    if t == "cylinder":
        c, a = np.asarray(node["center"], float), np.asarray(node["axis"], float)
        a = a / np.linalg.norm(a) * node["height"]
        return [(3, occ.addCylinder(*(c - a / 2), *a, node["radius"]))]
    if t == "cone":
        b, a = np.asarray(node["base"], float), np.asarray(node["axis"], float)
        a = a / np.linalg.norm(a) * node["height"]
        return [(3, occ.addCone(*b, *a, node["radius"], 0.0))]
    if t == "torus":
        a = np.asarray(node["axis"], float)
        a = list(a / np.linalg.norm(a))
        return [(3, occ.addTorus(*node["center"], node["major"], node["minor"], zAxis=a))]
    if t in ("union", "intersection", "difference"):
        parts = [_occ_build(ch, occ) for ch in node["children"]]
        out = parts[0]
        for p in parts[1:]:
            if t == "union":
                out, _ = occ.fuse(out, p)
            elif t == "intersection":
                out, _ = occ.intersect(out, p)
            else:
                out, _ = occ.cut(out, p)
        return out
    if t == "translate":
        out = _occ_build(node["child"], occ)
        occ.translate(out, *node["offset"])
        return out
    if t == "rotate":
        out = _occ_build(node["child"], occ)
        c = node.get("center") or [0.0, 0.0, 0.0]
        occ.rotate(out, *c, *node["axis"], np.radians(node["angle"]))
        return out
    if t == "scale":
        out = _occ_build(node["child"], occ)
        k = node["factor"]
        occ.dilate(out, 0.0, 0.0, 0.0, k, k, k)
        return out
    raise NotExpressible(f"{t} has no OpenCASCADE equivalent")


def gmsh_expressible(node: dict) -> bool:
    """Whether every node of the tree has an OpenCASCADE equivalent."""
    if node["type"] not in {
        "box", "sphere", "ellipsoid", "cylinder", "cone", "torus", "union", "intersection",
        "difference", "translate", "rotate", "scale",
    }:  # fmt: skip
        return False
    kids = node.get("children") or ([node["child"]] if "child" in node else [])
    return all(gmsh_expressible(k) for k in kids)


def mesh_gmsh(job: dict, size: float):
    """Gmsh on the exact CAD model (OpenCASCADE Booleans)."""
    import gmsh
    import numpy as np

    if not gmsh_expressible(job["domain"]):
        raise NotExpressible("twist or data node")
    gmsh.initialize(["-noenv"], readConfigFiles=False)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("case")
        _occ_build(job["domain"], gmsh.model.occ)
        gmsh.model.occ.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMax", size)
        gmsh.option.setNumber("Mesh.MeshSizeMin", 0.0)
        gmsh.option.setNumber("Mesh.OptimizeNetgen", 1)
        gmsh.model.mesh.generate(3)
        tags, coords, _ = gmsh.model.mesh.getNodes()
        etypes, _, enodes = gmsh.model.mesh.getElements(3)
        tets = np.concatenate(
            [
                np.asarray(n, dtype=np.int64).reshape(-1, 4)
                for e, n in zip(etypes, enodes, strict=True)
                if e == 4
            ]
        )
    finally:
        gmsh.finalize()
    tags = np.asarray(tags, dtype=np.int64)
    idx = np.full(tags.max() + 1, -1, dtype=np.int64)
    idx[tags] = np.arange(len(tags))
    return np.asarray(coords, dtype=np.float64).reshape(-1, 3), idx[tets], {}


MESHERS = {"meshgen": mesh_meshgen, "cgal": mesh_cgal, "gmsh": mesh_gmsh}


def _compact(points, tets):
    """Drop vertices no tet uses; orient every tet positively."""
    import numpy as np

    from meshing.delaunay import signed_volumes6

    used = np.unique(tets)
    remap = np.full(len(points), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    points = np.ascontiguousarray(points[used])
    tets = remap[tets]
    neg = signed_volumes6(points, tets) < 0
    tets[neg] = tets[neg][:, [1, 0, 2, 3]]
    return points, tets


def run_child(
    tool: str, case: str, size: float | None, bench_dir: Path, save: Path | None = None
) -> dict:
    """Mesh one case with one tool in this process; time, peak memory and the referee."""
    import numpy as np

    from meshing.compile import compile_domain
    from meshing.quality import boundary_faces, dihedral_angles
    from meshing.spec import MeshJob

    job = json.loads((bench_dir / f"{case}.json").read_text())
    # import the tool before the clock starts (all tools alike)
    __import__(TOOL_MODULES[tool])
    rss0 = _rss_mb()
    c0, t0 = _cpu_s(), time.perf_counter()
    try:
        points, tets, extra = MESHERS[tool](job, size)
    except NotExpressible as e:
        return {"tool": tool, "case": case, "status": "n/a", "reason": str(e)}
    wall = time.perf_counter() - t0
    cpu = _cpu_s() - c0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    points, tets = _compact(points, tets)
    if save is not None:
        np.save(save, points)

    run = _load_run()
    ref = run.reference_table(bench_dir)[case]
    h = float(job["sizing"]["h"])
    f = compile_domain(MeshJob.model_validate(job).domain)
    feats = np.load(bench_dir / "features" / f"{case}.npy").astype(np.float64)
    faces, _ = boundary_faces(tets)
    figures = run.referee(points, tets, faces, f, feats, h, ref)
    dih = dihedral_angles(points, tets)
    mins = dih.min(axis=1)
    return {
        "tool": tool,
        "case": case,
        "status": "ok",
        "size": size,
        "h": h,
        "wall_s": wall,
        "cpu_s": cpu,
        "peak_mb": peak,
        "rss_before_mb": rss0,
        "n_vertices": len(points),
        "n_tets": len(tets),
        "dihedral_min_deg": float(dih.min()),
        "dihedral_max_deg": float(dih.max()),
        "n_slivers_10": int(np.count_nonzero(mins < 10.0)),
        **figures,
        **extra,
    }


def spawn(tool: str, case: str, size: float | None, bench_dir: Path, save: Path | None = None):
    """One tool on one case in a fresh subprocess; its result dict."""
    cmd = [sys.executable, __file__, "--child", tool, case, "--bench-dir", str(bench_dir)]
    env = dict(os.environ, MESHGEN_COMPARE_CGAL=CGAL_CRITERIA)
    if size is not None:
        cmd += ["--size", repr(size)]
    if save is not None:
        cmd += ["--save", str(save)]
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(
            cmd,
            capture_output=True,
            text=True,
            cwd=ROOT,
            env=env,
            timeout=CHILD_TIMEOUT,
            check=False,
        )
    except subprocess.TimeoutExpired:
        return {"tool": tool, "case": case, "status": "error", "reason": "timeout"}
    if proc.returncode != 0:
        tail = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
        return {"tool": tool, "case": case, "status": "error", "reason": tail[-200:]}
    row = json.loads(proc.stdout.strip().splitlines()[-1])
    row["process_s"] = time.perf_counter() - t0
    return row


# ---------------------------------------------------------------------------------------------
# orchestration


def calibrate(tool, case, target, s0, bench_dir, log):
    """Runs with s scaled by (n / target)^(1/3) until n is within CAL_TOL of target.

    returns : (size, the last run at that size); the run counts as the first repeat
    """
    s = s0
    for k in range(CAL_MAX):
        row = spawn(tool, case, s, bench_dir)
        if row["status"] != "ok":
            return s, row
        n = row["n_tets"]
        log(
            f"  {tool} {case}: s = {s:.4g} -> {n} tets ({n / target - 1:+.0%}), "
            f"{row['wall_s']:.1f} s"
        )
        if abs(n / target - 1) <= CAL_TOL or k == CAL_MAX - 1:
            return s, row
        s *= (n / target) ** (1.0 / 3.0)
    raise AssertionError("unreachable")


def summarize(runs: list[dict]) -> dict:
    """Median wall, CPU time and peak memory over the repeats; the other figures of the run
    with the median wall time (the meshes of repeats are the same for fixed seeds)."""
    ok = [r for r in runs if r.get("status") == "ok"]
    if not ok:
        return dict(runs[-1]) if runs else {"status": "not run"}
    ok.sort(key=lambda r: r["wall_s"])
    mid = dict(ok[(len(ok) - 1) // 2])
    for k in ("wall_s", "cpu_s", "peak_mb", "callback_s"):
        vals = [r[k] for r in ok if r.get(k) is not None]
        if vals:
            mid[k] = statistics.median(vals)
    mid["repeats"] = len(ok)
    mid["wall_all_s"] = [r["wall_s"] for r in ok]
    return mid


def compare_case(case, tools, repeats, bench_dir, sizes, log):
    """All repeats of all tools on one case, back to back."""
    runs: dict[str, list[dict]] = {t: [] for t in tools}
    job = json.loads((bench_dir / f"{case}.json").read_text())
    h = float(job["sizing"]["h"])
    for tool in tools:
        if not installed(tool):
            runs[tool].append({"tool": tool, "case": case, "status": "not installed"})
        elif tool == "gmsh" and not gmsh_expressible(job["domain"]):
            runs[tool].append({"tool": tool, "case": case, "status": "n/a", "reason": "twist"})
    active = [t for t in tools if not runs[t]]
    target = None
    if "meshgen" in active:
        CACHE.mkdir(parents=True, exist_ok=True)
        row = spawn("meshgen", case, None, bench_dir, save=CACHE / f"{case}_points.npy")
        runs["meshgen"].append(row)
        if row["status"] == "ok":
            target = row["n_tets"]
            log(f"  meshgen {case}: {target} tets {row['wall_s']:.1f} s")
    for tool in active:
        if tool == "meshgen":
            continue
        s0 = sizes.get(tool, {}).get(case) or S_GUESS[tool] * h
        if target is None:
            sizes.setdefault(tool, {})[case] = s0
            runs[tool].append(spawn(tool, case, s0, bench_dir))
            continue
        s, row = calibrate(tool, case, target, s0, bench_dir, log)
        sizes.setdefault(tool, {})[case] = s
        runs[tool].append(row)
    for _ in range(1, repeats):
        for tool in active:
            if runs[tool][-1]["status"] != "ok":
                continue  # no repeats of a failure
            runs[tool].append(spawn(tool, case, sizes.get(tool, {}).get(case), bench_dir))
            r = runs[tool][-1]
            if r["status"] == "ok":
                log(f"  {tool} {case}: {r['n_tets']} tets {r['wall_s']:.1f} s")
    return {tool: {"summary": summarize(rs), "runs": rs} for tool, rs in runs.items()}


# ---------------------------------------------------------------------------------------------
# the report


def _cell(r: dict | None, key: str, fmt: str) -> str:
    if not r or r.get(key) is None:
        return "-"
    return format(r[key], fmt)


def comparison_table(results: dict, meta: dict) -> str:
    """The marked RESULTS.md section (between the compare markers) as text."""
    rep = meta.get("repeats")
    crit = meta.get("cgal_criteria") or {}
    sizes = "; ".join(
        f"{TOOL_NAMES[t]} " + ", ".join(f"{c} {v:.4g}" for c, v in per.items())
        for t, per in (meta.get("sizes") or {}).items()
    )
    versions = ", ".join(
        f"{TOOL_NAMES[t]}: {v or 'not installed'}" for t, v in meta["versions"].items()
    )
    lines = [
        f"<!-- {SECTION}:start -->",
        "## Comparison with CGAL Mesh_3 and Gmsh (issue 6)",
        "",
        f"Written by `python bench/compare.py` on {meta['date']}, at commit {meta['commit']}. "
        f"Machine: {meta['machine']['summary']}.",
        f"Tools: {versions}.",
        f"Median of {rep} run{'s' if rep != 1 else ''} per tool and case (each a fresh process). "
        + meta.get("note", ""),
        "",
        "Every mesh judged alike by meshgen's referee: min / max dihedral angle "
        "(`meshing.quality.dihedral_angles`), sharp-edge recovery (share of the bench's "
        "feature-curve points within 0.1 h of a sharp mesh edge, `feature_recovery`), volume "
        "error, two-sided surface distance in h. Wall time = the meshing call only (imports and "
        "referee excluded); CPU = user + system of the process over that call; peak MB = max "
        "RSS of the process (Python, numpy and the tool's imports included). CGAL's callback "
        "column is the time spent in the Python callback (meshgen's compiled implicit, one "
        "point per call); `CGAL net` = CGAL wall minus that. Ratio = meshgen wall / CGAL wall "
        "(acceptance of issue 6: <= 1.0 at a tet count within 25 %).",
        "",
        f"CGAL criteria ({crit.get('mode', '?')}, s calibrated per case): "
        f"`{crit.get('of_s')}` times s; sizes s: {sizes}.",
        "",
        "| case | tool | tets | vs meshgen | wall s | CPU s | peak MB | min / max dihedral | "
        "slivers < 10 | recovered % | spurious % | volume err % | two-sided h | closed, Euler |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    ratios = []
    for case, per_tool in results.items():
        base = per_tool.get("meshgen", {}).get("summary")
        for tool, res in per_tool.items():
            r = res["summary"]
            name = TOOL_NAMES[tool]
            if r.get("status") != "ok":
                why = r.get("status", "?")
                if r.get("reason") and why != "not installed":
                    why += f" ({r['reason']})"
                lines.append(f"| {case} | {name} | {why} |" + " |" * 11)
                continue
            vs = "-"
            if base and base.get("status") == "ok" and tool != "meshgen":
                vs = f"{r['n_tets'] / base['n_tets'] - 1:+.0%}"
            lines.append(
                f"| {case} | {name} | {r['n_tets']} | {vs} | {r['wall_s']:.1f} | "
                f"{_cell(r, 'cpu_s', '.1f')} | {r['peak_mb']:.0f} | "
                f"{r['dihedral_min_deg']:.1f} / {r['dihedral_max_deg']:.1f} | "
                f"{r['n_slivers_10']} | {r['recovered_pct']:.1f} | {r['spurious_pct']:.2f} | "
                f"{r['volume_error_pct']:+.3f} | {r['two_sided_h']:.3f} | "
                f"{'yes' if r['closed_manifold'] else 'NO'}, {r['boundary_euler']} "
                f"({r['euler_expected']}) |"
            )
        cg = per_tool.get("cgal", {}).get("summary")
        if base and cg and base.get("status") == "ok" and cg.get("status") == "ok":
            dn = cg["n_tets"] / base["n_tets"] - 1
            ratios.append((case, base["wall_s"] / cg["wall_s"], cg, dn, base["wall_s"]))
    lines += [
        "",
        "| case | meshgen / CGAL wall | meshgen / CGAL CPU | CGAL tets vs meshgen | "
        "CGAL callback s (calls) | meshgen / CGAL net of callback | "
        "verdict (<= 1.0, within 25 %) |",
        "|---|---|---|---|---|---|---|",
    ]
    for case, ratio, cg, dn, mg in ratios:
        net = cg["wall_s"] - cg.get("callback_s", 0.0)
        ok = ratio <= 1.0 and abs(dn) <= TET_TOL
        mcpu = results[case]["meshgen"]["summary"].get("cpu_s")
        cpu = f"{mcpu / cg['cpu_s']:.2f}" if mcpu and cg.get("cpu_s") else "-"
        lines.append(
            f"| {case} | {ratio:.2f} | {cpu} | {dn:+.0%} | {cg.get('callback_s', 0):.1f} "
            f"({cg.get('callback_calls', 0)}) | {mg / net if net > 0 else float('inf'):.2f} | "
            f"{'pass' if ok else '**FAIL**'} |"
        )
    if not ratios:
        lines.append("| - | CGAL not run | | | | | |")
    stages = []
    for case, per_tool in results.items():
        m = per_tool.get("meshgen", {}).get("summary") or {}
        if m.get("status") == "ok" and m.get("stages_s"):
            st, dl = m["stages_s"], m.get("delaunay") or {}
            stages.append(
                f"| {case} | {m['wall_s']:.1f} | "
                + " | ".join(_fmt_s(st.get(k)) for k in ("seed", "organize", "optimize", "report"))
                + f" | {dl.get('calls', '-')} | {_fmt_s(dl.get('time_s'))} |"
            )
    if stages:
        lines += [
            "",
            "meshgen's stages (seconds, from its report) and its Delaunay calls "
            "(`meshing.delaunay.delaunay`, timed by a wrapper):",
            "",
            "| case | wall s | seed | organize | optimize | report | Delaunay calls | Delaunay s |",
            "|---|---|---|---|---|---|---|---|",
            *stages,
        ]
    lines += ["", "Raw figures: `bench/compare.json`.", f"<!-- {SECTION}:end -->"]
    return "\n".join(lines)


def _fmt_s(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def write_section(out: Path, name: str, block: str) -> None:
    """Replace the ``name`` section of ``out`` (markers included in ``block``), or append it."""
    text = out.read_text() if out.exists() else "# Benchmark results\n"
    pat = re.compile(rf"<!-- {re.escape(name)}:start -->.*?<!-- {re.escape(name)}:end -->", re.S)
    if pat.search(text):
        text = pat.sub(lambda _: block, text, count=1)
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    out.write_text(text)


def _meta(repeats: int) -> dict:
    return {
        "date": f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC",
        "commit": _load_run().commit(),
        "machine": machine(),
        "versions": tool_versions(),
        "repeats": repeats,
    }


# ---------------------------------------------------------------------------------------------
# Delaunay backends


def _backends():
    """name -> (available, function points -> (m, 4) int64 tets); same output for all."""
    import numpy as np

    def qhull(p):
        from meshing.delaunay import delaunay

        return delaunay(p)

    def gmsh_tet(p):
        import gmsh

        tets, _ = gmsh.algorithm.tetrahedralize(p.ravel())
        return np.asarray(tets, dtype=np.int64).reshape(-1, 4) - 1

    def cgal_tet(p):
        return _cgal_delaunay(p)[0]

    out = {"scipy Qhull (meshgen's `delaunay`)": (True, qhull)}
    out["Gmsh `algorithm.tetrahedralize`"] = (installed("gmsh"), gmsh_tet)
    out["CGAL bindings (`cgal` wheel, SWIG)"] = (
        importlib.util.find_spec("CGAL") is not None,
        cgal_tet,
    )
    return out


def _cgal_delaunay(p):
    """CGAL's Delaunay_triangulation_3 from the SWIG wheel: insert, then read the cells back
    through its own file writer (far faster than iterating cells in Python)."""
    import tempfile

    import numpy as np
    from CGAL.CGAL_Kernel import Point_3
    from CGAL.CGAL_Triangulation_3 import Delaunay_triangulation_3

    t0 = time.perf_counter()
    tri = Delaunay_triangulation_3()
    tri.insert([Point_3(*x) for x in p.tolist()])
    t_insert = time.perf_counter() - t0
    # vertex order of the writer = the vertex iterator's; map it to input indices exactly
    where = {tuple(x): i for i, x in enumerate(p.tolist())}
    order = np.fromiter(
        (where[(q.x(), q.y(), q.z())] for q in (v.point() for v in tri.finite_vertices())),
        dtype=np.int64,
        count=tri.number_of_vertices(),
    )
    with tempfile.NamedTemporaryFile(suffix=".tri") as fh:
        tri.write_to_file(fh.name)
        lines = Path(fh.name).read_text().split("\n")
    n = int(lines[1])
    m = int(lines[2 + n])
    cells = np.loadtxt(lines[3 + n : 3 + n + m], dtype=np.int64).reshape(-1, 4)
    cells = cells[np.all(cells > 0, axis=1)] - 1  # 0 is the infinite vertex
    tets = order[cells]
    from meshing.delaunay import signed_volumes6

    neg = signed_volumes6(p, tets) < 0
    tets[neg] = tets[neg][:, [1, 0, 2, 3]]
    return tets, t_insert


def delaunay_point_sets(bench_dir: Path, log) -> dict:
    """meshgen's typical point sets: D3's final mesh vertices, and jittered BCC lattices
    inside D3 (what the seed of the self-organization places) of about 5k, 20k and 50k."""
    import numpy as np

    from meshing.compile import compile_domain
    from meshing.spec import MeshJob

    sets = {}
    cached = CACHE / "D3_points.npy"
    if not cached.exists():
        log("  meshing D3 once for its vertices ...")
        CACHE.mkdir(parents=True, exist_ok=True)
        row = spawn("meshgen", "D3", None, bench_dir, save=cached)
        if row["status"] != "ok":
            log(f"  D3 failed: {row.get('reason')}")
    if cached.exists():
        sets["D3 mesh vertices"] = np.load(cached)
    job = MeshJob.model_validate(json.loads((bench_dir / "D3.json").read_text()))
    f = compile_domain(job.domain)
    rng = np.random.default_rng(0)
    for want in (5_000, 20_000, 50_000):
        # BCC: 2 points per cell a^3; D3's volume 4.16 plus a boundary layer
        a = (2 * 4.6 / want) ** (1 / 3)
        g = np.arange(-1.0 - a, 1.0 + a, a)
        cube = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 3)
        pts = np.concatenate([cube, cube + a / 2]) + rng.random(3) * a
        pts = pts[f(pts) < 0.25 * a]
        pts = pts + rng.normal(scale=0.05 * a, size=pts.shape)
        sets[f"jittered BCC in D3, a = {a:.3f}"] = pts
    return sets


def delaunay_bench(bench_dir: Path, repeats: int, log) -> list[dict]:
    import numpy as np

    rows = []
    backends = _backends()
    for label, pts in delaunay_point_sets(bench_dir, log).items():
        pts = np.ascontiguousarray(pts, dtype=np.float64)
        for name, (ok, fn) in backends.items():
            if not ok:
                rows.append({"points": label, "n": len(pts), "backend": name, "status": "n/a"})
                continue
            times, m, extra = [], None, {}
            if "Gmsh" in name:
                import gmsh

                gmsh.initialize(["-noenv"], readConfigFiles=False)
                gmsh.option.setNumber("General.Terminal", 0)
            try:
                for _ in range(repeats):
                    t0 = time.perf_counter()
                    tets = fn(pts)
                    times.append(time.perf_counter() - t0)
                    m = len(tets)
                if "CGAL" in name:
                    extra["insert_s"] = min(_cgal_delaunay(pts)[1] for _ in range(repeats))
            finally:
                if "Gmsh" in name:
                    gmsh.finalize()
            rows.append(
                {
                    "points": label,
                    "n": len(pts),
                    "backend": name,
                    "status": "ok",
                    "median_s": statistics.median(times),
                    "tets": m,
                    **extra,
                }
            )
            log(f"  {label} ({len(pts)}): {name} {statistics.median(times):.3f} s, {m} tets")
    return rows


def delaunay_table(rows: list[dict], meta: dict, mg_calls: dict | None = None) -> str:
    lines = [
        f"<!-- {DELAUNAY_SECTION}:start -->",
        "## Delaunay backends (issue 6)",
        "",
        f"Written by `python bench/compare.py --delaunay` on {meta['date']} at commit "
        f"{meta['commit']}; machine: {meta['machine']['summary']}. Median of {meta['repeats']} "
        "calls, each point set to (m, 4) int64 tets in the input's numbering (the array "
        "meshgen's `delaunay` returns); meshgen's own orientation fix is included for Qhull, "
        "an equal one for the others. CGAL's `insert` column is the triangulation alone, "
        "without reading it back into an array. Gmsh's `tetrahedralize` may drop flat hull "
        "tets, so its count can be a little smaller.",
        "",
        "| point set | points | backend | tets | median s | vs Qhull | CGAL insert only s |",
        "|---|---|---|---|---|---|---|",
    ]
    qh = {r["points"]: r["median_s"] for r in rows if "Qhull" in r["backend"] and "median_s" in r}
    for r in rows:
        if r["status"] != "ok":
            lines.append(f"| {r['points']} | {r['n']} | {r['backend']} | not installed | | | |")
            continue
        q = qh.get(r["points"])
        lines.append(
            f"| {r['points']} | {r['n']} | {r['backend']} | {r['tets']} | {r['median_s']:.3f} | "
            f"{q / r['median_s'] if q else float('nan'):.2f}x | "
            f"{_cell(r, 'insert_s', '.3f')} |"
        )
    lines += ["", f"<!-- {DELAUNAY_SECTION}:end -->"]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="*", help="case names (default: every D*.json)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per tool and case (median)")
    ap.add_argument("--tools", default=",".join(TOOLS), help="comma-separated: meshgen,cgal,gmsh")
    ap.add_argument("--delaunay", action="store_true", help="only the Delaunay backends section")
    ap.add_argument("--bench-dir", type=Path, default=DEFAULT_BENCH)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON)
    ap.add_argument("--note", default="", help="a sentence added to the section's header")
    ap.add_argument(
        "--cgal-criteria",
        choices=("defaults", "example"),
        default="defaults",
        help="pygalmesh defaults + cell size s, or CGAL's implicit-domain example criteria",
    )
    ap.add_argument(
        "--rewrite", action="store_true", help="rewrite the sections from --json, no runs"
    )
    ap.add_argument("--child", nargs=2, metavar=("TOOL", "CASE"), help=argparse.SUPPRESS)
    ap.add_argument("--size", type=float, help=argparse.SUPPRESS)
    ap.add_argument("--save", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    log = lambda s: print(s, file=sys.stderr, flush=True)
    global CGAL_CRITERIA
    if not args.child:
        CGAL_CRITERIA = args.cgal_criteria

    if args.child:
        tool, case = args.child
        row = run_child(tool, case, args.size, args.bench_dir, args.save)
        sys.stdout.write(json.dumps(row, default=float) + "\n")
        return 0
    if args.save:
        raise SystemExit("--save is for --child")

    old = json.loads(args.json.read_text()) if args.json.exists() else {}
    if args.delaunay:
        meta = _meta(args.repeats)
        rows = delaunay_bench(args.bench_dir, args.repeats, log)
        write_section(args.out, DELAUNAY_SECTION, delaunay_table(rows, meta))
        old["delaunay"] = {"meta": meta, "rows": rows}
        args.json.write_text(json.dumps(old, indent=1, default=float))
        return 0

    if args.rewrite:
        write_section(args.out, SECTION, comparison_table(old["results"], old["meta"]))
        if "delaunay" in old:
            d = old["delaunay"]
            write_section(args.out, DELAUNAY_SECTION, delaunay_table(d["rows"], d["meta"]))
        return 0
    tools = [t.strip() for t in args.tools.split(",") if t.strip()]
    bad = [t for t in tools if t not in TOOLS]
    if bad:
        ap.error(f"unknown tool(s) {bad}; choose from {TOOLS}")
    for t in TOOLS:
        if t in tools and not installed(t):
            log(f"{TOOL_NAMES[t]}: not installed (pip install 'meshgen[bench]')")
    cases = args.cases or sorted(p.stem for p in args.bench_dir.glob("D*.json"))
    sizes = old.get("sizes", {})
    results = {}
    for case in cases:
        log(f"{case}:")
        results[case] = compare_case(case, tools, args.repeats, args.bench_dir, sizes, log)
    meta = _meta(args.repeats)
    meta["cases"] = cases
    meta["note"] = args.note
    meta["sizes"] = {t: {c: v for c, v in per.items() if c in cases} for t, per in sizes.items()}
    meta["cgal_criteria"] = {"mode": CGAL_CRITERIA, "of_s": cgal_criteria(1.0)}
    write_section(args.out, SECTION, comparison_table(results, meta))
    old.update({"meta": meta, "sizes": sizes, "results": results})
    args.json.write_text(json.dumps(old, indent=1, default=float))
    log(f"wrote {args.out} and {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
