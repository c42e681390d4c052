"""The package's one positive-number check (marl_lookahead.validation.check_positive)."""

import numpy as np
import pytest

from marl_lookahead.algos.utils import check_positive as algos_check_positive
from marl_lookahead.validation import check_positive


def test_accepts_positive_numbers_and_optional_none():
    for value in (1, np.int64(3), 2.5, np.float32(0.1)):
        check_positive("x", value)
    for value in (1, np.int32(7)):
        check_positive("x", value, integer=True)
    check_positive("x", None, none_ok=True)
    check_positive("x", None, integer=True, none_ok=True)
    assert algos_check_positive is check_positive


@pytest.mark.parametrize(
    "value, integer, none_ok, allowed",
    [
        (0, True, False, "a positive finite int"),
        (-2, True, False, "a positive finite int"),
        (1.5, True, False, "a positive finite int"),
        (True, True, False, "a positive finite int"),
        (None, True, False, "a positive finite int"),
        (0, True, True, "a positive finite int or None"),
        (0.0, False, False, "a positive finite number"),
        (float("inf"), False, True, "a positive finite number or None"),
        (float("nan"), False, False, "a positive finite number"),
        ("1", False, False, "a positive finite number"),
    ],
)
def test_rejects_with_name_value_and_what_is_allowed(value, integer, none_ok, allowed):
    with pytest.raises(ValueError) as error:
        check_positive("n_envs", value, integer=integer, none_ok=none_ok)
    assert str(error.value) == f"n_envs={value!r} is not allowed; it must be {allowed}"
