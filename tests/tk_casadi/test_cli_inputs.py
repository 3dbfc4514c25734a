"""Bad command-line input is refused in one line before any work: run lengths, video
files, malformed source artefacts; and ``--help`` reads as a description."""

from __future__ import annotations

import hashlib
import json
import shutil

import pytest

from tk_casadi.cli import main

try:
    from tk_casadi.transfer.artifact import shipped_source
except ImportError:  # an installation without the transfer package
    shipped_source = None

needs_transfer = pytest.mark.skipif(shipped_source is None, reason="no tk_casadi.transfer")


def _one_error_line(capsys) -> str:
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("tk-casadi: error: "), captured.err
    assert "episode" not in captured.out, "work started before the input was checked"
    return lines[0]


@needs_transfer
@pytest.mark.parametrize("flag", ["--horizon", "--episode-steps"])
@pytest.mark.parametrize("value", ["0", "-3"])
@pytest.mark.parametrize("command", ["transfer", "source"])
def test_run_lengths_below_one_are_refused_as_learn_refuses_them(capsys, tmp_path, flag,
                                                                value, command):
    """``transfer --horizon 0`` used to fall back to the source's horizon (``0 or
    default``); it is refused with learn's message, before a process is started."""
    assert main(["learn", "--horizon", value, "--episodes", "1"]) == 2
    learn = _one_error_line(capsys)
    if command == "transfer":
        args = ["transfer", "--source", str(shipped_source()), "--plant",
                "cartpole_symbolic", "--episodes", "1"]
    else:
        args = ["source", "--plant", "cartpole_symbolic", "--out", str(tmp_path / "s")]
    assert main([*args, flag, value]) == 2
    line = _one_error_line(capsys)
    field = flag.removeprefix("--").replace("-", "_")
    assert line == learn.replace("horizon", field)


@needs_transfer
def test_transfer_applies_given_run_lengths(tmp_path):
    """The override reaches the run (it used to be skipped for 0, and never checked)."""
    out = tmp_path / "run.json"
    assert main(["transfer", "--source", str(shipped_source()), "--plant",
                 "cartpole_symbolic", "--algorithm", "pilco", "--episodes", "1",
                 "--max-iter", "1", "--horizon", "3", "--episode-steps", "4",
                 "--out", str(out)]) == 0
    run = json.loads(out.read_text())
    options = run["config"]["options"]
    assert options["horizon"] == 3 and options["episode_steps"] == 4
    # the controlled episode was fitted on the random episode's 4 transitions
    assert [(e["kind"], e["n_real"]) for e in run["episodes"]] == [("random", 0),
                                                                   ("policy", 4)]


@pytest.mark.parametrize("plant, video, message", [
    ("cartpole", "last.txt", "must end in .gif or .mp4"),
    ("cartpole_symbolic", "last.gif", "no MuJoCo physics"),
    ("cartpole", "last.gif", "MUJOCO_GL"),
])
def test_video_is_checked_before_the_first_episode(capsys, tmp_path, monkeypatch, plant,
                                                   video, message):
    monkeypatch.setenv("MUJOCO_GL", "disable")
    assert main(["learn", "--plant", plant, "--episodes", "1", "--basis", "3",
                 "--horizon", "5", "--max-iter", "2", "--out", str(tmp_path / "run.json"),
                 "--video", str(tmp_path / video)]) == 2
    assert message in _one_error_line(capsys)
    assert not (tmp_path / "run.json").exists()


def _reseal(directory, edit) -> None:
    path = directory / "manifest.json"
    man = json.loads(path.read_text())
    man.pop("manifest_sha256")
    edit(man)
    canon = json.dumps(man, sort_keys=True, separators=(",", ":")).encode()
    man["manifest_sha256"] = hashlib.sha256(canon).hexdigest()
    path.write_text(json.dumps(man))


@needs_transfer
@pytest.mark.parametrize("params, message", [
    ({"pole_mass": "heavy"}, "pole_mass must be a finite number > 0, got 'heavy'"),
    ({"pole_mas": 1.0}, "unknown parameter"),
])
def test_demo_refuses_a_source_with_malformed_plant_parameters(capsys, tmp_path, params,
                                                               message):
    src = tmp_path / "src"
    shutil.copytree(shipped_source(), src)
    _reseal(src, lambda m: m["plant"]["params"].update(params))
    assert main(["demo", "--quick", "--source", str(src), "--plot",
                 str(tmp_path / "demo.png")]) == 2
    line = _one_error_line(capsys)
    assert str(src / "manifest.json") in line and message in line


@needs_transfer
def test_demo_refuses_a_target_mass_that_is_not_positive(capsys, tmp_path):
    assert main(["demo", "--quick", "--factor", "-1", "--plot",
                 str(tmp_path / "demo.png")]) == 2
    assert "--factor -1" in _one_error_line(capsys)


def test_help_opens_with_a_description_and_lists_every_command(capsys):
    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    text = capsys.readouterr().out
    description = text.split("\n\n")[1]
    assert "``" not in text and ":mod:" not in text
    assert description.rstrip().endswith(".") and "Trapper Keeper" in description
    for command in ("plants", "gp-demo", "learn", "source", "transfer", "demo", "export",
                    "study"):
        assert f"\n    {command} " in text
    assert "tk-casadi COMMAND --help" in text
