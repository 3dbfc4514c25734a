"""Every tutorial in docs/tutorials runs at its quick size and writes its pictures."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
TUTORIALS = sorted((ROOT / "docs" / "tutorials").glob("*.py"))
#: files each tutorial writes into TK_CASADI_TUTORIAL_OUT at any size
WRITES = {
    "gp_dynamics.py": [],
    "pilco_cartpole.py": ["pilco_cartpole.png", "pilco_cartpole_run.json"],
    "export_c.py": ["cartpole_export/manifest.json", "cartpole_export/c/cartpole_example"],
    "mpc_gp.py": ["mpc_gp.png", "mpc_gp_track.png", "mpc_export/manifest.json"],
    "transfer_cartpole.py": ["transfer_filters.png", "transfer_prototypes.png",
                             "transfer_curves.png", "transfer_cartpole.json"],
    "quadcopter_helicopter.py": ["aircraft_autopilot.png", "aircraft_dynamics_difference.png",
                                 "quadcopter_helicopter.png", "quadcopter_helicopter.json",
                                 "quadcopter_source/manifest.json"],
    "your_own_plant.py": ["your_own_plant.png", "your_own_plant.json",
                          "pendulum_source/manifest.json"],
}


def check_transfer_cartpole(out: Path) -> None:
    """What the transfer tutorial printed and plotted is what the library should give."""
    from tk_casadi.transfer import load_source, shipped_source

    rec = json.loads((out / "transfer_cartpole.json").read_text())
    src = load_source(shipped_source())
    Z = np.array(rec["target_inputs"])
    assert Z.shape == (40, src.input_dim)  # one full target episode, even at quick size
    # the naive filter's rows are the k farthest from the target rows (brute force here)
    d = np.sqrt(((src.inputs[:, None, :] - Z[None, :, :]) ** 2).sum(-1)).min(1)
    k = rec["k_plot"]
    chosen = np.array(rec["naive_plot_rows"])
    assert len(chosen) == k == src.m // 2
    rest = np.setdiff1d(np.arange(src.m), chosen)
    assert d[chosen].min() >= d[rest].max()
    laz = rec["lazaric_plot_rows"]
    assert len(set(laz)) == k and all(0 <= i < src.m for i in laz)
    # six error figures (2 filters x (2 readings + raw rows)), normalised RMSE in (0, 1)
    assert rec["k"] == src.m - 40 and len(rec["errors"]) == 6
    assert all(0 < e < 1 for e in rec["errors"].values())
    # the learning runs: one per algorithm, the Trapper Keeper schedule m - t n
    runs = {r["algorithm"]: r for r in rec["runs"]}
    assert set(runs) == {"pilco", "tk_simple", "tk_simple_residual"}
    for name, r in runs.items():
        eps = r["episodes"]
        assert len(r["rewards"]) == len(eps) == 3  # quick: 1 + 2 target episodes
        assert r["R"] == pytest.approx(sum(r["rewards"]))
        assert r["P"] == pytest.approx(np.mean(r["rewards"][-3:]))
        assert eps[0]["kind"] == ("random" if name == "pilco" else "given-policy")
        steps = 10  # quick episodes
        for t, e in enumerate(eps[1:], start=1):
            assert e["n_real"] == t * steps
            assert e["n_prototypes"] == (0 if name == "pilco" else src.m - t * steps)


def check_quadcopter_helicopter(out: Path) -> None:
    """Quick size: the source and every target model above 8 points are FITC sparse GPs."""
    from tk_casadi.transfer import load_source

    rec = json.loads((out / "quadcopter_helicopter.json").read_text())
    src = load_source(out / "quadcopter_source")
    assert src.plant_name == "quadcopter" and src.state_dim == 12 and src.action_dim == 4
    assert src.m == rec["source_m"] == 3 * 6  # 1 random + 2 controlled 6-step episodes
    assert src.input_dim == 19  # 9 non-angle states + 3 sin/cos pairs + 4 actions
    # the autopilot reaches the target on both aircraft (it is the reference)
    for name in ("quadcopter", "helicopter"):
        assert min(rec["reference"][name]) > 30, rec["reference"]
    # the aircraft differ most in yaw: the helicopter's tail rotor
    diff = rec["dynamics_difference"]
    assert max(diff, key=diff.get) == "r" and all(np.isfinite(list(diff.values())))
    run = rec["run"]
    assert run["algorithm"] == "tk_simple" and len(run["rewards"]) == 3
    for t, e in enumerate(run["episodes"][1:], start=1):  # m rows in all: t n real
        assert (e["n_real"], e["n_prototypes"]) == (6 * t, src.m - 6 * t)
    assert rec["target_model"] == "SparseGPModel" and rec["target_model_inducing"] == 5
    assert rec["target_model_points"] == src.m > rec["max_full_points"]


def check_your_own_plant(out: Path) -> None:
    """Quick size: the Gymnasium source, the transfer schedule, the ODE's linearisation
    against its closed form, and the Gymnasium and ODE plants on the same start."""
    import scipy.linalg

    from tk_casadi.transfer import load_source

    rec = json.loads((out / "your_own_plant.json").read_text())
    src = load_source(out / "pendulum_source")
    steps = rec["steps"]
    assert src.state_dim == 2 and src.input_dim == 4 and src.m == 3 * steps
    assert len(rec["source_rewards"]) == 3
    assert all(r < 0 for r in rec["source_env_returns"])   # Gymnasium's reward is a cost
    assert rec["initial_warning"]   # Gymnasium's uniform start was flagged
    runs = {r["algorithm"]: r for r in rec["runs"]}
    assert set(runs) == {"pilco", "tk_simple_residual"}
    for t, e in enumerate(runs["tk_simple_residual"]["episodes"][1:], start=1):
        assert (e["n_real"], e["n_prototypes"]) == (t * steps, src.m - t * steps)
        assert e["plant_log"]["end"] is None and len(e["plant_log"]["env_rewards"]) == steps
    # RK4 (10 substeps) of theta'' = 15 sin(theta) + 3 tau, linearised at the top, against
    # the matrix exponential of the linear system: RK4's error at h = 0.01 is ~1e-8
    M = np.array([[0.0, 1.0, 0.0], [15.0, 0.0, 3.0], [0.0, 0.0, 0.0]])
    E = scipy.linalg.expm(0.1 * M)
    np.testing.assert_allclose(rec["jacobian_A"], E[:2, :2], atol=1e-6)
    np.testing.assert_allclose(np.ravel(rec["jacobian_B"]), E[:2, 2], atol=1e-6)
    # the same policy from the same start: the Euler map is Gymnasium's step (float32
    # observations: ~1e-6); the ODE parts from it by Euler's first-order error, a few
    # mrad per step early on (a wrong model would be off by tenths of a radian)
    same = rec["same_start"]
    assert same["euler_gap"] < 1e-5 and abs(same["euler_reward"] - same["gym_reward"]) < 1e-5
    assert 1e-4 < same["gap_04"] < 0.05


#: checks of what a tutorial wrote, beyond the files existing
CHECKS = {"transfer_cartpole.py": check_transfer_cartpole,
          "quadcopter_helicopter.py": check_quadcopter_helicopter,
          "your_own_plant.py": check_your_own_plant}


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
    if path.name in CHECKS:
        CHECKS[path.name](tmp_path)


def _quick_env(tmp_path: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    env.update(TK_CASADI_QUICK="1", TK_CASADI_TUTORIAL_OUT=str(tmp_path), MPLBACKEND="Agg",
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")])))
    return env


@pytest.mark.slow
@pytest.mark.parametrize("edit, message", [
    (lambda rec: rec["model"]["targets"][0].__setitem__(0, 0.5),
     "changed after the run wrote them"),
    (lambda rec: rec["config"].__setitem__("factor", 3.0), "does not match its hash"),
], ids=["data", "config"])
def test_mpc_tutorial_refuses_an_edited_transfer_run(tmp_path, edit, message):
    """The MPC tutorial plans only with the stored Trapper Keeper run as it was written."""
    tut = tmp_path / "tutorials"
    (tut / "data").mkdir(parents=True)
    shutil.copy(ROOT / "docs" / "tutorials" / "mpc_gp.py", tut)
    run_file = ROOT / "docs" / "tutorials" / "data" / "cartpole_tk_run.json"
    rec = json.loads(run_file.read_text())
    edit(rec)
    (tut / "data" / run_file.name).write_text(json.dumps(rec))
    run = subprocess.run([sys.executable, str(tut / "mpc_gp.py")], cwd=tmp_path,
                         env=_quick_env(tmp_path), capture_output=True, text=True, timeout=300)
    assert run.returncode != 0 and "DataError" in run.stderr and message in run.stderr, \
        run.stderr[-2000:]
    assert not (tmp_path / "mpc_gp.png").exists()
