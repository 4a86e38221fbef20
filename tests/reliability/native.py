"""RQ tasks for the fault tests that the mesher cannot be made to do on purpose: work stuck in
compiled code that never returns to the interpreter (R9). Enqueued by dotted name like the
real task, in real worker processes."""

from __future__ import annotations

import numba

from worker import tasks
from worker.records import Records


@numba.njit(cache=True)
def _spin(n: int) -> int:
    """xorshift for ``n`` rounds: compiled, holding the GIL, never checking for signals."""
    x = 88172645463325252
    hits = 0
    for _ in range(n):
        x ^= (x << 13) & 0xFFFFFFFFFFFFFFFF
        x ^= x >> 7
        x ^= (x << 17) & 0xFFFFFFFFFFFFFFFF
        if x % 7 == 0:
            hits += 1
    return hits


def stuck_in_native(job_id: str, rounds: int = 10**12) -> int:
    """Claim the job record like :func:`worker.tasks.run_job`, then spin in compiled code far
    longer than any timeout (10^12 rounds: about 20 minutes)."""
    from rq import get_current_job

    settings = tasks.current_settings()
    records = Records(get_current_job().connection, settings.key_prefix, settings.retention_s)
    attempt, _ = records.start(job_id)
    if attempt == 0:
        return 0
    _spin(10)  # compile (or load from the cache) before the long call
    return _spin(rounds)


def boom(job_id: str) -> None:
    """A step that fails (R13: the parent of a dependent job)."""
    raise RuntimeError(f"step before {job_id} failed")
