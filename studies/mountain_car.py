"""The paper's mountain car study; the same as ``tk-casadi study mountain_car``.

The configuration is :func:`tk_casadi.study.catalog.mountain_car` (targets, algorithms, seeds,
budgets, the paper's numbers, the settings chosen where the paper is silent); the runner is
:func:`tk_casadi.study.run_study`. See docs/studies.md.

    python studies/mountain_car.py --quick                 # CI size, well under a minute
    python studies/mountain_car.py --seeds 5 --workers 2   # the full study (hours)
    python studies/mountain_car.py --scheduler tcp://HOST:8786
"""

from __future__ import annotations

from tk_casadi.cli.study import main_for


def main(argv: list[str] | None = None) -> int:
    """Run the study with the options of ``tk-casadi study mountain_car``."""
    return main_for("mountain_car", argv)


if __name__ == "__main__":
    raise SystemExit(main())
