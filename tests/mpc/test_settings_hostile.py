"""Hostile values for every field of `MPCSettings`: a clear error naming the field, or a valid setting."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from etmpc_gym.mpc.settings import MAX_HORIZON, MPCSettings

HOSTILE = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.complex_numbers(),
    st.text(max_size=5),
    st.lists(st.integers(), max_size=3),
    st.dictionaries(st.text(max_size=2), st.integers(), max_size=2),
    st.just(object()),
    st.just(np.float32("nan")),
    st.just(np.int64(-3)),
    st.just(np.array(["sqp", "ipopt"])),
    st.just(np.ma.masked_array([1.0, 2.0], mask=[True, False])),
)
FIELDS = [f.name for f in dataclasses.fields(MPCSettings) if f.init]


@settings(max_examples=60, deadline=None)
@given(name=st.sampled_from(FIELDS), value=HOSTILE)
def test_every_field_refuses_bad_values_by_name(name, value) -> None:
    try:
        made = MPCSettings(**{name: value})
    except (ValueError, TypeError) as err:
        message = str(err)
        assert name in message or (name == "horizon" and "horizon" in message), message
        return
    # accepted: a value of the field's kind, and the settings work as a whole
    accepted = getattr(made, name)
    if name in ("real_time_iteration", "robust", "cache", "compile", "parametric"):
        assert isinstance(accepted, bool)
    if name in ("tol", "dt", "disturbance_bound", "safety_factor", "max_tightening"):
        assert isinstance(accepted, float) and math.isfinite(accepted)
    if name == "max_solve_time":
        assert accepted is None or (isinstance(accepted, float) and accepted > 0)


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"max_iter": 2**63}, "max_iter must be an integer in"),
        ({"max_iter": True}, "max_iter must be an integer"),
        ({"robust": "abc"}, "robust must be True or False"),
        ({"compile": 1}, "compile must be True or False"),
        ({"horizon": 10**5}, f"horizon \\(N\\) must be an integer in \\[1, {MAX_HORIZON}\\]"),
        ({"tol": "1e-6"}, "tol must be a real number"),
        ({"disturbance_bound": True}, "disturbance_bound must be a real number"),
        ({"seed": -1}, "seed must be an integer in \\[0, inf\\)"),
        ({"constants_samples": 10**9}, "constants_samples must be an integer in"),
        ({"max_solve_time": 0.0}, "max_solve_time must be None"),
        ({"max_solve_time": float("inf")}, "max_solve_time must be None"),
    ],
)
def test_the_reported_values_are_refused(fields, message) -> None:
    with pytest.raises((ValueError, TypeError), match=message):
        MPCSettings(**fields)
