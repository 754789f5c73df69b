"""Plain stable-baselines3 PPO on a trigger environment: steps per second by threads and environments.

The table of `docs/learned.md` ("Plain stable-baselines3 on a trigger environment").

    python -m benchmarks.plain_sb3 [--steps 1024] [--rounds 3] [--env etmpc_gym/TwoLinkArmTrigger-v0]

Each round runs every setup once, in turn (interleaved, so that a change of the machine's load hits all of
them); the table gives the median over the rounds and every round. Needs the 'rl' extra.
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings


def rate(env_id: str, threads: int, n_envs: int, steps: int) -> float:
    """Training steps per second of `PPO("MlpPolicy")` on `n_envs` environments, `threads` torch threads."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env

    import etmpc_gym  # noqa: F401  (registers the environments)

    torch.set_num_threads(threads)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        env = make_vec_env(env_id, n_envs=n_envs, seed=0)
        model = PPO("MlpPolicy", env, n_steps=max(256 // n_envs, 16), batch_size=64, seed=0, verbose=0)
        model.learn(256)  # the NMPC's build and the first solves are not what is measured
        start = time.perf_counter()
        model.learn(steps)
        seconds = time.perf_counter() - start
    env.close()
    return steps / seconds


def main(argv: list[str] | None = None) -> dict[str, list[float]]:
    """Measure and print the table."""
    from benchmarks.checks import require_rl

    parser = argparse.ArgumentParser(prog="python -m benchmarks.plain_sb3", description=__doc__)
    parser.add_argument("--env", default="etmpc_gym/TwoLinkArmTrigger-v0")
    parser.add_argument("--steps", type=int, default=1024, help="measured training steps per run")
    parser.add_argument("--rounds", type=int, default=3, help="interleaved rounds")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.rounds < 1:
        raise ValueError("--steps and --rounds must be >= 1")
    require_rl("benchmarks.plain_sb3")
    import torch

    default = torch.get_num_threads()
    setups = {
        f"torch's default threads ({default}), 1 environment": (default, 1),
        "1 thread, 1 environment": (1, 1),
        "1 thread, 4 environments (DummyVecEnv)": (1, 4),
    }
    rates: dict[str, list[float]] = {name: [] for name in setups}
    for _ in range(args.rounds):
        for name, (threads, n_envs) in setups.items():
            rates[name].append(rate(args.env, threads, n_envs, args.steps))
    print("| setup | steps/s (median) | rounds |")
    print("|---|---|---|")
    for name, values in rates.items():
        rounds = ", ".join(f"{v:.0f}" for v in values)
        print(f"| {name} | {statistics.median(values):.0f} | {rounds} |")
    return rates


if __name__ == "__main__":
    main()
