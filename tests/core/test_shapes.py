"""The one shape check (epipose_core.shapes): what it binds, what it refuses and how it says so."""

from __future__ import annotations

import numpy as np
import pytest

from epipose_core.geometry import InputShapeError
from epipose_core.shapes import ShapeError, check_shape


def test_letters_bind_sizes_and_a_leading_star_takes_any_dimensions():
    assert check_shape(np.zeros((3, 5, 17, 2)), "(C, F, J, 2)", "p") == {"C": 3, "F": 5, "J": 17}
    assert check_shape(np.zeros((4, 6, 2)), "(*, 2)", "p") == {}
    assert check_shape(np.zeros(2), "(*, 2)", "p") == {}
    assert check_shape(np.zeros((4, 3)), "(*, N, 3)", "p") == {"N": 4}
    assert check_shape(np.eye(3), "(3, 3)", "K") == {}


@pytest.mark.parametrize(
    "shape, spec, sizes, message",
    [
        ((3, 5, 17), "(C, F, J, 2)", None, r"p must be \(C, F, J, 2\), got shape \(3, 5, 17\)"),
        ((5, 3), "(*, 2)", None, r"p must be \(\*, 2\), got shape \(5, 3\)"),
        ((3,), "(*, N, 2)", None, r"got shape \(3,\)"),
        ((4, 2), "(N, 2)", {"N": 5}, r"p must be \(N, 2\) with N = 5, got shape \(4, 2\)"),
        ((4, 5), "(N, N)", None, r"with N = 4, got shape \(4, 5\)"),
        ((2, 2), "(3, 3)", None, r"p must be \(3, 3\)"),
    ],
)
def test_a_shape_that_differs_is_refused_naming_the_argument(shape, spec, sizes, message):
    with pytest.raises(ShapeError, match=message):
        check_shape(np.zeros(shape), spec, "p", sizes)


def test_the_error_class_can_be_the_callers_and_stays_a_value_error():
    with pytest.raises(InputShapeError):
        check_shape(np.zeros((2, 3)), "(N, 2)", "points2d", error=InputShapeError)
    assert issubclass(InputShapeError, ShapeError) and issubclass(ShapeError, ValueError)


@pytest.mark.parametrize("spec", ["N, 2", "(N, *, 2)"])
def test_a_badly_written_spec_is_a_programming_error(spec):
    with pytest.raises(ValueError, match="shape"):
        check_shape(np.zeros((2, 2)), spec, "p")
