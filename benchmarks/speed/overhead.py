"""What a trigger costs beside the solve: the plan analysis and the candidate check against a warm solve.

Per robot, two closed loops (nominal, and perturbed by a uniform disturbance of 0.01 with the NMPC
tightened for it; `--steps` steps, the NMPC solving at every step from the measured state, as periodic
NMPC does) time three calls at every step, interleaved, on the same plan and state:

- the warm solve (`RobustNMPC.solve`, wall time);
- the plan analysis (`PlanAnalyzer.analyse`: the plan-local rule constants, the costate, the curvature and
  the Riccati gains of the feedback hold; one compiled call, done once per solve);
- the certified cost check (`CandidateCheck`: the nominal simulation of the hold law's candidate from the
  state, with the tightened sets and the terminal set; one compiled call, done at every step when the cost
  rule is used).

The loop is repeated `--repeats` times (default 3); each repeat gives the median of each call over its
steps and the ratios of the medians; the table shows the median of the ratios over the repeats and their
range (min - max). The targets: the analysis at most a quarter of a warm solve, the check "far cheaper"
than a warm solve (reported against 0.1x). The perturbed solve is slower than the nominal one at the same
number of SQP iterations: its QP has many more active bounds (the tightened sets), which an active-set QP
pays for; the nominal loop is the harder test of the ratios.

    python -m benchmarks.speed.overhead --robots two_link ur5 panda --out results/trigger_overhead
    etmpc speed --overhead --out results/trigger_overhead   # the same

`--step-costs` measures instead what a step of the trigger environment costs against a step of its
torque environment (`step_costs`): the hold step, and the solve step minus its solve, each over the torque
step, with the rules' ratios evaluated (the default) and without (`observe_rules=False`). Targets: both
at most 1.5x the torque step. The solve step is also set against periodic NMPC done by hand on the torque
environment (`RobustNMPC.solve`, then the step, minus the solve): what the trigger environment adds to it.

    python -m benchmarks.speed.overhead --step-costs --repeats 5 --out results/trigger_overhead
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import etmpc_gym  # noqa: F401  (registers the environments)
from etmpc_gym.errors import GuaranteeWarning
from etmpc_gym.mpc.settings import MPCSettings
from etmpc_gym.robots import load_robot

ROBOTS = ("two_link", "ur5", "panda")
ANALYSIS_TARGET = 0.25
CHECK_TARGET = 0.1
STEP_TARGET = 1.5
#: The trigger environments of `step_costs`: the default one, and one without the rules' ratios.
STEP_VARIANTS = {"rules": {}, "no_rules": {"observe_rules": False}}


def measure(
    robot: str, steps: int, repeats: int, horizon: int = 20, seed: int = 0, bound: float | None = 0.01
) -> dict[str, Any]:
    """The per-repeat medians of solve, analysis and check wall times, and their ratios.

    Args:
        robot: Robot name.
        steps: Closed-loop steps per repeat.
        repeats: Repeats of the loop.
        horizon: `N`.
        seed: Seed of the disturbance.
        bound: The uniform disturbance's bound (the NMPC is tightened for it); `None`: nominal.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)  # robust bound and tightening cap warnings
        env = gym.make(
            "etmpc_gym/ManipulatorTrigger-v0",
            robot=robot,
            disturbance="uniform" if bound else "none",
            disturbance_bound=bound or None,
            mpc_settings=MPCSettings(horizon=horizon),
            hold="feedback",
            cost_check=True,
            max_episode_steps=steps,
        ).unwrapped
    mpc, analyzer, check, torque = env.mpc, env.analyzer, env.candidate, env.torque_env
    repeats_out = []
    for _ in range(repeats):
        torque.reset(seed=seed)
        x = torque.state.copy()
        times: dict[str, list[float]] = {"solve": [], "analysis": [], "check": []}
        iterations = []
        for k in range(steps):
            start = time.perf_counter()
            plan = mpc.solve(x, shift=1 if k else 0)
            times["solve"].append(time.perf_counter() - start)
            iterations.append(plan.iterations)
            start = time.perf_counter()
            bounds = analyzer.analyse(plan.x, plan.u)
            times["analysis"].append(time.perf_counter() - start)
            start = time.perf_counter()
            check(x, plan.u, plan.x[:-1], bounds.gains)
            times["check"].append(time.perf_counter() - start)
            _, _, terminated, truncated, _ = torque.step(plan.u[0])
            x = torque.state.copy()
            if terminated or truncated:
                break
        medians = {name: float(np.median(values[1:])) for name, values in times.items()}  # warm only
        repeats_out.append(
            {
                **{f"{name}_median": value for name, value in medians.items()},
                "analysis_ratio": medians["analysis"] / medians["solve"],
                "check_ratio": medians["check"] / medians["solve"],
                "steps": len(times["solve"]),
                "solve_iterations_median": float(np.median(iterations[1:])),
            }
        )
    loop = f"uniform {bound:g}" if bound else "nominal"
    out: dict[str, Any] = {"robot": robot, "loop": loop, "horizon": horizon, "repeats": repeats_out}
    for key in ("solve_median", "analysis_median", "check_median", "analysis_ratio", "check_ratio"):
        values = [r[key] for r in repeats_out]
        out[key] = float(np.median(values))
        out[key + "_range"] = (float(min(values)), float(max(values)))
    out["solve_iterations"] = float(np.median([r["solve_iterations_median"] for r in repeats_out]))
    out["analysis_ok"] = out["analysis_ratio"] <= ANALYSIS_TARGET
    out["check_ok"] = out["check_ratio"] <= CHECK_TARGET
    return out


