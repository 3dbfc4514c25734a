"""The paper's cartpole study; the same as ``tk-casadi study cartpole``.

The configuration is :func:`tk_casadi.study.catalog.cartpole` (targets, algorithms, seeds,
budgets, the paper's numbers, the settings chosen where the paper is silent); the runner is
:func:`tk_casadi.study.run_study`. See docs/studies.md.

    python studies/cartpole.py --quick                 # CI size, well under a minute
    python studies/cartpole.py --seeds 5 --workers 2   # the full study (hours)
    python studies/cartpole.py --scheduler tcp://HOST:8786
"""

from __future__ import annotations

from tk_casadi.cli.study import main_for


def main(argv: list[str] | None = None) -> int:
    """Run the study with the options of ``tk-casadi study cartpole``."""
    return main_for("cartpole", argv)


if __name__ == "__main__":
    raise SystemExit(main())
