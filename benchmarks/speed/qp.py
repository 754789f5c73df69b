"""QP solvers and modes of the NMPC in the same closed loop, interleaved, and the trigger steps' costs.

Run by `etmpc speed --qp` (`benchmarks.speed`). Per robot and horizon (10/20/40/80 by default),
every variant is built once, then `--repeats` rounds run each variant's closed loop in turn
(interleaved, so that the machine's load hits all alike): the nominal loop from `x_start` and a
perturbed one (uniform disturbance of `||w||_inf <= 0.01` added to the state after every step, the same
sequence for every variant). Reported per variant: the median over the rounds of the warm median and
p95 of the wall time of `solve()` (Python overhead included), the spread (min-max over the rounds) of
the warm median, its ratio to `qrqp` (full SQP) of the same round (median of the ratios), and the
closed-loop cost's relative difference to `qrqp`'s.

Variants: `qrqp` and `hpipm` (full SQP: sqpmethod, warm solves one step plus the convergence check),
`qrqp_rti` and `hpipm_rti` (one Gauss-Newton step: one linearisation, one QP; hpipm in the mode of
`MPCSettings.rti_hpipm_mode`, `speed_abs`), `ipopt`. With more than
one `--linearisations` (`MPCSettings.linearisation`: `stage`, the default, and `nlp`, CasADi's AD of the
whole constraint vector) every variant runs with each, named `variant[linearisation]`, all interleaved;
the rows then also give the ratio to the same variant with the first linearisation of the same round
(`ratio_to_first`) and the closed-loop cost's relative difference to it. Every row has the variant's
build time (`build_s`, `RobustNMPC.build_time`: the solvers, compiling included, on the current cache).

The trigger steps (the 2-link arm's trigger environment, with the rules' ratios evaluated, the default, and
without, `observe_rules=False`): `benchmarks.speed.overhead.step_costs`, hold and solve steps against
torque steps on the same states and against solving by hand.
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from etmpc_gym.errors import GuaranteeWarning

#: Variant -> `RobustNMPC` settings.
VARIANTS: dict[str, dict[str, Any]] = {
    "qrqp": {"backend": "sqp", "qp_solver": "qrqp"},
    "hpipm": {"backend": "sqp", "qp_solver": "hpipm"},
    "qrqp_rti": {"backend": "sqp", "qp_solver": "qrqp", "real_time_iteration": True},
    "hpipm_rti": {"backend": "sqp", "qp_solver": "hpipm", "real_time_iteration": True},
    "ipopt": {"backend": "ipopt"},
}
HORIZONS = (10, 20, 40, 80)
#: `MPCSettings.linearisation` values measured by default.
LINEARISATIONS = ("stage",)
PERTURBATION = 0.01
DT = 0.05


def _loop(mpc: Any, plant: Any, robot: Any, steps: int, noise: np.ndarray | None) -> dict[str, Any]:
    mpc.reset()
    x = np.array(robot.x_start, dtype=float)
    wall, total, failures = [], 0.0, 0
    for k in range(steps):
        plan = mpc.solve(x)
        wall.append(plan.wall_time)
        failures += not plan.success
        total += float(mpc.cost(x, plan.u[0])) * DT
        x = plant.nominal_step(x, plan.u[0])
        if noise is not None:
            x = x + noise[k]
    warm = np.asarray(wall[1:])
    return {
        "median": float(np.median(warm)),
        "p95": float(np.percentile(warm, 95)),
        "cost": total,
        "failures": failures,
    }


def compare(
    robots: list[str],
    horizons: tuple[int, ...],
    variants: list[str],
    steps: int,
    repeats: int,
    seed: int = 0,
    linearisations: tuple[str, ...] = LINEARISATIONS,
) -> list[dict[str, Any]]:
    """Closed loops of every variant, interleaved over `repeats` rounds; a row per robot, N, loop, variant.

    Args:
        robots: Robot names.
        horizons: Horizons `N`.
        variants: Names of `VARIANTS`.
        steps: Closed-loop steps.
        repeats: Interleaved rounds.
        seed: Seed of the perturbation.
        linearisations: `MPCSettings.linearisation` values; each variant runs with each (labelled
            `variant[linearisation]` when there are several).
    """
    from etmpc_gym.dynamics import Plant
    from etmpc_gym.mpc.nmpc import RobustNMPC
    from etmpc_gym.robots import load_robot

    labels = {
        (v, lin): v if len(linearisations) == 1 else f"{v}[{lin}]" for lin in linearisations for v in variants
    }
    rows = []
    for name in robots:
        robot = load_robot(name)
        plant = Plant(robot.model, DT)
        noise = np.random.default_rng(seed).uniform(-PERTURBATION, PERTURBATION, (steps, robot.nx))
        for n in horizons:
            built = {}
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", GuaranteeWarning)
                for (v, lin), label in labels.items():  # one build at a time (compiling takes memory)
                    built[label] = RobustNMPC(robot, horizon=n, dt=DT, linearisation=lin, **VARIANTS[v])
            for loop, w in (("nominal", None), ("perturbed", noise)):
                runs: dict[str, list[dict[str, Any]]] = {label: [] for label in built}
                for _ in range(repeats):
                    for label in built:
                        runs[label].append(_loop(built[label], plant, robot, steps, w))
                for (v, lin), label in labels.items():
                    row = _row(runs, label, runs.get(labels.get(("qrqp", lin), "")))
                    row.update(robot=name, horizon=n, loop=loop, variant=label, linearisation=lin)
                    row["build_s"] = built[label].build_time
                    first = labels[(v, linearisations[0])]
                    if lin != linearisations[0]:
                        ratios = _medians(runs[label]) / _medians(runs[first])
                        row["ratio_to_first"] = float(np.median(ratios))
                        row["ratio_to_first_spread"] = (float(ratios.min()), float(ratios.max()))
                        row["cost_rel_diff_first"] = _relative(row["cost"], runs[first][0]["cost"])
                    rows.append(row)
                    print(_format(row), flush=True)
    return rows


def _medians(runs: list[dict[str, Any]]) -> np.ndarray:
    return np.array([r["median"] for r in runs])


def _relative(value: float, reference: float) -> float:
    return abs(value - reference) / abs(reference)


def _row(
    runs: dict[str, list[dict[str, Any]]], label: str, ref: list[dict[str, Any]] | None
) -> dict[str, Any]:
    """Medians over the rounds, the spread, and the ratios to the rounds of `ref` (`qrqp`) if measured."""
    medians = _medians(runs[label])
    row: dict[str, Any] = {
        "median_ms": 1e3 * float(np.median(medians)),
        "spread_ms": (1e3 * float(medians.min()), 1e3 * float(medians.max())),
        "p95_ms": 1e3 * float(np.median([r["p95"] for r in runs[label]])),
        "cost": runs[label][0]["cost"],
        "failures": runs[label][0]["failures"],
    }
    if ref:
        ratios = medians / _medians(ref)
        row["ratio_to_qrqp"] = float(np.median(ratios))
        row["ratio_spread"] = (float(ratios.min()), float(ratios.max()))
        row["cost_rel_diff"] = _relative(row["cost"], ref[0]["cost"])
    return row


def _format(row: dict[str, Any]) -> str:
    ratio = row.get("ratio_to_qrqp")
    text = (
        f"{row['robot']:9s} N={row['horizon']:<3d} {row['loop']:9s} {row['variant']:16s} "
        f"warm median {row['median_ms']:7.3f} ms [{row['spread_ms'][0]:.3f}, {row['spread_ms'][1]:.3f}] "
        f"p95 {row['p95_ms']:7.3f} ms (p95/median {row['p95_ms'] / row['median_ms']:.2f})"
    )
    if ratio is not None:
        text += (
            f"  x{ratio:.2f} of qrqp [{row['ratio_spread'][0]:.2f}, {row['ratio_spread'][1]:.2f}]"
            f"  cost rel diff {row['cost_rel_diff']:.1e}"
        )
    if "ratio_to_first" in row:
        low, high = row["ratio_to_first_spread"]
        text += (
            f"  x{row['ratio_to_first']:.2f} of the first linearisation [{low:.2f}, {high:.2f}]"
            f"  cost rel diff {row['cost_rel_diff_first']:.1e}"
        )
    text += f"  build {row['build_s']:.1f} s"
    return text + (f"  failures {row['failures']}" if row["failures"] else "")


def trigger_costs(repeats: int = 5, episodes: int = 20, seed: int = 0) -> dict[str, Any]:
    """The trigger steps' costs on the 2-link arm: `benchmarks.speed.overhead.step_costs`, printed.

    One measurement for both commands (`etmpc speed --qp` and `python -m benchmarks.speed.overhead
    --step-costs`): hold and solve steps against torque steps on the same states, and the solve step also
    against solving by hand on the torque environment (see `step_costs`).

    Returns:
        What `step_costs` returns (`torque`, `mpc_overhead`, per variant `rules` and `no_rules` the
        `hold`, `solve_overhead` and their ratios).
    """
    from benchmarks.speed.overhead import step_costs, step_markdown

    out = step_costs("two_link", repeats=repeats, episodes=episodes, seed=seed)
    print(step_markdown(out), flush=True)
    return out
