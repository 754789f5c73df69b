"""One cell of `etmpc falsify`: disturbed trigger-environment episodes and the broken guarantees counted."""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np

__all__ = [
    "COUNTS",
    "EXAMPLES",
    "FALLBACK_BOUND",
    "MAXIMA",
    "MINIMA",
    "default_bound",
    "episodes",
    "parse_kind",
]

#: The bound when the NMPC's design has no robust-feasibility bound of its own.
FALLBACK_BOUND = 0.01
#: The counts of a cell, summed over cells; `worst_*` and `largest_hold` are maxima. `failed` counts the
#: failed solves that left no plan feasible for the OCP after the episode's first feasible plan (what
#: recursive feasibility rules out); `start_failed` those before it, from a start outside the OCP's
#: feasible set, where no guarantee applies. `rescued_retry` and `rescued_candidate` count the solver's
#: failures whose plan the certified candidate replaced (`info["solve_fallback"]`): by a retry
#: warm-started at it that converged, or by the candidate itself (feasible, not optimal).
COUNTS = (
    "episodes",
    "steps",
    "x_violations",
    "u_violations",
    "episodes_violating",
    "failed",
    "start_failed",
    "rescued_retry",
    "rescued_candidate",
    "recovered",
    "fallbacks",
    "diverged",
    "solves",
)
#: The version of `COUNTS` a cell's file holds (part of its key, so that older files are recomputed).
COUNTS_VERSION = 4
MAXIMA = ("largest_hold", "worst_x_excess", "worst_u_excess", "worst_e")
#: The closest approaches to the boundaries of X and U: the smallest margin of any bound over the episode,
#: in units of the box's half-width (1 at the centre, 0 on the boundary, negative outside); minima.
MINIMA = ("min_x_margin", "min_u_margin")
# Tolerance of the X and U checks (the solver meets its bounds to about its tolerance; the adversary drives
# the state exactly onto a bound the tightening leaves no margin to, up to round-off). The worst excesses
# are reported as measured.
_X_TOL = 1e-9
_U_TOL = 1e-6
# The violations recorded per cell for reproduction (seed, step, what).
EXAMPLES = 5
# The solve fallbacks that leave a plan feasible for the OCP, and their counts.
_RESCUES = {"warm_retry": "rescued_retry", "candidate": "rescued_candidate"}


def parse_kind(kind: str) -> tuple[str, dict[str, Any]]:
    """`"adversarial:deviation"` -> `("adversarial", {"objective": "deviation"})`; `"uniform"` -> as is.

    Raises:
        ValueError: An unknown disturbance or adversary objective (the message lists them).
    """
    from etmpc_gym.adversary import ADVERSARY_OBJECTIVES
    from etmpc_gym.disturbances import DISTURBANCES

    name, _, option = kind.partition(":")
    if name not in DISTURBANCES or name == "none":
        choices = ", ".join(n for n in DISTURBANCES if n != "none")
        raise ValueError(f"--disturbances: unknown disturbance {kind!r}; use one of {choices}")
    if name == "adversarial" and option:
        if option not in ADVERSARY_OBJECTIVES:
            raise ValueError(
                f"--disturbances: unknown adversary objective in {kind!r}; use adversarial or "
                + ", ".join(f"adversarial:{o}" for o in ADVERSARY_OBJECTIVES)
            )
        return name, {"objective": option}
    if option:
        raise ValueError(
            f"--disturbances: {name!r} takes no option (got {kind!r}); only adversarial:OBJECTIVE"
        )
    return name, {}


def _settings(cell: dict[str, Any]) -> Any:
    from etmpc_gym.mpc.settings import MPCSettings
    from etmpc_gym.trigger.env import DEFAULT_SETTINGS

    options: dict[str, Any] = {"horizon": int(cell["horizon"])}
    # "default": the trigger environments' own tightening (their settings when none are given)
    options["tightening"] = (
        DEFAULT_SETTINGS.tightening if cell["tightening"] == "default" else cell["tightening"]
    )
    if cell.get("input_fraction") is not None:
        fraction = cell["input_fraction"]
        options["feedback_input_fraction"] = fraction[0] if len(fraction) == 1 else tuple(fraction)
    return MPCSettings(**options)


