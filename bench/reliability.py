"""Full profile of the reliability and security suite (issue 5, ``shared/RELIABILITY.md``).

Usage::

    python bench/reliability.py                    # everything, about 30 minutes on 2 cores
    python bench/reliability.py --only S1 R6       # some scenarios
    python bench/reliability.py --cases 200 --fuzz-seconds 60   # a shorter look

Runs, on the machine's Redis at 127.0.0.1:6379 when it answers (on a database of its own),
else on an embedded ``redis-server``:

- the CI profile's tests of ``tests/reliability`` (S2-S7, S12-S14, S16-S18, L1, R9, R10, R13),
  collecting the figure line each prints;
- at full size: S5's estimate accuracy (every reference shape of
  ``tests/reliability/shapes.py`` meshed, about 2 minutes), S1 (schemathesis, ``--cases``
  cases per operation, valid and schema-violating, plus ``--negative-cases``
  schema-violating job descriptions, a random seed), S9 (atheris for ``--fuzz-seconds``),
  R1/R2 (50 jobs, 5 kills), R6 and R8 (100 queued and 2 running jobs, every one run to its
  end), L1 (``bench/load.py -n 100 -c 100``, into a file of its own: the load section of
  RESULTS.md keeps ``bench/load.py``'s own run).

The figures go to stdout, into ``bench/RESULTS.md`` between ``<!-- reliability:start -->`` and
``<!-- reliability:end -->`` (``bench/run.py`` and ``bench/load.py`` keep that section), and
into the table of README.md's RELIABILITY section (between the same markers). Exit status 1
when a scenario failed.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
import traceback
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

START, END = "<!-- reliability:start -->", "<!-- reliability:end -->"

SCENARIOS = [
    (
        "R1",
        "SIGKILL of the work horse mid-job (in the 50-job storm)",
        "re-run <= 10 s, worker alive",
        "test_chaos.py::test_r1_r2_fifty_jobs_five_kills",
    ),
    (
        "R2",
        "50 jobs, 5 SIGKILLs of horse or whole worker",
        "50/50, one result set each, re-run <= 20 s",
        "test_chaos.py::test_r1_r2_fifty_jobs_five_kills",
    ),
    (
        "R6",
        "Redis SIGKILL + restart (AOF), 100 queued + 2 running",
        "100/100 survive, workers back <= 10 s",
        "test_chaos.py::test_r6_redis_sigkill_and_restart",
    ),
    (
        "R8",
        "`meshgen serve` + embedded Redis SIGKILLed, restarted",
        "100/100 survive, workers back <= 10 s after the restart, no orphan Redis",
        "test_chaos.py::test_r8_serve_restart_on_embedded_redis",
    ),
    (
        "R9",
        "job stuck in compiled code (numba loop holding the GIL)",
        "killed <= timeout + 15 s",
        "test_limits_worker.py::test_r9_job_stuck_in_compiled_code_is_killed",
    ),
    (
        "R10",
        "job far over its memory cap",
        "memory_limit <= 5 s, no retry, worker alive",
        "test_limits_worker.py::test_r10_memory_cap_fails_fast_with_cause",
    ),
    (
        "R13",
        "dependency failed / abandoned without retries",
        "failed <= reaper period + 5 s",
        "test_reaper.py",
    ),
    (
        "S1",
        "schemathesis, all checks, two tenants as peers",
        "0 5xx, 0 ST201, 0 BOLA",
        "test_fuzz_api.py::test_schemathesis_two_tenants",
    ),
    (
        "S2",
        "malformed JSON, wrong types, bool-as-int, extra fields",
        "100 % 4xx, <= 4 KiB, no echo",
        "test_inputs.py::test_s2_malformed_wrong_types_bools_extra_fields",
    ),
    (
        "S3",
        "NaN/Inf/1e308/-0/denormals at every number",
        "non-finite 422, 0 5xx, 0 NaN stored",
        "test_inputs.py::test_s3_non_finite_and_extreme_numbers",
    ),
    (
        "S4",
        "zero/negative sizes, empty bounds, h <= 0",
        "422 for 100 %",
        "test_inputs.py::test_s4_*",
    ),
    (
        "S5",
        "h with an estimate 10x the vertex cap; the estimate on 20+ reference shapes",
        "422 <= 50 ms, nothing enqueued; real / estimated vertices in [0.5, 2]",
        "test_inputs.py::test_s5_too_fine_h_is_refused_fast_and_not_enqueued, "
        "test_estimate_accuracy.py",
    ),
    (
        "S6",
        "CSG depth 33, JSON depth 10^3/10^5, 10^5 children",
        "422/400 <= 50 ms, RSS <= 50 MiB",
        "test_inputs.py::test_s6_depth_and_width",
    ),
    (
        "S7",
        "13 MiB / 130 MiB bodies, over-count soup",
        "413 <= 200 ms (chunked too), 422 <= 1 s",
        "test_inputs.py::test_s7_huge_arrays",
    ),
    (
        "S9",
        "atheris on the parser and validators",
        "0 crashes, 0 hangs > 1 s",
        "test_fuzz_spec.py (15 s)",
    ),
    (
        "S12",
        "40 path-traversal payloads on downloads",
        "0 served, 0 5xx",
        "test_access.py::test_s12_path_traversal_never_serves_a_file",
    ),
    (
        "S13",
        "100 of tenant A's ids used by tenant B",
        "404 for 100 %, same as a missing id",
        "test_access.py::test_s13_cross_tenant_ids_look_missing",
    ),
    (
        "S14",
        "keys in logs, Redis, files, responses",
        "0 plaintext keys, 401 for 100 % bad keys",
        "test_access.py::test_s14_no_plaintext_key_anywhere",
    ),
    (
        "S16",
        "100 submits from one key at 10/min, burst 20",
        "<= 20 (+refill) accepted, 429, 2nd key ok",
        "test_limits.py::test_rate_limit_429_and_second_key_unaffected, "
        "test_uploads_take_tokens_of_the_rate_limit",
    ),
    (
        "S17",
        "100 concurrent POSTs, one Idempotency-Key",
        "exactly 1 job, 100 same ids",
        "test_access.py::test_s17_concurrent_idempotent_submissions",
    ),
    (
        "S18",
        "active-job and stored-bytes quota",
        "429 quota, freed by cancel/delete/expiry",
        "test_limits.py::test_active_job_quota_*, test_stored_bytes_*, "
        "test_uploads_count_against_the_stored_bytes_quota",
    ),
    (
        "L1",
        "100 concurrent submissions on loopback",
        "0 errors; p99 < 1 s at c=100 (idle runner)",
        "test_access.py::test_l1_100_concurrent_submissions",
    ),
]
"""(id, what is done, pass criterion, the CI test in tests/reliability)."""

FIGURE = re.compile(r"((?:[SRL]\d+)(?:/[SRL]\d+)?): (.+)$")


def ci_figures(k: str | None = None) -> tuple[dict[str, str], int]:
    """Run the CI profile's tests (without the ones run at full size here); their figures."""
    cmd = [sys.executable, "-m", "pytest", "tests/reliability", "-q", "-s", "-p", "no:logging"]
    full = "not chaos and not fuzz_api and not fuzz_spec and not estimate_accuracy"
    cmd += ["-p", "no:warnings", "-k", k or full]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    figures: dict[str, str] = {}
    for line in proc.stdout.splitlines():
        m = FIGURE.search(line)
        if m:
            for sid in m.group(1).split("/"):
                figures.setdefault(sid, "")
                figures[sid] = (figures[sid] + "; " if figures[sid] else "") + m.group(2)
    tail = proc.stdout.strip().splitlines()[-1:] if proc.stdout.strip() else ["no output"]
    sys.stderr.write(f"CI-profile tests: {tail[0]}\n")
    if proc.returncode != 0:
        sys.stderr.write(proc.stdout[-6000:] + proc.stderr[-2000:])
    return figures, proc.returncode


