"""S16 (rate limit) and S18 (quotas): per-tenant admission over real HTTP on a real Redis."""

from __future__ import annotations

import asyncio
import copy
import time

import pytest

from tests.conftest import SAMPLE
from worker.limits import Limits, Refused


def test_token_bucket_on_a_fake_clock(settings, redis_client):
    """S16 with a fake clock: limit 10/min, burst 20: 100 submissions at one instant admit
    exactly 20, the rest are refused with the time to the next token; time refills."""
    now = [1000.0]
    s = settings.model_copy(update={"rate_limit_per_min": 10, "rate_burst": 20})
    limits = Limits(s, redis_client, clock=lambda: now[0])
    admitted, waits = 0, set()
    for i in range(100):
        try:
            limits.admit("acme", f"job-{i}")
            admitted += 1
        except Refused as exc:
            assert exc.code == "rate_limited"
            waits.add(exc.retry_after)
    assert admitted == 20 and waits == {6}
    limits.admit("globex", "other")  # a second tenant has its own bucket
    now[0] += 6.0
    limits.admit("acme", "after-6s")
    with pytest.raises(Refused):
        limits.admit("acme", "too-soon")
    now[0] += 120.0  # the bucket refills to the burst, never beyond
    assert sum(_try(limits, "acme", f"late-{i}") for i in range(30)) == 20


def _try(limits, tenant, job_id) -> bool:
    try:
        limits.admit(tenant, job_id)
        return True
    except Refused:
        return False


def test_rate_limit_429_and_second_key_unaffected(make_api):
    """S16 over HTTP: 100 submissions from one key at limit 10/min, burst 20: at most
    20 + the refill of the elapsed time are accepted, every other one is 429 rate_limited with
    Retry-After and creates nothing; another tenant's key is unaffected."""
    api = make_api(rate_limit_per_min=10, rate_burst=20, max_active_jobs=0)

    async def burst():
        async with api.async_client("acme") as c:
            return await asyncio.gather(*(c.post("/v1/jobs", json=SAMPLE) for _ in range(100)))

    t0 = time.monotonic()
    replies = asyncio.run(burst())
    elapsed = time.monotonic() - t0
    codes = [r.status_code for r in replies]
    accepted = codes.count(202)
    assert set(codes) <= {202, 429}
    assert 20 <= accepted <= 20 + int(elapsed * 10 / 60) + 1, (accepted, elapsed)
    for r in replies:
        if r.status_code == 429:
            body = r.json()
            assert body["code"] == "rate_limited" and r.headers["content-type"].startswith(
                "application/problem+json"
            )
            assert 1 <= int(r.headers["retry-after"]) <= 6
    with api.client("acme") as c:
        listed = c.get("/v1/jobs?page_size=100").json()["jobs"]
        assert len(listed) == accepted
    with api.client("globex") as c:
        assert [c.post("/v1/jobs", json=SAMPLE).status_code for _ in range(10)] == [202] * 10
    print(
        f"S16: {accepted}/100 accepted in {elapsed:.2f} s, 100 - {accepted} got 429; "
        "second key 10/10 accepted"
    )


def test_idempotent_replays_do_not_count(make_api):
    api = make_api(rate_limit_per_min=1, rate_burst=2)
    with api.client() as c:
        key = {"Idempotency-Key": "replay-free"}
        first = c.post("/v1/jobs", json=SAMPLE, headers=key)
        assert first.status_code == 202
        for _ in range(5):
            again = c.post("/v1/jobs", json=SAMPLE, headers=key)
            assert again.status_code == 202 and again.json()["id"] == first.json()["id"]
        assert c.post("/v1/jobs", json=SAMPLE).status_code == 202  # the second token
        assert c.post("/v1/jobs", json=SAMPLE).status_code == 429


