"""What runs in a worker process: one target run, or the source run, and their progress.

Jobs are small frozen dataclasses that pickle (the source artefact travels inside the
job, so a Dask worker on another machine needs no shared folder). A worker only computes
and returns the result; the parent process writes it (see :mod:`tk_casadi.study.runner`).

Progress: the worker reports each episode through the job's ``progress`` channel: a
folder (local processes: one small file per worker process, replaced atomically, so a
killed worker can neither corrupt nor block the channel) or a Dask event topic
(``distributed.Worker.log_event``).
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["ReferenceJob", "RunJob", "SourceJob", "emit", "execute", "read_progress_dir"]

#: the BLAS thread count a study runs with: one, so that runs on different workers give the
#: same numbers for the same seed and do not oversubscribe the cores
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


@dataclass(frozen=True)
class RunJob:
    """One target run: ``algorithm`` on ``target`` with ``seed``.

    Attributes
    ----------
    key : str, ``<target>/<algorithm>/seed<k>`` (unique in a study)
    target, algorithm : str
    seed : int
    episodes : int, controlled target episodes after the first
    plant : str, registered plant name of the target
    params : dict, the target plant's full parameter set
    options : LearnerOptions of the run
    source : SourceArtifact (with ``m`` rows already selected), or a tuple of them for a
        multi-source row
    progress : (kind, where) of the progress channel, or None
    row : the study row's name when it is not the algorithm's (a row of several sources)
    """

    key: str
    target: str
    algorithm: str
    seed: int
    episodes: int
    plant: str
    params: dict
    options: object
    source: object
    progress: tuple | None = None
    row: str = ""


@dataclass(frozen=True)
class SourceJob:
    """The source run of a study that learns its source first."""

    key: str
    plant: str
    params: dict
    seed: int
    options: dict
    progress: tuple | None = None


@dataclass(frozen=True)
class ReferenceJob:
    """The reference controller (the LQR autopilot) on a target, one episode per seed."""

    key: str
    plant: str
    params: dict
    seeds: tuple[int, ...]
    steps: int | None = None
    progress: tuple | None = field(default=None)


def _worker_info() -> dict:
    return {"host": socket.gethostname(), "pid": os.getpid(),
            **{v: os.environ.get(v, "") for v in THREAD_VARS}}


def emit(progress: tuple | None, event: dict) -> None:
    """Send a progress event; never raises (progress must not cost a run)."""
    if progress is None:
        return
    kind, where = progress
    try:
        if kind == "dir":
            path = Path(where) / f"{socket.gethostname()}-{os.getpid()}.json"
            fd, tmp = tempfile.mkstemp(dir=where, prefix=".", suffix=".tmp")
            with os.fdopen(fd, "w") as fh:
                json.dump(event, fh)
            os.replace(tmp, path)
        elif kind == "dask":
            from distributed import get_worker

            get_worker().log_event(where, event)
    except Exception:  # noqa: BLE001 -- a lost progress line is harmless
        pass


def read_progress_dir(where) -> list[dict]:
    """The latest event of every worker process that wrote into ``where``."""
    events = []
    for path in Path(where).glob("*.json"):
        try:
            events.append(json.loads(path.read_text()))
        except (OSError, ValueError):
            continue
    return events


def _episode_callback(job, total: int):
    t0 = time.time()

    def on_episode(rec) -> None:
        emit(job.progress, {"key": job.key, "episode": rec.episode + 1, "of": total,
                            "reward": float(rec.reward), "time": time.time(),
                            "started": t0, "pid": os.getpid()})
    return on_episode


def _run(job: RunJob) -> dict:
    import models
    from tk_casadi.transfer.runner import run_transfer

    plant = models.load(job.plant, **job.params)
    emit(job.progress, {"key": job.key, "episode": 0, "of": job.episodes + 1,
                        "time": time.time(), "started": time.time(), "pid": os.getpid()})
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run = run_transfer(plant, job.source, job.algorithm, job.episodes, job.seed,
                           options=job.options,
                           on_episode=_episode_callback(job, job.episodes + 1))
    d = run.to_dict()
    d["transfer_config"] = d.pop("config")
    d["worker"] = _worker_info()
    counts: dict[str, int] = {}
    for w in caught:
        counts[w.category.__name__] = counts.get(w.category.__name__, 0) + 1
    d["warnings"] = counts  # e.g. GP fits that hit their iteration budget
    return d


def _source(job: SourceJob):
    import models
    from tk_casadi.transfer.artifact import source_from_log
    from tk_casadi.transfer.runner import run_source, source_options

    plant = models.load(job.plant, **job.params)
    kw = dict(job.options)
    gp_max_iter = kw.pop("gp_max_iter", None)
    init = kw.pop("init", "random")
    opts = source_options(**kw)
    if gp_max_iter is not None:
        opts = dataclasses.replace(opts, gp=dataclasses.replace(opts.gp, max_iter=gp_max_iter))
    expert = expert_start = None
    if init == "autopilot":
        from models.autopilot import Autopilot

        pilot = Autopilot(plant)
        expert, expert_start = pilot.action, pilot.start
    total = (1 if expert is not None else opts.initial_episodes) + opts.episodes
    t0 = time.perf_counter()
    log = run_source(plant, opts, job.seed, on_episode=_episode_callback(job, total),
                     expert=expert, expert_start=expert_start)
    return {"artifact": source_from_log(log, seed=job.seed),
            "wall_seconds": time.perf_counter() - t0, "worker": _worker_info()}


def _reference(job: ReferenceJob) -> dict:
    import numpy as np

    import models
    from models.autopilot import Autopilot, fly
    from tk_casadi.transfer.runner import INITIAL_STATE_STREAM

    plant = models.load(job.plant, **job.params)
    pilot = Autopilot(plant)
    # from the initial state of the seed's first target episode, as every row
    rewards = [float(fly(plant, np.random.default_rng([s, INITIAL_STATE_STREAM]),
                         steps=job.steps, autopilot=pilot)[2].sum()) for s in job.seeds]
    return {"seeds": list(job.seeds), "rewards": rewards, "worker": _worker_info()}


def execute(job):
    """Run a job in this process and return its result (a plain dict).

    The entry point every executor calls; importable by name, so Dask workers reach it
    through the installed package.
    """
    os.environ.setdefault("MUJOCO_GL", "disable")
    if isinstance(job, RunJob):
        return _run(job)
    if isinstance(job, SourceJob):
        return _source(job)
    if isinstance(job, ReferenceJob):
        return _reference(job)
    raise TypeError(f"not a study job: {type(job).__name__}")
