"""A study folder and its one runner: an interrupted study cancels what has not started and
keeps what finished, ``report_only`` moves and writes no result, and a second runner on the
same folder is refused.

The executor tests run cheap stand-in jobs (:func:`fake_execute`, a sleep) through the real
executors; the study tests run the tiny cart-pole study of ``test_study.py``.
"""

from __future__ import annotations

import errno
import io
import json
import multiprocessing
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.tk_casadi.test_study import small_config
from tk_casadi.errors import StudyFolderError
from tk_casadi.results import write_result
from tk_casadi.study import executors, run_study
from tk_casadi.study.executors import DaskExecutor, LocalExecutor
from tk_casadi.study.runner import LOCK_FILE, run_path

ROOT = Path(__file__).resolve().parents[2]


# ----------------------------------------------------------------- stand-in jobs
@dataclass(frozen=True)
class FakeJob:
    key: str
    seconds: float
    where: str


def fake_execute(job: FakeJob) -> dict:
    """A job that marks its start and end in ``where`` and sleeps between (importable by
    the workers)."""
    Path(job.where, f"started-{job.key}").touch()
    time.sleep(job.seconds)
    Path(job.where, f"finished-{job.key}").touch()
    return {"key": job.key}


def _started(where: Path) -> set[str]:
    return {p.name.removeprefix("started-") for p in where.glob("started-*")}


def _stop_counts(said: list[str]) -> dict[str, int]:
    line = [s for s in said if "queued job(s) cancelled" in s]
    assert len(line) == 1, said
    m = re.search(r"(\d+) queued job\(s\) cancelled, (\d+) running job\(s\) stopped.*?"
                  r"(\d+) finished result\(s\) kept", line[0])
    assert m, line[0]
    lost = re.search(r"(\d+) finished result\(s\) lost", line[0])
    return {"cancelled": int(m[1]), "stopped": int(m[2]), "kept": int(m[3]),
            "lost": int(lost[1]) if lost else 0}


def test_an_error_in_the_parent_cancels_the_queued_jobs_instead_of_computing_them(
        tmp_path, monkeypatch):
    """Disk full while writing the second result: the queued jobs never run."""
    monkeypatch.setattr(executors, "execute", fake_execute)
    said: list[str] = []
    jobs = [FakeJob(f"j{i}", 0.3, str(tmp_path)) for i in range(8)]
    kept: list[str] = []

    def on_result(job, res):
        if kept:
            raise OSError(errno.ENOSPC, "No space left on device")
        kept.append(job.key)

    with pytest.raises(OSError, match="No space left"):
        LocalExecutor(1, log=said.append).run(jobs, on_result, lambda j, e: None)
    started = _started(tmp_path)
    time.sleep(1.0)
    assert _started(tmp_path) == started          # nothing runs after run() has returned
    assert len(started) <= 5                      # not the eight of them
    assert not multiprocessing.active_children()  # and no worker is left
    n = _stop_counts(said)
    assert (n["kept"], n["lost"]) == (1, 1)
    # the pool had handed the worker at most three jobs (the running one and two queued
    # for it); only those and the two finished ones may have started
    assert sum(n.values()) == 8 and n["cancelled"] >= 3
    assert len(started) <= n["kept"] + n["lost"] + n["stopped"] <= 5


def _interruptible() -> None:
    """SIGINT raises KeyboardInterrupt, as in a terminal or a notebook, even when the
    test run was started with SIGINT ignored (``nohup cmd &`` from a script: Python then
    keeps it ignored)."""
    signal.signal(signal.SIGINT, signal.default_int_handler)


def test_sigint_to_the_parent_stops_running_jobs_and_keeps_every_finished_result(
        tmp_path, monkeypatch):
    """A notebook's interrupt: a result that finished while the parent was busy is still
    handed over; the running jobs are stopped at once, not run to their end."""
    monkeypatch.setattr(executors, "execute", fake_execute)
    previous = signal.getsignal(signal.SIGINT)
    _interruptible()
    try:
        _sigint_to_the_parent(tmp_path)
    finally:
        signal.signal(signal.SIGINT, previous)


