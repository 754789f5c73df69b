"""`BatchPlant`: `B` copies of the plant advanced by one compiled call per control period.

The plant of `etmpc_gym.dynamics` integrates `dx/dt = [v, aba(q, v, u)] + w` with classic RK4 on
`pin.aba`, one Python call per stage. Here the same RK4 on the CasADi twin of the model
(`etmpc_gym.mpc.symbolic`: the articulated-body algorithm generated from the same numeric model, which the
NMPC predicts with) is `map`ped over the batch, so that every plant of the batch takes its step in one
call, through CasADi's buffer interface, compiled to C and cached on disk like the NMPC's functions
(`etmpc_gym.mpc.compiled`) unless `compile=False`.

- Discrete time: `x_{k+1} = F(x_k, u_k) + w_k`, `F` one RK4 step over `dt` (the disturbance is added after
  the step, as the plant adds it).
- Continuous time: `substeps` RK4 steps over `dt / substeps` of `dx/dt = f(x, u) + w_i`, `w_i` held over
  sub-step `i`; the state after every sub-step is an output too (what the continuous rule monitors).

Agreement with `Plant`: the twin's forward dynamics equal `pin.aba` to round-off and the RK4 formula is the
same, grouped as `k1 + 2 k2 + 2 k3 + k4` instead of `k1 + 2 (k2 + k3) + k4`, so one step agrees to about
1e-15 relative (a few 1e-13 absolute on the arms' states) and trajectories drift apart only as fast as the
dynamics amplify round-off: measured below 1e-9 over whole 200-step episodes of the registered arms
(`tests/vector/`).
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from etmpc_gym.mpc.symbolic import continuous_dynamics

__all__ = ["BatchPlant"]


class BatchPlant:
    """`num_envs` plants of one model, stepped together.

    Args:
        model: The Pinocchio model (fixed base, 1-DoF joints: what `continuous_dynamics` supports).
        dt: Control period (s).
        substeps: RK4 sub-steps per control period (1 in discrete time, as the plant's `substeps`).
        num_envs: The batch size `B` (>= 1).
        continuous: Whether the disturbance acts inside every sub-step (continuous time) or is added after
            the step (discrete time, where `substeps` must be 1).
        compile: Generate C for the mapped step and compile it (cached); `False` runs CasADi's virtual
            machine (slower, same results to round-off; what the tests use).
        limits: The torque environment's bookkeeping in the same call (`u_min`, `u_max`, `x_min`,
            `x_max`, `x_goal`, `u_goal`, `Q`, `R`): the input `u` is then the raw torque, clipped into
            `[u_min, u_max]` before the step, the disturbance `w` `(B, nx)` is an input in discrete time
            too (added after the step), and `outputs` holds per environment `u_sat`, `clipped` (1.0 if
            clipped), `cost_x` and `cost_u` (the stage cost's terms at `x` and `u_sat`), `distance`
            (`||x_next - x_goal||`) and `inside` (1.0 if `x_next` is in `[x_min, x_max]`; NaN is not).

    Attributes:
        nx, nu: State and input dimensions.
        x, u, w: The input buffers, `(B, nx)`, `(B, nu)` and (continuous time) `(B, substeps, nx)`; write
            them, then call `step()`.
        path: The state after every sub-step, `(B, substeps, nx)` (continuous time), written by `step()`.

    Raises:
        ValueError: `num_envs < 1`, `substeps < 1`, or `substeps != 1` in discrete time.
    """

    def __init__(
        self,
        model: Any,
        dt: float,
        substeps: int,
        num_envs: int,
        *,
        continuous: bool,
        compile: bool = True,
        limits: dict[str, np.ndarray] | None = None,
    ) -> None:
        if isinstance(num_envs, bool) or not (isinstance(num_envs, int | np.integer) and num_envs >= 1):
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        if isinstance(substeps, bool) or not (isinstance(substeps, int | np.integer) and substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        if not continuous and substeps != 1:
            raise ValueError(f"a discrete-time plant takes one RK4 step per period, got substeps={substeps}")
        from etmpc_gym.mpc.compiled import BufferedFunction, compiled_function

        self.num_envs, self.substeps, self.continuous = int(num_envs), int(substeps), bool(continuous)
        self.dt = float(dt)
        f = continuous_dynamics(model)
        nx, nu = f.numel_in(0), f.numel_in(1)
        self.nx, self.nu = nx, nu
        batched = _batched_step(f, self.dt, self.substeps, self.num_envs, self.continuous, nx, nu, limits)
        self._function = BufferedFunction(compiled_function(batched) if compile else batched)
        inputs, outputs = self._function.inputs, self._function.outputs
        #: The function's outputs by name (flat buffers, overwritten by every `step()`).
        self.outputs = outputs
        # CasADi's matrices are column-major, one column per environment: the flat buffer of an
        # `nx x B` input is the row-major `(B, nx)` array of the states.
        self.x = inputs["x"].reshape(self.num_envs, nx)
        self.u = inputs["u"].reshape(self.num_envs, nu)
        self._x_next = outputs["x_next"].reshape(self.num_envs, nx)
        if self.continuous:
            self.w = inputs["w"].reshape(self.num_envs, self.substeps, nx)
            self.path = outputs["path"].reshape(self.num_envs, self.substeps, nx)
        elif limits is not None:
            self.w = inputs["w"].reshape(self.num_envs, nx)

    def step(self) -> np.ndarray:
        """Advance every plant one control period from `x` under `u` (and `w`): the new states `(B, nx)`.

        The returned array is the function's output buffer, overwritten by the next call: copy it to keep it.
        """
        self._function()
        return self._x_next


def _batched_step(
    f: ca.Function,
    dt: float,
    substeps: int,
    num_envs: int,
    continuous: bool,
    nx: int,
    nu: int,
    limits: dict[str, np.ndarray] | None = None,
) -> ca.Function:
    """The mapped step: `(x (nx x B), u (nu x B)[, w (nx substeps x B)]) -> x_next[, path]`.

    With `limits`, the torque environment's bookkeeping too (see `BatchPlant`).
    """
    h = dt / substeps
    x_sx, u_sx, w_sx = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("w", nx)
    # One RK4 step of `f(x, u) + w`: the formula of `etmpc_gym.mpc.symbolic._rk4` on the shifted field.
    k1 = f(x_sx, u_sx) + w_sx
    k2 = f(x_sx + h / 2 * k1, u_sx) + w_sx
    k3 = f(x_sx + h / 2 * k2, u_sx) + w_sx
    k4 = f(x_sx + h * k3, u_sx) + w_sx
    stage = ca.Function("rk4_w", [x_sx, u_sx, w_sx], [x_sx + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
    name = f"vector_plant_{'c' if continuous else 'd'}{substeps}_{num_envs}{'_env' if limits else ''}"
    x, u = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
    if limits is not None:
        return _bookkept(stage, x, u, nx, nu, substeps, continuous, limits).map(
            name, "serial", num_envs, [], []
        )
    if not continuous:
        single = ca.Function("one", [x, u], [stage(x, u, ca.MX.zeros(nx))], ["x", "u"], ["x_next"])
        return single.map(name, "serial", num_envs, [], [])
    w = ca.MX.sym("w", nx * substeps)  # sub-step by sub-step: w_0, w_1, ...
    path = stage.mapaccum("substeps", substeps)(x, u, ca.reshape(w, nx, substeps))
    single = ca.Function("one", [x, u, w], [path[:, -1], ca.vec(path)], ["x", "u", "w"], ["x_next", "path"])
    return single.map(name, "serial", num_envs, [], [])


def _bookkept(
    stage: ca.Function,
    x: ca.MX,
    u: ca.MX,
    nx: int,
    nu: int,
    substeps: int,
    continuous: bool,
    limits: dict[str, np.ndarray],
) -> ca.Function:
    """One environment's step with the torque environment's saturation, cost and measurements."""
    dm = {key: ca.DM(np.asarray(value, dtype=float)) for key, value in limits.items()}
    u_sat = ca.fmin(ca.fmax(u, dm["u_min"]), dm["u_max"])
    clipped = (ca.sum1(u < dm["u_min"]) + ca.sum1(u > dm["u_max"])) > 0
    dx, du = x - dm["x_goal"], u_sat - dm["u_goal"]
    cost_x, cost_u = ca.dot(dx, ca.mtimes(dm["Q"], dx)), ca.dot(du, ca.mtimes(dm["R"], du))
    names_in, outputs, names_out = ["x", "u", "w"], [], []
    if continuous:
        w = ca.MX.sym("w", nx * substeps)
        path = stage.mapaccum("substeps", substeps)(x, u_sat, ca.reshape(w, nx, substeps))
        x_next = path[:, -1]
        outputs, names_out = [ca.vec(path)], ["path"]
    else:
        w = ca.MX.sym("w", nx)
        x_next = stage(x, u_sat, ca.MX.zeros(nx)) + w  # the disturbance after the step, as the plant adds it
    dg = x_next - dm["x_goal"]
    inside = ca.sum1((x_next >= dm["x_min"]) * (x_next <= dm["x_max"])) == nx  # NaN fails both
    values = [x_next, *outputs, u_sat, clipped, cost_x, cost_u, ca.sqrt(ca.dot(dg, dg)), inside]
    names = ["x_next", *names_out, "u_sat", "clipped", "cost_x", "cost_u", "distance", "inside"]
    return ca.Function("one", [x, u, w], values, names_in, names)
