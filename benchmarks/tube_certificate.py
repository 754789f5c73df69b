"""The tube's contraction rate: certified (a proven bound) against falsified (the worst a search found).

For the 2-link arm's self-designed tube (N = 20, dt = 0.05) at each disturbance bound, print the falsified
design (rate, worst found, input spread, robust bound), then try to prove the rate with the branch and
bound of `etmpc_gym.mpc.certify_rate` (the design's rate first, then rates with the contraction margin
shrunk by `MARGIN_STEPS`, each on the tube of its own radius, within the time budget), with the cells
evaluated, the largest value found and the time. Where a rate is proven, the robust-feasibility bound of
the design that uses it; for every target, the bound the design *would* have if that rate were proven
(labelled "if proven": the design is redone with that rate and spreads).

`--scan` prints the enclosure of the rate on the 64 cells at the corners of the region for cell sizes
1/8 .. 1/64 of its width (how small the cells must be where the enclosure is widest). A 1-DoF pendulum
is certified first as a control (the method closing where its cells stay few).

    python -m benchmarks.tube_certificate --gamma 0.005 0.01 0.03 --max-seconds 120 --scan
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import time
import warnings
from typing import Any
from unittest import mock

import casadi as ca
import numpy as np

from benchmarks.tube_design import design_for
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc import tube
from etmpc_gym.mpc.certify_cell import CellEnclosure
from etmpc_gym.mpc.certify_rate import MARGIN_STEPS, certified_ancillary
from etmpc_gym.mpc.symbolic import continuous_dynamics, rk4_step
from etmpc_gym.robots import load_robot

ROBOT = "two_link"
#: The issue's target for the 2-link arm's certified robust bound (N = 20, dt = 0.05).
TARGET_BOUND = 0.01


def design_using(anc: Any, gamma: float, horizon: int, dt: float) -> Any:
    """The robust design of the 2-link arm with the tube `anc` in place of the searched one."""
    with mock.patch.object(tube, "design_tube", lambda *args, **kwargs: anc):
        design, _ = design_for(ROBOT, gamma, horizon, dt)
    return design


def pendulum_control() -> str:
    """Certify a pendulum's tube (the control): one line with the result."""
    from etmpc_gym.mpc.tube_feedback import design_ancillary

    dt = 0.05
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("f", [x, u], [ca.vertcat(x[1], u - 9.81 * ca.sin(x[0]) - 0.05 * x[1] ** 3)])
    F = rk4_step(f, dt)
    anc = design_ancillary(
        F, 1, dt, np.array([-1.5, -4.0]), np.array([1.5, 4.0]), -np.array([10.0]), np.array([10.0]),
        np.array([1]), omega=6.0, zeta=1.0, input_fraction=1.0, tube_radius=None, gamma=0.01, samples=200,
    )  # fmt: skip
    certified, cert = certified_ancillary(F, anc, cache=False, max_seconds=120)
    return (
        f"control, pendulum (1 DoF, 3 split coordinates): falsified rho {anc.rho:.4f} (found "
        f"{anc.rho_found:.4f}) -> {certified.certificate} {cert.upper:.4f}, largest value at a centre "
        f"{cert.lower_found:.4f}, spread {np.round(cert.spread_upper, 3)} (falsified "
        f"{np.round(anc.input_spread, 3)}); {cert.cells} cells, {cert.evaluated} evaluated, "
        f"{cert.seconds:.2f} s"
    )


def corner_scan(F: ca.Function, anc: Any) -> list[str]:
    """The rate's enclosure on the 64 corner cells of the region, for shrinking cell sizes."""
    enclosure = CellEnclosure(F, anc, anc.tube_radius)
    d = enclosure.dimension
    corners = np.array(list(itertools.product((0.0, 1.0), repeat=d)))
    lines = []
    for size in (1 / 8, 1 / 16, 1 / 32, 1 / 64):
        cl = corners * (1 - size)
        start = time.perf_counter()
        bound, _, value, _ = enclosure(cl, cl + size)
        seconds = (time.perf_counter() - start) / cl.shape[0]
        lines.append(
            f"  corner cells of 1/{round(1 / size)} of the width: bound median {np.median(bound):.4g}, max "
            f"{np.max(bound):.4g} (value at their centres up to {np.max(value):.4f}); {1e3 * seconds:.0f} ms "
            "per cell"
        )
    return lines


