"""SizingField: global h, graded fields, relative size, construction from the spec."""

from __future__ import annotations

import numpy as np
import pytest

from meshing.errors import SpecError
from meshing.implicit import Box, Sphere
from meshing.sizing import DEFAULT_GRADING, SizingField, sizing_from_spec


def test_uniform():
    s = SizingField(0.2)
    x = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_array_equal(s(x), 0.2)
    assert s.h_min == s.h_max == 0.2 and s.uniform
    np.testing.assert_array_equal(s.relative(x), 1.0)


def test_graded_field():
    ball = Sphere([0, 0, 0], 0.5)
    s = SizingField(0.2, [(ball, 0.05, 0.5)])
    r = np.array([0.0, 0.3, 0.5, 0.6, 0.7, 0.8, 2.0])
    x = np.c_[r, np.zeros_like(r), np.zeros_like(r)]
    expected = np.minimum(0.2, 0.05 + 0.5 * np.maximum(r - 0.5, 0))
    np.testing.assert_allclose(s(x), expected, rtol=0, atol=1e-15)
    assert s.h_min == 0.05 and s.h_max == 0.2 and not s.uniform
    np.testing.assert_allclose(s.relative(x), expected / 0.05, rtol=0, atol=1e-13)


def test_minimum_over_fields_and_coarse_field_ignored():
    a = SizingField(
        0.3, [(Sphere([1, 0, 0], 0.1), 0.1, 0.3), (Box([-1, 0, 0], [0.2] * 3), 0.05, 1)]
    )
    x = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0.7, 0, 0], [5.0, 5, 5]])
    np.testing.assert_allclose(a(x), [0.1, 0.05, 0.1 + 0.3 * 0.2, 0.3], rtol=0, atol=1e-15)
    coarse = SizingField(0.3, [(Sphere([0, 0, 0], 1), 0.5, 0.3)])
    np.testing.assert_array_equal(coarse(x), 0.3)
    assert coarse.h_min == 0.3 and coarse.uniform


def test_from_spec_models_and_dicts():
    raw = {
        "h": 0.1,
        "fields": [
            {"region": {"type": "sphere", "center": [0, 0, 0], "radius": 0.2}, "h": 0.02},
            {
                "region": {"type": "box", "center": [1, 0, 0], "size": [1, 1, 1]},
                "h": 0.05,
                "grading": 0.1,
            },
        ],
    }
    x = np.array([[0.0, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [0.0, 0, 0.4]])
    expected = [0.02, min(0.02 + DEFAULT_GRADING * 0.3, 0.05), 0.05, 0.02 + 0.3 * 0.2]
    np.testing.assert_allclose(sizing_from_spec(raw)(x), expected, rtol=0, atol=1e-15)
    spec = pytest.importorskip("meshing.spec")
    model = spec.Sizing.model_validate(raw)
    np.testing.assert_allclose(sizing_from_spec(model)(x), expected, rtol=0, atol=1e-15)


def test_spec_errors_name_the_path():
    with pytest.raises(SpecError) as err:
        sizing_from_spec({"h": 0.1, "fields": [{"region": {"type": "blob"}, "h": 0.1}]})
    assert err.value.errors[0][0] == "sizing.fields[0].region"
    with pytest.raises(SpecError) as err:
        sizing_from_spec({"h": -1})
    assert err.value.errors[0][0] == "sizing.h"
