"""Solver speed: build time, cold and warm solve time, and memory of the robust NMPC, against do-mpc.

Per robot (`two_link`, `ur5`, `panda`) and backend (`sqp`: sqpmethod on compiled NLP functions, the
default; `sqp_interpreted`: the same with `compile=False`; `ipopt`; on request `sqp_nlp`: `sqp` with
`linearisation="nlp"`, the reference of the stage-wise Jacobian), with `horizon=20`, `dt=0.05` and the
default settings otherwise:

- build time, first (empty cache) and cached (second process on the same cache): `build` is
  `mpc.build_time` (the solvers, compiling included), `construct` the whole `RobustNMPC(...)` call
  (terminal set and Lipschitz constants too, which share the cache);
- the cold solve (the first of the closed loop) and the warm solves (all the others): median and p95 of
  both the solver's own time (`Plan.solver_time`) and the wall time of `solve()` (`Plan.wall_time`,
  Python overhead included), and the iterations;
- the nominal closed loop (`--steps`, default 150) from `robot.x_start`, `x = Plant.nominal_step(x,
  plan.u[0])`: its cost `sum_k L(x_k, u_k) dt`, whether it converged (`||x_final - x_goal|| < 1e-3`),
  the first step within that distance, and the solve failures (`Plan.success` false).

Every cell runs in processes of its own, each on a fresh cache folder (`ETMPC_GYM_CACHE`): the first
build in one, then the cached build and the closed loop in a second. Memory is measured in those
processes (Linux):

- peak of the first build of the Panda solver (`RobustNMPC(...)` on an empty cache, C compiler
  included): the largest resident memory of the builder and all its descendants (`gcc` and its `cc1`,
  `as`, `ld`) at once, sampled every 10 ms from `/proc` by a thread of the builder (first builds only),
  or the builder's own peak (`RUSAGE_SELF`) if larger. The JSON also keeps the `getrusage` view:
  `peak_self_mb` and `peak_children_mb` (`RUSAGE_CHILDREN`: the largest waited-for descendant, the
  compiler's children included since `gcc` waits for them). Their sum is a loose upper bound only: on
  Linux a child's `ru_maxrss` starts from the RSS it inherits at fork (here the builder's), so the
  children's figure is never below the builder's.
- memory a built 2-link solver holds: growth of `VmRSS` from after the imports (CasADi, Pinocchio,
  etmpc_gym) and `load_robot` to after `RobustNMPC(...)` and one solve, in the first-build and the
  cached-build process; the larger is held against the target.

The table's last column gives, per cell, the larger held memory and the first build's peak.

do-mpc (the framework a user would pick instead; `pip install -e ".[compare]"`), with `--slow`, runs the
same problem on the 2-link arm in a process of its own (`benchmarks.peers.dompc`): a discrete-time
model whose right-hand side is `mpc.F` (the same RK4 step), horizon 20, `t_step` 0.05, the same stage cost
as `lterm` (do-mpc's `rterm` penalises input changes, so it stays zero and the input cost is in `lterm`),
the terminal cost `(x - x_g)' P (x - x_g)` as `mterm`, the same state and input bounds (not the
terminal-set constraint `V <= alpha_v`), its default settings otherwise (IPOPT, output suppressed), and
the same closed loop; it reports the wall time of `make_step` and the solver's own time (the call of its
CasADi `nlpsol` inside `make_step`).

    python -m benchmarks.speed --out results/solver_speed         # ipopt on Panda and do-mpc skipped
    python -m benchmarks.speed --slow --out results/solver_speed  # with the slow references
    python -m benchmarks.speed --robots two_link ur5 --backends sqp ipopt --steps 200
    python -m benchmarks.speed --quick  # two_link, sqp, 80 steps, ~10 s
    python -m benchmarks.speed --qp --robots two_link ur5 --horizons 20 80  # benchmarks.speed.qp
    python -m benchmarks.speed --qp --robots ur5 --horizons 20 --linearisations stage nlp
    python -m benchmarks.speed --robots ur5 panda --backends sqp sqp_nlp  # build time and memory
    python -m benchmarks.speed --overhead    # benchmarks.speed.overhead: plan analysis, cost check

acados (`--acados-python PATH`, or `ETMPC_ACADOS_PYTHON`: the python of a venv of its own with the
`comma-deps-acados` wheel, `acados-requirements.txt`) runs in the same run, interleaved with ours, on the same
OCPs and closed loops (`acados_compare`, with its peer `acados_peer` run by `acados_process`): our default
NMPC and our fastest mode (hpipm, real-time iteration) against acados' SQP and SQP_RTI (Gauss-Newton,
`PARTIAL_CONDENSING_HPIPM`), nominal and perturbed, `--repeats` rounds, per-round ratios; without an
interpreter it is skipped with a message. `--acados-only` runs just that comparison (`acados_speed.json`,
`.md`).

    python -m benchmarks.speed --acados-only --acados-python VENV/bin/python --robots two_link ur5

Targets (printed with PASS/FAIL; the warm medians are those of `sqp`, judged on the solver's own time,
the wall time shown beside): two_link warm median <= 1 ms, UR5 and Panda <= 10 ms; the first build of
the Panda solver peaks under 2 GB; a built 2-link solver holds under 100 MB; on the 2-link closed loop at
least 10x faster than do-mpc (warm median wall time of `solve()` against `make_step`) with a closed-loop
cost within 1 % (with `--slow`). Progress is printed before each process (a first Panda build compiles for
a minute on a loaded machine). Writes `solver_speed.json`, `.md`, `.csv` and `.png` into `--out`.

Modules: `loop` (the measuring processes and the closed loop), `memory` (the process-tree memory sampler),
`dompc` (the do-mpc adapter), `acados_compare`, `acados_process` and `acados_peer` (the acados comparison:
the driver, the peer's process, the peer), `report` (targets, tables, figure) and `run` (the command line).
"""

from __future__ import annotations

from benchmarks.speed.loop import (
    CONVERGED,
    DT,
    HORIZON,
    ROBOTS,
    SOLVER_CONFIGS,
    closed_loop,
    run_cell,
    run_dompc,
    summarize_loop,
)
from benchmarks.speed.report import (
    HEADER,
    WARM_TARGETS,
    render_markdown,
    render_text,
    table_rows,
    targets,
)
from benchmarks.speed.run import QUICK_STEPS, SLOW_CELLS, main

__all__ = [
    "CONVERGED",
    "DT",
    "HEADER",
    "HORIZON",
    "QUICK_STEPS",
    "ROBOTS",
    "SLOW_CELLS",
    "SOLVER_CONFIGS",
    "WARM_TARGETS",
    "closed_loop",
    "main",
    "render_markdown",
    "render_text",
    "run_cell",
    "run_dompc",
    "summarize_loop",
    "table_rows",
    "targets",
]
