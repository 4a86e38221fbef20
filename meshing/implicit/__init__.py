"""Implicit domains: primitives, Booleans, transforms and the projection onto ``{u = 0}``.

See DEVELOPERS.md, "Contract: implicit functions".
"""

from meshing.implicit.base import K_ACTIVE, Evaluation, Implicit, Leaf, generalized_gradient
from meshing.implicit.csg import Boolean, Difference, Intersection, Union
from meshing.implicit.primitives import (
    Box,
    Cone,
    Cylinder,
    Ellipsoid,
    Halfspace,
    Primitive,
    Sphere,
    Torus,
)
from meshing.implicit.transforms import Rotate, Scale, Transform, Translate, Twist

__all__ = [
    "K_ACTIVE",
    "Boolean",
    "Box",
    "Cone",
    "Cylinder",
    "Difference",
    "Ellipsoid",
    "Evaluation",
    "Halfspace",
    "Implicit",
    "Intersection",
    "Leaf",
    "Primitive",
    "Rotate",
    "Scale",
    "Sphere",
    "Torus",
    "Transform",
    "Translate",
    "Twist",
    "Union",
    "generalized_gradient",
]
