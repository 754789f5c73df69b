"""Gymnasium environments of etmpc_gym (import the submodules directly; this package stays light)."""
