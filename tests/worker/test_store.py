"""DirectoryStore: atomic writes, safe names, attempts."""

from __future__ import annotations

import hashlib

import pytest

from worker.store import DirectoryStore, StoreError


def test_put_bytes_and_read_back(tmp_path):
    store = DirectoryStore(tmp_path)
    art = store.put_bytes("acme", "job1", "a1", "report.json", b"{}", "application/json")
    assert art.key == "acme/job1/a1/report.json"
    assert art.size == 2
    assert art.sha256 == hashlib.sha256(b"{}").hexdigest()
    with store.open(art.key) as fh:
        assert fh.read() == b"{}"
    assert not list((tmp_path / "acme" / "job1" / "a1").glob(".*"))  # no temp leftovers


def test_put_file_moves_the_source(tmp_path):
    store = DirectoryStore(tmp_path / "store")
    src = tmp_path / "mesh.vtu"
    src.write_bytes(b"x" * 1000)
    art = store.put_file("acme", "job1", "a2", "mesh.vtu", src, "application/xml")
    assert not src.exists()
    assert store.local_path(art.key).read_bytes() == b"x" * 1000


@pytest.mark.parametrize(
    "name", ["../etc", "..", ".hidden", "a/b", "", "a\x00b", "%2e%2e", "x" * 200, "/abs"]
)
def test_unsafe_names_are_refused(tmp_path, name):
    store = DirectoryStore(tmp_path)
    with pytest.raises(StoreError):
        store.put_bytes("acme", "job1", "a1", name, b"", "text/plain")
    with pytest.raises(StoreError):
        store.open(f"acme/job1/a1/{name}")


def test_prune_discard_delete(tmp_path):
    store = DirectoryStore(tmp_path)
    for attempt in ("a1", "a2", "a3"):
        store.put_bytes("acme", "job1", attempt, "f.txt", attempt.encode(), "text/plain")
    store.prune_job("acme", "job1", keep="a2")
    assert sorted(p.name for p in (tmp_path / "acme" / "job1").iterdir()) == ["a2"]
    store.discard_attempt("acme", "job1", "a2")
    assert not (tmp_path / "acme" / "job1").exists()
    store.put_bytes("acme", "job2", "a1", "f.txt", b"1", "text/plain")
    store.delete_job("acme", "job2")
    assert not (tmp_path / "acme" / "job2").exists()
