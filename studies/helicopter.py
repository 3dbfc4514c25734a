"""The paper's helicopter study; the same as ``tk-casadi study helicopter``.

The configuration is :func:`tk_casadi.study.catalog.helicopter` (targets, algorithms, seeds,
budgets, the paper's numbers, the settings chosen where the paper is silent); the runner is
:func:`tk_casadi.study.run_study`. See docs/studies.md.

    python studies/helicopter.py --quick                 # CI size, well under a minute
    python studies/helicopter.py --seeds 5 --workers 2   # the full study (hours)
    python studies/helicopter.py --scheduler tcp://HOST:8786
"""

from __future__ import annotations

from tk_casadi.cli.study import main_for


def main(argv: list[str] | None = None) -> int:
    """Run the study with the options of ``tk-casadi study helicopter``."""
    return main_for("helicopter", argv)


if __name__ == "__main__":
    raise SystemExit(main())
