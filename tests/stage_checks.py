"""The bad-parameter checks every loop stage shares (actuators, sensors, estimators): each
positive parameter is refused when ≤ 0 or non-finite, as a scalar or inside an array, and
`check(n)` refuses a shape that is neither a scalar nor one value per coordinate. One copy,
called by tests/test_actuators.py and tests/test_estimators.py for their own classes."""

import re

import jax.numpy as jnp
import numpy as np
import pytest

BAD_VALUES = [(0.0, "0.0"), (-1.0, "-1.0"), (np.nan, "nan"), (np.inf, "inf")]


def assert_refuses_bad_value(cls, field, value, shown):
    """`cls(value)` and `cls([1, value])` raise a ValueError naming `cls.field` and the value."""
    with pytest.raises(ValueError, match=rf"{cls.__name__}\.{field} must be .*got {shown}"):
        cls(value)
    with pytest.raises(
        ValueError, match=rf"{cls.__name__}\.{field} must be .*got \[1.0, {shown}\]"
    ):
        cls(jnp.array([1.0, value]))


def assert_check_refuses_bad_shapes(cls, field):
    """`check(2)` accepts a scalar and 2 values and refuses shapes (3,) and (2, 2)."""
    cls(1.0).check(2)
    cls(jnp.ones(2)).check(2)
    for shape in [(3,), (2, 2)]:
        with pytest.raises(
            ValueError, match=rf"{cls.__name__}\.{field} .*got shape {re.escape(str(shape))}"
        ):
            cls(jnp.ones(shape)).check(2)
