"""Incremental Delaunay tetrahedralization (Bowyer-Watson) with exact predicates.

The self-organization retriangulates a few thousand to a few hundred thousand points every
iteration. Qhull lifts the points to a 4-d convex hull and spends most of its time in general
machinery; this module inserts the points one by one into a Delaunay tetrahedralization:

1. order: a biased randomized insertion order (BRIO, Amenta-Choi-Rote): the points are
   shuffled and cut into rounds of doubling size, each round sorted along a Morton curve, so
   that consecutive insertions are close and the walk from the last new tet is short;
2. locate: a visibility walk from the last tet created (step across any face that has the
   new point strictly on its other side);
3. cavity: the tets whose open circumball contains the point, grown from the located tet
   over face neighbours;
4. star: each face of the cavity's boundary joined to the point.

The convex hull is closed by "ghost" tets that have the vertex at infinity (index ``n``) in
place of one vertex: a ghost conflicts with a point strictly beyond its hull face, or on the
face's plane inside the circumcircle (which is the finite neighbour's circumsphere there).
Treating the vertex at infinity as a real point far outside, every tet is positively
oriented, and replacing one vertex of a cavity tet by the new point keeps it so.

Predicates: orientation and in-sphere are evaluated in floating point with Shewchuk's
forward error bounds (stage A of "Adaptive precision floating-point arithmetic and fast
robust geometric predicates", 1997); when the bound does not decide the sign the determinant
is evaluated exactly with floating-point expansions (two-sum, two-product, scale, sum), so
every decision is the sign of the true determinant. With the strict test (a point on a
circumsphere is not in conflict) degenerate input such as the BCC seed lattice gives a valid
Delaunay tetrahedralization, without flat tets; a point equal to an earlier one is skipped
(it is in no tet), as Qhull does.

Conventions (those of :mod:`meshing.delaunay`): ``orient(p0, p1, p2, p3) =
det[p1 - p0, p2 - p0, p3 - p0]`` is positive for a kept tet; ``neighbors[t, f]`` is the tet
across the face opposite local vertex ``f``.
"""

from __future__ import annotations

import numba as nb
import numpy as np

from meshing._typing import FloatArray, IntArray

_JIT = dict(cache=True, nogil=True, fastmath=False)

_EPS = 2.0**-53
_SPLITTER = 134217729.0  # 2^27 + 1
_O3D_ERR = (7.0 + 56.0 * _EPS) * _EPS
_ISP_ERR = (16.0 + 224.0 * _EPS) * _EPS
MAX_POINTS = 100_000_000
"""Most points :func:`tetrahedralize` takes: the tets (about 6.5 per point, slots for 7 per
point and room to double) are numbered in int32."""
_OTHER3 = np.array([[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]], dtype=np.int64)

# ----------------------------------------------------------------- expansion arithmetic
# An expansion is a 1-d float64 array of nonoverlapping components in increasing magnitude
# whose exact sum is the value; the sign of the value is the sign of the last component.


@nb.njit(inline="always", **_JIT)
def _two_sum(a, b):
    x = a + b
    bv = x - a
    av = x - bv
    return x, (a - av) + (b - bv)


@nb.njit(inline="always", **_JIT)
def _two_diff(a, b):
    x = a - b
    bv = a - x
    av = x + bv
    return x, (a - av) + (bv - b)


@nb.njit(inline="always", **_JIT)
def _split(a):
    c = _SPLITTER * a
    hi = c - (c - a)
    return hi, a - hi


@nb.njit(inline="always", **_JIT)
def _two_prod(a, b):
    x = a * b
    ahi, alo = _split(a)
    bhi, blo = _split(b)
    err = x - ahi * bhi
    err -= alo * bhi
    err -= ahi * blo
    return x, alo * blo - err


@nb.njit(**_JIT)
def _diff(a, b):
    """The exact difference ``a - b`` of two doubles as an expansion."""
    x, y = _two_diff(a, b)
    out = np.empty(2)
    k = 0
    if y != 0.0:
        out[k] = y
        k += 1
    if x != 0.0 or k == 0:
        out[k] = x
        k += 1
    return out[:k]


