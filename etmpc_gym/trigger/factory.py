"""`make_trigger_env`: the recompute-or-hold twin of a torque environment (the reach twin for a task)."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym

from etmpc_gym.envs.manipulator import ManipulatorEnv
from etmpc_gym.envs.reach import ReachEnv
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.trigger.env import DEFAULT_SOLVE_PENALTY, TriggerEnv
from etmpc_gym.trigger.reach import ReachTriggerEnv

__all__ = ["make_trigger_env"]


def make_trigger_env(
    env: ManipulatorEnv | gym.Env,
    mpc_settings: MPCSettings | Mapping[str, Any] | None = None,
    solve_penalty: float = DEFAULT_SOLVE_PENALTY,
    **trigger_kwargs: Any,
) -> TriggerEnv:
    """Turn a torque environment (and NMPC settings) into a recompute-or-hold environment.

    Args:
        env: A `ManipulatorEnv` or a wrapper of one (e.g. from `gym.make("etmpc_gym/UR5-v0", ...)`);
            its unwrapped environment is used, so add a time limit on the result if you need one
            (`gymnasium.wrappers.TimeLimit`). A goal-conditioned `ReachEnv` gives a `ReachTriggerEnv`.
        mpc_settings: NMPC settings.
        solve_penalty: Reward price of a solve.
        **trigger_kwargs: `rule_constants`, `curvature_factor`, `hold`, `dual_mode`, `cost_check`,
            `report_timing` (see `TriggerEnv`).

    Returns:
        The trigger environment (a `ReachTriggerEnv` for a `ReachEnv`).
    """
    base = env.unwrapped
    if isinstance(base, ReachEnv):  # a goal-conditioned task: its trigger twin follows the goal
        cls: type[TriggerEnv] = ReachTriggerEnv
    else:
        cls = TriggerEnv
    return cls(env=base, mpc_settings=mpc_settings, solve_penalty=solve_penalty, **trigger_kwargs)
