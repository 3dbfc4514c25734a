"""Cart-pole x2 transfer comparison: every registered algorithm, same seeds, same budgets.

A thin configuration over the study runner (:func:`tk_casadi.study.run_study`): the
``cartpole`` study of ``studies/cartpole.py`` restricted to one target, the pole
``--factor`` times as heavy as the shipped source's 0.5 kg (default 2: the paper's "2x"
column of Table 1), with all eleven registered rows (the paper's eight and the three
residual-reading variants). Every algorithm gets the same seeds, ``1 + episodes`` target
episodes and the source run's learner settings (50 RBFs, horizon 40, IPOPT iteration
budget, no wall-clock limit).

Each run is written atomically to ``<out>/runs/x2/<algorithm>_seed<k>.json`` with its
whole configuration; a finished run whose configuration matches is skipped, so an
interrupted study resumes where it stopped (runs go seed by seed).

    python studies/transfer_cartpole.py                  # 3 seeds x 11 algorithms, 1 + 8 episodes
    python studies/transfer_cartpole.py --seeds 0 1 2 3 4 --algorithms pilco tk_simple
    python studies/transfer_cartpole.py --quick          # CI size: tiny budgets, no claim
    python studies/transfer_cartpole.py --report-only    # table and plot of what is there

One worker process by default (``--workers N`` for more), each with one BLAS thread.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from tk_casadi.study import Budgets, StoredSource, Target, run_study
from tk_casadi.study.catalog import PAPER_TABLE_1, cartpole
from tk_casadi.transfer.algorithms import ALGORITHMS

QUICK_ALGORITHMS = ("pilco", "tk_simple", "tk_laza_residual")


def config(args):
    """The StudyConfig of the options."""
    base = cartpole(quick=args.quick)
    name = f"x{args.factor:g}"
    target = Target(name, "cartpole", {"pole_mass": 0.5 * args.factor}, f"{args.factor:g}x")
    algorithms = args.algorithms or (QUICK_ALGORITHMS if args.quick else tuple(ALGORITHMS))
    seeds = args.seeds[:1] if args.quick else args.seeds
    changes = {"name": "transfer_cartpole" + ("_quick" if args.quick else ""),
               "targets": (target,), "algorithms": tuple(algorithms), "seeds": tuple(seeds),
               "paper": {name: PAPER_TABLE_1[name]} if name in PAPER_TABLE_1 else {}}
    if not args.quick:
        changes["episodes"] = args.episodes
        changes["budgets"] = Budgets(max_iter=args.max_iter)
    if args.source:
        changes["source"] = StoredSource(path=args.source)
    return dataclasses.replace(base, **changes)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--episodes", type=int, default=8, help="controlled target episodes")
    ap.add_argument("--algorithms", nargs="+", default=None, choices=list(ALGORITHMS))
    ap.add_argument("--factor", type=float, default=2.0, help="target pole mass / source's")
    ap.add_argument("--max-iter", type=int, default=None,
                    help="IPOPT iterations per search (default: the source run's)")
    ap.add_argument("--source", default=None, help="source artefact (default: shipped)")
    ap.add_argument("--out", default="results/transfer_cartpole")
    ap.add_argument("--workers", type=int, default=1, help="worker processes")
    ap.add_argument("--quick", action="store_true", help="CI size (no claim)")
    ap.add_argument("--report-only", action="store_true", help="no new runs")
    args = ap.parse_args(argv)
    out = args.out + ("_quick" if args.quick else "")
    try:
        res = run_study(config(args), out, workers=args.workers,
                        report_only=args.report_only)
    except (ValueError, TypeError) as exc:
        print(f"transfer_cartpole: error: {exc}", file=sys.stderr)
        return 2
    print()
    print(res.outputs["table_md"].read_text())
    return 1 if res.failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
