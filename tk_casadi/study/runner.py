"""Run a study: the grid of target runs, resumable, on local processes or Dask.

The study folder::

    study.json                    the study's configuration (refuses another study)
    study.lock                    held by the session using the folder (its PID inside)
    study.log                     every message of every session
    source/, source.json          the learned source artefact and its settings (if learned)
    reference/<target>.json       the reference controller's rewards (if any)
    runs/<target>/<algorithm>_seed<k>.json   one result file per run
    table.md, table.csv, runs.csv, paired.csv, paired_summary.csv, curves.png, report.md
                                  the outputs (paired: every row against PILCO, by seed)

Every result file goes through :func:`tk_casadi.results.write_result` (configuration,
its hash and the versions with the result; temporary file, fsync, rename), **written by
the parent process** as soon as a worker returns the run. Why the parent: there is then
one writer per file, so a run that Dask executes twice (a worker thought lost that still
finishes) cannot race another copy of itself; remote Dask workers need no access to the
study folder; and a killed worker loses only the run it was computing, while a killed
parent loses only the runs in flight (finished ones are already on disk).

A rerun reads each run's file back with :func:`tk_casadi.results.load_result`: a file that
parses, was made by the run's configuration and passes :func:`validate_run` is reused;
a corrupt, partial or mismatched one is moved aside (``*.bad-N.json``), named in the log,
and the run is redone.

One session at a time: :func:`run_study` holds an exclusive lock (``fcntl.flock``) on
``study.lock`` for the whole session, and a second session on the folder fails with a
message naming the first's PID, before it touches anything (its start-up clean-up would
otherwise delete the first's temporary files, and both would compute every run). The
lock is the kernel's, so a killed session holds none.

``report_only`` changes no result: it refuses a folder without a study, takes the lock
too (so that it reads no state a runner is changing, and cannot write its report over a
runner's later one), cleans up nothing, and leaves a file it does not accept where it is
(named in the log as not used). It writes only the tables, curves and report.

An interrupted session (an error such as a full disk, or ``KeyboardInterrupt``) cancels
the runs that have not started and stops the running ones (see
:mod:`tk_casadi.study.executors`); every finished run is on disk. It says so in one line
(runs cancelled, stopped, on disk) and the exception propagates.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

from tk_casadi.errors import DataError, OptionError, StudyFolderError
from tk_casadi.plant import params_identity
from tk_casadi.results import config_hash, load_result, read_json, to_jsonable, write_result
from tk_casadi.study.config import LearnedSource, StoredSource, StudyConfig, Target
from tk_casadi.study.executors import DaskExecutor, LocalExecutor
from tk_casadi.study.progress import Progress, format_seconds
from tk_casadi.study.worker import ReferenceJob, RunJob, SourceJob
from tk_casadi.transfer.artifact import load_source, save_source, shipped_source
from tk_casadi.transfer.metrics import learned_episode, rpt, task_scale
from tk_casadi.transfer.runner import (
    INITIAL_STATE_STREAM,
    TransferRun,
    check_same_layout,
    target_options,
)

__all__ = ["StudyResult", "make_executor", "run_config", "run_path", "run_study",
           "validate_run"]

STUDY_FILE = "study.json"
#: the lock file of a study folder (see :func:`_lock_folder`)
LOCK_FILE = "study.lock"


@dataclass
class StudyResult:
    """What a call of :func:`run_study` found and did.

    Attributes
    ----------
    config : StudyConfig
    out : Path, the study folder
    runs : dict, ``{(target, algorithm, seed): TransferRun}`` of every finished run of the grid
    reference : dict, ``{target: [reward per seed]}`` of the reference row (empty if none)
    computed, reused, redone : list of run keys computed now, reused from disk, redone
        after their file was rejected
    failed : dict, ``{key: message}`` of runs that raised
    missing : list of run keys with no result (failed, or not run with ``report_only``)
    not_used : list of run keys whose file ``report_only`` did not accept (left in place)
    wall_seconds : float, this call's wall-clock time
    outputs : dict of the output files written
    """

    config: StudyConfig
    out: Path
    runs: dict = field(default_factory=dict)
    reference: dict = field(default_factory=dict)
    computed: list = field(default_factory=list)
    reused: list = field(default_factory=list)
    redone: list = field(default_factory=list)
    failed: dict = field(default_factory=dict)
    missing: list = field(default_factory=list)
    not_used: list = field(default_factory=list)
    wall_seconds: float = 0.0
    outputs: dict = field(default_factory=dict)
    source_info: dict = field(default_factory=dict)


def run_path(out, target: str, algorithm: str, seed: int) -> Path:
    """``<out>/runs/<target>/<algorithm>_seed<seed>.json``."""
    return Path(out) / "runs" / target / f"{algorithm}_seed{seed}.json"


def run_config(config: StudyConfig, target: Target, algorithm: str, seed: int,
               plant_params: dict, options, source_id: dict) -> dict:
    """Everything that determines one run's numbers (hashed into its result file).

    ``initial_state_seed`` names the generator of the run's initial states (common to
    every algorithm of a seed, see :data:`~tk_casadi.transfer.runner.INITIAL_STATE_STREAM`);
    files written before the runs had it drew their starts from the learner's generator,
    so their hash differs and they are recomputed, not reused.
    """
    return {"target": target.name, "plant": target.plant, "plant_params": plant_params,
            "algorithm": algorithm, "seed": int(seed), "episodes": config.episodes,
            "options": options.identity(), "source": source_id,
            "initial_state_seed": [int(seed), INITIAL_STATE_STREAM]}


def validate_run(record: dict, algorithm: str, seed: int, episodes: int,
                 scale: dict | None = None) -> None:
    """Raise DataError unless ``record`` is a complete run of ``algorithm`` and ``seed``:
    ``episodes + 1`` finite rewards, per-episode rows each with its ``success`` flag,
    finite policy parameters, and R, P, T and L equal to those recomputed from the rewards
    on the task's reward ``scale`` (:func:`~tk_casadi.transfer.metrics.task_scale` of the
    target plant; None: the scale the record states) and from the flags.

    A file written before runs recorded each episode's success and their reward scale is
    rejected as stale, saying so: its L cannot be known and its T was measured under the
    old NC rule, so the run is recomputed (seeded, it gives the same rewards)."""
    if record.get("algorithm") != algorithm or record.get("seed") != seed:
        raise DataError(f"holds {record.get('algorithm')!r} seed {record.get('seed')!r}")
    rewards = record.get("rewards")
    if not isinstance(rewards, list) or len(rewards) != episodes + 1:
        raise DataError(f"needs {episodes + 1} rewards, has "
                        f"{len(rewards) if isinstance(rewards, list) else rewards!r}")
    if not all(isinstance(r, (int, float)) and math.isfinite(r) for r in rewards):
        raise DataError("has non-finite rewards")
    eps = record.get("episodes")
    if not isinstance(eps, list) or len(eps) != episodes + 1:
        raise DataError("lacks per-episode rows")
    theta = record.get("theta")
    if not isinstance(theta, list) or not theta or not all(
            isinstance(v, (int, float)) and math.isfinite(v) for v in theta):
        raise DataError("lacks finite policy parameters")
    if not all(isinstance(e, dict) and "success" in e for e in eps) or "scale" not in record:
        raise DataError("stale: written before runs recorded each episode's success "
                        "criterion and their reward scale (its L is unknown, its T was "
                        "measured under the old NC rule)")
    flags = [e["success"] for e in eps]
    if not all(f is None or isinstance(f, bool) for f in flags):
        raise DataError("has per-episode success flags that are not true, false or null")
    stated = record.get("scale")
    if scale is not None and to_jsonable(stated) != to_jsonable(scale):
        raise DataError(f"was measured on the reward scale {stated}, the task's is {scale}")
    if not isinstance(stated, dict) or set(stated) != {"max_reward", "success_reward"}:
        raise DataError(f"has no valid reward scale ({stated!r})")
    R, P, T = rpt(rewards, **stated)
    L = None if any(f is None for f in flags) else learned_episode(flags)
    if record.get("L") != L:
        raise DataError(f"its L ({record.get('L')!r}) differs from that of its success "
                        f"flags ({L!r})")
    if not (math.isclose(record.get("R", math.nan), R, rel_tol=1e-9, abs_tol=1e-12)
            and math.isclose(record.get("P", math.nan), P, rel_tol=1e-9, abs_tol=1e-12)
            and record.get("T") == T):
        raise DataError("its R, P, T differ from those of its rewards")


def _as_run(record: dict) -> TransferRun:
    """A result file (or a worker's result) as a TransferRun (its ``config`` is the
    transfer runner's record of the run)."""
    return TransferRun.from_dict({**record, "config": record.get("transfer_config", {})})


def make_executor(workers: int | None = None, scheduler=None, log=print,
                  start_method: str = "spawn"):
    """A :class:`DaskExecutor` for ``scheduler`` (an address or a Client), else a
    :class:`LocalExecutor` with ``workers`` processes (default one per core)."""
    if scheduler is not None:
        return DaskExecutor(scheduler, log=log)
    return LocalExecutor(workers, start_method=start_method, log=log)


# ---------------------------------------------------------------------- the folder
def _differences(old: dict, new: dict) -> list[str]:
    old, new = to_jsonable(old), to_jsonable(new)
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))


