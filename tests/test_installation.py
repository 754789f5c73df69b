"""The guard against other distributions' top-level `agents` / `benchmarks` packages."""

from __future__ import annotations

import sys
import types

import pytest

from etmpc_gym import installation


def test_the_projects_own_packages_pass() -> None:
    for name in installation.TOP_LEVEL_PACKAGES:
        assert installation.require(name).__etmpc_gym__ is True


def test_no_other_installed_distribution_provides_them() -> None:
    assert installation.clashes() == {}


def test_a_foreign_package_under_the_name_is_refused_with_the_remedy(monkeypatch) -> None:
    foreign = types.ModuleType("agents")
    foreign.__file__ = "/site-packages/agents/__init__.py"
    monkeypatch.setitem(sys.modules, "agents", foreign)
    with pytest.raises(ImportError, match=r"not etmpc_gym's.*virtual environment"):
        installation.require("agents")


def test_only_the_projects_names_are_checked() -> None:
    with pytest.raises(ValueError, match="must be one of"):
        installation.require("numpy")


def test_the_command_reports_no_clash(capsys) -> None:
    assert installation.main() == 0
    assert "no clash" in capsys.readouterr().out
