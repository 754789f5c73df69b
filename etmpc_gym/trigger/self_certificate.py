"""How long a self-triggered hold may run: the tube of an open-loop hold and the certificates built on it.

At a decision of a `SelfTriggerEnv` the plan `u*_0..u*_{N-1}` and its nominal prediction `xhat_0 = x, ...,
xhat_N` are known. Held open loop, the plant is `x_{j+1} = F(x_j, u*_j) + E w_j` with `||w_j|| <= gamma`,
so the deviation `delta_j = x_j - xhat_j` obeys `delta_0 = 0`, `delta_{j+1} = F(xhat_j + delta_j, u*_j) -
F(xhat_j, u*_j) + E w_j`. `HoldTube` bounds it per coordinate, in one of two ways (`growth`):

- `"global"`: with the design's Lipschitz constant `L = L_fd` over `X x U`, `||delta_j|| <= gamma (L^j -
  1)/(L - 1) = r_j` (the radii of the Lipschitz tightening, before their cap), the same bound on every
  coordinate. A bound, as far as the sampled `L_fd` is one; on the arms `L_fd` (about 24 on the 2-link
  arm at `dt = 0.05`) makes it useless beyond two steps.
- `"plan"` (default): the linearisation along the plan, `A_j = dF/dx (xhat_j, u*_j)`, gives
  `delta_j = sum_{i<j} Phi(j, i+1) E w_i` to first order (`Phi(j, i) = A_{j-1} ... A_i`), hence
  `|delta_j[c]| <= gamma sum_{i<j} ||(Phi(j, i+1) E)[c, :]||` for every coordinate `c` and
  `||delta_j|| <= gamma sum_{i<j} ||Phi(j, i+1) E||_2`: exact for the linearised error (every `w_i` at the
  bound in the worst direction attains each term), times the safety factor `tube_factor` (default 1.5)
  for what the linearisation neglects (the curvature of `F` over the tube, second order in `gamma`). An
  estimate, not a bound; the tests compare it with sampled and adversarial disturbances.

`HoldCertificate` turns the tube into the largest hold `k <= K` for which, for every disturbance the tube
covers: (X) `xhat_j +- b_j` lies in `X` for `j = 1..k`; (U) the held inputs `u*_0..u*_{k-1}` lie in `U`;
(F) the candidate after `k` steps (the rest of the plan from `x_k`, then `k` steps of `h`) is feasible:
its states `xhat_l + Phi(l, k) delta_k`, `l = k..N`, lie in the OCP's tightened boxes `X_{l-k}`, and its
state at the plan's end lies in `Phi`, where `h` keeps it in `Phi` and steps into `X_f`; (C) the cost
decreases as the paper's theorem demands,

    Jbar_k <= max(J* - sigma sum_{i<k} Lmin_i, level),

with `J* = J_0(xhat_0)` the plan's cost, `Lmin_i = max(L(xhat_i, u*_i) - ||2 Q (xhat_i - x_g)|| e_i, 0)`
a lower bound of the stage cost the plant will pay (`e_i` the tube's Euclidean radius), and `Jbar_k` an
upper bound of the candidate's cost: for `rule="tube"`, `J_k(xhat_k) + L_Z(k, e_k) e_k` (the plan's tail
cost plus its bound `PlanBounds.tail_cost_change`; the `k` steps of `h` cost no more than the terminal
cost they replace, by the decrease `V(F(x, h(x))) <= V(x) - L(x, h(x))` on `Phi`), and for
`rule="cost"`, the nominal candidate from `xhat_k` simulated with the compiled candidate check
(`CandidateCheck`: the rest of the plan, then `h`, costed exactly) plus the same worst case
`L_Z(k, e_k) e_k`, against `J* - sigma sum_{i<k} L(xhat_i, u*_i)` (the nominal stage costs: an a-priori
counterpart of the event-triggered cost check). `k = 1` is always allowed: it is periodic NMPC, whose
guarantee is the robust design's.

With a `ball` (`HoldCertificate(..., ball=B, spread=s)`) (C) may also be met by the tube itself: with
`rho = B kappa_T gamma` (`B` one-step tube radii) and `d_j = ||xhat_j - x_g||`, the hold may last `k`
steps when `e_j <= max(rho - d_j, s (d_j - rho))` for every `j <= k`: near the goal the worst case stays
in the ball of radius `rho` about it (practical stability to that ball instead of a cost level), and far
from it the tube may reach a share `s` of the nominal distance beyond the ball. (X), (U) and (F) are
checked as before. `paper_rule_hold` is the self-triggered reading of (24a)/(24b): the rules
evaluated on the prediction, with the tube's radius in place of the measured error.

While tracking (`task="track"`, the OCP built with `track_terminal="moving"`: the terminal ingredients of
`etmpc_gym.mpc.tracking`) every goal-dependent quantity is read at its own index, `s` the decision's: the
stage `j` about the reference `x_r(s+j)`, `u_r(s+j)`, the plan's end against `P_{s+N}` about the centre
`c_{s+N}` and `Phi_{s+N}` in (F), which also needs the moving sets of `s+N..s+N+k` to exist. The local
controllers after the plan are `kappa_{s+N+j}`; their decrease is about the centres, so for `rule="tube"`
the candidate's bound adds the largest gap of the stage costs about the reference and about the centres
over `Phi` (`sum_{j<k} delta_{s+N+j}`), and for `rule="cost"` the nominal candidate (the plan's tail,
then the local controllers from `xhat_N`) is simulated here and checked and costed against the next OCP,
that of index `s + k` (`docs/theory.md`, Section 12). X, U and the tube are unchanged.
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["CANDIDATES", "GROWTHS", "HoldCertificate", "HoldTube", "paper_rule_hold"]

#: The candidate after a hold: the rest of the plan with the plan's feedback, or open loop.
CANDIDATES = ("feedback", "open_loop")

#: How the tube grows: along the plan's linearisation (`"plan"`) or with the global Lipschitz constant.
GROWTHS = ("plan", "global")
#: Slack of the input and state boxes for the solver's own tolerance.
_TOL = 1e-7


def _row_norms(a: np.ndarray) -> np.ndarray:
    """The Euclidean norms of the rows of `a` over its last axis."""
    return np.sqrt(np.square(a).sum(axis=-1))


class HoldTube:
    """The per-coordinate bound `b_j` of `x_j - xhat_j` over an open-loop hold (module docstring).

    Args:
        mpc: The NMPC (`F`, its constants, the disturbance target).
        gamma: The bound of `||w||` per step.
        growth: One of `GROWTHS`.
        tube_factor: Safety factor on the linearised tube (`growth="plan"`), >= 1.
    """

    def __init__(self, mpc: Any, gamma: float, growth: str = "plan", tube_factor: float = 1.5) -> None:
        if growth not in GROWTHS:
            raise ValueError(f"growth must be one of {GROWTHS}, got {growth!r}")
        if not (isinstance(tube_factor, int | float) and math.isfinite(tube_factor) and tube_factor >= 1):
            raise ValueError(f"tube_factor must be a finite number >= 1, got {tube_factor!r}")
        s = mpc.settings
        if s.time_model != "discrete":
            raise ValueError("self-triggered certificates are for time_model='discrete'")
        self.growth, self.tube_factor, self.gamma = growth, float(tube_factor), float(gamma)
        self.horizon = n = s.horizon
        nx, nv = mpc.robot.nx, mpc.robot.nv
        self.nx = nx
        disturbed = np.arange(nx) if s.disturbance_target == "state" else np.arange(nx - nv, nx)
        self.E = np.zeros((nx, len(disturbed)))
        self.E[disturbed, np.arange(len(disturbed))] = 1.0
        self.L = float(mpc.constants.L_fd)
        if growth == "plan":
            x, u = ca.SX.sym("x", nx), ca.SX.sym("u", mpc.robot.nu)
            step = mpc.F.expand() if nx <= 8 else mpc.F
            x_s = ca.MX.sym("x", nx) if nx > 8 else x
            u_s = ca.MX.sym("u", mpc.robot.nu) if nx > 8 else u
            x_next = step(x_s, u_s)
            jac = ca.Function("hold_jac", [x_s, u_s], [ca.jacobian(x_next, x_s), ca.jacobian(x_next, u_s)])
            self._jac = jac.map(n, "serial")
        self._last_jacobians: tuple[np.ndarray, np.ndarray] | None = None

    def jacobians(self, xhat: np.ndarray, u: np.ndarray) -> np.ndarray:
        """`A_j = dF/dx (xhat_j, u*_j)`, `(N, nx, nx)` (and `B_j` into `input_jacobians`)."""
        n, nx = self.horizon, self.nx
        a, b = self._jac(xhat[:n].T, u.T)  # (nx, N nx) and (nx, N nu), block j is A_j, B_j
        A = np.asarray(a).reshape(nx, n, nx).transpose(1, 0, 2)
        B = np.asarray(b).reshape(nx, n, -1).transpose(1, 0, 2)
        self._last_jacobians = (A, B)
        return A

    def closed_loop_spread(self, gains: np.ndarray, k_max: int) -> tuple[np.ndarray, np.ndarray]:
        """The deviation of the feedback candidate: the disturbances before `k`, then `A_l + B_l K_l`.

        After `bounds` (it reuses its Jacobians). `spread[k, l]` bounds per coordinate the deviation at
        plan index `l >= k` of the candidate `u*_l + K_l (x_l - xhat_l)` from `x_k`, and `du[k, l]`
        per input the feedback `K_l (x_l - xhat_l)` (`l < N`), for `k = 1..k_max`.
        """
        A, B = self._last_jacobians
        n, nx, nu = self.horizon, self.nx, B.shape[2]
        nw = self.E.shape[1]
        factor = self.tube_factor * self.gamma
        spread = np.zeros((n + 1, n + 1, nx))
        du = np.zeros((n + 1, n + 1, nu))
        # start[k, i] = Phi(k, i+1) E for i < k (zero beyond): the deviation at k from the w_i before it
        start = np.zeros((k_max + 1, n, nx, nw))
        M = np.zeros((0, nx, nw))
        for k in range(1, k_max + 1):
            M = np.concatenate([A[k - 1] @ M, self.E[None]], axis=0)
            start[k, :k] = M
        # D[k] follows the candidate from k on, every hold length k <= l at once
        D = np.zeros_like(start)
        for l_ in range(1, n + 1):
            if l_ <= k_max:
                D[l_] = start[l_]
                spread[l_, l_] = factor * _row_norms(D[l_]).sum(axis=0)
            if l_ == n:
                break
            active = slice(1, min(l_, k_max) + 1)
            KD = gains[l_] @ D[active]
            du[active, l_] = factor * _row_norms(KD).sum(axis=1)
            D[active] = A[l_] @ D[active] + B[l_] @ KD
            spread[active, l_ + 1] = factor * _row_norms(D[active]).sum(axis=1)
        return spread, du

    def bounds(self, xhat: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The tube of a hold of the whole plan.

        Returns:
            `b` `(N + 1, nx)`: the per-coordinate bound of `|x_j - xhat_j|`; `e` `(N + 1,)`: the Euclidean
            bound of `||x_j - xhat_j||`; `spread` `(N + 1, N + 1, nx)`: `spread[k, l]` bounds, per coordinate,
            the part of `delta_l` that the disturbances before step `k` cause, propagated without further
            disturbance (the candidate's deviation at `l` when the hold ends at `k`; for `l >= k`).
        """
        n, nx, g = self.horizon, self.nx, self.gamma
        if self.growth == "global":
            L = self.L
            r = np.array([g * j if L == 1 else g * (L**j - 1) / (L - 1) for j in range(n + 1)])
            spread = np.zeros((n + 1, n + 1, nx))
            for k in range(n + 1):
                for l_ in range(k, n + 1):
                    spread[k, l_] = r[k] * L ** (l_ - k)
            return np.outer(r, np.ones(nx)), r, spread
        A = self.jacobians(xhat, u)
        # M[i] = Phi(j, i + 1) E for the current j; each row's norm bounds that coordinate's share of w_i.
        row = np.zeros((n + 1, n + 1, nx))  # row[j, i, c] = ||(Phi(j, i+1) E)[c, :]||, i < j
        full = np.zeros((n + 1, n + 1))  # full[j, i] = ||Phi(j, i+1) E||_2
        M = np.zeros((0, nx, self.E.shape[1]))
        blocks = []
        for j in range(1, n + 1):
            M = np.concatenate([A[j - 1] @ M, self.E[None]], axis=0)
            row[j, :j] = _row_norms(M)
            blocks.append(M)
        stacked = np.concatenate(blocks)  # the spectral norms of every block in one batched call
        norms = np.linalg.norm(stacked, ord=2, axis=(1, 2))
        offset = 0
        for j in range(1, n + 1):
            full[j, :j] = norms[offset : offset + j]
            offset += j
        factor = self.tube_factor * g
        b = factor * row.sum(axis=1)
        e = factor * full.sum(axis=1)
        # the disturbances before k, seen at l: sum over i < k of row[l, i]
        cumulative = np.cumsum(row, axis=1)  # cumulative[l, i] = sum_{i' <= i} row[l, i']
        spread = np.zeros((n + 1, n + 1, nx))
        for k in range(1, n + 1):
            spread[k, k:] = factor * cumulative[k:, k - 1]
        return b, e, spread


