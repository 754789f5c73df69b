"""The state-aware disturbance protocol: the plant's description (`DisturbanceContext`) and its base class.

A disturbance that wants to see the plant declares `state_aware = True` (subclass
`StateAwareDisturbance`, or set the attribute on any object of the protocol). The environment then calls
`bind(context)` once, right after it made its copy of the disturbance (`DisturbanceContext`: the model, the
time step and time model, the components `w` acts on, the boxes X and U, the cost weights and the goal),
and `sample(rng, t, x, u)` instead of `sample(rng, t)`: `x` the state at the start of the control step
(discrete time: `x_{k+1} = F(x_k, u_k) + w_k`) or of the plant sub-step (continuous time), `u` the input
the plant applies over it (after saturation into U). Disturbances without the attribute are called exactly
as before, at no extra cost. `etmpc_gym.adversary.Adversarial` (`"adversarial"`) is the built-in worst
case of this kind.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from etmpc_gym.disturbances import _Base

__all__ = ["DisturbanceContext", "StateAwareDisturbance", "is_state_aware"]


@dataclass(frozen=True)
class DisturbanceContext:
    """What the environment tells a state-aware disturbance about the plant (`bind(context)`).

    Attributes:
        model: The robot's `pinocchio.Model` (the plant integrates `pin.aba` of it).
        dt: The control period in seconds.
        time_model: `"discrete"` (`x_{k+1} = F(x_k, u_k) + E w_k`, `F` one RK4 step over `dt`) or
            `"continuous"` (`dx/dt = f(x, u) + E w(t)`, `substeps` RK4 steps per period, `w` per sub-step).
        substeps: RK4 sub-steps per control period (1 in discrete time).
        target: `"velocity"` (`E = [0; I]`: `w` has `nv` components, added to the joint velocities) or
            `"state"` (`E = I`, `nx` components).
        x_min: Lower corner of the state box X (`(nx,)`).
        x_max: Upper corner of X.
        u_min: Lower corner of the input box U (`(nu,)`).
        u_max: Upper corner of U.
        Q: The stage cost's state weight.
        R: The stage cost's input weight.
        goal: A callable returning the current `(x_goal, u_goal)` (a goal-conditioned task moves it).
    """

    model: Any
    dt: float
    time_model: str
    substeps: int
    target: str
    x_min: np.ndarray
    x_max: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    goal: Callable[[], tuple[np.ndarray, np.ndarray]]

    @property
    def nv(self) -> int:
        """Joint velocities (and inputs)."""
        return int(self.model.nv)

    @property
    def dim(self) -> int:
        """Components of `w` (`nv` for `target="velocity"`, `nx = 2 nv` for `"state"`)."""
        return self.nv if self.target == "velocity" else 2 * self.nv


def is_state_aware(disturbance: Any) -> bool:
    """Whether the environment calls `disturbance.sample(rng, t, x, u)` (its `state_aware` is `True`)."""
    return getattr(disturbance, "state_aware", False) is True


class StateAwareDisturbance(_Base):
    """Base of a disturbance that sees the plant: `sample(rng, t, x, u)` (see the module docstring).

    Subclass it and implement `sample`; `bind` stores the `DisturbanceContext` as `self.context` (extend
    it to build models from it). `bound`, `reset` and the dimension check come from the built-in base.

    Args:
        bound: The bound on `||w||`.
    """

    state_aware: ClassVar[bool] = True

    def __init__(self, bound: float) -> None:
        super().__init__(bound)
        self.context: DisturbanceContext | None = None

    def bind(self, context: DisturbanceContext) -> None:
        """Take the plant's description (called once by the environment, before the first reset)."""
        self.context = context

    def sample(self, rng: np.random.Generator, t: float, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Return `w` at time `t` from state `x` under input `u`, shape `(dim,)`, `||w|| <= bound`."""
        raise NotImplementedError(f"{type(self).__name__} must implement sample(rng, t, x, u)")
