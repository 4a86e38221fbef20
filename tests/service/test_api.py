"""The API end to end: real HTTP to `meshgen serve`, real workers, real Redis."""

from __future__ import annotations

import copy
import json
import time
from concurrent.futures import ThreadPoolExecutor

import meshio
import pytest

from tests.conftest import SAMPLE
from tests.svc_helpers import LONG, MEDIUM, wait_for

ALL = ["vtu", "msh", "mesh", "xdmf", "inp", "ply", "stl"]
PROBLEM = "application/problem+json"


def job(**changes):
    doc = copy.deepcopy(SAMPLE)
    doc.update(changes)
    return doc


def submit(c, doc, **kw):
    r = c.post("/v1/jobs", json=doc, **kw)
    assert r.status_code == 202, r.text
    return r


def wait_done(c, job_id, timeout=90):
    def done():
        body = c.get(f"/v1/jobs/{job_id}").json()
        return body if body["done"] else None

    return wait_for(done, timeout, 0.2, f"job {job_id}")


def test_submit_progress_download_every_format(stack, tmp_path):
    with stack.client() as c:
        medium = submit(c, MEDIUM).json()
        r = submit(c, job(outputs=ALL))
        assert r.headers["location"] == f"/v1/jobs/{r.json()['id']}"
        body = r.json()
        assert body["state"] == "queued" and body["done"] is False
        assert body["estimate"]["vertices"] > 0
        # progress of the medium job moves
        seen = []

        def moving():
            p = c.get(f"/v1/jobs/{medium['id']}").json().get("progress") or {}
            if p.get("stage") == "organize":
                seen.append(p["percent"])
            return len(set(seen)) >= 2

        wait_for(moving, 90, 0.05, "progress to move")
        assert seen == sorted(seen)
        done = c.get(f"/v1/jobs/{body['id']}?wait=60").json()  # long poll
        assert done["state"] == "succeeded", done
        assert done["timings"]["run_s"] > 0 and done["progress"]["percent"] == 100.0
        for fmt in ALL:
            r = c.get(done["links"]["mesh"][fmt])
            assert r.status_code == 200, (fmt, r.text)
            assert r.headers["etag"].startswith('"')
            assert "attachment" in r.headers["content-disposition"]
            assert len(r.content) > 100
            again = c.get(done["links"]["mesh"][fmt], headers={"If-None-Match": r.headers["etag"]})
            assert again.status_code == 304
            (tmp_path / f"m.{fmt if fmt != 'xdmf' else 'zip'}").write_bytes(r.content)
        mesh = meshio.read(tmp_path / "m.vtu")
        assert len(mesh.cells_dict["tetra"]) > 0
        tri = [i for i, b in enumerate(mesh.cells) if b.type == "triangle"]
        tags = [k for k in mesh.cell_data if "tag" in k or "boundary" in k]
        assert tri and tags and min(mesh.cell_data[tags[0]][tri[0]]) >= 1
        part = c.get(done["links"]["mesh"]["vtu"], headers={"Range": "bytes=0-99"})
        assert part.status_code == 206 and len(part.content) == 100
        report = c.get(done["links"]["report"]).json()
        assert report["dihedral_min_deg"] > 0
        surface = c.get(done["links"]["surface"]).json()
        assert len(surface["triangles"]) == 3 * len(surface["tags"])
        wait_done(c, medium["id"])
        # R12: our record outlives RQ's copy (result TTL 1 s here)
        time.sleep(2.5)
        from redis import Redis
        from rq.job import Job

        assert not Job.exists(body["id"], connection=Redis.from_url(stack.env["MESHGEN_REDIS_URL"]))
        assert c.get(f"/v1/jobs/{body['id']}").json()["state"] == "succeeded"
        assert c.get(done["links"]["mesh"]["vtu"]).status_code == 200


def test_not_produced_format_and_not_ready(stack):
    with stack.client() as c:
        j = submit(c, job()).json()
        r = c.get(f"/v1/jobs/{j['id']}/mesh?format=bogus")
        assert r.status_code == 422 and r.headers["content-type"] == PROBLEM
        assert r.json()["errors"][0]["path"] == "query.format"
        done = wait_done(c, j["id"])
        r = c.get(f"/v1/jobs/{done['id']}/mesh?format=stl")
        assert r.status_code == 404 and r.json()["code"] == "format_not_produced"


def test_cancel_running_job(stack):
    with stack.client() as c:
        j = submit(c, LONG).json()
        wait_for(lambda: c.get(f"/v1/jobs/{j['id']}").json()["state"] == "running", 60, 0.1)
        r = c.post(f"/v1/jobs/{j['id']}:cancel")
        assert r.status_code == 200 and r.json()["cancel_requested"]
        done = wait_done(c, j["id"], 30)
        assert done["state"] == "canceled" and done["error"]["code"] == "canceled"
        assert c.get(f"/v1/jobs/{j['id']}/mesh").status_code == 409


