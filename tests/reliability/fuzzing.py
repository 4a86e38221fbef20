"""S1: schemathesis against the OpenAPI document of a running API, with two tenants' keys.

:func:`run_schemathesis` runs the schemathesis command line (``python -m schemathesis.cli``)
in subprocesses against ``url``: the fuzzing and stateful phases (the stateful one follows the
OpenAPI links from ``createJob`` to the operations on a job), every check, and a Web Fuzzing
Commons auth file naming both tenants as peers, so ``object_level_authorization`` replays one
tenant's reads with the other's key (BOLA). The read operations on a job are pointed at a job
of the first tenant that has results (``job_id``), the others draw ids at random.

Two passes: every operation with schema-valid and schema-violating data (``cases`` each), but
the two operations that take a job description with valid data only; then those two with
``negative_cases`` schema-violating descriptions in the fuzzing phase alone. (Mixing both modes
on the recursive job schema took schemathesis 118 s of CPU for 200 cases of one operation on the
2-core box; split like this, 200 valid take about 5 s and 200 violating about 13 s.) The
coverage phase is left out: on that schema it spent more than 10 minutes generating.

Statuses a schema-valid request may get by design (so ``positive_data_acceptance`` accepts
them): 422 for a job whose sizes cannot be estimated, and for an upload of a type that is not
allowed; 400 for a page token the API never gave out. ``/readyz`` is left out: without
workers it answers 503 by design (tested elsewhere).
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from pathlib import Path

BODY_OPERATIONS = ("createJob", "validateJob")
READ_OPERATIONS = (
    "getJob",
    "getMesh",
    "getReport",
    "getSurface",
    "getVolume",
    "getDescription",
)

CONFIG = """
[auth.wfc]
path = "{wfc}"
peers = ["acme", "globex"]

[[operations]]
include-operation-id = "readyz"
enabled = false

[[operations]]
include-operation-id = {body}
generation.mode = "positive"
checks.positive_data_acceptance.expected-statuses = ["2xx", "401", "404", "409", "422", "429"]

[[operations]]
include-operation-id = "createUpload"
checks.positive_data_acceptance.expected-statuses = ["2xx", "401", "404", "409", "422", "429"]

[[operations]]
include-operation-id = "listJobs"
checks.positive_data_acceptance.expected-statuses = ["2xx", "400", "401"]
{reads}
"""

READS = """
[[operations]]
include-operation-id = {reads}
parameters = {{ "job_id" = "{job_id}" }}
"""


def run_schemathesis(
    url: str,
    keys: dict[str, str],
    workdir: Path,
    cases: int,
    negative_cases: int,
    *,
    job_id: str | None = None,
    seed: int | None = 1,
) -> dict:
    """Run both passes; returns ``{"cases", "negative_cases", "operations", "codes",
    "failures", "seconds", "exit", "output"}`` (codes: the ST... failure codes seen)."""
    workdir.mkdir(parents=True, exist_ok=True)
    wfc = workdir / "wfc.json"
    auth = [
        {"name": t, "fixedHeaders": [{"name": "Authorization", "value": f"Bearer {k}"}]}
        for t, k in keys.items()
    ]
    wfc.write_text(json.dumps({"auth": auth}))
    reads = READS.format(reads=json.dumps(list(READ_OPERATIONS)), job_id=job_id) if job_id else ""
    config = workdir / "schemathesis.toml"
    config.write_text(CONFIG.format(wfc=wfc, body=json.dumps(list(BODY_OPERATIONS)), reads=reads))
    t0 = time.monotonic()
    main = _run(
        config, url, workdir / "main.json", ["-n", str(cases), "--phases", "fuzzing,stateful"], seed
    )
    only = [arg for op in BODY_OPERATIONS for arg in ("--include-operation-id", op)]
    negative = _run(
        config,
        url,
        workdir / "negative.json",
        ["-n", str(negative_cases), "--mode", "negative", "--phases", "fuzzing", *only],
        seed,
    )
    return {
        "cases": main["cases"],
        "negative_cases": negative["cases"],
        "operations": main["operations"],
        "codes": sorted(set(main["codes"]) | set(negative["codes"])),
        "failures": main["failures"] + negative["failures"],
        "seconds": time.monotonic() - t0,
        "exit": max(main["exit"], negative["exit"]),
        "output": main["output"][-8000:] + "\n" + negative["output"][-8000:],
    }


def _run(config: Path, url: str, report: Path, extra: list[str], seed: int | None) -> dict:
    cmd = [sys.executable, "-m", "schemathesis.cli", "--config-file", str(config), "run"]
    cmd += [f"{url}/openapi.json", "--checks", "all"]
    cmd += ["--report", "json", "--report-json-path", str(report), *extra]
    if seed is not None:
        cmd += ["--seed", str(seed)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=3600, cwd=config.parent)
    doc = json.loads(report.read_text()) if report.exists() and report.stat().st_size else {}
    out = proc.stdout + proc.stderr
    return {
        "cases": int((doc.get("test_cases") or {}).get("generated", 0)),
        "operations": int((doc.get("operations") or {}).get("tested", 0)),
        "codes": sorted({f["code"] for f in doc.get("failures", [])} | set(_codes(out))),
        "failures": sum(int(f.get("count", 1)) for f in doc.get("failures", [])),
        "exit": proc.returncode,
        "output": out,
    }


def _codes(output: str) -> list[str]:
    return re.findall(r"^- (ST\d{3})\b", output, flags=re.M)
