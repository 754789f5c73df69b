"""The floor plan holds: torque environments import no NMPC, the NMPC imports no trigger layer."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.parametrize(
    ("modules", "absent"),
    [
        (
            ["etmpc_gym.envs.manipulator", "etmpc_gym.envs.reach"],
            ["casadi", "etmpc_gym.mpc", "etmpc_gym.trigger"],
        ),
        (
            ["etmpc_gym.mpc.nmpc", "etmpc_gym.mpc.controller"],
            ["etmpc_gym.trigger", "etmpc_gym.envs", "agents"],
        ),
        (["etmpc_gym.trigger"], ["agents", "benchmarks"]),
        (["agents"], ["benchmarks"]),
    ],
)
def test_imports_point_down(modules: list[str], absent: list[str]) -> None:
    code = (
        "import sys\n"
        + "".join(f"import {name}\n" for name in modules)
        + f"loaded = [m for m in sys.modules if any(m == a or m.startswith(a + '.') for a in {absent!r})]\n"
        + "print(loaded)\n"
        + "sys.exit(1 if loaded else 0)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, f"{modules} import {done.stdout.strip()} ({done.stderr[-500:]})"
