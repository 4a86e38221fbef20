"""`meshgen serve` on its embedded Redis (MESHGEN_REDIS_URL unset): the README's curl example,
persistence across a crash and a restart, clean stop, refusal of an open non-loopback bind."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time

import httpx
import meshio

from tests.conftest import SAMPLE
from tests.service.conftest import serve_env, start_serve, wait_ready
from tests.svc_helpers import ROOT, alive, children, wait_for
from worker.embedded import free_port

README = (ROOT / "README.md").read_text()


def curl_example() -> str:
    block = README.split("<!-- curl:start -->")[1].split("<!-- curl:end -->")[0]
    return block.split("```sh")[1].split("```")[0]


def redis_child(proc) -> int:
    pids = [p for p in children(proc.pid) if "redis-server" in _cmd(p)]
    assert len(pids) == 1, [_cmd(p) for p in children(proc.pid)]
    return pids[0]


def _cmd(pid: int) -> str:
    try:
        return open(f"/proc/{pid}/cmdline", "rb").read().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def test_readme_curl_example_on_embedded_redis(tmp_path):
    env = serve_env(tmp_path / "data", None)
    assert "MESHGEN_REDIS_URL" not in env
    port = free_port()
    proc = start_serve(env, port, workers=1)
    try:
        wait_ready(f"http://127.0.0.1:{port}", proc)
        redis_pid = redis_child(proc)
        script = curl_example().replace("127.0.0.1:8000", f"127.0.0.1:{port}")
        out = subprocess.run(
            ["bash", "-euo", "pipefail", "-c", script],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert out.returncode == 0, out.stderr
        assert '"state":"succeeded"' in out.stdout
        mesh = meshio.read(tmp_path / "ball.vtu")
        assert len(mesh.cells_dict["tetra"]) > 0
        tri = next(i for i, b in enumerate(mesh.cells) if b.type == "triangle")
        tags = mesh.cell_data["boundary_id"][tri] if "boundary_id" in mesh.cell_data else None
        assert tags is not None and len(tags) == len(mesh.cells[tri].data) and tags.min() >= 1
        assert (tmp_path / "data" / "redis" / "appendonlydir").is_dir() or list(
            (tmp_path / "data" / "redis").glob("*.aof")
        )
        t0 = time.monotonic()
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        proc.wait(20)
        assert time.monotonic() - t0 < 15
        assert not alive(redis_pid)  # no orphaned redis-server
    finally:
        if proc.poll() is None:
            proc.kill()


def test_accepted_jobs_survive_a_crash_and_restart(tmp_path):
    """R8: jobs accepted by a service without workers survive a SIGKILL of the service (the
    embedded Redis goes down with it, append-only on) and are meshed after the restart."""
    env = serve_env(tmp_path / "data", None)
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = start_serve(env, port, workers=0)
    try:
        wait_ready(url, proc, workers=False)
        redis_pid = redis_child(proc)
        ids = [httpx.post(url + "/v1/jobs", json=SAMPLE).json()["id"] for _ in range(5)]
        time.sleep(1.5)  # appendfsync everysec
        proc.send_signal(signal.SIGKILL)
        proc.wait(5)
        wait_for(lambda: not alive(redis_pid), 5, what="the embedded redis-server to stop")
        proc = start_serve(env, port, workers=1)
        wait_ready(url, proc)

        def all_done():
            states = [httpx.get(f"{url}/v1/jobs/{i}").json()["state"] for i in ids]
            return states if all(s == "succeeded" for s in states) else None

        wait_for(all_done, 90, 0.5, "the 5 accepted jobs")
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            proc.wait(20)


def test_refuses_open_non_loopback_bind(tmp_path):
    env = serve_env(tmp_path / "data", None)
    proc = subprocess.run(
        [sys.executable, "-m", "service.cli", "serve", "--host", "0.0.0.0", "--port", "1"],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 2
    assert "refusing to listen on 0.0.0.0 without API keys" in proc.stderr


def test_readme_lists_every_setting():
    from worker.settings import Settings

    table = README.split("<!-- env:start -->")[1].split("<!-- env:end -->")[0]
    listed = set(re.findall(r"`(MESHGEN_[A-Z_]+)`", table))
    assert listed == {"MESHGEN_" + name.upper() for name in Settings.model_fields}
    assert 'pip install -e ".[test]" && python -m pytest' in README
    assert "pip install -e . && meshgen serve" in README


def test_redis_down_gives_503_with_retry_after(tmp_path):
    """R7 (the API side): with the job store unreachable a submission gets 503 + Retry-After,
    never a 500, and /readyz says not ready while /healthz stays up."""
    env = serve_env(tmp_path / "data", f"redis://127.0.0.1:{free_port()}/0")
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    proc = start_serve(env, port, workers=0)
    try:
        wait_ready(url, proc, workers=False)
        r = httpx.post(url + "/v1/jobs", json=SAMPLE, timeout=30)
        assert r.status_code == 503 and r.headers["retry-after"]
        assert r.headers["content-type"] == "application/problem+json"
        assert httpx.get(url + "/readyz", timeout=30).status_code == 503
    finally:
        proc.send_signal(signal.SIGINT)
        proc.wait(20)
