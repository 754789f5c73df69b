"""Demo rollout: the paper's 2-link arm under PD control with gravity compensation, rendered.

Until the paper's example (event-triggered NMPC) lands, this is the README's main job: it shows that the
environment, the disturbances and the renderer work end to end.

    python -m benchmarks.demo --out results/demo

Writes `rollout.png` (a strip of rendered frames), `distance.png` (`||x - x_goal||` per step, nominal
and perturbed) and `rollout.csv`.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import gymnasium as gym
import numpy as np
import pinocchio as pin

import etmpc_gym  # noqa: F401  (registers the environments)

# PD gains per joint (N·m/rad, N·m s/rad), scaled to the joint inertias (about 4 and 0.8 kg m^2) so that
# the discrete loop at dt = 0.05 s is well damped: KD dt / M_ii < 0.4.
KP = np.array([60.0, 15.0])
KD = np.array([25.0, 3.0])
STEPS = 100
DISTURBANCE_BOUND = 0.05  # rad/s added to the joint velocities per step, uniform in the ball


def rollout(disturbance: str, bound: float | None, seed: int, render: bool) -> tuple[np.ndarray, list]:
    """Run the PD controller; return the distances to the goal and the rendered frames."""
    env = gym.make(
        "etmpc_gym/TwoLinkArm-v0",
        disturbance=disturbance,
        disturbance_bound=bound,
        render_mode="rgb_array" if render else None,
        width=240,
        height=240,
    )
    base = env.unwrapped
    obs, info = env.reset(seed=seed)
    distances, frames = [info["distance"]], []
    model = base.robot.model
    data = model.createData()
    nq = base.robot.nq
    for step in range(STEPS):
        error = obs - base.cost.x_goal
        gravity = pin.computeGeneralizedGravity(model, data, obs[:nq])
        torque = gravity - KP * error[:nq] - KD * error[nq:]
        obs, _, terminated, truncated, info = env.step(torque)
        distances.append(info["distance"])
        if render and step % 10 == 0:
            frames.append(env.render())
        if terminated or truncated:
            break
    env.close()
    return np.array(distances), frames


def main(argv: list[str] | None = None) -> None:
    """Run the demo and write its outputs."""
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, default=Path("results/demo"), help="output folder")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:
        raise SystemExit(
            "the demo writes figures: install the 'plots' extra (pip install -e '.[plots]')"
        ) from err

    nominal, frames = rollout("none", None, args.seed, render=True)
    perturbed, _ = rollout("uniform", DISTURBANCE_BOUND, args.seed, render=False)
    args.out.mkdir(parents=True, exist_ok=True)
    plt.imsave(args.out / "rollout.png", np.concatenate(frames, axis=1))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(nominal, "b-", label="nominal")
    ax.plot(perturbed, "r-", label=f"perturbed (uniform, bound {DISTURBANCE_BOUND})")
    ax.set_xlabel("time step")
    ax.set_ylabel(r"$\|x - x_{goal}\|$")
    ax.legend()
    fig.tight_layout()
    fig.savefig(args.out / "distance.png", dpi=120)
    with open(args.out / "rollout.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["step", "distance_nominal", "distance_perturbed"])
        for k in range(min(len(nominal), len(perturbed))):
            writer.writerow([k, nominal[k], perturbed[k]])
    print(f"final distance: nominal {nominal[-1]:.2e}, perturbed {perturbed[-1]:.2e}")
    print(f"wrote {args.out / 'rollout.png'}, {args.out / 'distance.png'}, {args.out / 'rollout.csv'}")


if __name__ == "__main__":
    main()
