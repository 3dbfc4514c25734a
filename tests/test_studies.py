"""Study scripts run in CI at their --quick size."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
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
    assert len(result["rewards"]) == 2
    import models

    plant = models.load("cartpole")
    for reward, states, flag in zip(result["rewards"], result["states"],
                                    result["learned_per_episode"], strict=True):
        states = np.array(states)
        assert states.shape == (11, 4)  # --quick: 10-step episodes
        # the recorded reward is the plant's over the recorded states x_1 .. x_T
        assert reward == pytest.approx(sum(plant.reward(x) for x in states[1:]), rel=1e-12)
        # "learned": the tip within 0.1 m over the last second (10 states)
        assert flag == bool(max(plant.distance(x) for x in states[-10:]) < 0.1)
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
    from tk_casadi.transfer.metrics import wilson_interval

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


def test_the_swingup_study_uses_the_plants_criterion_and_the_librarys_interval():
    """One definition of "learned" (the cart-pole's success criterion, which L uses too)
    and of the Wilson interval, not copies."""
    import numpy as np

    import models
    import studies.cartpole_swingup as study
    from tk_casadi.transfer import metrics

    assert study.wilson_interval is metrics.wilson_interval
    plant = models.load("cartpole")
    held = np.zeros((41, 4))
    held[:, 2] = np.pi                 # upright: the tip at distance |x| from the target
    held[-10:, 0] = 0.099
    assert study.learned(plant, held)
    held[-10, 0] = 0.101               # the first state of the last second
    assert not study.learned(plant, held)
    held[-10, 0], held[-11, 0] = 0.099, 0.5   # before the last second: not tested
    assert study.learned(plant, held)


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
    # the calibration of the prototypes' variances: one row per filter, four deltas, each
    # a share in [0, 1] and a rank correlation in [-1, 1]
    calib = [line for line in res.stdout.splitlines()
             if re.match(r"\| (naive|lazaric|all) filter \|", line)]
    assert len(calib) == 3
    for line in calib:
        cells = re.findall(r"([0-9.]+), rho ([+-][0-9.]+)", line)
        assert len(cells) == 4
        assert all(0.0 <= float(w) <= 1.0 and -1.0 <= float(r) <= 1.0 for w, r in cells)


def test_target_model_error_cartpole_scores_each_row_for_one_seed():
    cmd = [sys.executable, str(ROOT / "studies" / "target_model_error_cartpole.py"),
           "--seeds", "0", "--rows", "pilco", "tk_simple_residual", "tk_simple_weighted"]
    env = dict(os.environ, MUJOCO_GL="disable")
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    rows = {m.group(1): [float(v) for v in re.findall(r"([+-]?[0-9.]+) ± ", m.group(2))]
            for m in re.finditer(r"^\| (\w+) \| (.*) \|$", res.stdout, re.M)
            if m.group(1) != "row"}
    assert set(rows) == {"pilco", "tk_simple_residual", "tk_simple_weighted"}
    assert all(len(v) == 4 for v in rows.values())
    assert rows["pilco"][3] == 1.0  # the noise ratio of the real rows alone
    # the weighted rows' predictive densities are finite and their errors positive
    assert all(v[0] > 0 and np.isfinite(v[1]) for v in rows.values())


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


@pytest.mark.slow
def test_the_swing_up_is_learned_by_most_seeds():
    """The swing-up study's claim at its full settings (the defaults of
    ``studies/cartpole_swingup.py``: one random and four controlled 4 s episodes, 50 RBFs,
    horizon 40, 150 IPOPT iterations from the previous and from a random policy, planning
    std scale 1.5). ``docs/cartpole_swingup.md`` measures 17 successes in 20 seeds (95 %
    Wilson interval 0.64-0.95). Here seeds 0-3 must give at least 2: with a success rate of
    0.85 fewer than 2 of 4 happen with probability 1.2 % (at the interval's low end 0.64,
    14 %); a learner that never learns fails, one that succeeds in 30 % of the seeds passes
    with probability 0.35. On one machine the runs are reproducible bit for bit, on another
    CPU only statistically. About 50 s of CPU per seed on two processes; the seeds run in
    order and stop once two have succeeded.

    The study's 120 s wall-clock limit per search (a search takes ~7 s on a quiet 2-core
    machine) is lifted: on a loaded machine it binds, and the result would depend on the
    load (measured: 125-137 s searches at a load average of 17 stopped early).
    """
    import models
    import studies.cartpole_swingup as study

    cfg = study.config_from_args(study.parse_args(["--max-time", "1e9"]))
    plant = models.load("cartpole")
    wins = []
    for seed in range(4):
        if sum(w[1] for w in wins) >= 2:
            break  # the verdict is in: the remaining seeds cannot change it
        r = study.run_seed(seed, cfg)
        states = [np.array(x) for x in r["states"]]
        assert len(states) == 5 and all(x.shape == (41, 4) for x in states)
        # the verdict recomputed from the episodes: 5 episodes of 4 s are the 20 s of
        # interaction, so a seed succeeds when the tip stays within 0.1 m of the target over
        # the last second (10 states) of its last episode
        success = bool(max(plant.distance(x) for x in states[-1][-10:]) < 0.1)
        assert r["success"] == success, r["seed"]
        wins.append((seed, success, [round(v, 1) for v in r["rewards"]]))
    assert sum(w[1] for w in wins) >= 2, wins


def test_multi_source_study_quick_runs_every_row_on_its_sources(tmp_path):
    """The multi-source study at its --quick size: every row on both targets, each
    multi-source row on its sources (m = 60 rows of each), tables and report."""
    from tk_casadi.study.catalog import get_study

    cfg = get_study("multi_source")
    assert "rows" not in get_study("cartpole").to_dict()   # other studies' hashes unchanged
    assert cfg.algorithms[0] == "pilco" and len(cfg.algorithms) == 9
    assert cfg.select(algorithms=["pilco", "tk_multi_best_fit"]).rows[1].sources == (
        "pole1.0", "pole0.5", "pole0.25")
    with pytest.raises(ValueError, match="no row"):
        cfg.select(algorithms=["tk_simple"])
    out = tmp_path / "multi"
    cmd = [sys.executable, str(ROOT / "studies" / "multi_source.py"), "--quick", "--out",
           str(out), "--workers", "2"]
    env = dict(os.environ, MPLBACKEND="Agg", MUJOCO_GL="disable", PYTHONPATH=str(ROOT))
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    runs = list((out / "runs").rglob("*_seed0.json"))
    assert len(runs) == 2 * 9
    rec = json.loads((out / "runs" / "pole2" / "tk_multi_best_fit_seed0.json").read_text())
    assert rec["config"]["row"] == "tk_multi_best_fit" and rec["algorithm"] == "tk_multi_best_fit"
    assert [s["m"] for s in rec["config"]["source"]["sources"]] == [60, 60, 60]
    masses = [s["plant_params"]["pole_mass"] for s in rec["transfer_config"]["sources"]]
    assert masses == [1.0, 0.5, 0.25]
    single = json.loads((out / "runs" / "pole1.5" / "tk_laza_residual_0.25kg_seed0.json")
                        .read_text())
    assert single["transfer_config"]["source"]["plant_params"]["pole_mass"] == 0.25
    for f in ("table.md", "table.csv", "runs.csv", "curves.png", "report.md",
              "multi_source.csv"):
        assert (out / f).stat().st_size > 0
    # one seed: the comparisons are there, each with too few seeds for an interval
    several = (out / "multi_source.csv").read_text().splitlines()
    assert len(several) == 1 + 2 * (5 * 2 + 1)   # per target: 5 rows x 2, and one subset
    assert all("too few seeds" in line for line in several[1:])
    assert "## Several sources against one" in (out / "report.md").read_text()
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert again.returncode == 0 and "reusing 18 finished run(s)" in again.stdout
    # the optimistic row searched one candidate per source while prototypes were due
    opt = json.loads((out / "runs" / "pole2" / "tk_multi_optimistic_seed0.json").read_text())
    first = opt["episodes"][1]
    assert len(first["candidate_returns"]) == 3
    assert first["candidate"] == int(np.argmax(first["candidate_returns"]))
    assert "episodes run on each source's candidate" in (out / "report.md").read_text()


def test_prototype_error_multi_runs_for_one_seed():
    cmd = [sys.executable, str(ROOT / "studies" / "prototype_error_multi.py"), "--masses",
           "2.0", "--seeds", "0"]
    env = dict(os.environ, MUJOCO_GL="disable", PYTHONPATH=str(ROOT))
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert res.returncode == 0, res.stderr
    assert res.stdout.count("| single source ") == 3 and res.stdout.count("| 3 sources") == 3
    assert "| 2 sources (without 0.25 kg), best_fit |" in res.stdout


def test_gymnasium_pendulum_study_uses_the_learn_commands_options(tmp_path):
    """The study measures `tk-casadi learn --plant gymnasium:Pendulum-v1`: its options are
    the command's (the result file's), apart from the wall-clock limit it lifts."""
    pytest.importorskip("gymnasium")
    from studies.cartpole_swingup import wilson_interval as reference
    from studies.gymnasium_pendulum import cli_learn_options, wilson_interval
    from tk_casadi.cli import main

    out = tmp_path / "run.json"
    assert main(["learn", "--plant", "gymnasium:Pendulum-v1", "--episodes", "0",
                 "--out", str(out)]) == 0
    assert json.loads(out.read_text())["options"] == json.loads(json.dumps(
        cli_learn_options(episodes=0).identity()))
    for k, n in ((0, 10), (7, 10), (10, 10), (3, 25)):
        assert wilson_interval(k, n) == reference(k, n)


def test_gymnasium_pendulum_study_quick_runs_and_resumes(tmp_path):
    pytest.importorskip("gymnasium")
    out = tmp_path / "pend"
    cmd = [sys.executable, str(ROOT / "studies" / "gymnasium_pendulum.py"), "--quick",
           "--out", str(out)]
    env = dict(os.environ, MPLBACKEND="Agg", MUJOCO_GL="disable",
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    first = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert first.returncode == 0, first.stderr[-3000:]
    rec = json.loads((Path(str(out) + "_quick") / "seed_0.json").read_text())
    assert len(rec["rewards"]) == 3 and len(rec["env_returns"]) == 3
    assert len(rec["last_states"]) == 11 and 0 <= rec["caught"] <= 2
    assert "learned in the last episode: " in first.stdout and "Wilson interval" in first.stdout
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert again.returncode == 0 and "done earlier" in again.stdout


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


def test_gymnasium_mountain_car_trial_quick_runs_and_resumes(tmp_path):
    pytest.importorskip("gymnasium")
    out = tmp_path / "car"
    cmd = [sys.executable, str(ROOT / "studies" / "gymnasium_mountain_car.py"), "--quick",
           "--out", str(out)]
    env = dict(os.environ, MPLBACKEND="Agg", MUJOCO_GL="disable",
               PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])))
    first = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert first.returncode == 0, first.stderr[-3000:]
    rec = json.loads((Path(str(out) + "_quick") / "seed_0.json").read_text())
    assert len(rec["rewards"]) == 3 and len(rec["max_x"]) == 3
    assert rec["reached_per_episode"] == [x >= 0.45 for x in rec["max_x"]]
    assert "reached the flag in the last episode: " in first.stdout
    again = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert again.returncode == 0 and "done earlier" in again.stdout


def _settings_check_folders(tmp_path, first_old: float):
    """A study folder with one valid x2 run file and a bench_run file of the same seed."""
    from tk_casadi.results import config_hash

    new = tmp_path / "new" / "runs" / "x2"
    new.mkdir(parents=True)
    config = {"target": "x2", "algorithm": "pilco", "seed": 0}
    rewards = [0.5, 10.0, 20.0]
    (new / "pilco_seed0.json").write_text(json.dumps(
        {"config": config, "config_hash": config_hash(config), "algorithm": "pilco",
         "seed": 0, "rewards": rewards}))
    old = tmp_path / "old"
    old.mkdir()
    (old / "pilco_seed0.json").write_text(json.dumps(
        {"settings": "before", "runs": [{"algorithm": "pilco", "seed": 0,
                                         "rewards": [first_old, 5.0, 6.0]}]}))
    return tmp_path / "new", old


def test_search_settings_check_pairs_runs_by_their_first_episode(tmp_path, capsys):
    """The check pairs a seed's old and new runs only when their first episode (which no
    search touches) is the same; otherwise it says so and fails."""
    from studies.search_settings_check import main

    new, old = _settings_check_folders(tmp_path / "a", first_old=0.5)
    assert main(["--new", str(new), "--old", str(old)]) == 0
    assert "no verdict: 1 paired seed(s), 5 needed" in capsys.readouterr().out
    new, old = _settings_check_folders(tmp_path / "b", first_old=0.25)
    assert main(["--new", str(new), "--old", str(old)]) == 1
    bad = json.loads((new / "runs" / "x2" / "pilco_seed0.json").read_text())
    bad["config"]["seed"] = 1   # edited after it was written
    (new / "runs" / "x2" / "pilco_seed0.json").write_text(json.dumps(bad))
    with pytest.raises(SystemExit, match="does not match its hash"):
        main(["--new", str(new), "--old", str(old)])
    # --old as a study folder (it has a study.json): its run files are read as the new ones
    other, _ = _settings_check_folders(tmp_path / "c", first_old=0.5)
    rec = json.loads((other / "runs" / "x2" / "pilco_seed0.json").read_text())
    rec["rewards"] = [0.5, 12.0, 21.0]
    (other / "runs" / "x2" / "pilco_seed0.json").write_text(json.dumps(rec))
    (other / "study.json").write_text("{}")
    new, _ = _settings_check_folders(tmp_path / "d", first_old=0.5)
    capsys.readouterr()
    assert main(["--new", str(new), "--old", str(other)]) == 0
    assert "| 0 | 33.5 | 30.5 | -3.0 | yes |" in capsys.readouterr().out


def test_constrained_swingup_pairs_the_success_rates_by_seed():
    """The seed-paired difference uses only the seeds both arms hold, one rate per seed
    (its evaluations share one policy), and a Student-t interval over those differences."""
    from scipy import stats

    from studies.constrained_swingup import _seed_paired

    def rec(seed, learned):
        return {"seed": seed, "evaluation": {"learned": learned}}

    results = {"constrained": [rec(0, [1, 1, 1, 1]), rec(1, [0, 0, 0, 1]), rec(2, [1, 1, 0, 0]),
                               rec(5, [0, 0, 0, 0])],
               "unconstrained": [rec(0, [1, 1, 0, 0]), rec(1, [1, 1, 1, 1]), rec(2, [1, 1, 1, 0])]}
    mean, lo, hi, n = _seed_paired(results, "learned")
    d = np.array([0.5, -0.75, -0.25])                 # seed 5 has no unconstrained twin
    half = stats.t.ppf(0.975, 2) * d.std(ddof=1) / np.sqrt(3)
    assert n == 3
    np.testing.assert_allclose([mean, lo, hi], [d.mean(), d.mean() - half, d.mean() + half])
    assert _seed_paired({"constrained": results["constrained"]}, "learned")[3] == 0


def test_constrained_swingup_compares_another_rules_files_seed_by_seed(tmp_path):
    """--compare-with: the other folder's constrained files are used only when made by the
    same study settings (any constraint setting may differ, and is named), complete, and
    the paired differences are the hand-computed ones."""
    from studies.constrained_swingup import (
        check_result,
        compare_rules,
        config_from_args,
        load_other_rule,
        parse_args,
        run_config,
    )
    from tk_casadi.results import write_result

    T, F = True, False
    cfg = config_from_args(parse_args(["--quick", "--infeasible-start", "relax"]))
    n_ep = cfg["initial_episodes"] + cfg["episodes"]

    def record(seed, learned, violated):
        return {"seed": seed, "rewards": [0.0] * n_ep, "learned_per_episode": [False] * n_ep,
                "rail_steps_per_episode": [0] * n_ep, "search_seconds": [1.0],
                "search_cpu_seconds": [1.0], "search_feasible": [True], "theta": [0.0],
                "evaluation": {"learned": learned, "violated": violated,
                               "reward": [0.0] * 3, "max_abs_x": [0.0] * 3}}

    other_cfg = {**cfg, "infeasible_start": "both"}
    del other_cfg["phase_one_budget"]          # a file from before the setting existed
    for seed, (lr, vi) in {0: ([T, T, T], [F, F, F]), 1: ([F, F, F], [T, F, F])}.items():
        write_result(tmp_path / f"constrained_seed_{seed}.json", record(seed, lr, vi),
                     run_config(other_cfg, "constrained", seed))
    check_result(other_cfg)(record(0, [T] * 3, [F] * 3))         # the records are complete
    # another track limit is another study: not used
    write_result(tmp_path / "constrained_seed_2.json", record(2, [T] * 3, [F] * 3),
                 run_config({**other_cfg, "track_limit": 0.7}, "constrained", 2))
    # an incomplete file is not used either, and stays where it is
    bad = record(3, [T] * 3, [F] * 3)
    bad["evaluation"]["learned"] = [T]
    write_result(tmp_path / "constrained_seed_3.json", bad,
                 run_config(other_cfg, "constrained", 3))
    found, differ = load_other_rule(tmp_path, cfg, range(5))
    assert sorted(found) == [0, 1] and (tmp_path / "constrained_seed_3.json").exists()
    assert "infeasible_start 'relax' here, 'both' there" in differ
    assert "phase_one_budget" in differ and "not recorded there" in differ
    mine = {"constrained": [record(0, [T, F, F], [F, F, F]), record(1, [T, T, F], [F, F, F]),
                            record(4, [T, T, T], [F, F, F])]}
    text = compare_rules(mine, found, tmp_path, differ)
    assert "2 seeds in both" in text and "here/there: 0: 1/3, 1: 2/0" in text
    # swing-up rates here minus there: 1/3 - 1 and 2/3 - 0; their mean +0.0 %
    d = np.array([1 / 3 - 1, 2 / 3])
    from scipy import stats
    half = stats.t.ppf(0.975, 1) * d.std(ddof=1) / np.sqrt(2)
    assert f"swing-ups, here minus there, paired by seed: {d.mean():+.1%} (95 % t-interval " \
           f"{d.mean() - half:+.1%} to {d.mean() + half:+.1%}" in text
    assert "rail contacts, here minus there, paired by seed: -16.7%" in text


def test_prototype_error_multi_coverage_counts_the_rows_near_upright():
    """The coverage table against the angle itself: arctan2 of the stored (sin, cos)
    within acos(0.9) of upright, per source and per source episode."""
    from tk_casadi.study.catalog import MULTI_SOURCES
    from tk_casadi.transfer import load_source, shipped_source

    cmd = [sys.executable, str(ROOT / "studies" / "prototype_error_multi.py"), "--coverage"]
    env = dict(os.environ, MUJOCO_GL="disable", PYTHONPATH=str(ROOT))
    res = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert res.returncode == 0, res.stderr
    rows = {m.group(1): m for m in re.finditer(
        r"^\| ([0-9.]+) kg \| (\d+) \| ([0-9.]+) \| ([0-9 /]+) \|", res.stdout, re.M)}
    assert sorted(rows, key=float) == ["0.25", "0.5", "1.0"]
    for key, m in rows.items():
        src = load_source(shipped_source(MULTI_SOURCES[key]))
        sin_t = src.inputs[:, src.model_inputs.index(src.state_dim)]
        cos_t = src.inputs[:, src.model_inputs.index(src.state_dim + 1)]
        off = np.abs(np.angle(np.exp(1j * (np.arctan2(sin_t, cos_t) - np.pi))))
        near = off < np.arccos(0.9)
        assert int(m.group(2)) == len(near)
        assert float(m.group(3)) == pytest.approx(near.mean(), abs=0.005)
        per = [int(v) for v in m.group(4).split(" / ")]
        assert per == [int(near[src.episode == e].sum()) for e in np.unique(src.episode)]
