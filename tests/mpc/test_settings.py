"""Tests for the validation of `etmpc_gym.mpc.settings.MPCSettings` (the linearisation's and QP's fields)."""

from __future__ import annotations

import pytest

from etmpc_gym.mpc.settings import HPIPM_MODES, LINEARISATIONS, MPCSettings


def test_linearisation_defaults_and_choices() -> None:
    s = MPCSettings()
    assert s.linearisation == "stage" and s.linearisation in LINEARISATIONS
    assert s.linearisation_flags == "-O2 -march=native"
    assert s.compiler_flags() == ("-O2", "-march=native")
    assert MPCSettings(linearisation_flags="-O3 '-DNAME=a b'").compiler_flags() == ("-O3", "-DNAME=a b")
    assert MPCSettings(linearisation_flags="").compiler_flags() == ()  # the compiler's defaults


def test_rti_hpipm_mode_default_and_choices() -> None:
    assert MPCSettings().rti_hpipm_mode == "speed_abs"
    assert all(MPCSettings(rti_hpipm_mode=mode).rti_hpipm_mode == mode for mode in HPIPM_MODES)


@pytest.mark.parametrize(
    ("fields", "message"),
    [
        ({"linearisation": "fd"}, r"linearisation must be one of \('stage', 'nlp'\), got 'fd'"),
        ({"linearisation_flags": ("-O2",)}, "linearisation_flags must be a string of compiler flags"),
        ({"linearisation_flags": "-O2 '-g"}, "cannot be split into flags \\(No closing quotation\\)"),
        ({"rti_hpipm_mode": "fast"}, r"rti_hpipm_mode must be one of \('speed_abs', 'speed', .*got 'fast'"),
    ],
)
def test_bad_linearisation_settings_are_named(fields, message) -> None:
    with pytest.raises(ValueError, match=message):
        MPCSettings(**fields)
