"""S9: fuzz the job-description parser and validators with atheris (libFuzzer), coverage-guided.

Usage::

    python bench/fuzz_spec.py -max_total_time=600 -timeout=1 -rss_limit_mb=10240   # nightly
    python bench/fuzz_spec.py -runs=2000                          # a quick look

Each input is JSON text as a client would POST it; the seed corpus is ``examples/*.json``
(copied into ``$TMPDIR/meshgen-fuzz-corpus``, so the repository is not touched). The target
does what the API does before it enqueues anything: :func:`meshing.spec.parse_job`, then the
pre-flight estimate (:func:`meshing.estimate.preflight`). A
:class:`~meshing.errors.SpecError` is a clean refusal (4xx), and so are ``ArithmeticError`` and
``ValueError`` from the estimate (the API answers 422 ``unestimable``); any other exception is
a crash (it would be a 500), and libFuzzer's ``-timeout`` reports an input that takes longer
(a hang): either ends the run with a non-zero exit status and the input saved as
``crash-*``/``timeout-*``; a clean run ends with libFuzzer's ``Done <runs> runs in <s>
second(s)``.
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import atheris

with atheris.instrument_imports(include=["meshing"]):
    from meshing.errors import SpecError
    from meshing.estimate import preflight
    from meshing.spec import parse_job

ROOT = Path(__file__).resolve().parents[1]
MAX_VERTICES = 1_000_000


def one_input(data: bytes) -> None:
    try:
        job = parse_job(data)
    except SpecError:
        return
    try:
        preflight(job, max_vertices=MAX_VERTICES)
    except (SpecError, ArithmeticError, ValueError):
        return


def main() -> None:
    # libFuzzer ends the process itself, so the corpus lives in one fixed temporary directory
    # that each run starts afresh
    corpus = Path(tempfile.gettempdir()) / "meshgen-fuzz-corpus"
    shutil.rmtree(corpus, ignore_errors=True)
    corpus.mkdir()
    for p in sorted((ROOT / "examples").glob("*.json")):
        if p.stat().st_size < 20000:
            shutil.copy(p, corpus / p.name)
    args = [sys.argv[0], *sys.argv[1:], str(corpus)]
    if not any(a.startswith("-max_len") for a in args):
        args.insert(1, "-max_len=4096")
    atheris.Setup(args, one_input)
    atheris.Fuzz()  # exits the process when the time or run budget is spent


if __name__ == "__main__":
    main()
