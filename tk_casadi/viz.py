"""Pictures of behaviour: the learning curve, predicted against real trajectories, videos.

* :func:`plot_learning`: the real and predicted reward per episode (integer episode
  ticks) beside the last controlled episode's state trajectories with the model's
  predicted mean ± 2σ (the picture PILCO users know);
* :func:`plot_trajectory`: that trajectory panel alone, for one episode record;
* :func:`render_frames` / :func:`write_video` / :func:`render_episode`: an episode of a
  MuJoCo-backed plant rendered with MuJoCo's offscreen renderer to a GIF (Pillow) or an
  MP4 (``ffmpeg`` on the ``PATH``).

Matplotlib (the ``plot`` extra) and Pillow are imported only when a picture is drawn.
Rendering needs an OpenGL backend chosen *before* MuJoCo is imported: ``MUJOCO_GL=egl``
(Debian packages ``libegl1 libegl-mesa0 libgl1-mesa-dri``) or ``MUJOCO_GL=osmesa``
(``libosmesa6``); with ``MUJOCO_GL=disable`` (the test default) it raises
:class:`~tk_casadi.errors.OptionError` with that advice.
"""

from __future__ import annotations

import math
import os
import shutil
import subprocess
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from tk_casadi.errors import DataError, OptionError
from tk_casadi.learner import EpisodeRecord, LearningLog

__all__ = ["check_video", "plot_learning", "plot_trajectory", "render_episode",
           "render_frames", "write_video"]

_RENDER_HELP = ("rendering needs MuJoCo's offscreen renderer: set MUJOCO_GL=egl (Debian: "
                "libegl1 libegl-mesa0 libgl1-mesa-dri) or MUJOCO_GL=osmesa (libosmesa6) "
                "before the plant is created")


def _last_predicted(records: Sequence[EpisodeRecord]) -> EpisodeRecord | None:
    for rec in reversed(records):
        if rec.predicted_means is not None:
            return rec
    return None


def plot_trajectory(record: EpisodeRecord, state_names: Sequence[str] | None = None,
                    dt: float = 1.0, axes=None):
    """Real states of an episode against the model's predicted mean ± 2σ.

    Parameters
    ----------
    record : EpisodeRecord with ``predicted_means`` / ``predicted_variances`` (H, D)
        (a controlled episode); the real ``states`` are (T+1, D)
    state_names : D labels (default ``x0, x1, ...``)
    dt : time step; the time axis is ``t * dt`` (steps for ``dt = 1``)
    axes : D matplotlib axes to draw into (default: a new figure)

    Returns
    -------
    matplotlib Figure
    """
    if record.predicted_means is None or record.predicted_variances is None:
        raise DataError(f"episode {record.episode} has no predicted trajectory (it ran "
                        f"without a policy search)")
    X = np.asarray(record.states, float)
    M = np.asarray(record.predicted_means, float)
    S = np.sqrt(np.maximum(np.asarray(record.predicted_variances, float), 0.0))
    D = X.shape[1]
    names = list(state_names) if state_names is not None else [f"x{i}" for i in range(D)]
    if len(names) != D:
        raise DataError(f"state_names has {len(names)} entries for {D} states")
    if axes is None:
        import matplotlib.pyplot as plt

        cols = 2 if D > 1 else 1
        fig, grid = plt.subplots(math.ceil(D / cols), cols, figsize=(4 * cols, 2.4 *
                                                                       math.ceil(D / cols)),
                                 squeeze=False)
        axes = grid.ravel()
        for ax in axes[D:]:
            ax.set_visible(False)
    else:
        axes = list(axes)
        if len(axes) < D:
            raise DataError(f"need {D} axes, got {len(axes)}")
    t_real = dt * np.arange(len(X))
    t_pred = dt * np.arange(1, len(M) + 1)
    for i in range(D):
        ax = axes[i]
        ax.fill_between(t_pred, M[:, i] - 2 * S[:, i], M[:, i] + 2 * S[:, i],
                        color="C1", alpha=0.25, label="predicted ± 2σ")
        ax.plot(t_pred, M[:, i], color="C1", lw=1.2, label="predicted mean")
        ax.plot(t_real, X[:, i], color="C0", lw=1.4, label="real")
        ax.set_ylabel(names[i])
        ax.set_xlabel("time (s)" if dt != 1.0 else "step")
    axes[0].legend(fontsize=7, loc="best")
    axes[0].set_title(f"episode {record.episode}: real vs predicted", fontsize=9)
    return axes[0].figure


