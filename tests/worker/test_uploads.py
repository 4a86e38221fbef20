"""`file` nodes with an upload id, run by the task on a real Redis and store: a tenant meshes
its own upload and cannot reach another tenant's."""

from __future__ import annotations

import json

import meshio
import numpy as np
import pytest
from scipy.spatial import ConvexHull

from worker import tasks
from worker.jobs import JobQueue
from worker.store import DirectoryStore
from worker.uploads import upload_key


@pytest.fixture
def queue(settings, redis_client):
    tasks.configure(settings)
    yield JobQueue(settings, redis_client)
    tasks.configure(None)


def stl_bytes(tmp_path, n=300):
    rng = np.random.default_rng(1)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1)[:, None]
    path = tmp_path / "ball.stl"
    meshio.write(path, meshio.Mesh(p, [("triangle", ConvexHull(p).simplices)]), binary=True)
    return path.read_bytes()


def store_upload(settings, redis_client, tenant, upload_id, data, ext="stl"):
    """What POST /v1/uploads does: the bytes in the store, a record naming their key."""
    store = DirectoryStore(settings.results_dir)
    media = "application/octet-stream"
    art = store.put_bytes(tenant, upload_id, "data", f"upload.{ext}", data, media)
    doc = {"id": upload_id, "format": ext, "key": art.key}
    redis_client.set(upload_key(settings.key_prefix, tenant, upload_id), json.dumps(doc))


def job_of(upload_id):
    return {
        "version": 1,
        "domain": {"type": "file", "upload": upload_id, "name": "scan", "epsilon": 0.05},
        "sizing": {"h": 0.5},
        "options": {"max_iterations": 30},
    }


def run_upload_job(queue, settings, redis_client, tmp_path, tenant, tag):
    """acme uploads a ball; ``tenant`` submits a job reading it; the task runs it here."""
    upload_id = "up_" + tag * 12
    store_upload(settings, redis_client, "acme", upload_id, stl_bytes(tmp_path))
    rec, _ = queue.submit(tenant, job_of(upload_id))
    out = tasks.run_job(rec.id, redis=redis_client)
    return out, queue.records.get(rec.id)


def test_a_job_meshes_its_tenants_upload(queue, settings, redis_client, tmp_path):
    out, rec = run_upload_job(queue, settings, redis_client, tmp_path, "acme", "a1")
    assert out["state"] == "succeeded", rec.error
    report_key = rec.artifact("report.json")["key"]
    report = json.loads(DirectoryStore(settings.results_dir).local_path(report_key).read_bytes())
    assert report["data"][0]["name"] == "scan" and report["data"][0]["type"] == "soup"
    assert report["n_tets"] > 50


def test_another_tenants_upload_is_not_found(queue, settings, redis_client, tmp_path):
    out, rec = run_upload_job(queue, settings, redis_client, tmp_path, "globex", "b2")
    assert out["state"] == "failed"
    assert rec.error["code"] == "invalid_spec"
    assert rec.error["errors"][0]["path"] == "domain.upload"
    assert "no upload" in rec.error["errors"][0]["message"]
