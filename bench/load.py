"""Load run of the job API: N submissions at concurrency C on loopback, submit latency.

Usage::

    python bench/load.py                       # 200 submissions at concurrency 20
    python bench/load.py -n 1000 -c 100

Starts ``meshgen serve --workers 0`` on the embedded Redis in a temporary data directory (or on
``MESHGEN_REDIS_URL`` when set), so only the submission path is measured: parse, validation,
pre-flight estimate, record and enqueue. ``GET /healthz`` is timed in the same run as the floor
of the HTTP stack. The figures go to stdout and into ``bench/RESULTS.md`` between the
``load:start``/``load:end`` markers.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
START, END = "<!-- load:start -->", "<!-- load:end -->"


def job(seed: int) -> dict:
    return {
        "version": 1,
        "domain": {"type": "sphere", "center": [0, 0, 0], "radius": 1, "name": "ball"},
        "sizing": {"h": 0.25},
        "options": {"seed": seed},
    }


def pct(values: list[float], q: float) -> float:
    values = sorted(values)
    k = min(len(values) - 1, max(0, round(q / 100 * len(values) + 0.5) - 1))
    return values[k]


async def run(url: str, n: int, conc: int) -> dict:
    sem = asyncio.Semaphore(conc)
    lat: list[float] = []
    health: list[float] = []
    codes: dict[int, int] = {}
    limits = httpx.Limits(max_connections=conc + 5, max_keepalive_connections=conc + 5)
    async with httpx.AsyncClient(base_url=url, timeout=30, limits=limits) as c:
        for _ in range(5):  # warm-up, not counted
            await c.post("/v1/jobs", json=job(0))

        async def one(i: int) -> None:
            async with sem:
                t0 = time.perf_counter()
                r = await c.post("/v1/jobs", json=job(i))
                lat.append(time.perf_counter() - t0)
                codes[r.status_code] = codes.get(r.status_code, 0) + 1
                t0 = time.perf_counter()
                await c.get("/healthz")
                health.append(time.perf_counter() - t0)

        t_all = time.perf_counter()
        await asyncio.gather(*(one(i) for i in range(n)))
        wall = time.perf_counter() - t_all
    return {"lat": lat, "health": health, "codes": codes, "wall": wall}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("-n", type=int, default=200)
    ap.add_argument("-c", type=int, default=20)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "RESULTS.md")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        env = {
            **os.environ,
            "MESHGEN_DATA_DIR": tmp,
            "MESHGEN_KEY_PREFIX": "bench",
            "MESHGEN_QUEUE": f"bench-{port}",
            # the submission path is measured, not the per-tenant limits
            "MESHGEN_RATE_LIMIT_PER_MIN": "0",
            "MESHGEN_MAX_ACTIVE_JOBS": "0",
        }
        cmd = [sys.executable, "-m", "service.cli", "serve", "--port", str(port), "--workers", "0"]
        proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stderr=subprocess.DEVNULL)
        url = f"http://127.0.0.1:{port}"
        try:
            for _ in range(200):
                try:
                    if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                        break
                except httpx.TransportError:
                    time.sleep(0.1)
            res = asyncio.run(run(url, args.n, args.c))
        finally:
            proc.send_signal(signal.SIGINT)
            proc.wait(30)
    lat, health = [x * 1000 for x in res["lat"]], [x * 1000 for x in res["health"]]
    rows = [
        ("submit POST /v1/jobs", lat),
        ("GET /healthz (same run)", health),
    ]
    load = os.getloadavg()[0]
    lines = [
        START,
        f"Load run ({datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.node()}, "
        f"{os.cpu_count()} cores, load average {load:.1f} at the end): {args.n} submissions at "
        f"concurrency {args.c} on loopback, `meshgen serve --workers 0` on the embedded Redis, "
        f"`python bench/load.py -n {args.n} -c {args.c}`. Status codes: "
        + ", ".join(f"{k}: {v}" for k, v in sorted(res["codes"].items()))
        + f"; {args.n / res['wall']:.0f} submissions/s.",
        "",
        "| request | p50 ms | p99 ms | max ms | mean ms |",
        "|---|---|---|---|---|",
    ]
    for name, v in rows:
        lines.append(
            f"| {name} | {pct(v, 50):.1f} | {pct(v, 99):.1f} | {max(v):.1f} | "
            f"{statistics.fmean(v):.1f} |"
        )
    target = "met" if pct(lat, 99) < 200 else "NOT met"
    lines += ["", f"Target p99 submit latency < 200 ms: {target}.", END]
    block = "\n".join(lines)
    print(block)
    text = args.out.read_text() if args.out.exists() else "# Benchmark results\n"
    if START in text and END in text:
        head, rest = text.split(START, 1)
        text = head + block + rest.split(END, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n## Job service load run\n\n" + block + "\n"
    args.out.write_text(text)


if __name__ == "__main__":
    main()
