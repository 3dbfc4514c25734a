"""The tk-casadi command line."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from tk_casadi.cli import main


def test_plants_lists_every_registered_plant(capsys):
    import models

    assert main(["plants"]) == 0
    out = capsys.readouterr().out
    for name in models.registered():
        assert f"{name}:" in out


def test_gp_demo_runs_and_reports_moment_matching(capsys):
    """The printed numbers say what they should. Bounds measured over seeds 0-11 of the
    demo (``--episodes 2``): held-out RMSE 0.01-0.26 of the target std, mean |z| 0.38-1.70
    (0.80 for calibrated Gaussian errors); moment-matched means within 1.8 Monte-Carlo
    standard errors, variances within 5.3 % of the Monte-Carlo variance (moment matching
    treats the non-Gaussian (sin, cos) input as Gaussian; the MC error alone is ~1 %)."""
    assert main(["gp-demo", "--episodes", "2"]) == 0
    out = capsys.readouterr().out
    assert "[4/4] done" in out
    # 2 episodes of 40 steps, 80 % of the transitions for training: 64 rows of 6 inputs
    assert "2 random-action episodes" in out and "on 64 transitions, 6 inputs" in out
    names = ["x", "x_dot", "theta", "theta_dot"]
    held = re.findall(r"held-out delta (\S+)\s*: RMSE (\S+) \(target std (\S+)\), "
                      r"mean \|z\| (\S+)", out)
    assert [h[0] for h in held] == names
    for _, rmse, std, z in held:
        assert float(rmse) < 0.5 * float(std) and 0.3 < float(z) < 2.5, (rmse, std, z)
    mm = re.findall(r"delta (\S+)\s*: mean\s+(\S+) \(MC\s+(\S+)\), var (\S+) \(MC (\S+)\)",
                    out)
    assert [m[0] for m in mm] == names
    n = int(re.search(r"vs (\d+) Monte-Carlo draws", out).group(1))
    for _, mean, mc_mean, var, mc_var in mm:
        mean, mc_mean, var, mc_var = map(float, (mean, mc_mean, var, mc_var))
        # the standard error of the MC mean is at most sqrt(var / n); 1e-5: print rounding
        assert abs(mean - mc_mean) <= 5 * np.sqrt(mc_var / n) + 1e-5, (mean, mc_mean)
        assert abs(var - mc_var) <= 0.1 * mc_var, (var, mc_var)


def test_learn_writes_log_and_plot(tmp_path, capsys):
    out_json = tmp_path / "run.json"
    out_png = tmp_path / "run.png"
    rc = main(["learn", "--plant", "cartpole_symbolic", "--param", "pole_mass=1.0",
               "--episodes", "1", "--basis", "4", "--horizon", "8", "--max-iter", "3",
               "--out", str(out_json), "--plot", str(out_png)])
    assert rc == 0
    log = json.loads(out_json.read_text())
    assert log["overrides"] == {"pole_mass": 1.0}
    assert [e["kind"] for e in log["episodes"]] == ["random", "policy"]
    assert out_png.stat().st_size > 0
    assert "episode  1" in capsys.readouterr().out


def test_learn_rejects_unknown_parameter(capsys):
    assert main(["learn", "--plant", "cartpole_symbolic", "--param", "pole_colour=3"]) == 2
    assert "unknown parameter" in capsys.readouterr().err


def test_an_unknown_plant_is_one_unquoted_line(capsys):
    """UnknownPlantError is a KeyError, whose str() would wrap the message in quotes."""
    code = main(["learn", "--plant", "gymnasium:CartPole-v1", "--episodes", "0"])
    err = capsys.readouterr().err.strip()
    assert code != 0 and len(err.splitlines()) == 1
    assert err.startswith("tk-casadi: error: no plant named 'gymnasium:CartPole-v1';"), err


# ----------------------------------------------------------------- issue 8, items 6, 8, 9
def _strict(path):
    """Parse a JSON file, refusing NaN/Infinity literals (as strict parsers do)."""
    def reject(token):
        raise ValueError(f"bare {token} in {path}")
    return json.loads(Path(path).read_text(), parse_constant=reject)


TINY_LEARN = ["learn", "--plant", "cartpole_symbolic", "--episodes", "1", "--basis", "3",
              "--horizon", "5", "--max-iter", "2"]


def test_param_values_are_parsed_by_the_declared_type(tmp_path):
    out = tmp_path / "run.json"
    assert main([*TINY_LEARN, "--param", "episode_steps=6", "--param", "pole_mass=1",
                 "--out", str(out)]) == 0
    log = _strict(out)
    assert log["overrides"] == {"episode_steps": 6, "pole_mass": 1.0}
    assert isinstance(log["overrides"]["episode_steps"], int)
    # the override reached the episodes: the model of the one controlled episode was fitted
    # on the random episode's transitions, 6 of them (the plant's default is 40)
    assert log["plant_info"]["params"]["episode_steps"] == 6
    assert len(log["model"]["inputs"]) == len(log["model"]["targets"]) == 6


def test_parse_params_types_and_messages():

    from tk_casadi.cli.common import parse_params
    from tk_casadi.errors import OptionError

    assert parse_params(["substeps=3", "dt=0.05"], "cartpole") == {"substeps": 3, "dt": 0.05}
    assert type(parse_params(["dt=1"], "cartpole")["dt"]) is float
    for bad, name in (("episode_steps=2.5", "episode_steps"), ("pole_mass=heavy", "pole_mass"),
                      ("substeps=", "substeps")):
        with pytest.raises(OptionError, match=f"--param {name}: expected an? (int|float)"):
            parse_params([bad], "cartpole")
    with pytest.raises(OptionError, match="NAME=VALUE"):
        parse_params(["pole_mass"], "cartpole")


def test_bad_param_value_is_one_line_naming_the_parameter(capsys):
    assert main([*TINY_LEARN, "--param", "episode_steps=2.5"]) == 2
    err = capsys.readouterr().err
    assert "--param episode_steps" in err and len(err.strip().splitlines()) == 1


def test_unwritable_out_is_refused_before_the_first_episode(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    for flag in ("--out", "--plot"):
        rc = main([*TINY_LEARN, flag, str(blocker / "sub" / "run.x")])
        cap = capsys.readouterr()
        assert rc == 2 and "cannot be written" in cap.err and "nothing was run" in cap.err
        assert "episode" not in cap.out  # refused before any work
    assert main([*TINY_LEARN, "--out", str(tmp_path)]) == 2  # a folder, not a file
    assert "is a folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file"]  # no probe left


def test_a_failed_write_after_the_run_goes_to_a_fallback_file(tmp_path, capsys,
                                                            monkeypatch):
    """The disk fills up after the run: the results go to the temporary folder, and the
    message says where (nothing computed is lost)."""
    import errno

    import tk_casadi.results as results

    target = tmp_path / "run.json"
    real = results.write_json_atomic

    def full_disk(path, payload):
        if Path(path) == target:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(path, payload)

    monkeypatch.setattr(results, "write_json_atomic", full_disk)
    assert main([*TINY_LEARN, "--out", str(target)]) == 0
    cap = capsys.readouterr()
    assert not target.exists() and "No space left on device" in cap.err
    fallback = Path(cap.err.split("wrote it to ")[1].split(" instead")[0])
    try:
        assert [e["kind"] for e in _strict(fallback)["episodes"]] == ["random", "policy"]
    finally:
        fallback.unlink()


def test_library_errors_are_one_line_and_bugs_keep_their_traceback(monkeypatch, capsys):

    import tk_casadi.cli.export as cli_export
    from tk_casadi.errors import NotPositiveDefiniteError

    def lib_error(args):
        raise NotPositiveDefiniteError("kernel matrix of output 2 is not positive definite")

    monkeypatch.setattr(cli_export, "_cmd_export", lib_error)
    assert main(["export", "whatever.json", "--out", "x"]) == 2
    assert "not positive definite" in capsys.readouterr().err

    def floating(args):
        raise FloatingPointError("overflow in exp")

    monkeypatch.setattr(cli_export, "_cmd_export", floating)
    assert main(["export", "whatever.json", "--out", "x"]) == 2

    def bug(args):
        raise KeyError("a_typo")

    monkeypatch.setattr(cli_export, "_cmd_export", bug)
    with pytest.raises(KeyError):
        main(["export", "whatever.json", "--out", "x"])


def test_transfer_outputs_are_strict_json(tmp_path):
    """The first target episode has no predicted return: it is stored as null."""
    src = tmp_path / "src"
    assert main(["source", "--plant", "cartpole_symbolic", "--episodes", "1", "--basis", "3",
                 "--max-iter", "2", "--horizon", "5", "--episode-steps", "5",
                 "--out", str(src)]) == 0
    out = tmp_path / "run.json"
    assert main(["transfer", "--source", str(src), "--plant", "cartpole_symbolic",
                 "--param", "pole_mass=1.0", "--episodes", "1", "--max-iter", "2",
                 "--out", str(out)]) == 0
    run = _strict(out)
    assert run["episodes"][0]["predicted_return"] is None


def test_limit_blas_threads_sets_one_thread_unless_the_user_sized_the_pools():
    """Run in a fresh process: the limit is process-wide."""
    import subprocess
    import sys

    code = ("import numpy, os; from threadpoolctl import threadpool_info; "
            "from tk_casadi.cli.common import limit_blas_threads; "
            "r = limit_blas_threads(); "
            "n = [i['num_threads'] for i in threadpool_info() if i['user_api'] == 'blas']; "
            "print(r, n, os.environ.get('OPENBLAS_NUM_THREADS'))")
    env = {k: v for k, v in __import__("os").environ.items()
           if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, check=True).stdout.split()
    assert out[0] == "1" and out[-1] == "1" and "1]" in out[-2]
    env["OMP_NUM_THREADS"] = "2"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=env, check=True).stdout.split()
    assert out[0] == "None"


# ------------------------------------------------------------- chance constraints (issue 27)
def test_parse_constraint_reads_names_indices_open_sides_and_risks():
    import math

    from tk_casadi.cli.common import parse_constraint
    from tk_casadi.errors import OptionError

    names = ("x", "x_dot", "theta", "theta_dot")
    b = parse_constraint("x0:-1.0:1.0", names, risk=0.1, kappa="cantelli")
    assert (b.index, b.lower, b.upper, b.risk, b.kappa) == (0, -1.0, 1.0, 0.1, "cantelli")
    b = parse_constraint("theta_dot::20:0.01", names)
    assert (b.index, b.lower, b.upper, b.risk) == (3, -math.inf, 20.0, 0.01)
    for text, message in [("x:1", "STATE:LOWER:UPPER"), ("y:0:1", "unknown state 'y'"),
                          ("x9:0:1", "unknown state"), ("x:a:1", "LOWER must be a number"),
                          ("x:1:0", "lower must be below upper"), ("x::", "finite"),
                          ("x:0:1:1.5", "risk must be"), ("x:0::0.9", "above 0.5 on a side")]:
        with pytest.raises(OptionError, match=message):
            parse_constraint(text, names)


def test_learn_with_the_rail_as_a_constraint_records_events_and_feasibility(tmp_path, capsys):
    out_json = tmp_path / "run.json"
    rc = main(["learn", "--plant", "cartpole", "--param", "track_limit=0.3", "--constrained",
               "--constraint", "theta_dot::25", "--episodes", "1", "--basis", "4",
               "--horizon", "6", "--max-iter", "3", "--out", str(out_json)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "constraint: x in [-0.3, 0.3] with probability >= 0.95" in out
    assert "constraint: theta_dot in [-inf, 25]" in out
    log = json.loads(out_json.read_text())
    assert [c["kappa"] for c in log["options"]["constraints"]] == ["gaussian", "gaussian"]
    per_episode = log["constraints"]
    assert len(per_episode) == 2 and isinstance(per_episode[1]["search_feasible"], bool)
    # 6 random steps rarely reach 0.3 m, but every recorded event is the rail's
    assert all(e["kind"] == "track_limit" for ep in per_episode for e in ep["events"])


def test_constrained_needs_a_plant_that_states_limits(capsys):
    assert main(["learn", "--plant", "cartpole", "--constrained", "--episodes", "1"]) == 2
    assert "states no limits" in capsys.readouterr().err


def test_learn_takes_a_risk_schedule_and_the_infeasible_start_rule(tmp_path):
    out_json = tmp_path / "run.json"
    rc = main(["learn", "--plant", "cartpole", "--param", "track_limit=0.3", "--constrained",
               "--risk", "0.1", "--risk-schedule", "1,0.5", "--infeasible-start", "both",
               "--episodes", "1", "--basis", "4", "--horizon", "6", "--max-iter", "3",
               "--out", str(out_json)])
    assert rc == 0
    options = json.loads(out_json.read_text())["options"]
    assert options["constraint_risk_schedule"] == [1.0, 0.5, 0.1]
    assert options["search"]["infeasible_start"] == "both"


@pytest.mark.parametrize("extra, message", [
    (["--risk-schedule", "1,1"], "acts on constraints only"),
    (["--infeasible-start", "both"], "acts on constraints only"),
    (["--constrained", "--risk-schedule", "1,x"], "comma-separated numbers"),
    (["--constrained", "--risk-schedule", "1,0"], "risk"),
])
def test_constraint_options_without_constraints_or_malformed_are_refused(extra, message,
                                                                         capsys):
    argv = ["learn", "--plant", "cartpole", "--param", "track_limit=0.3", "--episodes", "1"]
    assert main(argv + extra) == 2
    assert message in capsys.readouterr().err
