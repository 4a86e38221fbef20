"""Target edge length: the global ``h`` and the spec's size fields (ALGORITHM.md section 2).

``h(x) = min(h, min_i(h_i + g_i * max(u_i(x), 0)))``: inside region i the target is ``h_i``; outside
it grows linearly with the region's (distance-like) function at rate ``g_i`` back to ``h``. The
paper's relative size is ``f = h(x) / h_min`` (so ``f_min = 1``), and the mesher uses
``M f(x)`` with ``M = F_scale * h_min``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from meshing._typing import FloatArray, as_points
from meshing.compile import compile_domain
from meshing.errors import SpecError
from meshing.implicit import Implicit

__all__ = ["DEFAULT_GRADING", "SizingField", "sizing_from_spec"]

DEFAULT_GRADING = 0.3
"""Growth rate of a size field outside its region (SPEC-FORMAT.md)."""


def _positive(value: Any, name: str) -> float:
    v = float(value)
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"`{name}` must be > 0, got {value!r}")
    return v


class SizingField:
    """Target edge length ``h(x)``.

    Parameters
    ----------
    h : float
        Global target edge length.
    fields : sequence of ``(Implicit, h_i, grading_i)``
        Local refinements: ``h_i`` inside the region ``{u_i < 0}``, growing at rate ``grading_i``.
    """

    def __init__(self, h: float, fields: Sequence[tuple[Implicit, float, float]] = ()) -> None:
        self.h = _positive(h, "h")
        self.fields = [
            (f, _positive(hi, "fields.h"), _positive(gi, "fields.grading")) for f, hi, gi in fields
        ]

    @property
    def h_min(self) -> float:
        """Smallest target anywhere: ``min(h, h_i)``."""
        return min([self.h] + [hi for _, hi, _ in self.fields])

    @property
    def h_max(self) -> float:
        """Largest target: the global ``h``."""
        return self.h

    @property
    def uniform(self) -> bool:
        """True when no field can lower the target below ``h``."""
        return all(hi >= self.h for _, hi, _ in self.fields)

    def __call__(self, x: npt.ArrayLike) -> FloatArray:
        """Target edge length ``(n,) float`` at ``x : (n, 3) float``."""
        x = as_points(x, "x")
        out = np.full(x.shape[0], self.h)
        for f, hi, gi in self.fields:
            if hi >= self.h:
                continue
            np.minimum(out, hi + gi * np.maximum(f(x), 0.0), out=out)
        return out

    def relative(self, x: npt.ArrayLike) -> FloatArray:
        """The paper's relative size ``f(x) = h(x) / h_min`` (``f >= 1``), ``(n,) float``."""
        return self(x) / self.h_min

    def __repr__(self) -> str:
        parts = ", ".join(f"(h={hi:g}, grading={gi:g})" for _, hi, gi in self.fields)
        return f"SizingField(h={self.h:g}, fields=[{parts}])"


def sizing_from_spec(sizing: Any) -> SizingField:
    """Build a :class:`SizingField` from the spec's ``sizing`` (model, dict or namespace).

    Field regions are compiled with :func:`meshing.compile.compile_domain`; errors name the JSON
    path ``sizing.fields[i].region``.
    """

    def get(obj: Any, key: str, default: Any = None) -> Any:
        return obj.get(key, default) if isinstance(obj, dict) else getattr(obj, key, default)

    fields = []
    for i, fld in enumerate(get(sizing, "fields", None) or []):
        path = f"sizing.fields[{i}]"
        region = compile_domain(get(fld, "region"), path=f"{path}.region")
        grading = get(fld, "grading", None)
        grading = DEFAULT_GRADING if grading is None else grading
        try:
            fields.append((region, _positive(get(fld, "h"), "h"), _positive(grading, "grading")))
        except (TypeError, ValueError) as exc:
            raise SpecError(f"{path}: {exc}", errors=[(path, str(exc))]) from exc
    try:
        return SizingField(get(sizing, "h"), fields)
    except (TypeError, ValueError) as exc:
        raise SpecError(f"sizing.h: {exc}", errors=[("sizing.h", str(exc))]) from exc
