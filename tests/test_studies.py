"""Study scripts run in CI at their --quick size."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_cartpole_swingup_quick_runs_and_resumes(tmp_path):
    out = tmp_path / "swingup"
    cmd = [sys.executable, str(ROOT / "studies" / "cartpole_swingup.py"), "--quick",
           "--out", str(out)]
    env = dict(os.environ, MPLBACKEND="Agg", MUJOCO_GL="disable")
    first = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert first.returncode == 0, first.stderr
    result = json.loads((Path(str(out) + "_quick") / "seed_0.json").read_text())
    assert len(result["rewards"]) == 2 and all(r >= 0 for r in result["rewards"])
    assert (Path(str(out) + "_quick") / "curves.png").stat().st_size > 0
    assert "| seed |" in first.stdout
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert again.returncode == 0 and "done earlier" in again.stdout


def test_quadcopter_pilco_quick_switches_to_the_sparse_gp_and_saves_the_source(tmp_path):
    out = tmp_path / "quad"
    cmd = [sys.executable, str(ROOT / "studies" / "quadcopter_pilco.py"), "--quick",
           "--out", str(out)]
    env = dict(os.environ, MPLBACKEND="Agg", MUJOCO_GL="disable")
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    done = Path(str(out) + "_quick")
    result = json.loads((done / "seed_0.json").read_text())
    assert len(result["rewards"]) == 3 and result["final_model"] == "sparse"
    assert [e["n_real"] for e in result["episodes"]] == [0, 6, 12]
    import numpy as np

    src = np.load(done / "seed_0_source.npz")
    assert src["inducing"].shape == (5, src["inputs"].shape[1])
    assert src["inputs"].shape[0] == 18 and src["theta"].ndim == 1
    assert "autopilot reference reward" in proc.stdout and "| seed |" in proc.stdout
