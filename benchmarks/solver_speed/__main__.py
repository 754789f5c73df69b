"""`python -m benchmarks.solver_speed`: the same as `etmpc speed`."""

from benchmarks.solver_speed.run import main

if __name__ == "__main__":
    main()
