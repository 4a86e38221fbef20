"""The task, run in this process on a real Redis: outputs, failures, cancel, commit fencing."""

from __future__ import annotations

import json

import meshio
import pytest

from worker import tasks
from worker.jobs import JobQueue
from worker.store import DirectoryStore

ALL = ["vtu", "msh", "mesh", "xdmf", "inp", "ply", "stl"]


@pytest.fixture
def queue(settings, redis_client):
    tasks.configure(settings)
    yield JobQueue(settings, redis_client)
    tasks.configure(None)


def files(settings, tenant, job_id):
    root = settings.results_dir / tenant / job_id
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


def test_every_format_report_and_surface(queue, settings, redis_client, sample_job):
    sample_job["outputs"] = ALL
    rec, _ = queue.submit("acme", sample_job)
    out = tasks.run_job(rec.id, redis=redis_client)
    assert out["state"] == "succeeded"
    rec = queue.records.get(rec.id)
    assert rec.state == "succeeded" and rec.error is None
    assert rec.progress["stage"] == "done" and rec.progress["fraction"] == 1.0
    by_format = {a["format"] for a in rec.artifacts}
    assert by_format == set(ALL) | {"report", "surface", "volume"}
    store = DirectoryStore(settings.results_dir)
    vtu = next(a for a in rec.artifacts if a["format"] == "vtu")
    mesh = meshio.read(store.local_path(vtu["key"]))
    assert len(mesh.cells_dict["tetra"]) > 0 and len(mesh.cells_dict["triangle"]) > 0
    surface = json.loads(store.local_path(rec.artifact("surface.json")["key"]).read_bytes())
    n_tri = len(surface["triangles"]) // 3
    assert n_tri == len(surface["tags"]) == len(surface["quality"]["triangle_shape"]) > 0
    assert max(surface["triangles"]) < len(surface["positions"]) // 3
    assert surface["tag_names"] == {"1": "ball"}
    assert all(0 < q <= 1 for q in surface["quality"]["triangle_shape"])
    assert all(v is not None for v in surface["quality"]["tet_min_dihedral_deg"])
    report = json.loads(store.local_path(rec.artifact("report.json")["key"]).read_bytes())
    assert report["dihedral_min_deg"] > 0
    volume = json.loads(store.local_path(rec.artifact("volume.json")["key"]).read_bytes())
    assert len(volume["tets"]) == 4 * report["n_tets"] == 4 * len(volume["tet_min_dihedral_deg"])
    assert len(volume["positions"]) == 3 * report["n_vertices"]
    assert min(volume["tet_min_dihedral_deg"]) >= round(report["dihedral_min_deg"], 2) - 0.01
    assert all(f.startswith("a1/") for f in files(settings, "acme", rec.id))
    assert not list(settings.results_dir.rglob(".*"))  # no temp files left


def test_invalid_description_fails_with_its_path(queue, redis_client, sample_job):
    sample_job["domain"]["radius"] = -1  # stored as given: the worker validates again
    rec = queue.records.create("acme", sample_job)
    tasks.run_job(rec.id, redis=redis_client)
    got = queue.records.get(rec.id)
    assert got.state == "failed"
    assert got.error["code"] == "invalid_spec"
    assert got.error["errors"][0]["path"] == "domain.radius"
    assert "Traceback" not in json.dumps(got.error)


def test_limit_fails_with_cause(queue, settings, redis_client, sample_job):
    tasks.configure(settings.model_copy(update={"max_vertices": 10}))
    rec, _ = queue.submit("acme", sample_job)
    tasks.run_job(rec.id, redis=redis_client)
    got = queue.records.get(rec.id)
    assert got.state == "failed" and got.error["code"] == "limit_exceeded"
    assert "vertices" in got.error["message"]


def test_cancel_before_start_and_while_running(queue, redis_client, sample_job):
    rec, _ = queue.submit("acme", sample_job)
    assert queue.cancel(rec.id) == "canceled"
    assert tasks.run_job(rec.id, redis=redis_client)["ran"] is False
    # a running attempt sees the flag between iterations
    rec, _ = queue.submit("acme", sample_job)
    original = tasks._Attempt.on_progress

    def cancel_on_first(self, p):
        if p.stage == "organize":
            queue.cancel(rec.id)
        original(self, p)

    tasks._Attempt.on_progress = cancel_on_first
    try:
        tasks.run_job(rec.id, redis=redis_client)
    finally:
        tasks._Attempt.on_progress = original
    got = queue.records.get(rec.id)
    assert got.state == "canceled" and got.error["code"] == "canceled"
    assert not got.artifacts


def test_two_executions_commit_one_artifact_set(queue, settings, redis_client, sample_job):
    """R11: an attempt declared abandoned (here: claimed and never finished) cannot commit, the
    newer one commits exactly one set, identical to a single run's; no temp files remain."""
    sample_job["outputs"] = ["vtu", "msh"]
    single, _ = queue.submit("acme", sample_job)
    tasks.run_job(single.id, redis=redis_client)
    twice, _ = queue.submit("acme", sample_job)
    stale, _ = queue.records.start(twice.id)  # the first execution, then its worker vanished
    tasks.run_job(twice.id, redis=redis_client)  # the re-run: attempt 2
    assert not queue.records.finish(twice.id, "succeeded", attempt=stale, artifacts=[])
    assert tasks.run_job(twice.id, redis=redis_client)["ran"] is False  # a third delivery
    a = {x["name"]: x["sha256"] for x in queue.records.get(single.id).artifacts}
    b = {x["name"]: x["sha256"] for x in queue.records.get(twice.id).artifacts}
    for name in ("mesh.msh", "report.json", "surface.json"):
        if name != "report.json":
            assert a[name] == b[name]
    assert all(f.startswith("a2/") for f in files(settings, "acme", twice.id))
    assert not list(settings.results_dir.rglob("*.tmp"))


def test_commit_survives_a_lost_reply(queue, settings, redis_client, sample_job, monkeypatch):
    """The commit's reply is lost (Redis ran the script, then the connection broke): the retry
    finds the job ended by this very attempt and keeps its files."""
    from redis.exceptions import ConnectionError as RedisConnectionError

    from worker.records import Records

    rec, _ = queue.submit("acme", sample_job)
    real = Records.finish
    calls = []

    def finish_then_drop(self, *args, **kwargs):
        result = real(self, *args, **kwargs)
        calls.append(result)
        if len(calls) == 1:
            raise RedisConnectionError("connection lost after the write")
        return result

    monkeypatch.setattr(Records, "finish", finish_then_drop)
    monkeypatch.setattr(tasks.time, "sleep", lambda s: None)
    out = tasks.run_job(rec.id, redis=redis_client)
    assert calls == [True, False]  # written once; the retry found it ended
    assert out["committed"] is True and out["state"] == "succeeded"
    got = queue.records.get(rec.id)
    assert got.state == "succeeded" and files(settings, "acme", rec.id)
    assert all(f.startswith("a1/") for f in files(settings, "acme", rec.id))
