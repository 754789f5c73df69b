"""Try to break the robust NMPC's guarantees: `etmpc falsify`.

For every robot, every disturbance and every triggering agent, run disturbed episodes of the trigger
environment at one disturbance bound and count what the robust design promises never happens:

- X violations: steps whose state lies outside the state box X by more than 1e-9 (the state is never
  clipped; the largest excess is reported as measured);
- U violations: steps whose commanded input lies outside U before anything clips it (a held input
  `u*(m) + K_m (x - xhat_m)` of the feedback tube is read from the plan before the environment clips it;
  a plan's input is what the environment hands the plant, which would saturate it), beyond 1e-6;
- failed solves that left no plan feasible for the OCP after the episode's first feasible plan (what
  recursive feasibility rules out), and apart from them the failed solves before it (a start outside the
  OCP's feasible set, where no guarantee applies), the recoveries and fallbacks they caused, episodes
  that diverged;
- apart from those, the solver's failures that the tube's certified candidate rescued
  (`info["solve_fallback"]`): by a retry warm-started at it, or by adopting the candidate itself;
- the largest hold: the most consecutive steps without a solve.

Disturbances (`--disturbances`): `adversarial` (the worst case within the bound a few steps ahead,
`etmpc_gym.adversary`; `adversarial:lyapunov` and `adversarial:deviation` pick its other objectives),
`corners` (a random corner of the bound's box each step), `uniform` (the ball) and `sinusoidal`, or any
other name of `etmpc_gym.disturbances.DISTURBANCES`; all act on the joint velocities. Agents (`--agents`,
the specs of `agents.specs`): periodic NMPC every `K` steps, the certified cost check, the paper's rule
(24a)/(24b) and the prediction-error threshold.

The bound (`--bound`) defaults to the NMPC's robust-feasibility bound where its design has one (the
feedback tube, `--tightening feedback`, designed for 0.01: its bound depends on the disturbance it is
designed for), else to 0.01, the suite's standard disturbance. Every episode starts from the robot's start
state plus `U(-s, s)` on every coordinate (`--reset-noise`, default 0.05): the adversary is deterministic,
so without it all its episodes would be one. The guarantee is for starts in the OCP's feasible set, and on
some designs the robot's start is outside it (Panda's tube): `--start feasible` starts the episodes instead
at the point of the segment from the goal to the robot's start that is as far from the goal as the first
solve still succeeds (`benchmarks.falsify_start`: a bisection of a few solves, kept in `--out/starts`),
plus the same noise; a noisy start that is infeasible counts as a failed start, not a violation. The
report names the start of every robot and its distance from the goal. Episodes run in
chunks (`--chunk` seeds per cell) on the sweep engine (`benchmarks.sweep`): worker processes, one result file
per cell under `--out/cells`, and a rerun skips the finished cells. The totals go to `falsify.json`,
`falsify.csv` and `falsify.md` in `--out`.

    etmpc falsify --robots two_link --tightening feedback --input-fraction 1.0 0.3 --bound 0.03
    etmpc falsify --robots panda --tightening feedback --bound 0.003 --disturbances adversarial \
        --start feasible
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from pathlib import Path
from typing import Any

from benchmarks.checks import agent_spec, backend_available, output_dir
from benchmarks.falsify_cells import (
    COUNTS,
    COUNTS_VERSION,
    EXAMPLES,
    MAXIMA,
    MINIMA,
    default_bound,
    episodes,
    parse_kind,
)
from benchmarks.falsify_start import START_KINDS, feasible_start, robot_start
from benchmarks.sweep import EXECUTORS, cell_key, run_sweep, write_atomic

__all__ = ["AGENTS", "DISTURBANCE_KINDS", "falsify", "main"]

#: The disturbances of a run by default.
DISTURBANCE_KINDS = ("adversarial", "corners", "uniform", "sinusoidal")
#: The agents of a run by default: periodic every 4, the cost check, the paper's rule, a threshold.
AGENTS = ("periodic:4", "cost:1", "et:0.5", "threshold:0.05")
#: The start state's noise of a run by default: without it every episode under a deterministic disturbance
#: (the adversary's default objective) would be the same episode.
DEFAULT_RESET_NOISE = 0.05
#: Tightenings offered (`default`: the settings' own).
TIGHTENINGS = ("default", "lipschitz", "feedback", "auto")


def falsify(
    robots: list[str],
    out: Path,
    *,
    kinds: tuple[str, ...] = DISTURBANCE_KINDS,
    agents: tuple[str, ...] = AGENTS,
    bound: float | None = None,
    episodes_per: int = 100,
    steps: int = 150,
    horizon: int = 20,
    tightening: str = "default",
    input_fraction: list[float] | None = None,
    design_bound: float | None = None,
    reset_noise: float = 0.0,
    start: str = "robot",
    seed_stride: int = 0,
    chunk: int = 10,
    first_seed: int = 0,
    backend: str = "process",
    workers: int | None = None,
) -> list[dict[str, Any]]:
    """Run the cells (resuming finished ones) and return one summary row per (robot, disturbance, agent).

    Args:
        robots: Robot names or URDF paths.
        out: The run's folder (cells under `out/cells`).
        kinds: Disturbances (`parse_kind`).
        agents: Agent specs.
        bound: The disturbance bound; `None`: `default_bound` per robot.
        design_bound: The disturbance the NMPC is designed for (`None`: the bound itself).
        reset_noise: Noise `U(-s, s)` on every coordinate of the start state (0: the start itself).
        start: One of `START_KINDS`: the robot's start state, or the feasible point of the segment from
            the goal to it (`benchmarks.falsify_start.feasible_start`, found once per robot and design and
            kept in `out/starts`).
        episodes_per: Episodes per (robot, disturbance, agent), seeds `first_seed, first_seed + 1, ...`.
        steps: Steps per episode.
        horizon: The NMPC's horizon `N`.
        tightening: One of `TIGHTENINGS`.
        input_fraction: `feedback_input_fraction` of the tube (one value or one per joint), or `None`.
        seed_stride: The `i`-th agent of `agents` runs the seeds from `first_seed + i seed_stride` (0:
            every agent the same seeds; `>= episodes_per`: every agent seeds of its own). Where no agent
            can hold (`max_hold = 1`: a solve at every step) every agent is the same controller, and the
            same seeds would repeat the same episodes.
        chunk: Episodes per cell.
        first_seed: The first seed.
        backend: One of `benchmarks.sweep.EXECUTORS`.
        workers: Worker processes (default: the CPU count).

    Every row carries its `start` record (`kind`, `state`, `fraction`, `distance` from the goal).

    Raises:
        RuntimeError: A cell failed (its traceback is in its file under `out/cells`).
        ValueError: `start` is unknown, or `"feasible"` and the goal itself has no feasible first plan.
    """
    if isinstance(seed_stride, bool) or not isinstance(seed_stride, int) or seed_stride < 0:
        raise ValueError(f"seed_stride must be an integer >= 0, got {seed_stride!r}")
    if start not in START_KINDS:
        raise ValueError(f"start must be one of {', '.join(START_KINDS)}, got {start!r}")
    rows = []
    cells = []
    bounds = {}
    starts = {}
    for robot in robots:
        bounds[robot] = default_bound(robot, tightening, input_fraction, horizon) if bound is None else bound
        design = {
            "robot": robot,
            "bound": bounds[robot],
            "horizon": horizon,
            "tightening": tightening,
            "input_fraction": input_fraction,
            "design_bound": design_bound,
        }
        starts[robot] = robot_start(robot) if start == "robot" else _feasible_start(out, design)
        # chunk by chunk over the disturbances and agents: a run stopped early has as many episodes of each
        # (then `--episodes` of what finished reads them back); the order is not part of a cell's key
        for offset in range(0, episodes_per, chunk):
            for kind in kinds:
                for index, agent in enumerate(agents):
                    base = first_seed + index * seed_stride
                    first, stop = base + offset, min(base + offset + chunk, base + episodes_per)
                    cells.append(
                        {
                            "robot": robot,
                            "kind": kind,
                            "agent": agent,
                            "bound": bounds[robot],
                            "seeds": [first, stop],
                            "steps": steps,
                            "horizon": horizon,
                            "tightening": tightening,
                            "input_fraction": input_fraction,
                            "design_bound": design_bound,
                            "reset_noise": reset_noise,
                            "counts": COUNTS_VERSION,  # a cell of an older count set is rerun
                        }
                        # the robot's start adds no key: the cells of a run without --start keep theirs
                        | ({} if start == "robot" else {"start": starts[robot]["state"]})
                    )
    records = run_sweep(cells, episodes, out, backend=backend, workers=workers, description="falsify")
    errors = [r for r in records if r["status"] != "ok"]
    if errors:
        raise RuntimeError(
            f"{len(errors)} of {len(records)} cells failed (rerun to retry them); the first: "
            f"{errors[0]['error'].strip().splitlines()[-1]}"
        )
    totals: dict[tuple[str, str, str], dict[str, Any]] = {}
    for record in records:
        cell, result = record["cell"], record["result"]
        key = (cell["robot"], cell["kind"], cell["agent"])
        row = totals.setdefault(
            key,
            {"robot": key[0], "disturbance": key[1], "agent": key[2], "bound": cell["bound"]}
            | {"design_bound": cell["bound"] if cell.get("design_bound") is None else cell["design_bound"]}
            | {"start": starts[key[0]], "first_seed": cell["seeds"][0]}
            | {"examples": []}
            | dict.fromkeys(COUNTS, 0)
            | dict.fromkeys(MAXIMA, -math.inf)
            | dict.fromkeys(MINIMA, math.inf),
        )
        for name in COUNTS:
            row[name] += result[name]
        for name in MAXIMA:
            row[name] = max(row[name], result[name])
        for name in MINIMA:
            row[name] = min(row[name], result[name])
        row["examples"].extend(result["examples"])
    for row in totals.values():
        row["examples"] = row["examples"][:EXAMPLES]
        rows.append(row)
    return rows


def _feasible_start(out: Path, design: dict[str, Any]) -> dict[str, Any]:
    """`feasible_start` of a robot and design, read from `out/starts` if an earlier run found it."""
    path = out / "starts" / f"{cell_key(design)}.json"
    if path.exists():
        saved = json.loads(path.read_text())
        if saved.get("design") == json.loads(json.dumps(design)):
            return saved["start"]
    found = feasible_start(design)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps({"design": design, "start": found}, indent=1))
    return found


def _start_line(rows: list[dict[str, Any]]) -> str:
    seen: dict[str, dict[str, Any]] = {}
    for r in rows:
        seen.setdefault(r["robot"], r["start"])
    parts = []
    for robot, s in seen.items():
        where = (
            "the robot's start state"
            if s["kind"] == "robot"
            else f"the feasible start, {s['fraction']:.3g} of the way from the goal to the robot's start"
        )
        parts.append(f"{robot}: {where}, {s['distance']:.4g} from the goal (Euclidean, in x)")
    return "Starts (plus the noise): " + "; ".join(parts) + "."


def _seed_line(rows: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    if not meta.get("seed_stride"):
        return f"Seeds: every row from {meta['first_seed']}."
    firsts = {}
    for r in rows:
        firsts.setdefault(r["agent"], r["first_seed"])
    return "Seeds of their own per agent, from: " + ", ".join(f"`{a}` {s}" for a, s in firsts.items()) + "."


def _markdown(rows: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = [
        "# Falsification of the robust NMPC",
        "",
        f"Tightening `{meta['tightening']}`"
        + (f", feedback input fraction {meta['input_fraction']}" if meta["input_fraction"] else "")
        + f"; N = {meta['horizon']}, {meta['steps']} steps per episode, {meta['episodes']} episodes per row, "
        f"start state noise {meta['reset_noise']:g}.",
        _start_line(rows),
        _seed_line(rows, meta),
        "X and U violations count steps (U before any clipping); failed solves are those that left no plan "
        "feasible for the OCP (the solver's failures the certified candidate rescued are counted apart); "
        "the largest hold is the most consecutive "
        "steps without a solve; the margins are the closest approach to the boundary of X and U (in units "
        "of the box's half-width: 0 on the boundary, negative outside).",
        "",
        "| robot | bound (design) | disturbance | agent | episodes | X viol. | U viol. | episodes violating "
        "| failed solves | failed starts | rescued (retry / candidate) | diverged | largest hold "
        "| solves/step | worst X excess | worst U excess | X margin | U margin |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['robot']} | {r['bound']:.4g} ({r['design_bound']:.4g}) | {r['disturbance']} | "
            f"`{r['agent']}` | {r['episodes']} | "
            f"{r['x_violations']} | {r['u_violations']} | {r['episodes_violating']} | {r['failed']} | "
            f"{r['start_failed']} | {r['rescued_retry']} / {r['rescued_candidate']} | "
            f"{r['diverged']} | {r['largest_hold']} | {r['solves'] / max(r['steps'], 1):.3f} | "
            f"{r['worst_x_excess']:.3g} | {r['worst_u_excess']:.3g} | {r['min_x_margin']:.3g} | "
            f"{r['min_u_margin']:.3g} |"
        )
    found = [r for r in rows if r["examples"]]
    if found:
        lines += ["", "First violations and failures (seed, step, what) to replay:", ""]
        for r in found:
            lines.append(f"- {r['robot']}, {r['disturbance']}, `{r['agent']}`: {r['examples']}")
    return "\n".join(lines) + "\n"


def _write(out: Path, rows: list[dict[str, Any]], meta: dict[str, Any]) -> None:
    (out / "falsify.json").write_text(json.dumps({"settings": meta, "rows": rows}, indent=1))
    names = ["robot", "bound", "design_bound", "disturbance", "agent", *COUNTS, *MAXIMA, *MINIMA]
    with open(out / "falsify.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, names, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
    (out / "falsify.md").write_text(_markdown(rows, meta))


def _positive(name: str, value: int) -> None:
    if value < 1:
        raise ValueError(f"--{name} must be an integer >= 1, got {value}")


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    """Parse the arguments, run the falsification, write and print the summary; return its rows."""
    parser = argparse.ArgumentParser(
        prog="etmpc falsify", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    add = parser.add_argument
    add("--robots", nargs="+", default=None, help="robot names or URDF paths (default: two_link)")
    add(
        "--bound",
        type=float,
        default=None,
        help="disturbance bound (default: the NMPC's robust bound, or 0.01)",
    )
    add("--disturbances", nargs="+", default=None, help=f"default: {' '.join(DISTURBANCE_KINDS)}")
    add("--agents", nargs="+", default=None, help=f"agent specs (default: {' '.join(AGENTS)})")
    add("--episodes", type=int, default=None, help="episodes per robot, disturbance and agent (default 100)")
    add("--steps", type=int, default=None, help="steps per episode (default 150)")
    add("--horizon", type=int, default=None, help="the NMPC's horizon N (default 20)")
    add(
        "--tightening",
        choices=TIGHTENINGS,
        default="default",
        help="the NMPC's tightening (default: the trigger environments' own, auto: the tube where it "
        "designs and covers the bound, else the Lipschitz one)",
    )
    parser.add_argument(
        "--input-fraction",
        type=float,
        nargs="+",
        default=None,
        help="feedback_input_fraction of the tube: one value or one per joint",
    )
    add(
        "--design-bound",
        type=float,
        default=None,
        help="the disturbance the NMPC is designed for (default: --bound): test a design beyond its bound",
    )
    add(
        "--reset-noise",
        type=float,
        default=None,
        help="noise U(-s, s) on every coordinate of the start state (default 0.05; 0: the robot's start)",
    )
    add(
        "--start",
        choices=START_KINDS,
        default="robot",
        help="where episodes start (plus the noise): the robot's start state (default), or 'feasible': the "
        "point of the segment from the goal to it as far from the goal as the first solve succeeds",
    )
    add(
        "--seed-stride",
        type=int,
        default=0,
        help="the i-th agent runs the seeds from --seed + i * STRIDE (default 0: all the same seeds; "
        "STRIDE >= --episodes gives every agent its own, where no agent holds and all are one controller)",
    )
    parser.add_argument("--chunk", type=int, default=None, help="episodes per sweep cell (10)")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed")
    parser.add_argument("--out", type=Path, default=Path("results/falsify"), help="output folder (resumable)")
    parser.add_argument("--backend", choices=EXECUTORS, default="process", help="where the cells run")
    parser.add_argument("--workers", type=int, default=None, help="worker processes (default: the CPUs)")
    parser.add_argument(
        "--quick", action="store_true", help="2 episodes of 20 steps, one per cell (unless given)"
    )
    args = parser.parse_args(argv)
    quick = args.quick
    robots = args.robots or ["two_link"]
    kinds = tuple(args.disturbances or DISTURBANCE_KINDS)
    agents = tuple(args.agents or AGENTS)
    n_episodes = args.episodes if args.episodes is not None else (2 if quick else 100)
    steps = args.steps if args.steps is not None else (20 if quick else 150)
    horizon = args.horizon if args.horizon is not None else 20
    chunk = args.chunk if args.chunk is not None else (1 if quick else 10)
    for name, value in (("episodes", n_episodes), ("steps", steps), ("horizon", horizon), ("chunk", chunk)):
        _positive(name, value)
    if args.workers is not None:
        _positive("workers", args.workers)
    if args.seed_stride < 0:
        raise ValueError(f"--seed-stride must be an integer >= 0, got {args.seed_stride}")
    if args.bound is not None and not (math.isfinite(args.bound) and args.bound >= 0):
        raise ValueError(f"--bound must be finite and >= 0, got {args.bound}")
    if args.design_bound is not None and not (math.isfinite(args.design_bound) and args.design_bound >= 0):
        raise ValueError(f"--design-bound must be finite and >= 0, got {args.design_bound}")
    reset_noise = DEFAULT_RESET_NOISE if args.reset_noise is None else args.reset_noise
    if not (math.isfinite(reset_noise) and reset_noise >= 0):
        raise ValueError(f"--reset-noise must be finite and >= 0, got {reset_noise}")
    if args.input_fraction is not None:
        if args.tightening != "feedback":
            raise ValueError("--input-fraction is the feedback tube's: pass --tightening feedback too")
        if not all(0 < f <= 1 for f in args.input_fraction):
            raise ValueError(f"--input-fraction values must be in (0, 1], got {args.input_fraction}")
    for kind in kinds:
        parse_kind(kind)
    for spec in agents:
        agent_spec(spec, horizon)
    from etmpc_gym.robots import load_robot

    for robot in robots:
        load_robot(robot)  # an unknown robot fails now, naming the choices
    out = output_dir(args.out)
    backend_available(args.backend)
    start = time.perf_counter()
    rows = falsify(
        robots,
        out,
        kinds=kinds,
        agents=agents,
        bound=args.bound,
        episodes_per=n_episodes,
        steps=steps,
        horizon=horizon,
        tightening=args.tightening,
        input_fraction=args.input_fraction,
        design_bound=args.design_bound,
        reset_noise=reset_noise,
        start=args.start,
        seed_stride=args.seed_stride,
        chunk=chunk,
        first_seed=args.seed,
        backend=args.backend,
        workers=args.workers,
    )
    meta = {
        "robots": robots,
        "tightening": args.tightening,
        "input_fraction": args.input_fraction,
        "horizon": horizon,
        "steps": steps,
        "episodes": n_episodes,
        "first_seed": args.seed,
        "bound": args.bound,
        "design_bound": args.design_bound,
        "reset_noise": reset_noise,
        "start": args.start,
        "seed_stride": args.seed_stride,
        "starts": {row["robot"]: row["start"] for row in rows},
    }
    _write(out, rows, meta)
    print(_markdown(rows, meta))
    print(f"[{time.perf_counter() - start:.0f} s] wrote {out / 'falsify.md'}, falsify.json, falsify.csv")
    return rows


if __name__ == "__main__":
    main()