class Env:
    """Redis and settings like the test fixtures (``tests/conftest.py``)."""

    def __init__(self, tmp: Path) -> None:
        from tests.conftest import _try_local

        self.tmp = tmp
        self.server = None
        url = os.environ.get("MESHGEN_REDIS_URL") or _try_local("redis://127.0.0.1:6379")
        if url is None:
            from worker.embedded import EmbeddedRedis

            self.server = EmbeddedRedis(tmp / "redis").start()
            url = self.server.url
        self.url = url

    def settings(self, name: str, **changes):
        from tests.conftest import ci_settings

        return ci_settings(self.url, self.tmp / name / "data", **changes)

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()


def s1(env: Env, cases: int, negative: int) -> str:
    from service.app import create_app
    from service.auth import create_key
    from tests.reliability.conftest import serve_app
    from tests.reliability.fuzzing import run_schemathesis
    from tests.reliability.test_fuzz_api import seeded_job
    from worker.embedded import free_port

    s = env.settings("s1", rate_limit_per_min=0, max_active_jobs=0, max_stored_mb=0,
                     max_vertices=10**15)  # fmt: skip
    keys = {t: create_key(s.keys_path, t)[1] for t in ("acme", "globex")}
    app = create_app(s, reaper=False)
    port = free_port()
    thread, server = serve_app(app, port)

    class Api:  # what seeded_job needs
        queue = app.state.queue
        settings = s

    try:
        job_id = seeded_job(Api)
        got = run_schemathesis(
            f"http://127.0.0.1:{port}", keys, env.tmp / "s1", cases, negative, job_id=job_id,
            seed=None,
        )  # fmt: skip
    finally:
        server.should_exit = True
        thread.join(10)
    failures = ", ".join(got["codes"]) or "0 failures"
    text = (
        f"{got['cases']} cases over {got['operations']} operations ({cases} per operation; the "
        f"two job-description operations valid only) + {got['negative_cases']} schema-violating "
        f"job descriptions, random seed, {got['seconds']:.0f} s: {failures}"
    )
    if got["codes"] or got["exit"]:
        raise AssertionError(text + "\n" + got["output"][-3000:])
    return text