@nb.njit(**_JIT)
def _grow(e, b):
    """``e + b`` (Shewchuk's GROW-EXPANSION with zero elimination)."""
    out = np.empty(e.size + 1)
    q = b
    k = 0
    for i in range(e.size):
        q, h = _two_sum(q, e[i])
        if h != 0.0:
            out[k] = h
            k += 1
    if q != 0.0 or k == 0:
        out[k] = q
        k += 1
    return out[:k]


@nb.njit(**_JIT)
def _add(e, f):
    """``e + f`` (Shewchuk's FAST-EXPANSION-SUM with zero elimination: merge the components
    by magnitude, then sweep them with two-sums)."""
    ne, nf = e.size, f.size
    out = np.empty(ne + nf)
    i = 0
    j = 0
    enow = e[0]
    fnow = f[0]
    if (fnow > enow) == (fnow > -enow):
        q = enow
        i += 1
    else:
        q = fnow
        j += 1
    k = 0
    if i < ne and j < nf:
        enow = e[i]
        fnow = f[j]
        if (fnow > enow) == (fnow > -enow):
            x = enow + q
            h = q - (x - enow)
            i += 1
        else:
            x = fnow + q
            h = q - (x - fnow)
            j += 1
        q = x
        if h != 0.0:
            out[k] = h
            k += 1
        while i < ne and j < nf:
            enow = e[i]
            fnow = f[j]
            if (fnow > enow) == (fnow > -enow):
                q, h = _two_sum(q, enow)
                i += 1
            else:
                q, h = _two_sum(q, fnow)
                j += 1
            if h != 0.0:
                out[k] = h
                k += 1
    while i < ne:
        q, h = _two_sum(q, e[i])
        i += 1
        if h != 0.0:
            out[k] = h
            k += 1
    while j < nf:
        q, h = _two_sum(q, f[j])
        j += 1
        if h != 0.0:
            out[k] = h
            k += 1
    if q != 0.0 or k == 0:
        out[k] = q
        k += 1
    return out[:k]


@nb.njit(**_JIT)
def _neg(e):
    return -e


@nb.njit(**_JIT)
def _scale(e, b):
    """``e * b`` (SCALE-EXPANSION with zero elimination)."""
    out = np.empty(2 * e.size)
    k = 0
    q, h = _two_prod(e[0], b)
    if h != 0.0:
        out[k] = h
        k += 1
    for i in range(1, e.size):
        p1, p0 = _two_prod(e[i], b)
        s, h = _two_sum(q, p0)
        if h != 0.0:
            out[k] = h
            k += 1
        q = p1 + s
        h = s - (q - p1)
        if h != 0.0:
            out[k] = h
            k += 1
    if q != 0.0 or k == 0:
        out[k] = q
        k += 1
    return out[:k]


@nb.njit(**_JIT)
def _mul(e, f):
    """``e * f``: the sum of ``e`` scaled by each component of ``f``."""
    r = _scale(e, f[0])
    for j in range(1, f.size):
        r = _add(r, _scale(e, f[j]))
    return r


@nb.njit(**_JIT)
def _sign(e) -> int:
    v = e[e.size - 1]
    return 1 if v > 0.0 else (-1 if v < 0.0 else 0)


@nb.njit(**_JIT)
def _det2(a, b, c, d):
    """``a d - b c`` of expansions."""
    return _add(_mul(a, d), _neg(_mul(b, c)))


# ------------------------------------------------------------------------ predicates


@nb.njit(**_JIT)
def _orient_exact(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz) -> int:
    ux, uy, uz = _diff(bx, ax), _diff(by, ay), _diff(bz, az)
    vx, vy, vz = _diff(cx, ax), _diff(cy, ay), _diff(cz, az)
    wx, wy, wz = _diff(dx, ax), _diff(dy, ay), _diff(dz, az)
    d = _mul(ux, _det2(vy, vz, wy, wz))
    d = _add(d, _neg(_mul(uy, _det2(vx, vz, wx, wz))))
    d = _add(d, _mul(uz, _det2(vx, vy, wx, wy)))
    return _sign(d)


# The predicates take coordinates, not an array and row indices: numba counts references to
# arrays passed into a function (atomic increments and decrements, 20 % of the insertion time
# when the in-sphere test took the points array), and it counts none for floats.


