"""meshgen's numerical core: tetrahedral Delaunay meshes of implicit domains.

The public names are loaded on first use (module ``__getattr__``), so ``import meshing`` is cheap
and does not pull in numpy, numba or pydantic until they are needed::

    from meshing import generate, parse_job, write_mesh

    result = generate(parse_job(Path("examples/torus.json")))
    write_mesh("torus.vtu", result, "vtu")
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__all__ = [
    "MeshJob",
    "MeshResult",
    "MeshingError",
    "SpecError",
    "generate",
    "parse_job",
    "write_mesh",
]

_HOME = {
    "generate": "meshing.pipeline",
    "MeshResult": "meshing.pipeline",
    "MeshJob": "meshing.spec",
    "parse_job": "meshing.spec",
    "write_mesh": "meshing.io",
    "SpecError": "meshing.errors",
    "MeshingError": "meshing.errors",
}
"""The module each public name lives in."""

if TYPE_CHECKING:
    from meshing.errors import MeshingError, SpecError
    from meshing.io import write_mesh
    from meshing.pipeline import MeshResult, generate
    from meshing.spec import MeshJob, parse_job


def __getattr__(name: str) -> Any:
    home = _HOME.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(home), name)
    globals()[name] = value  # later look-ups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
