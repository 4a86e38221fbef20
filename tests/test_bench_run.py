"""bench/run.py's reading of the benchmark folder (no mesher runs)."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

from tests.bench_helpers import load_bench


def test_reference_table_reads_the_cases_rows(tmp_path):
    (tmp_path / "README.md").write_text(
        "| case | domain | h | volume | Euler |\n|---|---|---|---|---|\n"
        "| D1 | cube [-1,1]^3 union ball(0, 1.3) | 0.13 | 10.0357520 | 2 |\n"
        "| D3 | (cube ∩ ball) minus cylinders | 0.09 | 4.1599650 | -8 |\n"
    )
    ref = load_bench("run").reference_table(tmp_path)
    assert ref == {
        "D1": {"h": 0.13, "volume": 10.035752, "euler": 2},
        "D3": {"h": 0.09, "volume": 4.159965, "euler": -8},
    }


def test_a_missing_benchmark_folder_is_one_clear_line(tmp_path):
    run = load_bench("run")
    with pytest.raises(SystemExit) as e:
        run.reference_table(tmp_path / "nowhere")
    msg = str(e.value)
    assert str(tmp_path / "nowhere") in msg and "--bench-dir" in msg and "\n" not in msg


def test_the_commit_is_the_checkouts_whatever_the_current_directory(tmp_path, monkeypatch):
    root = Path(__file__).resolve().parents[1]
    head = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=root
    ).stdout.strip()
    if not head:
        pytest.skip("not a git checkout")
    monkeypatch.chdir(tmp_path)  # not a repository: a plain `git rev-parse` here fails
    assert load_bench("run").commit() == head
