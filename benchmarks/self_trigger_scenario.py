"""What every agent of the self-trigger benchmark runs on: the scenario, its agents and one episode of each.

`Scenario` is a benchmark's shared setting: robot, task (`TASKS`), episode length, disturbance and its
bound, the NMPC's horizon and robust design (`TIGHTENING` by default). `build` turns an agent spec (the
project's specs, or `ball:RADIUS[,SPREAD]`, short for `self:ball,RADIUS[,SPREAD]`) into its environment
and agent: self-triggered agents (`every:K`, `self:...`, `ball:...`, and learned models trained on a
self-triggered id) get the scenario's self-triggered environment, every other agent its recompute-or-hold
one. `run_self` and `run_event` run one episode of either kind and return the same record: the distances
to the goal and the stage cost per plant step, the solves, measurements and violations, the holds and the
wall time. `benchmarks.self_trigger` compares these records against those of `BASELINE`.
"""

from __future__ import annotations

import dataclasses
import json
import time
import warnings
from typing import Any

import gymnasium as gym
import numpy as np

import etmpc_gym  # noqa: F401  (registers the environments)
from agents.evaluation import run_episode
from agents.specs import make_agent, parse_agent_spec
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings

__all__ = [
    "BALL",
    "BASELINE",
    "TASKS",
    "TIGHTENING",
    "Scenario",
    "build",
    "canonical",
    "check_agent",
    "run_event",
    "run_self",
]

#: The tasks: the robot's own start and goal (`fixed`), a start and a goal drawn per seed (`reach`), or a
#: reference drawn per seed to track (`track`, with the terminal set that moves with it for every agent).
TASKS = ("fixed", "reach", "track")
#: The ball self-trigger's short spec prefix: `ball:RADIUS[,SPREAD]` is `self:ball,RADIUS[,SPREAD]`.
BALL = "ball"
#: Periodic NMPC, which measures and solves every step: every ratio of the benchmark is against it.
BASELINE = "every:1"
#: The robust design every run uses: the feedback tube, robust at the uniform bound 0.01.
TIGHTENING = "feedback"


@dataclasses.dataclass(frozen=True)
class Scenario:
    """What every agent of a benchmark runs on.

    Attributes:
        robot: Robot name or URDF path.
        task: One of `TASKS`.
        steps: Plant steps per episode.
        bound: The uniform disturbance's bound.
        horizon: The NMPC's horizon `N`.
        tightening: The robust design (`MPCSettings.tightening`).
        disturbance: The disturbance's name (the torque environment's `disturbance`).
        goal_box: Reaching only: the half-width (rad) of the workspace box about the robot's own goal and
            of the box each goal is drawn from about the last (`TaskSampler`'s `spread` and `reach`;
            `None`: their defaults, 0.8). `etmpc-bench-v2` reaches on UR5 within 0.25, where its feedback
            tube designs.
    """

    robot: str
    task: str = "fixed"
    steps: int = 200
    bound: float = 0.01
    horizon: int = 20
    tightening: str = TIGHTENING
    disturbance: str = "uniform"
    goal_box: float | None = None

    def __post_init__(self) -> None:
        if self.task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {self.task!r}")
        if self.goal_box is not None:
            if self.task != "reach":
                raise ValueError(f"goal_box applies to task='reach' only, got task={self.task!r}")
            if not (isinstance(self.goal_box, int | float) and 0 < self.goal_box < float("inf")):
                raise ValueError(f"goal_box must be None or a finite number > 0, got {self.goal_box!r}")

    def key(self) -> dict[str, Any]:
        """The fields that determine the episodes (`goal_box` only when given: earlier cells keep theirs)."""
        fields = dataclasses.asdict(self)
        if fields["goal_box"] is None:
            del fields["goal_box"]
        return fields

    def env_kwargs(self) -> dict[str, Any]:
        """The environment arguments every agent shares."""
        kwargs = {
            "robot": self.robot,
            "disturbance": self.disturbance,
            "disturbance_bound": self.bound,
            "mpc_settings": MPCSettings(horizon=self.horizon, tightening=self.tightening),
        }
        if self.task != "fixed":
            kwargs["task"] = self.task
        if self.task == "track":  # one OCP for every agent: the event-triggered ones too
            kwargs["track_terminal"] = "moving"
        if self.goal_box is not None:
            kwargs["spread"] = kwargs["reach"] = float(self.goal_box)
        return kwargs

    def env_id(self, self_triggered: bool) -> str:
        """The registered id of the task's self-triggered or recompute-or-hold environment."""
        reach = "" if self.task == "fixed" else "Reach"
        return f"etmpc_gym/Manipulator{reach}{'SelfTrigger' if self_triggered else 'Trigger'}-v0"


