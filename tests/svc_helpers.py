"""Helpers of the service tests: worker processes, polling, process trees."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]


def sphere_job(h: float, max_iterations: int) -> dict:
    """The unit ball at size ``h``, at most ``max_iterations`` iterations, VTU out."""
    return {
        "version": 1,
        "domain": {"type": "sphere", "center": [0, 0, 0], "radius": 1.0, "name": "ball"},
        "sizing": {"h": h},
        "options": {"max_iterations": max_iterations},
        "outputs": ["vtu"],
    }


MEDIUM = sphere_job(0.18, 60)
"""A job of a few seconds with many progress events."""

LONG = sphere_job(0.1, 2000)
"""A job of a minute or more, for cancel and kill tests."""


def env_of(settings, **extra: str) -> dict[str, str]:
    env = {**os.environ, **settings.environ(), "OPENBLAS_NUM_THREADS": "1", **extra}
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def start_workers(settings, n: int) -> list[subprocess.Popen]:
    return [
        subprocess.Popen([sys.executable, "-m", "worker"], env=env_of(settings), cwd=ROOT)
        for _ in range(n)
    ]


def stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGKILL)
    for p in procs:
        p.wait(10)


def wait_for(cond: Callable[[], Any], timeout: float, every: float = 0.1, what: str = "") -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what or cond}")
        time.sleep(every)


def children(pid: int) -> list[int]:
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(x) for x in text.split()]


def alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def busy_worker(procs: list[subprocess.Popen]) -> tuple[subprocess.Popen, int] | None:
    """The worker process with a work horse, and the horse's pid."""
    for p in procs:
        if p.poll() is None:
            kids = children(p.pid)
            if kids:
                return p, kids[0]
    return None
