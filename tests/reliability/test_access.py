"""S12-S14, S17, L1 over real HTTP: downloads limited to known artifacts, tenants isolated,
no plaintext key anywhere, idempotent bursts, 100 concurrent submissions."""

from __future__ import annotations

import asyncio
import copy
import time

import pytest

from tests.conftest import SAMPLE

MISSING = "00000000-0000-4000-8000-000000000000"
JOB_ROUTES = [
    ("GET", ""),
    ("GET", "?wait=0"),
    ("DELETE", ""),
    ("POST", ":cancel"),
    ("GET", "/mesh"),
    ("GET", "/mesh?format=vtu"),
    ("GET", "/report"),
    ("GET", "/surface"),
    ("GET", "/volume"),
    ("GET", "/description"),
]


@pytest.fixture
def api(make_api):
    return make_api(rate_limit_per_min=0, max_active_jobs=0, max_stored_mb=0)


def run_to_success(api, tenant: str, doc=SAMPLE) -> str:
    """Submit over HTTP and run the real task in this process (no worker needed)."""
    from worker import tasks

    with api.client(tenant) as c:
        job_id = c.post("/v1/jobs", json=doc).json()["id"]
    tasks.configure(api.settings)
    try:
        tasks.run_job(job_id, redis=api.queue.redis)
    finally:
        tasks.configure(None)
    return job_id


def comparable(r) -> tuple:
    body = {k: v for k, v in r.json().items() if k != "instance"}
    headers = {k: v for k, v in r.headers.items() if k not in ("date", "content-length")}
    return r.status_code, body, headers


TRAVERSALS = [
    "../",
    "..%2f",
    "%2e%2e%2f",
    "%2e%2e/",
    "..%252f",
    "%252e%252e%252f",
    "..\\",
    "..%5c",
    "%c0%ae%c0%ae/",
    "%e2%80%a4%e2%80%a4/",
    "\u2024\u2024/",
    "\uff0e\uff0e\uff0f",
    "....//",
    "..;/",
    "%00",
    "x%00.vtu",
    "/etc/passwd",
    "%2fetc%2fpasswd",
    "~root",
    "../../../../etc/passwd",
]
"""20 traversal forms; each is tried in the job-id position and in the format value (40)."""


def test_s12_path_traversal_never_serves_a_file(api):
    """S12: 40 traversal payloads on the download routes of a job that has results: 0
    successes, 0 server errors; only the allow-listed artifact names are served."""
    job_id = run_to_success(api, "acme")
    secret = api.settings.data_dir / "secret.txt"
    secret.write_text("TOP-SECRET-CONTENT")
    statuses: dict[int, int] = {}
    tried = 0
    with api.client("acme") as c:
        assert c.get(f"/v1/jobs/{job_id}/mesh?format=vtu").status_code == 200
        for payload in TRAVERSALS:
            for url in (
                f"/v1/jobs/{payload}{job_id}/mesh",
                f"/v1/jobs/{job_id}/mesh?format={payload}vtu",
            ):
                tried += 1
                for extra in ("", "/../../secret.txt"):
                    r = c.get(url + extra if "?" not in url else url)
                    statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
                    assert r.status_code != 200 and r.status_code < 500, (url, r.status_code)
                    assert b"TOP-SECRET" not in r.content and b"root:" not in r.content
        for name in ("report", "surface", "volume", "description"):  # the allow-list serves
            assert c.get(f"/v1/jobs/{job_id}/{name}").status_code == 200
    assert tried == 40
    print(f"S12: {tried} traversal payloads (x2 suffixes): 0 served, 0 5xx, statuses {statuses}")


def test_s13_cross_tenant_ids_look_missing(api):
    """S13: tenant B uses 100 of tenant A's job ids (some with results) on every job route:
    404 for 100 %, the same status, body and headers as a never-existing id."""
    with api.client("acme") as a:
        ids = [run_to_success(api, "acme") for _ in range(3)]
        ids += [a.post("/v1/jobs", json=SAMPLE).json()["id"] for _ in range(97)]
    assert len(set(ids)) == 100
    checked = 0
    with api.client("globex") as b:
        never = {
            suffix: comparable(b.request(m, f"/v1/jobs/{MISSING}{suffix}"))
            for m, suffix in JOB_ROUTES
        }
        for job_id in ids:
            for method, suffix in JOB_ROUTES:
                r = b.request(method, f"/v1/jobs/{job_id}{suffix}")
                assert comparable(r) == never[suffix], (method, suffix, r.text)
                assert r.status_code == 404
                checked += 1
        assert b.get("/v1/jobs?page_size=100").json()["jobs"] == []
    with api.client("acme") as a:
        assert all(a.get(f"/v1/jobs/{i}").status_code == 200 for i in ids)  # nothing deleted
    print(
        f"S13: 100 of tenant A's ids x {len(JOB_ROUTES)} routes = {checked} requests by "
        "tenant B: 100 % 404, identical to a missing id"
    )