def _make_env(cell: dict[str, Any], env_options: dict[str, Any]) -> Any:
    import gymnasium as gym

    from etmpc_gym.errors import GuaranteeWarning

    name, kwargs = parse_kind(cell["kind"])
    bound = float(cell["bound"])
    design = bound if cell.get("design_bound") is None else float(cell["design_bound"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)  # the run measures what a void guarantee does
        env = gym.make(
            "etmpc_gym/ManipulatorTrigger-v0",
            robot=cell["robot"],
            disturbance=name,
            disturbance_bound=design,  # the NMPC is designed for the environment's bound
            disturbance_kwargs=kwargs or None,
            mpc_settings=_settings(cell),
            solve_penalty=0.0,
            report_timing=False,
            max_episode_steps=int(cell["steps"]),
            reset_noise_scale=float(cell.get("reset_noise", 0.0)),
            **env_options,
        )
    if design != bound:  # then the plant meets a disturbance other than the design's
        env.unwrapped.torque_env.set_disturbance(name, bound, kwargs or None)
    return env


def commanded_input(env: Any, recompute: bool) -> np.ndarray | None:
    """The feedback hold's input of this step before the environment clips it into U (`None` otherwise).

    Read from the trigger environment's plan, gains and prediction: the clipped `info["applied_input"]`
    would hide an input the tube did not keep inside U. `None` when the step solves (its input is the new
    plan's), when the local controller or a fallback acts, and for an open-loop hold (the plan's input).
    """
    if recompute or not env.holding.feedback:
        return None
    return env.unclipped_hold_input()


def step_input(
    commanded: np.ndarray | None, applied: np.ndarray, u_min: np.ndarray, u_max: np.ndarray
) -> tuple[np.ndarray, float]:
    """A step's input before clipping (the commanded one, if any) and how far it lay outside U.

    The excess is `<= 0` inside U. The environment must have applied `commanded` clipped into U: the
    check reads the hold's input from the environment, and makes sure it is what was applied.

    Raises:
        RuntimeError: The applied input is not the commanded one clipped.
    """
    if commanded is not None and not np.allclose(np.clip(commanded, u_min, u_max), applied):
        raise RuntimeError(f"the environment applied {applied}, not the feedback hold's {commanded}")
    u = applied if commanded is None else commanded
    return u, float(np.max(np.r_[u_min - u, u - u_max]))


def _start_options(cell: dict[str, Any], seed: int) -> dict[str, Any] | None:
    """`reset`'s options of an episode with a start of its own (`cell["start"]`): it plus the reset noise.

    The noise `U(-s, s)` on every coordinate comes from a generator seeded by the episode's seed (the
    environment's own noise applies only about the robot's start). `None` without a start of the cell.
    """
    start = cell.get("start")
    if start is None:
        return None
    x0 = np.asarray(start, dtype=float).copy()
    noise = float(cell.get("reset_noise", 0.0))
    if noise > 0:
        x0 += np.random.default_rng([seed, 0x5A17]).uniform(-noise, noise, x0.shape)
    return {"state": x0}


def episodes(cell: dict[str, Any]) -> dict[str, Any]:
    """The episodes of one sweep cell: one robot, disturbance, agent and chunk of seeds.

    Args:
        cell: `robot`, `kind` (a disturbance, `parse_kind`), `agent` (a spec), `bound`, `seeds`
            (`[first, stop)`), `steps`, `horizon`, `tightening`, `input_fraction` (or `None`) and
            optionally `design_bound` (the disturbance the NMPC is designed for; default `bound`) and
            `reset_noise` (the start state's noise, `ManipulatorEnv`'s `reset_noise_scale`; default 0) and
            `start` (the state the episodes start from, plus the noise; default the robot's start,
            `benchmarks.falsify_start`).

    Returns:
        The `COUNTS` and `MAXIMA` over the chunk, and `examples`: up to a few `[seed, step, what]` of
        the violations and failures found, to replay them.
    """
    from agents.specs import parse_agent_spec

    spec = parse_agent_spec(cell["agent"])
    env = _make_env(cell, spec.env_kwargs)
    base = env.unwrapped
    u_min, u_max = base.torque_env.robot.u_min, base.torque_env.robot.u_max
    totals: dict[str, Any] = dict.fromkeys(COUNTS, 0)
    totals |= {"largest_hold": 0, "worst_x_excess": 0.0, "worst_u_excess": -math.inf, "worst_e": 0.0}
    totals |= dict.fromkeys(MINIMA, math.inf)
    x_lo, x_hi = base.torque_env.x_min, base.torque_env.x_max
    x_half = np.where(np.isfinite(x_hi - x_lo), (x_hi - x_lo) / 2, np.inf)
    u_half = (u_max - u_min) / 2
    examples: list[list[Any]] = []
    for seed in range(*cell["seeds"]):
        agent = spec.build(env, seed)
        obs, _ = env.reset(seed=seed, options=_start_options(cell, seed))
        reset = getattr(agent, "reset", None)
        if callable(reset):
            reset()
        violated, hold, feasible = False, 0, False
        for k in range(int(cell["steps"])):
            action, _ = agent.predict(obs)
            recompute = bool(int(action))
            commanded = commanded_input(base, recompute)
            obs, _, terminated, truncated, info = env.step(action)
            u, u_excess = step_input(commanded, info["applied_input"], u_min, u_max)
            x_excess = float(info["constraint_violation"])
            x_bad, u_bad = x_excess > _X_TOL, u_excess > _U_TOL
            totals["x_violations"] += x_bad
            totals["u_violations"] += u_bad
            fallback = info["solve_fallback"]
            rescued = fallback in _RESCUES
            failed = bool(info["solve_failed"]) and not rescued  # no plan feasible for the OCP
            totals["failed" if feasible else "start_failed"] += failed
            if rescued:
                totals[_RESCUES[fallback]] += 1
            feasible |= bool(info["solved"]) and not failed
            totals["recovered"] += bool(info["recovered"])
            totals["fallbacks"] += info["hold_source"] == "fallback"
            totals["solves"] += bool(info["solved"])
            totals["steps"] += 1
            totals["worst_x_excess"] = max(totals["worst_x_excess"], x_excess)
            totals["worst_u_excess"] = max(totals["worst_u_excess"], u_excess)
            totals["worst_e"] = max(totals["worst_e"], float(info["prediction_error"]))
            x = base.torque_env.state
            x_margin = float(np.min(np.minimum(x_hi - x, x - x_lo) / x_half))
            u_margin = float(np.min(np.minimum(u_max - u, u - u_min) / u_half))
            totals["min_x_margin"] = min(totals["min_x_margin"], x_margin)
            totals["min_u_margin"] = min(totals["min_u_margin"], u_margin)
            hold = 0 if info["solved"] else hold + 1
            totals["largest_hold"] = max(totals["largest_hold"], hold)
            failure = "failed solve" if feasible or not failed else "failed start"
            flags = ((x_bad, "X"), (u_bad, "U"), (failed, failure), (rescued, f"rescued by {fallback}"))
            for flag, what in flags:
                if flag and len(examples) < EXAMPLES:
                    examples.append([seed, k, what])
            violated |= x_bad or u_bad
            if terminated or truncated:
                totals["diverged"] += bool(info["diverged"])
                break
        totals["episodes"] += 1
        totals["episodes_violating"] += violated
    env.close()
    totals["examples"] = examples
    return totals


def default_bound(robot: str, tightening: str, input_fraction: list[float] | None, horizon: int) -> float:
    """The default bound of `robot`: the NMPC's robust-feasibility bound, else `FALLBACK_BOUND`.

    Only the feedback tube has a bound worth its name (the Lipschitz tightening's is of order 1e-29):
    `FALLBACK_BOUND` stands in for it there. The tube is designed for `FALLBACK_BOUND` (its sampled rate,
    and with it its bound, depend on the disturbance it is designed for), and its bound is taken where
    the rate backs it (`RobustDesign.backed_bound`): no larger than the disturbance whose tube the rate
    was searched on, so about `FALLBACK_BOUND` itself.
    """
    from etmpc_gym.errors import GuaranteeWarning
    from etmpc_gym.mpc.nmpc import RobustNMPC
    from etmpc_gym.robots import load_robot

    cell = {"horizon": horizon, "tightening": tightening, "input_fraction": input_fraction}
    settings = _settings(cell)
    if settings.tightening == "lipschitz":
        return FALLBACK_BOUND
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        mpc = RobustNMPC(load_robot(robot), settings, disturbance_bound=FALLBACK_BOUND)
    if mpc.tightening_used != "feedback":  # auto fell back to the Lipschitz tightening
        return FALLBACK_BOUND
    bound = float(mpc.robust_bound)
    if mpc.robust_bound_rate is not None:  # where the rate was searched: beyond it nothing backs the bound
        bound = min(bound, float(mpc.robust_bound_rate))
    return bound if math.isfinite(bound) and bound > 0 else FALLBACK_BOUND