def main(argv: list[str] | None = None) -> dict[float, dict[str, Any]]:
    """Print one block per disturbance bound; return the numbers."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--gamma", type=float, nargs="+", default=[0.005, 0.01, 0.03])
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--dt", type=float, default=0.05)
    parser.add_argument("--max-seconds", type=float, default=120.0, help="budget per disturbance bound")
    parser.add_argument("--max-cells", type=int, default=400_000, help="budget of cells per target")
    parser.add_argument("--scan", action="store_true", help="print the corner cells' enclosures")
    args = parser.parse_args(argv)
    if any(g <= 0 for g in args.gamma) or args.horizon < 1 or args.dt <= 0:
        parser.error("--gamma must be > 0, --horizon >= 1 and --dt > 0")
    if args.max_seconds <= 0 or args.max_cells < 1:
        parser.error("--max-seconds must be > 0 and --max-cells >= 1")
    print(pendulum_control(), flush=True)
    F = rk4_step(continuous_dynamics(load_robot(ROBOT).model), args.dt)
    results: dict[float, dict[str, Any]] = {}
    for gamma in args.gamma:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", GuaranteeWarning)
            design, _ = design_for(ROBOT, gamma, args.horizon, args.dt)
            anc = design.ancillary
            print(
                f"{ROBOT} at gamma {gamma:g}: falsified rho {anc.rho:.4f} (worst found {anc.rho_found:.4f}, "
                f"sampled {anc.rho_sampled:.4f}), input spread {np.round(anc.input_spread, 3)}, robust bound "
                f"{design.robust_bound:.4g} (terminal {design.robust_bound_terminal:.3g}, tube fit "
                f"{design.robust_bound_fit:.3g})",
                flush=True,
            )
            row: dict[str, Any] = {
                "falsified": anc.rho,
                "bound_falsified": design.robust_bound,
                "targets": [],
            }
            budget = args.max_seconds / len(MARGIN_STEPS)
            for step in MARGIN_STEPS:
                certified, cert = certified_ancillary(
                    F, anc, gamma, margin_steps=(step,), max_seconds=budget, max_cells=args.max_cells
                )
                what_if = dataclasses.replace(
                    anc,
                    rho=cert.target,
                    input_spread=cert.spread_target,
                    tube_radius=cert.tube_radius,
                    certificate="certified",
                )
                bound_if = design_using(what_if, gamma, args.horizon, args.dt).robust_bound
                status = (
                    f"CERTIFIED {cert.upper:.4f}"
                    if cert.certified
                    else f"not certified ({cert.reason}; largest value at a centre {cert.lower_found:.4f})"
                )
                line = (
                    f"  target {cert.target:.4f} on the tube of radius {cert.tube_radius:.4g}: {status}; "
                    f"{cert.evaluated} cells evaluated in {cert.seconds:.1f} s; robust bound if proven "
                    f"{bound_if:.4g} (target {TARGET_BOUND:g}: "
                    f"{'met' if bound_if >= TARGET_BOUND else 'missed'})"
                )
                if cert.certified:
                    proven = design_using(certified, gamma, args.horizon, args.dt).robust_bound
                    line += f"; with the proven rate {proven:.4g}"
                print(line, flush=True)
                row["targets"].append(
                    {
                        "target": cert.target,
                        "certified": cert.certified,
                        "upper": cert.upper,
                        "evaluated": cert.evaluated,
                        "seconds": cert.seconds,
                        "bound_if_proven": bound_if,
                    }
                )
                if cert.certified:
                    break
            if args.scan:
                for line in corner_scan(F, anc):
                    print(line, flush=True)
                args.scan = False  # the region is the same at every bound: once is enough
        results[gamma] = row
    return results


if __name__ == "__main__":
    main()
