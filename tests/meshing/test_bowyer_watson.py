"""The incremental Delaunay backend: exact predicates, expansion arithmetic, and the
tetrahedralization against Qhull and against the definition (empty circumspheres)."""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from meshing import bowyer_watson as bw
from meshing.delaunay import BACKENDS, delaunay, signed_volumes6
from meshing.organize import bcc_lattice


def _sign(x) -> int:
    return (x > 0) - (x < 0)


def _det(m):
    if len(m) == 1:
        return m[0][0]
    return sum(
        (-1) ** c * m[0][c] * _det([r[:c] + r[c + 1 :] for r in m[1:]]) for c in range(len(m))
    )


def _orient_ref(P, idx) -> int:
    p = [[Fraction(float(x)) for x in P[k]] for k in idx]
    return _sign(_det([[p[r][j] - p[0][j] for j in range(3)] for r in (1, 2, 3)]))


def _insphere_ref(P, idx, q) -> int:
    rows = []
    for k in idx:
        a = [Fraction(float(P[k][j])) - Fraction(float(P[q][j])) for j in range(3)]
        rows.append([*a, a[0] ** 2 + a[1] ** 2 + a[2] ** 2])
    return -_sign(_det(rows))  # that determinant is negative inside a positive tet


def _five_points(rng, kind: int) -> np.ndarray:
    if kind == 0:  # general position
        return rng.random((5, 3))
    if kind == 1:  # on a sphere, off it by an ulp or two: the filter cannot decide
        v = rng.normal(size=(5, 3))
        v /= np.linalg.norm(v, axis=1)[:, None]
        return v * 0.7 + 0.3 + rng.integers(-2, 3, size=(5, 3)) * 1e-16
    # a coarse lattice: exactly coplanar and cospherical sets
    return rng.integers(0, 4, size=(5, 3)).astype(float) * 0.1 + 0.3


@pytest.mark.parametrize("kind", [0, 1, 2])
def test_predicates_are_exact(kind):
    rng = np.random.default_rng(kind)
    zeros = 0
    for _ in range(400):
        P = _five_points(rng, kind)
        ro = _orient_ref(P, (0, 1, 2, 3))
        assert bw.orient(P, 0, 1, 2, 3) == ro
        assert bw._orient_exact(*P[:4].ravel()) == ro
        if ro < 0:
            P[[0, 1]] = P[[1, 0]]
        if ro == 0:
            continue
        rs = _insphere_ref(P, (0, 1, 2, 3), 4)
        zeros += rs == 0
        assert bw.insphere(P, 0, 1, 2, 3, 4) == rs
        assert bw._insphere_exact(*P.ravel()) == rs
    if kind == 2:
        assert zeros > 0  # the lattice did test the degenerate case


def test_expansion_arithmetic_is_exact():
    rng = np.random.default_rng(5)

    def value(e):
        return sum(Fraction(float(x)) for x in e)

    for _ in range(300):
        a, b, c, d = rng.normal(size=4) * 10.0 ** rng.integers(-20, 20, size=4)
        e = bw._diff(a, b)
        f = bw._diff(c, d)
        assert value(e) == Fraction(a) - Fraction(b)
        assert value(bw._add(e, f)) == value(e) + value(f)
        assert value(bw._scale(e, c)) == value(e) * Fraction(c)
        p = bw._mul(e, f)
        assert value(p) == value(e) * value(f)
        # nonoverlapping, increasing magnitude: the last component carries the sign
        assert bw._sign(p) == _sign(value(p))
        assert np.all(np.abs(p[:-1]) <= np.abs(p[1:]))


def _check_delaunay(P, tets, nbr):
    """A valid tetrahedralization of the convex hull whose every face is locally Delaunay."""
    assert (signed_volumes6(P, tets) > 0).all()
    vol = np.abs(signed_volumes6(P, tets)).sum() / 6.0
    assert vol == pytest.approx(ConvexHull(P).volume, rel=1e-9)
    m = len(tets)
    hull_area = 0.0
    for t in range(m):
        for f in range(4):
            o = nbr[t, f]
            if o < 0:
                a, b, c = P[[v for k, v in enumerate(tets[t]) if k != f]]
                hull_area += 0.5 * np.linalg.norm(np.cross(b - a, c - a))
                continue
            shared = set(tets[t]) - {tets[t, f]}
            assert shared < set(tets[o])
            assert t in nbr[o]
            opp = (set(tets[o]) - shared).pop()
            assert bw.insphere(P, *tets[t], opp) <= 0
    assert hull_area == pytest.approx(ConvexHull(P).area, rel=1e-9)


