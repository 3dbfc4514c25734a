"""Transfer from several cart-pole sources at once; the same as ``tk-casadi study multi_source``.

The configuration is :func:`tk_casadi.study.catalog.multi_source` (sources at pole 0.25,
0.5 and 1.0 kg, targets 1.5 and 2.0 kg, the rows and budgets); the runner is
:func:`tk_casadi.study.run_study`. See docs/transfer.md ("Several sources at once").

    python studies/multi_source.py --quick                  # CI size
    python studies/multi_source.py --seeds 10 --workers 2   # the comparison (many hours)
"""

from __future__ import annotations

from tk_casadi.cli.study import main_for


def main(argv: list[str] | None = None) -> int:
    """Run the study with the options of ``tk-casadi study multi_source``."""
    return main_for("multi_source", argv)


if __name__ == "__main__":
    raise SystemExit(main())