def _lock_folder(out: Path):
    """The open lock file of ``out``, locked for this session (close it to release).

    ``fcntl.flock`` on ``study.lock``, not blocking: StudyFolderError naming the holder
    (the PID, host and start time it wrote into the file) when another session has it.
    flock locks belong to the open file, so a second session in the same process is
    refused too; the kernel releases them when the holder exits, even if killed. The
    file is not deleted afterwards (deleting a lock file races with the next session).
    On a platform without ``fcntl`` the folder is not locked.
    """
    try:
        import fcntl
    except ImportError:  # not POSIX
        return None
    path = out / LOCK_FILE
    fh = os.fdopen(os.open(path, os.O_RDWR | os.O_CREAT, 0o666), "r+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = fh.read().strip() or "a process that wrote no PID"
        fh.close()
        raise StudyFolderError(path, f"the study folder is in use by another study "
                                     f"session: {holder}; wait for it to end or stop it "
                                     "(one session per folder)") from None
    fh.seek(0)
    fh.truncate()
    fh.write(f"PID {os.getpid()} on {socket.gethostname()}, since "
             f"{time.strftime('%Y-%m-%d %H:%M:%S')}\n")
    fh.flush()
    return fh


def _claim_folder(out: Path, config: StudyConfig, extend: bool, log,
                  report_only: bool = False) -> None:
    """Refuse a folder of another study unless ``extend``; record this study in it
    (unless ``report_only``, which writes nothing)."""
    want = config.to_dict()
    path = out / STUDY_FILE
    history: list = []
    if path.exists():
        try:
            record = read_json(path)
            stored = record["config"]
            same = record.get("config_hash") == config_hash(want)
        except (DataError, KeyError, TypeError) as exc:
            if not extend:
                raise StudyFolderError(path, f"unreadable study record ({exc}); use "
                                             "--extend (extend=True) to take the folder "
                                             "over") from None
            record, stored, same = {}, {}, False
        if same:
            return
        if not extend:
            diff = _differences(stored, want) if isinstance(stored, dict) else ["?"]
            raise StudyFolderError(path, f"the folder holds study {stored.get('name')!r} "
                                         f"with other settings (differences in {diff}); "
                                         "choose another --out, or --extend (extend=True) "
                                         "to add to it (runs whose settings match are "
                                         "reused, the others are redone)")
        if report_only:
            log(f"report only: the folder {out} holds study {stored.get('name')!r} with "
                "other settings; reporting the runs that match this configuration, "
                "leaving the folder as it is")
            return
        history = list(record.get("history", [])) + [record.get("config_hash")]
        log(f"extending the study folder {out} (it held study "
            f"{stored.get('name')!r}, hash {str(record.get('config_hash'))[:12]})")
    elif out.exists() and any(p.name not in (".progress", LOCK_FILE)
                              for p in out.iterdir()):
        if not extend:
            raise StudyFolderError(path, f"{out} is not empty and holds no study record; "
                                         "choose another --out, or --extend (extend=True) "
                                         "to use it")
    write_result(path, {"history": history}, want)


def _clean_temporaries(out: Path) -> None:
    """Delete temporary files of writes that a killed session left half done."""
    for tmp in list(out.glob(".*.tmp")) + list(out.glob("runs/*/.*.tmp")) + list(
            out.glob("reference/.*.tmp")) + list(out.glob("source/*.tmp")):
        tmp.unlink(missing_ok=True)
    prog = out / ".progress"
    if prog.exists():
        for p in prog.iterdir():
            p.unlink(missing_ok=True)


# ---------------------------------------------------------------------- the source
def _manifest_sha(directory: Path) -> str:
    return str(json.loads((Path(directory) / "manifest.json").read_text())["manifest_sha256"])


def _stored_source(spec: StoredSource):
    directory = shipped_source(spec.shipped) if spec.shipped else Path(spec.path)
    return load_source(directory), directory


def _learned_source(config: StudyConfig, out: Path, executor, progress_channel, log):
    spec: LearnedSource = config.source
    src_config = {"plant": config.plant, **dataclasses.asdict(spec)}
    directory, record_path = out / "source", out / "source.json"
    record = load_result(record_path, src_config, log=log)
    if record is not None:
        try:
            art = load_source(directory)
            if _manifest_sha(directory) != record["manifest_sha256"]:
                raise DataError("the artefact is not the one its record names")
            log(f"source: learned earlier ({directory}, {art.m} rows)")
            return art, directory
        except (DataError, OSError, KeyError) as exc:
            moved = record_path.with_name("source.bad.json")
            os.replace(record_path, moved)
            log(f"source: {directory} not reused ({exc}); learning it again")
    job = SourceJob(key="source", plant=config.plant, params=dict(spec.params),
                    seed=spec.seed, options=spec.options_kwargs(), progress=progress_channel)
    first = ("1 episode of the autopilot's clone" if spec.init == "autopilot"
             else f"{spec.random_episodes} random")
    policy = f"{spec.n_basis} RBFs" if spec.policy == "rbf" else "linear policy"
    log(f"source: learning it first on {config.plant} (seed {spec.seed}, "
        f"{first} + {spec.episodes} controlled episodes, {policy}, "
        f"{spec.max_iter} IPOPT iterations)")
    box: dict = {}

    def on_error(job, exc):
        box["error"] = exc

    executor.run([job], lambda j, r: box.update(result=r), on_error)
    if "error" in box:
        raise box["error"]
    res = box["result"]
    save_source(res["artifact"], directory)
    art = load_source(directory)
    write_result(record_path, {"manifest_sha256": _manifest_sha(directory), "m": art.m,
                               "episode_rewards": art.episode_rewards.tolist(),
                               "wall_seconds": res["wall_seconds"], "worker": res["worker"]},
                 src_config)
    log(f"source: learned in {format_seconds(res['wall_seconds'])}, {art.m} rows, rewards "
        f"{', '.join(f'{r:.1f}' for r in art.episode_rewards)}")
    return art, directory


def _select_rows(art, m: int | None):
    if m is None or m == art.m:
        return art
    if m > art.m:
        raise OptionError(f"StudyConfig.m = {m} but the source has only {art.m} rows")
    return dataclasses.replace(art, inputs=art.inputs[:m], targets=art.targets[:m],
                               episode=art.episode[:m])


# ----------------------------------------------------------------------- the study
def _target_plant_params(config: StudyConfig, target: Target, source) -> dict:
    import models

    base = dict(source.plant_params) if target.plant == config.plant else {}
    plant = models.load(target.plant, **{**base, **target.params})
    return params_identity(plant.params)


def _target_scale(target: Target, params: dict, opts) -> dict:
    """The reward scale of a target's runs (:func:`task_scale`): what R, P, T of its
    result files must have been measured on."""
    import models

    plant = models.load(target.plant, **params)
    return task_scale(plant, opts.episode_steps or plant.episode_steps)


def _target_options(config: StudyConfig, source):
    b = config.budgets
    opts = target_options(source, config.episodes, max_iter=b.max_iter)
    changes = {k: v for k, v in (("horizon", b.horizon), ("episode_steps", b.episode_steps))
               if v is not None}
    if b.gp_max_iter is not None:
        changes["gp"] = dataclasses.replace(opts.gp, max_iter=b.gp_max_iter)
    return dataclasses.replace(opts, **changes) if changes else opts


def run_study(config: StudyConfig, out, executor=None, workers: int | None = None,
              scheduler=None, extend: bool = False, report_only: bool = False,
              stream=None, tty: bool | None = None) -> StudyResult:
    """Run (or resume) a study and write its tables, curves and report.

    Parameters
    ----------
    config : StudyConfig
    out : the study folder (created)
    executor : a LocalExecutor or DaskExecutor (default: :func:`make_executor` of
        ``workers`` and ``scheduler``)
    workers : local worker processes (default one per core)
    scheduler : a Dask scheduler address ``tcp://host:port`` or a ``distributed.Client``
    extend : accept a folder made by another study configuration
    report_only : run nothing; tables and report of the runs on disk (no result is
        moved, renamed or written; ``out`` must hold a study)
    stream, tty : where progress goes and whether it is a terminal (defaults: stdout, its
        ``isatty()``)

    Returns
    -------
    StudyResult

    Raises
    ------
    StudyFolderError
        if ``out`` holds another study (unless ``extend``), if another session is using
        it (naming its PID), or, with ``report_only``, if it holds no study.
    """
    t_start = time.perf_counter()
    out = Path(out)
    if report_only:
        if not (out / STUDY_FILE).is_file():
            where = "the folder does not exist" if not out.is_dir() else f"no {STUDY_FILE}"
            raise StudyFolderError(out / STUDY_FILE, f"no study here to report on ({where})")
    elif not extend and not (out / STUDY_FILE).exists() and out.is_dir() and any(
            p.name not in (".progress", LOCK_FILE) for p in out.iterdir()):
        _claim_folder(out, config, extend, lambda s: None)  # refuses it, writing nothing
    else:
        out.mkdir(parents=True, exist_ok=True)
    lock = _lock_folder(out)
    try:
        return _run_locked(config, out, executor, workers, scheduler, extend, report_only,
                           stream, tty, t_start)
    finally:
        if lock is not None:
            lock.close()


def _run_locked(config, out, executor, workers, scheduler, extend, report_only, stream,
                tty, t_start) -> StudyResult:
    pre = Progress(0, log_path=out / "study.log", stream=stream, tty=False)
    log = pre.message
    _claim_folder(out, config, extend, log, report_only=report_only)
    if not report_only:
        _clean_temporaries(out)
    own_executor = executor is None
    if executor is None and not report_only:
        executor = make_executor(workers, scheduler, log=log)
    result = StudyResult(config=config, out=out)
    try:
        channel = (executor.progress_channel(out / ".progress")
                   if executor and not report_only else None)
        log(f"study {config.name!r} in {out}: {len(config.targets)} target(s) x "
            f"{len(config.algorithms)} algorithm(s) x {len(config.seeds)} seed(s)"
            + (f" on {executor.describe()}" if executor else " (report only)"))
        if isinstance(config.source, StoredSource):
            source, src_dir = _stored_source(config.source)
        elif report_only:
            source, src_dir = load_source(out / "source"), out / "source"
        else:
            source, src_dir = _learned_source(config, out, executor, channel, log)
        if source.plant_name != config.plant:
            raise OptionError(f"study {config.name!r} is on plant {config.plant!r} but its "
                              f"source artefact {src_dir} is of {source.plant_name!r}")
        source = _select_rows(source, config.m)
        source_id = {"plant": source.plant_name, "manifest_sha256": _manifest_sha(src_dir),
                     "m": source.m}
        result.source_info = {"directory": str(src_dir), "m": source.m,
                              "rows_available": int(load_source(src_dir).m),
                              "episode_rewards": [float(r) for r in source.episode_rewards],
                              "plant_params": source.plant_params,
                              "learner_options": source.learner_options,
                              "seed": source.seed, "manifest_sha256": source_id[
                                  "manifest_sha256"]}
        named = _named_sources(config, source, src_dir)
        if named:
            result.source_info["sources"] = {
                n: {"directory": str(d), "m": a.m, "plant_params": a.plant_params,
                    "episode_rewards": [float(r) for r in a.episode_rewards],
                    "manifest_sha256": i["manifest_sha256"]}
                for n, (a, i, d) in named.items()}
        opts = _target_options(config, source)
        jobs, files = _plan(config, out, source, source_id, opts, channel, result, log,
                            report_only=report_only, named=named)
        if result.reused:
            log(f"reusing {len(result.reused)} finished run(s) from {out / 'runs'}")
        if jobs and not report_only:
            _execute(config, executor, jobs, files, result, out, stream, tty)
        result.missing = [f"{t.name}/{a}/seed{s}" for t in config.targets
                          for s in config.seeds for a in config.algorithms
                          if (t.name, a, s) not in result.runs]
        result.wall_seconds = time.perf_counter() - t_start
        from tk_casadi.study.report import write_outputs

        result.outputs = write_outputs(result, opts)
        if report_only:
            log(f"study {config.name!r} (report only): {len(result.runs)} of "
                f"{_grid_size(config)} runs on disk are valid for this configuration"
                + (f", {len(result.not_used)} file(s) not used (left in place)"
                   if result.not_used else "")
                + f"; report {result.outputs.get('report')}")
        else:
            log(f"study {config.name!r}: {len(result.runs)} of {_grid_size(config)} runs "
                f"on disk ({len(result.computed)} computed now, {len(result.reused)} "
                f"reused, {len(result.redone)} redone, {len(result.failed)} failed) in "
                f"{format_seconds(result.wall_seconds)}; report "
                f"{result.outputs.get('report')}")
    finally:
        if own_executor and executor is not None:
            executor.close()
    return result


def _grid_size(config: StudyConfig) -> int:
    return len(config.targets) * len(config.algorithms) * len(config.seeds)


def _named_sources(config: StudyConfig, source, src_dir) -> dict:
    """``{name: (artefact with m rows, identity, directory)}`` of the study's further
    sources (:attr:`StudyConfig.sources`), checked to share the main source's layout."""
    named = {}
    for name, spec in config.sources.items():
        art, directory = _stored_source(spec)
        if art.plant_name != config.plant:
            raise OptionError(f"study {config.name!r} is on plant {config.plant!r} but its "
                              f"source {name!r} ({directory}) is of {art.plant_name!r}")
        art = _select_rows(art, config.m)
        named[name] = (art, {"plant": art.plant_name, "manifest_sha256":
                             _manifest_sha(directory), "m": art.m}, directory)
    if named:
        check_same_layout([source] + [a for a, _, _ in named.values()],
                          names=[str(src_dir)] + [str(d) for _, _, d in named.values()])
    return named


def _plan(config, out, source, source_id, opts, channel, result, log,
          report_only: bool = False, named: dict | None = None):
    """Reuse what is valid on disk; return the jobs still to run and, by job key, the
    result file and configuration each one is written with. With ``report_only`` a file
    that is not valid is left in place (and listed in ``result.not_used``)."""
    jobs: list = []
    files: dict[str, tuple[Path, dict]] = {}
    for target in config.targets:
        params = _target_plant_params(config, target, source)
        scale = _target_scale(target, params, opts)
        if config.reference is not None:
            ref_config = {"reference": config.reference, "plant": target.plant,
                          "plant_params": params, "seeds": list(config.seeds),
                          "steps": opts.episode_steps,
                          "initial_state_seed": ["seed", INITIAL_STATE_STREAM]}
            path = out / "reference" / f"{target.name}.json"
            rec = load_result(path, ref_config, log=log, move_bad=not report_only)
            if rec is not None:
                result.reference[target.name] = rec["rewards"]
            else:
                key = f"{target.name}/{config.reference}"
                files[key] = (path, ref_config)
                jobs.append(ReferenceJob(key=key, plant=target.plant, params=params,
                                         seeds=tuple(config.seeds), steps=opts.episode_steps,
                                         progress=channel))
        for seed in config.seeds:
            for algo in config.algorithms:
                row = config.row(algo)   # a row name, or an algorithm on the study's source
                run_source, sid = source, source_id
                if row.sources:
                    run_source = tuple(named[n][0] for n in row.sources)
                    sid = {"sources": [named[n][1] for n in row.sources]}
                cfg = run_config(config, target, row.algorithm, seed, params, opts, sid)
                if row.sources:
                    cfg["row"] = row.name
                path = run_path(out, target.name, algo, seed)
                existed = path.exists()
                rec = load_result(path, cfg, log=log, validate=lambda r, a=row.algorithm,
                                  s=seed, sc=scale: validate_run(r, a, s, config.episodes, sc),
                                  move_bad=not report_only)
                key = f"{target.name}/{algo}/seed{seed}"
                if rec is not None:
                    result.runs[(target.name, algo, seed)] = _as_run(rec)
                    result.reused.append(key)
                    continue
                if existed:
                    (result.not_used if report_only else result.redone).append(key)
                files[key] = (path, cfg)
                jobs.append(RunJob(key=key, target=target.name, algorithm=row.algorithm,
                                   seed=seed, episodes=config.episodes, plant=target.plant,
                                   params=params, options=opts, source=run_source,
                                   progress=channel, row=algo))
    # seed-major order: an interrupted study has whole seeds
    order = {s: i for i, s in enumerate(config.seeds)}
    jobs.sort(key=lambda j: -1 if isinstance(j, ReferenceJob) else order[j.seed])
    return jobs, files


def _execute(config, executor, jobs, files, result, out, stream, tty) -> None:
    n_runs = sum(isinstance(j, RunJob) for j in jobs)
    progress = Progress(n_runs, workers=executor.workers, log_path=out / "study.log",
                        stream=stream, tty=tty)
    progress.message(f"{n_runs} run(s) to compute, {len(result.reused)} reused")

    def on_result(job, res) -> None:
        path, cfg = files[job.key]
        write_result(path, res, cfg)
        if isinstance(job, ReferenceJob):
            target = job.key.split("/")[0]
            result.reference[target] = res["rewards"]
            progress.message(f"{job.key}: reference rewards "
                             f"{', '.join(f'{r:.1f}' for r in res['rewards'])}")
            return
        run = _as_run(res)
        result.runs[(job.target, job.row or job.algorithm, job.seed)] = run
        result.computed.append(job.key)
        R, P, T = run.rpt
        L = "?" if not run.L_known else ("never" if run.L is None else run.L)
        progress.run_done(job.key, run.wall_seconds,
                          f"R {R:.1f} P {P:.2f} T {'NC' if T is None else T}"
                          f"{' (settled at a failure)' if run.settled_at_failure else ''} "
                          f"L {L} ({format_seconds(run.wall_seconds)})")

    def on_error(job, exc) -> None:
        result.failed[job.key] = f"{type(exc).__name__}: {exc}"
        if isinstance(job, RunJob):
            progress.run_done(job.key, None, f"FAILED ({type(exc).__name__}: {exc})")
        else:
            progress.message(f"{job.key}: FAILED ({type(exc).__name__}: {exc})")

    def on_tick() -> None:
        for ev in executor.take_events():
            progress.episode(ev)

    try:
        executor.run(jobs, on_result, on_error, on_tick)
    except BaseException as exc:
        _say_interrupted(config, executor, jobs, result, progress, exc)
        raise
    finally:
        progress.close()


def _say_interrupted(config, executor, jobs, result, progress, exc) -> None:
    """One line: what an interrupted session cancelled and stopped, and what is on disk."""
    runs = {j.key for j in jobs if isinstance(j, RunJob)}
    stop = getattr(executor, "stopped", None)

    def count(name: str) -> int:
        return len(runs.intersection(getattr(stop, name, ()) or ()))

    text = str(exc).strip().splitlines()
    lost = count("lost")
    progress.message(
        f"study {config.name!r} interrupted by {type(exc).__name__}"
        + (f" ({text[0]})" if text else "")
        + f": {count('cancelled')} queued run(s) cancelled, {count('stopped')} running "
          f"run(s) stopped (their work is lost)"
        + (f", {lost} finished run(s) not written" if lost else "")
        + f"; {len(result.runs)} of {_grid_size(config)} runs on disk ("
          f"{len(result.computed)} computed in this session, {len(result.reused)} "
          f"reused); rerun the same command to resume")
