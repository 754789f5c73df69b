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

from collections.abc import Callable, Sequence

import numpy as np
import pinocchio as pin

from etmpc_gym._validation import choice, positive_seconds

__all__ = ["DEFAULT_CONTINUOUS_SUBSTEPS", "MAX_DT", "MAX_SUBSTEPS", "TIME_MODELS", "Plant"]

#: Time models of the plant, and of the NMPC that predicts it (`MPCSettings.time_model`, the terminal
#: ingredients' `time_model`).
TIME_MODELS = ("discrete", "continuous")
DEFAULT_CONTINUOUS_SUBSTEPS = 32
#: The longest control period in seconds (the paper's is 0.05 s).
MAX_DT = 1.0
#: The most RK4 sub-steps per control period: each costs tens of microseconds in Python, so 10^4 already
#: make a step take about a second (and 10^7, minutes and gigabytes of recorded disturbances).
MAX_SUBSTEPS = 10_000

#: A callable giving the disturbance on the state at a (sub-)step: `w(t) -> (nx,)`, or `w(t, x, u)` for a
#: disturbance that reads the state (`Plant.step(..., reads_state=True)`).
DisturbanceFn = Callable[..., np.ndarray]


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
        if dt > MAX_DT:
            raise ValueError(
                f"dt must be at most {MAX_DT:g} s (one RK4 step over a longer control period leaves the "
                f"arm's dynamics and diverges), got {dt!r}"
            )
        choice(time_model, TIME_MODELS, "time_model")
        if time_model == "discrete":
            if substeps is not None and not (isinstance(substeps, int | np.integer) and substeps == 1):
                raise ValueError(
                    f"substeps={substeps!r} is only for time_model='continuous'; the discrete plant takes "
                    "exactly one RK4 step per control period"
                )
            substeps = 1
        elif substeps is None:
            substeps = DEFAULT_CONTINUOUS_SUBSTEPS
        # A numpy integer (a sweep's `np.arange`) is an integer; a bool is not a count.
        if isinstance(substeps, bool) or not (isinstance(substeps, int | np.integer) and substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {substeps!r}")
        if substeps > MAX_SUBSTEPS:
            raise ValueError(
                f"substeps must be at most {MAX_SUBSTEPS} (every step integrates that many RK4 steps in "
                f"Python and returns a (substeps, nx) array of disturbances), got {substeps!r}"
            )
        substeps = int(substeps)
        self.model = model
        self.data = model.createData()
        self.dt = float(dt)
        self.time_model = time_model
        self.substeps = substeps
        self.nv = int(model.nv)
        # The RK4 stage configuration and velocity that `pin.aba` reads, overwritten at every stage.
        self._q_stage, self._v_stage = np.zeros(self.nv), np.zeros(self.nv)

    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Nominal continuous-time dynamics `dx/dt = [v, aba(q, v, u)]`."""
        n = self.nv
        return np.concatenate([x[n:], pin.aba(self.model, self.data, x[:n], x[n:], u)])

    def rk4(self, x: np.ndarray, u: np.ndarray, h: float, w: np.ndarray | None = None) -> np.ndarray:
        """One classic RK4 step of `dx/dt = f(x, u) + w` over `h` with `u` and `w` held constant.

        The textbook `x + h/6 (k1 + 2 (k2 + k3) + k4)` with the stage slopes `k_i`. The CasADi twin
        (`etmpc_gym.mpc.symbolic`, the one symbolic RK4 of the NMPC) is the same method grouped as
        `k1 + 2 k2 + 2 k3 + k4`, so both agree to round-off. The arithmetic runs on Python floats in
        plain `for` loops: for a few joints numpy's per-call overhead (about 1 µs an operation here)
        costs more than the arithmetic and than `pin.aba` itself, and in Python 3.11 a loop is cheaper
        than a comprehension or a generator (each builds a function object). Measured on the 2-link
        arm: the four `pin.aba` calls are about 40 % of the step's time; the same step with
        comprehensions took 1.3x as long, with numpy arithmetic on the stage vectors 1.3-2x.
        """
        if w is None:  # the hot path of the discrete plant: no disturbance inside the step
            return self._rk4_nominal(x, u, h)
        n, model, data, aba = self.nv, self.model, self.data, pin.aba
        q_stage, v_stage = self._q_stage, self._v_stage
        values, disturbance = x.tolist(), w.tolist()
        q, v = values[:n], values[n:]
        w_q, w_v = disturbance[:n], disturbance[n:]
        slopes_q: list[list[float]] = []
        slopes_v: list[list[float]] = []
        velocity = v
        acceleration = aba(model, data, x[:n], x[n:], u).tolist()
        for fraction in (0.5, 0.5, 1.0, None):
            k_q, k_v = [0.0] * n, [0.0] * n
            for i in range(n):
                k_q[i] = velocity[i] + w_q[i]
                k_v[i] = acceleration[i] + w_v[i]
            slopes_q.append(k_q)
            slopes_v.append(k_v)
            if fraction is None:
                break
            step = fraction * h
            velocity = [0.0] * n
            for i in range(n):
                q_stage[i] = q[i] + step * k_q[i]
                v_stage[i] = velocity[i] = v[i] + step * k_v[i]
            acceleration = aba(model, data, q_stage, v_stage, u).tolist()
        return np.array(_combine(q, v, h / 6.0, slopes_q, slopes_v))

    def _rk4_nominal(self, x: np.ndarray, u: np.ndarray, h: float) -> np.ndarray:
        """`rk4(x, u, h)` without disturbance: the slopes of `q` are the stage velocities themselves.

        The stage states go straight into two preallocated arrays that `pin.aba` reads (cheaper than a
        new array per stage); only the velocities are kept as floats, for the final combination.
        """
        n, model, data, aba = self.nv, self.model, self.data, pin.aba
        q_stage, v_stage = self._q_stage, self._v_stage
        values = x.tolist()
        q, v = values[:n], values[n:]
        half = 0.5 * h
        a1 = aba(model, data, x[:n], x[n:], u).tolist()
        v2 = [0.0] * n
        for i in range(n):
            q_stage[i] = q[i] + half * v[i]
            v_stage[i] = v2[i] = v[i] + half * a1[i]
        a2 = aba(model, data, q_stage, v_stage, u).tolist()
        v3 = [0.0] * n
        for i in range(n):
            q_stage[i] = q[i] + half * v2[i]
            v_stage[i] = v3[i] = v[i] + half * a2[i]
        a3 = aba(model, data, q_stage, v_stage, u).tolist()
        v4 = [0.0] * n
        for i in range(n):
            q_stage[i] = q[i] + h * v3[i]
            v_stage[i] = v4[i] = v[i] + h * a3[i]
        a4 = aba(model, data, q_stage, v_stage, u).tolist()
        return np.array(_combine(q, v, h / 6.0, (v, v2, v3, v4), (a1, a2, a3, a4)))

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
        reads_state: bool = False,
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
            reads_state: Call the disturbance as `w(t, x, u)` with the state at the start of the control
                step (discrete time) or of the sub-step (continuous time) and the input, instead of `w(t)`.

        Returns:
            The state at `t + dt` and the applied disturbance: shape `(nx,)` in discrete time,
            `(substeps, nx)` (one row per sub-step) in continuous time.
        """
        if self.time_model == "discrete":
            x_next = self._rk4_nominal(x, u, self.dt)
            if disturbance is None:
                return x_next, np.zeros(2 * self.nv)
            w = disturbance(t, x, u) if reads_state else disturbance(t)
            return x_next + w, w
        h = self.dt / self.substeps
        applied = np.zeros((self.substeps, 2 * self.nv))
        for i in range(self.substeps):
            w = None
            if disturbance is not None:
                w = applied[i] = disturbance(t + i * h, x, u) if reads_state else disturbance(t + i * h)
            x = self.rk4(x, u, h, w)
            if path is not None:
                path[i] = x
        return x, applied


def _combine(
    q: list[float],
    v: list[float],
    sixth: float,
    slopes_q: Sequence[list[float]],
    slopes_v: Sequence[list[float]],
) -> list[float]:
    """`[q + h/6 (k1 + 2 (k2 + k3) + k4), v + ...]` of the four stage slopes, `sixth = h / 6`."""
    n = len(q)
    (a, b, c, d), (e, f, g, k) = slopes_q, slopes_v
    out = [0.0] * (2 * n)
    for i in range(n):
        out[i] = q[i] + sixth * (a[i] + 2.0 * (b[i] + c[i]) + d[i])
        out[n + i] = v[i] + sixth * (e[i] + 2.0 * (f[i] + g[i]) + k[i])
    return out
