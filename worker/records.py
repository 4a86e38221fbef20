"""Our own durable job records in Redis, independent of RQ's result TTL.

A record is one hash ``<prefix>:job:<id>`` with the tenant, the validated job description,
the public state, timestamps, progress, error and artifact list. RQ only carries the job id;
the record is the truth the API reports, and it lives until the retention period after the job
ended (:meth:`Records.expire_due`).

Every execution of a job (an *attempt*) first claims the record (:meth:`Records.start`), which
bumps ``attempts`` and makes that number the *lease*. Progress and the final commit are
compare-and-set Lua scripts on the lease, so an attempt that was declared abandoned (its worker
vanished, or an orphaned work horse went on running) can never overwrite the result of a newer
one, and a job that already ended is never run again.

Keys, all under ``<prefix>:``: ``job:<id>`` (hash), ``tenant:<tenant>:jobs`` (sorted set by
creation time, for listing), ``active`` (set of ids not yet ended, for the reaper),
``expires`` (sorted set of ended ids by deletion time), ``idem:<tenant>:<key hash>``
(idempotency), ``metrics`` (hash of counters), ``usage`` (hash: bytes of committed results by
tenant, kept by :meth:`Records.finish` and :meth:`Records.delete`, plus the tenant's uploads,
kept by :mod:`worker.limits` and :func:`worker.uploads.expire_uploads`; the quota of
:mod:`worker.limits` reads it).
"""

from __future__ import annotations

import json
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

from redis import Redis

__all__ = [
    "ACTIVE_STATES",
    "STATES",
    "TERMINAL_STATES",
    "JobRecord",
    "Records",
    "new_job_id",
]

STATES = ("queued", "running", "succeeded", "failed", "canceled")
"""The public states of a job."""
ACTIVE_STATES = frozenset({"queued", "running"})
TERMINAL_STATES = frozenset({"succeeded", "failed", "canceled"})

DURATION_BUCKETS = (1, 2, 5, 10, 30, 60, 120, 300, 600, 1800, 3600)
"""Upper bounds (s) of the job duration histogram of ``/metrics``."""


def new_job_id() -> str:
    """A random UUIDv4 in its canonical text form."""
    return str(uuid.uuid4())


@dataclass
class JobRecord:
    """One job as stored (see the module docstring)."""

    id: str
    tenant: str
    state: str
    spec: dict[str, Any]
    created_at: float
    updated_at: float
    started_at: float | None = None
    finished_at: float | None = None
    attempts: int = 0
    progress: dict[str, Any] | None = None
    error: dict[str, Any] | None = None
    artifacts: list[dict[str, Any]] = field(default_factory=list)
    estimate: dict[str, Any] | None = None
    cancel_requested: float | None = None
    webhook: str | None = None

    @property
    def done(self) -> bool:
        return self.state in TERMINAL_STATES

    @property
    def outputs(self) -> list[str]:
        return list(self.spec.get("outputs") or ["vtu"])

    @classmethod
    def from_hash(cls, data: dict[str, str]) -> JobRecord:
        def num(name: str) -> float | None:
            value = data.get(name)
            return float(value) if value not in (None, "") else None

        def doc(name: str, default: Any = None) -> Any:
            value = data.get(name)
            return json.loads(value) if value else default

        return cls(
            id=data["id"],
            tenant=data["tenant"],
            state=data["state"],
            spec=doc("spec", {}),
            created_at=float(data["created_at"]),
            updated_at=float(data.get("updated_at") or data["created_at"]),
            started_at=num("started_at"),
            finished_at=num("finished_at"),
            attempts=int(data.get("attempts") or 0),
            progress=doc("progress"),
            error=doc("error"),
            artifacts=doc("artifacts", []),
            estimate=doc("estimate"),
            cancel_requested=num("cancel_requested"),
            webhook=data.get("webhook") or None,
        )

    def artifact(self, name: str) -> dict[str, Any] | None:
        for a in self.artifacts:
            if a["name"] == name:
                return a
        return None


# KEYS[1] job hash. ARGV: now. Returns {attempt} when this execution may run, {0, state} when
# the job already ended (or is gone: state "").
_START = """
if redis.call('EXISTS', KEYS[1]) == 0 then return {0, ''} end
local state = redis.call('HGET', KEYS[1], 'state')
if state ~= 'queued' and state ~= 'running' then return {0, state} end
local attempt = redis.call('HINCRBY', KEYS[1], 'attempts', 1)
redis.call('HSET', KEYS[1], 'lease', attempt, 'state', 'running', 'started_at', ARGV[1],
           'updated_at', ARGV[1])
return {attempt, 'running'}
"""

