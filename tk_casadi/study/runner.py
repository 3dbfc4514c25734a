"""Run a study: the grid of target runs, resumable, on local processes or Dask.

The study folder::

    study.json                    the study's configuration (refuses another study)
    study.log                     every message of every session
    source/, source.json          the learned source artefact and its settings (if learned)
    reference/<target>.json       the reference controller's rewards (if any)
    runs/<target>/<algorithm>_seed<k>.json   one result file per run
    table.md, table.csv, runs.csv, curves.png, report.md   the outputs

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
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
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
from tk_casadi.transfer.metrics import rpt
from tk_casadi.transfer.runner import TransferRun, target_options

__all__ = ["StudyResult", "make_executor", "run_config", "run_path", "run_study",
           "validate_run"]

STUDY_FILE = "study.json"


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
    wall_seconds: float = 0.0
    outputs: dict = field(default_factory=dict)
    source_info: dict = field(default_factory=dict)


def run_path(out, target: str, algorithm: str, seed: int) -> Path:
    """``<out>/runs/<target>/<algorithm>_seed<seed>.json``."""
    return Path(out) / "runs" / target / f"{algorithm}_seed{seed}.json"


def run_config(config: StudyConfig, target: Target, algorithm: str, seed: int,
               plant_params: dict, options, source_id: dict) -> dict:
    """Everything that determines one run's numbers (hashed into its result file)."""
    return {"target": target.name, "plant": target.plant, "plant_params": plant_params,
            "algorithm": algorithm, "seed": int(seed), "episodes": config.episodes,
            "options": options.identity(), "source": source_id}


def validate_run(record: dict, algorithm: str, seed: int, episodes: int) -> None:
    """Raise DataError unless ``record`` is a complete run of ``algorithm`` and ``seed``:
    ``episodes + 1`` finite rewards, per-episode rows, finite policy parameters, and R, P,
    T equal to those recomputed from the rewards."""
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
    R, P, T = rpt(rewards)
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


def _claim_folder(out: Path, config: StudyConfig, extend: bool, log) -> None:
    """Refuse a folder of another study unless ``extend``; record this study in it."""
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
        history = list(record.get("history", [])) + [record.get("config_hash")]
        log(f"extending the study folder {out} (it held study "
            f"{stored.get('name')!r}, hash {str(record.get('config_hash'))[:12]})")
    elif out.exists() and any(p.name not in (".progress",) for p in out.iterdir()):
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
    report_only : run nothing; tables and report of the runs on disk
    stream, tty : where progress goes and whether it is a terminal (defaults: stdout, its
        ``isatty()``)

    Returns
    -------
    StudyResult

    Raises
    ------
    StudyFolderError
        if ``out`` holds another study (unless ``extend``).
    """
    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    _claim_folder(out, config, extend, lambda s: None)
    _clean_temporaries(out)
    pre = Progress(0, log_path=out / "study.log", stream=stream, tty=False)
    log = pre.message
    own_executor = executor is None
    if executor is None and not report_only:
        executor = make_executor(workers, scheduler, log=log)
    result = StudyResult(config=config, out=out)
    try:
        channel = executor.progress_channel(out / ".progress") if executor else None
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
        opts = _target_options(config, source)
        jobs, files = _plan(config, out, source, source_id, opts, channel, result, log)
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
        log(f"study {config.name!r}: {len(result.runs)} of {_grid_size(config)} runs on disk "
            f"({len(result.computed)} computed now, {len(result.reused)} reused, "
            f"{len(result.redone)} redone, {len(result.failed)} failed) in "
            f"{format_seconds(result.wall_seconds)}; report {result.outputs.get('report')}")
    finally:
        if own_executor and executor is not None:
            executor.close()
    return result


def _grid_size(config: StudyConfig) -> int:
    return len(config.targets) * len(config.algorithms) * len(config.seeds)


def _plan(config, out, source, source_id, opts, channel, result, log):
    """Reuse what is valid on disk; return the jobs still to run and, by job key, the
    result file and configuration each one is written with."""
    jobs: list = []
    files: dict[str, tuple[Path, dict]] = {}
    for target in config.targets:
        params = _target_plant_params(config, target, source)
        if config.reference is not None:
            ref_config = {"reference": config.reference, "plant": target.plant,
                          "plant_params": params, "seeds": list(config.seeds),
                          "steps": opts.episode_steps}
            path = out / "reference" / f"{target.name}.json"
            rec = load_result(path, ref_config, log=log)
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
                cfg = run_config(config, target, algo, seed, params, opts, source_id)
                path = run_path(out, target.name, algo, seed)
                existed = path.exists()
                rec = load_result(path, cfg, log=log, validate=lambda r, a=algo, s=seed:
                                  validate_run(r, a, s, config.episodes))
                key = f"{target.name}/{algo}/seed{seed}"
                if rec is not None:
                    result.runs[(target.name, algo, seed)] = _as_run(rec)
                    result.reused.append(key)
                    continue
                if existed:
                    result.redone.append(key)
                files[key] = (path, cfg)
                jobs.append(RunJob(key=key, target=target.name, algorithm=algo, seed=seed,
                                   episodes=config.episodes, plant=target.plant,
                                   params=params, options=opts, source=source,
                                   progress=channel))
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
        result.runs[(job.target, job.algorithm, job.seed)] = run
        result.computed.append(job.key)
        R, P, T = run.rpt
        progress.run_done(job.key, run.wall_seconds,
                          f"R {R:.1f} P {P:.2f} T {'NC' if T is None else T} "
                          f"({format_seconds(run.wall_seconds)})")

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
    finally:
        progress.close()