class HoldCertificate:
    """The largest certified hold of a `SelfTriggerEnv`'s current plan (module docstring).

    Args:
        env: The self-triggered environment (or a wrapper of one).
        rule: `"tube"` (the candidate's cost bounded through the plan's tail cost) or `"cost"` (the
            nominal candidate simulated, plus the tube's worst case).
        sigma: The share of the stage costs the cost must decrease by (> 0).
        level: The cost level below which the decrease is not demanded (>= 0; practical stability).
        growth: One of `GROWTHS`.
        tube_factor: Safety factor of the plan's tube (>= 1).
        candidate: The candidate after the hold: `"feedback"` (the rest of the plan with the plan's LQR
            feedback on the measured deviation, `growth="plan"` only) or `"open_loop"` (the paper's: the
            rest of the plan open loop). See the module docstring.
        ball: `None`, or the radius of the ball about the goal, in one-step tube radii `kappa_T gamma`,
            in which the tube may stay instead of the cost decreasing (module docstring; > 0).
        spread: With a ball, the share of the nominal distance beyond the ball that the tube may reach
            far from the goal (>= 0; 0: holds beyond the ball only where the decrease certifies them).
    """

    def __init__(
        self,
        env: Any,
        rule: str = "tube",
        sigma: float = 0.5,
        level: float = 0.0,
        growth: str = "plan",
        tube_factor: float = 1.5,
        candidate: str = "feedback",
        ball: float | None = None,
        spread: float = 0.0,
    ) -> None:
        from etmpc_gym.trigger.self_env import SelfTriggerEnv

        base = env.unwrapped
        if not isinstance(base, SelfTriggerEnv):
            raise TypeError(f"HoldCertificate needs a SelfTriggerEnv, got {type(base).__name__}")
        if rule not in ("tube", "cost"):
            raise ValueError(f"rule must be 'tube' or 'cost', got {rule!r}")
        if candidate not in CANDIDATES:
            raise ValueError(f"candidate must be one of {CANDIDATES}, got {candidate!r}")
        if candidate == "feedback" and growth != "plan":
            raise ValueError("candidate='feedback' propagates along the plan's linearisation: growth='plan'")
        self.candidate_law = candidate
        if ball is not None and not (isinstance(ball, int | float) and math.isfinite(ball) and ball > 0):
            raise ValueError(f"ball must be None or a finite number > 0, got {ball!r}")
        if not (isinstance(spread, int | float) and math.isfinite(spread) and spread >= 0):
            raise ValueError(f"spread must be a finite number >= 0, got {spread!r}")
        self.ball = None if ball is None else float(ball)
        self.spread = float(spread)
        if not (isinstance(sigma, int | float) and math.isfinite(sigma) and sigma > 0):
            raise ValueError(f"sigma must be finite and > 0, got {sigma!r}")
        if not (isinstance(level, int | float) and math.isfinite(level) and level >= 0):
            raise ValueError(f"level must be finite and >= 0, got {level!r}")
        if base.trigger.analyzer is None:
            raise ValueError(
                "the certificate reads the plan's bounds: make the environment with rule_constants='plan' "
                "and observe_rules=True (the defaults)"
            )
        reach = getattr(base.trigger, "reach_env", None)
        #: Whether the task tracks a moving reference (the terminal ingredients then move with it).
        self.tracking = reach is not None and reach.task_mode == "track"
        if self.tracking and getattr(base.trigger, "track_terminal", None) != "moving":
            raise ValueError(
                "while tracking the hold certificates need the terminal set that moves with the reference: "
                "make the environment with track_terminal='moving' (the default keeps the terminal cost "
                f"only), got track_terminal={getattr(base.trigger, 'track_terminal', None)!r}"
            )
        self.env, self.rule, self.sigma, self.level = base, rule, float(sigma), float(level)
        mpc = base.mpc
        self.tube = HoldTube(mpc, base.torque_env.disturbance_bound, growth, tube_factor)
        robot = base.torque_env.robot
        self.x_min, self.x_max = np.asarray(robot.x_min, float), np.asarray(robot.x_max, float)
        self.u_min, self.u_max = np.asarray(robot.u_min, float), np.asarray(robot.u_max, float)
        self.candidate = None
        if rule == "cost" and not self.tracking:  # tracking: the nominal candidate in `_tracking_candidate`
            from etmpc_gym.trigger.cost_check import CandidateCheck
            from etmpc_gym.trigger.hold import HoldPolicy

            self.candidate = CandidateCheck(mpc, compile=mpc.settings.compile)
            self._holding = HoldPolicy(mpc, robot, base.torque_env.dt, "open_loop")
        #: The last evaluation's parts (for tests and plots): `k_X`, `k_U`, `k_F`, `k_C`, the tube (`b`,
        #: `e`), the plan's cost `J` as the certificate computes it and, tracking with `rule="cost"`, the
        #: nominal candidates' costs (`candidate_cost[k]`, `inf` where infeasible).
        self.last: dict[str, Any] = {}

    def hold(self, max_hold: int | None = None) -> int:
        """The largest certified `k` in `1..max_hold` (default the environment's `K`) for the current plan."""
        env = self.env
        K = env.max_hold if max_hold is None else int(max_hold)
        if not env.decision_valid:
            self.last = {"k": 1, "reason": "no fresh plan"}
            return 1
        mpc, n = env.mpc, env.horizon
        xhat, u = env.plan_states, env.plan_inputs
        b, e, spread = self.tube.bounds(xhat, u)
        # (X): the state in X over the hold, j = 1..k
        margin = np.minimum(xhat - self.x_min, self.x_max - xhat)  # (N + 1, nx)
        x_ok = np.all(b <= margin + _TOL, axis=1)
        # (U): the open-loop inputs in U
        u_ok = np.all((u >= self.u_min - _TOL) & (u <= self.u_max + _TOL), axis=1)
        lower, upper = mpc.state_bounds()
        Q = mpc.cost.Q
        track = self._moving_reference(K) if self.tracking else None
        if track is None:
            terminal = mpc.terminal
            goal, u_goal = mpc.cost.x_goal, mpc.cost.u_goal
            weight, centre, alpha = terminal.P, goal, terminal.alpha
        else:  # the reference at each plan step; the moving set at the plan's end (module docstring)
            goal, u_goal = track["x_ref"][: n + 1], track["u_ref"][:n]
            weight, centre, alpha = track["P"][0], track["centre"][0], track["alpha"]
        dx, du = xhat - goal, u - u_goal
        stage = np.einsum("ja,ab,jb->j", dx[:n], Q, dx[:n]) + np.einsum("ja,ab,jb->j", du, mpc.cost.R, du)
        end = xhat[n] - centre
        v_end = float(end @ weight @ end)
        tail = np.concatenate([np.cumsum(stage[::-1])[::-1], [0.0]]) + v_end  # J_k(xhat_k), k = 0..N
        grad = 2 * np.linalg.norm(dx[:n] @ Q, axis=1)
        lower_cost = np.maximum(stage - grad * e[:n], 0.0)
        bounds = env.plan_bounds
        feedback = self.candidate_law == "feedback"
        if feedback:
            plan = env.trigger.plan
            bounds = env.trigger.analyzer.analyse(plan.x, plan.u, feedback=True)
            spread, du = self.tube.closed_loop_spread(bounds.gains, K)
        sqrt_p = math.sqrt(float(np.max(np.linalg.eigvalsh(weight))))
        k_x = k_u = k_f = k_c = 0
        best = 1
        ball_ok = self._ball_ok(xhat, goal, e)
        nominal = None
        if track is not None and self.rule == "cost":
            nominal = self._tracking_candidate(xhat, u, stage, track, K)
        for k in range(1, K + 1):
            if not (x_ok[k] and u_ok[k - 1]):
                break
            k_x = k_u = k
            # (F): the candidate in the tightened boxes X_{l-k} and in Phi at the plan's end
            dev = spread[k, k:]  # (N + 1 - k, nx), l = k..N
            box_ok = np.all(xhat[k:] - dev >= lower[: n + 1 - k] - _TOL) and np.all(
                xhat[k:] + dev <= upper[: n + 1 - k] + _TOL
            )
            in_phi = math.sqrt(max(v_end, 0.0)) + sqrt_p * float(np.linalg.norm(dev[-1])) <= math.sqrt(alpha)
            if feedback:  # the candidate's feedback inputs stay in U
                room = np.minimum(u[k:] - self.u_min, self.u_max - u[k:])
                box_ok = box_ok and bool(np.all(du[k, k:n] <= room + _TOL))
            if track is not None:  # the moving sets the candidate passes through exist
                in_phi = in_phi and bool(np.all(track["certified"][: k + 1]))
            if not (box_ok and in_phi):
                continue
            k_f = max(k_f, k)
            worst = bounds.tail_cost_change(k, float(e[k]))
            if self.rule == "tube":
                bound = tail[k] + worst
                if track is not None:  # the local controllers' steps about the reference, not the centres
                    bound += float(track["offset"][:k].sum())
                allowed = max(tail[0] - self.sigma * float(lower_cost[:k].sum()), self.level)
            else:
                if nominal is not None:
                    feasible, cost = nominal[0][k], float(nominal[1][k])
                else:
                    gains = bounds.gains if feedback else np.zeros((n, *mpc.terminal.K.shape))
                    plan = (u, xhat, gains)
                    inputs = self._holding.candidate(plan, k, goal, u_goal)
                    feasible, cost = self.candidate.decide(xhat[k], *inputs)
                if feasible < 0.5:
                    continue
                bound = cost + worst
                allowed = max(tail[0] - self.sigma * float(stage[:k].sum()), self.level)
            if bound <= allowed or ball_ok[k]:
                k_c = max(k_c, k)
                best = k
        self.last = {"k": best, "k_X": k_x, "k_U": k_u, "k_F": k_f, "k_C": k_c, "b": b, "e": e, "J": tail[0]}
        if nominal is not None:
            self.last["candidate_cost"] = nominal[1]
        return best

    def _moving_reference(self, K: int) -> dict[str, Any]:
        """Tracking: the reference over the plan and `K` steps beyond it, and the moving sets there.

        Returns:
            `x_ref (N + K + 1, nx)`, `u_ref (N + K, nu)` (the task's reference from the decision's time),
            and for `j = 0..K` at the index `s + N + j` (`s` the decision's index): `P`, `centre`,
            `gain`, `input` (the local controller `v + K (x - c)`), `certified`; `offset` (`j < K`): the
            largest `L - L^c` over `Phi` under the local controller (module docstring); `alpha`,
            `alpha_v`.
        """
        reach, moving, n = self.env.trigger.reach_env, self.env.trigger.moving_terminal, self.env.horizon
        s = round(reach.time / reach.dt)
        x_ref, u_ref = reach.task.window(reach.robot, reach.time, n + K, reach.dt)
        parts = [moving.at(s + n + j) for j in range(K + 1)]
        P = np.array([p.P for p in parts])
        centre = np.array([p.x_goal for p in parts])
        gain = np.array([p.K for p in parts])
        inputs = np.array([p.u_goal for p in parts])
        certified = np.array([moving.certified(s + n + j) for j in range(K + 1)])
        Q, R = self.env.mpc.cost.Q, self.env.mpc.cost.R
        root = math.sqrt(moving.alpha)
        offset = np.empty(K)
        for j in range(K):
            dc, dv = centre[j] - x_ref[n + j], inputs[j] - u_ref[n + j]
            g = Q @ dc + gain[j].T @ R @ dv
            spread = math.sqrt(max(float(g @ np.linalg.solve(P[j], g)), 0.0))  # ||P^-1/2 g||
            offset[j] = 2 * root * spread + float(dc @ Q @ dc + dv @ R @ dv)
        return {
            "x_ref": x_ref,
            "u_ref": u_ref,
            "P": P,
            "centre": centre,
            "gain": gain,
            "input": inputs,
            "certified": certified,
            "offset": offset,
            "alpha": float(moving.alpha),
            "alpha_v": float(moving.alpha_v),
        }

    def _tracking_candidate(
        self, xhat: np.ndarray, u: np.ndarray, stage: np.ndarray, track: dict[str, Any], K: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Tracking, `rule="cost"`: the nominal candidate of every hold `k = 1..K`, checked and costed.

        From `xhat_k` the candidate's nominal states are the plan's own `xhat_k..xhat_N` (the plan's
        feedback acts on a zero deviation), then `k` steps of the moving local controllers from
        `xhat_N`: the first `k` steps of one simulation, shared by every `k`. It is checked against the
        next OCP (at index `s + k`): its states in the tightened boxes, its inputs in the OCP's input
        boxes, its end in the terminal set of index `s + k + N` where that one exists, and costed about the
        reference of that OCP, with the terminal weight of index `s + k + N`.

        Returns:
            `feasible (K + 1,)` (1.0 or 0.0) and `cost (K + 1,)`, indexed by `k` (entry 0 unused).
        """
        from etmpc_gym.trigger.cost_check import BOX_TOL, TERMINAL_RTOL

        mpc, n = self.env.mpc, self.env.horizon
        Q, R = mpc.cost.Q, mpc.cost.R
        x_lower, x_upper = mpc.state_bounds()
        u_lower, u_upper = mpc.input_bounds()
        z = [np.asarray(xhat[n], dtype=float)]
        v = []
        for j in range(K):
            v.append(track["input"][j] + track["gain"][j] @ (z[j] - track["centre"][j]))
            z.append(np.asarray(mpc.F(z[j], v[j]), dtype=float).ravel())
        z, v = np.array(z), np.array(v)
        dz, dv = z[:K] - track["x_ref"][n : n + K], v - track["u_ref"][n : n + K]
        extension = np.einsum("ja,ab,jb->j", dz, Q, dz) + np.einsum("ja,ab,jb->j", dv, R, dv)
        feasible, cost = np.zeros(K + 1), np.full(K + 1, np.inf)
        for k in range(1, K + 1):
            states = np.concatenate([xhat[k:], z[1 : k + 1]])  # candidate steps 0..N
            inputs = np.concatenate([u[k:], v[:k]])  # candidate steps 0..N-1
            if not np.all(np.isfinite(states)):
                continue
            ok = np.all(states >= x_lower - BOX_TOL) and np.all(states <= x_upper + BOX_TOL)
            ok = ok and np.all(inputs >= u_lower - BOX_TOL) and np.all(inputs <= u_upper + BOX_TOL)
            d_end = z[k] - track["centre"][k]
            v_end = float(d_end @ track["P"][k] @ d_end)
            if track["certified"][k]:
                ok = ok and v_end <= track["alpha_v"] * (1 + TERMINAL_RTOL)
            feasible[k] = 1.0 if ok else 0.0
            cost[k] = float(stage[k:].sum() + extension[:k].sum()) + v_end
        return feasible, cost

    def _ball_ok(self, xhat: np.ndarray, goal: np.ndarray, e: np.ndarray) -> np.ndarray:
        """`ok[k]`: the tube stays in the ball for every `j <= k` (`ok[0]` unused; all `False` without)."""
        ok = np.zeros(len(e), dtype=bool)
        if self.ball is None:
            return ok
        radius = self.ball * self.tube.tube_factor * self.tube.gamma
        distance = np.linalg.norm(xhat - goal, axis=1)
        # far from the goal at the decision the tube may reach a share of the nominal distance
        beyond = self.spread * distance if distance[0] > radius else np.full_like(distance, -np.inf)
        inside = e <= np.maximum(radius - distance, beyond)
        ok[1:] = np.cumprod(inside[1:]).astype(bool)
        return ok


def paper_rule_hold(env: Any, sigma: float, tube: HoldTube, max_hold: int | None = None) -> int:
    """The self-triggered reading of (24a)/(24b): the longest hold both rules allow on the prediction.

    After `m` held steps the event-triggered agent holds once more iff `ratio_24a(m) <= sigma` and
    `ratio_24b(m) <= sigma`, with the measured error. Here the error is the tube's Euclidean radius `e_m`
    and the states are the prediction `xhat_1..xhat_m` (as `RuleMonitor.after_step` sums them): `k = 1 +`
    the largest `m < K` such that both hold for every `m' <= m`.
    """
    from etmpc_gym.trigger.rules import ratio

    base = env.unwrapped
    K = base.max_hold if max_hold is None else int(max_hold)
    if not base.decision_valid:
        return 1
    bounds = base.plan_bounds
    c = base.mpc.constants
    xhat, u = base.plan_states, base.plan_inputs
    _, e, _ = tube.bounds(xhat, u)
    goal = base.mpc.cost.x_goal
    reach = getattr(base.trigger, "reach_env", None)
    if reach is not None and reach.task_mode == "track":  # each state against the reference at its time
        goal = reach.task.window(reach.robot, reach.time, base.horizon, reach.dt)[0]
    terms = np.linalg.norm(xhat - goal, axis=1) ** c.omega
    total, previous, k = 0.0, 0.0, 1
    for m in range(1, K):
        total += float(terms[m])
        lhs = bounds.tail_cost_change(m, float(e[m]))
        ratio_a = ratio(lhs, c.alpha_cost * total)
        ratio_b = 0.0 if m == 1 else ratio(lhs - previous, c.alpha_cost * float(terms[1]))
        previous = lhs
        if ratio_a > sigma or ratio_b > sigma:
            break
        k = m + 1
    return k
