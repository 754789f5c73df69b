"""The wheel carries every module of the source tree, and the version has one source."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

import etmpc_gym

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("etmpc_gym", "agents", "benchmarks")
#: Scaffolding of a source checkout that the wheel leaves out on purpose.
CHECKOUT_ONLY = "benchmarks/peers/"


def _source_modules() -> set[str]:
    return {
        path.relative_to(ROOT).as_posix()
        for package in PACKAGES
        for path in (ROOT / package).rglob("*.py")
        if "__pycache__" not in path.parts and not path.relative_to(ROOT).as_posix().startswith(CHECKOUT_ONLY)
    }


@pytest.fixture(scope="module")
def wheel_names(tmp_path_factory: pytest.TempPathFactory) -> set[str]:
    pytest.importorskip("setuptools", minversion="77")
    out = tmp_path_factory.mktemp("dist")
    source = tmp_path_factory.mktemp("source")  # a copy: setuptools' build/ folder stays out of the checkout
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy(ROOT / name, source / name)
    for package in PACKAGES:
        shutil.copytree(ROOT / package, source / package, ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "--wheel-dir",
            str(out),
            str(source),
        ],
        check=True,
        capture_output=True,
    )
    (wheel,) = out.glob("etmpc_gym-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        return set(archive.namelist())


def test_wheel_carries_every_module(wheel_names: set[str]) -> None:
    missing = sorted(_source_modules() - wheel_names)
    assert not missing, f"the wheel leaves out {missing}"
    assert "etmpc_gym/py.typed" in wheel_names


def test_wheel_carries_no_tests_no_peers_and_its_version(wheel_names: set[str]) -> None:
    assert not [name for name in wheel_names if name.startswith(("tests/", CHECKOUT_ONLY))]
    (metadata,) = [name for name in wheel_names if name.endswith(".dist-info/METADATA")]
    assert f"etmpc_gym-{etmpc_gym.__version__}.dist-info" in metadata


def test_citation_and_readme_quote_the_package_version() -> None:
    version = etmpc_gym.__version__
    citation = (ROOT / "CITATION.cff").read_text()
    assert re.search(r'^version: "([^"]+)"', citation, re.MULTILINE).group(1) == version
    readme = (ROOT / "README.md").read_text()
    assert re.search(r"version = \{([^}]+)\}", readme).group(1) == version
