"""The one matrix validator (linsys.finite_array) with each package's error type."""

import numpy as np
import pytest

from evie_estimator.errors import ObserverModelError
from evie_model.errors import ModelError
from evie_model.linsys import finite_array


class TestFiniteArray:
    def test_a_good_matrix_is_a_new_float_array(self):
        value = [[1, 2], [3, 4]]
        arr = finite_array(value, (2, 2), "A")
        assert arr.dtype == float and arr.shape == (2, 2) and arr.flags.writeable
        assert finite_array(value, (2, 2), "A", readonly=True).flags.writeable is False

    def test_model_errors_carry_the_key(self):
        with pytest.raises(ModelError, match=r"B: must have shape \(4, 2\), got \(2, 4\)") as info:
            finite_array(np.zeros((2, 4)), (4, 2), "B")
        assert info.value.key == "B"
        with pytest.raises(ModelError, match="C: contains NaN or infinite values"):
            finite_array([[np.nan]], (1, 1), "C")
        with pytest.raises(ModelError, match="must be numeric"):
            finite_array([["a"]], (1, 1), "D")

    def test_other_errors_name_the_value(self):
        with pytest.raises(ObserverModelError, match=r"Al: must have shape \(4, 4\)"):
            finite_array(np.eye(3), (4, 4), "Al", ObserverModelError)
        with pytest.raises(ObserverModelError, match="u0: contains NaN"):
            finite_array([1.0, np.inf], (2,), "u0", ObserverModelError, reshape=True)

    def test_reshape_takes_any_layout_of_as_many_entries(self):
        np.testing.assert_array_equal(finite_array([[1.0], [2.0]], (2,), "u0", reshape=True),
                                      [1.0, 2.0])
        with pytest.raises(ModelError, match=r"must have shape \(3,\)"):
            finite_array([1.0, 2.0], (3,), "u0", reshape=True)
        with pytest.raises(ModelError, match=r"must have shape \(2,\)"):
            finite_array([[1.0], [2.0]], (2,), "u0")
