"""`ManipulatorVectorEnv`: `num_envs` torque environments of one arm, stepped as arrays.

The native vector twin of `etmpc_gym.envs.manipulator.ManipulatorEnv` (whose class docstring is the spec
of every environment of the batch): the same spaces per environment, dynamics, disturbances, reward,
termination and `info` keys, with the plants advanced in one compiled call (`BatchPlant`), the
disturbances drawn in one array operation (`BatchDisturbance`), and the saturation, cost and
measurements done on `(B, ...)` arrays. Autoreset, seeding and `info` follow Gymnasium's vector
conventions (`etmpc_gym.vector.base`); `gym.make_vec(id, num_envs=B, vectorization_mode=
"vector_entry_point")` builds it for the torque ids.

With `num_envs = 1` and the same seed and actions a trajectory equals the single environment's to
round-off (the twin's forward dynamics against `pin.aba`: below 1e-9 over whole episodes, see
`etmpc_gym.vector.plant`). `TorqueBatch` is the batch's physics without the vector API: the trigger
vector environment steps its plants with it.
"""

from __future__ import annotations

import copy
from typing import Any, ClassVar

import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from etmpc_gym.envs.manipulator import ManipulatorEnv
from etmpc_gym.vector.base import BatchedVectorEnv, check_num_envs
from etmpc_gym.vector.disturbances import BatchDisturbance
from etmpc_gym.vector.plant import BatchPlant

__all__ = [
    "ManipulatorVectorEnv",
    "PandaVectorEnv",
    "TorqueBatch",
    "TwoLinkArmVectorEnv",
    "UR5VectorEnv",
]