@nb.njit(inline="always", **_JIT)
def _orient(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz) -> int:
    """Sign of ``det[b - a, c - a, d - a]``, exact."""
    # Shewchuk's orient3d(a, b, c, d) = det[a - d, b - d, c - d] = -det[b - a, c - a, d - a]
    adx = ax - dx
    bdx = bx - dx
    cdx = cx - dx
    ady = ay - dy
    bdy = by - dy
    cdy = cy - dy
    adz = az - dz
    bdz = bz - dz
    cdz = cz - dz
    bdxcdy = bdx * cdy
    cdxbdy = cdx * bdy
    cdxady = cdx * ady
    adxcdy = adx * cdy
    adxbdy = adx * bdy
    bdxady = bdx * ady
    det = adz * (bdxcdy - cdxbdy) + bdz * (cdxady - adxcdy) + cdz * (adxbdy - bdxady)
    perm = (
        (abs(bdxcdy) + abs(cdxbdy)) * abs(adz)
        + (abs(cdxady) + abs(adxcdy)) * abs(bdz)
        + (abs(adxbdy) + abs(bdxady)) * abs(cdz)
    )
    bound = _O3D_ERR * perm
    if det > bound:
        return -1
    if -det > bound:
        return 1
    return _orient_exact(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz)


@nb.njit(**_JIT)
def orient(P, i0, i1, i2, i3) -> int:
    """Sign of ``det[p1 - p0, p2 - p0, p3 - p0]``, exact.

    P : (n, 3) float64; i0..i3 : row indices
    """
    return _orient(
        P[i0, 0],
        P[i0, 1],
        P[i0, 2],
        P[i1, 0],
        P[i1, 1],
        P[i1, 2],
        P[i2, 0],
        P[i2, 1],
        P[i2, 2],
        P[i3, 0],
        P[i3, 1],
        P[i3, 2],
    )


@nb.njit(**_JIT)
def _insphere_exact(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz, qx, qy, qz) -> int:
    ex = [_diff(ax, qx), _diff(bx, qx), _diff(cx, qx), _diff(dx, qx)]
    ey = [_diff(ay, qy), _diff(by, qy), _diff(cy, qy), _diff(dy, qy)]
    ez = [_diff(az, qz), _diff(bz, qz), _diff(cz, qz), _diff(dz, qz)]
    lift = [
        _add(_add(_mul(ex[k], ex[k]), _mul(ey[k], ey[k])), _mul(ez[k], ez[k])) for k in range(4)
    ]
    # det of the 4x4 [x y z lift] by the lift column: sum_k (-1)^(k+3) lift_k M_k, M_k the
    # 3x3 minor of the other three rows
    total = np.zeros(1)
    for k in range(4):
        a = _OTHER3[k, 0]
        b = _OTHER3[k, 1]
        c = _OTHER3[k, 2]
        m = _mul(ex[a], _det2(ey[b], ez[b], ey[c], ez[c]))
        m = _add(m, _neg(_mul(ey[a], _det2(ex[b], ez[b], ex[c], ez[c]))))
        m = _add(m, _mul(ez[a], _det2(ex[b], ey[b], ex[c], ey[c])))
        term = _mul(lift[k], m)
        if k % 2 == 0:
            term = _neg(term)
        total = _add(total, term)
    # that determinant is negative for q inside a positively oriented tet
    return -_sign(total)


