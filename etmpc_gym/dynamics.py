"""The plant: rigid-body forward dynamics from `pin.aba`, integrated with classic RK4.

State `x = [q, v]`, input `u = tau` (joint torques), nominal ODE `dx/dt = f(x, u) = [v, aba(q, v, u)]`.

- `time_model="discrete"`: `x_{k+1} = F(x_k, u_k) + w_k`, where `F` is **one** RK4 step of the nominal ODE
  over the control period `dt`. This is exactly the map the NMPC predicts with (its CasADi twin applies the
  same formula), so in the nominal case the prediction error is zero.
- `time_model="continuous"`: `dx/dt = f(x, u) + w(t)` integrated with `substeps` RK4 steps per control
  period, `w` drawn once per sub-step and held over it (the disturbance varies in time). The default
  `substeps = 32` (h = 1.6 ms at dt = 0.05 s) is accurate to better than 1e-6 per control period on the
  2-link arm against a 1000-sub-step reference, over states and torques drawn from the whole of X x U
  (largest error of 200 samples 5.6e-7; 10 sub-steps give 6.5e-5; see `tests/test_dynamics.py`).

Joint damping and friction of the URDF are not modelled (rigid-body dynamics only, as in the paper's
example, which has no friction).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pinocchio as pin

from etmpc_gym._validation import positive_seconds

__all__ = ["DEFAULT_CONTINUOUS_SUBSTEPS", "TIME_MODELS", "Plant"]

#: Time models of the plant, and of the NMPC that predicts it (`MPCSettings.time_model`, the terminal
#: ingredients' `time_model`).
TIME_MODELS = ("discrete", "continuous")
DEFAULT_CONTINUOUS_SUBSTEPS = 32

#: A callable giving the disturbance on the state at a sub-step: `w(t, h) -> (nx,)`.
DisturbanceFn = Callable[[float], np.ndarray]


class Plant:
    """Numerical forward simulation of a `pinocchio.Model`.

    Args:
        model: The Pinocchio model (fixed base, `nq == nv`).
        dt: Control period in seconds (> 0).
        time_model: `"discrete"` or `"continuous"`.
        substeps: RK4 sub-steps per control period in continuous time (>= 1). Default
            `DEFAULT_CONTINUOUS_SUBSTEPS`. Must be 1 (or `None`) in discrete time, where the map is one RK4
            step by definition.

    Raises:
        ValueError: Non-positive or non-finite `dt`, unknown `time_model`, bad `substeps`.
    """

    def __init__(
        self, model: pin.Model, dt: float, time_model: str = "discrete", substeps: int | None = None
    ) -> None:
        dt = positive_seconds(dt, "dt")
        if time_model not in TIME_MODELS:
            raise ValueError(f"time_model must be one of {TIME_MODELS}, got {time_model!r}")
        if time_model == "discrete":
            if substeps not in (None, 1):
                raise ValueError(
                    f"substeps={substeps!r} is only for time_model='continuous'; the discrete plant takes "
                    "exactly one RK4 step per control period"
                )
            substeps = 1
        elif substeps is None:
            substeps = DEFAULT_CONTINUOUS_SUBSTEPS
        if not (isinstance(substeps, int) and substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        self.model = model
        self.data = model.createData()
        self.dt = float(dt)
        self.time_model = time_model
        self.substeps = substeps
        self.nv = int(model.nv)

    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Nominal continuous-time dynamics `dx/dt = [v, aba(q, v, u)]`."""
        n = self.nv
        return np.concatenate([x[n:], pin.aba(self.model, self.data, x[:n], x[n:], u)])

    def rk4(self, x: np.ndarray, u: np.ndarray, h: float, w: np.ndarray | None = None) -> np.ndarray:
        """One classic RK4 step of `dx/dt = f(x, u) + w` over `h` with `u` and `w` held constant.

        The textbook `x + h/6 (k1 + 2 (k2 + k3) + k4)` with the stage slopes `k_i`. The CasADi twin
        (`etmpc_gym.mpc.symbolic`, the one symbolic RK4 of the NMPC) is the same method grouped as
        `k1 + 2 k2 + 2 k3 + k4`, so both agree to round-off. The arithmetic runs on
        Python floats: for a few joints numpy's per-call overhead (about 1 µs an operation here) costs
        more than the arithmetic and than `pin.aba` itself; measured 23 µs against 32 µs with numpy on
        the 2-link arm, and no slower on the 7-DoF Panda.
        """
        n, model, data, aba, array = self.nv, self.model, self.data, pin.aba, np.array
        values = x.tolist()
        q, v = values[:n], values[n:]
        half, sixth = 0.5 * h, h / 6.0
        if w is None:  # the hot path of the discrete plant: no disturbance inside the step
            a1 = aba(model, data, x[:n], x[n:], u).tolist()
            q2 = [qi + half * vi for qi, vi in zip(q, v)]
            v2 = [vi + half * ai for vi, ai in zip(v, a1)]
            a2 = aba(model, data, array(q2), array(v2), u).tolist()
            q3 = [qi + half * vi for qi, vi in zip(q, v2)]
            v3 = [vi + half * ai for vi, ai in zip(v, a2)]
            a3 = aba(model, data, array(q3), array(v3), u).tolist()
            q4 = [qi + h * vi for qi, vi in zip(q, v3)]
            v4 = [vi + h * ai for vi, ai in zip(v, a3)]
            a4 = aba(model, data, array(q4), array(v4), u).tolist()
            slopes_q, slopes_v = (v, v2, v3, v4), (a1, a2, a3, a4)
        else:
            disturbance = w.tolist()
            wq, wv = disturbance[:n], disturbance[n:]
            slopes_q, slopes_v = [], []
            stage_q, stage_v = q, v
            for fraction in (0.5, 0.5, 1.0, None):
                acceleration = aba(model, data, array(stage_q), array(stage_v), u).tolist()
                k_q = [vi + wi for vi, wi in zip(stage_v, wq)]
                k_v = [ai + wi for ai, wi in zip(acceleration, wv)]
                slopes_q.append(k_q)
                slopes_v.append(k_v)
                if fraction is not None:
                    stage_q = [qi + fraction * h * ki for qi, ki in zip(q, k_q)]
                    stage_v = [vi + fraction * h * ki for vi, ki in zip(v, k_v)]
        k1, k2, k3, k4 = slopes_q
        q_next = [qi + sixth * (a + 2.0 * (b + c) + d) for qi, a, b, c, d in zip(q, k1, k2, k3, k4)]
        k1, k2, k3, k4 = slopes_v
        v_next = [vi + sixth * (a + 2.0 * (b + c) + d) for vi, a, b, c, d in zip(v, k1, k2, k3, k4)]
        return array(q_next + v_next)

    def nominal_step(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The nominal map over one control period (`F` in discrete time)."""
        if self.substeps == 1:
            return self.rk4(x, u, self.dt)
        h = self.dt / self.substeps
        for _ in range(self.substeps):
            x = self.rk4(x, u, h)
        return x

    def step(
        self,
        x: np.ndarray,
        u: np.ndarray,
        t: float,
        disturbance: DisturbanceFn | None = None,
        path: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Advance one control period from time `t` under the disturbance.

        Args:
            x: State at `t`.
            u: Torque held over the period.
            t: Time at the start of the period (passed to the disturbance).
            disturbance: `w(t) -> (nx,)`; called once per control step (discrete) or per sub-step
                (continuous). `None` for the nominal plant.
            path: Optional `(substeps, nx)` array that receives the state at the end of every sub-step
                (continuous time; what a continuously monitored triggering rule sees).

        Returns:
            The state at `t + dt` and the applied disturbance: shape `(nx,)` in discrete time,
            `(substeps, nx)` (one row per sub-step) in continuous time.
        """
        if self.time_model == "discrete":
            x_next = self.rk4(x, u, self.dt)
            if disturbance is None:
                return x_next, np.zeros(2 * self.nv)
            w = disturbance(t)
            return x_next + w, w
        h = self.dt / self.substeps
        applied = np.zeros((self.substeps, 2 * self.nv))
        for i in range(self.substeps):
            w = None
            if disturbance is not None:
                w = applied[i] = disturbance(t + i * h)
            x = self.rk4(x, u, h, w)
            if path is not None:
                path[i] = x
        return x, applied
