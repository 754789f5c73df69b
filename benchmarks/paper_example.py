"""The paper's example (Section V): the 2-link arm from [pi/2, 0, 0, 0] to 0, event-triggered NMPC.

Runs the discrete-time rule (24a)/(24b) on `etmpc_gym/TwoLinkArmTrigger-v0` with plan-local constants,
nominal and perturbed, next to periodic NMPC on the same scenarios (and the perturbed run once more with the
paper's constants over X x U), and the self-triggered twin beside them (`SelfTriggeredMPC` with its ball
rule on `ManipulatorSelfTrigger-v0`: at each solve it decides how long to hold, and measures nothing in
between; the rows `self nominal` and `self perturbed`, with their measurements), and writes

- `fig1_distance.png`: `||x - x_desired||` (positions and velocities) per time step, log scale, nominal
  (blue) and perturbed (red) (Fig. 1);
- `fig2_triggers.png`: the trigger instants, 1 = solve, 0 = hold, nominal and perturbed (Fig. 2);
- `fig3_rule_terms.png`: the two sides of (24a) in the perturbed run, plan-local and X x U constants;
- `paper_example.csv` (per step), `paper_example.json` and `paper_example.md` (summary).

Every chosen parameter (the paper gives none) is in `PaperExample` (`benchmarks.paper_config`), and in
`docs/results.md`. The summary ends with the NMPC's estimated robust-feasibility bound next to the run's
disturbance bound: with the paper's Lipschitz radii (`--tightening lipschitz`, the default) the guarantee is
void at any visible disturbance; `--tightening feedback` uses the ancillary-feedback tube, whose bound covers
it.

    python -m benchmarks.paper_example --out results/paper [--tightening feedback]
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

import etmpc_gym  # noqa: F401  (registers the environments)
from agents import EventTriggeredMPC, PeriodicMPC
from agents.evaluation import EpisodeLog, run_episode, summarize
from benchmarks.checks import output_dir
from benchmarks.paper_config import TIGHTENINGS, PaperExample
from benchmarks.sweep import atomic_output, write_atomic


def run_self_triggered(config: PaperExample, perturbed: bool) -> tuple[EpisodeLog, int]:
    """One self-triggered episode as a per-step log (a solve at each hold's first step) and its measurements.

    The agent is the certified ball self-trigger (`SelfTriggeredMPC(rule="tube", ball=..., spread=...)`):
    between two solves it measures nothing.
    """
    from agents.self_triggered import SelfTriggeredMPC

    env = config.self_env(perturbed)
    agent = SelfTriggeredMPC(env, "tube", 0.5, 0.0, ball=config.self_ball, spread=config.self_spread)
    obs, info = env.reset(seed=config.seed)
    log = EpisodeLog(initial_distance=float(info["distance"]))
    dt = env.torque_env.dt
    while True:
        action, _ = agent.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        for i in range(info["steps"]):
            log.distance.append(float(info["distances"][i]))
            log.solved.append(i == 0)
            log.forced.append(False)
            log.failed.append(bool(info["solve_failed"]) and i == 0)
            log.stage_cost.append(float(info["stage_costs"][i]) * dt)  # the logs record `L dt`
            log.constraint_violation.append(float(info["violation_X"][i]))
            log.solve_time.append(float(info["solve_time"]) if i == 0 else 0.0)
            log.check_time.append(0.0)
            for name in ("prediction_error", "lhs_24a", "sum_24a", "ratio_24a", "ratio_24b", "ratio_19"):
                getattr(log, name).append(math.nan)
        if terminated or truncated:
            break
    measurements = int(info["measurements"])
    env.close()
    return log, measurements


def run(config: PaperExample) -> dict:
    """Run the four episodes (event-triggered and periodic, nominal and perturbed)."""
    logs: dict[str, EpisodeLog] = {}
    constants = None
    for perturbed in (False, True):
        env = config.env(perturbed)
        name = "perturbed" if perturbed else "nominal"
        logs[f"et_{name}"] = run_episode(env, EventTriggeredMPC(env, "discrete", config.sigma), config.seed)
        logs[f"periodic_{name}"] = run_episode(env, PeriodicMPC(env), config.seed)
        mpc = env.unwrapped.mpc
        constants = mpc.constants
        robust_bound = mpc.robust_bound
        radii = mpc.radii
        rho = mpc.ancillary.rho if mpc.ancillary is not None else None
    box_env = config.env(True, "box")
    box_log = run_episode(box_env, EventTriggeredMPC(box_env, "discrete", config.sigma), config.seed)
    summary = {
        name: summarize(log, logs[name.replace("et_", "periodic_")] if name.startswith("et_") else None)
        for name, log in logs.items()
    }
    summary["et_perturbed_box"] = summarize(box_log, logs["periodic_perturbed"])
    logs["et_perturbed_box"] = box_log
    # Both tightenings: the paper's Lipschitz radii and the feedback tube, on the same perturbed run.
    other = "feedback" if config.tightening == "lipschitz" else "lipschitz"
    other_env = config.env(True, tightening=other)
    other_mpc = other_env.unwrapped.mpc
    for kind, agent in (
        ("et", EventTriggeredMPC(other_env, "discrete", config.sigma)),
        ("periodic", PeriodicMPC(other_env)),
    ):
        logs[f"{kind}_perturbed_{other}"] = run_episode(other_env, agent, config.seed)
    summary[f"periodic_perturbed_{other}"] = summarize(logs[f"periodic_perturbed_{other}"])
    summary[f"et_perturbed_{other}"] = summarize(
        logs[f"et_perturbed_{other}"], logs[f"periodic_perturbed_{other}"]
    )
    # The self-triggered twin: it decides at each solve how long to hold, without measuring in between.
    for perturbed in (False, True):
        name = "perturbed" if perturbed else "nominal"
        log, measurements = run_self_triggered(config, perturbed)
        logs[f"self_{name}"] = log
        summary[f"self_{name}"] = summarize(log, logs[f"periodic_{name}"])
        summary[f"self_{name}"]["measurements"] = measurements
    for name in summary:
        summary[name].setdefault("measurements", summary[name]["steps"])  # the others measure every step
    names = ("et_nominal", "et_perturbed", "et_perturbed_box", f"et_perturbed_{other}")
    for name in (*names, "self_nominal", "self_perturbed"):
        solved = logs[name].solved[:20]  # fewer in a shorter run: only the steps that ran can hold
        summary[name]["holds_in_first_20"] = int(len(solved) - np.sum(solved))
    return {
        "config": asdict(config),
        "summary": summary,
        "constants": constants.to_dict(),
        "L_Z0": constants.L_Z(0, config.horizon),
        "robust_bound": robust_bound,
        "guaranteed": bool(robust_bound >= config.disturbance_bound),
        "rho": rho,
        "tightening_radii": radii.tolist(),
        "other_tightening": {
            "tightening": other,
            "robust_bound": other_mpc.robust_bound,
            "guaranteed": bool(other_mpc.robust_bound >= config.disturbance_bound),
            "rho": other_mpc.ancillary.rho if other_mpc.ancillary is not None else None,
        },
        "logs": logs,
    }


def _save(fig: Any, path: Path) -> None:
    """Save `fig` as `path` atomically (a full disk leaves no truncated figure) and close it."""
    import matplotlib.pyplot as plt

    with atomic_output(path) as partial:
        fig.savefig(partial, dpi=130, format=path.suffix.lstrip("."))
    plt.close(fig)


def write(result: dict, out: Path) -> list[Path]:
    """Write the figures, the CSV, the JSON and the Markdown summary; return the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    logs = result["logs"]
    nominal, perturbed = logs["et_nominal"].as_arrays(), logs["et_perturbed"].as_arrays()
    paths = []

    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for log, color, label in ((logs["et_nominal"], "b", "nominal"), (logs["et_perturbed"], "r", "perturbed")):
        distance = [log.initial_distance, *log.distance]
        ax.semilogy(range(len(distance)), distance, color=color, label=label)
    ax.set_xlabel("time step")
    ax.set_ylabel(r"dist $= \|x - x_{desired}\|$ (positions and velocities)")
    ax.set_title("Fig. 1: event-triggered NMPC (24a)/(24b), 2-link arm")
    ax.legend()
    fig.tight_layout()
    paths.append(out / "fig1_distance.png")
    _save(fig, paths[-1])

    fig, axes = plt.subplots(2, 1, figsize=(6.4, 3.8), sharex=True)
    for ax, arrays, color, label in (
        (axes[0], nominal, "b", "nominal"),
        (axes[1], perturbed, "r", "perturbed"),
    ):
        steps = np.arange(len(arrays["solved"]))
        ax.vlines(steps[arrays["solved"]], 0, 1, color=color, linewidth=1)
        ax.set_ylim(-0.1, 1.1)
        ax.set_yticks([0, 1])
        ax.set_ylabel(label)
    axes[1].set_xlabel("time step")
    axes[0].set_title("Fig. 2: triggering instants (1 = solve, 0 = hold)")
    fig.tight_layout()
    paths.append(out / "fig2_triggers.png")
    _save(fig, paths[-1])

    sigma = result["config"]["sigma"]
    fig, axes = plt.subplots(1, 2, figsize=(9.6, 3.6), sharey=True)
    for ax, name, title in (
        (axes[0], "et_perturbed", "plan-local constants"),
        (axes[1], "et_perturbed_box", "constants over X x U"),
    ):
        arrays = logs[name].as_arrays()
        steps = np.arange(len(arrays["lhs_24a"]))
        ax.semilogy(steps, np.maximum(arrays["lhs_24a"], 1e-300), "r-", label=r"$L_{Z_j} e_j$")
        ax.semilogy(steps, np.maximum(sigma * arrays["sum_24a"], 1e-300), "k--", label=r"$S_j$")
        ax.set_xlabel("time step")
        ax.set_title(title)
    axes[0].set_ylabel("the two sides of (24a)")
    axes[0].legend()
    fig.suptitle(f"(24a) in the perturbed run (sigma = {sigma:g}): hold iff red <= black")
    fig.tight_layout()
    paths.append(out / "fig3_rule_terms.png")
    _save(fig, paths[-1])

    paths.append(out / "paper_example.csv")
    with atomic_output(paths[-1]) as partial, open(partial, "w", newline="") as handle:
        writer = csv.writer(handle)
        columns = ["distance", "solved", "stage_cost", "prediction_error", "ratio_24a", "ratio_24b"]
        writer.writerow(["step", *[f"{c}_{run}" for run in ("nominal", "perturbed") for c in columns]])
        for k in range(len(nominal["distance"])):
            row = [k]
            for arrays in (nominal, perturbed):
                row += [arrays[c][k] if k < len(arrays[c]) else "" for c in columns]
            writer.writerow(row)

    serialisable = {k: v for k, v in result.items() if k != "logs"}
    paths.append(out / "paper_example.json")
    write_atomic(paths[-1], json.dumps(json_safe(serialisable), indent=2, allow_nan=False))
    paths.append(out / "paper_example.md")
    write_atomic(paths[-1], markdown(result))
    return paths


def markdown(result: dict) -> str:
    """The summary table in Markdown."""
    s = result["summary"]
    c = result["constants"]
    lines = [
        "| run | solves | measurements | holds in the first 20 steps | solves saved vs periodic | "
        "closed-loop cost | cost ratio | ultimate bound | violations | solve time mean (ms) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    other = result["other_tightening"]["tightening"]
    names = ("et_nominal", "self_nominal", "periodic_nominal", "et_perturbed", "self_perturbed")
    names += ("et_perturbed_box", "periodic_perturbed")
    for name in (*names, f"et_perturbed_{other}", f"periodic_perturbed_{other}"):
        row = s[name]
        saved = f"{row['solves_saved_pct']:.0f} %" if "solves_saved_pct" in row else "-"
        ratio = f"{row['cost_ratio']:.4f}" if "cost_ratio" in row else "-"
        lines.append(
            f"| {name.replace('_', ' ')} | {row['solves']} | {row.get('measurements', row['steps'])} | "
            f"{row.get('holds_in_first_20', '-')} | {saved} | {row['cost']:.4f} | {ratio} | "
            f"{row['ultimate_bound']:.2e} | {row['violations']} | {1e3 * row['solve_time_mean']:.2f} |"
        )
    lines += [
        "",
        f"Constants ({c['region']} region, safety factor {c['safety_factor']}): L_fd = {c['L_fd']:.3g}, "
        f"L_V = {c['L_V']:.3g}, L_c = {c['L_c']:.3g}, alpha = lambda_min(Q) = {c['alpha_cost']:.3g}; "
        f"L_Z0 = {result['L_Z0']:.3g}.",
        "",
        robustness(result),
        "",
        robustness(
            {**result, **result["other_tightening"], "config": {**result["config"], "tightening": other}}
        )
        + f" (the rows `... perturbed {other}`)",
    ]
    return "\n".join(lines) + "\n"


def robustness(result: dict) -> str:
    """One line: the tightening, its robust-feasibility bound next to the disturbance bound, the verdict."""
    config = result["config"]
    bound, gamma = result["robust_bound"], config["disturbance_bound"]
    how = (
        "Lipschitz radii"
        if config["tightening"] == "lipschitz"
        else f"feedback tube, rho = {result['rho']:.4f}"
    )
    verdict = "recursive feasibility guaranteed (estimate)" if bound >= gamma else "guarantee void"
    return (
        f"Tightening: {how}; estimated robust-feasibility bound {bound:.3g}, disturbance bound of the "
        f"perturbed run {gamma:g}: {verdict}."
    )


def json_safe(value: Any) -> Any:
    """`value` for strict JSON (`NaN` is not JSON).

    `nan` (e.g. `L_E`, not estimated in discrete time) becomes `null`, `+-inf` the strings `"inf"` /
    `"-inf"`, numpy values Python ones.
    """
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray | np.generic):
        return json_safe(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


def main(argv: list[str] | None = None) -> dict:
    """Run the example and write its outputs."""
    parser = argparse.ArgumentParser(
        prog="etmpc paper", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("results/paper"), help="output folder")
    parser.add_argument("--seed", type=int, default=PaperExample.seed, help="seed of the perturbed run")
    parser.add_argument(
        "--steps",
        type=int,
        default=None,
        help=f"steps per run (default {PaperExample.steps}; 40 with --quick)",
    )
    parser.add_argument("--sigma", type=float, default=PaperExample.sigma, help="the rule's sigma")
    parser.add_argument("--bound", type=float, default=PaperExample.disturbance_bound, help="gamma_d")
    parser.add_argument(
        "--tightening",
        choices=TIGHTENINGS,
        default=PaperExample.tightening,
        help="the NMPC's tightening: the paper's Lipschitz radii, or the ancillary-feedback tube",
    )
    parser.add_argument("--quick", action="store_true", help="40 steps unless --steps (a smoke test)")
    parser.add_argument(
        "--video", action="store_true", help="also write the perturbed run per agent as GIFs into OUT/video"
    )
    args = parser.parse_args(argv)
    if args.steps is None:  # an explicit --steps wins over --quick
        args.steps = 40 if args.quick else PaperExample.steps
    if not (0 < args.sigma < 1):
        parser.error(f"--sigma must be in (0, 1), got {args.sigma}")
    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    if not (math.isfinite(args.bound) and args.bound >= 0):
        parser.error(f"--bound must be finite and >= 0, got {args.bound}")
    output_dir(args.out)  # before the runs, not after them
    config = PaperExample(
        steps=args.steps,
        seed=args.seed,
        sigma=args.sigma,
        disturbance_bound=args.bound,
        tightening=args.tightening,
    )
    result = run(config)
    paths = write(result, args.out)
    if args.video:  # periodic NMPC and the paper's rule on the perturbed run's seed
        from benchmarks.video import episode_videos

        videos = episode_videos(["periodic:1", f"et:{config.sigma}"], args.out / "video", config=config)
        paths = [*paths, *videos.values()]
    print(markdown(result))
    s = result["summary"]
    for run_name in ("nominal", "perturbed"):
        et, periodic = s[f"et_{run_name}"], s[f"periodic_{run_name}"]
        own = s[f"self_{run_name}"]
        print(
            f"{run_name}: event-triggered {et['solves']} solves vs periodic {periodic['solves']} "
            f"({et['solves_saved_pct']:.0f} % saved), cost {et['cost']:.4f} vs {periodic['cost']:.4f}, "
            f"ultimate bound {et['ultimate_bound']:.2e}; self-triggered {own['solves']} solves and "
            f"{own['measurements']} measurements, cost {own['cost']:.4f}, ultimate bound "
            f"{own['ultimate_bound']:.2e}"
        )
    ratios = np.asarray(result["logs"]["et_perturbed"].ratio_24a)
    finite = ratios[np.isfinite(ratios) & (ratios > 0)]
    if len(finite):
        print(
            "perturbed: (24a) would hold only with sigma >= L_Zj e_j / (alpha sum): "
            f"median {np.median(finite):.3g}, smallest {finite.min():.3g} (sigma must be < 1)"
        )
    print("wrote " + ", ".join(str(p) for p in paths))
    if not math.isfinite(s["et_nominal"]["final_distance"]):
        raise SystemExit("the nominal run diverged")
    return result


if __name__ == "__main__":
    main()
