"""The task of a parametric NMPC (`MPCSettings(parametric=True)`): goal and reference as a runtime parameter.

`ParametricTask` is the part of `etmpc_gym.mpc.nmpc.RobustNMPC` that moves the task without a rebuild: the
runtime parameter `p = [x_ref(0..N), u_ref(0..N-1), vec(P)]` of the compiled NLP, `set_goal` (the terminal
ingredients of the new goal from `etmpc_gym.mpc.goal_design.GoalTerminalDesign`, a few milliseconds),
`set_reference` (a trajectory over the horizon) and `set_moving_reference` (a trajectory with the terminal
set that moves with it, `etmpc_gym.mpc.tracking`). Like the rest of the robust design, the tightening radii
and the Lipschitz constants remain those of the robot's own goal.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from etmpc_gym.cost import QuadraticCost
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.mpc.transcription import task_parameter
from etmpc_gym.robots import Robot

__all__ = ["ParametricTask"]


class ParametricTask:
    """The goal-conditioned methods of `RobustNMPC` (a mixin: it works on the NMPC's own state).

    The class that mixes it in provides the attributes annotated here, the solver's bounds and runtime
    parameter (`_bounds`) and its `OCPSolver` (`_ocp`); `_goal_design` starts as `None`, and
    `_nominal_goal`, `_nominal_terminal` are the goal and terminal ingredients the robust design was made at.
    """

    robot: Robot
    settings: MPCSettings
    cost: QuadraticCost
    problem: OCPProblem
    f: Any
    terminal: Any
    radii: np.ndarray
    _bounds: dict[str, np.ndarray]
    _ocp: Any
    _goal_design: Any
    _nominal_goal: tuple[np.ndarray, np.ndarray]
    _nominal_terminal: Any
    _goal_covered: bool
    ancillary: Any

    def _require_parametric(self, what: str) -> None:
        if not self.settings.parametric:
            raise ValueError(
                f"{what} needs an NMPC built with parametric=True (the goal is a constant of this NLP)"
            )

    @property
    def goal_design(self) -> Any:
        """The per-goal terminal design (`etmpc_gym.mpc.goal_design.GoalTerminalDesign`), built on first use.

        Its levels are scaled by `min(1, alpha / alpha_fast)` at the robot's own goal, with `alpha` the
        thorough design of `discrete_terminal` and `alpha_fast` the per-goal one there: the fast design
        is calibrated once to be no larger than the thorough one at the goal both can afford.
        """
        self._require_parametric("goal_design")
        if self._goal_design is None:
            from etmpc_gym.mpc.goal_design import GoalTerminalDesign
            from etmpc_gym.mpc.symbolic import compact_rk4_step

            s = self.settings
            design = GoalTerminalDesign(
                dataclasses.replace(self.problem, F=compact_rk4_step(self.f, s.dt)),
                tightening=float(self.radii[-2]) if s.terminal != "none" else 0.0,
                seed=s.seed,
                compile=s.compile,
            )
            reference = design(self._nominal_goal[0], self._nominal_goal[1])
            design.level_scale = min(1.0, self._nominal_terminal.alpha / reference.alpha)
            self._goal_design = design
        return self._goal_design

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """The torque that holds the configuration `q` still, `g(q)` (the input reference at a goal)."""
        import pinocchio as pin

        model = self.robot.model
        return pin.computeGeneralizedGravity(model, model.createData(), np.asarray(q, dtype=float)).copy()

    @property
    def parameter(self) -> np.ndarray:
        """The runtime parameter `p = [x_ref(0..N), u_ref(0..N-1), vec(P)]` of a parametric NMPC."""
        self._require_parametric("parameter")
        return self._bounds["p"]

    @property
    def parameter_goal(self) -> np.ndarray:
        """`x_ref(N)` of the runtime parameter: the centre of the terminal constraint."""
        n, nx = self.settings.horizon, self.robot.nx
        return self.parameter[n * nx : (n + 1) * nx]

    @property
    def terminal_level(self) -> float:
        """The level of the terminal constraint `V(x_N) <= level` as the solver has it (inf without one)."""
        return float(self._bounds["ubg"][-1]) if self.settings.terminal == "set" else math.inf

    def set_goal(self, x_goal: np.ndarray, u_goal: np.ndarray | None = None) -> Any:
        """Move the goal of the OCP to `x_goal` (`parametric=True`): no rebuild, a new runtime parameter.

        The stage cost, the terminal weight `P`, the terminal set level `alpha_v` and the local controller
        `h` become those of the new goal (`goal_design`: the LQR of the linearisation at the goal and its
        levels, a few milliseconds); the warm start is kept (the next solve starts from the old plan).
        Under the feedback tube the levels are shrunk where the new terminal set would leave the tube's
        tightened region `X_R x U_R` (`etmpc_gym.mpc.tube_goal_check`), and `goal_covered` says whether
        the tube's terminal conditions hold at the goal.
        With the feedback tube's gravity-relative input band (`etmpc_gym.mpc.tube_band`) the new terminal
        ingredients keep the band (`input_band`), and the band's terminal check is redone at the new goal
        (`tube_band.band_terminal_excess`): where the terminal controller may leave the band, a
        `GuaranteeWarning` names the goal (the OCP still solves, but its recursive feasibility is not
        guaranteed there).

        Args:
            x_goal: The goal state `(nx,)`; an equilibrium needs zero velocities.
            u_goal: Its input reference; default the gravity torque `g(q_goal)` (which makes a goal at rest
                an equilibrium).

        Returns:
            The new terminal ingredients (also `self.terminal`).

        Raises:
            ValueError: If the NMPC is not parametric, the goal has the wrong shape or lies outside the
                tightened box, or its terminal design fails.

        Warns:
            GuaranteeWarning: With an input band, if its terminal check fails at the new goal; with the
                feedback tube, if the new goal's terminal set leaves the tube's tightened region or lacks
                room for the disturbance (`goal_covered`, `etmpc_gym.mpc.tube_goal_check`).
        """
        from etmpc_gym._validation import finite_vector

        self._require_parametric("set_goal")
        nx, nu, n = self.robot.nx, self.robot.nu, self.settings.horizon
        x_goal = finite_vector(x_goal, nx, "x_goal")
        u_goal = (
            self.gravity(x_goal[: self.robot.nq]) if u_goal is None else finite_vector(u_goal, nu, "u_goal")
        )
        terminal = self._banded_goal_terminal(self._tube_goal_terminal(self.goal_design(x_goal, u_goal)))
        self.terminal = terminal
        self.cost = QuadraticCost(self.cost.Q, self.cost.R, x_goal, u_goal)
        self._bounds["p"] = task_parameter(np.tile(x_goal, (n + 1, 1)), np.tile(u_goal, (n, 1)), terminal.P)
        if self.settings.terminal == "set":
            self._bounds["ubg"][-1] = terminal.alpha_v
        self._ocp.u_guess = np.tile(u_goal, (n, 1))
        return terminal

    @property
    def goal_covered(self) -> bool:
        """Whether the last goal of `set_goal` keeps the tube's terminal conditions (`True` without one).

        `etmpc_gym.mpc.tube_goal_check`: its terminal set inside the tube's tightened `X_R x U_R` and
        with room for the disturbance. At the design's own goal (before any `set_goal`) it is `True`.
        """
        return self._goal_covered

    def _tube_goal_terminal(self, terminal: Any) -> Any:
        """Under the feedback tube, a new goal's `terminal` shrunk into the tube's region, and checked.

        `tube_goal_check`: where the box room is below 1 the levels `alpha` and `alpha_v` are scaled by
        it; `goal_covered` records whether the goal then meets the tube's terminal conditions, and a goal
        that does not gets a `GuaranteeWarning`.
        """
        import warnings

        from etmpc_gym.errors import GuaranteeWarning
        from etmpc_gym.mpc.tube_goal_check import check_goal_terminal

        self._goal_covered = True
        s, anc = self.settings, self.ancillary
        if anc is None or s.terminal != "set":
            return terminal
        band = getattr(self._nominal_terminal, "input_band", None)
        fixed = (
            self.problem,
            anc,
            None if band is None else band.half_width,
            self.state_radii[-1],
            self.input_radii[-1],
            s.disturbance_bound if s.robust else 0.0,
            s.horizon,
        )
        check = check_goal_terminal(terminal, *fixed)
        if 0 < check.box_room < 1:
            scale = check.box_room * (1 - 1e-9)  # the linear level is exact: keep clear of the boundary
            shrunk = {"alpha": terminal.alpha * scale, "alpha_v": terminal.alpha_v * scale}
            terminal = dataclasses.replace(terminal, **shrunk)
            check = check_goal_terminal(terminal, *fixed)
        self._goal_covered = check.covered
        if not check.covered:
            warnings.warn(
                f"set_goal({_goal_text(terminal)}): {check.reason()}: the tube's robust bound does not hold "
                "at this goal (the OCP still solves)",
                GuaranteeWarning,
                stacklevel=3,
            )
        return terminal

    def _banded_goal_terminal(self, terminal: Any) -> Any:
        """`terminal` with the design's input band, if it has one, checked at its goal (`set_goal`)."""
        import warnings

        from etmpc_gym.errors import GuaranteeWarning
        from etmpc_gym.mpc.tube_band import BandedTerminal, band_terminal_excess

        band = getattr(self._nominal_terminal, "input_band", None)
        if band is None:
            return terminal
        fields = {f.name: getattr(terminal, f.name) for f in dataclasses.fields(terminal)}
        banded = BandedTerminal(**(fields | {"input_band": band}))
        nq, anc = self.robot.nq, self.ancillary
        excess = band_terminal_excess(
            band, self.robot.model, banded, anc.x_lo[:nq], anc.x_hi[:nq], seed=self.settings.seed
        )
        if np.any(excess > 0):
            warnings.warn(
                f"set_goal({_goal_text(terminal)}): the terminal controller may leave the input band by up "
                f"to {np.round(np.maximum(excess, 0.0), 4)} N m per joint on the terminal set of this goal: "
                "recursive feasibility is not guaranteed there; choose a goal where the gravity torque "
                "changes less (nearer the robot's own goal), or build the NMPC at this goal",
                GuaranteeWarning,
                stacklevel=3,
            )
        return banded

    def set_reference(
        self, x_ref: np.ndarray, u_ref: np.ndarray, terminal: Any, *, terminal_set: bool = False
    ) -> None:
        """Track a time-varying reference over the horizon (`parametric=True`): no rebuild.

        Args:
            x_ref: Reference states `x_ref(k..k+N)`, `(N + 1, nx)`, for the stage cost and, at `N`, the
                terminal cost `(x_N - x_ref(N))' P (x_N - x_ref(N))`.
            u_ref: Reference inputs `(N, nu)`.
            terminal: Terminal ingredients whose `P` weighs the terminal error and whose gain `K` is the
                local controller about the reference (`h(x) = K (x - x_ref(0)) + u_ref(0)`), e.g. those of
                `set_goal` at the reference's centre.
            terminal_set: Keep the terminal constraint `V(x_N) <= alpha_v` about `x_ref(N)`; off by
                default: about a moving reference, `{V <= alpha_v}` of one fixed `P` and `K` is not an
                invariant set of `h`, so the OCP keeps the terminal cost only. `set_moving_reference`
                takes a terminal set that moves with the reference instead.

        Raises:
            ValueError: If the NMPC is not parametric or a reference has the wrong shape or is not finite.
        """
        from etmpc_gym.mpc.terminal import TerminalIngredients

        self._require_parametric("set_reference")
        nx, nu, n = self.robot.nx, self.robot.nu, self.settings.horizon
        x_ref = np.asarray(x_ref, dtype=float)
        u_ref = np.asarray(u_ref, dtype=float)
        if x_ref.shape != (n + 1, nx) or u_ref.shape != (n, nu):
            raise ValueError(
                f"x_ref must be ({n + 1}, {nx}) and u_ref ({n}, {nu}), got {x_ref.shape}, {u_ref.shape}"
            )
        if not (np.all(np.isfinite(x_ref)) and np.all(np.isfinite(u_ref))):
            raise ValueError("x_ref and u_ref must be finite")
        # The local controller and V about the reference's current point.
        self.terminal = TerminalIngredients(
            terminal.P, terminal.K, x_ref[0], u_ref[0], terminal.alpha, terminal.alpha_v, terminal.time_model
        )
        self.cost = QuadraticCost(self.cost.Q, self.cost.R, x_ref[0].copy(), u_ref[0].copy())
        self._bounds["p"] = task_parameter(x_ref, u_ref, terminal.P)
        if self.settings.terminal == "set":
            self._bounds["ubg"][-1] = terminal.alpha_v if terminal_set else np.inf
        self._ocp.u_guess = u_ref.copy()

    def set_moving_reference(
        self,
        x_ref: np.ndarray,
        u_ref: np.ndarray,
        terminal_weight: np.ndarray,
        terminal_level: float,
        local: Any,
    ) -> None:
        """Track a reference with a terminal set that moves with it (`parametric=True`): no rebuild.

        The OCP's stage cost follows `x_ref(k..k+N-1)`, `u_ref`; its terminal cost and set are
        `(x_N - x_ref(N))' P (x_N - x_ref(N)) (<= terminal_level)` with `P = terminal_weight`: the centre
        and weight of the moving set at the window's end (`etmpc_gym.mpc.tracking.MovingTerminal`), which
        the caller puts in `x_ref[N]`. The local controller and `Phi` now (`self.terminal`) are `local`'s.

        Args:
            x_ref: `(N + 1, nx)`: the reference states of the window, the terminal set's centre last.
            u_ref: `(N, nu)`: the reference inputs.
            terminal_weight: `P` of the terminal cost and set, symmetric positive definite `(nx, nx)`.
            terminal_level: The terminal set's level (`inf`: the terminal cost only).
            local: `TerminalIngredients` of the current index: `h(x) = K (x - x_goal) + u_goal`, `Phi`.

        Raises:
            ValueError: If the NMPC is not parametric, a shape is wrong, a value is not finite, or the level
                is not positive.
        """
        self._require_parametric("set_moving_reference")
        nx, nu, n = self.robot.nx, self.robot.nu, self.settings.horizon
        x_ref = np.asarray(x_ref, dtype=float)
        u_ref = np.asarray(u_ref, dtype=float)
        weight = np.asarray(terminal_weight, dtype=float)
        if x_ref.shape != (n + 1, nx) or u_ref.shape != (n, nu) or weight.shape != (nx, nx):
            raise ValueError(
                f"x_ref must be ({n + 1}, {nx}), u_ref ({n}, {nu}) and terminal_weight ({nx}, {nx}), got "
                f"{x_ref.shape}, {u_ref.shape}, {weight.shape}"
            )
        if not (np.all(np.isfinite(x_ref)) and np.all(np.isfinite(u_ref)) and np.all(np.isfinite(weight))):
            raise ValueError("x_ref, u_ref and terminal_weight must be finite")
        level = float(terminal_level)
        if not level > 0:
            raise ValueError(f"terminal_level must be > 0 (inf: no terminal set), got {terminal_level!r}")
        self.terminal = local
        self.cost = QuadraticCost(self.cost.Q, self.cost.R, x_ref[0].copy(), u_ref[0].copy())
        self._bounds["p"] = task_parameter(x_ref, u_ref, weight)
        if self.settings.terminal == "set":
            self._bounds["ubg"][-1] = level
        self._ocp.u_guess = u_ref.copy()


def _goal_text(terminal: Any) -> str:
    """A goal state as the warnings of `set_goal` name it, e.g. `[1.64, 0, 0, 0]`."""
    return "[" + ", ".join(f"{v:.4g}" for v in np.asarray(terminal.x_goal)) + "]"
