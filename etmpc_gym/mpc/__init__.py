"""The robust NMPC of etmpc_gym: a CasADi twin of the Pinocchio model and the optimal control problem."""