# KEYS[1] job hash. ARGV: attempt, now, progress JSON. Returns -1 when the lease is lost,
# else 1 if a cancel was requested, 0 if not.
_PROGRESS = """
local lease = redis.call('HGET', KEYS[1], 'lease')
if lease ~= ARGV[1] or redis.call('HGET', KEYS[1], 'state') ~= 'running' then return -1 end
redis.call('HSET', KEYS[1], 'progress', ARGV[3], 'updated_at', ARGV[2])
if redis.call('HEXISTS', KEYS[1], 'cancel_requested') == 1 then return 1 end
return 0
"""

# KEYS: job hash, active set, expires zset. ARGV: attempt ('' = any: the watchdog or reaper),
# now, state, expires_at, then field/value pairs. Returns 1 when committed, 0 when the lease
# was lost or the job had already ended.
_FINISH = """
local state = redis.call('HGET', KEYS[1], 'state')
if state ~= 'queued' and state ~= 'running' then return 0 end
if ARGV[1] ~= '' and redis.call('HGET', KEYS[1], 'lease') ~= ARGV[1] then return 0 end
redis.call('HSET', KEYS[1], 'state', ARGV[3], 'finished_at', ARGV[2], 'updated_at', ARGV[2])
for i = 5, #ARGV, 2 do redis.call('HSET', KEYS[1], ARGV[i], ARGV[i + 1]) end
local id = redis.call('HGET', KEYS[1], 'id')
redis.call('SREM', KEYS[2], id)
redis.call('ZADD', KEYS[3], ARGV[4], id)
return 1
"""

# KEYS: job hash, active set, expires zset. ARGV: now, expires_at. Returns {state after the
# request, 1 if this call ended the job}: 'canceled' (it was queued), 'running' (the flag is
# set), or the terminal state it already had ('' when there is no such job).
_CANCEL = """
local state = redis.call('HGET', KEYS[1], 'state')
if state == 'queued' then
  local id = redis.call('HGET', KEYS[1], 'id')
  redis.call('HSET', KEYS[1], 'state', 'canceled', 'finished_at', ARGV[1], 'updated_at', ARGV[1],
             'cancel_requested', ARGV[1])
  redis.call('SREM', KEYS[2], id)
  redis.call('ZADD', KEYS[3], ARGV[2], id)
  return {'canceled', 1}
end
if state == 'running' and redis.call('HEXISTS', KEYS[1], 'cancel_requested') == 0 then
  redis.call('HSET', KEYS[1], 'cancel_requested', ARGV[1], 'updated_at', ARGV[1])
end
return {state or '', 0}
"""


# KEYS: job hash, active set, expires zset, usage hash. ARGV: id, tenant key prefix.
_DELETE = """
local tenant = redis.call('HGET', KEYS[1], 'tenant')
local stored = tonumber(redis.call('HGET', KEYS[1], 'stored_bytes') or '0')
redis.call('DEL', KEYS[1])
redis.call('SREM', KEYS[2], ARGV[1])
redis.call('ZREM', KEYS[3], ARGV[1])
if tenant then
  redis.call('ZREM', ARGV[2] .. tenant .. ':jobs', ARGV[1])
  if stored > 0 then redis.call('HINCRBY', KEYS[4], tenant, -stored) end
end
return 1
"""


