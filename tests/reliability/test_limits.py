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
