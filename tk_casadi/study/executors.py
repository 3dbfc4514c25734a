"""Where a study's jobs run: local worker processes or a Dask distributed cluster.

Both executors have one method, :meth:`run`, which runs :func:`tk_casadi.study.worker.execute`
on every job and calls back in the parent process:

* ``on_result(job, result)`` as soon as a job has finished (the parent writes the result
  file there, so a run is on disk the moment it is done);
* ``on_error(job, exc)`` for a job that raised, or whose worker died more than ``retries``
  times;
* ``on_tick()`` about twice a second (progress display).

**Local** (:class:`LocalExecutor`): a :class:`concurrent.futures.ProcessPoolExecutor`
with the ``spawn`` start method (``forkserver`` on request; ``fork`` is refused: a worker
forked from a parent that has CasADi, IPOPT or MuJoCo loaded inherits their threads' and
locks' state) and one BLAS thread per worker. A worker that dies (killed, out of memory,
a crash in compiled code) breaks the pool: every unfinished job is put into a new pool,
and the jobs that were running when it broke count one attempt each. Each worker watches
its parent and exits when the parent is gone, so killing a study leaves no orphans.

**Dask** (:class:`DaskExecutor`): jobs are submitted to an existing cluster through
``distributed.Client`` with ``retries`` (a job that raised is retried) and ``pure=False``;
a job whose worker was lost is rescheduled by the scheduler, and one the scheduler gives
up on (``KilledWorker``) is resubmitted up to ``retries`` times.
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from tk_casadi.errors import OptionError
from tk_casadi.study.worker import THREAD_VARS, execute, read_progress_dir

__all__ = ["DaskExecutor", "LocalExecutor", "WorkerDiedError"]


class WorkerDiedError(RuntimeError):
    """A job's worker died more often than the retries allow."""


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(1.0)
        if os.getppid() != parent:
            os._exit(3)


def _init_worker(parent: int) -> None:
    os.environ.setdefault("MUJOCO_GL", "disable")
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()


class LocalExecutor:
    """Worker processes on this machine.

    Parameters
    ----------
    workers : int or None, number of worker processes (None: one per core)
    start_method : ``"spawn"`` (default) or ``"forkserver"``
    retries : how many times a job is put into a new pool after its worker died
    log : message sink
    """

    kind = "local"

    def __init__(self, workers: int | None = None, start_method: str = "spawn",
                 retries: int = 2, log: Callable[[str], None] = print) -> None:
        if start_method not in ("spawn", "forkserver"):
            raise OptionError(f"start_method must be 'spawn' or 'forkserver', got "
                              f"{start_method!r} (fork is not safe with CasADi/MuJoCo loaded)")
        if workers is not None and (not isinstance(workers, int) or workers < 1):
            raise OptionError(f"workers must be an integer >= 1, got {workers!r}")
        self.workers = workers or os.cpu_count() or 1
        self.start_method = start_method
        self.retries = int(retries)
        self.log = log
        self.progress_dir: str | None = None

    def describe(self) -> str:
        return f"{self.workers} local worker process(es) ({self.start_method})"

    def progress_channel(self, study_dir) -> tuple:
        self.progress_dir = str(study_dir)
        os.makedirs(self.progress_dir, exist_ok=True)
        return ("dir", self.progress_dir)

    def take_events(self) -> list[dict]:
        """The latest progress event of each worker process."""
        return read_progress_dir(self.progress_dir) if self.progress_dir else []

    def close(self) -> None:
        pass

    def run(self, jobs: Sequence, on_result: Callable, on_error: Callable,
            on_tick: Callable[[], None] = lambda: None) -> None:
        for var in THREAD_VARS:
            os.environ.setdefault(var, "1")
        os.environ.setdefault("MUJOCO_GL", "disable")
        ctx = multiprocessing.get_context(self.start_method)
        pending = list(jobs)
        attempts: dict[str, int] = {}
        while pending:
            n = max(1, min(self.workers, len(pending)))
            with ProcessPoolExecutor(max_workers=n, mp_context=ctx, initializer=_init_worker,
                                     initargs=(os.getpid(),)) as pool:
                futures = {pool.submit(execute, job): job for job in pending}
                pending = []
                running: set = set()
                broken = False
                while futures:
                    done, _ = wait(futures, timeout=0.5, return_when=FIRST_COMPLETED)
                    for fut in done:
                        job = futures.pop(fut)
                        try:
                            result = fut.result()
                        except BrokenProcessPool:
                            broken = True
                            pending.append(job)
                            if fut in running:
                                attempts[job.key] = attempts.get(job.key, 0) + 1
                        except Exception as exc:  # noqa: BLE001 -- reported per job
                            on_error(job, exc)
                        else:
                            on_result(job, result)
                    running = {f for f in futures if f.running()}
                    on_tick()
                    if broken:
                        pending.extend(futures.values())
                        futures.clear()
            if pending:
                retry = []
                for job in pending:
                    k = attempts.get(job.key, 0)
                    if k > self.retries:
                        on_error(job, WorkerDiedError(
                            f"the worker running {job.key} died {k} times"))
                    else:
                        if k:
                            self.log(f"a worker died while running {job.key}; retrying it "
                                     f"(attempt {k + 1})")
                        retry.append(job)
                pending = retry


