"""Search settings on the learner's small task, over many seeds (issue 22).

Run ``python -m benchmarks.bench_small_task`` from the repository root. The task is the
learner tests' integrator (``tests.tk_casadi.test_learner.Integrator``: ``x' = x + 0.2 u``
from ``x ~ N(-1, 0.1^2)``, reward peaked at 0, 15-step episodes), learned as
``test_the_loop_learns_a_small_task_for_every_seed`` does: one random episode, one GP
fit, one search of a linear policy (40 IPOPT iterations), one controlled episode. A seed
*fails* when the controlled episode's last five states are not all within 0.1 of the
target, or its reward does not beat the random episode's by 2.

For each ``--settings`` entry it prints the failing seeds, the worst final distance, and
in how many searches the fallback solve (``SearchOptions.fallback_below``) won or ran. A
slow-converging search setting shows here within minutes, where the cart-pole needs ten
seeds of whole runs.

    python -m benchmarks.bench_small_task                        # defaults, 100 seeds
    python -m benchmarks.bench_small_task --settings default init-val-1e3 --seeds 100
    python -m benchmarks.bench_small_task --quick                # CI size, no claim
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402

import numpy as np  # noqa: E402

from tests.tk_casadi.test_learner import ARRIVED, Integrator, arrived  # noqa: E402
from tk_casadi.gp import GPFitOptions  # noqa: E402
from tk_casadi.learner import Learner, LearnerOptions  # noqa: E402
from tk_casadi.search import SearchOptions  # noqa: E402

#: ``--settings``: changes of the search defaults
SETTINGS = {"default": {},
            "no-fallback": {"fallback_below": 0.0},
            "init-val-1e3": {"lbfgs_init_val": 1e3},
            "init-val-100": {"lbfgs_init_val": 100.0}}


def run_seed(seed: int, search: SearchOptions) -> tuple[float, bool, float, str]:
    """(final distance, failed, controlled - random reward, search status) of one seed."""
    plant = Integrator()
    opts = LearnerOptions(episodes=1, policy="linear", gp=GPFitOptions(max_iter=50),
                          search=search)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        log = Learner(plant, opts).run(np.random.default_rng(seed))
    random_episode, controlled = log.records
    d = arrived(plant, controlled.states)
    gain = controlled.reward - random_episode.reward
    return d, bool(d >= ARRIVED or gain <= 2.0), gain, controlled.search_status


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--settings", nargs="+", choices=tuple(SETTINGS), default=["default"])
    ap.add_argument("--seeds", type=int, default=100, help="seeds 0 .. N-1")
    ap.add_argument("--max-iter", type=int, default=40)
    ap.add_argument("--quick", action="store_true", help="CI size (3 seeds), no claim")
    args = ap.parse_args(argv)
    seeds = 3 if args.quick else args.seeds
    if seeds < 1:
        ap.error(f"--seeds must be >= 1, got {seeds}")
    print("| settings | seeds | failed | failing seeds (final distance) | worst distance | "
          "won by the fallback | CPU s |")
    print("| --- " * 7 + "|")
    for name in args.settings:
        search = dataclasses.replace(SearchOptions(max_iter=args.max_iter, max_wall_time=1e9),
                                     **SETTINGS[name])
        c0 = time.process_time()
        out = [run_seed(s, search) for s in range(seeds)]
        fails = [(s, d) for s, (d, f, _, _) in enumerate(out) if f]
        won = sum("fallback" in st for *_, st in out)
        print(f"| {name} | {seeds} | {len(fails)} | "
              f"{', '.join(f'{s} ({d:.3f})' for s, d in fails) or '-'} | "
              f"{max(d for d, *_ in out):.3f} | {won} | {time.process_time() - c0:.1f} |",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
