"""The feedback tube's certified rate and input spread: the design's entry to the certifier.

The rate the design uses (`AncillaryFeedback.rho`) must bound

    g(z, v, e) = ||P^1/2 J(z, v, e) P^-1/2||_2   over  z in X_R, v in U_R, e in the tube,

and the input spread `||K_i(z, v) P^-1/2||` over `X_R x U_R`. `certify_design` proves both by branch and
bound with Taylor models (third-order by default) over cells covering the region
(`etmpc_gym.mpc.certify_rate`, which keep the low-order correlations of the closed loop `A + B K` that
plain interval arithmetic loses: intervals prove linear maps only), and gives the design the proven
values where the proof closes.
"""

from __future__ import annotations

import logging

import casadi as ca

from etmpc_gym.mpc.ancillary import AncillaryFeedback

__all__ = ["CERTIFY_ORDER", "CERTIFY_SECONDS", "certify_design"]

_log = logging.getLogger(__name__)


def certify_design(F: ca.Function, anc: AncillaryFeedback, **options) -> AncillaryFeedback:
    """`anc` with a proven rate and spread (`certificate="certified"`) where it closes, else `anc`.

    Uses the Taylor-model branch and bound (`etmpc_gym.mpc.certify_rate.certified_ancillary`,
    cached on disk): the design's rate is proven on the tube of its own radius, or a slightly larger
    rate on the tube of that rate's radius. `options` go to `certified_ancillary` (`gamma`, `cache`,
    budgets, `order`, `workers`, `checkpoint`); the time budget defaults to `CERTIFY_SECONDS` per target
    rate, the Taylor models' order to `CERTIFY_ORDER`.
    """
    from etmpc_gym.mpc.certify_rate import certified_ancillary

    options.setdefault("max_seconds", CERTIFY_SECONDS)
    options.setdefault("order", CERTIFY_ORDER)
    certified, result = certified_ancillary(F, anc, **options)
    if certified is anc:
        _log.info(
            "tube rate not certified: %s (%d cells, %.1f s)", result.reason, result.evaluated, result.seconds
        )
    return certified


#: Time budget (s) of `certify_design` per target rate (four targets at most).
CERTIFY_SECONDS = 60.0
#: The Taylor models' order `certify_design` uses (three: about half the cells of order two on a
#: pendulum, a hundredth on the 2-link arm, at twice the cost per cell).
CERTIFY_ORDER = 3
