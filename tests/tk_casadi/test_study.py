"""The study runner: grid, result files, resume after a kill, Dask, tables and report.

Every study here is tiny (the shipped cart-pole source cut to 40 rows, 10-step episodes,
3 IPOPT iterations): the tests check the bookkeeping, not learning.
"""

from __future__ import annotations

import csv
import io
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from tk_casadi.errors import DataError, OptionError, StudyFolderError
from tk_casadi.results import write_result
from tk_casadi.study import Budgets, StoredSource, StudyConfig, Target, run_study
from tk_casadi.study.progress import Progress
from tk_casadi.study.report import read_table_csv, summarise
from tk_casadi.study.runner import run_path

ROOT = Path(__file__).resolve().parents[2]
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


def small_config(seeds=(0, 1), episodes: int = 2, algorithms=("pilco", "tk_simple", "qtl"),
                 targets=("x2",)) -> StudyConfig:
    """A study of a few seconds per run on the shipped cart-pole source."""
    all_targets = {"x2": Target("x2", "cartpole", {"pole_mass": 1.0}, "2x"),
                   "x3": Target("x3", "cartpole", {"pole_mass": 1.5}, "3x")}
    return StudyConfig(
        name="tiny", plant="cartpole", source=StoredSource(shipped="cartpole_source"),
        targets=tuple(all_targets[t] for t in targets), algorithms=tuple(algorithms),
        seeds=tuple(seeds), episodes=episodes, m=40,
        budgets=Budgets(max_iter=3, horizon=10, episode_steps=10, gp_max_iter=30),
        paper={"x2": {"pilco": ["206.10", "35.54", "10"]}}, paper_table="Table 1",
        notes=("a test",))


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes()
            for p in sorted((folder / "runs").rglob("*.json"))}


@pytest.fixture(scope="module")
def local_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "tiny"
    res = run_study(small_config(), out, workers=2, stream=io.StringIO())
    return out, res


# ---------------------------------------------------------------------------- config
def test_config_refuses_bad_names_with_the_name_in_the_message():
    with pytest.raises(OptionError, match="unknown name.*'bogus'"):
        small_config(algorithms=("pilco", "bogus"))
    with pytest.raises(OptionError, match="no plant named 'nosuch'"):
        Target("t", "nosuch")  # the name is fine; the plant is checked by the study
        StudyConfig(name="s", plant="nosuch", source=StoredSource(shipped="x"),
                    targets=(Target("t", "cartpole"),))
    with pytest.raises(OptionError, match="no parameter.*'pole_mas'"):
        StudyConfig(name="s", plant="cartpole", source=StoredSource(shipped="x"),
                    targets=(Target("t", "cartpole", {"pole_mas": 1.0}),))
    with pytest.raises(OptionError, match="no target.*'x9'"):
        small_config().select(targets=["x9"])
    with pytest.raises(OptionError, match="seeds"):
        small_config(seeds=(0, 0))
    with pytest.raises(OptionError, match="exactly one"):
        StoredSource()
    from tk_casadi.study import LearnedSource

    with pytest.raises(OptionError, match="LearnedSource.policy must be 'rbf' or 'linear'"):
        LearnedSource(policy="mlp")
    with pytest.raises(OptionError, match="LearnedSource.init must be 'random' or 'autopilot'"):
        LearnedSource(init="oracle")
    with pytest.raises(OptionError, match="n_inducing"):
        LearnedSource(n_inducing=0)
    kw = LearnedSource(policy="linear", init="autopilot", n_inducing=50).options_kwargs()
    assert (kw["policy"], kw["init"], kw["n_inducing"]) == ("linear", "autopilot", 50)


