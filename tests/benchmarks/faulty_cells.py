"""A sweep cell that ends its worker in every way a worker can end (kept light: workers import it)."""

from __future__ import annotations

import os
import signal
import time


def dying_cell(cell: dict) -> dict:
    """`cell["how"]`: `"ok"`, `"sigkill"`, `"sigsegv"`, `"exit"`, `"systemexit"` or `"not_json"`."""
    how = cell["how"]
    time.sleep(cell.get("sleep", 0.0))
    if how == "sigkill":
        os.kill(os.getpid(), signal.SIGKILL)
    if how == "sigsegv":
        os.kill(os.getpid(), signal.SIGSEGV)
    if how == "exit":
        os._exit(3)
    if how == "systemexit":
        raise SystemExit(4)
    if how == "not_json":
        return {"value": object()}
    if how == "numpy":
        import numpy as np

        return {"x": cell["x"], "numpy": np.float64(cell["x"]) * np.ones(2)}
    return {"x": cell["x"]}
