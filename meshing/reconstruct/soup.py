"""Triangle soups: repair, then the integrated-weight approximant of ALGORITHM.md section 9.

A soup's orientation cannot be trusted, nor its faces. The repair, in order:

1. **Weld and clean**: vertices closer than ``1e-9`` times the diameter are merged (an STL file
   repeats every vertex), faces that lose a vertex or have (near-)zero area are dropped, and
   faces with the same three vertices are kept once.
2. **Consistent patches**: faces that share a manifold edge (one shared by exactly two faces)
   must run through it in opposite directions; a breadth-first walk over those edges flips faces
   to agree with their neighbours and splits the soup into patches.
3. **Outward patches**: a patch that encloses volume (a closed surface, or one with holes) is
   turned so that its signed volume is positive. For the others (fragments, sheets), the
   generalized winding number of the soup without the face itself, ``w_rest``, rises from 0
   outside to 1 inside across a face, so the sign of ``w_rest(c - eta n) - w_rest(c + eta n)``
   (``eta`` half the face diameter) votes on whether the normal ``n`` points out; each patch
   takes the area-weighted verdict of its faces, and the vote is taken again after flips.
   (Inner cavities given as separate closed patches would be turned outward: not handled.)
4. **Strays**: on a face of the true surface the winding number is 1/2 (its principal value,
   the mean of both sides); faces with a sample point where it leaves ``0.5 +- 0.3`` lie inside
   or outside the body (stray triangles, the inner parts of overlapping solids) and go, unless
   they would be most of the area (an open sheet is no body's skin; then all stay). A stray
   that pierces the surface also pushes the true faces around the piercing point out of the
   band; judged again against the faces kept so far, faces of mostly kept patches come back,
   ring by ring, for up to ``STRAY_ROUNDS`` rounds (faces of mostly stray patches never do).
"""

from __future__ import annotations

import logging
import math

import numpy as np
import numpy.typing as npt
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components

from meshing._typing import FloatArray, IntArray
from meshing.reconstruct.field import MLSField
from meshing.reconstruct.kernels import DUNAVANT_BARY, DUNAVANT_W
from meshing.reconstruct.node import DataError, DataNode, clip_box, finite_rows, sample_rows
from meshing.reconstruct.tree import TRIANGLES, build_tree

__all__ = ["TriangleSoup", "repair_soup"]

log = logging.getLogger(__name__)

WELD_REL = 1e-9
"""Vertices closer than this times the diameter are one."""

AREA_REL = 1e-14
"""Faces with area below this times the squared diameter are degenerate."""

STRAY_BAND = 0.3
"""A face is stray when its winding number leaves ``0.5 +- STRAY_BAND`` at a sample point."""

STRAY_ROUNDS = 10
"""Rounds that give back the faces of mostly kept patches wrongly taken for strays."""

MAX_VOTES = 4
"""Rounds of the patch orientation vote."""

ENCLOSING = 0.05
"""A patch encloses volume when ``|V| > ENCLOSING`` times that of a sphere of its area."""

_STRAY_BARY = np.array([[0.6, 0.2, 0.2], [0.2, 0.6, 0.2], [0.2, 0.2, 0.6]])


def _check_arrays(vertices: npt.ArrayLike, faces: npt.ArrayLike) -> tuple[FloatArray, IntArray]:
    v = finite_rows(vertices, 3, "vertices")
    if v.shape[0] < 3:
        raise DataError("vertices", f"needs at least 3 vertices, got {v.shape[0]}")
    f_raw = np.asarray(faces)
    if f_raw.size == 0:
        raise DataError("faces", "no faces")
    if f_raw.ndim != 2 or f_raw.shape[1] != 3:
        raise DataError("faces", f"must have shape (m, 3), got {f_raw.shape}")
    if not np.issubdtype(f_raw.dtype, np.integer):
        fl = np.asarray(f_raw, dtype=np.float64)
        nonint = np.flatnonzero(~np.all(np.isfinite(fl) & (fl == np.round(fl)), axis=1))
        if nonint.size:
            raise DataError(f"faces[{nonint[0]}]", f"indices must be integers: {f_raw[nonint[0]]}")
    f = f_raw.astype(np.int64)
    out = np.flatnonzero(((f < 0) | (f >= v.shape[0])).any(axis=1))
    if out.size:
        raise DataError(
            f"faces[{out[0]}]",
            f"index out of range: {f[out[0]].tolist()} with {v.shape[0]} vertices",
        )
    return v, f