# ------------------------------------------------------------------ end to end, resume
def test_quick_study_end_to_end_files_tables_plots(local_study):
    out, res = local_study
    cfg = res.config
    assert not res.failed and not res.missing
    assert len(res.runs) == 6 and sorted(res.computed) == sorted(
        f"x2/{a}/seed{s}" for a in cfg.algorithms for s in cfg.seeds)
    for a in cfg.algorithms:
        for s in cfg.seeds:
            rec = json.loads(run_path(out, "x2", a, s).read_text())
            assert rec["algorithm"] == a and rec["seed"] == s and len(rec["rewards"]) == 3
            assert rec["config"]["options"]["search"]["max_iter"] == 3
            assert rec["config"]["source"]["m"] == 40 and len(rec["config_hash"]) == 64
    # table.csv holds the mean and std over seeds of the run files' R (ddof 0)
    rows = {r["algorithm"]: r for r in read_table_csv(out / "table.csv")}
    assert list(rows) == list(cfg.algorithms)
    for a in cfg.algorithms:
        Rs = [json.loads(run_path(out, "x2", a, s).read_text())["R"] for s in cfg.seeds]
        assert rows[a]["x2_R_mean"] == pytest.approx(np.mean(Rs), rel=1e-12)
        assert rows[a]["x2_R_std"] == pytest.approx(np.std(Rs), rel=1e-12, abs=1e-15)
        assert rows[a]["x2_seeds"] == 2
    # table.md: one row per algorithm, 1 + 3 columns, the best R in bold
    md = (out / "table.md").read_text().splitlines()
    assert md[0].startswith("| Algorithm | 2x R | 2x P | 2x T |") and len(md) == 2 + 3
    best = max(cfg.algorithms, key=lambda a: rows[a]["x2_R_mean"])
    label = {"pilco": "PILCO", "tk_simple": "TK_simple", "qtl": "QTL"}[best]
    line = next(row for row in md if row.startswith(f"| {label} |"))
    assert line.split("|")[2].strip().startswith("**")
    with open(out / "runs.csv", newline="") as fh:
        assert len(list(csv.DictReader(fh))) == 6
    # the curves are a real PNG with two rows of panels' worth of pixels
    import matplotlib.image

    img = matplotlib.image.imread(out / "curves.png")
    assert img.ndim == 3 and img.shape[0] > 300 and img.std() > 0.01
    report = (out / "report.md").read_text()
    assert "206.10" in report and "a test" in report and "m = 40" in report
    assert "![curves](curves.png)" in report


def test_rerun_reuses_every_run_and_changes_no_file(local_study):
    out, _ = local_study
    before = _files(out)
    res = run_study(small_config(), out, workers=2, stream=io.StringIO())
    assert res.computed == [] and len(res.reused) == 6 and res.redone == []
    assert _files(out) == before


def test_corrupt_partial_and_mismatched_files_are_moved_aside_and_redone(tmp_path,
                                                                          local_study):
    src, first = local_study
    out = tmp_path / "tiny"
    (out / "runs" / "x2").mkdir(parents=True)
    for name, data in _files(src).items():
        (out / name).write_bytes(data)
    (out / "study.json").write_bytes((src / "study.json").read_bytes())
    corrupt = run_path(out, "x2", "pilco", 0)
    corrupt.write_text(corrupt.read_text()[:200])            # a crash mid-write
    partial = run_path(out, "x2", "qtl", 1)
    rec = json.loads(partial.read_text())
    rec["rewards"] = rec["rewards"][:2]                        # complete JSON, run cut short
    partial.write_text(json.dumps(rec))
    mismatched = run_path(out, "x2", "tk_simple", 0)
    rec = json.loads(mismatched.read_text())
    other = dict(rec["config"], episodes=5)                    # made by other settings
    write_result(mismatched, {k: v for k, v in rec.items()
                              if k not in ("config", "config_hash", "versions")}, other)
    log = io.StringIO()
    res = run_study(small_config(), out, workers=2, stream=log)
    assert sorted(res.redone) == ["x2/pilco/seed0", "x2/qtl/seed1", "x2/tk_simple/seed0"]
    assert sorted(res.computed) == sorted(res.redone) and len(res.reused) == 3
    text = log.getvalue()
    for path, why in ((corrupt, "not a valid JSON"), (partial, "needs 3 rewards"),
                      (mismatched, "another configuration")):
        assert why in text and f"{path.stem}.bad-1.json" in text
        assert path.with_name(f"{path.stem}.bad-1.json").exists()
    # the redone runs equal the first study's (same seed, same settings)
    for key in [("x2", "pilco", 0), ("x2", "qtl", 1), ("x2", "tk_simple", 0)]:
        assert res.runs[key].rewards == first.runs[key].rewards
    assert (out / "study.log").read_text().count("moved aside") == 3


