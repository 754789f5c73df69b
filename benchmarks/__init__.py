"""Benchmarks and the paper's example: scripts that measure and write results (run with `python -m`)."""

#: Marks the package as etmpc_gym's (`etmpc_gym.installation.require`).
__etmpc_gym__ = True