def test_active_job_quota_is_atomic_and_freed(make_api):
    """S18 (concurrent jobs): with 5 active jobs allowed, 20 concurrent submissions create
    exactly 5; the next gets 429 quota; a canceled job frees its place."""
    api = make_api(rate_limit_per_min=0, max_active_jobs=5)

    async def burst():
        async with api.async_client("acme") as c:
            return await asyncio.gather(*(c.post("/v1/jobs", json=SAMPLE) for _ in range(20)))

    replies = asyncio.run(burst())
    codes = [r.status_code for r in replies]
    assert codes.count(202) == 5 and codes.count(429) == 15
    refused = next(r for r in replies if r.status_code == 429)
    assert refused.json()["code"] == "quota" and int(refused.headers["retry-after"]) > 0
    with api.client("acme") as c:
        assert c.post("/v1/jobs", json=SAMPLE).status_code == 429
        some = next(r.json()["id"] for r in replies if r.status_code == 202)
        assert c.post(f"/v1/jobs/{some}:cancel").json()["state"] == "canceled"
        assert c.post("/v1/jobs", json=SAMPLE).status_code == 202
        assert c.post("/v1/jobs", json=SAMPLE).status_code == 429
    with api.client("globex") as c:
        assert c.post("/v1/jobs", json=SAMPLE).status_code == 202
    print(
        "S18: 20 concurrent submissions at a quota of 5 active jobs: 5 accepted, 15 x 429 "
        "quota with Retry-After; a canceled job frees its place; another tenant unaffected"
    )


def test_stored_bytes_quota_freed_by_delete_and_expiry(make_api, redis_client):
    """S18 (stored bytes): committed results count against the tenant's quota until the job
    is deleted or expires."""
    api = make_api(rate_limit_per_min=0, max_stored_mb=1)
    q = api.queue
    with api.client() as c:
        ids = []
        for _ in range(2):
            j = c.post("/v1/jobs", json=SAMPLE).json()
            attempt, _ = q.records.start(j["id"])
            art = [{"name": "mesh.vtu", "format": "vtu", "size": 600_000, "key": "k"}]
            assert q.records.finish(j["id"], "succeeded", attempt=attempt, artifacts=art)
            ids.append(j["id"])
        assert q.limits.stored_bytes("acme") == 1_200_000
        r = c.post("/v1/jobs", json=SAMPLE)
        assert r.status_code == 429 and r.json()["code"] == "quota" and "MiB" in r.json()["detail"]
        assert c.delete(f"/v1/jobs/{ids[0]}").status_code == 204
        assert c.delete(f"/v1/jobs/{ids[0]}").status_code == 404  # freed once only
        assert q.limits.stored_bytes("acme") == 600_000
        assert c.post("/v1/jobs", json=SAMPLE).status_code == 202
        expired = q.records.expire_due(time.time() + q.settings.retention_s + 10)
        assert ("acme", ids[1]) in expired
        assert q.limits.stored_bytes("acme") == 0
    print(
        "S18: stored-bytes quota of 1 MiB: 429 quota at 1.2 MB, freed once by delete and by expiry"
    )


def test_stored_bytes_match_committed_files(settings, redis_client):
    """The usage counter is the sum of the artifact sizes a real run commits."""
    from worker import tasks
    from worker.jobs import JobQueue

    tasks.configure(settings)
    try:
        q = JobQueue(settings, redis_client)
        rec, _ = q.submit("acme", copy.deepcopy(SAMPLE))
        tasks.run_job(rec.id, redis=redis_client)
        rec = q.records.get(rec.id)
        root = settings.results_dir / "acme" / rec.id
        on_disk = sum(p.stat().st_size for p in root.rglob("*") if p.is_file())
        assert rec.state == "succeeded"
        assert q.limits.stored_bytes("acme") == sum(a["size"] for a in rec.artifacts) == on_disk
    finally:
        tasks.configure(None)