def test_result_files_from_before_the_success_flags_are_stale_and_recomputed(tmp_path,
                                                                            local_study):
    """A run file written before runs recorded each episode's success and their reward
    scale is valid JSON of the right configuration, but its L cannot be known and its T
    was measured under the old NC rule: it is moved aside saying so, and recomputed."""
    src, first = local_study
    out = tmp_path / "tiny"
    (out / "runs" / "x2").mkdir(parents=True)
    for name, data in _files(src).items():
        (out / name).write_bytes(data)
    (out / "study.json").write_bytes((src / "study.json").read_bytes())
    old = run_path(out, "x2", "qtl", 0)
    rec = json.loads(old.read_text())
    assert rec["scale"]["max_reward"] == 10.0 and "L" in rec     # 10-step episodes
    assert [e["success"] for e in rec["episodes"]] == [False] * 3
    payload = {k: v for k, v in rec.items()
               if k not in ("config", "config_hash", "versions", "L", "scale")}
    payload["episodes"] = [{k: v for k, v in e.items() if k != "success"}
                           for e in rec["episodes"]]
    write_result(old, payload, rec["config"])
    rescaled = run_path(out, "x2", "pilco", 1)                  # measured on another scale
    rec = json.loads(rescaled.read_text())
    write_result(rescaled, {**{k: v for k, v in rec.items()
                               if k not in ("config", "config_hash", "versions")},
                            "scale": {"max_reward": 40.0, "success_reward": None}},
                 rec["config"])
    log = io.StringIO()
    res = run_study(small_config(), out, workers=1, stream=log)
    assert sorted(res.redone) == ["x2/pilco/seed1", "x2/qtl/seed0"]
    text = log.getvalue()
    assert "stale: written before runs recorded each episode's success" in text
    assert "was measured on the reward scale" in text
    assert res.runs[("x2", "qtl", 0)].rewards == first.runs[("x2", "qtl", 0)].rewards
    assert res.runs[("x2", "qtl", 0)].L_known


def test_a_folder_of_another_study_is_refused_unless_extended(tmp_path, local_study):
    src, _ = local_study
    out = tmp_path / "tiny"
    out.mkdir()
    (out / "study.json").write_bytes((src / "study.json").read_bytes())
    with pytest.raises(StudyFolderError, match=r"other settings \(differences in "
                                               r"\['episodes'\]\).*--extend"):
        run_study(small_config(episodes=3), out, workers=1, stream=io.StringIO())
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "notes.txt").write_text("mine")
    with pytest.raises(StudyFolderError, match="not empty and holds no study record"):
        run_study(small_config(), tmp_path / "junk", workers=1, stream=io.StringIO())
    # extending with a seed more: the old runs are reused, only the new seed runs
    (out / "runs" / "x2").mkdir(parents=True)
    for name, data in _files(src).items():
        (out / name).write_bytes(data)
    res = run_study(small_config(seeds=(0, 1, 2), algorithms=("pilco",)), out, workers=1,
                    extend=True, stream=io.StringIO())
    assert res.computed == ["x2/pilco/seed2"] and sorted(res.reused) == [
        "x2/pilco/seed0", "x2/pilco/seed1"]
    assert json.loads((out / "study.json").read_text())["config"]["seeds"] == [0, 1, 2]


_KILL_SCRIPT = """
import io
from tests.tk_casadi.test_study import small_config
from tk_casadi.study import run_study
if __name__ == "__main__":
    run_study(small_config(seeds=(0, 1, 2), algorithms=("pilco", "tk_simple")), {out!r},
              workers=1)
"""


