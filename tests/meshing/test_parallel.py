"""meshing.parallel: blocks and pairs on a thread pool give the serial result bit for bit, for
any thread count, in a forked child too, and nested work cannot deadlock."""

from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from meshing import parallel
from meshing.compile import compile_domain
from meshing.reconstruct import ContourStack, PointCloud, TriangleSoup
from meshing.spec import parse_job

BENCH = Path(__file__).resolve().parents[2] / "examples"


@pytest.fixture(params=["1", "2", "3"])
def n_threads(request, monkeypatch):
    monkeypatch.setenv("MESHGEN_THREADS", request.param)
    return int(request.param)


@dataclass
class Pair:
    a: np.ndarray
    b: np.ndarray | None


def _rowwise(x, scale):
    """A row-wise function with every result kind map_rows concatenates."""
    s = np.sqrt(np.einsum("ij,ij->i", x, x)) * scale
    return s, (np.sin(x), None), Pair(x[:, ::-1] * 2.0, None)


def test_map_rows_concatenates_arrays_tuples_and_dataclasses_in_order(n_threads):
    x = np.random.default_rng(0).random((1003, 3))
    got = parallel.map_rows(_rowwise, x, 1.5, block=64)
    want = _rowwise(x, 1.5)
    assert np.array_equal(got[0], want[0])
    assert np.array_equal(got[1][0], want[1][0]) and got[1][1] is None
    assert np.array_equal(got[2].a, want[2].a) and got[2].b is None
    # one block: the function's own result, not a copy of it
    small = x[:10]
    assert parallel.map_rows(lambda y: y, small, block=64) is small


def test_map_rows_shares_the_blocks_among_the_threads(n_threads):
    seen = set()

    def who(x):
        seen.add(threading.current_thread().name)
        time.sleep(0.01)  # long enough that every thread gets blocks
        return x.copy()

    parallel.map_rows(who, np.zeros((40, 3)), block=4)
    pooled = {s for s in seen if s.startswith("meshgen-parallel")}
    # the caller takes blocks too (it is not left waiting while the pool does the rest)
    assert threading.current_thread().name in seen
    assert len(pooled) == min(n_threads, 10) - 1


def test_map_rows_raises_the_functions_error(n_threads):
    def bad(x):
        if x[0, 0] > 0.5:
            raise ValueError("row block failed")
        return x

    x = np.linspace(0.0, 1.0, 300).reshape(100, 3)
    with pytest.raises(ValueError, match="row block failed"):
        parallel.map_rows(bad, x, block=10)


def test_map_rows_refuses_what_it_cannot_concatenate(n_threads):
    with pytest.raises(TypeError, match="cannot concatenate"):
        parallel.map_rows(lambda x: "text", np.zeros((20, 3)), block=5)


def test_pair_returns_both_results_and_raises_either_error(n_threads):
    a, b = parallel.pair(lambda: 1 + 1, lambda: "b")
    assert (a, b) == (2, "b")

    def fail():
        raise RuntimeError("first failed")

    with pytest.raises(RuntimeError, match="first failed"):
        parallel.pair(fail, lambda: 0)
    with pytest.raises(RuntimeError, match="first failed"):
        parallel.pair(lambda: 0, fail)


def test_nested_work_on_a_pool_thread_runs_serially_instead_of_deadlocking(monkeypatch):
    monkeypatch.setenv("MESHGEN_THREADS", "2")  # one pool thread: a nested wait would hang
    x = np.random.default_rng(1).random((500, 3))

    def inner():
        return parallel.map_rows(lambda y: y * 2.0, x, block=16)

    done = []
    t = threading.Thread(target=lambda: done.append(parallel.pair(inner, inner)), daemon=True)
    t.start()
    t.join(timeout=60)
    assert done, "pair(map_rows, map_rows) did not finish"
    assert np.array_equal(done[0][0], 2.0 * x) and np.array_equal(done[0][1], 2.0 * x)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_a_forked_child_builds_its_own_pool(monkeypatch):
    monkeypatch.setenv("MESHGEN_THREADS", "2")
    x = np.random.default_rng(2).random((300, 3))
    parallel.map_rows(np.sqrt, x, block=8)  # the parent's pool exists and has a thread
    pid = os.fork()
    if pid == 0:  # the child: the same blocks again, on a pool of its own
        try:
            ok = np.array_equal(parallel.map_rows(np.sqrt, x, block=8), np.sqrt(x))
            os._exit(0 if ok else 3)
        except BaseException:
            os._exit(4)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0