def _upload(c, size: int, name: str = "cloud.xyz"):
    data = (b"0 0 0 0 0 1\n" * (size // 12 + 1))[:size]
    return c.post("/v1/uploads", files={"file": (name, data, "text/plain")})


def _upload_files(api, tenant: str) -> int:
    root = api.settings.results_dir / tenant
    return sum(1 for p in root.rglob("upload.*") if p.is_file()) if root.is_dir() else 0


def test_uploads_take_tokens_of_the_rate_limit(make_api):
    """Uploads and job submissions share the tenant's token bucket: with a burst of 4, three
    uploads and a job are accepted, the next upload and the next job get 429 rate_limited with
    Retry-After; another tenant is unaffected."""
    api = make_api(rate_limit_per_min=1, rate_burst=4, max_active_jobs=0)
    with api.client("acme") as c:
        assert [_upload(c, 1000).status_code for _ in range(3)] == [201] * 3
        assert c.post("/v1/jobs", json=SAMPLE).status_code == 202
        for r in (_upload(c, 1000), c.post("/v1/jobs", json=SAMPLE)):
            assert r.status_code == 429 and r.json()["code"] == "rate_limited", r.text
            assert r.headers["content-type"].startswith("application/problem+json")
            assert int(r.headers["retry-after"]) >= 1
            assert "uploads" in r.json()["detail"]
        # a refused upload stores nothing
        assert _upload_files(api, "acme") == 3
    with api.client("globex") as c:
        assert _upload(c, 1000).status_code == 201
        assert c.post("/v1/jobs", json=SAMPLE).status_code == 202
    print(
        "S16: uploads share the bucket: 3 uploads + 1 job at a burst of 4, then the next "
        "upload and job 429 rate_limited with Retry-After, nothing stored; second key unaffected"
    )


def test_uploads_count_against_the_stored_bytes_quota(make_api):
    """An upload's bytes count against the tenant's stored-bytes quota from its acceptance
    until it expires: one that would go beyond the quota gets 429 quota and stores nothing;
    concurrent uploads cannot overshoot it; a job after the quota is full gets 429 quota;
    expiry deletes the files, frees the bytes once, and the expired id no longer resolves."""
    from worker.uploads import expire_uploads, upload_resolver

    api = make_api(rate_limit_per_min=0, max_stored_mb=1)  # 1 MiB = 1,048,576 bytes
    q = api.queue
    with api.client("acme") as c:
        first = _upload(c, 600_000)
        assert first.status_code == 201, first.text
        assert q.limits.stored_bytes("acme") == 600_000
        r = _upload(c, 600_000)
        assert r.status_code == 429 and r.json()["code"] == "quota", r.text
        assert int(r.headers["retry-after"]) > 0 and "MiB" in r.json()["detail"]
        assert q.limits.stored_bytes("acme") == 600_000 and _upload_files(api, "acme") == 1

        async def concurrent():
            async with api.async_client("acme") as ac:
                data = b"0 0 0 0 0 1\n" * 10_000  # 120,000 bytes
                return await asyncio.gather(
                    *(ac.post("/v1/uploads", files={"file": ("p.xyz", data)}) for _ in range(8))
                )

        codes = [r.status_code for r in asyncio.run(concurrent())]
        # 600,000 + 3 * 120,000 = 960,000 fits, a fourth (1,080,000) does not
        assert codes.count(201) == 3 and codes.count(429) == 5, codes
        assert q.limits.stored_bytes("acme") == 960_000 and _upload_files(api, "acme") == 4
        assert c.post("/v1/jobs", json=SAMPLE).status_code == 202  # 960,000 < 1 MiB
        full = _upload(c, 100_000)
        assert full.status_code == 429 and full.json()["code"] == "quota"
        resolve = upload_resolver(q.redis, q.store, api.settings.key_prefix, "acme")
        assert resolve(first.json()["id"]) is not None

        later = time.time() + api.settings.retention_s + 10
        gone = expire_uploads(q.redis, q.store, api.settings.key_prefix, later)
        assert len(gone) == 4 and all(t == "acme" for t, _ in gone)
        assert expire_uploads(q.redis, q.store, api.settings.key_prefix, later) == []  # once
        assert q.limits.stored_bytes("acme") == 0 and _upload_files(api, "acme") == 0
        assert resolve(first.json()["id"]) is None
        files = {"type": "file", "upload": first.json()["id"], "as": "points"}
        r = c.post("/v1/jobs:validate", json={**SAMPLE, "domain": files})
        assert r.status_code == 422 and r.json()["errors"][0]["path"] == "domain.upload", r.text
        assert _upload(c, 600_000).status_code == 201
        assert q.reap()["expired_uploads"] == 0  # the reaper's pass runs the same expiry
    with api.client("globex") as c:
        assert _upload(c, 1_000_000).status_code == 201  # a quota of its own
    print(
        "S18: uploads count as stored bytes: at a quota of 1 MiB an upload beyond it gets 429 "
        "quota, nothing stored; 8 concurrent 120 kB uploads on 600 kB: 3 accepted (960 kB), 5 "
        "refused; expiry removed the 4 uploads and freed their bytes once"
    )