def test_killed_study_resumes_without_recomputing_or_losing_runs(tmp_path):
    out = tmp_path / "killed"
    script = tmp_path / "run_it.py"
    script.write_text(_KILL_SCRIPT.format(out=str(out)))
    env = dict(os.environ, PYTHONPATH=str(ROOT), MUJOCO_GL="disable", MPLBACKEND="Agg")
    proc = subprocess.Popen([sys.executable, str(script)], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            start_new_session=True)
    deadline = time.time() + 240
    while time.time() < deadline and not list((out / "runs").rglob("*_seed*.json")):
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.2)
    time.sleep(0.5)
    os.killpg(proc.pid, signal.SIGKILL)  # the study and its worker, mid-run
    proc.wait(timeout=30)
    done = _files(out)
    assert 1 <= len(done) < 6
    res = run_study(small_config(seeds=(0, 1, 2), algorithms=("pilco", "tk_simple")), out,
                    workers=2, stream=io.StringIO())
    assert sorted(res.reused) == sorted(
        f"x2/{Path(k).name.split('_seed')[0]}/seed{Path(k).stem.split('_seed')[1]}"
        for k in done)
    assert len(res.computed) == 6 - len(done) and not res.redone and not res.failed
    after = _files(out)
    assert len(after) == 6 and all(after[k] == v for k, v in done.items())
    assert not list(out.rglob("*.bad-*")) and not list(out.rglob("*.tmp"))


def test_a_killed_local_worker_is_retried(tmp_path):
    out = tmp_path / "retry"
    cfg = small_config(seeds=(0, 1), algorithms=("pilco", "tk_simple"))
    log = io.StringIO()
    box = {}

    def study():
        box["res"] = run_study(cfg, out, workers=2, stream=log)

    th = threading.Thread(target=study)
    th.start()
    killed = None
    deadline = time.time() + 120
    while time.time() < deadline and killed is None and th.is_alive():
        events = list((out / ".progress").glob("*.json")) if (out / ".progress").exists() \
            else []
        busy = [json.loads(p.read_text()) for p in events]
        busy = [e for e in busy if 0 < e.get("episode", 0)]
        kids = {p.pid for p in multiprocessing.active_children()}
        for e in busy:
            if e["pid"] in kids:
                os.kill(e["pid"], signal.SIGKILL)
                killed = e
                break
        time.sleep(0.05)
    th.join(timeout=240)
    assert killed is not None, "no running worker was found to kill"
    res = box["res"]
    assert not res.failed and len(res.runs) == 4
    assert "a worker died while running" in log.getvalue()
    assert len(_files(out)) == 4


# --------------------------------------------------------------------------------- Dask
def test_dask_cluster_with_a_killed_worker_finishes_every_run_once_same_as_local(
        tmp_path, local_study):
    distributed = pytest.importorskip("distributed")
    _, local = local_study
    out = tmp_path / "dask"
    cluster = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                       host="127.0.0.1", dashboard_address=None,
                                       silence_logs=50)
    client = distributed.Client(cluster)
    try:
        box = {}

        def study():
            box["res"] = run_study(small_config(), out, scheduler=client,
                                   stream=io.StringIO())

        th = threading.Thread(target=study)
        th.start()
        killed = None
        deadline = time.time() + 120
        while time.time() < deadline and killed is None and th.is_alive():
            busy = [w for w, tasks in client.processing().items() if tasks]
            done = list((out / "runs").rglob("*_seed*.json")) if out.exists() else []
            if busy and done:
                pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
                os.kill(pid, signal.SIGKILL)
                killed = pid
            time.sleep(0.05)
        th.join(timeout=300)
        assert killed is not None, "no busy worker was found to kill"
        res = box["res"]
        assert not res.failed and len(res.runs) == 6
        files = sorted(p.name for p in (out / "runs" / "x2").iterdir())
        assert files == sorted(f"{a}_seed{s}.json" for a in ("pilco", "tk_simple", "qtl")
                               for s in (0, 1))
        # the same seed gives the same run locally and on Dask
        for key, run in res.runs.items():
            assert run.rewards == local.runs[key].rewards
            assert run.theta == local.runs[key].theta
    finally:
        client.close()
        cluster.close()


