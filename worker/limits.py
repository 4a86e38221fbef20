"""Per-tenant admission limits: a submission rate limit and quotas, checked in one Lua script.

Every job a tenant creates passes :meth:`Limits.admit` first (in :meth:`JobQueue.submit`, after
the ``Idempotency-Key`` check, so a replayed request costs nothing), and every upload passes
:meth:`Limits.admit_upload` (``POST /v1/uploads``, once its size is known). The script,
atomically:

- drops ended or deleted jobs from the tenant's set of active jobs and counts the rest (queued
  and running); a new job is refused while ``max_active_jobs`` are active (``quota``);
- refuses a tenant whose committed results and uploads take ``max_stored_mb`` or more, and an
  upload that would take them beyond it (``quota``; deleting jobs, or the expiry of jobs and
  uploads after the retention period, frees it);
- takes one token from the tenant's bucket (``rate_burst`` tokens, refilled at
  ``rate_limit_per_min``); an empty bucket refuses (``rate_limited``) with the time until the
  next token;
- on success reserves the new job's id in the active set, so concurrent submissions cannot
  overshoot the quota (a reservation whose record never appears lapses after
  :data:`RESERVATION_S`); an upload's bytes are added to the tenant's stored bytes at once, so
  concurrent uploads cannot overshoot the stored-bytes quota either (they are taken off again
  when the upload expires, :func:`worker.uploads.expire_uploads`, or could not be stored).

Jobs and uploads share the tenant's token bucket; the active-job quota counts only jobs.

A refusal is an :class:`Refused` with the code, a message and ``retry_after`` seconds: the API
answers ``429`` with ``Retry-After``. Limits of 0 are off. Keys, under ``<prefix>:``:
``tenant:<tenant>:active`` (sorted set of job ids by admission time), ``tenant:<tenant>:bucket``
(hash ``tokens``, ``ts``), ``usage`` (hash of stored bytes by tenant).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from redis import Redis

from worker.settings import Settings

__all__ = ["RESERVATION_S", "QUOTA_RETRY_S", "Limits", "Refused"]

RESERVATION_S = 30.0
"""How long an admitted id counts as active before its record exists."""
QUOTA_RETRY_S = 30
"""``Retry-After`` of a quota refusal (jobs end at their own pace)."""


class Refused(Exception):
    """A submission the limits refuse: ``code`` is ``rate_limited`` or ``quota``."""

    def __init__(self, code: str, message: str, retry_after: int) -> None:
        super().__init__(message)
        self.code = code
        self.message = message
        self.retry_after = retry_after


# KEYS: active zset, bucket hash, usage hash. ARGV: now, rate per s, burst, max active (0 for
# an upload), max bytes, job id, job key prefix ('<prefix>:job:'), tenant, reservation s, bytes
# the request adds (an upload's size; 0 for a job).
# Returns {1, active after} or {0, reason, active, stored, wait s}.
_ADMIT = """
local now = tonumber(ARGV[1])
local rate, burst = tonumber(ARGV[2]), tonumber(ARGV[3])
local max_active, max_bytes = tonumber(ARGV[4]), tonumber(ARGV[5])
local add = tonumber(ARGV[10])
local active = 0
if max_active > 0 then
  local members = redis.call('ZRANGE', KEYS[1], 0, -1, 'WITHSCORES')
  for i = 1, #members, 2 do
    local id, at = members[i], tonumber(members[i + 1])
    local state = redis.call('HGET', ARGV[7] .. id, 'state')
    if state == 'queued' or state == 'running' or (not state and now - at < tonumber(ARGV[9])) then
      active = active + 1
    else
      redis.call('ZREM', KEYS[1], id)
    end
  end
end
local stored = tonumber(redis.call('HGET', KEYS[3], ARGV[8]) or '0')
if max_active > 0 and active >= max_active then return {0, 'active', active, stored, 0} end
if max_bytes > 0 and (stored >= max_bytes or stored + add > max_bytes) then
  return {0, 'stored', active, stored, 0}