@nb.njit(inline="always", **_JIT)
def _insphere(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz, qx, qy, qz) -> int:
    """+1 if q is strictly inside the circumsphere of the positively oriented tet
    ``(a, b, c, d)``, -1 if strictly outside, 0 on it; exact."""
    ex = ax - qx
    bx_ = bx - qx
    cx_ = cx - qx
    dx_ = dx - qx
    ey = ay - qy
    by_ = by - qy
    cy_ = cy - qy
    dy_ = dy - qy
    ez = az - qz
    bz_ = bz - qz
    cz_ = cz - qz
    dz_ = dz - qz
    # Shewchuk's insphere(a, b, c, d, e), positive inside for his orientation, which is the
    # opposite of ours
    aexbey = ex * by_
    bexaey = bx_ * ey
    ab = aexbey - bexaey
    bexcey = bx_ * cy_
    cexbey = cx_ * by_
    bc = bexcey - cexbey
    cexdey = cx_ * dy_
    dexcey = dx_ * cy_
    cd = cexdey - dexcey
    dexaey = dx_ * ey
    aexdey = ex * dy_
    da = dexaey - aexdey
    aexcey = ex * cy_
    cexaey = cx_ * ey
    ac = aexcey - cexaey
    bexdey = bx_ * dy_
    dexbey = dx_ * by_
    bd = bexdey - dexbey
    abc = ez * bc - bz_ * ac + cz_ * ab
    bcd = bz_ * cd - cz_ * bd + dz_ * bc
    cda = cz_ * da + dz_ * ac + ez * cd
    dab = dz_ * ab + ez * bd + bz_ * da
    alift = ex * ex + ey * ey + ez * ez
    blift = bx_ * bx_ + by_ * by_ + bz_ * bz_
    clift = cx_ * cx_ + cy_ * cy_ + cz_ * cz_
    dlift = dx_ * dx_ + dy_ * dy_ + dz_ * dz_
    det = (dlift * abc - clift * dab) + (blift * cda - alift * bcd)
    aezp, bezp, cezp, dezp = abs(ez), abs(bz_), abs(cz_), abs(dz_)
    aexbeyp, bexaeyp = abs(aexbey), abs(bexaey)
    bexceyp, cexbeyp = abs(bexcey), abs(cexbey)
    cexdeyp, dexceyp = abs(cexdey), abs(dexcey)
    dexaeyp, aexdeyp = abs(dexaey), abs(aexdey)
    aexceyp, cexaeyp = abs(aexcey), abs(cexaey)
    bexdeyp, dexbeyp = abs(bexdey), abs(dexbey)
    perm = (
        ((cexdeyp + dexceyp) * bezp + (dexbeyp + bexdeyp) * cezp + (bexceyp + cexbeyp) * dezp)
        * alift
        + ((dexaeyp + aexdeyp) * cezp + (aexceyp + cexaeyp) * dezp + (cexdeyp + dexceyp) * aezp)
        * blift
        + ((aexbeyp + bexaeyp) * dezp + (bexdeyp + dexbeyp) * aezp + (dexaeyp + aexdeyp) * bezp)
        * clift
        + ((bexceyp + cexbeyp) * aezp + (cexaeyp + aexceyp) * bezp + (aexbeyp + bexaeyp) * cezp)
        * dlift
    )
    bound = _ISP_ERR * perm
    if det > bound:
        return -1
    if -det > bound:
        return 1
    return _insphere_exact(ax, ay, az, bx, by, bz, cx, cy, cz, dx, dy, dz, qx, qy, qz)


@nb.njit(**_JIT)
def insphere(P, i0, i1, i2, i3, q) -> int:
    """+1 if point ``q`` is strictly inside the circumsphere of the positively oriented
    tet ``(i0, i1, i2, i3)``, -1 if strictly outside, 0 on it; exact.

    P : (n, 3) float64; indices are rows of P
    """
    return _insphere(
        P[i0, 0],
        P[i0, 1],
        P[i0, 2],
        P[i1, 0],
        P[i1, 1],
        P[i1, 2],
        P[i2, 0],
        P[i2, 1],
        P[i2, 2],
        P[i3, 0],
        P[i3, 1],
        P[i3, 2],
        P[q, 0],
        P[q, 1],
        P[q, 2],
    )


# --------------------------------------------------------------------- triangulation


@nb.njit(**_JIT)
def _conflict(P, tv, nbr, t, q, inf) -> bool:
    """Is the open circumball of tet ``t`` (finite or ghost) containing point ``q``?"""
    j = -1
    for i in range(4):
        if tv[t, i] == inf:
            j = i
    if j < 0:
        return insphere(P, tv[t, 0], tv[t, 1], tv[t, 2], tv[t, 3], q) > 0
    v0 = q if j == 0 else tv[t, 0]
    v1 = q if j == 1 else tv[t, 1]
    v2 = q if j == 2 else tv[t, 2]
    v3 = q if j == 3 else tv[t, 3]
    o = orient(P, v0, v1, v2, v3)
    if o != 0:
        return o > 0
    f = nbr[t, j]
    return insphere(P, tv[f, 0], tv[f, 1], tv[f, 2], tv[f, 3], q) > 0


