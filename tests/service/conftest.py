"""A running service for the API tests: ``meshgen serve`` as a subprocess (uvicorn, two real RQ
worker processes) on the session's Redis, with two tenants' API keys."""

from __future__ import annotations

import subprocess
import sys
import time
import uuid
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from tests.svc_helpers import ROOT, stop
from worker.embedded import free_port

WEBHOOK_SECRET = "test-webhook-secret"


@dataclass
class Stack:
    url: str
    keys: dict[str, str]
    env: dict[str, str]
    data_dir: Path
    proc: subprocess.Popen

    def client(self, tenant: str = "acme", **kw) -> httpx.Client:
        headers = {"Authorization": f"Bearer {self.keys[tenant]}"} if tenant else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=60, **kw)


def serve_env(data_dir: Path, redis_url: str | None, **extra: str) -> dict[str, str]:
    import os

    tag = uuid.uuid4().hex[:10]
    env = {k: v for k, v in os.environ.items() if not k.startswith("MESHGEN_")}
    env.update(
        MESHGEN_DATA_DIR=str(data_dir),
        MESHGEN_QUEUE=f"q-{tag}",
        MESHGEN_KEY_PREFIX=f"t-{tag}",
        MESHGEN_PROGRESS_INTERVAL_S="0.2",
        MESHGEN_MONITORING_INTERVAL_S="2",
        MESHGEN_HEARTBEAT_GRACE_S="5",
        MESHGEN_REAPER_INTERVAL_S="1",
        MESHGEN_CANCEL_GRACE_S="3",
        MESHGEN_WORKER_TTL_S="20",
        OPENBLAS_NUM_THREADS="1",
        PYTHONPATH=str(ROOT),
    )
    if redis_url:
        env["MESHGEN_REDIS_URL"] = redis_url
    env.update(extra)
    return env


def start_serve(env: dict[str, str], port: int, workers: int = 2, host: str = "127.0.0.1"):
    cmd = [
        sys.executable,
        "-m",
        "service.cli",
        "serve",
        "--host",
        host,
        "--port",
        str(port),
        "--workers",
        str(workers),
    ]
    return subprocess.Popen(cmd, env=env, cwd=ROOT)


def wait_ready(url: str, proc: subprocess.Popen, timeout: float = 240, workers: bool = True):
    """Wait for ``/readyz`` (``/healthz`` without workers). On a fresh install the workers'
    warm-up compiles every numba kernel before the cache exists: 56 s on 2 cores in a fresh
    clone and venv, with the Bowyer-Watson backend's kernels among them (the 60 s this waited
    before was too short for that first start)."""
    deadline = time.monotonic() + timeout
    path = "/readyz" if workers else "/healthz"
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"meshgen serve exited with {proc.returncode}")
        try:
            if httpx.get(url + path, timeout=2).status_code == 200:
                return
        except httpx.TransportError:
            pass
        time.sleep(0.2)
    raise AssertionError("meshgen serve did not become ready")


@pytest.fixture(scope="session")
def stack(redis_url, tmp_path_factory):
    from service.auth import create_key

    data_dir = tmp_path_factory.mktemp("service") / "data"
    keys = {t: create_key(data_dir / "api_keys.json", t)[1] for t in ("acme", "globex")}
    env = serve_env(
        data_dir,
        redis_url,
        MESHGEN_MAX_BODY_BYTES="65536",
        MESHGEN_RQ_RESULT_TTL_S="1",
        MESHGEN_MAX_VERTICES="200000",
        MESHGEN_WEBHOOK_HOSTS="127.0.0.1",
        MESHGEN_WEBHOOK_SECRET=WEBHOOK_SECRET,
    )
    port = free_port()
    proc = start_serve(env, port)
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc)
        yield Stack(url, keys, env, data_dir, proc)
    finally:
        proc.send_signal(2)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            stop([proc])