# ------------------------------------------------------------------- progress and CLI
def test_progress_plain_lines_and_terminal_bar():
    buf = io.StringIO()
    p = Progress(2, workers=1, stream=buf, tty=False)
    p.episode({"key": "x2/pilco/seed0", "episode": 1, "of": 3, "reward": 1.5})
    p.episode({"key": "x2/pilco/seed0", "episode": 1, "of": 3, "reward": 1.5})  # repeated
    p.run_done("x2/pilco/seed0", 10.0, "R 1.0")
    p.episode({"key": "x2/pilco/seed0", "episode": 3, "of": 3})  # late event: ignored
    lines = buf.getvalue().splitlines()
    assert lines == ["[0/2 runs] x2/pilco/seed0: episode 1/3 reward 1.50",
                     "[1/2 runs] x2/pilco/seed0: R 1.0; ETA 10 s"]
    pytest.importorskip("tqdm")
    buf = io.StringIO()
    p = Progress(2, workers=2, stream=buf, tty=True)
    p.episode({"key": "x2/qtl/seed1", "episode": 2, "of": 3})
    p.run_done("x2/qtl/seed1", 4.0, "R 2.0")
    p.close()
    assert "x2/qtl/seed1: R 2.0" in buf.getvalue() and "1/2" in buf.getvalue()