def _geometry(v: FloatArray, f: IntArray):
    """Per face: vertices (m, 3, 3), unit normals (m, 3), areas (m,), centroids, diameters."""
    geo = v[f]
    cr = np.cross(geo[:, 1] - geo[:, 0], geo[:, 2] - geo[:, 0])
    area2 = np.linalg.norm(cr, axis=1)
    nrm = cr / np.where(area2 > 0, area2, 1.0)[:, None]
    diam = np.max(
        [np.linalg.norm(geo[:, i] - geo[:, (i + 1) % 3], axis=1) for i in range(3)], axis=0
    )
    return geo, nrm, 0.5 * area2, geo.mean(axis=1), diam


def _solid_angles(x: FloatArray, geo: FloatArray) -> FloatArray:
    """Signed solid angle of triangle ``geo[i] (3, 3)`` seen from ``x[i]``, vectorized (n,)."""
    a, b, c = (geo[:, k] - x for k in range(3))
    la, lb, lc = (np.linalg.norm(t, axis=1) for t in (a, b, c))
    det = np.einsum("ij,ij->i", a, np.cross(b, c))
    den = (
        la * lb * lc
        + np.einsum("ij,ij->i", a, b) * lc
        + np.einsum("ij,ij->i", a, c) * lb
        + np.einsum("ij,ij->i", b, c) * la
    )
    return 2.0 * np.arctan2(det, den)


def _patches(f: IntArray) -> tuple[IntArray, npt.NDArray[np.bool_]]:
    """Patch label of each face and the flips that make each patch consistent."""
    m = f.shape[0]
    a = f.ravel()
    b = f[:, [1, 2, 0]].ravel()
    face = np.repeat(np.arange(m), 3)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    forward = a < b
    key = lo * (int(f.max()) + 1) + hi
    order = np.argsort(key, kind="stable")
    ks = key[order]
    # runs of equal keys; a manifold edge has a run of exactly two
    starts = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[starts, ks.size])
    two = starts[counts == 2]
    f1, f2 = face[order[two]], face[order[two + 1]]
    same_dir = forward[order[two]] == forward[order[two + 1]]  # needs a relative flip
    graph = coo_matrix(
        (np.r_[same_dir, same_dir].astype(np.int8) + 1, (np.r_[f1, f2], np.r_[f2, f1])),
        shape=(m, m),
    ).tocsr()
    n_comp, label = connected_components(graph, directed=False)
    flip = np.zeros(m, dtype=bool)
    seen = np.zeros(m, dtype=bool)
    indptr, indices, data = graph.indptr, graph.indices, graph.data
    for root in range(m):
        if seen[root]:
            continue
        order_bfs, pred = breadth_first_order(graph, root, directed=False)
        seen[order_bfs] = True
        for node in order_bfs[1:]:
            p = pred[node]
            row = slice(indptr[p], indptr[p + 1])
            k = np.flatnonzero(indices[row] == node)[0]
            rel = data[row][k] == 2
            flip[node] = flip[p] ^ rel
    return label, flip