def test_s14_no_plaintext_key_anywhere(api, redis_client):
    """S14: after traffic with good, wrong and revoked keys, no key appears in the logs, in
    Redis, in the data directory or in any response; every wrong or missing key gets 401."""
    from service.auth import create_key, revoke_key

    keys_path = api.settings.keys_path
    revoked_id, revoked = create_key(keys_path, "initech")
    assert revoke_key(keys_path, revoked_id)
    time.sleep(1.1)  # the keyring re-reads the file at most once a second
    good = api.keys["acme"]
    wrong = [
        good[:-1],
        good + "x",
        good.upper(),
        good[3:],
        "mg_" + "A" * 43,
        revoked,
        f"{good} {good}",
        "",
        " ",
        "null",
    ]
    bodies = []
    run_to_success(api, "acme")
    with api.client(None) as anon:
        for key in wrong:
            for scheme in ("Bearer", "bearer", "Basic", "Token"):
                r = anon.get("/v1/jobs", headers={"Authorization": f"{scheme} {key}".strip()})
                assert r.status_code == 401, (scheme, key, r.status_code)
                assert r.headers["www-authenticate"] == "Bearer"
                bodies.append(r.text)
        r = anon.post("/v1/jobs", json=SAMPLE)
        assert r.status_code == 401
        r = anon.post("/v1/jobs", json=SAMPLE, headers={"Authorization": f"Bearer {revoked}"})
        assert r.status_code == 401
        bodies.append(r.text)
    with api.client("acme") as c:
        bad = c.post("/v1/jobs", json={**SAMPLE, "sizing": {"h": -1}})
        bodies.append(bad.text)
    secrets = [good, api.keys["globex"], revoked]
    log = "\n".join(api.log)
    assert len(api.log) > 10  # the scan saw the request logs
    dump = []
    for key in redis_client.scan_iter(f"{api.settings.key_prefix}:*"):
        kind = redis_client.type(key)
        if kind == b"hash":
            dump += [str(v) for v in redis_client.hgetall(key).items()]
        elif kind == b"string":
            dump.append(str(redis_client.get(key)))
        dump.append(str(key))
    files = [
        p.read_bytes().decode(errors="replace")
        for p in api.settings.data_dir.rglob("*")
        if p.is_file()
    ]
    for secret in secrets:
        for where, text in [
            ("log", log),
            ("redis", "\n".join(dump)),
            ("responses", "\n".join(bodies)),
        ]:
            assert secret not in text, where
        assert all(secret not in f for f in files)
    assert "sha256" in keys_path.read_text()
    print(
        f"S14: {len(wrong) * 4 + 2} wrong, missing or revoked keys: 100 % 401; 0 plaintext "
        f"keys in {len(api.log)} log lines, {len(dump)} Redis values, {len(files)} files"
    )


def test_s17_concurrent_idempotent_submissions(api):
    """S17: 100 concurrent identical POSTs with one Idempotency-Key create exactly one job
    and all 100 get its id."""

    async def burst():
        async with api.async_client("acme", limits=_limits(100)) as c:
            headers = {"Idempotency-Key": "s17-burst"}
            return await asyncio.gather(
                *(c.post("/v1/jobs", json=SAMPLE, headers=headers) for _ in range(100))
            )

    replies = asyncio.run(burst())
    assert [r.status_code for r in replies] == [202] * 100, {r.status_code for r in replies}
    ids = {r.json()["id"] for r in replies}
    assert len(ids) == 1
    replayed = sum(r.headers.get("idempotent-replayed") == "true" for r in replies)
    assert replayed == 99
    with api.client("acme") as c:
        assert [j["id"] for j in c.get("/v1/jobs").json()["jobs"]] == list(ids)
    assert api.queue.queue_length() == 1
    print(
        "S17: 100 concurrent identical submissions with one Idempotency-Key: 1 job, "
        "100 replies with its id (99 replayed)"
    )


def _limits(n: int):
    import httpx

    return httpx.Limits(max_connections=n + 5, max_keepalive_connections=n + 5)


def pct(values: list[float], q: float) -> float:
    values = sorted(values)
    return values[min(len(values) - 1, max(0, round(q / 100 * len(values) + 0.5) - 1))]


def concurrent_submissions(api, n: int, conc: int) -> dict:
    """``n`` submissions at concurrency ``conc`` plus a /healthz after each: latencies (ms)."""

    async def go():
        sem = asyncio.Semaphore(conc)
        lat, health, codes = [], [], {}
        async with api.async_client("acme", limits=_limits(conc)) as c:

            async def one(i):
                async with sem:
                    doc = copy.deepcopy(SAMPLE)
                    doc["options"] = {"seed": i}
                    t0 = time.perf_counter()
                    r = await c.post("/v1/jobs", json=doc)
                    lat.append((time.perf_counter() - t0) * 1000)
                    codes[r.status_code] = codes.get(r.status_code, 0) + 1
                    t0 = time.perf_counter()
                    await c.get("/healthz")
                    health.append((time.perf_counter() - t0) * 1000)

            t0 = time.perf_counter()
            await asyncio.gather(*(one(i) for i in range(n)))
            wall = time.perf_counter() - t0
        return {"lat": lat, "health": health, "codes": codes, "wall": wall}

    return asyncio.run(go())


def test_l1_100_concurrent_submissions(api):
    """L1: 100 concurrent submissions on loopback: 0 errors, every job recorded; p99 printed
    (the full profile's figures go to bench/RESULTS.md)."""
    got = concurrent_submissions(api, 100, 100)
    assert got["codes"] == {202: 100}, got["codes"]
    with api.client("acme") as c:
        assert len(c.get("/v1/jobs?page_size=100").json()["jobs"]) == 100
    p99 = pct(got["lat"], 99)
    assert p99 < 10_000  # a hang guard; the target (< 1 s on an idle runner) is reported
    print(
        f"L1: 100 submissions at concurrency 100: 0 errors, p50 {pct(got['lat'], 50):.0f} ms, "
        f"p99 {p99:.0f} ms; /healthz p99 {pct(got['health'], 99):.0f} ms"
    )
