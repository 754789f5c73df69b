"""Recompute-or-hold: the trigger environments (the paper's contribution) over the torque envs and the NMPC.

At every step a policy decides whether the embedded robust NMPC (`etmpc_gym.mpc`) solves again from the
measured state or the stored plan is held. Importing this package imports CasADi. Its rooms:

- `env` (`TriggerEnv`) and `reach` (`ReachTriggerEnv`, the goal-conditioned twin), built by `factory`
  (`make_trigger_env`) from any torque environment; `interface`: the action, the observation and the
  step's `info`;
- `following`: the plan being followed (the plan, its prediction, the age, the error, dual mode's `Phi`);
- `hold`: what a hold applies (`HoldPolicy`: the plan open loop or with its feedback, the local
  controller, the brake without a plan) and where dual mode's `Phi` stays invariant;
- `rules`: the paper's triggering rules (24a)/(24b) and (19) as ratios; `bounds` and `plan_bounds`: their
  constants, global or along the plan;
- `cost_check`: the certified cost check of the held plan's candidate; `candidate_inputs`: its inputs.
"""

from etmpc_gym.trigger.env import DEFAULT_SOLVE_PENALTY, HOLD, RECOMPUTE, TriggerEnv
from etmpc_gym.trigger.factory import make_trigger_env
from etmpc_gym.trigger.reach import ReachTriggerEnv

__all__ = ["DEFAULT_SOLVE_PENALTY", "HOLD", "RECOMPUTE", "ReachTriggerEnv", "TriggerEnv", "make_trigger_env"]
