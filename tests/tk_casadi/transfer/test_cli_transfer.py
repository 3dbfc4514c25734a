"""The transfer commands: source (reproducible bit for bit), transfer, and the demo."""

from __future__ import annotations

import json

import numpy as np
import pytest

from tk_casadi.cli import main
from tk_casadi.transfer.artifact import load_source, shipped_source

TINY = ["--plant", "cartpole_symbolic", "--episodes", "1", "--basis", "4", "--max-iter", "3",
        "--horizon", "8", "--episode-steps", "8", "--seed", "2"]


def test_source_command_is_reproducible_bit_for_bit(tmp_path, capsys):
    assert main(["source", *TINY, "--out", str(tmp_path / "a")]) == 0
    assert main(["source", *TINY, "--out", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert out.count("sha256") == 6
    for name in ("manifest.json", "transitions.npz", "gp.npz", "policy.npz"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
    art = load_source(tmp_path / "a")
    assert art.m == 16 and art.seed == 2 and art.options().search.max_wall_time >= 1e9


def test_transfer_command_writes_run_and_plot(tmp_path, capsys):
    assert main(["source", *TINY, "--out", str(tmp_path / "src")]) == 0
    rc = main(["transfer", "--source", str(tmp_path / "src"), "--plant", "cartpole_symbolic",
               "--param", "pole_mass=1.0", "--algorithm", "tk_simple", "--episodes", "1",
               "--out", str(tmp_path / "run.json"), "--plot", str(tmp_path / "run.png")])
    assert rc == 0
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["algorithm"] == "tk_simple" and len(run["rewards"]) == 2
    assert run["config"]["plant_params"]["pole_mass"] == 1.0
    assert [e["kind"] for e in run["episodes"]] == ["given-policy", "policy"]
    assert run["episodes"][1]["n_prototypes"] == 8
    assert (tmp_path / "run.png").stat().st_size > 0
    out = capsys.readouterr().out
    # R, P, T on the target's scale (8 steps: at most 8, the cart-pole's success level
    # over the 8 tested states: 8 exp(-0.08)); L from the episodes' success flags
    assert run["scale"] == {"max_reward": 8.0,
                            "success_reward": pytest.approx(8 * np.exp(-0.08), rel=1e-14)}
    assert run["L"] is None and [e["success"] for e in run["episodes"]] == [False, False]
    assert "tk_simple: R" in out and " L never " in out and "success level 7.38" in out
    bad = main(["transfer", "--source", str(tmp_path / "nowhere"), "--episodes", "1"])
    assert bad == 2 and "manifest.json" in capsys.readouterr().err


def test_the_shipped_source_is_a_learned_cartpole_policy():
    art = load_source(shipped_source())
    assert art.plant_name == "cartpole" and art.plant_params["pole_mass"] == 0.5
    assert art.m == 240 and art.n_basis == 50 and art.seed == 4
    # the source run learned: its last episodes are swing-ups held upright (max 40)
    assert np.all(art.episode_rewards[-3:] > 30), art.episode_rewards


def test_demo_quick_runs_both_algorithms_in_two_processes(tmp_path, capsys):
    rc = main(["demo", "--quick", "--plot", str(tmp_path / "demo.png"),
               "--out", str(tmp_path / "demo.json")])
    assert rc == 0
    out = capsys.readouterr().out
    assert "| algorithm | seeds | R | P | T | L | learned |" in out
    assert "PILCO" in out and "TK_simple" in out
    assert "Success: the pole tip within 0.1 m of the upright target" in out
    runs = json.loads((tmp_path / "demo.json").read_text())
    assert all(r["scale"]["max_reward"] == 10.0 and "L" in r for r in runs)
    assert [r["algorithm"] for r in runs] == ["tk_simple_residual", "pilco"]
    assert all(len(r["rewards"]) == 2 for r in runs)
    assert runs[0]["config"]["plant_params"]["pole_mass"] == 1.0
    assert (tmp_path / "demo.png").stat().st_size > 0