def markdown(rows: list[dict[str, Any]]) -> str:
    """The table: medians in microseconds, ratios with their range over the repeats."""
    lines = [
        "| robot | loop | warm solve (us, iterations) | analysis (us) | check (us) | analysis / solve "
        "| check / solve |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        a_lo, a_hi = r["analysis_ratio_range"]
        c_lo, c_hi = r["check_ratio_range"]
        lines.append(
            f"| {r['robot']} | {r['loop']} | {1e6 * r['solve_median']:.0f} ({r['solve_iterations']:.0f}) | "
            f"{1e6 * r['analysis_median']:.0f} | "
            f"{1e6 * r['check_median']:.0f} | {r['analysis_ratio']:.2f} ({a_lo:.2f}-{a_hi:.2f}) "
            f"{'PASS' if r['analysis_ok'] else 'FAIL'} | {r['check_ratio']:.2f} ({c_lo:.2f}-{c_hi:.2f}) "
            f"{'PASS' if r['check_ok'] else 'FAIL'} |"
        )
    return "\n".join(lines) + "\n"


def step_costs(
    robot: str = "two_link", repeats: int = 3, episodes: int = 20, period: int = 5, seed: int = 0
) -> dict[str, Any]:
    """The wall time of trigger steps against torque steps, interleaved, per round and over the rounds.

    Every round runs `episodes` episodes of `4 period` steps of each trigger environment of
    `STEP_VARIANTS` (unwrapped, nominal), recomputing every `period` steps and holding in between, as
    a periodic agent does (so a hold follows holds, as it mostly does under a trigger), and after each of
    them the same inputs on the plain torque environment (unwrapped): the same states, the same load.
    Where the trigger solved, the torque loop solves too, by hand (`RobustNMPC.solve` from the state,
    then the step, as periodic NMPC without a trigger environment does): the baseline of a solve step,
    whose torque step pays for the caches the solve leaves as the trigger's does.
    Per round: the median torque step (where the trigger held), hold step, solve step minus its own solve
    (`info["solve_time"]`) and solve-by-hand step minus its solve; the ratios are those per round,
    reported as their median and range.

    Args:
        robot: Robot name.
        repeats: Rounds.
        episodes: Episodes per round and variant.
        period: Steps between two solves (>= 2).
        seed: Seed of the resets.

    Returns:
        `torque` and `mpc_overhead` (us, the solve-by-hand step minus its solve), and per variant `hold`,
        `solve_overhead` (us) and `hold_over_torque`, `overhead_over_torque`, `overhead_over_mpc`, each
        ratio with its `_range` over the rounds, and the `_ok` of the target (the first two).
    """
    if repeats < 1 or episodes < 1 or period < 2:
        raise ValueError("repeats and episodes must be >= 1, period >= 2")
    baseline = gym.make("etmpc_gym/ManipulatorTrigger-v0", robot=robot).unwrapped
    torque_env, mpc = baseline.torque_env, baseline.mpc  # the torque env, and an NMPC to solve by hand
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", GuaranteeWarning)
        envs = {
            name: gym.make("etmpc_gym/ManipulatorTrigger-v0", robot=robot, **kwargs).unwrapped
            for name, kwargs in STEP_VARIANTS.items()
        }
    actions = [int(k % period == 0) for k in range(4 * period)]
    rounds: dict[str, Any] = {
        "torque": [],
        "mpc_overhead": [],
        **{name: {"hold": [], "solve_overhead": []} for name in envs},
    }
    for _ in range(repeats):
        torque: list[float] = []
        by_hand: list[float] = []
        times: dict[str, dict[str, list[float]]] = {n: {"hold": [], "solve_overhead": []} for n in envs}
        for episode in range(episodes):
            for name, env in envs.items():
                inputs, solves = _trigger_episode(env, actions, seed + episode, times[name])
                holds, solve_steps = _torque_episode(torque_env, inputs, solves, seed + episode, mpc)
                torque += holds
                by_hand += solve_steps
        rounds["torque"].append(float(np.median(torque)))
        rounds["mpc_overhead"].append(float(np.median(by_hand)))
        for name in envs:
            for key in ("hold", "solve_overhead"):
                rounds[name][key].append(float(np.median(times[name][key])))
    torque_rounds = np.array(rounds["torque"])
    out: dict[str, Any] = {"robot": robot, "period": period, "repeats": repeats}
    out["torque"] = 1e6 * float(np.median(torque_rounds))
    out["torque_range"] = (1e6 * float(torque_rounds.min()), 1e6 * float(torque_rounds.max()))
    mpc_rounds = np.array(rounds["mpc_overhead"])
    out["mpc_overhead"] = 1e6 * float(np.median(mpc_rounds))
    out["mpc_overhead_range"] = (1e6 * float(mpc_rounds.min()), 1e6 * float(mpc_rounds.max()))
    for name in envs:
        row: dict[str, Any] = {}
        for key, ratio in (("hold", "hold_over_torque"), ("solve_overhead", "overhead_over_torque")):
            values = np.array(rounds[name][key])
            _ratio_entries(row, ratio, values / torque_rounds)
            row[key] = 1e6 * float(np.median(values))
            row[ratio + "_ok"] = row[ratio] <= STEP_TARGET
        _ratio_entries(row, "overhead_over_mpc", np.array(rounds[name]["solve_overhead"]) / mpc_rounds)
        out[name] = row
    return out


def _ratio_entries(row: dict[str, Any], name: str, ratios: np.ndarray) -> None:
    """`row[name]`, the median of the per-round `ratios`, and `row[name + "_range"]`, their range."""
    row[name] = float(np.median(ratios))
    row[name + "_range"] = (float(ratios.min()), float(ratios.max()))


def _trigger_episode(
    env: Any, actions: list[int], seed: int, times: dict[str, list[float]]
) -> tuple[list[np.ndarray], list[bool]]:
    """One episode of `actions`; appends the hold and solve-overhead times.

    Returns:
        The applied inputs and whether each step solved.
    """
    env.reset(seed=seed)
    inputs, solves = [], []
    for action in actions:
        start = time.perf_counter()
        _, _, terminated, truncated, info = env.step(action)
        elapsed = time.perf_counter() - start
        if info["solved"]:
            times["solve_overhead"].append(elapsed - info["solve_time"])
        else:
            times["hold"].append(elapsed)
        inputs.append(info["applied_input"].copy())
        solves.append(bool(info["solved"]))
        if terminated or truncated:
            break
    return inputs, solves


def _torque_episode(
    env: Any, inputs: list, solves: list[bool], seed: int, mpc: Any
) -> tuple[list[float], list[float]]:
    """The same inputs on the torque environment, solving by hand where the trigger solved.

    Returns:
        The wall time of each torque step where the trigger held, and of each step where it solved minus
        the solve's own time (`mpc.solve` from the state, then the step: periodic NMPC without a trigger
        environment, with the caches a solve leaves).
    """
    x, _ = env.reset(seed=seed)
    mpc.reset()
    holds, solve_steps, age = [], [], 1
    for u, solved in zip(inputs, solves):
        start = time.perf_counter()
        if solved:
            plan = mpc.solve(x, shift=age)
            age = 0
        x = env.step(u)[0]
        elapsed = time.perf_counter() - start
        age += 1
        if solved:
            solve_steps.append(elapsed - plan.wall_time)
        else:
            holds.append(elapsed)
    return holds, solve_steps


def step_markdown(result: dict[str, Any]) -> str:
    """The table of `step_costs`: medians in microseconds, ratios with their range over the rounds."""
    lo, hi = result["torque_range"]
    m_lo, m_hi = result["mpc_overhead_range"]
    lines = [
        f"torque step of `{result['robot']}`: {result['torque']:.1f} us (rounds {lo:.1f}-{hi:.1f}); "
        f"solve by hand, then the torque step, minus the solve: {result['mpc_overhead']:.1f} us "
        f"({m_lo:.1f}-{m_hi:.1f}); a solve every {result['period']} steps; median (range) of "
        f"{result['repeats']} rounds",
        "",
        "| variant | hold (us) | hold / torque | solve step - solve (us) | (solve step - solve) / torque "
        "| / (by hand - solve) |",
        "|---|---|---|---|---|---|",
    ]
    for name in STEP_VARIANTS:
        r = result[name]
        cells = []
        for key, ratio in (("hold", "hold_over_torque"), ("solve_overhead", "overhead_over_torque")):
            a, b = r[ratio + "_range"]
            verdict = "PASS" if r[ratio + "_ok"] else "FAIL"
            cells += [f"{r[key]:.1f}", f"{r[ratio]:.2f} ({a:.2f}-{b:.2f}) {verdict}"]
        a, b = r["overhead_over_mpc_range"]
        cells.append(f"{r['overhead_over_mpc']:.2f} ({a:.2f}-{b:.2f})")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


QUICK = {"robots": ["two_link"], "steps": 40, "horizon": 10}


def run(
    robots: list[str], steps: int, repeats: int, horizon: int, seed: int, out: Path
) -> dict[str, list[dict[str, Any]]]:
    """Measure every robot in both loops; print the table and write `trigger_overhead.json` and `.md`.

    Raises:
        ValueError: `steps < 3`, `repeats` or `horizon < 1`, or an unknown robot.
    """
    if steps < 3 or repeats < 1 or horizon < 1:
        raise ValueError("--steps must be >= 3, --repeats and --horizon >= 1")
    for robot in robots:
        load_robot(robot)
    rows = [
        measure(robot, steps, repeats, horizon, seed, bound) for robot in robots for bound in (None, 0.01)
    ]
    text = markdown(rows)
    print(text)
    out.mkdir(parents=True, exist_ok=True)
    (out / "trigger_overhead.json").write_text(json.dumps(rows, indent=2))
    (out / "trigger_overhead.md").write_text(text)
    print(f"wrote {out / 'trigger_overhead.json'}, trigger_overhead.md")
    return {"rows": rows}


def main(argv: list[str] | None = None) -> dict:
    """Parse the command line and `run`."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--robots", nargs="+", default=list(ROBOTS))
    parser.add_argument("--steps", type=int, default=150)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0, help="seed of the disturbance")
    parser.add_argument("--quick", action="store_true", help="two_link, 40 steps, horizon 10")
    parser.add_argument("--out", type=Path, default=Path("results/trigger_overhead"))
    parser.add_argument(
        "--step-costs",
        action="store_true",
        help=f"the trigger steps against the torque step instead (target <= {STEP_TARGET}x; first robot)",
    )
    parser.add_argument("--episodes", type=int, default=20, help="--step-costs: episodes per round")
    args = parser.parse_args(argv)
    if args.step_costs:
        return _run_step_costs(args, parser)
    if args.quick:
        args.robots, args.steps, args.horizon = QUICK["robots"], QUICK["steps"], QUICK["horizon"]
    try:
        return run(args.robots, args.steps, args.repeats, args.horizon, args.seed, args.out)
    except ValueError as error:
        parser.error(str(error))


def _run_step_costs(args: argparse.Namespace, parser: argparse.ArgumentParser) -> dict:
    """`--step-costs`: print the table, write `trigger_steps.json` and `.md`."""
    robot = QUICK["robots"][0] if args.quick else args.robots[0]
    episodes = 2 if args.quick else args.episodes
    try:
        result = step_costs(robot, args.repeats, episodes, seed=args.seed)
    except ValueError as error:
        parser.error(str(error))
    text = step_markdown(result)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "trigger_steps.json").write_text(json.dumps(result, indent=2))
    (args.out / "trigger_steps.md").write_text(text)
    print(f"wrote {args.out / 'trigger_steps.json'}, trigger_steps.md")
    return result


if __name__ == "__main__":
    main()
