"""Both cores for work that splits cleanly: row blocks of a point array, or two independent
calls.

The numerical kernels are numba with ``nogil=True`` and the implicit functions are numpy
ufunc chains, which release the GIL on arrays of any size, so plain threads run them side by
side. Everything here is bit-for-bit the same as the serial computation, whatever the number
of threads:

- :func:`map_rows` (one array) and :func:`map_blocks` (several of one length) cut the rows
  into blocks of a fixed :data:`BLOCK` (not into one block per thread), so a row is computed
  in the same block, by the same code path, on a machine with one core or with sixteen; the
  caller and the pool threads take blocks until none is left, and the results are
  concatenated in block order.
- :func:`pair` runs two functions that share no output; each result is what the function
  returns alone.

The pool is per process: a forked child (an RQ work horse) builds its own on first use
instead of inheriting the parent's, whose threads do not exist in the child.

``MESHGEN_THREADS`` sets the number of threads (default: the CPUs this process may use);
1 runs everything in the calling thread.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import fields, is_dataclass, replace
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")
U = TypeVar("U")

BLOCK = 16384
"""Rows per block of :func:`map_rows` (a multiple of every SIMD width numpy uses)."""

_lock = threading.Lock()
_pool: ThreadPoolExecutor | None = None
_pool_pid = -1
_pool_size = 0
_PREFIX = "meshgen-parallel"


def threads() -> int:
    """How many threads the parallel helpers use: ``MESHGEN_THREADS`` or the usable CPUs.

    A value that is not a positive integer is an error that names the variable.
    """
    env = os.environ.get("MESHGEN_THREADS", "").strip()
    if env:
        try:
            n = int(env)
        except ValueError:
            n = 0
        if n < 1:
            raise ValueError(f"MESHGEN_THREADS must be a positive integer, got {env!r}")
        return n
    return usable_cpus()


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask; the CPU count elsewhere)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _serial() -> bool:
    """On a pool thread, nested work runs serially: waiting there for queued blocks could
    wait for the very thread that waits."""
    return threading.current_thread().name.startswith(_PREFIX)


def _executor(n: int) -> ThreadPoolExecutor:
    """The process's pool of ``n - 1`` workers (the caller is the n-th thread)."""
    global _pool, _pool_pid, _pool_size
    pid = os.getpid()
    with _lock:
        if _pool is None or _pool_pid != pid or _pool_size != n - 1:
            if _pool is not None and _pool_pid == pid:
                _pool.shutdown(wait=False)  # MESHGEN_THREADS changed
            # a pool inherited through fork() has no threads: it is dropped, not shut down
            _pool = ThreadPoolExecutor(max_workers=n - 1, thread_name_prefix=_PREFIX)
            _pool_pid, _pool_size = pid, n - 1
        return _pool


def pair(first: Callable[[], T], second: Callable[[], U]) -> tuple[T, U]:
    """``(first(), second())``, with ``first`` on a pool thread when there are two or more.

    The two must not write to shared arrays. An exception of either is raised here, after
    both have finished (``first``'s when both fail).
    """
    n = threads()
    if n < 2 or _serial():
        return first(), second()
    try:
        fut = _executor(n).submit(first)
    except RuntimeError:  # no thread could be started (an address-space cap, say): serially
        return first(), second()
    try:
        b = second()
    finally:
        a = fut.result()  # wait even if second() failed: first() may still use the inputs
    return a, b


def map_rows(fn: Callable[..., Any], x: np.ndarray, *args: Any, block: int | None = None) -> Any:
    """``fn(x, *args)`` computed block by block of ``block`` rows of ``x`` and concatenated.

    ``fn`` must treat rows independently. Its result may be an array (concatenated along
    axis 0), a tuple of arrays and None, or a dataclass of those (field by field).

    block : rows per block (default :data:`BLOCK`)
    """
    if x.shape[0] <= (BLOCK if block is None else block):
        return fn(x, *args)  # one block: no overhead for one point (a per-point callback)
    return map_blocks(fn, (x,), *args, block=block)


def map_blocks(
    fn: Callable[..., Any], arrays: Sequence[np.ndarray], *args: Any, block: int | None = None
) -> Any:
    """:func:`map_rows` over several arrays of one length: ``fn(*blocks, *args)`` with the same
    rows of every array in ``arrays``."""
    block = BLOCK if block is None else block
    m = arrays[0].shape[0]
    if any(a.shape[0] != m for a in arrays):
        raise ValueError(f"map_blocks needs arrays of one length, got {[len(a) for a in arrays]}")
    if m <= block:
        return fn(*arrays, *args)
    starts = range(0, m, block)

    def part(a: int) -> Any:
        return fn(*(arr[a : a + block] for arr in arrays), *args)

    n = threads()
    if n < 2 or _serial():
        return _concat([part(a) for a in starts])
    # the caller and n - 1 pool threads take the next block until none is left; each result
    # goes to its block's slot, so the order is the blocks' whatever thread computed them
    parts: list[Any] = [None] * len(starts)
    taken = iter(range(len(starts)))
    lock = threading.Lock()

    def work() -> None:
        while True:
            with lock:
                i = next(taken, None)
            if i is None:
                return
            parts[i] = part(starts[i])

    pool = _executor(n)
    futs: list[Future] = []
    try:
        for _ in range(min(n, len(starts)) - 1):
            futs.append(pool.submit(work))
    except RuntimeError:
        pass  # no (more) threads could be started: the caller takes the blocks left
    try:
        work()
    finally:
        for fut in futs:
            fut.result()
    return _concat(parts)


def _concat(parts: Sequence[Any]) -> Any:
    first = parts[0]
    if first is None:
        return None
    if isinstance(first, np.ndarray):
        return np.concatenate(parts, axis=0)
    if isinstance(first, tuple):
        return tuple(_concat([p[i] for p in parts]) for i in range(len(first)))
    if is_dataclass(first):
        return replace(
            first, **{f.name: _concat([getattr(p, f.name) for p in parts]) for f in fields(first)}
        )
    raise TypeError(f"map_rows cannot concatenate results of type {type(first).__name__}")
