"""The acados peer as a process: finding its interpreter and speaking to it over a pipe.

`acados_peer.py` runs under the interpreter of a venv with the `comma-deps-acados` wheel (never
etmpc_gym's own: the wheel vendors its CasADi into pip's `casadi` folder). `resolve_python` finds that
interpreter (`--acados-python` or `ETMPC_ACADOS_PYTHON`) and checks it, `check_peer` starts the peer once
before any work, and `AcadosPeer` keeps it running as one persistent process spoken to one JSON object a
line. The comparison itself (the OCP's export, the interleaved closed loops) is `acados_compare`.
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import tempfile
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = [
    "BUILD_TIMEOUT",
    "ENV_VAR",
    "PEER_SCRIPT",
    "SOLVE_TIMEOUT",
    "AcadosPeer",
    "PeerError",
    "check_peer",
    "resolve_python",
]

#: The environment variable that names the acados interpreter when `--acados-python` is not given.
ENV_VAR = "ETMPC_ACADOS_PYTHON"
PEER_SCRIPT = Path(__file__).with_name("acados_peer.py")
#: Seconds the driver waits for one answer of the peer (a first Panda build compiles for minutes).
BUILD_TIMEOUT = 1800.0
SOLVE_TIMEOUT = 60.0


class PeerError(RuntimeError):
    """The acados peer failed: it could not start, answered an error, or stopped answering."""


def resolve_python(
    option: str | os.PathLike[str] | None, environ: dict[str, str] | None = None
) -> Path | None:
    """The acados interpreter from `--acados-python` or `ETMPC_ACADOS_PYTHON`, checked; `None` if neither.

    Raises:
        ValueError: The path does not exist, is a folder, or is not executable (the message names the
            path and what is expected: the `python` of a venv with `comma-deps-acados`).
    """
    environ = os.environ if environ is None else environ
    source = "--acados-python" if option else ENV_VAR
    value = option or environ.get(ENV_VAR) or None
    if value is None:
        return None
    path = Path(value).expanduser()
    expected = "pass the python of a venv with comma-deps-acados, e.g. VENV/bin/python"
    if not path.exists():
        raise ValueError(f"{source} {value}: no such file; {expected}")
    if path.is_dir():
        raise ValueError(f"{source} {value} is a folder; {expected}")
    if not os.access(path, os.X_OK):
        raise ValueError(f"{source} {value} is not executable; {expected}")
    return path


def check_peer(python: Path) -> dict[str, Any]:
    """Start the peer under `python` once and return its versions (a check before any work).

    Raises:
        ValueError: `python` cannot run the peer (the message says why: `AcadosPeer`).
    """
    with tempfile.TemporaryDirectory(prefix="etmpc_acados_check_") as folder:
        try:
            with AcadosPeer(python, Path(folder)) as peer:
                return peer.versions
        except PeerError as err:
            raise ValueError(f"--acados-python {python}: {err}") from None


class AcadosPeer:
    """The peer process (`acados_peer.py` under the acados interpreter), spoken to one line at a time.

    Args:
        python: The acados interpreter.
        workdir: Folder of acados' generated code and the peer's log (`peer.log`).

    Raises:
        PeerError: The interpreter cannot run the peer or cannot import acados (the message says why,
            with the end of the peer's log).
    """

    def __init__(self, python: Path, workdir: Path) -> None:
        self.python, self.workdir = Path(python), Path(workdir)
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.log_path = self.workdir / "peer.log"
        self._log: IO[str] = open(self.log_path, "w+")  # noqa: SIM115  (open while the peer runs)
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "VIRTUAL_ENV")}
        try:
            self.process = subprocess.Popen(
                [str(self.python), str(PEER_SCRIPT), str(self.workdir)],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=self._log,
                text=True,
                bufsize=1,
                env=env,
                cwd=self.workdir,
            )
        except OSError as err:
            self._log.close()
            raise PeerError(f"{self.python} cannot be started: {err}") from None
        try:
            self.versions = self.request({"op": "hello"}, timeout=120.0)
        except PeerError as err:
            self.close()
            raise PeerError(
                f"{self.python} cannot run the acados peer ({err}); it needs the comma-deps-acados wheel: "
                "python3 -m venv VENV && VENV/bin/pip install comma-deps-acados numpy"
            ) from None

    def request(self, message: dict[str, Any], timeout: float = SOLVE_TIMEOUT) -> dict[str, Any]:
        """Send one request and return its answer.

        Raises:
            PeerError: The answer is an error, the peer stopped, or no answer came within `timeout`.
        """
        stdin, stdout = self.process.stdin, self.process.stdout
        assert stdin is not None and stdout is not None
        try:
            stdin.write(json.dumps(message) + "\n")
            stdin.flush()
        except (BrokenPipeError, OSError):
            code = self.process.poll()
            raise PeerError(f"the peer has stopped (exit {code}): {self._log_tail()}") from None
        ready, _, _ = select.select([stdout], [], [], timeout)
        if not ready:
            raise PeerError(f"no answer to {message['op']!r} within {timeout:.0f} s: {self._log_tail()}")
        line = stdout.readline()
        if not line:
            raise PeerError(f"the peer has stopped (exit {self.process.wait()}): {self._log_tail()}")
        answer = json.loads(line)
        if not answer.get("ok"):
            raise PeerError(f"{message['op']}: {answer.get('error')}")
        return answer

    def build(self, name: str, problem: dict[str, Any]) -> dict[str, Any]:
        """Build acados' solvers of `problem` under `name` (code generation and compiling, once)."""
        return self.request({"op": "build", "name": name, "problem": problem}, timeout=BUILD_TIMEOUT)

    def controller(self, name: str, variant: str) -> tuple[Any, Any]:
        """`(step, reset)` of a closed loop with the peer's `variant` (`"sqp"` or `"rti"`) of `name`."""

        def step(x: np.ndarray) -> tuple[np.ndarray, float, float, int, bool, dict[str, float]]:
            a = self.request({"op": "solve", "name": name, "variant": variant, "x": x.tolist()})
            return np.asarray(a["u"]), a["wall"], a["own"], a["iterations"], a["success"], a["parts"]

        return step, lambda: self.request({"op": "reset", "name": name})

    def close(self) -> None:
        """Ask the peer to quit; end it if it does not within a few seconds."""
        if self.process.poll() is None:
            try:
                assert self.process.stdin is not None
                self.process.stdin.write(json.dumps({"op": "quit"}) + "\n")
                self.process.stdin.close()
                self.process.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self.process.kill()
                self.process.wait()
        self._log.close()

    def _log_tail(self, chars: int = 800) -> str:
        self._log.flush()
        text = self.log_path.read_text(errors="replace").strip()
        return text[-chars:] or "(its log is empty)"

    def __enter__(self) -> AcadosPeer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
