"""`python -m benchmarks.bench`: the same as `etmpc bench`."""

from benchmarks.bench.run import main

if __name__ == "__main__":
    main()
