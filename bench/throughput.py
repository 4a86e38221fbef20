"""Throughput of small jobs (issue 6): `meshgen serve --workers 1` against `--workers 2`.

Usage::

    python bench/throughput.py                    # 20 jobs of D2 at h = 0.2, 1 then 2 workers
    python bench/throughput.py -n 30 --repeats 2  # 1, 2, 1, 2 workers (alternating)
    python bench/throughput.py --workers 2 -n 4 --no-write   # a quick look, nothing written
    python bench/throughput.py --rewrite          # rewrite the section from --json

Each run starts its own ``meshgen serve --workers W`` on the embedded Redis in a temporary data
directory (or on ``MESHGEN_REDIS_URL`` when set, with a queue and key prefix of its own), waits
until ``/readyz`` counts W workers, lets every worker mesh one warm-up job (not counted), then
submits N jobs over real HTTP (``POST /v1/jobs``, the case's job with ``sizing.h`` set and seed
i, so no two are equal) as fast as the API takes them and long-polls each to its end. Jobs per
minute are counted from the first submission to the last ``finished_at`` of the job records.
The rate limit and the active-job quota are turned off for the run (they would throttle the
submissions, not the workers). The ratio is two workers' jobs/min over one's (acceptance of
issue 6: >= 1.7); with ``--repeats`` the runs alternate 1, 2, 1, 2, ... and the medians are
compared. The load average before and after each run is recorded: the machine's cores are
shared.

Results: the section between ``<!-- throughput:start -->`` and ``<!-- throughput:end -->`` of
``bench/RESULTS.md``, raw figures in ``bench/throughput.json``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BENCH = ROOT.parent / "shared" / "bench"
DEFAULT_OUT = ROOT / "bench" / "RESULTS.md"
DEFAULT_JSON = ROOT / "bench" / "throughput.json"
SECTION = "throughput"
TARGET_RATIO = 1.7  # acceptance of issue 6


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"bench_{name}", ROOT / "bench" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def make_job(base: dict, h: float, seed: int) -> dict:
    job = json.loads(json.dumps(base))
    job["sizing"]["h"] = h
    job.setdefault("options", {})["seed"] = seed
    return job


def _ts(iso: str) -> float:
    return datetime.fromisoformat(iso.replace("Z", "+00:00")).timestamp()


def jobs_per_min(n: int, t_first_submit: float, t_last_finish: float) -> float:
    return 60.0 * n / (t_last_finish - t_first_submit)


class Server:
    """``meshgen serve --workers W`` on a free port and its own data directory."""

    def __init__(self, workers: int):
        self.workers = workers
        self.tmp = tempfile.TemporaryDirectory()
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = s.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = Path(self.tmp.name) / "serve.log"
        env = {
            **os.environ,
            "MESHGEN_DATA_DIR": self.tmp.name,
            "MESHGEN_KEY_PREFIX": f"tput{self.port}",
            "MESHGEN_QUEUE": f"tput-{self.port}",
            "MESHGEN_RATE_LIMIT_PER_MIN": "0",
            "MESHGEN_MAX_ACTIVE_JOBS": "0",
        }
        cmd = [sys.executable, "-m", "service.cli", "serve", "--port", str(self.port)]
        cmd += ["--workers", str(workers)]
        self._logf = self.log.open("w")
        self.proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stderr=self._logf, stdout=self._logf)

    def wait_ready(self, timeout: float = 180.0) -> None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"meshgen serve exited: {self.log.read_text()[-2000:]}")
            try:
                r = httpx.get(self.url + "/readyz", timeout=2)
                if r.status_code == 200 and r.json().get("workers", 0) >= self.workers:
                    return
            except httpx.TransportError:
                pass
            time.sleep(0.3)
        raise RuntimeError(f"not ready after {timeout:.0f} s")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._logf.close()
        self.tmp.cleanup()


def submit_and_wait(c: httpx.Client, jobs: list[dict], t_max: float = 3600.0) -> list[dict]:
    """Submit every job (sequentially, as fast as the API answers), then long-poll all."""
    ids = []
    t_sub = []
    for j in jobs:
        t_sub.append(time.time())
        r = c.post("/v1/jobs", json=j)
        if r.status_code != 202:
            raise RuntimeError(f"submit: {r.status_code} {r.text[:300]}")
        ids.append(r.json()["id"])

    def wait(job_id: str) -> dict:
        t_end = time.monotonic() + t_max
        while True:
            doc = c.get(f"/v1/jobs/{job_id}", params={"wait": 30}, timeout=60).json()
            if doc.get("done") or time.monotonic() > t_end:
                return doc

    with ThreadPoolExecutor(max_workers=min(8, len(ids))) as ex:
        docs = list(ex.map(wait, ids))
    for d, t in zip(docs, t_sub, strict=True):
        d["_submitted"] = t
    return docs


def run_once(workers: int, n: int, base: dict, h: float, log) -> dict:
    """One throughput run: a fresh service with W workers, warm-up, N jobs."""
    srv = Server(workers)
    load_before = os.getloadavg()[0]
    try:
        t0 = time.monotonic()
        srv.wait_ready()
        log(f"  {workers} worker(s) ready after {time.monotonic() - t0:.1f} s")
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            warm = submit_and_wait(c, [make_job(base, h, 10_000 + k) for k in range(workers)])
            if any(d["state"] != "succeeded" for d in warm):
                raise RuntimeError(f"warm-up: {[d['state'] for d in warm]}")
            load_before = os.getloadavg()[0]
            docs = submit_and_wait(c, [make_job(base, h, i) for i in range(n)])
    finally:
        srv.stop()
    states = [d["state"] for d in docs]
    ok = [d for d in docs if d["state"] == "succeeded"]
    t_first = min(d["_submitted"] for d in docs)
    t_last = max(_ts(d["finished_at"]) for d in docs if d.get("finished_at"))
    runs = [d["timings"]["run_s"] for d in ok if d["timings"]["run_s"] is not None]
    return {
        "workers": workers,
        "n": n,
        "succeeded": len(ok),
        "states": {s: states.count(s) for s in set(states)},
        "span_s": t_last - t_first,
        "jobs_per_min": jobs_per_min(len(ok), t_first, t_last),
        "run_s_median": statistics.median(runs) if runs else None,
        "run_s_min": min(runs) if runs else None,
        "run_s_max": max(runs) if runs else None,
        "submit_span_s": max(d["_submitted"] for d in docs) - t_first,
        "load_before": load_before,
        "load_after": os.getloadavg()[0],
        "date": f"{datetime.now(UTC):%Y-%m-%d %H:%M:%S} UTC",
    }


def summarize(runs: list[dict]) -> dict:
    by = {w: [r["jobs_per_min"] for r in runs if r["workers"] == w] for w in (1, 2)}
    med = {w: statistics.median(v) if v else None for w, v in by.items()}
    ratio = med[2] / med[1] if med[1] and med[2] else None
    return {"median_jobs_per_min": med, "ratio": ratio}


def table(data: dict) -> str:
    meta, runs, s = data["meta"], data["runs"], data["summary"]
    lines = [
        f"<!-- {SECTION}:start -->",
        "## Throughput of small jobs, one worker against two (issue 6)",
        "",
        f"`python bench/throughput.py -n {data['n']}` ({meta['date']}, commit "
        f"{meta['commit']}): {data['n']} jobs of {data['case']} at h = {data['h']:g} "
        "(seeds 0..n-1) per run, submitted over HTTP to a fresh `meshgen serve --workers W` "
        "on the embedded Redis after one warm-up job per worker; jobs/min from the first "
        f"submission to the last `finished_at`. Machine: {meta['machine']}; its "
        f"{meta['cores']} cores are shared with other agents' runs, so the load average is "
        "given per run (1-minute, before the timed jobs / after them).",
        "",
        "| run | workers | jobs ok | span s | jobs/min | job run s (median, min-max) | "
        "load before / after |",
        "|---|---|---|---|---|---|---|",
    ]
    for i, r in enumerate(runs, 1):
        rs = (
            f"{r['run_s_median']:.1f} ({r['run_s_min']:.1f}-{r['run_s_max']:.1f})"
            if r["run_s_median"] is not None
            else "-"
        )
        lines.append(
            f"| {i} | {r['workers']} | {r['succeeded']}/{r['n']} | {r['span_s']:.1f} | "
            f"{r['jobs_per_min']:.1f} | {rs} | {r['load_before']:.1f} / {r['load_after']:.1f} |"
        )
    med = s["median_jobs_per_min"]
    lines.append("")
    if s["ratio"] is not None:
        verdict = "met" if s["ratio"] >= TARGET_RATIO else "NOT met"
        lines.append(
            f"Median jobs/min: one worker {med['1']:.1f}, two workers {med['2']:.1f}; ratio "
            f"two / one = {s['ratio']:.2f} (acceptance >= {TARGET_RATIO}: {verdict})."
        )
    loads = [x for r in runs for x in (r["load_before"], r["load_after"])]
    if loads and min(loads) > meta["cores"]:
        lines.append(
            f"The load average stayed above the {meta['cores']} cores in every run "
            f"({min(loads):.1f}-{max(loads):.1f}): the second worker competed with other "
            "processes for a core, so this ratio understates an idle machine's and is no verdict "
            "on the workers."
        )
    if data.get("note"):
        lines.append(data["note"])
    lines += ["", "Raw figures: `bench/throughput.json`.", f"<!-- {SECTION}:end -->"]
    return "\n".join(lines)


def _meta() -> dict:
    run = _load("run")
    return {
        "date": f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC",
        "commit": run.commit(),
        "machine": run.machine(),
        "cores": os.cpu_count(),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=20, help="timed jobs per run")
    ap.add_argument("--case", default="D2")
    ap.add_argument("--h", type=float, default=0.2)
    ap.add_argument("--repeats", type=int, default=1, help="pairs of runs (1 then 2 workers)")
    ap.add_argument("--workers", type=int, choices=(1, 2), help="one run with W workers only")
    ap.add_argument("--bench-dir", type=Path, default=DEFAULT_BENCH)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--json", type=Path, default=DEFAULT_JSON)
    ap.add_argument("--append", action="store_true", help="add the runs to those in --json")
    ap.add_argument("--note", default="", help="a sentence added under the table")
    ap.add_argument("--no-write", action="store_true", help="print, write nothing")
    ap.add_argument("--rewrite", action="store_true", help="rewrite the section from --json")
    args = ap.parse_args(argv)
    log = lambda s: print(s, file=sys.stderr, flush=True)
    write_section = _load("compare").write_section
    if args.rewrite:
        data = json.loads(args.json.read_text())
        write_section(args.out, SECTION, table(data))
        return 0
    base = json.loads((args.bench_dir / f"{args.case}.json").read_text())
    order = [args.workers] if args.workers else [1, 2] * args.repeats
    runs = []
    if args.append and args.json.exists():
        runs = json.loads(args.json.read_text())["runs"]
    for w in order:
        log(f"{w} worker(s), {args.n} jobs of {args.case} at h = {args.h:g}:")
        r = run_once(w, args.n, base, args.h, log)
        log(
            f"  {r['succeeded']}/{r['n']} in {r['span_s']:.1f} s: {r['jobs_per_min']:.1f} "
            f"jobs/min (load {r['load_before']:.1f} / {r['load_after']:.1f})"
        )
        runs.append(r)
    summary = summarize(runs)
    summary["median_jobs_per_min"] = {str(k): v for k, v in summary["median_jobs_per_min"].items()}
    data = {
        "case": args.case,
        "h": args.h,
        "n": args.n,
        "meta": _meta(),
        "note": args.note,
        "runs": runs,
        "summary": summary,
    }
    print(table(data))
    if not args.no_write:
        args.json.write_text(json.dumps(data, indent=1, default=float))
        write_section(args.out, SECTION, table(data))
        log(f"wrote {args.out} and {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
