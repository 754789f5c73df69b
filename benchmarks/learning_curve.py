"""A training run's learning curve: `etmpc curve RUN [RUN ...]`.

Reads what `etmpc train` (`agents.learned.train`) writes into a run folder: the TensorBoard scalars of the
rollouts (`tb/`: the mean training-episode reward `rollout/ep_rew_mean`, solves per episode
`rollout/ep_solves`, closed-loop cost per episode `rollout/ep_cost`, each with its wall time) and the
held-out evaluations (`eval/evaluations.npz`: the mean reward of the evaluation episodes at each
evaluation). Writes, per run, `learning_curve.csv` (one row per logged rollout: timesteps, minutes since
the first rollout, the three rollout means, and the held-out evaluation's mean reward at the rollouts where
one ran) and a figure `learning_curve.png` beside it (reward and solves per episode against the timesteps,
with the elapsed minutes on the top axis), and prints a short table.

    etmpc curve runs/ppo_ur5/ppo_p0.001
    python -m benchmarks.learning_curve runs/ppo_ur5/ppo_p0.001 --out results/curve

A run folder is the one that holds `tb/` (for a sweep, `OUT/ALGO_pPENALTY`).
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.sweep import atomic_output

__all__ = ["SCALARS", "learning_curve", "main", "read_curve"]

#: The rollout scalars of the curve: TensorBoard tag -> column.
SCALARS = {
    "rollout/ep_rew_mean": "episode_reward",
    "rollout/ep_solves": "episode_solves",
    "rollout/ep_cost": "episode_cost",
}
COLUMNS = ("timesteps", "minutes", *SCALARS.values(), "eval_reward")


def _event_files(run: Path) -> list[Path]:
    files = sorted((run / "tb").glob("**/events.out.tfevents.*")) if (run / "tb").is_dir() else []
    if not files:
        raise FileNotFoundError(
            f"{run} holds no TensorBoard log (tb/**/events.out.tfevents.*): pass the folder of one trained "
            "model (for a sweep, OUT/ALGO_pPENALTY), trained with TensorBoard logging on"
        )
    return files


def read_curve(run: str | Path) -> list[dict[str, float]]:
    """The learning curve of the run folder `run`: one row per logged rollout, columns `COLUMNS`.

    `episode_solves` and `episode_cost` are logged only at the rollouts in which an episode ended: a row
    carries the latest logged value (NaN before the first, or for an environment that reports none).
    `eval_reward` is NaN where no evaluation ran at that rollout's timestep.

    Raises:
        FileNotFoundError: `run` holds no TensorBoard log.
    """
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    run = Path(run)
    series: dict[str, dict[int, tuple[float, float]]] = {column: {} for column in SCALARS.values()}
    for path in _event_files(run):
        events = EventAccumulator(str(path), size_guidance={"scalars": 0})
        events.Reload()
        tags = set(events.Tags().get("scalars", ()))
        for tag, column in SCALARS.items():
            if tag in tags:
                for event in events.Scalars(tag):
                    series[column][int(event.step)] = (float(event.value), float(event.wall_time))
    steps = sorted(set().union(*(s.keys() for s in series.values())))
    if not steps:
        return []
    evaluations = _evaluations(run)
    first = min(wall for s in series.values() for _, wall in s.values())
    rows = []
    latest = dict.fromkeys(series, math.nan)
    for step in steps:
        walls = [s[step][1] for s in series.values() if step in s]
        row: dict[str, float] = {"timesteps": float(step), "minutes": (min(walls) - first) / 60.0}
        for column, values in series.items():
            if step in values:
                latest[column] = values[step][0]
            row[column] = latest[column]  # solves and cost are logged at the rollouts that ended episodes
        row["eval_reward"] = math.nan
        rows.append(row)
    # an evaluation at timestep t belongs to the first logged rollout at or after it
    logged = np.array(steps)
    for t, reward in evaluations:
        at = int(np.searchsorted(logged, t))
        if at < len(rows):
            rows[at]["eval_reward"] = reward
    return rows


def _evaluations(run: Path) -> list[tuple[int, float]]:
    path = run / "eval" / "evaluations.npz"
    if not path.exists():
        return []
    with np.load(path) as data:
        if "timesteps" not in data or "results" not in data:
            return []
        return [(int(t), float(np.mean(r))) for t, r in zip(data["timesteps"], data["results"], strict=True)]


def _figure(rows: list[dict[str, float]], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = np.array([r["timesteps"] for r in rows])
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    top.plot(steps, [r["episode_reward"] for r in rows], label="training episodes (mean)")
    evaluated = [(r["timesteps"], r["eval_reward"]) for r in rows if math.isfinite(r["eval_reward"])]
    if evaluated:
        top.plot(*zip(*evaluated, strict=True), "o", label="held-out evaluation")
    top.set_ylabel("episode reward")
    top.legend(loc="lower right")
    top.set_title(title)
    bottom.plot(steps, [r["episode_solves"] for r in rows])
    bottom.set_ylabel("solves per episode")
    bottom.set_xlabel("timesteps")
    minutes = np.array([r["minutes"] for r in rows])
    if len(steps) > 1 and np.all(np.diff(steps) > 0):
        axis = top.secondary_xaxis(
            "top",
            functions=(lambda s: np.interp(s, steps, minutes), lambda m: np.interp(m, minutes, steps)),
        )
        axis.set_xlabel("minutes")
    fig.tight_layout()
    with atomic_output(path) as partial:
        fig.savefig(partial, dpi=120, format="png")
    plt.close(fig)


def learning_curve(run: str | Path, out: str | Path | None = None, figure: bool = True) -> dict[str, Any]:
    """Write `learning_curve.csv` (and `.png`) of the run folder `run` into `out` (default: `run`).

    Returns:
        `rows` (as `read_curve`), `csv` and `png` (the paths written; `png` None without `figure`).
    """
    run = Path(run)
    rows = read_curve(run)
    if not rows:
        raise ValueError(f"{run}'s TensorBoard log has no rollout scalars ({', '.join(SCALARS)}) yet")
    out = run if out is None else Path(out)
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "learning_curve.csv"
    with atomic_output(csv_path) as partial, open(partial, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(COLUMNS))
        writer.writeheader()
        writer.writerows(rows)
    png = out / "learning_curve.png" if figure else None
    if png is not None:
        _figure(rows, run.name, png)
    return {"rows": rows, "csv": csv_path, "png": png}


def _summary(rows: list[dict[str, float]], points: int = 6) -> list[str]:
    """The rows of the held-out evaluations, else about `points` evenly spaced ones, as Markdown."""
    picks = [i for i, r in enumerate(rows) if math.isfinite(r["eval_reward"])]
    if not picks:
        picks = sorted({round(i * (len(rows) - 1) / max(points - 1, 1)) for i in range(points)})
    if len(rows) - 1 not in picks:
        picks.append(len(rows) - 1)
    lines = ["| timesteps | minutes | episode reward | solves / episode | cost / episode | evaluation |"]
    lines.append("|---|---|---|---|---|---|")
    for i in picks:
        r = rows[i]
        lines.append(
            f"| {r['timesteps']:.0f} | {r['minutes']:.1f} | {r['episode_reward']:.4g} | "
            f"{r['episode_solves']:.1f} | {r['episode_cost']:.4g} | "
            + (f"{r['eval_reward']:.4g} |" if math.isfinite(r["eval_reward"]) else "- |")
        )
    return lines


def main(argv: list[str] | None = None) -> int:
    """`etmpc curve`: write and summarise the learning curves of trained runs."""
    parser = argparse.ArgumentParser(
        prog="etmpc curve", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", type=Path, help="run folders of trained models (holding tb/)")
    parser.add_argument("--out", type=Path, default=None, help="write here instead of into each run folder")
    parser.add_argument("--no-figure", action="store_true", help="the CSV only")
    args = parser.parse_args(argv)
    for run in args.runs:
        if not run.is_dir():
            raise NotADirectoryError(f"{run} is not a folder (a run folder of `etmpc train` holds tb/)")
    for run in args.runs:
        out = None if args.out is None else args.out / run.name
        result = learning_curve(run, out, figure=not args.no_figure)
        print(f"{run}: {len(result['rows'])} rollouts")
        print("\n".join(_summary(result["rows"])))
        print(f"wrote {result['csv']}" + (f", {result['png']}" if result["png"] else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
