"""``python -m tk_casadi.cli``: the same as the ``tk-casadi`` command."""

from tk_casadi.cli import main

raise SystemExit(main())