def test_cancel_queued_and_delete(stack):
    with stack.client() as c:
        blockers = [submit(c, LONG).json() for _ in range(2)]  # keep both workers busy
        queued = submit(c, job()).json()
        r = c.post(f"/v1/jobs/{queued['id']}:cancel")
        assert r.json()["state"] == "canceled"
        for b in blockers:
            assert c.delete(f"/v1/jobs/{b['id']}").status_code == 204
            assert c.get(f"/v1/jobs/{b['id']}").status_code == 404
        assert c.delete(f"/v1/jobs/{queued['id']}").status_code == 204
        assert not (stack.data_dir / "results" / "acme" / blockers[0]["id"]).exists()


def test_failing_job_reports_its_cause(stack):
    thin = job(
        domain={
            "type": "difference",
            "children": [
                {"type": "sphere", "center": [0, 0, 0], "radius": 1},
                {"type": "sphere", "center": [0, 0, 0], "radius": 0.97},
            ],
        }
    )
    with stack.client() as c:
        j = submit(c, thin).json()
        done = wait_done(c, j["id"])
        assert done["state"] == "failed"
        assert done["error"]["code"] and "too thin" in done["error"]["message"]
        assert "Traceback" not in json.dumps(done)
        r = c.get(f"/v1/jobs/{j['id']}/mesh")
        assert r.status_code == 409 and "too thin" in r.json()["detail"]


def test_tenant_isolation(stack):
    with stack.client("acme") as a, stack.client("globex") as b:
        mine = submit(a, job()).json()
        missing = "00000000-0000-4000-8000-000000000000"
        for method, suffix in [
            ("GET", ""),
            ("DELETE", ""),
            ("POST", ":cancel"),
            ("GET", "/mesh"),
            ("GET", "/report"),
            ("GET", "/surface"),
        ]:
            other = b.request(method, f"/v1/jobs/{mine['id']}{suffix}")
            never = b.request(method, f"/v1/jobs/{missing}{suffix}")
            assert other.status_code == never.status_code == 404
            strip = lambda r: {k: v for k, v in r.json().items() if k != "instance"}  # noqa: E731
            assert strip(other) == strip(never)
        assert mine["id"] not in [j["id"] for j in b.get("/v1/jobs").json()["jobs"]]
        assert a.get(f"/v1/jobs/{mine['id']}").status_code == 200


def test_api_keys_required(stack):
    with stack.client(None) as anon:
        r = anon.get("/v1/jobs")
        assert r.status_code == 401 and r.headers["content-type"] == PROBLEM
        r = anon.get("/v1/jobs", headers={"Authorization": "Bearer mg_wrong"})
        assert r.status_code == 401
        assert anon.get("/healthz").status_code == 200
    log = "".join(p.read_text(errors="replace") for p in stack.data_dir.rglob("*.log"))
    keyfile = (stack.data_dir / "api_keys.json").read_text()
    for key in stack.keys.values():
        assert key not in keyfile and key not in log


def test_body_limit_413(stack):
    big = job(name="x" * 70000)
    with stack.client() as c:
        r = c.post("/v1/jobs", content=json.dumps(big))
        assert r.status_code == 413 and r.headers["content-type"] == PROBLEM
        chunks = (b"x" * 8192 for _ in range(16))  # chunked, no Content-Length
        r = c.post("/v1/jobs", content=chunks, headers={"Content-Type": "application/json"})
        assert r.status_code == 413
        assert len(r.content) < 1000


@pytest.mark.parametrize(
    ("doc", "status", "path"),
    [
        (job(domain={**SAMPLE["domain"], "radius": -1}), 422, "domain.radius"),
        (job(sizing={"h": 0}), 422, "sizing.h"),
        (job(sizing={"h": 0.002}), 422, "sizing.h"),  # vertex estimate over the cap
        (job(extra=1), 422, "extra"),
        (job(domain={**SAMPLE["domain"], "radius": True}), 422, "domain.radius"),
    ],
)
def test_invalid_jobs_name_the_json_path(stack, doc, status, path):
    with stack.client() as c:
        before = len(c.get("/v1/jobs?page_size=100").json()["jobs"])
        t0 = time.monotonic()
        r = c.post("/v1/jobs", json=doc)
        assert time.monotonic() - t0 < 2
        assert r.status_code == status, r.text
        assert r.headers["content-type"] == PROBLEM
        body = r.json()
        assert body["errors"][0]["path"] == path and body["status"] == status
        assert len(r.content) < 4096
        assert len(c.get("/v1/jobs?page_size=100").json()["jobs"]) == before


