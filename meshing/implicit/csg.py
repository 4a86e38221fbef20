"""Booleans as flattened n-ary min/max (ALGORITHM.md section 1).

Union ``min(u_i)``, intersection ``max(u_i)``, difference ``max(u_1, -u_2, ..., -u_n)``. A node
stores its operands with a sign, so nested nodes of the same kind collapse into one level:
an intersection or a difference as the first operand of a difference (or inside an
intersection) contributes its operands directly, and a union subtracted in a difference
contributes each of its operands with the sign -1 (``-min(a, b) = max(-a, -b)``). The value is
exact; the gradient and the leaf are those of the extreme operand; the active sets of the
operands within ``delta`` of the node value propagate up, negated for subtracted operands,
keeping the ``K = 3`` closest to the extreme.

Boxes: union -> box union; intersection -> intersection of the boxes of the positive operands
(for a difference this is the first operand's box, shrunk by any other positive operand).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from meshing._typing import FloatArray
from meshing.implicit.base import Implicit, select_active


class Boolean(Implicit):
    """n-ary ``min`` (``mode = "min"``) or ``max`` of signed operands."""

    mode = "max"

    def __init__(self, children: Sequence[Implicit], name: str | None = None) -> None:
        children = list(children)
        if not children:
            raise ValueError(f"`{self.type}` needs at least one operand")
        self.name = name
        self.original = children
        ops: list[Implicit] = []
        signs: list[float] = []
        for i, child in enumerate(children):
            for op, s in self._flatten(i, child):
                ops.append(op)
                signs.append(s)
        self.children = ops
        self.signs = np.array(signs)
        self._offsets = np.cumsum([0] + [c.n_leaves for c in ops])[:-1].astype(np.int32)

    def _flatten(self, i: int, child: Implicit) -> list[tuple[Implicit, float]]:
        raise NotImplementedError

    @property
    def _leaf_specs(self):
        return [
            (prim, nm if nm is not None else self.name)
            for child in self.original
            for prim, nm in child._leaf_specs
        ]

    def lipschitz(self, lo, hi):
        return max(c.lipschitz(lo, hi) for c in self.children)

    def _argext(self, vals: FloatArray):
        return np.argmax(vals, axis=1) if self.mode == "max" else np.argmin(vals, axis=1)

    def _value(self, x):
        acc = np.maximum if self.mode == "max" else np.minimum
        u = None
        for c, s in zip(self.children, self.signs, strict=True):
            v = c._value(x)
            if s < 0:
                np.negative(v, out=v)
            u = v if u is None else acc(u, v, out=u)
        return u

    def _grad(self, x):
        # running extreme; a strict comparison keeps the first extreme child, as argmax does
        u = g = leaf = None
        for c, s, off in zip(self.children, self.signs, self._offsets, strict=True):
            v, gc, lc = c._grad(x)
            if s < 0:
                v, gc = -v, -gc
            if u is None:
                u, g, leaf = v, gc, lc + off
                continue
            better = v > u if self.mode == "max" else v < u
            u = np.where(better, v, u)
            g = np.where(better[:, None], gc, g)
            leaf = np.where(better, lc + off, leaf)
        return u, g, leaf.astype(np.int32)

    def _active(self, x, delta):
        res = [c._active(x, delta) for c in self.children]
        vals = np.stack([s * r[0] for r, s in zip(res, self.signs, strict=True)], axis=1)
        j = self._argext(vals)
        rows = np.arange(x.shape[0])
        u = vals[rows, j]
        g = np.stack([s * r[1] for r, s in zip(res, self.signs, strict=True)], axis=1)[rows, j]
        leaf = (np.stack([r[2] for r in res], axis=1) + self._offsets)[rows, j].astype(np.int32)
        cand_u = np.concatenate([s * r[3] for r, s in zip(res, self.signs, strict=True)], axis=1)
        cand_g = np.concatenate([s * r[4] for r, s in zip(res, self.signs, strict=True)], axis=1)
        cand_l = np.concatenate(
            [
                np.where(r[5] >= 0, r[5] + off, -1)
                for r, off in zip(res, self._offsets, strict=True)
            ],
            axis=1,
        ).astype(np.int32)
        au, ag, al = select_active(u, cand_u, cand_g, cand_l, delta)
        return u, g, leaf, au, ag, al


def _is_max_node(node: Implicit) -> bool:
    return isinstance(node, Boolean) and node.mode == "max"


class Union(Boolean):
    """``min(u_1, ..., u_n)``."""

    type = "union"
    mode = "min"

    def _flatten(self, i, child):
        if isinstance(child, Union):
            return list(zip(child.children, child.signs, strict=True))
        return [(child, 1.0)]

    def bounds(self):
        boxes = [c.bounds() for c in self.children]
        return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)


class _MaxNode(Boolean):
    mode = "max"

    def bounds(self):
        boxes = [c.bounds() for c, s in zip(self.children, self.signs, strict=True) if s > 0]
        return np.max([b[0] for b in boxes], axis=0), np.min([b[1] for b in boxes], axis=0)


class Intersection(_MaxNode):
    """``max(u_1, ..., u_n)``."""

    type = "intersection"

    def _flatten(self, i, child):
        if _is_max_node(child):
            return list(zip(child.children, child.signs, strict=True))
        return [(child, 1.0)]


class Difference(_MaxNode):
    """The first operand minus all others: ``max(u_1, -u_2, ..., -u_n)``."""

    type = "difference"

    def __init__(self, children: Sequence[Implicit], name: str | None = None) -> None:
        children = list(children)
        if len(children) < 2:
            raise ValueError("`difference` needs at least two operands")
        super().__init__(children, name)

    def _flatten(self, i, child):
        if i == 0:
            if _is_max_node(child):
                return list(zip(child.children, child.signs, strict=True))
            return [(child, 1.0)]
        if isinstance(child, Union):
            return [(c, -s) for c, s in zip(child.children, child.signs, strict=True)]
        return [(child, -1.0)]