@nb.njit(**_JIT)
def _first_tet(P, order):
    """Four affinely independent points of ``order``, far apart; (-1, ...) if none."""
    m = order.size
    i0 = order[0]
    best, i1 = 0.0, -1
    for k in range(m):
        v = order[k]
        d = (P[v, 0] - P[i0, 0]) ** 2 + (P[v, 1] - P[i0, 1]) ** 2 + (P[v, 2] - P[i0, 2]) ** 2
        if d > best:
            best, i1 = d, v
    if i1 < 0:
        return -1, -1, -1, -1
    ux, uy, uz = P[i1, 0] - P[i0, 0], P[i1, 1] - P[i0, 1], P[i1, 2] - P[i0, 2]
    best, i2 = 0.0, -1
    for k in range(m):
        v = order[k]
        wx, wy, wz = P[v, 0] - P[i0, 0], P[v, 1] - P[i0, 1], P[v, 2] - P[i0, 2]
        cx, cy, cz = uy * wz - uz * wy, uz * wx - ux * wz, ux * wy - uy * wx
        d = cx * cx + cy * cy + cz * cz
        if d > best:
            best, i2 = d, v
    best, i3 = 0.0, -1
    if i2 >= 0:
        vx, vy, vz = P[i2, 0] - P[i0, 0], P[i2, 1] - P[i0, 1], P[i2, 2] - P[i0, 2]
        for k in range(m):
            v = order[k]
            wx, wy, wz = P[v, 0] - P[i0, 0], P[v, 1] - P[i0, 1], P[v, 2] - P[i0, 2]
            d = abs(ux * (vy * wz - vz * wy) - uy * (vx * wz - vz * wx) + uz * (vx * wy - vy * wx))
            if d > best:
                best, i3 = d, v
    if i3 >= 0 and orient(P, i0, i1, i2, i3) != 0:
        return i0, i1, i2, i3
    # nearly degenerate in floating point: search exactly
    for a in range(m):
        for b in range(m):
            if orient(P, i0, i1, order[a], order[b]) != 0:
                return i0, i1, order[a], order[b]
    return -1, -1, -1, -1


_DONE, _GROW_WORK, _GROW_TETS = 0, 1, 2


