"""`meshgen submit` and the Python client against the running service."""

from __future__ import annotations

import json
import subprocess
import sys

import meshio
import pytest

from service.client import ApiError, Client
from tests.conftest import SAMPLE
from tests.svc_helpers import ROOT


def run_submit(stack, *args, key="acme"):
    cmd = [
        sys.executable,
        "-m",
        "service.cli",
        "submit",
        *map(str, args),
        "--server",
        stack.url,
        "--key",
        stack.keys[key],
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)


def test_submit_wait_download(stack, tmp_path):
    spec = tmp_path / "ball.json"
    spec.write_text(json.dumps(SAMPLE))
    out = run_submit(stack, spec, "--wait", "-o", tmp_path / "ball.msh")
    assert out.returncode == 0, out.stderr
    mesh = meshio.read(tmp_path / "ball.msh")  # msh added to the job's outputs by -o
    assert len(mesh.cells_dict["tetra"]) > 0 and len(mesh.cells_dict["triangle"]) > 0


def test_submit_invalid_job_exits_2_with_path(stack, tmp_path):
    spec = tmp_path / "bad.json"
    spec.write_text(json.dumps({**SAMPLE, "sizing": {"h": -1}}))
    out = run_submit(stack, spec, "--wait")
    assert out.returncode == 2
    assert "sizing.h" in out.stderr


def test_python_client(stack, tmp_path):
    with Client(stack.url, stack.keys["globex"]) as c:
        job = c.submit(SAMPLE)
        done = c.wait(job["id"], timeout=90)
        assert done["state"] == "succeeded"
        assert c.download(job["id"], tmp_path / "b.vtu").stat().st_size > 0
        assert c.report(job["id"])["dihedral_min_deg"] > 0
        with pytest.raises(ApiError) as err:
            c.get("00000000-0000-4000-8000-000000000000")
        assert err.value.status == 404


@pytest.mark.slow
def test_submit_d2_example(stack, tmp_path):
    """The issue's example: D2 (cube minus ball at h = 0.12) through `meshgen submit`."""
    spec = ROOT / "examples" / "D2.json"
    out = run_submit(stack, spec, "--wait", "-o", tmp_path / "d2.vtu")
    assert out.returncode == 0, out.stderr
    mesh = meshio.read(tmp_path / "d2.vtu")
    assert len(mesh.cells_dict["tetra"]) > 1000