def _sigint_to_the_parent(tmp_path) -> None:
    said: list[str] = []
    jobs = [FakeJob("a", 0.05, str(tmp_path)), FakeJob("b", 0.3, str(tmp_path))] + [
        FakeJob(f"long{i}", 20.0, str(tmp_path)) for i in range(6)]
    got: list[str] = []
    box: dict = {}

    def on_result(job, res):
        if job.key == "a":   # "b" finishes meanwhile, unseen, and two long jobs start
            deadline = time.time() + 60
            while time.time() < deadline and not (tmp_path / "finished-b").exists():
                time.sleep(0.05)
            time.sleep(0.5)
        got.append(job.key)

    def on_tick():
        if "a" in got and "t" not in box:
            box["t"] = time.perf_counter()
            os.kill(os.getpid(), signal.SIGINT)   # to this process alone
            time.sleep(1.0)

    with pytest.raises(KeyboardInterrupt):
        LocalExecutor(2, log=said.append).run(jobs, on_result, lambda j, e: None, on_tick)
    assert time.perf_counter() - box["t"] < 10.0   # the 30 s jobs were not waited for
    assert got == ["a", "b"]                         # "b" finished, unseen, and is kept
    assert not multiprocessing.active_children()
    n = _stop_counts(said)
    assert n["kept"] == 2 and n["lost"] == 0 and n["stopped"] >= 2
    assert sum(n.values()) == 8
    assert "KeyboardInterrupt" in [s for s in said if "cancelled" in s][0]


def test_dask_cancels_what_the_cluster_has_not_run_when_the_parent_stops(tmp_path,
                                                                         monkeypatch):
    distributed = pytest.importorskip("distributed")
    monkeypatch.setattr(executors, "execute", fake_execute)
    cluster = distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False,
                                       dashboard_address=None, silence_logs=50)
    client = distributed.Client(cluster)
    try:
        said: list[str] = []
        jobs = [FakeJob(f"j{i}", 0.5, str(tmp_path)) for i in range(8)]

        def on_result(job, res):
            raise OSError(errno.ENOSPC, "No space left on device")

        with pytest.raises(OSError) as caught:   # the traceback keeps run()'s frame alive
            DaskExecutor(client, log=said.append).run(jobs, on_result, lambda j, e: None)
        deadline = time.time() + 10
        while time.time() < deadline and any(client.processing().values()):
            time.sleep(0.1)
        started = _started(tmp_path)
        time.sleep(1.5)
        assert _started(tmp_path) == started and len(started) <= 3
        assert not any(client.processing().values())
        n = _stop_counts(said)
        assert n["lost"] == 1 and n["cancelled"] + n["stopped"] >= 5
        assert sum(n.values()) == 8
        del caught
    finally:
        client.close()
        cluster.close()


# ----------------------------------------------------------------- tiny real studies
def _config(**kw):
    return small_config(**{"seeds": (0,), "algorithms": ("pilco", "qtl"), "episodes": 1,
                           **kw})


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    out = tmp_path_factory.mktemp("made") / "study"
    res = run_study(_config(), out, workers=2, stream=io.StringIO())
    assert len(res.computed) == 2 and not res.failed
    return out


def _copy(made: Path, to: Path) -> Path:
    shutil.copytree(made, to)
    return to


OUTPUTS = {"table.md", "table.csv", "runs.csv", "paired.csv", "paired_summary.csv",
           "curves.png", "report.md", "study.log", LOCK_FILE}


def _state(folder: Path) -> dict[str, bytes]:
    """Every file of the folder but the report outputs and the log (what report-only
    writes) and the lock file (which every session takes)."""
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file() and p.name not in OUTPUTS}


def test_report_only_with_extend_moves_renames_and_writes_no_result(made, tmp_path):
    out = _copy(made, tmp_path / "study")
    before = _state(out)
    log = io.StringIO()
    res = run_study(_config(episodes=2), out, extend=True, report_only=True, stream=log)
    assert _state(out) == before        # no file moved, renamed, written or deleted
    assert not list(out.rglob("*.bad-*"))
    assert res.computed == [] and res.redone == [] and res.runs == {}
    assert sorted(res.missing) == ["x2/pilco/seed0", "x2/qtl/seed0"]
    text = log.getvalue()
    assert "moved aside" not in text and "redone" not in text
    assert text.count("; left in place") == 2 and "2 file(s) not used" in text
    assert (out / "report.md").exists()
    # the matching configuration reports both runs, again without touching them
    res = run_study(_config(), out, report_only=True, stream=io.StringIO())
    assert sorted(res.reused) == ["x2/pilco/seed0", "x2/qtl/seed0"]
    assert _state(out) == before
    # a tampered file is reported as not used and left as it is
    bad = run_path(out, "x2", "qtl", 0)
    bad.write_text(bad.read_text()[:100])
    before = _state(out)
    log = io.StringIO()
    res = run_study(_config(), out, report_only=True, stream=log)
    assert res.reused == ["x2/pilco/seed0"] and _state(out) == before
    assert f"{bad}: not used (" in log.getvalue()


