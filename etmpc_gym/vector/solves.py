"""`BatchSolves`: the solves of a batch of trigger environments that share one NMPC.

The environments of a batch (`etmpc_gym.vector.trigger`) share one compiled NMPC, whose solver keeps one
warm start: `WarmStarts` keeps one per environment and swaps it in and out around each solve
(`RobustNMPC.warm_start()` / `set_warm_start`), so that every environment solves as the single
environment would. With `threads > 1` the batch builds `threads - 1` more NMPCs of the same settings, and
in a step where at least two environments solve, their OCP solves run on a thread pool, one NMPC per
thread, each from the warm start of the environment it solves for; what a failed solve does next (the
recovery problem, the fallback) stays in the stepping thread, through the shared NMPC, as in the single
environment.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from etmpc_gym.mpc.nmpc import Plan, RobustNMPC

__all__ = ["BatchSolves", "WarmStarts", "check_solve_threads"]


def check_solve_threads(threads: Any) -> int:
    """`threads` (the `solve_threads` argument) as an int >= 1.

    Raises:
        ValueError: Anything else.
    """
    if isinstance(threads, bool) or not (isinstance(threads, int) and threads >= 1):
        raise ValueError(f"solve_threads must be an integer >= 1, got {threads!r}")
    return threads


class WarmStarts:
    """One warm start per environment for an NMPC that solves for several (its solver keeps one).

    `load(i)` before environment `i` solves, `store(i)` after; `forget(i)` at its reset (the single
    environment's `mpc.reset()`).
    """

    def __init__(self, mpc: Any, num_envs: int) -> None:
        self.mpc = mpc
        self._warm: list[dict[str, np.ndarray] | None] = [None] * num_envs

    def load(self, i: int) -> None:
        """Put environment `i`'s warm start into the solver."""
        self.mpc.set_warm_start(self._warm[i])

    def store(self, i: int) -> None:
        """Keep the solver's warm start as environment `i`'s."""
        self._warm[i] = self.mpc.warm_start()

    def forget(self, i: int) -> None:
        """The next solve of environment `i` is cold."""
        self._warm[i] = None

    def get(self, i: int) -> dict[str, np.ndarray] | None:
        """Environment `i`'s warm start (`RobustNMPC.warm_start()`'s value)."""
        return self._warm[i]

    def set(self, i: int, warm: dict[str, np.ndarray] | None) -> None:
        """Keep `warm` (from some solver of the same problem) as environment `i`'s warm start."""
        self._warm[i] = warm


class BatchSolves:
    """The solves of a batch (see the module docstring).

    Args:
        prototype: The batch's first `TriggerEnv` (its NMPC is the shared one).
        num_envs: The batch size.
        threads: Solve threads (>= 1).

    Raises:
        ValueError: `threads` is not an integer >= 1.
    """

    def __init__(self, prototype: Any, num_envs: int, threads: int) -> None:
        threads = check_solve_threads(threads)
        self.mpc = mpc = prototype.mpc
        self.warm = WarmStarts(mpc, num_envs)
        #: The NMPCs of the solve threads (the shared one first).
        self.solvers = [mpc] + [
            RobustNMPC.for_env(prototype.torque_env, mpc.settings) for _ in range(threads - 1)
        ]
        self._pool = ThreadPoolExecutor(threads) if threads > 1 else None

    def run(self, lanes: list[Any], decisions: list[Any], rows: list[int]) -> None:
        """Phase 2 of the lanes `rows` (`TriggerEnv.solve_now` on each), their warm starts swapped."""
        warm = self.warm
        elsewhere = self._on_threads(lanes, rows)
        for i in rows:
            lane, decision = lanes[i], decisions[i]
            plan, after = elsewhere.get(i, (None, None))
            if plan is not None and plan.success:
                lane.solve_now(decision, plan=plan)
                warm.set(i, after)
                continue
            if plan is None:  # solved here
                warm.load(i)
            else:  # failed on a thread: the recovery (if any) here, cold as after any failed solve
                self.mpc.set_warm_start(None)
            lane.solve_now(decision, plan=plan)
            warm.store(i)

    def _on_threads(self, lanes: list[Any], rows: list[int]) -> dict[int, tuple[Plan, Any]]:
        """The OCP solves of `rows` on the threads: each row's plan and its solver's warm start after.

        Nothing (`{}`) with one thread or fewer than two rows: they then solve in the stepping thread.
        """
        pool = self._pool
        if pool is None or len(rows) < 2:
            return {}
        k = len(self.solvers)
        chunks = [rows[t::k] for t in range(k)]
        out: dict[int, tuple[Plan, Any]] = {}

        def solve(t: int) -> None:
            mpc, warm = self.solvers[t], self.warm
            for i in chunks[t]:
                mpc.set_warm_start(warm.get(i))
                lane = lanes[i]
                plan = mpc.solve(lane.measured_state, shift=lane.solve_shift())
                out[i] = (plan, mpc.warm_start())

        for future in [pool.submit(solve, t) for t in range(k) if chunks[t]]:
            future.result()
        return out

    def close(self) -> None:
        """Stop the solve threads (if any)."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
