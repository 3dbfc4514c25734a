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


def test_tutorial_links_point_at_pages_of_the_site():
    """The hook rewrites repository links (``../transfer.md``, ``mpc_gp.py``) of tutorial
    pages to the site's directory URLs; each rewritten link resolves to a built page."""
    import importlib.util
    import re
    from pathlib import PurePosixPath
    from types import SimpleNamespace

    spec = importlib.util.spec_from_file_location("docs_hooks", ROOT / "docs" / "hooks.py")
    hooks = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hooks)
    page = SimpleNamespace(file=SimpleNamespace(src_uri="tutorials/transfer_cartpole.py"))
    html = ('<a href="../transfer.md">t</a> <a href="mpc_gp.py">m</a> '
            '<a href="../pilco_engine.md#numbers">n</a> <a href="https://x.org/a.md">x</a>')
    out = hooks.on_page_content(html, page, {"use_directory_urls": True}, None)
    assert out == ('<a href="../../transfer/">t</a> <a href="../mpc_gp/">m</a> '
                   '<a href="../../pilco_engine/#numbers">n</a> '
                   '<a href="https://x.org/a.md">x</a>')
    other = SimpleNamespace(file=SimpleNamespace(src_uri="transfer.md"))
    assert hooks.on_page_content(html, other, {"use_directory_urls": True}, None) == html
    # every link the tutorials write resolves to a page that exists in the repository
    for tut in (ROOT / "docs" / "tutorials").glob("*.py"):
        for target in re.findall(r"\]\(([^)#:]+?\.(?:md|py))", tut.read_text()):
            path = PurePosixPath("docs/tutorials") / target
            assert (ROOT / str(path)).resolve().is_file(), f"{tut.name}: {target}"
