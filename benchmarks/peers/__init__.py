"""Peer comparisons of a source checkout: acados (in a virtual environment of its own) and do-mpc.

They measure this project's NMPC against other tools on the same OCPs and closed loops (`etmpc speed
--acados-python PATH`, `etmpc speed --slow`). They are scaffolding, not product: the wheel leaves them
out, and nothing in `etmpc_gym`, `agents` or the rest of `benchmarks` imports them by name.
"""
