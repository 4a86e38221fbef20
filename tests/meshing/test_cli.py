"""The ``meshgen`` console script, run for real in a subprocess (``python -m service.cli``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SHARED = ROOT.parent / "shared"
BENCH = sorted((SHARED / "bench").glob("D*.json"))
needs_bench = pytest.mark.skipif(not BENCH, reason="shared/bench is not beside the repository")

SPHERE = {"type": "sphere", "center": [0, 0, 0], "radius": 1, "name": "ball"}
SMALL = {"version": 1, "domain": SPHERE, "sizing": {"h": 0.5}, "outputs": ["vtu"]}


def meshgen(*args, timeout=600):
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        stdin=subprocess.DEVNULL,
        timeout=timeout,
    )


def write_job(tmp_path, doc, name="job.json"):
    path = tmp_path / name
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


def assert_one_line_error(proc, code=2, *fragments):
    assert proc.returncode == code, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("meshgen: error: "), lines[0]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def test_help():
    proc = meshgen("--help")
    assert proc.returncode == 0
    for command in ("mesh", "validate", "schema"):
        assert command in proc.stdout


def test_schema_prints_json_schema():
    proc = meshgen("schema")
    assert proc.returncode == 0, proc.stderr
    schema = json.loads(proc.stdout)
    assert schema["$schema"].startswith("https://json-schema.org/")
    assert {"version", "domain", "sizing"} <= set(schema["required"])
    assert "Sphere" in schema["$defs"]


# --- invalid jobs: one line, exit 2, no traceback (needs no meshing module) --------------------


def _deep(depth):
    head = '{"type": "translate", "offset": [0, 0, 0], "child": ' * (depth - 1)
    domain = head + json.dumps(SPHERE) + "}" * (depth - 1)
    return '{"version": 1, "sizing": {"h": 0.5}, "domain": ' + domain + "}"


INVALID = {
    "malformed JSON": ('{"version": 1, "domain": {', "line 1 column"),
    "unknown node type": (dict(SMALL, domain={"type": "blob"}), "domain.type"),
    "NaN": (
        '{"version": 1, "sizing": {"h": NaN}, "domain": ' + json.dumps(SPHERE) + "}",
        "sizing.h",
    ),
    "negative radius": (dict(SMALL, domain=dict(SPHERE, radius=-1)), "domain.radius: must be > 0"),
    "unknown key": (dict(SMALL, extra=1), "extra: unknown field"),
    "depth 33": (_deep(33), "deeper than 32"),
    "depth 10000": (_deep(10_000), "nested too deeply"),
}


@pytest.mark.parametrize("command", ["validate", "mesh"])
@pytest.mark.parametrize("case", list(INVALID))
def test_invalid_job_is_one_line_exit_2(tmp_path, command, case):
    doc, fragment = INVALID[case]
    spec = write_job(tmp_path, doc)
    args = [command, spec] + (["-o", tmp_path / "out.vtu"] if command == "mesh" else [])
    assert_one_line_error(meshgen(*args), 2, fragment)
    assert not (tmp_path / "out.vtu").exists()


@pytest.mark.parametrize("command", ["validate", "mesh"])
def test_missing_and_unreadable_files(tmp_path, command):
    extra = ["-o", tmp_path / "out.vtu"] if command == "mesh" else []
    assert_one_line_error(meshgen(command, tmp_path / "nope.json", *extra), 2, "nope.json")
    assert_one_line_error(meshgen(command, tmp_path, *extra), 2, "cannot read")


def test_mesh_refuses_bad_outputs_before_meshing(tmp_path):
    spec = write_job(tmp_path, SMALL)
    assert_one_line_error(meshgen("mesh", spec, "-o", tmp_path / "out.txt"), 2, ".vtu")
    missing = tmp_path / "no" / "out.vtu"
    assert_one_line_error(meshgen("mesh", spec, "-o", missing), 2, "does not exist")
    report = tmp_path / "no" / "r.json"
    proc = meshgen("mesh", spec, "-o", tmp_path / "out.vtu", "--report", report)
    assert_one_line_error(proc, 2, "does not exist")


def test_mesh_overrides_are_validated(tmp_path):
    spec = write_job(tmp_path, SMALL)
    out = tmp_path / "out.vtu"
    assert_one_line_error(
        meshgen("mesh", spec, "-o", out, "--seed", "-1"), 2, "--seed: must be >= 0"
    )
    proc = meshgen("mesh", spec, "-o", out, "--max-iterations", "0")
    assert_one_line_error(proc, 2, "--max-iterations: must be >= 1")


def test_debug_shows_the_traceback(tmp_path):
    spec = write_job(tmp_path, "{")
    proc = meshgen("--debug", "validate", spec)
    assert proc.returncode != 0
    assert "Traceback" in proc.stderr and "SpecError" in proc.stderr


# --- with the estimate (meshing.estimate) ------------------------------------------------------


@needs_bench
def test_validate_benchmark_file():
    proc = meshgen("validate", BENCH[0])
    assert proc.returncode == 0, proc.stderr
    assert "valid" in proc.stdout
    for word in ("nodes", "leaves", "bounds", "volume", "area", "vertices", "cap"):
        assert word in proc.stdout, proc.stdout
    assert proc.stderr == ""


@needs_bench
def test_validate_vertex_cap_is_exit_2():
    assert_one_line_error(meshgen("validate", BENCH[0], "--max-vertices", "10"), 2)


# --- meshing for real (meshing.pipeline, meshing.io) -------------------------------------------


def test_mesh_small_job(tmp_path):
    spec = write_job(tmp_path, SMALL)
    out, report = tmp_path / "ball.vtu", tmp_path / "ball.json"
    args = ["mesh", spec, "-o", out, "--report", report, "--format", "msh", "--max-iterations", 40]
    proc = meshgen(*args)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    assert out.stat().st_size > 0 and (tmp_path / "ball.msh").stat().st_size > 0
    rep = json.loads(report.read_text())
    assert rep["n_vertices"] > 0 and rep["n_tets"] > 0
    # not a terminal: one line per stage on stderr, one summary line on stdout
    assert "meshgen: seed:" in proc.stderr and "meshgen: organize:" in proc.stderr
    summary = proc.stdout.strip().splitlines()
    assert len(summary) == 1
    assert f"{rep['n_vertices']:,} vertices" in summary[0] and "tets" in summary[0]
    assert "dihedral min" in summary[0]


def test_mesh_quiet_uses_the_jobs_outputs(tmp_path):
    spec = write_job(tmp_path, dict(SMALL, outputs=["vtu", "stl"]))
    out = tmp_path / "ball.vtu"
    proc = meshgen("mesh", spec, "-o", out, "--quiet", "--no-optimize", "--max-iterations", 40)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert out.exists() and (tmp_path / "ball.stl").exists()
    assert len(proc.stdout.strip().splitlines()) == 1


def test_mesh_vertex_cap_is_exit_2(tmp_path):
    spec = write_job(tmp_path, SMALL)
    proc = meshgen("mesh", spec, "-o", tmp_path / "ball.vtu", "--max-vertices", 5)
    assert_one_line_error(proc, 2)
    assert not (tmp_path / "ball.vtu").exists()


def test_mesh_a_data_file_with_a_size(tmp_path):
    """`meshgen mesh model.stl -h 0.5`: an STL soup meshed on its own, report with the data fit."""
    import meshio
    import numpy as np
    from scipy.spatial import ConvexHull

    rng = np.random.default_rng(0)
    p = rng.normal(size=(300, 3))
    p /= np.linalg.norm(p, axis=1)[:, None]
    stl = tmp_path / "ball.stl"
    meshio.write(stl, meshio.Mesh(p, [("triangle", ConvexHull(p).simplices)]))
    assert_one_line_error(meshgen("mesh", stl), 2, "-h/--size")
    out, report = tmp_path / "ball.vtu", tmp_path / "r.json"
    proc = meshgen("mesh", stl, "-h", "0.5", "-o", out, "--report", report, "--max-iterations", 30)
    assert proc.returncode == 0, proc.stderr
    mesh = meshio.read(out)
    assert len(mesh.cells_dict["tetra"]) > 50
    data = json.loads(report.read_text())["data"]
    assert data[0]["name"] == "ball" and data[0]["type"] == "soup"
    assert data[0]["distance_to_data"]["samples"] == 300
    assert data[0]["distance_to_data"]["max"] < 0.05
