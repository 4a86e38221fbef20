"""S9 (CI profile): 15 s of coverage-guided fuzzing of the job parser and validators with
atheris: 0 crashes, 0 inputs slower than 1 s (the full profile runs 10 minutes)."""

from __future__ import annotations

import re
import subprocess
import sys
import tempfile

from tests.svc_helpers import ROOT


def run_fuzzer(seconds: int) -> dict:
    """``bench/fuzz_spec.py`` for ``seconds``: exit status, runs, seconds, output tail. The
    fuzzing process grows by about 10 KB per input (7 GB after 10 minutes), so the RSS limit
    is 10 GiB."""
    cmd = [sys.executable, str(ROOT / "bench" / "fuzz_spec.py"), f"-max_total_time={seconds}"]
    cmd += ["-timeout=1", "-rss_limit_mb=10240"]
    # libFuzzer writes a crashing input as crash-<sha1> into the working directory
    proc = subprocess.run(
        cmd, capture_output=True, text=True, timeout=seconds + 120, cwd=tempfile.gettempdir()
    )
    out = proc.stdout + proc.stderr
    done = re.search(r"Done (\d+) runs in (\d+) second", out)
    return {
        "exit": proc.returncode,
        "runs": int(done.group(1)) if done else 0,
        "seconds": int(done.group(2)) if done else 0,
        "output": out[-4000:],
    }


def test_s9_fuzz_parser_and_validators():
    got = run_fuzzer(15)
    assert got["exit"] == 0 and got["runs"] > 1000, got["output"]
    print(f"S9: {got['runs']} inputs in {got['seconds']} s: 0 crashes, 0 hangs over 1 s")