def s5_estimate() -> str:
    """S5's second half: every reference shape meshed (``tests/reliability/shapes.py``)."""
    from tests.reliability.shapes import reference_jobs
    from tests.reliability.test_estimate_accuracy import check

    return check(reference_jobs())


def s9(seconds: int) -> str:
    from tests.reliability.test_fuzz_spec import run_fuzzer

    got = run_fuzzer(seconds)
    if got["exit"] != 0:
        raise AssertionError(got["output"])
    return f"{got['runs']} inputs in {got['seconds']} s: 0 crashes, 0 hangs over 1 s"


def r1_r2(env: Env) -> dict[str, str]:
    from redis import Redis

    from tests.reliability.chaos import kill_storm

    got = kill_storm(env.settings("r1"), Redis.from_url(env.url), n_jobs=50, kills=5)
    ok = got["succeeded"] == 50 and got["one_result_set"] == 50 and got["temp_files"] == 0
    ok = ok and all(t <= 10 for t in got["rerun_horse_s"])
    ok = ok and all(t <= 20 for t in got["rerun_worker_s"])
    text = (
        f"{got['succeeded']}/50 succeeded in {got['seconds']:.0f} s, {got['executions']} "
        f"executions, {got['one_result_set']}/50 with exactly one result set, {got['temp_files']} "
        "temp files"
    )
    r1 = "re-run after horse kills: " + ", ".join(f"{t:.1f} s" for t in got["rerun_horse_s"])
    r2 = "re-run after worker kills: " + ", ".join(f"{t:.1f} s" for t in got["rerun_worker_s"])
    if not ok:
        raise AssertionError(f"{text}; {r1}; {r2}")
    return {"R1": f"{r1}; worker alive", "R2": f"{text}; {r2}"}


def r6(env: Env) -> str:
    from tests.reliability.chaos import redis_restart

    got = redis_restart(env.settings("r6"), env.tmp / "r6", n_queued=100, n_running=2)
    text = (
        f"{got['survived']}/100 queued survived, workers resumed {got['resumed_after_s']:.1f} s "
        f"after the restart, {got['succeeded']}/102 succeeded (running ones: attempts "
        f"{got['running_attempts']})"
    )
    if got["survived"] != 100 or got["resumed_after_s"] > 10 or got["succeeded"] != 102:
        raise AssertionError(text)
    return text