def test_malformed_and_non_finite_bodies(stack):
    with stack.client() as c:
        r = c.post(
            "/v1/jobs", content=b'{"version": 1,', headers={"Content-Type": "application/json"}
        )
        assert r.status_code == 400 and r.json()["code"] == "invalid_json"
        text = json.dumps(SAMPLE).replace("0.5", "NaN")
        r = c.post("/v1/jobs", content=text, headers={"Content-Type": "application/json"})
        assert r.status_code == 422 and r.json()["errors"][0]["path"] == "sizing.h"
        deep = '{"a":' * 5000 + "1" + "}" * 5000
        r = c.post("/v1/jobs", content=deep, headers={"Content-Type": "application/json"})
        assert r.status_code == 400
        r = c.post("/v1/jobs", content=b"<xml/>", headers={"Content-Type": "text/xml"})
        assert r.status_code == 415
        r = c.get("/v1/jobs?page_size=0")
        assert r.status_code == 422 and r.json()["errors"][0]["path"] == "query.page_size"


def test_idempotent_resubmission(stack):
    with stack.client() as c:
        key = {"Idempotency-Key": "resubmit-1"}
        first = submit(c, job(), headers=key)
        again = submit(c, job(), headers=key)
        assert first.json()["id"] == again.json()["id"]
        assert again.headers.get("idempotent-replayed") == "true"
        r = c.post("/v1/jobs", json=job(sizing={"h": 0.4}), headers=key)
        assert r.status_code == 422 and r.json()["code"] == "idempotency_key_reused"

        def post(_):
            return c.post("/v1/jobs", json=job(), headers={"Idempotency-Key": "burst-1"})

        with ThreadPoolExecutor(10) as pool:
            replies = list(pool.map(post, range(20)))
        assert {r.status_code for r in replies} == {202}
        assert len({r.json()["id"] for r in replies}) == 1


def test_validate_list_and_operations(stack):
    with stack.client("globex") as c:
        before = c.get("/v1/jobs").json()["jobs"]
        r = c.post("/v1/jobs:validate", json=job())
        assert r.status_code == 200
        assert r.json()["estimate"]["vertices"] > 0 and r.json()["job"]["sizing"]["h"] == 0.5
        assert c.get("/v1/jobs").json()["jobs"] == before
        ids = [submit(c, job()).json()["id"] for _ in range(3)]
        page = c.get("/v1/jobs?page_size=2")
        assert [j["id"] for j in page.json()["jobs"]] == ids[::-1][:2]
        assert 'rel="next"' in page.headers["link"]
        nxt = c.get(f"/v1/jobs?page_size=2&page_token={page.json()['next_page_token']}")
        assert nxt.json()["jobs"][0]["id"] == ids[0]
        assert c.get("/v1/jobs?page_token=garbage").status_code == 400
        ready = c.get("/readyz").json()
        assert ready["workers"] >= 1
        metrics = c.get("/metrics").text
        assert 'meshgen_jobs{state="queued"}' in metrics
        assert "meshgen_job_duration_seconds_count" in metrics
        assert c.get("/openapi.json").json()["components"]["schemas"]["MeshJob"]


def test_upload_is_size_capped(stack):
    with stack.client() as c:
        r = c.post("/v1/uploads", files={"file": ("part.stl", b"solid x\nendsolid x\n")})
        assert r.status_code == 201 and r.json()["id"].startswith("up_")
        r = c.post("/v1/uploads", files={"file": ("part.exe", b"MZ")})
        assert r.status_code == 422


def test_signed_webhook_to_allowed_host_only(stack):
    import http.server
    import threading

    from tests.service.conftest import WEBHOOK_SECRET
    from worker.embedded import free_port
    from worker.tasks import signature

    got = []

    class Hook(http.server.BaseHTTPRequestHandler):
        def do_POST(self):  # noqa: N802 - the stdlib's name
            body = self.rfile.read(int(self.headers["content-length"]))
            got.append((dict(self.headers), body))
            self.send_response(204)
            self.end_headers()

        def log_message(self, *args):
            pass

    port = free_port()
    server = http.server.HTTPServer(("127.0.0.1", port), Hook)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        with stack.client() as c:
            r = c.post("/v1/jobs", json=job(), params={"webhook": "http://example.com/x"})
            assert r.status_code == 422 and r.json()["errors"][0]["path"] == "query.webhook"
            j = submit(c, job(), params={"webhook": f"http://127.0.0.1:{port}/hook"}).json()
            wait_for(lambda: got, 60, 0.1, "the webhook")
        headers, body = got[0]
        headers = {k.lower(): v for k, v in headers.items()}
        assert json.loads(body)["data"] == {"id": j["id"], "state": "succeeded", "error": None}
        expected = signature(
            WEBHOOK_SECRET, headers["webhook-id"], headers["webhook-timestamp"], body
        )
        assert headers["webhook-signature"] == expected
    finally:
        server.shutdown()