def test_cli_study_gives_one_line_errors(capsys):
    from tk_casadi.cli import main

    assert main(["study", "nosuch"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no study named 'nosuch'" in err[0] and "cartpole" in err[0]
    assert main(["study", "cartpole", "--quick", "--algorithms", "pilco", "bogus"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'bogus'" in err[0]
    assert main(["study", "cartpole", "--quick", "--targets", "x9"]) == 2
    assert "no target(s) ['x9']" in capsys.readouterr().err
    assert main(["study", "cartpole", "--seeds", "0"]) == 2
    assert "--seeds must be >= 1" in capsys.readouterr().err
    assert main(["study", "cartpole", "--episodes", "0"]) == 2
    assert "--episodes must be >= 1" in capsys.readouterr().err


def test_episodes_option_changes_the_run_configuration_and_says_so(tmp_path):
    """``--episodes N``: every run gets 1 + N target episodes, the report's notes say it,
    and a run file of the default count is not reused for it."""
    import argparse

    from tk_casadi.cli.study import add_study_arguments, study_from_args

    p = argparse.ArgumentParser()
    add_study_arguments(p)
    default = study_from_args(p.parse_args(["cartpole", "--quick"]))
    longer = study_from_args(p.parse_args(["cartpole", "--quick", "--episodes", "3"]))
    assert (default.episodes, longer.episodes) == (2, 3)
    assert longer.notes[:-1] == default.notes
    assert "1 + 3 per run" in longer.notes[-1] and "default is 1 + 2" in longer.notes[-1]
    assert default.with_episodes(default.episodes) is default
    same = study_from_args(p.parse_args(["cartpole", "--quick", "--episodes", "2"]))
    assert same == default
    # a finished run of the default count fails validation for the longer study
    from tk_casadi.study.runner import validate_run

    record = {"algorithm": "pilco", "seed": 0, "rewards": [0.0] * 3}
    with pytest.raises(DataError, match="needs 4 rewards"):
        validate_run(record, "pilco", 0, longer.episodes)


def test_the_catalog_studies_match_the_paper_tables():
    from tk_casadi.study import get_study
    from tk_casadi.transfer.algorithms import PAPER_ROWS

    cp, mc, heli = (get_study(n) for n in ("cartpole", "mountain_car", "helicopter"))
    assert [t.params["pole_mass"] for t in cp.targets] == [0.25, 1.0, 1.5, 2.0]
    assert [t.params["engine_power"] for t in mc.targets] == [0.5, 1.5, 3.0]
    assert heli.plant == "quadcopter" and heli.targets[0].plant == "helicopter"
    for cfg in (cp, mc, heli):
        assert cfg.algorithms == PAPER_ROWS and len(cfg.seeds) >= 5
        assert set(cfg.paper) == {t.name for t in cfg.targets}
        for t in cfg.targets:
            assert set(PAPER_ROWS) <= set(cfg.paper[t.name])
    assert cp.paper["x2"]["tk_laza"] == ["383.37", "34.00", "6"]
    assert mc.paper["x1.5"]["tk_laza"] == ["289.75", "24.23", "3"]
    assert heli.paper["helicopter"]["reference"] == ["-", "126.79", "-"]
    # the learned sources give the paper's m: (random + controlled) x episode steps
    assert (mc.source.random_episodes + mc.source.episodes) * 40 == 400
    assert (heli.source.random_episodes + heli.source.episodes) * 50 == 1500


# ------------------------------------------------------------------------- summarise
def test_summarise_gives_each_cell_the_mean_std_and_count_of_the_run_files(local_study):
    out, res = local_study
    cfg = res.config
    stats = summarise(res)
    assert set(stats) == {("x2", a) for a in cfg.algorithms}
    for a in cfg.algorithms:
        recs = [json.loads(run_path(out, "x2", a, s).read_text()) for s in cfg.seeds]
        cell = stats[("x2", a)]
        assert cell["seeds"] == len(recs) == 2
        for m in ("R", "P", "T"):
            vals = [r[m] for r in recs if r[m] is not None]
            c = cell[m]
            assert (c.n, c.nc) == (len(vals), len(recs) - len(vals))
            if vals:
                assert c.mean == pytest.approx(np.mean(vals), rel=1e-12)
                assert c.std == pytest.approx(np.std(vals), rel=1e-12, abs=1e-15)
            else:
                assert c.mean is None and c.std is None


def test_summarise_counts_unconverged_seeds_and_leaves_out_missing_runs():
    """A synthetic grid: T of 3, NC and 6 over three seeds; one (target, algorithm) with no
    run on disk; one seed missing."""
    from types import SimpleNamespace

    from tk_casadi.transfer.metrics import RPT

    def run(R, P, T, L=None):
        return SimpleNamespace(rpt=RPT(R, P, T), settled_at_failure=False, L=L, L_known=True)

    cfg = SimpleNamespace(targets=(SimpleNamespace(name="a"), SimpleNamespace(name="b")),
                          algorithms=("pilco", "qtl"), seeds=(0, 1, 2))
    runs = {("a", "pilco", 0): run(10.0, 3.0, 3), ("a", "pilco", 1): run(20.0, 5.0, None),
            ("a", "pilco", 2): run(60.0, 7.0, 6), ("b", "qtl", 1): run(5.0, 1.0, None),
            ("b", "pilco", 9): run(1.0, 1.0, 1)}  # seed 9 is not in the study
    stats = summarise(SimpleNamespace(config=cfg, runs=runs))
    assert set(stats) == {("a", "pilco"), ("b", "qtl")}
    cell = stats[("a", "pilco")]
    assert cell["seeds"] == 3
    assert (cell["R"].mean, cell["R"].n, cell["R"].nc) == (30.0, 3, 0)
    assert cell["R"].std == pytest.approx(np.sqrt(((10 - 30) ** 2 + 10**2 + 30**2) / 3))
    assert (cell["P"].mean, cell["P"].std) == (5.0, pytest.approx(np.sqrt(8 / 3)))
    assert (cell["T"].mean, cell["T"].std, cell["T"].n, cell["T"].nc) == (4.5, 1.5, 2, 1)
    assert cell["T"].text(1) == "4.5 ± 1.5 (1 NC)"
    assert (cell["L"].learned, cell["L"].known) == (0, 3)
    only = stats[("b", "qtl")]
    assert only["seeds"] == 1 and only["T"].mean is None and only["T"].nc == 1
    assert only["T"].text() == "NC" and only["R"].text() == "5.00"
