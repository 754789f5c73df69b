"""Every Python block of the README runs as written."""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import pytest

from etmpc_gym.errors import GuaranteeWarning

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.DOTALL)


def test_the_readme_has_python_blocks() -> None:
    assert len(BLOCKS) >= 3


@pytest.mark.parametrize("index", range(len(BLOCKS)))
def test_readme_block_runs(index: int, tmp_path, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    # Each block on its own, as a reader who copies one block runs it: its own imports, no names from the
    # blocks above; and without a warning the text does not prepare for ("guarantee void" included).
    namespace: dict = {"__name__": "__readme__"}
    with warnings.catch_warnings():
        warnings.simplefilter("error", GuaranteeWarning)
        exec(compile(BLOCKS[index], f"README block {index}", "exec"), namespace)