def plot_learning(log: LearningLog, path: str | os.PathLike | None = None,
                  state_names: Sequence[str] | None = None, dt: float = 1.0,
                  title: str | None = None):
    """Reward per episode beside the last controlled episode's predicted trajectory.

    Parameters
    ----------
    log : LearningLog
    path : optional PNG (or any Matplotlib format) to write
    state_names : D labels of the state
    dt : time step of the trajectory panels (s)
    title : figure title (default ``PILCO on <plant>``)

    Returns
    -------
    matplotlib Figure
    """
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    records = log.records
    last = _last_predicted(records)
    D = np.asarray(records[0].states).shape[1]
    rows = max(1, math.ceil(D / 2)) if last is not None else 1
    cols = 3 if last is not None else 1
    fig = plt.figure(figsize=(4.2 * cols, max(3.2, 2.3 * rows)))
    grid = fig.add_gridspec(rows, cols)
    ax = fig.add_subplot(grid[:, 0])
    episodes = [r.episode for r in records]
    ax.plot(episodes, [r.reward for r in records], "o-", label="real")
    ax.plot(episodes, [r.predicted_return for r in records], "s--", label="predicted")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("episode")
    ax.set_ylabel("episode reward")
    ax.legend(fontsize=8)
    ax.set_title(title or f"PILCO on {log.plant_name}", fontsize=10)
    if last is not None:
        axes = [fig.add_subplot(grid[i // 2, 1 + i % 2]) for i in range(D)]
        plot_trajectory(last, state_names, dt, axes=axes)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=110)
    return fig


# ------------------------------------------------------------------------ videos
def render_frames(plant, states: np.ndarray, width: int = 320, height: int = 240,
                  camera_id: int | str = 0) -> list[np.ndarray]:
    """Images of a MuJoCo-backed plant at each state of an episode.

    Parameters
    ----------
    plant : a plant with a dm-control ``physics`` (e.g. ``models.load("cartpole")``)
    states : (T+1, D) states to show, set one by one with ``plant.reset(rng, x0=x)``
    width, height : image size in pixels
    camera_id : MuJoCo camera (index or name)

    Returns
    -------
    list of (height, width, 3) uint8 arrays
    """
    physics = getattr(plant, "physics", None)
    if physics is None or not hasattr(physics, "render"):
        raise OptionError(f"plant {getattr(plant, 'name', plant)!r} has no MuJoCo physics "
                          f"to render")
    if os.environ.get("MUJOCO_GL", "") == "disable":
        raise OptionError(f"MUJOCO_GL=disable: {_RENDER_HELP}")
    X = np.atleast_2d(np.asarray(states, float))
    rng = np.random.default_rng(0)  # unused: reset is given the state
    frames = []
    for x in X:
        plant.reset(rng, x0=x)
        try:
            img = physics.render(height=int(height), width=int(width), camera_id=camera_id)
        except Exception as exc:  # dm-control raises several types when no GL is present
            raise OptionError(f"{_RENDER_HELP} ({type(exc).__name__}: {exc})") from None
        frames.append(np.asarray(img, dtype=np.uint8).copy())
    return frames


def write_video(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: float) -> Path:
    """Write frames to ``path``: ``.gif`` with Pillow, ``.mp4`` with ``ffmpeg``.

    Parameters
    ----------
    frames : (H, W, 3) uint8 images, all of one size
    path : target file, ending in ``.gif`` or ``.mp4``
    fps : frames per second (> 0)
    """
    path = Path(path)
    if not frames:
        raise DataError("no frames to write")
    if not (fps > 0):
        raise OptionError(f"fps must be > 0, got {fps!r}")
    suffix = _video_kind(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        from PIL import Image

        images = [Image.fromarray(np.asarray(f, np.uint8)) for f in frames]
        images[0].save(path, save_all=True, append_images=images[1:], loop=0,
                       duration=max(1, round(1000 / fps)))
        return path
    h, w = np.asarray(frames[0]).shape[:2]  # .mp4, with ffmpeg (checked above)
    cmd = [shutil.which("ffmpeg"), "-y", "-loglevel", "error", "-f", "rawvideo",
           "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", f"{fps:g}", "-i", "-",
           "-pix_fmt", "yuv420p", "-vf", "pad=ceil(iw/2)*2:ceil(ih/2)*2", str(path)]
    data = b"".join(np.ascontiguousarray(f, np.uint8).tobytes() for f in frames)
    subprocess.run(cmd, input=data, check=True)
    return path


def _video_kind(path: Path) -> str:
    """``.gif`` or ``.mp4`` (OptionError for another suffix, or an MP4 without ffmpeg)."""
    suffix = path.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise OptionError(f"video file must end in .gif or .mp4, got {path.name!r}")
    if suffix == ".mp4" and shutil.which("ffmpeg") is None:
        raise OptionError("writing MP4 needs ffmpeg on the PATH (Debian: ffmpeg); "
                          "write a .gif instead")
    return suffix


def check_video(plant, path: str | os.PathLike) -> None:
    """Raise OptionError now if :func:`render_episode` of ``plant`` to ``path`` would
    fail later: a suffix other than ``.gif``/``.mp4``, no ffmpeg for an MP4, a plant
    without MuJoCo physics, or no working renderer (one small frame of the initial mean
    state is rendered; the plant is reset to that state).

    Commands call it before the first episode, so that a run is not lost to its video.
    """
    _video_kind(Path(path))
    render_frames(plant, np.asarray(plant.initial_mean)[None, :], width=16, height=16)


def render_episode(plant, states: np.ndarray, path: str | os.PathLike,
                   fps: float | None = None, width: int = 320, height: int = 240,
                   camera_id: int | str = 0) -> Path:
    """Render an episode's states (T+1, D) to a GIF or MP4 at real time (``1 / dt`` fps
    unless ``fps`` is given); see :func:`render_frames` and :func:`write_video`."""
    frames = render_frames(plant, states, width, height, camera_id)
    return write_video(frames, path, fps if fps is not None else 1.0 / plant.dt)
