"""S1: schemathesis over real HTTP with two tenants' keys: 0 server errors, 0 schema-violating
requests accepted, 0 cross-tenant reads (CI profile: 200 cases per operation, the job
description's operations with 200 valid and 100 schema-violating ones; see fuzzing.py)."""

from __future__ import annotations

import copy

from tests.conftest import SAMPLE
from tests.reliability.fuzzing import run_schemathesis

CASES = 200
NEGATIVE_CASES = 100


def seeded_job(api) -> str:
    """A job of tenant acme with results (run in this process by the real task)."""
    from worker import tasks

    rec, _ = api.queue.submit("acme", copy.deepcopy(SAMPLE))
    tasks.configure(api.settings)
    try:
        tasks.run_job(rec.id, redis=api.queue.redis)
    finally:
        tasks.configure(None)
    assert api.queue.records.get(rec.id).state == "succeeded"
    return rec.id


def test_schemathesis_two_tenants(make_api, tmp_path):
    api = make_api(rate_limit_per_min=0, max_active_jobs=0, max_stored_mb=0, max_vertices=10**15)
    job_id = seeded_job(api)
    got = run_schemathesis(api.url, api.keys, tmp_path / "st", CASES, NEGATIVE_CASES, job_id=job_id)
    assert got["exit"] == 0 and not got["codes"], got["output"]
    assert got["operations"] >= 14
    assert got["cases"] >= CASES * got["operations"] * 0.8, got["output"][-3000:]
    assert got["negative_cases"] >= NEGATIVE_CASES * 2 * 0.8
    assert not [line for line in api.log if "unhandled error" in line]
    with api.client("acme") as c:  # the seeded job survived, unless acme's fuzzing deleted it
        r = c.get(f"/v1/jobs/{job_id}")
        assert r.status_code in (200, 404)
    print(
        f"S1: {got['cases']} + {got['negative_cases']} cases over {got['operations']} "
        f"operations in {got['seconds']:.0f} s, 0 failures"
    )
