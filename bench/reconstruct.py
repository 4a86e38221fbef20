"""Benchmark of the data nodes (issue 7): evaluation speed and the 3-D acceptance figures.

Usage::

    python bench/reconstruct.py                  # evaluation timing and every acceptance case
    python bench/reconstruct.py --eval-only      # only the 10^6-evaluation timing
    python bench/reconstruct.py --cases torus_stack soup

1. **Evaluation**: a 10^5-triangle soup (a parametric torus, 500 x 100 quads) compiled as a
   ``soup`` node; 10^6 points near its surface (uniform on the torus, moved along the normal by
   up to +-0.2, the band where the mesher evaluates) and, separately, 10^6 points uniform in the
   node's box; ``u`` alone and ``u`` with its gradient, timed. Issue target: 10^6 evaluations
   under 60 s on this (2-core) machine.
2. **Acceptance**: the cases of ``tests/meshing/test_reconstruct_mesh.py`` (the same functions
   the slow tests assert on), each meshed through ``meshing.generate``.

The results go into bench/RESULTS.md between ``<!-- reconstruct:start -->`` and
``<!-- reconstruct:end -->`` (bench/run.py keeps that section when it rewrites the file).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

START, END = "<!-- reconstruct:start -->", "<!-- reconstruct:end -->"
N_EVAL = 1_000_000
TARGET_S = 60.0

CASES = {
    "torus_stack": ("case_torus_stack", "contour stack, torus (axis x), 14 sections, 1-2-1 loops"),
    "branches_stack": ("case_branches_stack", "contour stack, two merging capsules, 12 sections"),
    "torus_stack_noisy": ("case_torus_stack_noisy", "the torus stack, jittered, 3 jumps/section"),
    "soup": ("case_corrupted_soup", "corrupted torus soup (10 % del/dup/flip, 30 strays)"),
    "block_soup": ("case_corrupted_block_soup", "corrupted soup of a holed box (sharp edges)"),
    "points": ("case_point_cloud", "noisy oriented point cloud of the torus (6000 points)"),
    "bored_stack": ("case_bored_stack", "contour column minus a cylinder bored through it"),
}


def evaluation_timing(n: int = N_EVAL) -> dict:
    """Time ``u`` and ``(u, grad u)`` of a 10^5-triangle soup at ``n`` points.

    returns : dict of the soup size, build time and the four timings (seconds)
    """
    from meshing.compile import compile_domain
    from tests.meshing.test_reconstruct_mesh import torus_samples, torus_triangulation

    pts, faces = torus_triangulation(nu=500, nv=100)
    t0 = time.perf_counter()
    f = compile_domain({"type": "soup", "vertices": pts, "faces": faces}, "domain")
    build = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    p, nrm = torus_samples(n, rng)
    near = p + rng.uniform(-0.2, 0.2, (n, 1)) * nrm
    lo, hi = f.bounds()
    box = lo + rng.random((n, 3)) * (hi - lo)
    out = {"triangles": int(len(faces)), "points": n, "build_s": build}
    f(near[:1000])  # compile the kernels outside the timing
    f.eval(near[:1000])
    for name, x in (("near", near), ("box", box)):
        t0 = time.perf_counter()
        u = f(x)
        out[f"{name}_values_s"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        u2, _ = f.eval(x)
        out[f"{name}_values_grad_s"] = time.perf_counter() - t0
        out[f"{name}_consistent"] = bool(np.allclose(u, u2, rtol=1e-12, atol=1e-14))
    return out


def run_cases(names: list[str]) -> list[dict]:
    import tests.meshing.test_reconstruct_mesh as T

    rows = []
    for name in names:
        fun, what = CASES[name]
        t0 = time.perf_counter()
        try:
            fig = getattr(T, fun)()
        except Exception as exc:  # a failing case is a result too
            fig = {"error": f"{type(exc).__name__}: {exc}"}
        fig.update(case=name, what=what, total_s=time.perf_counter() - t0)
        rows.append(fig)
        sys.stderr.write(f"{name}: {json.dumps(fig, default=str)}\n")
    return rows


def _f(v, fmt: str = ".3f") -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "NO"
    return format(v, fmt)


def section(ev: dict | None, rows: list[dict]) -> str:
    from run import machine

    lines = [
        START,
        "## Data nodes (issue 7)",
        "",
        f"Written by `python bench/reconstruct.py` on {datetime.now(UTC):%Y-%m-%d %H:%M} UTC.",
        f"Machine: {machine()} (shared with other jobs while measured).",
        "",
    ]
    if ev is not None:
        lines += [
            f"Evaluation of a {ev['triangles']}-triangle soup (torus; repair and tree built in "
            f"{ev['build_s']:.1f} s), {ev['points']} points, target < {TARGET_S:.0f} s:",
            "",
            "| points | u s | u + grad s | target |",
            "|---|---|---|---|",
        ]
        for name, what in (("near", "near the surface (+-0.2)"), ("box", "uniform in the box")):
            ok = max(ev[f"{name}_values_s"], ev[f"{name}_values_grad_s"]) < TARGET_S
            lines.append(
                f"| {what} | {ev[f'{name}_values_s']:.1f} | {ev[f'{name}_values_grad_s']:.1f} | "
                f"{'pass' if ok else '**FAIL**'} |"
            )
        lines.append("")
    if rows:
        lines += [
            "Acceptance cases (`tests/meshing/test_reconstruct_mesh.py`, meshed by "
            "`meshing.generate`, default options). Two-sided distance of the boundary mesh to",
            "the true solid (contour stacks: clipped to the stack's z-range) in units of h;",
            "bound: epsilon + 0.25 h for clean stacks, 0.3 h for the soup and the point cloud.",
            "",
            "| case | h | wall s | vertices | tets | min / max dihedral | inverted | "
            "closed manifold | Euler (expected) | two-sided h (bound) | rim edges % | "
            "spurious % |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in rows:
            if "error" in r:
                lines.append(f"| {r['case']} | error: {r['error']} |" + " |" * 10)
                continue
            bound = r.get("bound_h", 0.3 if r["case"] in ("soup", "points") else None)
            lines.append(
                f"| {r['case']}: {r['what']} | {r['h']:g} | {r['wall_s']:.0f} | "
                f"{r['n_vertices']} | {r['n_tets']} | {r['dihedral_min']:.1f} / "
                f"{r['dihedral_max']:.1f} | {r['inverted']} | {_f(r['closed_manifold'])} | "
                f"{r['euler']} ({r['euler_expected']}) | {_f(r.get('two_sided_h'))} "
                f"({_f(bound, '.2f')}) | {_f(r.get('rim_recovered_pct'), '.1f')} | "
                f"{_f(r.get('spurious_pct'), '.2f')} |"
            )
        lines.append("")
    lines.append(END)
    return "\n".join(lines)


def write_section(text: str, out: Path) -> None:
    """Replace the marked section of ``out`` (or append it)."""
    old = out.read_text() if out.exists() else ""
    i, j = old.find(START), old.find(END)
    if 0 <= i < j:
        new = old[:i] + text + old[j + len(END) :]
    else:
        new = old.rstrip("\n") + "\n\n" + text + "\n"
    out.write_text(new)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", nargs="*", default=None, help=f"of {', '.join(CASES)}")
    ap.add_argument("--eval-only", action="store_true")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "RESULTS.md")
    args = ap.parse_args(argv)
    ev = evaluation_timing()
    sys.stderr.write(f"evaluation: {json.dumps(ev)}\n")
    rows = [] if args.eval_only else run_cases(args.cases or list(CASES))
    write_section(section(ev, rows), args.out)
    (ROOT / "bench" / "reconstruct.json").write_text(
        json.dumps({"evaluation": ev, "cases": rows}, indent=1, default=str)
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