class TorqueBatch:
    """The physics of `num_envs` copies of a torque environment: states, times, plant, disturbances.

    Args:
        prototype: A `ManipulatorEnv` configured as every environment of the batch (its robot, `dt`, time
            model, disturbance, weights, reset noise and safety envelope are read, never stepped).
        num_envs: The batch size.
        compile: Compile the batched plant step to C (cached); `False`: CasADi's virtual machine.
    """

    def __init__(self, prototype: ManipulatorEnv, num_envs: int, compile: bool = True) -> None:
        env = prototype
        self.prototype = env
        self.num_envs = n = check_num_envs(num_envs)
        self.robot, self.cost, self.dt = env.robot, env.cost, env.dt
        self.nx, self.nv = env.robot.nx, env.robot.nv
        self.continuous = env.time_model == "continuous"
        self.substeps = env.plant.substeps
        limits = {
            "u_min": env.robot.u_min,
            "u_max": env.robot.u_max,
            "x_min": env.x_min,
            "x_max": env.x_max,
            "x_goal": env.cost.x_goal,
            "u_goal": env.cost.u_goal,
            "Q": env.cost.Q,
            "R": env.cost.R,
        }
        self.plant = BatchPlant(
            env.robot.model,
            env.dt,
            self.substeps,
            n,
            continuous=self.continuous,
            compile=compile,
            limits=limits,
        )
        outputs = self.plant.outputs
        self._u_sat = outputs["u_sat"].reshape(n, self.nv)
        dim = self.nv if env.disturbance_target == "velocity" else self.nx
        # Every environment its own copy, as every single environment copies the object it is given.
        self.disturbance = BatchDisturbance([_copy(env.disturbance) for _ in range(n)], dim, self.nx)
        self.reset_noise_scale = env.reset_noise_scale
        self.u_min, self.u_max = env.robot.u_min, env.robot.u_max
        self.x_min, self.x_max = env.x_min, env.x_max
        self.envelope_min, self.envelope_max = env.envelope_min, env.envelope_max
        self.x_goal, self.u_goal = env.cost.x_goal, env.cost.u_goal
        self.state = np.tile(np.asarray(env.robot.x_start, dtype=float), (n, 1))
        self.time = np.zeros(n)

    @property
    def disturbance_bound(self) -> float:
        """The bound on `||w||` of every environment's disturbance."""
        return float(self.prototype.disturbance_bound)

    def reset_rows(self, rng: np.random.Generator, rows: np.ndarray, states: np.ndarray | None) -> np.ndarray:
        """Start episodes in `rows` (at `states`, else the start state plus the reset noise); their distances.

        The draws come in the single environment's order: the reset noise of every row, then each row's
        disturbance reset.
        """
        if states is None:
            x0 = np.tile(np.asarray(self.robot.x_start, dtype=float), (len(rows), 1))
            if self.reset_noise_scale > 0:
                s = self.reset_noise_scale
                x0 += rng.uniform(-s, s, x0.shape)  # one row: the single environment's draw of (nx,)
        else:
            x0 = np.array(states, dtype=float)
        self.state[rows] = x0
        self.time[rows] = 0.0
        for i in rows.tolist():
            self.disturbance.reset(rng, i)
        return self.distance(x0)

    def step_batch(self, rng: np.random.Generator, actions: Any, active: np.ndarray) -> dict[str, Any]:
        """One control period of every active row under the torques `actions` `(B, nu)`, in one call.

        The torques are clipped into U, the stage cost's terms are those of the state before the step
        and the clipped torque, the measurements those of the new state (as `ManipulatorEnv.step`).

        Returns:
            New arrays: `x_next` `(B, nx)` (inactive rows keep their state), `u` (clipped), `clipped`,
            `state_cost`, `control_cost`, `distance`, `violation`, `diverged`, `disturbance` (`(B, nx)`,
            or `(B, substeps, nx)` in continuous time) and in continuous time `path`.

        Raises:
            ValueError: A wrong shape, or a non-finite torque of an active row.
        """
        n, plant = self.num_envs, self.plant
        u = np.asarray(actions, dtype=float)
        if u.shape != (n, self.nv):
            raise ValueError(f"actions must be torques of shape ({n}, {self.nv}), got {np.shape(actions)}")
        finite = np.isfinite(u)
        if not finite.all():
            bad = ~finite.all(axis=1)
            if (bad & active).any():
                raise ValueError(
                    f"actions must be finite; rows {np.flatnonzero(bad & active).tolist()} are not"
                )
            u = np.where(finite, u, 0.0)  # the rows being reset: their actions are ignored
        every = bool(active.all())
        rows = None if every else np.flatnonzero(active)
        plant.x[:] = self.state
        plant.u[:] = u
        result: dict[str, Any] = {}
        if self.continuous:
            h = self.dt / self.substeps
            applied = np.zeros((n, self.substeps, self.nx))
            if not self.disturbance.nominal:
                for i in range(self.substeps):
                    self._sample(rng, self.time + i * h, rows, applied[:, i])
        else:
            applied = np.zeros((n, self.nx))
            if not self.disturbance.nominal:
                self._sample(rng, self.time, rows, applied)
        plant.w[:] = applied
        x_next = plant.step().copy()
        out = plant.outputs
        if self.continuous:
            result["path"] = plant.path.copy()
        distance = out["distance"].copy()
        inside = out["inside"] > 0.5
        violation, diverged = np.zeros(n), np.zeros(n, dtype=bool)
        if not inside.all():
            violation[~inside], diverged[~inside] = self._outside(x_next[~inside], distance[~inside])
        clipped = out["clipped"] > 0.5
        if rows is not None:
            x_next[~active] = self.state[~active]
            self.time = np.where(active, self.time + self.dt, self.time)
            clipped &= active
        else:
            self.time = self.time + self.dt
        self.state = x_next
        result.update(
            x_next=x_next,
            u=self._u_sat.copy(),
            clipped=clipped,
            state_cost=out["cost_x"].copy(),
            control_cost=out["cost_u"].copy(),
            distance=distance,
            violation=violation,
            diverged=diverged,
            disturbance=applied,
        )
        return result

    def _outside(self, x: np.ndarray, distance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance to X and divergence of rows outside X (`ManipulatorEnv._measure`'s second half)."""
        excess = np.maximum(self.x_min - x, 0.0) + np.maximum(x - self.x_max, 0.0)  # NaN: NaN
        finite = np.isfinite(distance)
        violation = np.where(finite, np.sqrt(np.einsum("bi,bi->b", excess, excess)), np.inf)
        in_envelope = ((x >= self.envelope_min) & (x <= self.envelope_max)).all(axis=1)
        return violation, ~finite | ~in_envelope

    def _sample(
        self, rng: np.random.Generator, times: np.ndarray, rows: np.ndarray | None, out: np.ndarray
    ) -> None:
        if rows is None:
            self.disturbance.sample(rng, times, out)
            return
        part = np.zeros((len(rows), self.nx))
        self.disturbance.sample(rng, times[rows], part, rows)
        out[rows] = part

    def distance(self, x: np.ndarray) -> np.ndarray:
        """`||x - x_goal||` per row."""
        d = x - self.x_goal
        return np.sqrt(np.einsum("bi,bi->b", d, d))


class ManipulatorVectorEnv(BatchedVectorEnv):
    """`num_envs` torque environments of one arm (see the module docstring).

    Args:
        num_envs: The batch size `B` (>= 1).
        robot: As `ManipulatorEnv` (a name, URDF path or `Robot`).
        max_episode_steps: The time limit (`None`: none; `gym.make_vec` passes the registration's 200).
        autoreset_mode: `"NextStep"` (default), `"SameStep"` or `"Disabled"` (or the `AutoresetMode`).
        compile: Compile the batched plant (default); `False` for CasADi's virtual machine (no compiler).
        **env_kwargs: Every other argument of `ManipulatorEnv` (`dt`, `time_model`, `disturbance`, ...),
            the same for every environment of the batch. `render_mode` must be `None`.

    Attributes:
        single_observation_space, single_action_space: The spaces of one environment (those of
            `ManipulatorEnv`); `observation_space`, `action_space` are their batches.
        batch: The physics (`TorqueBatch`): `batch.state` `(B, nx)`, `batch.time` `(B,)`.

    Raises:
        ValueError: A bad argument (as `ManipulatorEnv`'s, or `num_envs`, `autoreset_mode`,
            `max_episode_steps`, a `render_mode`).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": [], "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        robot: Any = None,
        *,
        max_episode_steps: int | None = None,
        autoreset_mode: Any = AutoresetMode.NEXT_STEP,
        compile: bool = True,
        **env_kwargs: Any,
    ) -> None:
        if robot is None:
            raise ValueError("pass robot= (a name, URDF path or Robot)")
        if env_kwargs.get("render_mode") is not None:
            raise ValueError("the vector environment does not render: render_mode must be None")
        self.num_envs = check_num_envs(num_envs)
        prototype = ManipulatorEnv(robot, **env_kwargs)
        self.batch = TorqueBatch(prototype, self.num_envs, compile=compile)
        self.robot, self.dt, self.cost = prototype.robot, prototype.dt, prototype.cost
        self.render_mode = None
        self.single_observation_space = prototype.observation_space
        self.single_action_space = prototype.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._nx = self.robot.nx
        self._observations = np.zeros((self.num_envs, self._nx))
        self._init_episodes(max_episode_steps, autoreset_mode)

    @property
    def disturbance_bound(self) -> float:
        """The bound on `||w||` of every environment."""
        return self.batch.disturbance_bound

    @property
    def state(self) -> np.ndarray:
        """A copy of the states `(B, nx)`."""
        return self.batch.state.copy()

    def _reset_rows(self, rows: np.ndarray, states: np.ndarray | None) -> tuple[np.ndarray, dict[str, Any]]:
        distance = self.batch.reset_rows(self.np_random, rows, states)
        return self.batch.state[rows].copy(), {"distance": distance}

    def _step_rows(
        self, actions: Any, active: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        batch = self.batch
        r = batch.step_batch(self.np_random, actions, active)
        state_cost, control_cost, dt = r["state_cost"], r["control_cost"], self.dt
        info = {
            "distance": r["distance"],
            "constraint_violation": r["violation"],
            "diverged": r["diverged"],
            "time": batch.time.copy(),
            "disturbance": r["disturbance"],
            "action_clipped": r["clipped"],
            "reward_state": -state_cost * dt,
            "reward_control": -control_cost * dt,
        }
        x_next, diverged = r["x_next"], r["diverged"]
        return x_next, -(state_cost + control_cost) * dt, diverged, info


class TwoLinkArmVectorEnv(ManipulatorVectorEnv):
    """The vector twin of `etmpc_gym/TwoLinkArm-v0` (robot `"two_link"`)."""

    def __init__(self, num_envs: int = 1, **kwargs: Any) -> None:
        super().__init__(num_envs, "two_link", **kwargs)


class UR5VectorEnv(ManipulatorVectorEnv):
    """The vector twin of `etmpc_gym/UR5-v0` (robot `"ur5"`)."""

    def __init__(self, num_envs: int = 1, **kwargs: Any) -> None:
        super().__init__(num_envs, "ur5", **kwargs)


class PandaVectorEnv(ManipulatorVectorEnv):
    """The vector twin of `etmpc_gym/Panda-v0` (robot `"panda"`)."""

    def __init__(self, num_envs: int = 1, **kwargs: Any) -> None:
        super().__init__(num_envs, "panda", **kwargs)


def _copy(disturbance: Any) -> Any:
    """A private copy (as `ManipulatorEnv` makes one); an object that cannot be copied is shared."""
    try:
        return copy.deepcopy(disturbance)
    except Exception:  # whatever the object's own __deepcopy__ raises
        return disturbance
