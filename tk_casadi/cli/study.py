"""The ``tk-casadi study`` command: run one of the paper's studies (or part of it).

    tk-casadi study NAME [--seeds N] [--algorithms A ...] [--targets T ...] [--workers N]
                         [--scheduler tcp://HOST:PORT] [--out DIR] [--quick] [--extend]
                         [--report-only]

NAME is one of :data:`tk_casadi.study.catalog.STUDIES`. The default folder is
``results/<NAME>`` (``results/<NAME>_quick`` with ``--quick``). The scripts in
``studies/`` call :func:`main_for` with their study's name.
"""

from __future__ import annotations

import argparse
import sys

__all__ = ["add_commands", "add_study_arguments", "main_for", "study_from_args"]


def add_study_arguments(p: argparse.ArgumentParser, with_name: bool = True) -> None:
    """The options of ``tk-casadi study`` (and of the scripts in ``studies/``)."""
    from tk_casadi.study.catalog import STUDIES

    if with_name:
        p.add_argument("name", metavar="NAME", help=f"one of {', '.join(STUDIES)}")
    p.add_argument("--seeds", type=int, default=None, metavar="N",
                   help="seeds 0..N-1 (default: the study's, five)")
    p.add_argument("--algorithms", nargs="+", default=None, metavar="A",
                   help="algorithm names (default: the paper's eight rows)")
    p.add_argument("--targets", nargs="+", default=None, metavar="T",
                   help="target names (default: all of the study's)")
    p.add_argument("--episodes", type=int, default=None, metavar="N",
                   help="controlled target episodes per run after the first (default: "
                        "the study's; another count is another configuration)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="local worker processes (default: one per core)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="run on this Dask distributed scheduler instead")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="study folder (default results/NAME, results/NAME_quick)")
    p.add_argument("--quick", action="store_true",
                   help="CI size: one seed, tiny budgets, no claim")
    p.add_argument("--extend", action="store_true",
                   help="accept a folder made by another configuration of the study")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing; tables and report of the runs on disk (changes "
                        "no result; the folder must hold a study)")


def study_from_args(args):
    """The StudyConfig the parsed options ask for (OptionError for bad names)."""
    from tk_casadi.errors import OptionError
    from tk_casadi.study.catalog import get_study

    config = get_study(args.name, quick=args.quick)
    if args.seeds is not None and args.seeds < 1:
        raise OptionError(f"--seeds must be >= 1, got {args.seeds}")
    if args.workers is not None and args.workers < 1:
        raise OptionError(f"--workers must be >= 1, got {args.workers}")
    if args.workers is not None and args.scheduler is not None:
        raise OptionError("--workers is for local processes; with --scheduler the Dask "
                          "cluster's workers run the study")
    if args.episodes is not None and args.episodes < 1:
        raise OptionError(f"--episodes must be >= 1, got {args.episodes}")
    config = config.select(seeds=None if args.seeds is None else range(args.seeds),
                           algorithms=args.algorithms, targets=args.targets)
    return config if args.episodes is None else config.with_episodes(args.episodes)


def _cmd_study(args) -> int:
    from tk_casadi.study.runner import run_study

    config = study_from_args(args)
    out = args.out or f"results/{config.name}"
    result = run_study(config, out, workers=args.workers, scheduler=args.scheduler,
                       extend=args.extend, report_only=args.report_only)
    print(f"tables: {result.outputs.get('table_md')}, {result.outputs.get('table_csv')}; "
          f"report: {result.outputs.get('report')}")
    if result.failed:
        print(f"{len(result.failed)} run(s) failed: {', '.join(result.failed)}",
              file=sys.stderr)
        return 1
    return 0


def main_for(name: str, argv: list[str] | None = None) -> int:
    """Entry point of ``studies/<name>.py``: ``tk-casadi study <name>`` with the same
    options."""
    from tk_casadi.cli.common import REPORTED_ERRORS, limit_blas_threads

    limit_blas_threads()
    p = argparse.ArgumentParser(prog=f"studies/{name}.py",
                                description=f"the {name} study (tk-casadi study {name})")
    add_study_arguments(p, with_name=False)
    args = p.parse_args(argv)
    args.name = name
    try:
        return _cmd_study(args)
    except REPORTED_ERRORS as exc:
        print(f"{p.prog}: error: {str(exc).strip().splitlines()[0]}", file=sys.stderr)
        return 2


def add_commands(sub) -> dict:
    """Add ``study`` to the argparse sub-parsers; return its handler by name."""
    p = sub.add_parser("study", help="run a study of the paper (Tables 1-3, Figures 2-4) "
                                     "on local processes or a Dask cluster")
    add_study_arguments(p)
    return {"study": _cmd_study}
