"""Delaunay tetrahedralization behind one interface.

The self-organization retriangulates its point set many times; every caller goes through
:func:`delaunay`. Two backends, equal on points in general position: ``"bowyer-watson"``
(:mod:`meshing.bowyer_watson`, incremental insertion with exact predicates, the default
:data:`BACKEND`, about three times faster per call on the self-organization's point sets) and
``"qhull"`` (scipy's). Any change of the Delaunay step re-draws the self-organization's
trajectory (which of the non-unique triangulations of the seed lattice, and the order of the
tets), so the quality bars are checked over seeds (DEVELOPERS.md, ``bench/seeds.py``).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import Delaunay

from meshing._typing import FloatArray, IntArray
from meshing.bowyer_watson import tetrahedralize
from meshing.kernels import edge_list as _edge_list
from meshing.kernels import face_neighbors, sub_neighbors
from meshing.kernels import signed_volumes6 as _signed_volumes6
from meshing.kernels import unique_edges as _unique_edges

# For a det > 0 tet (p0, p1, p2, p3) the face opposite local vertex f, ordered so that
# (b - a) x (c - a) points OUT of the tet (ALGORITHM.md section 3, F_vf).
FACE_TABLE = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)

# The six edges of a tet as local vertex pairs, and for each edge the two other vertices.
EDGE_TABLE = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]], dtype=np.int64)
OPPOSITE_EDGE_PAIRS = np.array([[[0, 2], [1, 3]], [[0, 1], [2, 3]], [[0, 3], [1, 2]]])


def signed_volumes6(points: FloatArray, tets: IntArray) -> FloatArray:
    """Six times the signed volumes.

    points : (n, 3) float
    tets : (m, 4) int
    returns : (m,) float, ``det[p1 - p0, p2 - p0, p3 - p0]``
    """
    return _signed_volumes6(
        np.ascontiguousarray(points, dtype=np.float64), np.ascontiguousarray(tets, dtype=np.int64)
    )


def _signed_volumes6_numpy(points: FloatArray, tets: IntArray) -> FloatArray:
    """:func:`signed_volumes6` in numpy (the reference of the numba kernel)."""
    p0 = points[tets[:, 0]]
    a = points[tets[:, 1]] - p0
    b = points[tets[:, 2]] - p0
    c = points[tets[:, 3]] - p0
    return np.einsum("ij,ij->i", a, np.cross(b, c))


BACKENDS = ("bowyer-watson", "qhull")
BACKEND = "bowyer-watson"
"""The backend :func:`delaunay` uses when the caller names none."""


def delaunay(
    points: FloatArray,
    min_volume: float = 0.0,
    neighbors: bool = False,
    backend: str | None = None,
):
    """Delaunay tetrahedra of ``points``, positively oriented, degenerate ones dropped.

    points : (n, 3) float
    min_volume : tets with ``|6 V| <= min_volume`` are dropped (pass e.g. ``1e-12 * h**3``)
    neighbors : also return the face adjacency (free with both backends)
    backend : one of :data:`BACKENDS`; None: :data:`BACKEND`
    returns : (m, 4) int64 with ``signed_volumes6 > min_volume``; with ``neighbors``, also
              (m, 4) int64, the tet across the face opposite local vertex f (-1: none, or a
              dropped degenerate tet)
    """
    backend = BACKEND if backend is None else backend
    if backend == "bowyer-watson":
        points = np.ascontiguousarray(points, dtype=np.float64)
        tets, nbr = tetrahedralize(points)
        keep = signed_volumes6(points, tets) > min_volume
        if keep.all():
            return (tets, nbr) if neighbors else tets
        return (tets[keep], sub_neighbors(nbr, keep)) if neighbors else tets[keep]
    if backend != "qhull":
        raise ValueError(f"unknown Delaunay backend {backend!r}; expected one of {BACKENDS}")
    tri = Delaunay(points, qhull_options="Qbb Qc Qz Q12")
    tets = np.ascontiguousarray(tri.simplices, dtype=np.int64)
    vol6 = signed_volumes6(points, tets)
    neg = vol6 < 0
    tets[neg] = tets[neg][:, [1, 0, 2, 3]]
    keep = np.abs(vol6) > min_volume
    if not neighbors:
        return tets[keep]
    nbr = np.ascontiguousarray(tri.neighbors, dtype=np.int64)
    nbr[neg] = nbr[neg][:, [1, 0, 2, 3]]
    return tets[keep], sub_neighbors(nbr, keep)


def unique_edges(tets: IntArray, n_points: int, inverse: bool = True):
    """Unique edges of ``tets`` and, for every tet edge, its index in that list.

    inverse : False skips the inverse (returned as None), which is faster
    returns : edges (e, 2) int64 with ``edges[:, 0] < edges[:, 1]``, in lexicographic order;
              inverse (m, 6) int64 into ``edges`` following EDGE_TABLE
    """
    tets = np.ascontiguousarray(tets, dtype=np.int64)
    if not inverse:
        return _edge_list(tets, int(n_points)), None
    return _unique_edges(tets, int(n_points))


def face_keys(tets: IntArray, n_points: int) -> IntArray:
    """Orientation-free int64 key of each of the 4 faces of every tet.

    returns : (m, 4) int64, face f opposite local vertex f
    """
    f = np.sort(tets[:, FACE_TABLE], axis=2)
    n = np.int64(n_points)
    return (f[..., 0] * n + f[..., 1]) * n + f[..., 2]


def boundary_face_mask(tets: IntArray, n_points: int) -> IntArray:
    """Flags of boundary faces: a face is on the boundary iff exactly one tet owns it.

    returns : (m, 4) bool, face f opposite local vertex f
    """
    return tet_neighbors(tets) < 0


def tet_neighbors(tets: IntArray) -> IntArray:
    """Face adjacency of any tets (without Qhull): the tet across each face, -1 if none.

    returns : (m, 4) int64, face f opposite local vertex f
    """
    tets = np.ascontiguousarray(tets, dtype=np.int64)
    if len(tets) and int(tets.max()) >= _KEY_LIMIT:
        return _neighbors_by_sorting(tets)
    return face_neighbors(tets)


_KEY_LIMIT = 2_000_000
"""The hash kernel keys a face by ``(a n + b) n + c``, exact in int64 below this many vertices."""


def _neighbors_by_sorting(tets: IntArray) -> IntArray:
    """:func:`tet_neighbors` for any vertex count: the sorted face triples, lexicographically
    sorted, pair up the two tets of each interior face."""
    tri = np.sort(tets[:, FACE_TABLE], axis=2).reshape(-1, 3)
    order = np.lexsort((tri[:, 2], tri[:, 1], tri[:, 0]))
    st = tri[order]
    pair = np.flatnonzero((st[1:] == st[:-1]).all(axis=1))
    nbr = np.full(len(tri), -1, dtype=np.int64)
    a, b = order[pair], order[pair + 1]
    nbr[a] = b // 4
    nbr[b] = a // 4
    return nbr.reshape(-1, 4)


def oriented_boundary_faces(tets: IntArray, isb: IntArray) -> tuple[IntArray, IntArray]:
    """Outward boundary triangles from the boundary flags.

    returns : faces (k, 3) int64 oriented outward; owner (k,) int64 tet index
    """
    owner, local = np.nonzero(isb)
    faces = tets[owner[:, None], FACE_TABLE[local]]
    return faces, owner