@pytest.mark.parametrize("value", ["0", "-2", "two", "1.5"])
def test_a_bad_thread_count_names_the_variable(monkeypatch, value):
    monkeypatch.setenv("MESHGEN_THREADS", value)
    with pytest.raises(ValueError, match="MESHGEN_THREADS must be a positive integer"):
        parallel.threads()


def _domains():
    for path in sorted(BENCH.glob("*.json")):
        yield path.stem, compile_domain(parse_job(json.loads(path.read_text())).domain)
    rng = np.random.default_rng(3)
    p = rng.normal(size=(800, 3))
    p /= np.linalg.norm(p, axis=1)[:, None]
    faces = ConvexHull(p).simplices.copy()
    yield "soup", TriangleSoup(p, faces, epsilon=0.05)
    yield "points", PointCloud(p, p, epsilon=0.05)
    t = np.linspace(0.0, 2.0 * np.pi, 60, endpoint=False)
    circle = np.stack([np.cos(t), np.sin(t)], axis=1)
    sections = [{"z": z, "loops": [(r * circle).tolist()]} for z, r in ((0.0, 1.0), (1.0, 0.5))]
    yield "contours", ContourStack(sections, epsilon=0.02)
    yield "contours-centroids", ContourStack(sections, epsilon=0.02, field="centroids")


@pytest.mark.parametrize("name,f", list(_domains()), ids=lambda v: v if isinstance(v, str) else "")
def test_implicit_evaluations_in_blocks_equal_one_call_bit_for_bit(monkeypatch, name, f):
    monkeypatch.setattr(parallel, "BLOCK", 512)  # four blocks, the last one short
    lo, hi = f.bounds()
    x = lo + np.random.default_rng(4).random((3 * parallel.BLOCK + 17, 3)) * (hi - lo)
    whole_u = f._value(x)
    whole_g = f._grad(x)
    whole_ev = f._evaluation(x, 1e-3)
    for n in ("1", "2"):
        monkeypatch.setenv("MESHGEN_THREADS", n)
        assert np.array_equal(f(x), whole_u)
        u, g, leaf = f.eval_leaf(x)
        assert np.array_equal(u, whole_g[0]) and np.array_equal(g, whole_g[1])
        assert np.array_equal(leaf, whole_g[2])
        ev = f.eval_active(x, 1e-3)
        for k in ("u", "g", "leaf", "act_u", "act_g", "act_leaf", "ggen"):
            assert np.array_equal(getattr(ev, k), getattr(whole_ev, k), equal_nan=True), k


def test_sculpting_in_blocks_keeps_the_same_tets_in_the_same_order(monkeypatch):
    """sculpt_adjacency's per-tet kernels and evaluations run in row blocks: kept tets and
    their adjacency equal the serial, unblocked run's."""
    from meshing.delaunay import delaunay
    from meshing.sculpt import SculptStats, sculpt_adjacency

    job = parse_job(json.loads((BENCH / "D3.json").read_text()))
    f = compile_domain(job.domain)
    lo, hi = f.bounds()
    rng = np.random.default_rng(5)
    p = lo - 0.1 + rng.random((6000, 3)) * (hi - lo + 0.2)
    p = p[f(p) < 0.02]
    t_all, n_all = delaunay(p, min_volume=1e-12, neighbors=True)
    h = float(job.sizing.h)

    def run():
        uv, gv = f.eval(p)
        sv = np.full(len(p), h)
        return sculpt_adjacency(
            p, t_all, f, lambda x: np.full(len(x), h), 0.1, uv, gv, sv, SculptStats(), n_all
        )

    monkeypatch.setenv("MESHGEN_THREADS", "1")
    monkeypatch.setattr(parallel, "BLOCK", 10**9)
    kept, nbr = run()
    monkeypatch.setenv("MESHGEN_THREADS", "2")
    monkeypatch.setattr(parallel, "BLOCK", 512)
    kept2, nbr2 = run()
    assert len(t_all) > 8 * 512 and 0 < len(kept) < len(t_all)
    assert np.array_equal(kept, kept2) and np.array_equal(nbr, nbr2)


