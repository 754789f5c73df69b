"""A wall-time limit per solve (`MPCSettings.max_solve_time`): CasADi's solvers stop at the deadline.

`Deadline` is a CasADi iteration callback: the NLP solver (`sqpmethod` or `ipopt`) calls it after every
iteration, and it asks the solver to stop once the deadline of the current solve has passed. The
`OCPSolver` arms it before each solve (`Deadline.start`) for all of that solve's attempts, and a solve
stopped by it counts as failed (`Plan.success` is `False`, its status says the limit), so that the caller's
fallback applies. The limit is checked between iterations: a solve ends within one iteration (one
linearisation and one QP) of it.
"""

from __future__ import annotations

import math
import time
from typing import Any

import casadi as ca

__all__ = ["TIME_LIMIT_STATUS", "Deadline"]

#: The start of a plan's status when its solve was stopped at the wall-time limit.
TIME_LIMIT_STATUS = "time limit"


class Deadline(ca.Callback):
    """The iteration callback of an `nlpsol` that stops it `seconds` after `start()`.

    Args:
        seconds: The limit of one solve (all its attempts), > 0.
        nlp_sizes: `(n_w, n_g, n_p)`, the NLP's variables, constraints and parameters.
    """

    def __init__(self, seconds: float, nlp_sizes: tuple[int, int, int]) -> None:
        ca.Callback.__init__(self)
        self.seconds = float(seconds)
        self._sizes = nlp_sizes
        self._deadline = math.inf
        self.hit = False
        self.construct("etmpc_deadline", {})

    # -- the time limit ----------------------------------------------------------------------------------
    def start(self) -> None:
        """Arm the limit for a new solve: it ends `seconds` from now."""
        self._deadline = time.perf_counter() + self.seconds
        self.hit = False

    def expired(self) -> bool:
        """Whether the current solve's time is up (and remember it)."""
        if time.perf_counter() >= self._deadline:
            self.hit = True
        return self.hit

    def status(self, status: str) -> str:
        """The status of a solve stopped at the limit, keeping the solver's own."""
        return f"{TIME_LIMIT_STATUS} of {self.seconds:g} s exceeded ({status})"

    # -- casadi.Callback ---------------------------------------------------------------------------------
    def get_n_in(self) -> int:  # noqa: D102  (casadi.Callback's interface: the outputs of an nlpsol)
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:  # noqa: D102
        return 1

    def get_name_in(self, i: int) -> str:  # noqa: D102
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:  # noqa: D102
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:  # noqa: D102
        n_w, n_g, n_p = self._sizes
        sizes = {"x": n_w, "f": 1, "g": n_g, "lam_x": n_w, "lam_g": n_g, "lam_p": n_p}
        return ca.Sparsity.dense(sizes[ca.nlpsol_out(i)], 1)

    def eval(self, args: Any) -> list[int]:  # noqa: D102
        return [1 if self.expired() else 0]
