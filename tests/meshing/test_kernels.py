"""The numba kernels of meshing.kernels against the numpy expressions they replace: equal bit
for bit (``np.array_equal``, not a tolerance), on random and on degenerate lattice meshes."""

import numpy as np
import pytest
from scipy.spatial import Delaunay

from meshing import kernels
from meshing.delaunay import (
    EDGE_TABLE,
    FACE_TABLE,
    _signed_volumes6_numpy,
    delaunay,
    face_keys,
    oriented_boundary_faces,
    tet_neighbors,
)
from meshing.sculpt import FACE_PAIRS


def _cloud(seed, n=400):
    return np.random.default_rng(seed).random((n, 3))


def _lattice():
    # a BCC lattice: many cospherical point sets (degenerate Delaunay)
    g = np.stack(np.meshgrid(*[np.arange(6.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    return np.concatenate([g, g + 0.5])


CLOUDS = [_cloud(0), _cloud(1, 1500), _lattice()]


def _ref_neighbors(tets, n):
    """Face adjacency from the sorted face keys (numpy)."""
    keys = face_keys(tets, n).ravel()
    order = np.argsort(keys, kind="stable")
    ks = keys[order]
    nbr = np.full(4 * len(tets), -1, dtype=np.int64)
    pair = np.flatnonzero(ks[1:] == ks[:-1])
    a, b = order[pair], order[pair + 1]
    nbr[a] = b // 4
    nbr[b] = a // 4
    return nbr.reshape(-1, 4)


def _ref_boundary(tets, n):
    keys = face_keys(tets, n).ravel()
    _, inv, counts = np.unique(keys, return_inverse=True, return_counts=True)
    return (counts[inv] == 1).reshape(-1, 4)


@pytest.mark.parametrize("p", CLOUDS)
def test_face_neighbors_and_qhull_neighbors_match_face_keys(p):
    t = delaunay(p, min_volume=1e-12)
    ref = _ref_neighbors(t, len(p))
    assert np.array_equal(kernels.face_neighbors(t), ref)
    t2, nbr = delaunay(p, min_volume=1e-12, neighbors=True)
    assert np.array_equal(t2, t)
    assert np.array_equal(nbr, ref)
    # beyond the hash key's range: vertex ids of 10^7
    assert np.array_equal(tet_neighbors(t * 10_000_019 % 10**7 + 10**7), ref)


@pytest.mark.parametrize("p", CLOUDS)
def test_boundary_flags_of_subsets(p):
    t, nbr = delaunay(p, min_volume=1e-12, neighbors=True)
    rng = np.random.default_rng(3)
    for _ in range(3):
        keep = rng.random(len(t)) < 0.8
        sub = t[keep]
        nsub = kernels.sub_neighbors(nbr, keep)
        assert np.array_equal(nsub, _ref_neighbors(sub, len(p)))
        alive = rng.random(len(sub)) < 0.9
        isb, _ = kernels.boundary_flags(nsub, alive)
        ref = _ref_boundary(sub[alive], len(p))
        assert np.array_equal(isb[alive], ref)
        assert not isb[~alive].any()


def test_incremental_boundary_and_pocket_free():
    p = _cloud(4, 600)
    t, nbr = delaunay(p, min_volume=1e-12, neighbors=True)
    n = len(p)
    rng = np.random.default_rng(9)
    alive = np.ones(len(t), dtype=bool)
    isb, ext = kernels.boundary_flags(nbr, alive)
    bcount = kernels.boundary_vertex_counts(t, isb, n)
    guarded = rng.random((len(t), 4)) < 0.3
    for _ in range(6):
        # the external tets, half of them; and some that are no longer alive
        rm = ext & (rng.random(len(t)) < 0.5)
        assert kernels.remove_tets(t, nbr, alive, isb, ext, bcount, np.flatnonzero(rm))
        ref_isb, ref_ext = kernels.boundary_flags(nbr, alive)
        assert np.array_equal(isb, ref_isb) and np.array_equal(ext, ref_ext)
        assert np.array_equal(isb[alive], _ref_boundary(t[alive], n))
        assert np.array_equal(bcount, kernels.boundary_vertex_counts(t, isb, n))
        bvert = np.zeros(n, dtype=bool)
        owner, local = np.nonzero(isb)
        bvert[t[owner[:, None], FACE_TABLE[local]].ravel()] = True
        cond = rng.random(len(t)) < 0.7
        ref = ext & cond & ~(guarded & ~bvert[t]).any(axis=1)
        assert np.array_equal(kernels.removable(t, ext, cond, guarded, bcount), ref)


@pytest.mark.parametrize("p", CLOUDS)
def test_face_ids(p):
    t, nbr = delaunay(p, min_volume=1e-12, neighbors=True)
    ids, first = kernels.face_ids(nbr)
    keys = face_keys(t, len(p))
    # one id per distinct key, and every id's first instance carries that key
    assert len(first) == len(np.unique(keys))
    assert np.array_equal(keys.ravel()[first][ids.ravel()], keys.ravel())


@pytest.mark.parametrize("p", CLOUDS)
def test_unique_edges(p):
    t = delaunay(p, min_volume=1e-12)
    n = len(p)
    e = np.sort(t[:, EDGE_TABLE].reshape(-1, 2), axis=1)
    ukey, inv = np.unique(e[:, 0] * n + e[:, 1], return_inverse=True)
    edges, inverse = kernels.unique_edges(t, n)
    assert np.array_equal(edges, np.stack([ukey // n, ukey % n], axis=1))
    assert np.array_equal(inverse, inv.reshape(-1, 6))
    assert np.array_equal(kernels.edge_list(t, n), edges)
    sub = t[np.random.default_rng(2).random(len(t)) < 0.5]  # vertices without edges too
    assert np.array_equal(kernels.edge_list(sub, n), kernels.unique_edges(sub, n)[0])


def test_manifold_defects():
    from meshing.sculpt import _boundary, nonmanifold_edge_fans, nonmanifold_vertex_fans

    p = _lattice()
    t = delaunay(p, min_volume=1e-12)
    c = p[t].mean(axis=1)
    n = len(p)
    rng = np.random.default_rng(5)
    seen = set()
    for trial in range(40):
        # random blobs of tets: manifold or not
        centres = p[rng.integers(0, n, 1 + trial % 3)]
        r = rng.uniform(0.8, 2.0)
        d = np.min(np.linalg.norm(c[:, None] - centres[None], axis=2), axis=1)
        sub = t[(d < r) | (rng.random(len(t)) < 0.002 * (trial % 4))]
        if len(sub) == 0:
            continue
        bnd = _boundary(sub, n)
        bad_e, bad_v = kernels.manifold_defects(bnd[0], n)
        ref_e = bool(nonmanifold_edge_fans(sub, n, bnd))
        assert bad_e == ref_e
        if not ref_e:
            assert bad_v == bool(nonmanifold_vertex_fans(sub, n, bnd))
        seen.add((bad_e, bad_v))
    assert len({e for e, _ in seen}) == 2 and len({v for e, v in seen if not e}) == 2


@pytest.mark.parametrize("p", CLOUDS)
def test_force_kernels_bitwise(p):
    from meshing.forces import (
        EDGE_EDGE_REST,
        VERTEX_FACE_REST,
        _edge_edge_force_numpy,
        _edge_force_numpy,
        _vertex_face_force_numpy,
    )

    rng = np.random.default_rng(7)
    p = p + 0.01 * rng.standard_normal(p.shape)
    t = delaunay(p, min_volume=1e-12)
    edges, _ = kernels.unique_edges(t, len(p))
    rest_e = 0.3 + rng.random(len(edges))
    rest_c = 0.3 + rng.random(len(t))
    assert np.array_equal(
        kernels.edge_force_sum(p, edges, rest_e), _edge_force_numpy(p, edges, rest_e)
    )
    assert np.array_equal(
        kernels.edge_edge_force_sum(p, t, rest_c, EDGE_EDGE_REST),
        _edge_edge_force_numpy(p, t, rest_c),
    )
    assert np.array_equal(
        kernels.vertex_face_force_sum(p, t, rest_c, VERTEX_FACE_REST),
        _vertex_face_force_numpy(p, t, rest_c),
    )


@pytest.mark.parametrize("p", CLOUDS)
def test_geometry_kernels_bitwise(p):
    from meshing.organize import _radius_edge_numpy
    from meshing.sculpt import _enters_tet_numpy

    rng = np.random.default_rng(11)
    p = p + 0.05 * rng.standard_normal(p.shape)
    t = np.ascontiguousarray(Delaunay(p).simplices, dtype=np.int64)  # both orientations
    # the dihedral cosines of sculpt.dihedral_extremes
    q = p[t]
    normals = np.empty((len(t), 4, 3))
    for f in range(4):
        a, b, c = (q[:, k] for k in FACE_TABLE[f])
        normals[:, f] = np.cross(b - a, c - a)
    norms = np.sqrt(np.einsum("mfi,mfi->mf", normals, normals))
    unit = normals / np.maximum(norms, 1e-300)[..., None]
    cosang = np.einsum("mpi,mpi->mp", unit[:, FACE_PAIRS[:, 0]], unit[:, FACE_PAIRS[:, 1]])
    assert np.array_equal(kernels.dihedral_cosines(p, t), cosang)
    d = rng.standard_normal(p.shape)
    d /= np.linalg.norm(d, axis=1)[:, None]
    assert np.array_equal(kernels.enters_tet(p, t, d), _enters_tet_numpy(p, t, d))
    assert np.array_equal(kernels.radius_edge(p, t), _radius_edge_numpy(p, t))
    assert np.array_equal(kernels.signed_volumes6(p, t), _signed_volumes6_numpy(p, t))
    assert np.array_equal(kernels.tet_centroids(p, t), p[t].mean(axis=1))
    q = p[t]
    e = q[:, EDGE_TABLE[:, 1]] - q[:, EDGE_TABLE[:, 0]]
    length, mids = kernels.tet_edges(p, t)
    assert np.array_equal(length, np.sqrt(np.einsum("...i,...i->...", e, e)))
    ref = 0.5 * (q[:, EDGE_TABLE[:, 1]] + q[:, EDGE_TABLE[:, 0]])
    assert np.array_equal(mids, ref.reshape(-1, 3))
    assert np.array_equal(kernels.tet_edge_lengths(p, t), length)


def test_oriented_boundary_faces_from_neighbors():
    p = _cloud(2, 800)
    t, nbr = delaunay(p, min_volume=1e-12, neighbors=True)
    f1, o1 = oriented_boundary_faces(t, nbr < 0)
    f2, o2 = oriented_boundary_faces(t, _ref_boundary(t, len(p)))
    assert np.array_equal(f1, f2) and np.array_equal(o1, o2)


def test_nonmanifold_edge_fans_against_a_scan():
    from meshing.sculpt import _boundary, _components, nonmanifold_edge_fans

    p = _lattice()
    t = delaunay(p, min_volume=1e-12)
    n = len(p)
    rng = np.random.default_rng(8)
    checked = 0
    for _ in range(10):
        sub = t[rng.random(len(t)) < 0.3]
        faces, _ = _boundary(sub, n)
        e = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1)
        key, counts = np.unique(e[:, 0] * n + e[:, 1], return_counts=True)
        ref = []
        for k in key[counts > 2]:
            a, b = divmod(int(k), n)
            ts = np.flatnonzero((sub == a).any(axis=1) & (sub == b).any(axis=1))
            others = np.sort(sub[ts][(sub[ts] != a) & (sub[ts] != b)].reshape(-1, 2), axis=1)
            ids, inv = np.unique(others.ravel(), return_inverse=True)
            inv = inv.reshape(-1, 2)
            labels = _components(len(ids), inv[:, 0], inv[:, 1])[inv[:, 0]]
            ref.append([ts[labels == lab] for lab in np.unique(labels)])
        got = nonmanifold_edge_fans(sub, n)
        assert len(got) == len(ref)
        for g, r in zip(got, ref, strict=True):
            assert all(np.array_equal(x, y) for x, y in zip(g, r, strict=True))
        checked += len(ref)
    assert checked > 0


def _bridge_reference(points, tets, value):
    """Rule II as it was written in numpy (np.unique of the face keys, argmax positions)."""
    from meshing.sculpt import BRIDGE_SAMPLES

    m = len(tets)
    n = int(tets.max()) + 1
    tri = np.sort(tets[:, FACE_TABLE], axis=2).reshape(-1, 3)
    key = (tri[:, 0] * n + tri[:, 1]) * n + tri[:, 2]
    _, first, inv = np.unique(key, return_index=True, return_inverse=True)
    faces = tri[first]
    fv = points[faces]
    side = np.sqrt(np.einsum("...i,...i->...", *(2 * [fv[:, [1, 2, 0]] - fv[:, [2, 0, 1]]])))
    incentre = np.einsum("kj,kji->ki", side, fv) / np.maximum(side.sum(axis=1), 1e-300)[:, None]
    t = BRIDGE_SAMPLES[None, None, :, None]
    seg = fv[:, :, None, :] + t * (incentre[:, None, None, :] - fv[:, :, None, :])
    u_seg = value(seg.reshape(-1, 3)).reshape(len(faces), 3, len(BRIDGE_SAMPLES))
    u_inc = value(incentre)
    marks = ((u_seg > 0.0).any(axis=2) | (u_inc > 0.0)[:, None])[inv].reshape(m, 4, 3)
    count = np.zeros((m, 4), dtype=np.int64)
    for f in range(4):
        glob = tets[:, FACE_TABLE[f]]
        srt = np.sort(glob, axis=1)
        for j in range(3):
            pos = (srt == glob[:, j : j + 1]).argmax(axis=1)
            count[:, FACE_TABLE[f, j]] += marks[np.arange(m), f, pos]
    return (count == 3).any(axis=1) | ((count >= 2).sum(axis=1) >= 2), seg.reshape(-1, 3), incentre


@pytest.mark.parametrize("p", CLOUDS)
def test_bridge_flags_and_samples(p):
    from meshing.sculpt import BRIDGE_SAMPLES, bridge_flags

    p = p / p.max()

    def value(x):  # a wavy surface through the cloud: many marked faces
        return x[:, 2] - 0.5 - 0.2 * np.sin(9.0 * x[:, 0]) * np.cos(7.0 * x[:, 1])

    t = delaunay(p, min_volume=1e-12)
    ref, seg, inc = _bridge_reference(p, t, value)
    assert 0 < ref.sum() < len(t)
    assert np.array_equal(bridge_flags(p, t, value), ref)
    tri = np.unique(np.sort(t[:, FACE_TABLE], axis=2).reshape(-1, 3), axis=0)
    assert len(tri) == len(inc)  # same (sorted) face order as the reference's np.unique
    got_seg, got_inc = kernels.bridge_samples(p, tri, BRIDGE_SAMPLES)
    assert np.array_equal(got_seg, seg) and np.array_equal(got_inc, inc)


def test_sculpt_candidates_and_guards():
    rng = np.random.default_rng(12)
    p = _cloud(5, 700)
    t = delaunay(p, min_volume=1e-12)
    m, n = len(t), len(p)
    elen = rng.random((m, 6))
    hmid = 0.2 + rng.random((m, 6))
    elen[3, 2] = np.nan  # NaN propagates through the maxima as in ndarray.max
    dist_c = rng.standard_normal(m) * 0.3
    sc = 0.5 + rng.random(m)
    dv = rng.standard_normal(n) * 0.3
    sv = 0.5 + rng.random(n)
    eps_hat, near_rel = 0.1, 0.25
    rho = (elen / hmid).max(axis=1)
    maxlen = elen.max(axis=1)
    shallow = dist_c > -eps_hat * sc * np.maximum(1.0, rho)
    near = (dv[t] > -near_rel * sv[t]).any(axis=1) | (dist_c > -near_rel * sc)
    reach = (dv[t] > -1.1 * maxlen[:, None]).any(axis=1)
    got = kernels.sculpt_candidates(t, elen, hmid, dist_c, sc, dv, sv, eps_hat, near_rel)
    for a, b in zip(got, (shallow, near, reach), strict=True):
        assert np.array_equal(a, b)
    deep_v = rng.random(n) < 0.3
    enters = rng.random((m, 4)) < 0.5
    ref = (deep_v[t] & ~enters) | (dv[t] < -0.4 * sv[t])
    assert np.array_equal(kernels.guarded_vertices(t, deep_v, enters, dv, sv, 0.4), ref)