@nb.njit(**_JIT)
def _insert(P, order, k0, tv, nbr, alive, mark, free, work, edge, head, hstamp, inserted, st):
    """Insert the points ``order[k0:]`` into the triangulation held by the arrays, until
    all are in or an array is too small for the next one.

    The arrays are fixed for the whole call (the caller grows them): numba counts no
    references to arrays in the loop that way.

    tv, nbr : (cap, 4) int32 tet vertices (``n`` the vertex at infinity) and neighbours
    alive : (cap,) bool; mark : (cap,) int32 cavity stamps; free : (cap,) int32 free slots
    work : (5, w) int64 per-insertion scratch (stack, cavity, boundary tet, its face, new tet)
    edge : (4, 3 w) int64 scratch for gluing the new tets (end, tet, face, next)
    head, hstamp : (n + 1,) int64 edge lists by smaller end and their stamps
    inserted : (n,) bool
    st : (5,) int64 [top, nfree, last, stamp, rnd]: the state between calls (rnd the bits of
         the walk's xorshift generator)
    returns : (k, code): points ``order[:k]`` are done; code _DONE, _GROW_WORK (a cavity
              outgrew ``work``) or _GROW_TETS (the star needs more tet slots)
    """
    inf = P.shape[0]
    m = order.size
    cap = tv.shape[0]
    w = work.shape[1]
    stack, cav, bt, bi, newt = work[0], work[1], work[2], work[3], work[4]
    eb, et, ej, enext = edge[0], edge[1], edge[2], edge[3]
    top, nfree, last, stamp = st[0], st[1], st[2], st[3]
    rnd = np.uint64(st[4])
    for kk in range(k0, m):
        q = order[kk]
        if inserted[q]:
            continue
        qx, qy, qz = P[q, 0], P[q, 1], P[q, 2]
        rnd0 = rnd  # a retry after growing the arrays walks the same way
        # ---- locate: visibility walk from `last`
        t = last
        if not alive[t]:
            t = 0
            while not alive[t]:
                t += 1
        for i in range(4):
            if tv[t, i] == inf:
                t = nbr[t, i]
                break
        while True:
            j = -1
            for i in range(4):
                if tv[t, i] == inf:
                    j = i
            if j >= 0:
                break  # stepped out of the hull across a face with q strictly beyond it
            rnd ^= rnd << np.uint64(13)
            rnd ^= rnd >> np.uint64(7)
            rnd ^= rnd << np.uint64(17)
            r = int(rnd & np.uint64(3))
            moved = False
            for s in range(4):
                i = (r + s) & 3
                v0 = q if i == 0 else tv[t, 0]
                v1 = q if i == 1 else tv[t, 1]
                v2 = q if i == 2 else tv[t, 2]
                v3 = q if i == 3 else tv[t, 3]
                if (
                    _orient(
                        P[v0, 0],
                        P[v0, 1],
                        P[v0, 2],
                        P[v1, 0],
                        P[v1, 1],
                        P[v1, 2],
                        P[v2, 0],
                        P[v2, 1],
                        P[v2, 2],
                        P[v3, 0],
                        P[v3, 1],
                        P[v3, 2],
                    )
                    < 0
                ):
                    t = nbr[t, i]
                    moved = True
                    break
            if not moved:
                break
        if not _conflict(P, tv, nbr, t, q, inf):
            continue  # q equals a vertex of t
        # ---- cavity
        stamp += 1
        mark[t] = stamp
        stack[0] = t
        ns = 1
        nc = 0
        nbnd = 0
        while ns > 0:
            ns -= 1
            c = stack[ns]
            if nc == w:
                st[0], st[1], st[2], st[3], st[4] = top, nfree, last, stamp, np.int64(rnd0)
                return kk, _GROW_WORK
            cav[nc] = c
            nc += 1
            for i in range(4):
                o = nbr[c, i]
                if mark[o] == stamp:
                    continue
                conflict = False
                if mark[o] != -stamp:
                    a0, a1, a2, a3 = tv[o, 0], tv[o, 1], tv[o, 2], tv[o, 3]
                    if a0 != inf and a1 != inf and a2 != inf and a3 != inf:
                        conflict = (
                            _insphere(
                                P[a0, 0],
                                P[a0, 1],
                                P[a0, 2],
                                P[a1, 0],
                                P[a1, 1],
                                P[a1, 2],
                                P[a2, 0],
                                P[a2, 1],
                                P[a2, 2],
                                P[a3, 0],
                                P[a3, 1],
                                P[a3, 2],
                                qx,
                                qy,
                                qz,
                            )
                            > 0
                        )
                    else:
                        conflict = _conflict(P, tv, nbr, o, q, inf)
                if conflict:
                    mark[o] = stamp
                    if ns == w:
                        st[0], st[1], st[2], st[3], st[4] = top, nfree, last, stamp, np.int64(rnd0)
                        return kk, _GROW_WORK
                    stack[ns] = o
                    ns += 1
                else:
                    mark[o] = -stamp
                    if nbnd == w:
                        st[0], st[1], st[2], st[3], st[4] = top, nfree, last, stamp, np.int64(rnd0)
                        return kk, _GROW_WORK
                    bt[nbnd] = c
                    bi[nbnd] = i
                    nbnd += 1
        if nbnd > nfree + cap - top:
            st[0], st[1], st[2], st[3], st[4] = top, nfree, last, stamp, np.int64(rnd0)
            return kk, _GROW_TETS
        # ---- star: a new tet on every boundary face
        for k in range(nbnd):
            if nfree > 0:
                nfree -= 1
                s = free[nfree]
            else:
                s = top
                top += 1
            newt[k] = s
        for k in range(nbnd):
            c = bt[k]
            i = bi[k]
            s = newt[k]
            o = nbr[c, i]
            for p in range(4):
                tv[s, p] = tv[c, p]
            tv[s, i] = q
            nbr[s, i] = o
            for p in range(4):
                if nbr[o, p] == c:
                    nbr[o, p] = s
            alive[s] = True
            mark[s] = 0
        # the cavity tets die (after the star read them); the free list holds distinct slots
        # below top <= cap, so it never overflows
        for k in range(nc):
            c = cav[k]
            alive[c] = False
            free[nfree] = c
            nfree += 1
        # ---- glue the new tets along the edges of the boundary (two faces per edge)
        ne = 0
        for k in range(nbnd):
            s = newt[k]
            i = bi[k]
            for j in range(4):
                if j == i:
                    continue
                # the face opposite j holds q and the edge of the two other vertices
                a = -1
                b = -1
                for p in range(4):
                    if p != i and p != j:
                        if a < 0:
                            a = tv[s, p]
                        else:
                            b = tv[s, p]
                if a > b:
                    a, b = b, a
                if hstamp[a] != stamp:
                    hstamp[a] = stamp
                    head[a] = -1
                e = head[a]
                prev = -1
                while e >= 0 and eb[e] != b:
                    prev = e
                    e = enext[e]
                if e >= 0:
                    o = et[e]
                    nbr[s, j] = o
                    nbr[o, ej[e]] = s
                    if prev < 0:
                        head[a] = enext[e]
                    else:
                        enext[prev] = enext[e]
                else:
                    eb[ne] = b
                    et[ne] = s
                    ej[ne] = j
                    enext[ne] = head[a]
                    head[a] = ne
                    ne += 1
        inserted[q] = True
        last = newt[nbnd - 1]
    st[0], st[1], st[2], st[3], st[4] = top, nfree, last, stamp, np.int64(rnd)
    return m, _DONE


