"""The robust NMPC of etmpc_gym: a CasADi twin of the Pinocchio model and the optimal control problem.

Importing this package imports CasADi (``import etmpc_gym`` alone does not). Users build
``RobustNMPC(robot, MPCSettings(...))`` (`nmpc`, the facade) and call ``solve(x) -> Plan``. Behind it:

- the model: `symbolic` (the CasADi forward dynamics and the one RK4 formula), `spatial` (its joints and
  spatial algebra);
- the OCP description: `settings` (`MPCSettings`), `problem` (`OCPProblem`: dynamics, weights, goal,
  boxes, validated once), `design` (the robust design: terminal set, constants, tightening, bound);
- the terminal ingredients: `terminal` (`TerminalIngredients`, the designs at the goal), `levels` (their
  level sets and the sampled search), `riccati` (DARE, CARE, Lyapunov), `goal_design` (any goal, fast);
- the constants: `constants` (`Constants` and their formulas), `estimation` (their estimate), cached on
  disk by `etmpc_gym.cache`; the feedback tube: `tube` (its design), `ancillary` (the feedback and its
  cache entry);
- the OCP solver: `transcription` (the NLP), `backends` (SQP, IPOPT, the real-time iteration), `solver`
  (`OCPSolver`: warm start, retries, `Plan`), `compiled` (C code generation and its cache);
- the trigger environments' helpers: `hold` (hold laws and the candidate check), `bounds` (the rules'
  bounds), `plan_bounds` (the bounds along a plan); `parametric` (the goal and reference as a runtime
  parameter of `RobustNMPC`); `controller` (`NMPCController`, the plain closed loop).
"""

from etmpc_gym.mpc.controller import NMPCController
from etmpc_gym.mpc.nmpc import Plan, RobustNMPC
from etmpc_gym.mpc.problem import OCPProblem
from etmpc_gym.mpc.settings import MPCSettings

__all__ = ["MPCSettings", "NMPCController", "OCPProblem", "Plan", "RobustNMPC"]