@pytest.mark.parametrize("power", [1.0, 8.0])
@pytest.mark.parametrize("reduced", [False, True])
def test_element_derivatives_in_blocks_equal_one_call(monkeypatch, power, reduced):
    """The optimizer's per-tet kernels and batched SVD / eigh in row blocks on two threads:
    energies, gradients and PSD Hessians equal the unblocked serial call's."""
    from meshing import optimize as opt
    from tests.meshing.test_optimize_kernels import _bases, _tets

    X, s = _tets(6, 300)
    L = _bases(7, X.shape[0]) if reduced else None
    monkeypatch.setenv("MESHGEN_THREADS", "1")
    monkeypatch.setattr(parallel, "BLOCK", 10**9)
    whole = opt.element_derivatives(X, s, 0.1, hessian="psd", bases=L, power=power)
    e_whole = opt.element_energy(X, s, 0.1, power=power)
    monkeypatch.setenv("MESHGEN_THREADS", "2")
    monkeypatch.setattr(parallel, "BLOCK", 97)  # blocks that split the kinds of tets
    blocked = opt.element_derivatives(X, s, 0.1, hessian="psd", bases=L, power=power)
    assert X.shape[0] > 10 * 97
    for a, b in zip(whole, blocked, strict=True):
        assert np.array_equal(a, b, equal_nan=True)
    assert np.array_equal(opt.element_energy(X, s, 0.1, power=power), e_whole, equal_nan=True)


def test_map_blocks_splits_every_array_alike_and_refuses_unequal_lengths(n_threads):
    x, y = np.arange(300.0).reshape(100, 3), np.arange(100.0)
    got = parallel.map_blocks(lambda a, b, c: a[:, 0] * b + c, (x, y), 0.5, block=9)
    assert np.array_equal(got, x[:, 0] * y + 0.5)
    with pytest.raises(ValueError, match="arrays of one length"):
        parallel.map_blocks(lambda a, b: a, (x, y[:-1]), block=9)


def test_dihedral_angles_in_blocks_equal_one_call(monkeypatch):
    from meshing.quality import _dihedral_angles, dihedral_angles
    from tests.meshing.test_optimize_kernels import _tets

    X, _ = _tets(8, 200)
    pts, tets = X.reshape(-1, 3), np.arange(4 * X.shape[0]).reshape(-1, 4)
    monkeypatch.setenv("MESHGEN_THREADS", "2")
    monkeypatch.setattr(parallel, "BLOCK", 101)
    assert len(tets) > 10 * 101
    assert np.array_equal(dihedral_angles(pts, tets), _dihedral_angles(pts, tets), equal_nan=True)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork and /proc")
def test_under_an_address_space_cap_too_tight_for_a_thread_the_caller_does_the_work():
    """A work horse runs under RLIMIT_AS; when no thread stack fits, pair and map_rows compute
    everything in the calling thread instead of failing the job."""
    import resource

    x = np.random.default_rng(9).random((100, 3))
    pid = os.fork()
    if pid == 0:
        try:
            os.environ["MESHGEN_THREADS"] = "2"
            parallel._pool = None  # no pool yet in this process: the next call starts threads
            with open("/proc/self/status") as fh:
                vm = next(int(line.split()[1]) for line in fh if line.startswith("VmSize:"))
            # threads with 256 MiB stacks under a cap 64 MiB above the present size
            threading.stack_size(256 << 20)
            cap = (vm << 10) + (64 << 20)
            resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
            try:
                threading.Thread(target=lambda: None).start()
                os._exit(5)  # a thread fits after all: the test cannot tell
            except RuntimeError:
                pass
            ok = np.array_equal(parallel.map_rows(np.sqrt, x, block=7), np.sqrt(x))
            ok &= parallel.pair(lambda: 1, lambda: 2) == (1, 2)
            os._exit(0 if ok else 3)
        except BaseException:
            os._exit(4)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