def canonical(text: str) -> str:
    """The project's spec of an agent: `ball:RADIUS[,SPREAD]` is short for `self:ball,RADIUS[,SPREAD]`."""
    kind, sep, raw = text.partition(":")
    return f"self:ball,{raw}" if kind == BALL and sep else text


def check_agent(text: str) -> None:
    """Fail early on a bad spec (the project's specs, or `ball:`)."""
    parse_agent_spec(canonical(text))


def _env(scenario: Scenario, options: dict[str, Any], self_triggered: bool) -> gym.Env:
    common = {**scenario.env_kwargs(), "solve_penalty": 0.0, "report_timing": False, **options}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        if self_triggered:
            return gym.make(scenario.env_id(True), episode_steps=scenario.steps, **common).unwrapped
        return gym.make(scenario.env_id(False), max_episode_steps=scenario.steps, **common)


def build(scenario: Scenario, text: str) -> tuple[Any, Any, bool]:
    """The environment, the agent and whether it is self-triggered, for one agent spec."""
    spec = parse_agent_spec(canonical(text))
    learned_self = spec.kind == "learned" and "SelfTrigger" in _learned_env_id(spec.path)
    options = spec.env_kwargs
    self_triggered = bool(options.pop("self_triggered", False)) or learned_self
    env = _env(scenario, options, self_triggered)
    return env, make_agent(spec, env), self_triggered


def _learned_env_id(path: str | None) -> str:
    """The environment id a learned model was trained on (its metadata)."""
    from agents.learned.storage import resolve_model

    _, meta, _ = resolve_model(path)
    return json.loads(meta.read_text())["env_id"]


def run_self(env: Any, agent: Any, seed: int) -> dict[str, Any]:
    """One self-triggered episode: per plant step distances, costs, violations; the holds."""
    obs, _ = env.reset(seed=seed)
    distances, costs, ks, viol = [], [], [], 0
    start = time.perf_counter()
    while True:
        action, _ = agent.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        distances += info["distances"].tolist()
        costs += info["stage_costs"].tolist()
        ks.append(int(info["steps"]))
        viol += int(np.sum((info["violation_X"] > 1e-9) | (info["violation_U"] > 1e-9)))
        if terminated or truncated:
            break
    return {
        "distances": distances,
        "cost": float(np.sum(costs)),
        "solves": int(info["n_solves"]),
        "measurements": int(info["measurements"]),
        "violations": viol,
        "holds": ks,
        "wall": time.perf_counter() - start,
    }


def run_event(env: gym.Env, agent: Any, seed: int) -> dict[str, Any]:
    """One event-triggered episode (measures every step)."""
    start = time.perf_counter()
    log = run_episode(env, agent, seed)
    a = log.as_arrays()
    dt = env.unwrapped.torque_env.dt
    return {
        "distances": a["distance"].tolist(),
        "cost": float(a["stage_cost"].sum()) / dt,  # `-reward_cost` is `L dt`; the holds record `L`
        "solves": int(a["solved"].sum()),
        "measurements": len(a["distance"]),
        "violations": int((a["constraint_violation"] > 1e-9).sum()),
        "holds": [],
        "wall": time.perf_counter() - start,
    }
