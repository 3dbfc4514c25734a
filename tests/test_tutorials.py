"""Every tutorial in docs/tutorials runs at its quick size and writes its pictures."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TUTORIALS = sorted((ROOT / "docs" / "tutorials").glob("*.py"))
#: files each tutorial writes into TK_CASADI_TUTORIAL_OUT at any size
WRITES = {
    "gp_dynamics.py": [],
    "pilco_cartpole.py": ["pilco_cartpole.png", "pilco_cartpole_run.json"],
    "export_c.py": ["cartpole_export/manifest.json", "cartpole_export/c/cartpole_example"],
    "mpc_gp.py": ["mpc_gp.png", "mpc_export/manifest.json"],
}


def test_every_tutorial_is_listed_here_and_in_the_docs_nav():
    assert {p.name for p in TUTORIALS} == set(WRITES)
    nav = (ROOT / "mkdocs.yml").read_text()
    for p in TUTORIALS:
        assert f"tutorials/{p.name}" in nav, p.name


def test_tutorials_are_jupytext_percent_scripts():
    jupytext = pytest.importorskip("jupytext")
    for p in TUTORIALS:
        nb = jupytext.read(p)
        kinds = [c.cell_type for c in nb.cells]
        assert kinds[0] == "markdown" and kinds.count("code") >= 3, p.name
        assert nb.cells[0].source.startswith("# "), p.name  # a title


@pytest.mark.slow
@pytest.mark.parametrize("path", TUTORIALS, ids=lambda p: p.stem)
def test_tutorial_runs_at_quick_size(path, tmp_path):
    if path.name == "export_c.py" and shutil.which("gcc") is None:
        pytest.skip("the export tutorial compiles C with gcc")
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}  # each picks its own
    env.update(TK_CASADI_QUICK="1", TK_CASADI_TUTORIAL_OUT=str(tmp_path), MPLBACKEND="Agg",
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")])))
    run = subprocess.run([sys.executable, str(path)], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=900)
    assert run.returncode == 0, f"{path.name} failed:\n{run.stdout[-3000:]}\n{run.stderr[-3000:]}"
    for rel in WRITES[path.name]:
        assert (tmp_path / rel).is_file(), f"{path.name} did not write {rel}"
