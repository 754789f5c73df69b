"""The inputs of the cost check's candidate: the rest of the plan, then the local controller, up to `N` steps.

`candidate_references` gives the references and gains of the hold law's candidate from one plan index in
their natural shapes (`CandidateCheck.__call__`); `CandidateInputs` lays out a plan's references and gains
once, for the checks from each of its indices, in the compiled function's flat layout
(`CandidateCheck.decide`). Both are re-exported by `etmpc_gym.trigger.cost_check`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["CandidateInputs", "candidate_references"]


def candidate_references(
    plan: tuple[np.ndarray, np.ndarray, np.ndarray] | None,
    m: int,
    u_goal: np.ndarray,
    x_goal: np.ndarray,
    terminal_gains: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The references and gains of the hold law's candidate from plan index `m` (`CandidateCheck` inputs).

    The rest of the plan under the hold law (`u*_l`, `xhat_l`, `K_l` for `l = m..N-1`), then the local
    controller (`u_g`, `x_g`, its `K`) up to `N` steps.

    Args:
        plan: The plan's inputs `(N, nu)`, nominal states `(N + 1, nx)` and hold gains `(N, nu, nx)`;
            `None` when the local controller acts throughout (no plan, or a dual-mode hold in `Phi`).
        m: The plan index the candidate starts from (ignored without a plan).
        u_goal: The goal's input `(nu,)`, or one per candidate step `(N, nu)` (a moving reference).
        x_goal: The goal state `(nx,)` (the current reference), or one per candidate step `(N, nx)`.
        terminal_gains: The local controller's gain repeated `N` times, `(N, nu, nx)`.

    Returns:
        `U_ref` `(N, nu)`, `X_ref` `(N, nx)`, `K` `(N, nu, nx)`.
    """
    n, nu, nx = terminal_gains.shape
    u_ref = np.array(np.broadcast_to(u_goal, (n, nu)))
    x_ref = np.array(np.broadcast_to(x_goal, (n, nx)))
    gains = np.array(terminal_gains)
    if plan is not None and m < n:
        u_plan, x_plan, plan_gains = plan
        u_ref[: n - m] = u_plan[m:]
        x_ref[: n - m] = x_plan[m:n]
        gains[: n - m] = plan_gains[m:]
    return u_ref, x_ref, gains


class CandidateInputs:
    """`candidate_references` laid out for `CandidateCheck.decide`, written when the plan or the goal change.

    The plan's references and gains change only at a solve, and the goal only with the task, while the
    candidate is checked at every step from the next plan index. Here the plan (`set_plan`) is followed
    by `N` steps of the local controller (`set_reference`) in one flat array per input, in the compiled
    function's layout, so that the inputs from plan index `m` are three slices of them (`window(m)`); from
    `m = N` on they are the local controller's alone. A moving reference (one goal per candidate step)
    is written into the window at every call instead, since its part in the candidate shifts with `m`.

    Args:
        horizon: `N`.
        nu: Inputs.
        nx: States.
    """

    def __init__(self, horizon: int, nu: int, nx: int) -> None:
        n = self.horizon = int(horizon)
        self.nu, self.nx = nu, nx
        # The plan's rows 0..N-1, then the local controller's N rows: U_ref, X_ref and the gains K_l'.
        self._flat = (np.zeros(2 * n * nu), np.zeros(2 * n * nx), np.zeros(2 * n * nx * nu))
        self._rows = (
            self._flat[0].reshape(2 * n, nu),
            self._flat[1].reshape(2 * n, nx),
            self._flat[2].reshape(2 * n, nx, nu),
        )
        self._moving: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._window = tuple(np.zeros(n * size) for size in (nu, nx, nx * nu))
        self._window_rows = (
            self._window[0].reshape(n, nu),
            self._window[1].reshape(n, nx),
            self._window[2].reshape(n, nx, nu),
        )

    def set_plan(self, plan: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        """Lay out a plan: inputs `(N, nu)`, states `(N + 1, nx)` (the last unused), gains `(N, nu, nx)`.

        Raises:
            ValueError: If a part of the plan does not have its shape.
        """
        n, nu, nx = self.horizon, self.nu, self.nx
        u_plan, x_plan, gains = (np.asarray(part) for part in plan)
        shapes_ok = u_plan.shape == (n, nu) and gains.shape == (n, nu, nx)
        if not shapes_ok or x_plan.ndim != 2 or x_plan.shape[0] < n or x_plan.shape[1] != nx:
            raise ValueError(
                f"the plan must be inputs ({n}, {nu}), states ({n + 1}, {nx}) and gains ({n}, {nu}, {nx}), "
                f"got {u_plan.shape}, {x_plan.shape}, {gains.shape}"
            )
        U, X, K = self._rows
        U[:n] = u_plan
        X[:n] = x_plan[:n]
        K[:n] = gains.transpose(0, 2, 1)

    def set_reference(self, u_goal: np.ndarray, x_goal: np.ndarray, terminal_gains: np.ndarray) -> None:
        """The local controller's reference `(nu,)`, `(nx,)`, or one per candidate step, and its gains.

        Args:
            u_goal: The goal's input `(nu,)`, or one per candidate step `(N, nu)`.
            x_goal: The goal state `(nx,)`, or one per candidate step `(N, nx)`.
            terminal_gains: The local controller's gain repeated `N` times, `(N, nu, nx)`.
        """
        n = self.horizon
        U, X, K = self._rows
        K[n:] = np.asarray(terminal_gains).transpose(0, 2, 1)
        if np.ndim(u_goal) == 2 or np.ndim(x_goal) == 2:
            self._moving = (
                np.broadcast_to(u_goal, (n, self.nu)),
                np.broadcast_to(x_goal, (n, self.nx)),
                K[n:],
            )
        else:
            self._moving = None
            U[n:] = u_goal
            X[n:] = x_goal

    def window(self, m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`U_ref`, `X_ref`, `K` of the candidate from plan index `m`, flat (`CandidateCheck.decide`).

        They are views of this object's arrays, valid until the next `set_plan`, `set_reference` or
        `window`: read them, do not keep or write into them.

        Raises:
            ValueError: If `m < 0`.
        """
        n = self.horizon
        if m < 0:
            raise ValueError(f"the plan index m must be >= 0, got {m}")
        m = min(m, n)  # from N on the local controller acts throughout
        if self._moving is not None:
            for rows, plan_rows, goal_rows in zip(self._window_rows, self._rows, self._moving):
                rows[: n - m] = plan_rows[m:n]
                rows[n - m :] = goal_rows[n - m :]
            return self._window
        nu, nx = self.nu, self.nx
        U, X, K = self._flat
        return U[m * nu : (m + n) * nu], X[m * nx : (m + n) * nx], K[m * nx * nu : (m + n) * nx * nu]
