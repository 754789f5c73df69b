"""`etmpc`: one command line for the paper's example, the comparison, the benchmarks and training.

    etmpc paper       the paper's example (Fig. 1, Fig. 2), event-triggered vs periodic NMPC
    etmpc compare     agents x robots x disturbances x seeds (process pool or Ray)
    etmpc bench       the versioned benchmark etmpc-bench-v1: any trigger (a built-in spec or
                      package.module:factory) scored against periodic NMPC; --compare A.json B.json
    etmpc rules       the paper's rules under disturbance: targets per seed, constants x sigma x (dt, N)
    etmpc speed       NMPC solver speed per robot and backend (--slow: with ipopt on Panda and do-mpc;
                      --qp: QP solvers and RTI; --overhead: the trigger's plan analysis and cost check)
    etmpc throughput  environment steps per second, against MuJoCo's Reacher-v5
    etmpc train       learned triggers (PPO, A2C, DQN) with stable-baselines3, and the solve-penalty sweep
    etmpc falsify     try to break the guarantees: adversarial and worst-case disturbances, violations counted
    etmpc selftrigger self-triggered NMPC: solves and measurements saved, cost and ultimate bound

Every subcommand takes `--help`, `--out DIR`, `--seed` and `--quick` (small and fast, for smoke tests),
writes its results (CSV, JSON, PNG figures, a Markdown summary) into the out folder and prints where.
Bad input (an unknown environment, agent or robot, an invalid value, a factory that raises) exits with code
2 and a message that names the valid choices, and so does an output that cannot be written (a read-only
folder, a full disk): one line, no traceback. `docs/cli.md` says how runs are named, resumed and reused.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from etmpc_gym import installation
from etmpc_gym.cache import UnsafeCacheError

__all__ = ["COMMANDS", "main"]

#: Subcommand -> (module whose `main(argv)` runs it, one-line help).
COMMANDS: dict[str, tuple[str, str]] = {
    "paper": ("benchmarks.paper_example", "the paper's example: Fig. 1, Fig. 2, solves and costs"),
    "compare": ("benchmarks.compare", "compare agents across robots, disturbances and seeds"),
    "bench": ("benchmarks.bench", "the versioned benchmark: score any trigger (yours too) against NMPC"),
    "falsify": ("benchmarks.falsify", "try to break the guarantees: adversarial and worst-case disturbances"),
    "rules": ("benchmarks.rule_study", "the paper's rules under disturbance: targets and rule study"),
    "speed": ("benchmarks.speed", "NMPC solver speed per robot and backend (--slow: against do-mpc)"),
    "throughput": ("benchmarks.speed.throughput", "environment steps per second, against Reacher-v5"),
    "train": ("benchmarks.train_trigger", "train learned triggers (PPO, A2C, DQN) with stable-baselines3"),
    "curve": ("benchmarks.learning_curve", "a trained run's learning curve (CSV and figure) from its logs"),
    "selftrigger": ("benchmarks.self_trigger", "self-triggered NMPC: measurements and solves saved, bounds"),
    "leaderboard": ("benchmarks.leaderboard", "a self-contained index.html leaderboard from bench's results"),
    "video": ("benchmarks.video", "one episode per agent as a GIF or MP4, with the solve instants marked"),
}


def main(argv: list[str] | None = None) -> int:
    """Dispatch to a subcommand; return the exit code (0 ok, 2 bad input)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="etmpc", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    commands = parser.add_subparsers(dest="command", metavar="{" + ",".join(COMMANDS) + "}")
    for name, (_, summary) in COMMANDS.items():
        commands.add_parser(name, help=summary, add_help=False)  # the subcommand parses its own options
    args, rest = parser.parse_known_args(argv[:1])
    if args.command is None:
        parser.print_help()
        return 2
    try:  # another distribution's `agents` or `benchmarks` in this environment: say so, do not crash
        for name in installation.TOP_LEVEL_PACKAGES:
            installation.require(name)
    except ImportError as err:
        return _fail(args.command, str(err))
    module = importlib.import_module(COMMANDS[args.command][0])
    try:
        module.main(rest + argv[1:])
    except SystemExit as exit_:
        return int(exit_.code or 0) if not isinstance(exit_.code, str) else _fail(args.command, exit_.code)
    except (ValueError, FileNotFoundError, NotADirectoryError, UnsafeCacheError) as err:
        return _fail(args.command, str(err))
    except OSError as err:  # a full disk, a folder that cannot be written: the machine's, not a bug
        where = f" ({err.filename})" if err.filename else ""
        return _fail(args.command, f"{err.strerror or err}{where}")
    except Exception as err:
        import gymnasium

        if isinstance(err, gymnasium.error.Error):  # e.g. an unknown environment id
            return _fail(args.command, str(err))
        raise
    return 0


def _fail(command: str, message: str) -> int:
    print(f"etmpc {command}: error: {message}", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