def repair_soup(vertices: npt.ArrayLike, faces: npt.ArrayLike) -> tuple[FloatArray, IntArray, dict]:
    """Clean, orient and filter a soup (module docstring); returns ``(V, F, stats)``."""
    v, f = _check_arrays(vertices, faces)
    stats: dict[str, int] = {"faces_in": int(f.shape[0])}
    diam = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    if diam == 0.0:
        raise DataError("vertices", "all vertices are equal")
    # 1. weld and clean
    key = np.round(v / (WELD_REL * diam)).astype(np.int64)
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    v = v[first]
    f = inverse.reshape(-1)[f]
    stats["vertices_welded"] = int(key.shape[0] - v.shape[0])
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])
    _, _, area, _, _ = _geometry(v, f)
    degenerate = repeated | (area <= AREA_REL * diam * diam)
    f = f[~degenerate]
    stats["degenerate"] = int(degenerate.sum())
    if f.shape[0] == 0:
        raise DataError("faces", "every face is degenerate (zero area)")
    _, keep = np.unique(np.sort(f, axis=1), axis=0, return_index=True)
    stats["duplicates"] = int(f.shape[0] - keep.size)
    f = f[np.sort(keep)]
    # 2. consistent patches
    label, flip = _patches(f)
    f[flip] = f[flip][:, [0, 2, 1]]
    flips = flip.copy()
    # 3. outward patches: those that enclose volume by the sign of it, the others by the vote
    n_patch = int(label.max()) + 1
    geo, nrm, area, ctr, fdiam = _geometry(v, f)
    c0 = np.average(ctr, axis=0, weights=area)
    vol = np.bincount(label, weights=area * np.einsum("ij,ij->i", nrm, ctr - c0), minlength=n_patch)
    parea = np.bincount(label, weights=area, minlength=n_patch)
    enclosing = np.abs(vol) / 3.0 > ENCLOSING * parea**1.5 / (6.0 * math.sqrt(math.pi))
    wrong = enclosing & (vol < 0)
    for _ in range(MAX_VOTES):
        if wrong.any():
            bad = wrong[label]
            f[bad] = f[bad][:, [0, 2, 1]]
            flips ^= bad
        if enclosing.all():
            break
        geo, nrm, area, ctr, fdiam = _geometry(v, f)
        tree = build_tree(TRIANGLES, geo, nrm, area)
        eta = 0.5 * fdiam[:, None]
        x_in = ctr - eta * nrm
        x_out = ctr + eta * nrm
        inv4pi = 1.0 / (4.0 * math.pi)
        w_in = tree.winding(x_in) - _solid_angles(x_in, geo) * inv4pi
        w_out = tree.winding(x_out) - _solid_angles(x_out, geo) * inv4pi
        vote = np.bincount(label, weights=area * (w_in - w_out), minlength=n_patch)
        wrong = ~enclosing & (vote < 0)
        if not wrong.any():
            break
    stats["flipped"] = int(flips.sum())
    stats["patches"] = n_patch
    # 4. strays: the principal value of the winding number (mean of both sides) at 3 points
    geo, nrm, area, ctr, fdiam = _geometry(v, f)
    samples = np.einsum("sk,mkd->msd", _STRAY_BARY, geo)
    off = (1e-6 * fdiam)[:, None, None] * nrm[:, None, :]

    def strays_against(keep, judge):
        """Faces ``judge`` out of the band of the winding number of the faces ``keep``; a face's
        own contribution cancels in the principal value, so kept or not it is judged alike."""
        tree = build_tree(TRIANGLES, geo[keep], nrm[keep], area[keep])
        s = samples[judge]
        o = off[judge]
        w_pv = 0.5 * (
            tree.winding((s + o).reshape(-1, 3)) + tree.winding((s - o).reshape(-1, 3))
        ).reshape(-1, 3)
        return np.any(np.abs(w_pv - 0.5) > STRAY_BAND, axis=1)

    everything = np.ones(f.shape[0], dtype=bool)
    stray = strays_against(everything, everything)
    if area[stray].sum() > 0.5 * area.sum():
        # not the skin of a body (an open sheet has winding numbers near 0 on itself): keep all
        log.info("soup: winding numbers do not describe a closed body; no stray removal")
        stray[:] = False
    # a stray that pierces the surface also pushes the winding number of the true faces around
    # the piercing point out of the band; judged again against the faces kept so far, faces of
    # patches that are mostly kept come back (from the rim of such a hole inwards, one ring a
    # round); faces of patches that are mostly stray (the strays themselves) never do
    for _ in range(STRAY_ROUNDS):
        kept_area = np.bincount(label, weights=area * ~stray, minlength=n_patch)
        judge = np.flatnonzero(stray & (kept_area[label] > 0.5 * parea[label]))
        if judge.size == 0:
            break
        back = judge[~strays_against(~stray, judge)]
        if back.size == 0:
            break
        stray[back] = False
    f = f[~stray]
    stats["strays"] = int(stray.sum())
    stats["faces"] = int(f.shape[0])
    return v, f, stats


class TriangleSoup(DataNode):
    """A body from a triangle soup (``{"type": "soup"}``).

    Parameters
    ----------
    vertices : (k, 3) float
    faces : (m, 3) int
        Indices into ``vertices``; orientation, duplicates, holes and strays are repaired.
    epsilon : float, optional
        Smoothing length; default 1 % of the diameter of the data.
    repair : bool
        Run :func:`repair_soup` (default); off, the faces are taken as they are, with their
        orientation, after dropping degenerate ones.
    """

    type = "soup"

    def __init__(self, vertices, faces, epsilon=None, name=None, repair=True):
        self.name = name
        if repair:
            v, f, self.repair_stats = repair_soup(vertices, faces)
        else:
            v, f = _check_arrays(vertices, faces)
            self.repair_stats = {"faces_in": int(f.shape[0])}
        geo, nrm, area, _, _ = _geometry(v, f)
        ok = area > 0
        geo, nrm, area = geo[ok], nrm[ok], area[ok]
        lo, hi = geo.reshape(-1, 3).min(axis=0), geo.reshape(-1, 3).max(axis=0)
        diam = float(np.linalg.norm(hi - lo))
        eps = 0.01 * diam if epsilon is None else float(epsilon)
        self.field = MLSField(build_tree(TRIANGLES, geo, nrm, area), eps)
        quad = np.einsum("qk,mkd->mqd", DUNAVANT_BARY, geo).reshape(-1, 3)
        weights = (area[:, None] * DUNAVANT_W[None, :]).ravel()
        self.field.set_mean(quad, weights)
        self.epsilon = eps
        self.lo, self.hi = clip_box(lo, hi, eps)
        used = np.unique(f)
        self.samples = sample_rows(v[used])
        self.vertices, self.faces = v, f
