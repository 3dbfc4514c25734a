"""Timing helpers shared by the benchmarks.

:data:`CLOCK` is ``time.process_time`` (CPU time of the single-threaded benchmark process)
unless a benchmark's ``--wall`` swaps in ``time.perf_counter``: on the shared 2-core machine
other jobs time-slice a benchmark, which inflates wall times by up to 2x at random, but not
CPU times.
"""

from __future__ import annotations

import time

import numpy as np

#: the clock of :func:`best_time`, one slot so that ``--wall`` can replace it
CLOCK = [time.process_time]


def best_time(fn, repeat: int) -> float:
    """Smallest time of ``repeat`` calls (seconds) on :data:`CLOCK`."""
    clock = CLOCK[0]
    best = np.inf
    for _ in range(repeat):
        t = clock()
        fn()
        best = min(best, clock() - t)
    return best

