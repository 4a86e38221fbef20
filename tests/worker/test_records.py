"""Job records: lease fencing, cancel, listing, retention (real Redis)."""

from __future__ import annotations

import time

from worker.records import Records


def make(redis_client, settings):
    return Records(redis_client, settings.key_prefix, retention_s=60)


def test_lifecycle_and_lease_fencing(redis_client, settings, sample_job):
    rec = make(redis_client, settings)
    job = rec.create("acme", sample_job)
    assert rec.get(job.id).state == "queued"
    assert rec.get(job.id, "other") is None  # another tenant sees nothing
    a1, _ = rec.start(job.id)
    a2, _ = rec.start(job.id)  # a re-run after the first attempt was declared abandoned
    assert (a1, a2) == (1, 2)
    assert rec.progress(job.id, a1, {"stage": "organize"}) == -1  # the old attempt is fenced
    assert rec.progress(job.id, a2, {"stage": "organize", "iteration": 3}) == 0
    assert rec.get(job.id).progress["iteration"] == 3
    assert not rec.finish(job.id, "succeeded", attempt=a1, artifacts=[])
    assert rec.finish(job.id, "succeeded", attempt=a2, artifacts=[{"name": "x"}])
    got = rec.get(job.id)
    assert got.state == "succeeded" and got.done and got.attempts == 2
    assert rec.start(job.id) == (0, "succeeded")  # an ended job is never run again
    assert not rec.finish(job.id, "failed", attempt=None)
    assert job.id not in rec.active_ids()


def test_cancel_queued_and_running(redis_client, settings, sample_job):
    rec = make(redis_client, settings)
    queued = rec.create("acme", sample_job)
    assert rec.request_cancel(queued.id) == "canceled"
    assert rec.get(queued.id).state == "canceled"
    running = rec.create("acme", sample_job)
    attempt, _ = rec.start(running.id)
    assert rec.request_cancel(running.id) == "running"
    assert rec.progress(running.id, attempt, {"stage": "organize"}) == 1  # told to stop
    assert rec.request_cancel("no-such-job") == ""
    assert rec.counts()["running"] == 1


def test_list_pages_newest_first(redis_client, settings, sample_job):
    rec = make(redis_client, settings)
    ids = [rec.create("acme", sample_job).id for _ in range(7)]
    rec.create("other", sample_job)
    seen, cursor = [], None
    while True:
        page, cursor = rec.list("acme", 3, cursor)
        seen += [r.id for r in page]
        if cursor is None:
            break
    assert seen == ids[::-1]


def test_retention_deletes_ended_jobs(redis_client, settings, sample_job):
    rec = make(redis_client, settings)
    job = rec.create("acme", sample_job)
    rec.request_cancel(job.id)
    assert rec.expire_due(time.time()) == []
    assert rec.expire_due(time.time() + 61) == [("acme", job.id)]
    assert rec.get(job.id) is None
    assert rec.list("acme", 10)[0] == []