class Records:
    """The job records of one deployment (one key prefix) in one Redis database."""

    def __init__(self, redis: Redis, prefix: str = "meshgen", retention_s: float = 7 * 86400.0):
        self.redis = redis
        self.prefix = prefix
        self.retention_s = retention_s
        self._start = redis.register_script(_START)
        self._progress = redis.register_script(_PROGRESS)
        self._finish = redis.register_script(_FINISH)
        self._cancel = redis.register_script(_CANCEL)
        self._delete = redis.register_script(_DELETE)

    # keys -----------------------------------------------------------------------------------

    def key(self, job_id: str) -> str:
        return f"{self.prefix}:job:{job_id}"

    def tenant_key(self, tenant: str) -> str:
        return f"{self.prefix}:tenant:{tenant}:jobs"

    @property
    def active_key(self) -> str:
        return f"{self.prefix}:active"

    @property
    def expires_key(self) -> str:
        return f"{self.prefix}:expires"

    @property
    def usage_key(self) -> str:
        return f"{self.prefix}:usage"

    @property
    def metrics_key(self) -> str:
        return f"{self.prefix}:metrics"

    def idem_key(self, tenant: str, digest: str) -> str:
        return f"{self.prefix}:idem:{tenant}:{digest}"

    # reads ----------------------------------------------------------------------------------

    def get(self, job_id: str, tenant: str | None = None) -> JobRecord | None:
        """The record, or None when it does not exist or belongs to another tenant."""
        data = self.redis.hgetall(self.key(job_id))
        if not data:
            return None
        rec = JobRecord.from_hash({k.decode(): v.decode() for k, v in data.items()})
        if tenant is not None and rec.tenant != tenant:
            return None
        return rec

    def field(self, job_id: str, name: str) -> str | None:
        value = self.redis.hget(self.key(job_id), name)
        return value.decode() if value is not None else None

    def state(self, job_id: str) -> str | None:
        return self.field(job_id, "state")

    def list(
        self, tenant: str, limit: int, before: tuple[float, str] | None = None
    ) -> tuple[list[JobRecord], tuple[float, str] | None]:
        """A tenant's jobs, newest first, ``limit`` at a time.

        before : ``(created_at, id)`` of the last job of the previous page
        returns : the records and the cursor of the next page (None on the last one)
        """
        key = self.tenant_key(tenant)
        out: list[JobRecord] = []
        top: str | float = "+inf"
        skip_to = before
        if before is not None:
            top = before[0]
        while len(out) < limit + 1:
            batch = self.redis.zrevrangebyscore(
                key, top, "-inf", start=0, num=limit + 1 + 16, withscores=True
            )
            progressed = False
            for member, score in batch:
                job_id = member.decode()
                if skip_to is not None:
                    # ties on the score: skip up to and including the cursor's id
                    if score == skip_to[0] and job_id >= skip_to[1]:
                        continue
                rec = self.get(job_id, tenant)
                progressed = True
                if rec is None:  # deleted meanwhile
                    self.redis.zrem(key, job_id)
                    continue
                out.append(rec)
                if len(out) == limit + 1:
                    break
            if len(batch) < limit + 1 + 16 or not progressed:
                break
            top = batch[-1][1]
            skip_to = (batch[-1][1], batch[-1][0].decode())
        if len(out) > limit:
            last = out[limit - 1]
            return out[:limit], (last.created_at, last.id)
        return out, None

    def active_ids(self) -> list[str]:
        return sorted(m.decode() for m in self.redis.smembers(self.active_key))

    def counts(self) -> dict[str, int]:
        """Jobs by state: the active ones counted now, the ended ones from the counters."""
        counts = dict.fromkeys(STATES, 0)
        ids = self.active_ids()
        if ids:
            pipe = self.redis.pipeline(transaction=False)
            for job_id in ids:
                pipe.hget(self.key(job_id), "state")
            for state in pipe.execute():
                if state is not None and state.decode() in counts:
                    counts[state.decode()] += 1
        return counts

    def metrics(self) -> dict[str, float]:
        return {k.decode(): float(v) for k, v in self.redis.hgetall(self.metrics_key).items()}

    # writes ---------------------------------------------------------------------------------

    def create(
        self,
        tenant: str,
        spec: dict[str, Any],
        *,
        job_id: str | None = None,
        estimate: dict[str, Any] | None = None,
        webhook: str | None = None,
        pipeline: Any = None,
    ) -> JobRecord:
        """A new queued record; written in ``pipeline`` when given (the caller executes it, so
        the record and the queue entry are one transaction)."""
        now = time.time()
        rec = JobRecord(
            id=job_id or new_job_id(),
            tenant=tenant,
            state="queued",
            spec=spec,
            created_at=now,
            updated_at=now,
            estimate=estimate,
            webhook=webhook,
        )
        mapping = {
            "id": rec.id,
            "tenant": tenant,
            "state": "queued",
            "spec": json.dumps(spec, separators=(",", ":")),
            "created_at": repr(now),
            "updated_at": repr(now),
            "attempts": 0,
        }
        if estimate is not None:
            mapping["estimate"] = json.dumps(estimate)
        if webhook:
            mapping["webhook"] = webhook
        pipe = self.redis.pipeline() if pipeline is None else pipeline
        pipe.hset(self.key(rec.id), mapping=mapping)
        pipe.zadd(self.tenant_key(tenant), {rec.id: now})
        pipe.sadd(self.active_key, rec.id)
        pipe.hincrby(self.metrics_key, "submitted", 1)
        if pipeline is None:
            pipe.execute()
        return rec

    def start(self, job_id: str) -> tuple[int, str]:
        """Claim the record for a new attempt: ``(attempt, "running")``, or ``(0, state)`` when
        the job has ended already (or was deleted: state "")."""
        attempt, state = self._start(keys=[self.key(job_id)], args=[repr(time.time())])
        return int(attempt), state.decode() if isinstance(state, bytes) else str(state)

    def progress(self, job_id: str, attempt: int, progress: dict[str, Any]) -> int:
        """Store progress under the lease: 1 if a cancel was requested, 0 if not, -1 when this
        attempt lost its lease (the job ended or a newer attempt runs)."""
        doc = json.dumps(progress, separators=(",", ":"), allow_nan=False)
        return int(
            self._progress(keys=[self.key(job_id)], args=[str(attempt), repr(time.time()), doc])
        )

    def finish(
        self,
        job_id: str,
        state: str,
        *,
        attempt: int | None,
        error: dict[str, Any] | None = None,
        artifacts: list[dict[str, Any]] | None = None,
        progress: dict[str, Any] | None = None,
        committed_attempt: str | None = None,
    ) -> bool:
        """End the job in ``state`` if ``attempt`` still holds the lease (any attempt when None,
        for the watchdog and the reaper). Returns whether this call ended it."""
        if state not in TERMINAL_STATES:
            raise ValueError(f"not a terminal state: {state!r}")
        now = time.time()
        pairs: list[str] = []
        if error is not None:
            pairs += ["error", json.dumps(error)]
        if artifacts is not None:
            pairs += ["artifacts", json.dumps(artifacts)]
        if progress is not None:
            pairs += ["progress", json.dumps(progress, allow_nan=False)]
        if committed_attempt is not None:
            pairs += ["committed_attempt", committed_attempt]
        stored = sum(int(a.get("size", 0)) for a in artifacts or [])
        if artifacts is not None:
            pairs += ["stored_bytes", str(stored)]
        ok = self._finish(
            keys=[self.key(job_id), self.active_key, self.expires_key],
            args=[
                "" if attempt is None else str(attempt),
                repr(now),
                state,
                repr(now + self.retention_s),
                *pairs,
            ],
        )
        if ok:
            if stored:
                tenant = self.field(job_id, "tenant")
                if tenant:
                    self.redis.hincrby(self.usage_key, tenant, stored)
            self._count_end(job_id, state, now)
        return bool(ok)

    def _count_end(self, job_id: str, state: str, now: float) -> None:
        started = self.field(job_id, "started_at")
        pipe = self.redis.pipeline(transaction=False)
        pipe.hincrby(self.metrics_key, f"ended:{state}", 1)
        if started:
            duration = max(now - float(started), 0.0)
            pipe.hincrbyfloat(self.metrics_key, "duration_sum", duration)
            pipe.hincrby(self.metrics_key, "duration_count", 1)
            for bound in DURATION_BUCKETS:
                if duration <= bound:
                    pipe.hincrby(self.metrics_key, f"duration_le:{bound}", 1)
        pipe.execute()

    def request_cancel(self, job_id: str) -> str:
        """Cancel a queued job at once, flag a running one. Returns the state after the call."""
        now = time.time()
        state, ended = self._cancel(
            keys=[self.key(job_id), self.active_key, self.expires_key],
            args=[repr(now), repr(now + self.retention_s)],
        )
        if ended:
            self._count_end(job_id, "canceled", now)
        return state.decode() if isinstance(state, bytes) else str(state)

    def delete(self, job_id: str) -> None:
        """Remove the record (and its share of the tenant's stored bytes, once)."""
        self._delete(
            keys=[self.key(job_id), self.active_key, self.expires_key, self.usage_key],
            args=[job_id, f"{self.prefix}:tenant:"],
        )

    def expire_due(self, now: float | None = None, limit: int = 100) -> list[tuple[str, str]]:
        """``(tenant, id)`` of ended jobs past retention; their records are deleted here, the
        caller removes their files."""
        now = time.time() if now is None else now
        due = self.redis.zrangebyscore(self.expires_key, "-inf", now, start=0, num=limit)
        out = []
        for member in due:
            job_id = member.decode()
            tenant = self.field(job_id, "tenant")
            self.delete(job_id)
            if tenant:
                out.append((tenant, job_id))
        return out
