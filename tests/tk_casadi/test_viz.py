"""Pictures of behaviour: learning plot, trajectory panel, GIF writing, MuJoCo frames."""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from tk_casadi.errors import DataError, OptionError
from tk_casadi.learner import EpisodeRecord, LearningLog
from tk_casadi.viz import plot_learning, plot_trajectory, render_frames, write_video

ROOT = Path(__file__).resolve().parents[2]
T, H, D = 20, 15, 4


@functools.cache
def egl_missing() -> str | None:
    """Why MuJoCo cannot open an offscreen EGL context on this machine, None when it can.

    The rendering tests run in fresh processes with ``MUJOCO_GL=egl`` whatever the test
    session's ``MUJOCO_GL`` (``disable`` in CI and in ``tests/conftest.py``): a machine
    without a working EGL driver is the one reason to skip them, and it is detected by
    opening a context, not guessed from an error of the code under test. Once a context
    opens, any failure to render is a test failure.
    """
    probe = ("from mujoco.egl import GLContext\n"
             "ctx = GLContext(16, 16)\nctx.make_current()\nctx.free()\n")
    run = subprocess.run([sys.executable, "-c", probe], env=dict(os.environ, MUJOCO_GL="egl"),
                         capture_output=True, text=True, timeout=300)
    if run.returncode == 0:
        return None
    return (run.stderr.strip().splitlines() or [f"exit status {run.returncode}"])[-1]


def need_egl() -> None:
    why = egl_missing()
    if why is not None:
        pytest.skip(f"rendering unavailable: MuJoCo cannot open an EGL context here ({why})")


def _record(episode: int, predicted: bool, rng) -> EpisodeRecord:
    X = np.cumsum(rng.standard_normal((T + 1, D)) * 0.1, axis=0)
    return EpisodeRecord(
        episode=episode, kind="policy" if predicted else "random", reward=float(episode),
        predicted_return=float(episode) + 0.5 if predicted else float("nan"), n_real=0,
        n_prototypes=0, fit_seconds=0.0, search_seconds=0.0, interaction_seconds=0.0,
        search_status="", states=X, actions=np.zeros((T, 1)), rewards=np.zeros(T),
        predicted_means=X[1:H + 1] + 0.05 if predicted else None,
        predicted_variances=np.full((H, D), 0.01) if predicted else None)


def _log(rng) -> LearningLog:
    recs = [_record(0, False, rng)] + [_record(k, True, rng) for k in (1, 2, 3)]
    return LearningLog(plant_name="toy", records=recs, policy=None, theta=np.zeros(1),
                       model=None, spec=None)


def test_learning_plot_has_integer_episode_ticks_and_the_trajectory(tmp_path):
    log = _log(np.random.default_rng(0))
    fig = plot_learning(log, tmp_path / "run.png", state_names=["a", "b", "c", "d"], dt=0.1)
    assert (tmp_path / "run.png").stat().st_size > 10_000
    axes = fig.get_axes()
    assert len(axes) == 1 + D
    ticks = [t for t in axes[0].get_xticks() if 0 <= t <= 3]
    assert ticks and all(float(t).is_integer() for t in ticks)
    # the trajectory panel shows the last controlled episode: real line and predicted mean
    lines = axes[1].get_lines()
    np.testing.assert_allclose(lines[-1].get_ydata(), log.records[-1].states[:, 0])
    np.testing.assert_allclose(lines[0].get_ydata(), log.records[-1].predicted_means[:, 0])
    assert [ax.get_ylabel() for ax in axes[1:]] == ["a", "b", "c", "d"]


def test_trajectory_needs_a_prediction():
    rec = _record(0, False, np.random.default_rng(1))
    with pytest.raises(DataError, match="no predicted trajectory"):
        plot_trajectory(rec)
    rec = _record(1, True, np.random.default_rng(1))
    with pytest.raises(DataError, match="state_names"):
        plot_trajectory(rec, state_names=["a"])


def test_gif_keeps_every_distinct_frame(tmp_path):
    from PIL import Image

    frames = [np.full((24, 32, 3), 10 * k, np.uint8) for k in range(6)]
    path = write_video(frames, tmp_path / "v.gif", fps=10)
    with Image.open(path) as im:
        assert im.n_frames == 6 and im.size == (32, 24)
        im.seek(3)
        assert np.asarray(im.convert("RGB"))[0, 0, 0] == 30
    with pytest.raises(OptionError, match=".gif or .mp4"):
        write_video(frames, tmp_path / "v.avi", fps=10)
    with pytest.raises(DataError, match="no frames"):
        write_video([], tmp_path / "v.gif", fps=10)


@pytest.mark.skipif(shutil.which("ffmpeg") is None, reason="no ffmpeg")
def test_mp4_with_ffmpeg(tmp_path):
    frames = [np.full((24, 32, 3), 10 * k, np.uint8) for k in range(6)]
    assert write_video(frames, tmp_path / "v.mp4", fps=10).stat().st_size > 0


def test_render_refuses_without_a_renderer_or_physics(monkeypatch):
    import models

    monkeypatch.setenv("MUJOCO_GL", "disable")
    with pytest.raises(OptionError, match="MUJOCO_GL=egl"):
        render_frames(models.load("cartpole"), np.zeros((1, 4)))
    with pytest.raises(OptionError, match="no MuJoCo physics"):
        render_frames(models.load("cartpole_symbolic"), np.zeros((1, 4)))


def test_rendered_frames_are_not_blank(tmp_path):
    """In a fresh process with EGL (MuJoCo picks its GL backend at import)."""
    script = textwrap.dedent(f"""
        import numpy as np, models
        from tk_casadi.viz import render_frames
        plant = models.load("cartpole")
        states = np.array([[0.0, 0, 0.0, 0], [0.0, 0, np.pi, 0], [0.5, 0, np.pi / 2, 0]])
        np.save({str(tmp_path / "frames.npy")!r}, np.stack(render_frames(plant, states, 96, 72)))
    """)
    need_egl()
    env = dict(os.environ, MUJOCO_GL="egl")
    run = subprocess.run([sys.executable, "-c", script], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    frames = np.load(tmp_path / "frames.npy")
    assert frames.shape == (3, 72, 96, 3) and frames.dtype == np.uint8
    for f in frames:  # not one flat colour
        assert f.std() > 5 and len(np.unique(f.reshape(-1, 3), axis=0)) > 50
    # the pole hanging, upright and sideways gives three different pictures
    assert np.abs(frames[0].astype(int) - frames[1]).mean() > 0.5
    assert np.abs(frames[1].astype(int) - frames[2]).mean() > 0.5


def test_learn_video_writes_a_gif_of_the_last_episode(tmp_path):
    """``tk-casadi learn --video`` (MUJOCO_GL unset: the command picks EGL)."""
    need_egl()
    gif = tmp_path / "run.gif"
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    run = subprocess.run([sys.executable, "-m", "tk_casadi.cli", "learn", "--plant",
                          "cartpole", "--episodes", "1", "--basis", "3", "--horizon", "5",
                          "--max-iter", "2", "--video", str(gif)], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-2000:]
    from PIL import Image

    with Image.open(gif) as im:
        assert im.n_frames >= 2
        frame = np.asarray(im.convert("RGB"))
        assert frame.std() > 5