class DaskExecutor:
    """An existing Dask distributed cluster.

    Parameters
    ----------
    scheduler : ``"tcp://host:port"`` of a running scheduler, or a ``distributed.Client``
    retries : retries of a job that raised or whose workers kept dying
    log : message sink
    """

    kind = "dask"

    def __init__(self, scheduler, retries: int = 2,
                 log: Callable[[str], None] = print) -> None:
        try:
            import distributed
        except ImportError as exc:
            raise OptionError("a Dask scheduler needs the dask extra: pip install "
                              "'tk_casadi[dask]' (dask[distributed])") from exc
        self._distributed = distributed
        if isinstance(scheduler, distributed.Client):
            self.client, self._own = scheduler, False
        else:
            if not isinstance(scheduler, str) or "://" not in scheduler:
                raise OptionError(f"scheduler must be an address like tcp://HOST:PORT, got "
                                  f"{scheduler!r}")
            try:
                self.client = distributed.Client(scheduler, timeout=30)
            except OSError as exc:
                raise OptionError(f"cannot reach the Dask scheduler at {scheduler} "
                                  f"({exc})") from None
            self._own = True
        self.retries = int(retries)
        self.log = log
        self.topic = f"tk-casadi-progress-{os.getpid()}-{id(self)}"
        self.events: list[dict] = []
        self._lock = threading.Lock()

    @property
    def workers(self) -> int:
        return max(1, len(self.client.scheduler_info().get("workers", {})))

    def describe(self) -> str:
        return f"Dask cluster at {self.client.scheduler.address} ({self.workers} worker(s))"

    def progress_channel(self, study_dir) -> tuple:
        def handler(event) -> None:
            _, msg = event
            with self._lock:
                self.events.append(msg)
        self.client.subscribe_topic(self.topic, handler)
        return ("dask", self.topic)

    def take_events(self) -> list[dict]:
        with self._lock:
            ev, self.events = self.events, []
        return ev

    def close(self) -> None:
        if self._own:
            self.client.close()

    def run(self, jobs: Sequence, on_result: Callable, on_error: Callable,
            on_tick: Callable[[], None] = lambda: None) -> None:
        dist = self._distributed
        resubmits: dict[str, int] = {}

        def submit(job):
            return self.client.submit(execute, job, pure=False, retries=self.retries,
                                      key=f"tk-casadi-{job.key}-{time.time_ns()}")

        futures = {submit(job): job for job in jobs}
        while futures:
            try:
                done, _ = dist.wait(list(futures), timeout=0.5, return_when="FIRST_COMPLETED")
            except dist.TimeoutError:
                done = set()
            except TimeoutError:
                done = set()
            for fut in done:
                job = futures.pop(fut)
                try:
                    result = fut.result()
                except dist.KilledWorker as exc:
                    k = resubmits.get(job.key, 0) + 1
                    resubmits[job.key] = k
                    if k > self.retries:
                        on_error(job, WorkerDiedError(f"{job.key}: {exc}"))
                    else:
                        self.log(f"Dask gave up on {job.key} after its workers died; "
                                 f"resubmitting it (attempt {k + 1})")
                        futures[submit(job)] = job
                except Exception as exc:  # noqa: BLE001 -- reported per job
                    on_error(job, exc)
                else:
                    on_result(job, result)
                finally:
                    fut.release()
            on_tick()