def test_random_points_match_qhull_and_the_definition():
    P = np.random.default_rng(3).random((1500, 3))
    tets, nbr = bw.tetrahedralize(P)
    _check_delaunay(P, tets, nbr)
    ref, ref_nbr = delaunay(P, neighbors=True, backend="qhull")
    key = {tuple(sorted(t)) for t in tets}
    assert key == {tuple(sorted(t)) for t in ref}

    def relation(T, N):
        return {
            (tuple(sorted(T[t])), T[t, f], tuple(sorted(T[N[t, f]])) if N[t, f] >= 0 else None)
            for t in range(len(T))
            for f in range(4)
        }

    assert relation(tets, nbr) == relation(ref, ref_nbr)


def test_cospherical_lattice_gives_a_valid_delaunay_tetrahedralization():
    # the BCC seed lattice: every cell has cospherical and coplanar sets
    P = bcc_lattice(np.array([-0.3, 0.1, 0.2]), np.array([0.4, 0.8, 0.7]), 0.1)
    for seed in (0, 1):
        tets, nbr = bw.tetrahedralize(P, seed=seed)
        _check_delaunay(P, tets, nbr)
        assert len(np.unique(tets)) == len(P)


def test_arrays_that_start_tiny_grow_to_the_same_result():
    # the insertion stops when a cavity outgrows its scratch arrays or the star needs more tet
    # slots; the driver grows them and resumes: started at one scratch row and five tet slots,
    # it grows many times and must give the same tets in the same order
    P = bcc_lattice(np.array([0.0, 0.0, 0.0]), np.array([0.5, 0.4, 0.6]), 0.1)
    P = np.concatenate([P, np.random.default_rng(5).random((400, 3))])
    order = bw.insertion_order(P)
    tets, nbr, inserted = bw._triangulate(P, order)
    small = bw._triangulate(P, order, 1, 5)
    assert np.array_equal(small[0], tets)
    assert np.array_equal(small[1], nbr)
    assert np.array_equal(small[2], inserted)
    _check_delaunay(P, tets, nbr)


def test_duplicates_are_skipped_and_degenerate_input_gives_nothing():
    rng = np.random.default_rng(8)
    P = rng.random((300, 3))
    dup = np.concatenate([P, P[:40]])
    tets, nbr = bw.tetrahedralize(dup)
    used = np.zeros(len(dup), dtype=bool)
    used[tets.ravel()] = True
    assert used.sum() == len(P)  # one copy of each duplicated point is in no tet
    assert (used[:40] ^ used[300:]).all()
    _check_delaunay(dup, tets, nbr)
    flat = np.c_[rng.random((50, 2)), np.zeros(50)]
    assert bw.tetrahedralize(flat)[0].shape == (0, 4)
    assert bw.tetrahedralize(P[:3])[0].shape == (0, 4)
    with pytest.raises(ValueError, match="finite"):
        bw.tetrahedralize(np.r_[P, [[np.nan, 0, 0]]])


def test_more_points_than_int32_slots_allow_are_refused(monkeypatch):
    monkeypatch.setattr(bw, "MAX_POINTS", 299)
    with pytest.raises(ValueError, match="at most 299 points"):
        bw.tetrahedralize(np.random.default_rng(8).random((300, 3)))


def test_far_and_clustered_points():
    # tiny clusters far apart: large and small circumspheres, long walks
    rng = np.random.default_rng(11)
    centers = rng.random((6, 3)) * 1e3
    P = np.concatenate([c + rng.random((80, 3)) * 1e-3 for c in centers])
    tets, nbr = bw.tetrahedralize(P)
    _check_delaunay(P, tets, nbr)


def test_delaunay_backends_agree_and_unknown_backend_is_refused():
    P = np.random.default_rng(4).random((800, 3))
    a = delaunay(P, min_volume=1e-12, backend="bowyer-watson")
    b = delaunay(P, min_volume=1e-12, backend="qhull")
    assert {tuple(sorted(t)) for t in a} == {tuple(sorted(t)) for t in b}
    assert set(BACKENDS) == {"bowyer-watson", "qhull"}
    with pytest.raises(ValueError, match="unknown Delaunay backend"):
        delaunay(P, backend="cgal")