end
if rate > 0 then
  local tokens = tonumber(redis.call('HGET', KEYS[2], 'tokens') or ARGV[3])
  local ts = tonumber(redis.call('HGET', KEYS[2], 'ts') or ARGV[1])
  tokens = math.min(burst, tokens + math.max(now - ts, 0) * rate)
  if tokens < 1 then
    return {0, 'rate', active, stored, tostring((1 - tokens) / rate)}
  end
  redis.call('HSET', KEYS[2], 'tokens', tostring(tokens - 1), 'ts', ARGV[1])
  redis.call('EXPIRE', KEYS[2], math.ceil(burst / rate) + 60)
end
if max_active > 0 then redis.call('ZADD', KEYS[1], now, ARGV[6]) end
if add > 0 then redis.call('HINCRBY', KEYS[3], ARGV[8], add) end
return {1, active + 1}
"""


class Limits:
    """The admission limits of one deployment (see the module docstring)."""

    def __init__(
        self, settings: Settings, redis: Redis, clock: Callable[[], float] = time.time
    ) -> None:
        self.settings = settings
        self.redis = redis
        self.clock = clock
        self.prefix = settings.key_prefix
        self._admit = redis.register_script(_ADMIT)

    def active_key(self, tenant: str) -> str:
        return f"{self.prefix}:tenant:{tenant}:active"

    def bucket_key(self, tenant: str) -> str:
        return f"{self.prefix}:tenant:{tenant}:bucket"

    @property
    def usage_key(self) -> str:
        return f"{self.prefix}:usage"

    def admit(self, tenant: str, job_id: str) -> int:
        """Admit one new job of ``tenant`` (reserving ``job_id``) or raise :class:`Refused`.
        Returns the tenant's active jobs including this one."""
        return self._run(tenant, job_id, self.settings.max_active_jobs, 0)

    def admit_upload(self, tenant: str, size: int) -> None:
        """Admit an upload of ``size`` bytes (one token; its bytes count as stored from now on:
        :meth:`release_bytes` if it is not stored after all) or raise :class:`Refused`."""
        self._run(tenant, "", 0, int(size))

    def release_bytes(self, tenant: str, size: int) -> None:
        """Take ``size`` bytes off the tenant's stored bytes (an upload removed or not stored)."""
        if size > 0:
            self.redis.hincrby(self.usage_key, tenant, -int(size))

    def _run(self, tenant: str, job_id: str, max_active: int, add: int) -> int:
        s = self.settings
        answer = self._admit(
            keys=[self.active_key(tenant), self.bucket_key(tenant), self.usage_key],
            args=[
                repr(self.clock()),
                repr(s.rate_limit_per_min / 60.0),
                str(s.rate_burst),
                str(max_active),
                str(s.max_stored_mb * 2**20),
                job_id,
                f"{self.prefix}:job:",
                tenant,
                repr(RESERVATION_S),
                str(add),
            ],
        )
        if int(answer[0]) == 1:
            return int(answer[1])
        reason = answer[1].decode() if isinstance(answer[1], bytes) else str(answer[1])
        if reason == "rate":
            wait = float(answer[4].decode() if isinstance(answer[4], bytes) else answer[4])
            raise Refused(
                "rate_limited",
                f"more than {s.rate_limit_per_min:g} job submissions and uploads per minute "
                f"(bursts of {s.rate_burst}); retry later",
                max(1, math.ceil(wait)),
            )
        if reason == "active":
            raise Refused(
                "quota",
                f"{s.max_active_jobs} jobs of this tenant are queued or running already; "
                "wait until some end",
                QUOTA_RETRY_S,
            )
        stored = int(answer[3]) / 2**20
        if add > 0:
            message = (
                f"this upload of {add / 2**20:.1f} MiB would take this tenant's results and "
                f"uploads ({stored:.1f} MiB) beyond the quota of {s.max_stored_mb} MiB; delete "
                "jobs or wait until they or uploads expire"
            )
        else:
            message = (
                f"this tenant's results and uploads take {stored:.0f} MiB, the quota is "
                f"{s.max_stored_mb} MiB; delete jobs or wait until they or uploads expire"
            )
        raise Refused("quota", message, QUOTA_RETRY_S)

    def release(self, tenant: str, job_id: str) -> None:
        """Drop a reservation whose job was not created after all."""
        self.redis.zrem(self.active_key(tenant), job_id)

    def stored_bytes(self, tenant: str) -> int:
        return int(self.redis.hget(self.usage_key, tenant) or 0)
