"""The arguments of `TriggerEnv` (`etmpc_gym.trigger.env`) that need more than a type and range check.

`torque_env_of` resolves the torque environment the trigger environment wraps (`robot=` builds a
`ManipulatorEnv`, `env=` takes an existing one, not both) and `refuse_moving_goal` refuses a goal-conditioned
one to an environment whose NMPC does not follow the goal; both run before the NMPC is built, so that bad
input fails fast with the argument's name. `hold_limit` resolves `max_hold` once the NMPC is built: the
given limit, checked against the horizon, or the design's (with the feedback tube the longest hold whose
robust bound covers the disturbance bound, else the horizon).
"""

from __future__ import annotations

from typing import Any

from etmpc_gym._validation import integer
from etmpc_gym.envs.manipulator import ManipulatorEnv
from etmpc_gym.errors import GuaranteeWarning, warn
from etmpc_gym.mpc.nmpc import RobustNMPC

__all__ = ["hold_limit", "refuse_moving_goal", "torque_env_of"]


def torque_env_of(
    robot: str | None,
    env: Any,
    env_kwargs: dict[str, Any],
    cls: type[ManipulatorEnv] = ManipulatorEnv,
    kind: str = "torque",
) -> Any:
    """The `cls` environment to wrap: `env` unwrapped, or a `cls(robot, **env_kwargs)`.

    Args:
        robot: A robot name or URDF path (with `env=None`).
        env: An existing environment (or a wrapper of one), else `None`.
        env_kwargs: The arguments of a new `cls` (none with `env`).
        cls: `ManipulatorEnv`, or a subclass the caller needs (the reach twin's `ReachEnv`).
        kind: What the messages call it (`"torque"`, `"task"`).

    Raises:
        ValueError: Neither `robot` nor `env`, or `env` together with the environment's arguments.
        TypeError: `env` is not a `cls` (nor wraps one).
    """
    name = cls.__name__
    if env is None:
        if robot is None:
            raise ValueError(f"pass robot= (a name or URDF path) or env= (a {name})")
        env = cls(robot, **env_kwargs)
    elif env_kwargs:
        raise ValueError(f"pass either env= or the {kind} environment's arguments, not both: {env_kwargs}")
    env = env.unwrapped
    if not isinstance(env, cls):
        raise TypeError(f"env must be a {name} (or wrap one), got {type(env).__name__}")
    return env


def refuse_moving_goal(env: ManipulatorEnv, follows_goal: bool) -> None:
    """Refuse a goal-conditioned `env` unless the NMPC follows its goal (`TriggerEnv.follows_goal`).

    Raises:
        TypeError: `env` is goal-conditioned and `follows_goal` is False.
    """
    if env.goal_conditioned and not follows_goal:
        # A goal-conditioned task moves the goal that the NMPC, the rules and the check must follow.
        raise TypeError(
            f"env is a goal-conditioned {type(env).__name__}: use ReachTriggerEnv(env=...) (or "
            "make_trigger_env, which picks it), whose NMPC follows the task's goal"
        )


def hold_limit(mpc: RobustNMPC, max_hold: int | None, gamma: float) -> int:
    """`max_hold`, or the design's: the longest hold whose robust bound covers `gamma` (tube), else N.

    With the feedback tube the robust-feasibility bound shrinks with the length `m` of a hold
    (`RobustNMPC.hold_bound(m)`, docs/theory.md): beyond `mpc.max_hold(gamma)` steps the candidate
    the held plan leaves need not be feasible for the OCP, so a solve is forced there. If the bound
    does not cover even one step, every step solves and a `GuaranteeWarning` says so. The Lipschitz
    tightening's bound is stated for a solve at every step, and is about 0 anyway: `N`.

    Raises:
        TypeError: `max_hold` is not an integer (a bool or a float included).
        ValueError: `max_hold` is an integer outside `[1, N]`.
    """
    n = mpc.settings.horizon
    if max_hold is not None:
        return integer(max_hold, "max_hold", 1, n)
    if mpc.ancillary is None:
        return n
    derived = mpc.max_hold(gamma)
    if derived < 1:
        warn(
            f"the feedback tube's robust bound does not cover a one-step hold at the disturbance bound "
            f"{gamma:g} (robust bound {mpc.robust_bound:.3g}): every step solves, and the "
            "guarantee is void",
            GuaranteeWarning,
        )
    return max(derived, 1)
