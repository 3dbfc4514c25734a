"""The documentation site builds with ``mkdocs build --strict``.

Needs the ``docs`` extra (mkdocs-material, mkdocstrings[python], mkdocs-jupyter, jupytext);
skipped without it, so CI must install that extra for this check to run. The tutorials
are rendered without being executed here (``TK_CASADI_DOCS_EXECUTE=false``): their runs
are checked by ``tests/test_tutorials.py``; ``TK_CASADI_QUICK=1 mkdocs build --strict``
builds the site with their outputs.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_site_builds_strictly(tmp_path):
    for module in ("mkdocs", "material", "mkdocstrings_handlers.python", "mkdocs_jupyter",
                   "jupytext"):
        pytest.importorskip(module)
    env = dict(os.environ, TK_CASADI_DOCS_EXECUTE="false", NO_MKDOCS_2_WARNING="1",
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT),
                                                        os.environ.get("PYTHONPATH")])))
    run = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "-f",
                          str(ROOT / "mkdocs.yml"), "-d", str(tmp_path / "site")],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-4000:]
    site = tmp_path / "site"
    for page in ("index.html", "export/index.html", "api/export/index.html",
                 "tutorials/mpc_gp/index.html", "architecture/index.html"):
        assert (site / page).is_file(), page
    api = (site / "api" / "export" / "index.html").read_text()
    assert "ExportBundle" in api and "read_run" in api  # docstrings were collected
