"""Periodic NMPC on the torque environments: solve at every step, apply the first input."""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from etmpc_gym.mpc.brake import BrakeLaw
from etmpc_gym.mpc.nmpc import Plan, RobustNMPC
from etmpc_gym.mpc.settings import MPCSettings

__all__ = ["FALLBACKS", "NMPCController"]

logger = logging.getLogger(__name__)

#: What `NMPCController` applies after a failed solve (`NMPCController.last_fallback`), in order of
#: preference: the last good plan's shifted input, the terminal controller inside the terminal set, the
#: brake elsewhere.
FALLBACKS = ("plan", "terminal", "brake")


class NMPCController:
    """The reference periodic NMPC for `ManipulatorEnv`: one solve per control step.

    It has stable-baselines3's `predict` signature, so `evaluate_policy` and the benchmarks run it like
    any policy. A failed solve's iterate is never applied; the controller falls back to, in order:

    1. `"plan"`: the last successful plan's input for the steps elapsed since it was solved, `u*(m)`,
       with `tightening="feedback"` plus the ancillary feedback on the deviation from its prediction,
       `u*(m) + K_m (x - xhat(m))` (the tube's own candidate), while that plan lasts;
    2. `"terminal"`: the terminal controller `h(x)`, only inside the terminal set `V(x) <= alpha_v`,
       where it is designed to keep the state (far from the goal the LQR of the goal's linearisation
       asks for the largest torques and flings the arm);
    3. `"brake"`: elsewhere, the trigger environments' brake (`etmpc_gym.mpc.brake.BrakeLaw`):
       gravity compensation minus `brake_rate M(q) v / dt`, which holds the arm and removes about
       `brake_rate` of its velocity per step.

    Every fallback is clipped into U. `last_plan`, `last_fallback` (one of `FALLBACKS`, `None` after a
    successful solve), `failures` and `fallbacks` (counts per kind) tell what happened, and each failure
    is logged (`logging`, warning level) with the solver's status.

    Args:
        env: The torque environment (its robot, `dt`, time model and disturbance bound are read).
        settings: NMPC settings (the environment's `dt` and bound override theirs).
        brake_rate: Share of the velocity the brake removes per control period, in `(0, 1]`.
        **overrides: Fields of `MPCSettings`.
    """

    def __init__(
        self, env: Any, settings: MPCSettings | None = None, *, brake_rate: float = 0.5, **overrides: Any
    ) -> None:
        self.mpc = RobustNMPC.for_env(env, settings, **overrides)
        self.brake = BrakeLaw(self.mpc.robot, self.mpc.settings.dt, brake_rate)
        self.last_plan: Plan | None = None
        self.last_fallback: str | None = None
        self.failures = 0
        self.fallbacks = dict.fromkeys(FALLBACKS, 0)
        self._fallback: Plan | None = None
        self._fallback_gains: np.ndarray | None = None
        self._fallback_age = 0

    def reset(self) -> None:
        """Forget the warm start, the fallback plan and the counts (call at every episode start)."""
        self.mpc.reset()
        self.last_plan, self.last_fallback, self._fallback, self._fallback_gains = None, None, None, None
        self._fallback_age = self.failures = 0
        self.fallbacks = dict.fromkeys(FALLBACKS, 0)

    def predict(
        self,
        observation: np.ndarray,
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]:
        """Solve from `observation` and return the first planned torque (and `state` unchanged).

        `observation` is one state `(nx,)`, or a batch of one `(1, nx)` (what SB3's `evaluate_policy`
        passes from its one-environment `VecEnv`), which gets a batch `(1, nu)` back.

        Raises:
            ValueError: A batch of more than one state: the warm start and the fallback plan belong to one
                environment (use one controller per environment).
        """
        x = np.asarray(observation, dtype=float)
        if x.ndim == 2:
            if x.shape[0] != 1:
                raise ValueError(
                    f"NMPCController controls one environment (its warm start and fallback plan are that "
                    f"environment's): pass one state ({self.mpc.robot.nx},) or a batch of one, got "
                    f"shape {x.shape}; use one controller per environment"
                )
            action, state = self.predict(x[0], state, episode_start, deterministic)
            return action[None], state
        if episode_start is not None and np.any(episode_start):
            self.reset()
        plan = self.mpc.solve(x)
        self.last_plan = plan
        if plan.success:
            self._fallback, self._fallback_gains, self._fallback_age = plan, None, 0
            self.last_fallback = None
            return plan.u[0].copy(), state
        self.failures += 1
        self._fallback_age += 1
        kind, u = self._fall_back(x)
        self.last_fallback = kind
        self.fallbacks[kind] += 1
        logger.warning("NMPC solve failed (%s): applying the %s fallback", plan.status, kind)
        return u, state

    def _fall_back(self, x: np.ndarray) -> tuple[str, np.ndarray]:
        """The fallback after a failed solve at `x` (see the class docstring): its kind and input."""
        robot, plan, m = self.mpc.robot, self._fallback, self._fallback_age
        finite = bool(np.all(np.isfinite(x)))
        if plan is not None and m < plan.horizon:
            u = plan.u[m].copy()
            if self.mpc.ancillary is not None and finite:
                if self._fallback_gains is None:
                    self._fallback_gains = self.mpc.ancillary_gains(plan.x, plan.u)
                u = u + self._fallback_gains[m] @ (x - plan.x[m])
            return "plan", np.clip(u, robot.u_min, robot.u_max)
        if finite and self.mpc.terminal.contains(x):
            return "terminal", self.mpc.local_control(x)
        return "brake", self.brake(x)
