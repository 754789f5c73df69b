"""The robust NMPC of etmpc_gym: a CasADi twin of the Pinocchio model and the optimal control problem.

Importing this package imports CasADi (``import etmpc_gym`` alone does not).
"""

from etmpc_gym.mpc.controller import NMPCController
from etmpc_gym.mpc.nmpc import Plan, RobustNMPC
from etmpc_gym.mpc.settings import MPCSettings

__all__ = ["MPCSettings", "NMPCController", "Plan", "RobustNMPC"]
