"""Study scripts run in CI at their --quick size."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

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
    # the final policy's catch rate: computed once, cached with its configuration
    catch = subprocess.run(cmd + ["--catch-trials", "3"], capture_output=True, text=True,
                           env=env, timeout=300)
    assert catch.returncode == 0, catch.stderr
    assert "seed 0: final policy learns the task from" in catch.stdout
    assert "mean catch rate" in catch.stdout and "of 3 starts |" in catch.stdout
    saved = json.loads((Path(str(out) + "_quick") / "catch_rates.json").read_text())
    assert saved["config"]["trials"] == 3 and 0 <= saved["caught"]["0"] <= 3
    cached = subprocess.run(cmd + ["--catch-trials", "3"], capture_output=True, text=True,
                            env=env, timeout=300)
    assert cached.returncode == 0 and "learns the task from" not in cached.stdout
    assert "mean catch rate" in cached.stdout


def test_catch_rate_counts_the_episodes_that_learn(monkeypatch):
    import numpy as np

    import studies.cartpole_swingup as study

    calls = []

    def every_other(plant, states):
        calls.append(np.asarray(states).shape)
        return len(calls) % 2 == 1

    monkeypatch.setattr(study, "learned", every_other)
    cfg = study.config_from_args(study.parse_args(["--quick"]))
    theta = np.zeros(study.Learner(study.models.load("cartpole"),
                                   study.build_options(cfg)).policy.n_params)
    assert study.catch_rate({"seed": 0, "theta": theta.tolist()}, cfg, 5) == 3
    with pytest.raises(SystemExit):
        study.parse_args(["--catch-trials", "-1"])
    assert calls == [(cfg["episode_steps"] + 1, 4)] * 5  # whole episodes of the plant


def test_cartpole_swingup_redoes_files_of_another_configuration_or_truncated(tmp_path):
    """Resume reuses a seed file only when it parses, matches the configuration and holds
    a complete result: a file of other settings (here one random start fewer) or a
    truncated one is moved aside, named in the log, and the seed is run again."""
    out = tmp_path / "swingup"
    cmd = [sys.executable, str(ROOT / "studies" / "cartpole_swingup.py"), "--quick",
           "--out", str(out)]
    env = dict(os.environ, MPLBACKEND="Agg", MUJOCO_GL="disable")
    first = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert first.returncode == 0, first.stderr
    folder = Path(str(out) + "_quick")
    saved = json.loads((folder / "seed_0.json").read_text())
    assert saved["config"]["random_starts"] == 1 and saved["config"]["max_iter"] == 5
    assert saved["config"]["seed"] == 0 and len(saved["config_hash"]) == 64
    assert "tk_casadi" in saved["versions"]
    assert "Wilson interval" in first.stdout and "median" in first.stdout
    other = subprocess.run(cmd + ["--random-starts", "0"], capture_output=True, text=True,
                           env=env, timeout=300)
    assert other.returncode == 0, other.stderr
    assert "another configuration" in other.stdout and "seed_0.bad-1.json" in other.stdout
    assert json.loads((folder / "seed_0.json").read_text())["config"]["random_starts"] == 0
    (folder / "seed_0.json").write_text('{"rewards": [0.0, ')  # a crash mid-write
    again = subprocess.run(cmd + ["--random-starts", "0"], capture_output=True, text=True,
                           env=env, timeout=300)
    assert again.returncode == 0, again.stderr
    assert "not a valid JSON" in again.stdout and "seed_0.bad-2.json" in again.stdout
    assert len(json.loads((folder / "seed_0.json").read_text())["rewards"]) == 2


@pytest.mark.parametrize(("k", "n"), [(0, 10), (7, 10), (9, 10), (10, 10), (3, 5)])
def test_wilson_interval_solves_the_score_equation(k, n):
    """The bounds are the roots of (k/n - p)^2 = z^2 p (1 - p) / n (clipped to [0, 1])."""
    from studies.cartpole_swingup import wilson_interval

    z = 1.959964
    lo, hi = wilson_interval(k, n)
    assert 0 <= lo <= k / n <= hi <= 1
    for p in (lo, hi):
        if 0 < p < 1:
            assert (k / n - p) ** 2 == pytest.approx(z * z * p * (1 - p) / n, rel=1e-9)
    if k == 0:
        assert lo == 0
    if k == n:
        assert hi == 1


def test_wilson_interval_of_the_issue_numbers():
    from studies.cartpole_swingup import wilson_interval

    lo, hi = wilson_interval(7, 10)  # issue 9 quotes 0.40-0.89
    assert round(lo, 2) == 0.40 and round(hi, 2) == 0.89
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_transfer_cartpole_quick_runs_and_resumes(tmp_path):
    out = tmp_path / "transfer"
    cmd = [sys.executable, str(ROOT / "studies" / "transfer_cartpole.py"), "--quick",
           "--out", str(out)]
    env = dict(os.environ, MPLBACKEND="Agg", MUJOCO_GL="disable")
    first = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert first.returncode == 0, first.stderr
    done = Path(str(out) + "_quick")
    run = json.loads((done / "runs" / "x2" / "tk_simple_seed0.json").read_text())
    assert len(run["rewards"]) == 3 and run["config"]["algorithm"] == "tk_simple"
    assert (done / "curves.png").stat().st_size > 0
    assert "| TK_simple |" in first.stdout
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert again.returncode == 0 and "reusing 3 finished run(s)" in again.stdout


@pytest.mark.parametrize("name", ["cartpole", "mountain_car", "helicopter"])
def test_paper_study_quick_runs_and_reports(tmp_path, name):
    """Every study of the paper at its --quick size: all runs, tables, curves, report."""
    out = tmp_path / name
    cmd = [sys.executable, str(ROOT / "studies" / f"{name}.py"), "--quick", "--out", str(out),
           "--workers", "2"]
    env = dict(os.environ, MPLBACKEND="Agg", MUJOCO_GL="disable", PYTHONPATH=str(ROOT))
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    runs = list((out / "runs").rglob("*_seed0.json"))
    cfg = json.loads((out / "study.json").read_text())["config"]
    assert len(runs) == len(cfg["targets"]) * len(cfg["algorithms"]) == len(
        cfg["targets"]) * 8
    for f in ("table.md", "table.csv", "runs.csv", "curves.png", "report.md"):
        assert (out / f).stat().st_size > 0
    report = (out / "report.md").read_text()
    assert "## The paper's numbers" in report and "quick size" in report
    if name == "helicopter":
        assert (out / "reference" / "helicopter.json").exists() and "126.79" in report
    if name != "cartpole":
        assert (out / "source" / "manifest.json").exists() and (out / "source.json").exists()


def test_prototype_error_cartpole_runs_for_one_seed():
    cmd = [sys.executable, str(ROOT / "studies" / "prototype_error_cartpole.py"), "--seeds", "0"]
    env = dict(os.environ, MUJOCO_GL="disable")
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("| prototypes ") == 6 and "| source rows as they are" in res.stdout


@pytest.mark.parametrize("init", [[], ["--init", "autopilot", "--policy", "linear"]],
                         ids=["random", "autopilot-clone"])
def test_quadcopter_pilco_quick_switches_to_the_sparse_gp_and_saves_the_source(tmp_path,
                                                                                init):
    out = tmp_path / "quad"
    cmd = [sys.executable, str(ROOT / "studies" / "quadcopter_pilco.py"), "--quick",
           "--out", str(out), *init]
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
    if init:   # the first episode flies the autopilot's clone, not random actions
        assert result["episodes"][0]["kind"] == "given-policy"
        assert result["imitation"]["flights"] > 0 and "autopilot clone" in proc.stdout
    else:
        assert result["episodes"][0]["kind"] == "random" and result["imitation"] is None
    from tk_casadi.transfer import load_source

    art = load_source(done / "seed_0_source")  # the artefact a transfer run reads
    assert art.plant_name == "quadcopter" and art.m == 18
    assert result["config"]["seed"] == 0 and len(result["config_hash"]) == 64
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert again.returncode == 0 and "seed 0: done earlier" in again.stdout


def test_constrained_swingup_quick_runs_both_arms_and_resumes(tmp_path):
    """The constrained swing-up study at CI size: both arms, their evaluation episodes and
    the summary; a rerun reuses the result files."""
    out = tmp_path / "constrained"
    cmd = [sys.executable, "-m", "studies.constrained_swingup", "--quick", "--out", str(out)]
    env = dict(os.environ, MPLBACKEND="Agg", MUJOCO_GL="disable")
    first = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600,
                           cwd=ROOT)
    assert first.returncode == 0, first.stderr
    folder = Path(str(out) + "_quick")
    for arm in ("unconstrained", "constrained"):
        rec = json.loads((folder / f"{arm}_seed_0.json").read_text())
        assert rec["config"]["arm"] == arm and rec["config"]["track_limit"] == 0.5
        ev = rec["evaluation"]
        assert len(ev["violated"]) == 3 and all(isinstance(v, bool) for v in ev["violated"])
        # an episode violates when the cart reached the rail in some step; a step that
        # ends beyond it is one (the events are checked at every MuJoCo step, so a step
        # that ends back inside can be one too)
        assert ev["violated"] == [n > 0 for n in ev["rail_steps"]]
        assert all(v for v, x in zip(ev["violated"], ev["max_abs_x"], strict=True) if x > 0.5)
        assert len(rec["search_feasible"]) == 1
    assert "violates the track limit in" in first.stdout
    assert "search CPU, constrained / unconstrained" in first.stdout
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600,
                           cwd=ROOT)
    assert again.returncode == 0 and again.stdout.count("done earlier") == 2