def test_report_only_on_a_folder_without_a_study_fails_in_one_line_and_creates_nothing(
        tmp_path, capsys):
    from tk_casadi.cli import main

    nope = tmp_path / "nope"
    with pytest.raises(StudyFolderError, match="no study here"):
        run_study(_config(), nope, report_only=True, stream=io.StringIO())
    assert not nope.exists()
    assert main(["study", "cartpole", "--quick", "--report-only", "--out", str(nope)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no study here" in err[0] and str(nope) in err[0]
    assert not nope.exists()
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(StudyFolderError, match="no study here"):
        run_study(_config(), empty, report_only=True, stream=io.StringIO())
    assert list(empty.iterdir()) == []


def test_a_result_made_before_the_common_initial_states_is_not_reused(made, tmp_path):
    """Files whose configuration lacks the initial-state generator are of the old
    sampling and must be recomputed, not reused."""
    out = _copy(made, tmp_path / "study")
    path = run_path(out, "x2", "pilco", 0)
    rec = json.loads(path.read_text())
    old = {k: v for k, v in rec["config"].items() if k != "initial_state_seed"}
    assert old != rec["config"]
    write_result(path, {k: v for k, v in rec.items()
                        if k not in ("config", "config_hash", "versions")}, old)
    log = io.StringIO()
    res = run_study(_config(), out, report_only=True, stream=log)
    assert res.reused == ["x2/qtl/seed0"] and res.missing == ["x2/pilco/seed0"]
    assert "another configuration" in log.getvalue()


_RUNNER = """
import io, sys
from tests.tk_casadi.test_study import small_config
from tk_casadi.study import run_study
if __name__ == "__main__":
    run_study(small_config(seeds=(0, 1, 2), algorithms=("pilco", "qtl"), episodes=1),
              sys.argv[1], workers=1)
"""


def _start_runner(tmp_path: Path, out: Path) -> subprocess.Popen:
    script = tmp_path / "runner.py"
    script.write_text(_RUNNER)
    env = dict(os.environ, PYTHONPATH=str(ROOT), MUJOCO_GL="disable", MPLBACKEND="Agg")
    return subprocess.Popen([sys.executable, str(script), str(out)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=_default_sigint)


def _default_sigint() -> None:
    """In the child before it starts: SIGINT back to its default, so that the Python it
    runs raises KeyboardInterrupt on it (an ignored SIGINT is inherited and kept)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _wait_for(cond, proc, seconds=240.0):
    deadline = time.time() + seconds
    while time.time() < deadline and not cond():
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.1)
    assert cond(), "timed out"


def test_a_second_runner_on_the_folder_is_refused_naming_the_first(tmp_path):
    out = tmp_path / "shared"
    proc = _start_runner(tmp_path, out)
    try:
        _wait_for(lambda: (out / ".progress").is_dir() and any(
            (out / ".progress").glob("*.json")), proc)
        lock = (out / LOCK_FILE).read_text()
        assert f"PID {proc.pid} on " in lock
        # a write of the first runner in flight: the second must not delete it
        tmp = out / "runs" / "x2" / ".pilco_seed2.json.abcd.tmp"
        tmp.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text("{")
        for kw in ({}, {"report_only": True}, {"extend": True}):
            with pytest.raises(StudyFolderError, match=rf"PID {proc.pid}\b"):
                run_study(_config(seeds=(0, 1, 2)), out, workers=1, stream=io.StringIO(),
                          **kw)
            assert tmp.exists()
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
    # a killed runner holds no lock: the folder is usable at once
    res = run_study(_config(seeds=(0, 1, 2)), out, report_only=True, stream=io.StringIO())
    assert len(res.runs) + len(res.missing) == 6


def test_sigint_to_a_study_says_what_was_cancelled_and_kept_and_resumes(tmp_path):
    out = tmp_path / "interrupted"
    proc = _start_runner(tmp_path, out)
    try:
        _wait_for(lambda: any((out / "runs").rglob("*_seed*.json")), proc)
        os.kill(proc.pid, signal.SIGINT)     # the parent alone, as a notebook does
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
    assert "KeyboardInterrupt" in stderr
    on_disk = sorted(p.name for p in (out / "runs").rglob("*_seed*.json"))
    assert 1 <= len(on_disk) < 6
    line = [s for s in stdout.splitlines() if "queued run(s) cancelled" in s]
    assert len(line) == 1, stdout
    m = re.search(r"(\d+) queued run\(s\) cancelled, (\d+) running run\(s\) stopped.*?"
                  r"(\d+) of 6 runs on disk", line[0])
    assert m and int(m[3]) == len(on_disk), line[0]
    assert int(m[1]) + int(m[2]) == 6 - len(on_disk)
    assert line[0] in (out / "study.log").read_text()
    assert not list(out.rglob("*.tmp"))
    res = run_study(_config(seeds=(0, 1, 2)), out, report_only=True, stream=io.StringIO())
    assert sorted(f"{k[1]}_seed{k[2]}.json" for k in res.runs) == on_disk