def r8(env: Env) -> str:
    from tests.reliability.chaos import serve_restart

    got = serve_restart(env.tmp / "r8", n_queued=100, n_running=2)
    text = (
        f"{got['survived']}/100 queued survived, the API answered {got['restart_s']:.1f} s and "
        f"the workers resumed {got['resumed_after_s']:.1f} s after the restart of meshgen serve, "
        f"{got['succeeded']}/102 succeeded, orphaned redis-server: "
        f"{'yes' if got['orphan_redis'] else 'no'}"
    )
    bad = got["survived"] != 100 or got["resumed_after_s"] > 10 or got["succeeded"] != 102
    if bad or got["orphan_redis"]:
        raise AssertionError(text)
    return text


def l1(tmp: Path) -> str:
    """L1 through ``bench/load.py`` (its own section of RESULTS.md keeps its c=20 run)."""
    target = tmp / "load.md"
    proc = subprocess.run(
        [sys.executable, "bench/load.py", "-n", "100", "-c", "100", "--out", str(target)],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    out = proc.stdout
    codes = re.search(r"Status codes: ([^;]+);", out)
    row = re.search(r"\| submit POST /v1/jobs \| ([\d.]+) \| ([\d.]+) \|", out)
    health = re.search(r"\| GET /healthz \(same run\) \| ([\d.]+) \| ([\d.]+) \|", out)
    if proc.returncode != 0 or not (codes and row and health):
        raise AssertionError(out[-3000:] + proc.stderr[-2000:])
    text = (
        f"100 at concurrency 100 (`bench/load.py`, separate server process): {codes.group(1)}; "
        f"submit p50 {row.group(1)} ms, p99 {row.group(2)} ms; /healthz p99 {health.group(2)} ms"
    )
    if codes.group(1).strip() != "202: 100":
        raise AssertionError(text)
    return text


def write(figures: dict[str, str], failed: list[str], args, seconds: float) -> None:
    load = os.getloadavg()[0]
    head = (
        f"Reliability and security suite (`python bench/reliability.py`, "
        f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores, "
        f"load average {load:.1f} at the end, {seconds / 60:.0f} min): full profile with "
        f"{args.cases} schemathesis cases per operation (+ {args.negative_cases} violating job "
        f"descriptions), {args.fuzz_seconds} s of atheris, "
        "R6/R8 with every job run to its end; the other rows are the CI profile's tests."
    )
    out = args.out
    text = out.read_text() if out.exists() else "# Benchmark results\n"
    readme = args.readme
    rtext = readme.read_text() if readme.exists() else ""
    if args.only:
        # the other rows keep the figures of the last full run: say when each part was measured
        ids = ", ".join(sid for sid, *_ in SCENARIOS if sid in set(args.only))
        partial = (
            f" Partial run (`--only`, {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, load average "
            f"{load:.1f} at the end, {seconds / 60:.0f} min): {ids} measured again, the other "
            "rows are those of the full run."
        )
        old = text.split(START, 1)[1].split(END, 1)[0] if START in text and END in text else ""
        full = [ln for ln in old.splitlines() if ln.startswith("Reliability and security suite")]
        head = (full[0].split(" Partial run (")[0] if full else "") + partial
        oldnote = rtext.split(START, 1)[1].split(END, 1)[0] if START in rtext else ""
        notes = [ln for ln in oldnote.splitlines() if ln.startswith("Last full run")]
        note = (notes[0].split(" Last partial run")[0] if notes else "") + (
            f" Last partial run ({ids}): {datetime.now(UTC):%Y-%m-%d}, load average {load:.1f}."
        )
    else:
        note = f"Last full run: {datetime.now(UTC):%Y-%m-%d}, load average {load:.1f}."
    # the heading is inside the markers, so bench/run.py keeps the section whole
    lines = [
        START,
        "## Reliability and security suite (issue 5)",
        "",
        head,
        "",
        "| id | scenario | pass criterion | measured | result |",
        "|---|---|---|---|---|",
    ]
    for sid, what, criterion, _test in SCENARIOS:
        got = figures.get(sid, "not run")
        verdict = "FAIL" if sid in failed else ("pass" if sid in figures else "-")
        lines.append(f"| {sid} | {what} | {criterion} | {got} | {verdict} |")
    lines.append(END)
    block = "\n".join(lines)
    print(block)
    if START in text and END in text:
        before, rest = text.split(START, 1)
        text = before + block + rest.split(END, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + block + "\n"
    out.write_text(text)
    if readme.exists():
        rows = [
            "| id | scenario | pass criterion | last measured | CI test (`tests/reliability/`) |",
            "|---|---|---|---|---|",
        ]
        for sid, what, criterion, test in SCENARIOS:
            got = figures.get(sid, "not run")
            mark = " (**FAIL**)" if sid in failed else ""
            rows.append(f"| {sid} | {what} | {criterion} | {got}{mark} | `{test}` |")
        if START in rtext and END in rtext:
            before, rest = rtext.split(START, 1)
            body = f"\n{note.strip()}\n\n" + "\n".join(rows) + "\n"
            rtext = before + START + body + END + rest.split(END, 1)[1]
            readme.write_text(rtext)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", help="scenario ids (default: all)")
    ap.add_argument("--cases", type=int, default=1000, help="schemathesis cases per operation")
    ap.add_argument(
        "--negative-cases",
        type=int,
        default=200,
        help="schema-violating job descriptions per operation (1000 ran over 15 minutes)",
    )
    ap.add_argument("--fuzz-seconds", type=int, default=600)
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "RESULTS.md")
    ap.add_argument("--readme", type=Path, default=ROOT / "README.md")
    args = ap.parse_args()
    want = set(args.only or [s[0] for s in SCENARIOS])
    t0 = time.monotonic()
    figures: dict[str, str] = {}
    failed: list[str] = []
    old = args.out.read_text() if args.out.exists() else ""
    for line in old.split(START, 1)[-1].split(END, 1)[0].splitlines() if START in old else []:
        cells = [c.strip() for c in line.strip("|").split("|")]
        if len(cells) == 5 and cells[0] in {s[0] for s in SCENARIOS} and cells[3] != "not run":
            figures[cells[0]] = cells[3]  # keep the last figures of the scenarios not run now
    with tempfile.TemporaryDirectory(prefix="meshgen-reliability-") as tmp:
        env = Env(Path(tmp))
        try:
            ci_ids = want & {"S2", "S3", "S4", "S5", "S6", "S7", "S12", "S13", "S14", "S16", "S17",
                             "S18", "R9", "R10", "R13", "L1"}  # fmt: skip
            if ci_ids:
                got, code = ci_figures()
                for sid in ci_ids:
                    if sid in got:
                        figures[sid] = got[sid]
                if code != 0:
                    failed.append("CI")
            too_fine = figures.get("S5", "")  # the CI test's figure (this run's or the last)
            too_fine = too_fine.split("; real / estimated vertex count")[0]
            runs = [
                ("S5", lambda: "; ".join(f for f in (too_fine, s5_estimate()) if f)),
                ("S1", lambda: s1(env, args.cases, args.negative_cases)),
                ("S9", lambda: s9(args.fuzz_seconds)),
                ("R1", lambda: r1_r2(env)),
                ("R6", lambda: r6(env)),
                ("R8", lambda: r8(env)),
                ("L1", lambda: l1(env.tmp)),
            ]
            for sid, run in runs:
                if sid not in want:
                    continue
                sys.stderr.write(f"{sid} ...\n")
                try:
                    got = run()
                    if isinstance(got, dict):
                        figures.update(got)
                    else:
                        figures[sid] = got
                except Exception as exc:  # a failed scenario is reported, the rest go on
                    traceback.print_exc()
                    failed.append(sid)
                    figures[sid] = f"FAILED: {str(exc).splitlines()[0][:200]}"
                sys.stderr.write(f"{sid}: {figures.get(sid, '')}\n")
        finally:
            env.close()
    write(figures, failed, args, time.monotonic() - t0)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
