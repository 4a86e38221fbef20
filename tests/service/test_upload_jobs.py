"""Uploads meshed through the real service: an STL soup uploaded over HTTP, a job whose `file`
node names it, progress, the mesh downloaded and read back; paths and other tenants' uploads
are refused before anything is queued."""

from __future__ import annotations

import meshio
import numpy as np
from scipy.spatial import ConvexHull

from tests.svc_helpers import wait_for


def sphere_stl(path, n=300):
    rng = np.random.default_rng(3)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1)[:, None]
    meshio.write(path, meshio.Mesh(p, [("triangle", ConvexHull(p).simplices)]), binary=True)
    return path.read_bytes()


def upload_job(upload_id):
    return {
        "version": 1,
        "domain": {"type": "file", "upload": upload_id, "name": "scan", "epsilon": 0.05},
        "sizing": {"h": 0.5},
        "options": {"max_iterations": 30},
    }


def test_uploaded_stl_is_meshed(stack, tmp_path):
    data = sphere_stl(tmp_path / "ball.stl")
    with stack.client() as c:
        up = c.post("/v1/uploads", files={"file": ("ball.stl", data, "model/stl")})
        assert up.status_code == 201, up.text
        upload_id = up.json()["id"]
        check = c.post("/v1/jobs:validate", json=upload_job(upload_id))
        assert check.status_code == 200, check.text
        assert check.json()["estimate"]["vertices"] > 0
        r = c.post("/v1/jobs", json=upload_job(upload_id))
        assert r.status_code == 202, r.text
        job_id = r.json()["id"]

        def done():
            body = c.get(f"/v1/jobs/{job_id}").json()
            return body if body["done"] else None

        body = wait_for(done, 180, 0.3, f"job {job_id}")
        assert body["state"] == "succeeded", body
        mesh = c.get(f"/v1/jobs/{job_id}/mesh?format=vtu")
        assert mesh.status_code == 200
        out = tmp_path / "out.vtu"
        out.write_bytes(mesh.content)
        got = meshio.read(out)
        assert len(got.cells_dict["tetra"]) > 50
        report = c.get(f"/v1/jobs/{job_id}/report").json()
        assert report["data"][0]["name"] == "scan"


def test_paths_and_foreign_uploads_are_refused(stack, tmp_path):
    data = sphere_stl(tmp_path / "ball.stl")
    with stack.client("acme") as c:
        upload_id = c.post("/v1/uploads", files={"file": ("ball.stl", data)}).json()["id"]
        doc = upload_job(upload_id)
        doc["domain"] = {"type": "file", "path": "/etc/passwd", "as": "points"}
        r = c.post("/v1/jobs", json=doc)
        assert r.status_code == 422 and r.json()["errors"][0]["path"] == "domain.path"
    with stack.client("globex") as c:
        r = c.post("/v1/jobs", json=upload_job(upload_id))
        assert r.status_code == 422, r.text
        assert r.json()["errors"][0]["path"] == "domain.upload"
        assert "no upload" in r.json()["errors"][0]["message"]