@nb.njit(**_JIT)
def _grown(a, rows):
    """``a`` with its first axis grown to ``rows``, the new rows zero."""
    shape = (rows,) + a.shape[1:]
    out = np.zeros(shape, dtype=a.dtype)
    out[: a.shape[0]] = a
    return out


@nb.njit(**_JIT)
def _triangulate(P, order, work0=256, cap0=0):
    """Delaunay tetrahedralization of the points ``P[order]``, inserted in that order.

    P : (n, 3) float64; order : (m,) int64 distinct rows of P
    work0, cap0 : first sizes of the scratch arrays and tet arrays (cap0 = 0: 7 m + 64); they
              double as needed (the tests start them tiny)
    returns : tets (k, 4) int64 positively oriented, neighbors (k, 4) int64 (-1 across the
              convex hull), inserted (n,) bool (False: a duplicate, or not in ``order``)
    """
    n = P.shape[0]
    inf = n
    m = order.size
    inserted = np.zeros(n, dtype=np.bool_)
    i0, i1, i2, i3 = _first_tet(P, order) if m >= 4 else (-1, -1, -1, -1)
    if i0 < 0:
        return np.empty((0, 4), np.int64), np.empty((0, 4), np.int64), inserted
    if orient(P, i0, i1, i2, i3) < 0:
        i0, i1 = i1, i0
    cap = 7 * m + 64 if cap0 <= 0 else max(cap0, 5)
    # int32 slots and stamps: half the memory traffic of int64 (the tets of a million-tet
    # mesh take 80 MB as int64, far beyond the caches)
    tv = np.empty((cap, 4), dtype=np.int32)
    nbr = np.empty((cap, 4), dtype=np.int32)
    alive = np.zeros(cap, dtype=np.bool_)
    mark = np.zeros(cap, dtype=np.int32)
    free = np.empty(cap, dtype=np.int32)
    tv[0, 0], tv[0, 1], tv[0, 2], tv[0, 3] = i0, i1, i2, i3
    alive[0] = True
    for i in range(4):
        g = 1 + i
        for p in range(4):
            tv[g, p] = inf if p == i else tv[0, p]
        # swap two finite positions: with the vertex at infinity outside, positive
        a = 1 if i == 0 else 0
        b = 2 if i <= 1 else 1
        tv[g, a], tv[g, b] = tv[g, b], tv[g, a]
        nbr[0, i] = g
        nbr[g, i] = 0
        for p in range(4):
            if p != i:
                for k in range(4):
                    if tv[0, k] == tv[g, p]:
                        nbr[g, p] = 1 + k
        alive[g] = True
    for v in (i0, i1, i2, i3):
        inserted[v] = True

    w = max(work0, 1)
    work = np.empty((5, w), dtype=np.int64)
    edge = np.empty((4, 3 * w), dtype=np.int64)
    head = np.full(n + 1, -1, dtype=np.int64)
    hstamp = np.zeros(n + 1, dtype=np.int64)
    # top, nfree, last, stamp, the walk's random bits
    st = np.array([5, 0, 0, 0, 88172645463325252], dtype=np.int64)
    k = 0
    while True:
        k, code = _insert(
            P, order, k, tv, nbr, alive, mark, free, work, edge, head, hstamp, inserted, st
        )
        if code == _DONE:
            break
        if code == _GROW_WORK:
            w *= 2
            work = np.empty((5, w), dtype=np.int64)
            edge = np.empty((4, 3 * w), dtype=np.int64)
        else:
            cap *= 2
            tv, nbr = _grown(tv, cap), _grown(nbr, cap)
            alive, mark, free = _grown(alive, cap), _grown(mark, cap), _grown(free, cap)
    top = st[0]

    # ---- the finite tets, renumbered
    new = np.full(top, -1, dtype=np.int64)
    k = 0
    for t in range(top):
        if alive[t] and tv[t, 0] != inf and tv[t, 1] != inf and tv[t, 2] != inf and tv[t, 3] != inf:
            new[t] = k
            k += 1
    tets = np.empty((k, 4), dtype=np.int64)
    nbrs = np.empty((k, 4), dtype=np.int64)
    for t in range(top):
        if new[t] >= 0:
            for p in range(4):
                tets[new[t], p] = tv[t, p]
                nbrs[new[t], p] = new[nbr[t, p]]
    return tets, nbrs, inserted


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Insert two zero bits between the low 21 bits of ``v`` (uint64), for Morton codes."""
    v = v & np.uint64(0x1FFFFF)
    v = (v | (v << np.uint64(32))) & np.uint64(0x1F00000000FFFF)
    v = (v | (v << np.uint64(16))) & np.uint64(0x1F0000FF0000FF)
    v = (v | (v << np.uint64(8))) & np.uint64(0x100F00F00F00F00F)
    v = (v | (v << np.uint64(4))) & np.uint64(0x10C30C30C30C30C3)
    v = (v | (v << np.uint64(2))) & np.uint64(0x1249249249249249)
    return v


def morton_codes(points: FloatArray) -> np.ndarray:
    """Morton (Z-order) code of every point on a 2^21 grid over the bounding box.

    points : (n, 3) float; returns : (n,) uint64
    """
    lo = points.min(axis=0)
    ext = float((points.max(axis=0) - lo).max()) or 1.0
    g = np.clip((points - lo) * ((2**21 - 1) / ext), 0, 2**21 - 1).astype(np.uint64)
    return (
        _spread_bits(g[:, 0])
        | (_spread_bits(g[:, 1]) << np.uint64(1))
        | (_spread_bits(g[:, 2]) << np.uint64(2))
    )


def insertion_order(points: FloatArray, seed: int = 0) -> IntArray:
    """Biased randomized insertion order: shuffled, cut into rounds that double in size
    (the last holds half the points), each round in Morton order.

    points : (n, 3) float; returns : (n,) int64, a permutation
    """
    n = len(points)
    perm = np.random.default_rng(seed).permutation(n)
    codes = morton_codes(points)
    cuts = [n]
    while cuts[-1] > 64:
        cuts.append(cuts[-1] // 2)
    cuts = [0, *reversed(cuts)] if cuts[-1] > 0 else [0, *reversed(cuts[:-1])]
    parts = []
    for a, b in zip(cuts[:-1], cuts[1:], strict=True):
        r = perm[a:b]
        parts.append(r[np.argsort(codes[r], kind="stable")])
    return np.concatenate(parts).astype(np.int64)


def tetrahedralize(points: FloatArray, seed: int = 0) -> tuple[IntArray, IntArray]:
    """Delaunay tetrahedralization of ``points`` (Bowyer-Watson, exact predicates).

    points : (n, 3) float
    seed : of the insertion order (the tetrahedralization is the same for points in general
           position; with cospherical points the choice among Delaunay ones follows it)
    returns : tets (m, 4) int64 with ``orient > 0``; neighbors (m, 4) int64, the tet across
              the face opposite local vertex f, -1 on the convex hull
    """
    P = np.ascontiguousarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {P.shape}")
    if not np.isfinite(P).all():
        raise ValueError("points must be finite")
    if len(P) > MAX_POINTS:
        raise ValueError(f"at most {MAX_POINTS} points (int32 tet slots), got {len(P)}")
    tets, nbrs, _ = _triangulate(P, insertion_order(P, seed))
    return tets, nbrs
