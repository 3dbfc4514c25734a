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

**When the parent stops** (an exception in a callback, e.g. a disk full while writing a
result, or ``KeyboardInterrupt``: Ctrl-C, a notebook's interrupt, SIGINT to the parent
alone), :meth:`run` does not leave the remaining jobs to run for nothing: the jobs that
have not started are cancelled; the running ones are **stopped**, not waited for (local
workers are terminated; Dask is told to forget them: a task a Dask worker is executing
runs to its end in that worker's thread, and its result is dropped); every result that
had already come back is still handed to ``on_result`` (kept). Why stop rather than
finish the running jobs: a study's run takes minutes; a user who interrupts wants the
prompt back, and after a disk-full error the results could not be written anyway. What
happened is logged in one line and kept in :attr:`stopped` (a :class:`Stopped`); then
the exception propagates. Local workers ignore SIGINT: a Ctrl-C on a terminal, which
reaches the whole process group, is handled by the parent alone, in the same way.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field

from tk_casadi.errors import OptionError
from tk_casadi.study.worker import THREAD_VARS, execute, read_progress_dir

__all__ = ["DaskExecutor", "LocalExecutor", "Stopped", "WorkerDiedError"]


class WorkerDiedError(RuntimeError):
    """A job's worker died more often than the retries allow."""


@dataclass
class Stopped:
    """What :meth:`run` did with the jobs when the parent stopped (job keys).

    Attributes
    ----------
    reason : the exception's type and message
    cancelled : jobs that had not started (never run)
    stopped : jobs that were running (or already handed to a worker process, which had
        not begun them), stopped before their end (their work is lost)
    kept : jobs whose result was handed to ``on_result`` (before or while stopping)
    lost : jobs that finished but whose ``on_result`` raised (e.g. the disk was full)
    failed : jobs that had raised (handed to ``on_error``)
    """

    reason: str
    cancelled: list[str] = field(default_factory=list)
    stopped: list[str] = field(default_factory=list)
    kept: list[str] = field(default_factory=list)
    lost: list[str] = field(default_factory=list)
    failed: list[str] = field(default_factory=list)

    def message(self) -> str:
        return (f"stopping after {self.reason}: {len(self.cancelled)} queued job(s) "
                f"cancelled, {len(self.stopped)} running job(s) stopped (their work is "
                f"lost), {len(self.kept)} finished result(s) kept"
                + (f", {len(self.lost)} finished result(s) lost (handing them over "
                   "failed)" if self.lost else "")
                + (f", {len(self.failed)} failed" if self.failed else ""))


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return type(exc).__name__ + (f" ({text[0]})" if text else "")


def _deliver(on_result, job, result, stop: Stopped) -> None:
    """``on_result`` of a result that came back while stopping: kept, or lost if it
    raises (the reason to stop may be what makes it raise, e.g. a full disk)."""
    try:
        on_result(job, result)
    except BaseException:  # noqa: BLE001 -- counted; the first exception propagates
        stop.lost.append(job.key)
    else:
        stop.kept.append(job.key)


def _watch_parent(parent: int) -> None:
    while True:
        time.sleep(1.0)
        if os.getppid() != parent:
            os._exit(3)


def _init_worker(parent: int) -> None:
    os.environ.setdefault("MUJOCO_GL", "disable")
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what stops
    threading.Thread(target=_watch_parent, args=(parent,), daemon=True).start()


def _ignore(*args) -> None:
    pass


def _terminate_workers(pool: ProcessPoolExecutor) -> None:
    """Stop a pool's worker processes now (SIGTERM); the pool then reports its unfinished
    futures as broken. ``ProcessPoolExecutor`` has no public way to do this before
    Python 3.14 (``terminate_workers``)."""
    terminate = getattr(pool, "terminate_workers", None)
    if terminate is not None:
        terminate()
        return
    for proc in list((getattr(pool, "_processes", None) or {}).values()):
        if proc.is_alive():
            proc.terminate()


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
        self.stopped: Stopped | None = None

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
        self.stopped = None
        kept: list[str] = []
        failed: list[str] = []
        while pending:
            n = max(1, min(self.workers, len(pending)))
            pool = ProcessPoolExecutor(max_workers=n, mp_context=ctx,
                                       initializer=_init_worker, initargs=(os.getpid(),))
            futures: dict = {}
            handing = None   # the job whose result on_result is being given
            finished = False
            try:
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
                            failed.append(job.key)
                            on_error(job, exc)
                        else:
                            handing = job
                            on_result(job, result)
                            handing = None
                            kept.append(job.key)
                    running = {f for f in futures if f.running()}
                    on_tick()
                    if broken:
                        pending.extend(futures.values())
                        futures.clear()
                finished = True
            except BaseException as exc:
                self.stopped = self._stop(pool, futures, pending, handing, kept, failed,
                                          on_result, on_error, exc)
                self.log(self.stopped.message())
                raise
            finally:
                if not finished:   # also if stopping itself was interrupted
                    _terminate_workers(pool)
                pool.shutdown(wait=True, cancel_futures=True)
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

    @staticmethod
    def _stop(pool, futures: dict, waiting: list, handing, kept: list, failed: list,
              on_result, on_error, exc: BaseException) -> Stopped:
        """Cancel the queued jobs, terminate the workers, hand over what had finished."""
        stop = Stopped(_reason(exc), kept=list(kept), failed=list(failed))
        if handing is not None:
            stop.lost.append(handing.key)
        stop.cancelled += [job.key for job in waiting]   # waiting for a new pool
        started = {}
        for fut, job in futures.items():
            if fut.cancel():
                stop.cancelled.append(job.key)
                # the pool, broken by the termination below, fails each of its queued
                # futures; Python 3.11 does not skip cancelled ones (InvalidStateError
                # in its management thread, which then dies noisily): make it a no-op
                fut.set_exception = _ignore
            else:
                started[fut] = job
        _terminate_workers(pool)
        wait(started, timeout=30)   # the pool marks the stopped ones as broken
        for fut, job in started.items():
            if not fut.done() or isinstance(fut.exception(), BrokenProcessPool):
                stop.stopped.append(job.key)
            elif fut.exception() is not None:
                stop.failed.append(job.key)
                try:
                    on_error(job, fut.exception())
                except BaseException:  # noqa: BLE001 -- the first exception propagates
                    pass
            else:
                _deliver(on_result, job, fut.result(), stop)
        return stop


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
        self.stopped: Stopped | None = None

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

        self.stopped = None
        kept: list[str] = []
        failed: list[str] = []
        futures: dict = {}
        handing = None
        try:
            for job in jobs:
                futures[submit(job)] = job
            while futures:
                try:
                    done, _ = dist.wait(list(futures), timeout=0.5,
                                        return_when="FIRST_COMPLETED")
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
                            failed.append(job.key)
                            on_error(job, WorkerDiedError(f"{job.key}: {exc}"))
                        else:
                            self.log(f"Dask gave up on {job.key} after its workers died; "
                                     f"resubmitting it (attempt {k + 1})")
                            futures[submit(job)] = job
                    except Exception as exc:  # noqa: BLE001 -- reported per job
                        failed.append(job.key)
                        on_error(job, exc)
                    else:
                        handing = job
                        on_result(job, result)
                        handing = None
                        kept.append(job.key)
                    finally:
                        fut.release()
                on_tick()
        except BaseException as exc:
            self.stopped = self._stop(futures, handing, kept, failed, on_result, exc)
            self.log(self.stopped.message())
            raise

    def _stop(self, futures: dict, handing, kept: list, failed: list, on_result,
              exc: BaseException) -> Stopped:
        """Cancel every unfinished task on the cluster; hand over what had finished.

        "Stopped" are the tasks the scheduler had given to a worker (running, or next in
        its queue): a Dask worker's thread cannot be interrupted, so a task it is
        executing runs to its end there, but its result is dropped; "cancelled" the tasks
        still queued at the scheduler."""
        stop = Stopped(_reason(exc), kept=list(kept), failed=list(failed))
        if handing is not None:
            stop.lost.append(handing.key)
        finished = {f: j for f, j in futures.items() if f.status == "finished"}
        raised = {f: j for f, j in futures.items() if f.status == "error"}
        rest = {f: j for f, j in futures.items() if f not in finished and f not in raised}
        try:
            on_workers = {k for keys in self.client.processing().values() for k in keys}
        except Exception:  # noqa: BLE001 -- a lost scheduler: count them as cancelled
            on_workers = set()
        try:
            if rest:
                self.client.cancel(list(rest))
        except Exception:  # noqa: BLE001 -- the first exception propagates
            pass
        for fut, job in rest.items():
            (stop.stopped if fut.key in on_workers else stop.cancelled).append(job.key)
        for fut, job in finished.items():
            _deliver(on_result, job, fut.result(), stop)
        stop.failed += [job.key for job in raised.values()]
        for fut in futures:
            fut.release()
        return stop
