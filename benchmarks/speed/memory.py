"""Memory of a process and its descendants (Linux `/proc`), for the solver-speed benchmark.

`tree_rss_mb` adds the resident memory of a process and all its descendants (a C compiler's `gcc`, `cc1`,
`as`, `ld`); `TreeMemorySampler` samples it in a thread and keeps the peak. `peaks_mb` is the `getrusage`
view, kept beside it: on Linux a child's `ru_maxrss` starts from the RSS it inherits at fork, so the
children's figure is never below the parent's and their sum is a loose upper bound only.
"""

from __future__ import annotations

import os
import threading

__all__ = ["TreeMemorySampler", "peaks_mb", "rss_mb", "tree_rss_mb"]


def rss_mb() -> float:
    """Resident memory of this process (MB), from `/proc/self/status`."""
    with open("/proc/self/status") as status:
        line = next(line for line in status if line.startswith("VmRSS:"))
    return int(line.split()[1]) / 1024


def peaks_mb() -> dict[str, float]:
    """Peak RSS (MB) of this process and of its largest waited-for descendant (Linux: KB units)."""
    import resource

    return {
        "peak_self_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "peak_children_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024,
    }


def tree_rss_mb() -> float:
    """Resident memory (MB) of this process plus all its descendants (the C compiler's processes), now."""
    me, parents, pages = os.getpid(), {}, {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as stat:
                fields = stat.read().rsplit(")", 1)[1].split()
        except OSError:  # the process ended meanwhile
            continue
        parents[int(entry)], pages[int(entry)] = int(fields[1]), int(fields[21])  # ppid, rss
    total, frontier = pages.get(me, 0), [me]
    while frontier:
        children = [pid for pid, ppid in parents.items() if ppid in frontier]
        total += sum(pages[pid] for pid in children)
        frontier = children
    return total * os.sysconf("SC_PAGE_SIZE") / 2**20


class TreeMemorySampler:
    """Samples `tree_rss_mb` in a thread every `period` seconds; `peak_mb` is the largest sample."""

    def __init__(self, period: float = 0.01) -> None:
        self.period = period
        self.peak_mb = 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak_mb = max(self.peak_mb, tree_rss_mb())
            self._stop.wait(self.period)

    def __enter__(self) -> TreeMemorySampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
