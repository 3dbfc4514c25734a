"""The transfer commands of ``tk-casadi``: ``source``, ``transfer`` and ``demo``.

This is the CLI layer: plants are chosen here by name (``models.load``); the library code
in :mod:`tk_casadi.transfer` only receives plant objects.

* ``source`` runs PILCO from scratch on a source plant with iteration budgets only (no
  wall-clock stop) and writes a source artefact; the same seed on the same machine gives
  the same files (their SHA-256 are printed).
* ``transfer`` runs one registered algorithm on a target plant from a source artefact
  (or from several, ``--source A --source B``, with a multi-source algorithm).
* ``demo`` is the main job: the cart-pole source artefact shipped in the package (pole
  0.5 kg) is transferred to the pole of twice the mass (1.0 kg) with Trapper Keeper and
  learned from scratch by PILCO, in two processes, with per-episode progress, an R/P/T
  table and a learning-curve PNG.

Every run goes to a fresh process with one BLAS thread (:func:`run_in_processes`).
"""

from __future__ import annotations

import json
import multiprocessing
import os
import time
from pathlib import Path

from tk_casadi.cli.common import check_plant_params, check_writable, parse_params, save_output
from tk_casadi.errors import ArtifactFormatError, OptionError

__all__ = ["DEMO_ALGORITHM", "add_commands", "progress_printer", "run_in_processes"]

#: Trapper Keeper row the demo runs beside PILCO (see docs/transfer.md for the measurement
#: behind the choice)
DEMO_ALGORITHM = "tk_simple_residual"
DEMO_EPISODES = 4
DEMO_MAX_ITER = 60
DEMO_SEED = 1


def progress_printer(label: str):
    """An ``on_episode`` callback printing one line per episode, prefixed by ``label``."""
    def show(rec) -> None:
        print(f"[{label}] episode {rec.episode + 1:2d} ({rec.kind:12s}) reward "
              f"{rec.reward:6.2f}  predicted {rec.predicted_return:6.2f}  rows "
              f"{rec.n_real:3d} real + {rec.n_prototypes:3d} synthetic  fit "
              f"{rec.fit_seconds:4.1f} s  search {rec.search_seconds:5.1f} s", flush=True)
    return show


def run_in_processes(fn, jobs: list, processes: int = 1) -> list:
    """``[fn(job) for job in jobs]``, each in a fresh (spawned) process with one BLAS thread.

    Runs go to fresh processes because the BLAS thread count is fixed when NumPy loads:
    with the default count, two runs on two cores oversubscribed them (measured on this
    machine under load: 40-row GP fits took 17 s instead of 0.7 s, the demo 532 s instead
    of 272 s), and the thread count changes the rounding, hence the numbers: one thread
    everywhere makes a command reproducible from its seed.
    """
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(max(1, min(processes, len(jobs)))) as pool:
        return pool.map(fn, jobs)


# --------------------------------------------------------------------------- source
def _one_source(job: dict) -> dict:
    """Worker: run a source task and write its artefact; return what was written."""
    os.environ.setdefault("MUJOCO_GL", "disable")
    import models
    from tk_casadi.transfer.artifact import save_source
    from tk_casadi.transfer.runner import run_source, source_options

    plant = models.load(job["plant"], **job["params"])
    opts = source_options(**job["options"])
    print(f"source run: {job['plant']} {plant.params}, seed {job['seed']}, "
          f"{opts.initial_episodes} random + {opts.episodes} controlled episodes, "
          f"{opts.n_basis} RBFs, {opts.search.max_iter} IPOPT iterations per search",
          flush=True)
    t0 = time.perf_counter()
    log = run_source(plant, opts, job["seed"], on_episode=progress_printer("source"))
    manifest = save_source(log, job["out"], seed=job["seed"])
    return {"files": json.loads(Path(manifest).read_text())["files"],
            "m": int(len(log.inputs_targets()[0])), "seconds": time.perf_counter() - t0}


def _check_run_lengths(horizon: int | None, episode_steps: int | None) -> None:
    """Refuse a ``--horizon`` or ``--episode-steps`` below 1 as ``learn`` does (with
    :class:`~tk_casadi.learner.LearnerOptions`' message), before any process starts;
    None keeps the default."""
    from tk_casadi.learner import LearnerOptions

    LearnerOptions(horizon=horizon, episode_steps=episode_steps)


def _cmd_source(args) -> int:
    _check_run_lengths(args.horizon, args.episode_steps)
    check_writable(Path(args.out) / "manifest.json")
    job = {"plant": args.plant, "params": parse_params(args.param, args.plant),
           "seed": args.seed,
           "out": args.out,
           "options": {"episodes": args.episodes, "random_episodes": args.random_episodes,
                       "n_basis": args.basis, "max_iter": args.max_iter,
                       "horizon": args.horizon, "episode_steps": args.episode_steps}}
    res = run_in_processes(_one_source, [job])[0]
    print(f"wrote {args.out} ({res['m']} transitions, {res['seconds']:.0f} s)")
    for name, sha in sorted(res["files"].items()):
        print(f"  sha256 {sha}  {name}")
    return 0


# ------------------------------------------------------------------------- transfer
def _one_run(job: dict) -> dict:
    """Worker: build the plant by name, run one algorithm, return the run as a dict."""
    os.environ.setdefault("MUJOCO_GL", "disable")
    import models
    from tk_casadi.transfer.artifact import load_source
    from tk_casadi.transfer.runner import run_transfer, target_options

    paths = job["source"] if isinstance(job["source"], list) else [job["source"]]
    sources = [load_source(p) for p in paths]
    source = sources[0] if len(sources) == 1 else sources
    plant = models.load(job["plant"], **job["params"])
    opts = target_options(sources[0], job["episodes"], max_iter=job.get("max_iter"))
    given = {k: job[k] for k in ("horizon", "episode_steps") if job.get(k) is not None}
    if given:  # None: the source run's setting
        import dataclasses

        opts = dataclasses.replace(opts, **given)
    label = job.get("label", job["algorithm"])
    run = run_transfer(plant, source, job["algorithm"], job["episodes"], job["seed"],
                       options=opts, on_episode=progress_printer(label))
    print(f"[{label}] done in {run.wall_seconds:.0f} s", flush=True)
    return run.to_dict()


def _cmd_transfer(args) -> int:
    from tk_casadi.transfer.report import MEASURES_NOTE, l_value, plot_curves, t_text, write_json
    from tk_casadi.transfer.runner import TransferRun

    params = parse_params(args.param, args.plant)
    _check_run_lengths(args.horizon, args.episode_steps)
    check_writable(args.out, args.plot)
    algorithm = _transfer_algorithm(args.source, args.algorithm)
    job = {"source": args.source if len(args.source) > 1 else args.source[0],
           "plant": args.plant, "params": params,
           "algorithm": algorithm, "episodes": args.episodes, "seed": args.seed,
           "max_iter": args.max_iter, "horizon": args.horizon,
           "episode_steps": args.episode_steps}
    run = TransferRun.from_dict(run_in_processes(_one_run, [job])[0])
    R, P, _ = run.rpt   # measured in the worker on the target task's reward scale
    print(f"{algorithm}: R {R:.1f}  P {P:.2f}  T {t_text([run])}  L {l_value(run)}  "
          f"(rewards {', '.join(f'{r:.1f}' for r in run.rewards)}; success level "
          f"{_level(run)})")
    print(MEASURES_NOTE)
    if args.out:
        path = save_output(lambda p: write_json(p, run.to_dict()), args.out, "result file")
        print(f"wrote {path}")
    if args.plot:
        where = ", ".join(f"{k} = {v}" for k, v in params.items())
        title = f"{algorithm} on {args.plant}" + (f" ({where})" if where else "")
        path = save_output(lambda p: plot_curves([run], p, title=title),
                           args.plot, "plot")
        print(f"wrote {path}")
    return 0


def _transfer_algorithm(paths: list, algorithm: str | None) -> str:
    """The row ``transfer`` runs for these ``--source`` directories: ``tk_simple`` for one
    source and the default multi-source row for several unless ``--algorithm`` names one;
    the sources are loaded (checked) and must share one layout (a one-line error naming
    the two artefacts otherwise); a single-source row with several sources is refused."""
    from tk_casadi.errors import OptionError
    from tk_casadi.transfer.algorithms import MULTI_ROWS, get_algorithm
    from tk_casadi.transfer.artifact import load_source
    from tk_casadi.transfer.runner import check_same_layout

    if len(set(paths)) != len(paths):
        raise OptionError(f"--source names the same artefact twice: {paths}")
    check_same_layout([load_source(p) for p in paths], names=paths)
    if algorithm is None:
        return MULTI_ROWS[0] if len(paths) > 1 else "tk_simple"
    if len(paths) > 1 and not get_algorithm(algorithm).multi_source:
        raise OptionError(f"--algorithm {algorithm} takes one --source, got {len(paths)}; "
                          f"with several sources use one of {', '.join(MULTI_ROWS)}")
    return algorithm


def _level(run) -> str:
    """The run's success level as printed beside its P ("none" without a criterion)."""
    level = (run.scale or {}).get("success_reward")
    return "none" if level is None else f"{level:.2f}"


def _criterion(params: dict, plant: str) -> str:
    """The target plant's success criterion in words."""
    import models

    crit = getattr(models.load(plant, **params), "success_criterion", None)
    return "none stated" if crit is None else crit.description


# ----------------------------------------------------------------------------- demo
def _cmd_demo(args) -> int:
    from tk_casadi.transfer.artifact import load_source, shipped_source
    from tk_casadi.transfer.report import MEASURES_NOTE, plot_curves, rpt_table, write_json
    from tk_casadi.transfer.runner import TransferRun

    check_writable(args.plot, args.out)
    src_dir = Path(args.source) if args.source else shipped_source()
    source = load_source(src_dir)
    try:
        source_params = check_plant_params(source.plant_name, source.plant_params)
    except OptionError as exc:
        raise ArtifactFormatError(src_dir / "manifest.json", f"plant parameters: {exc}"
                                  ) from None
    if not hasattr(source_params, "pole_mass"):
        raise OptionError(f"the demo changes the pole mass; the source's plant "
                          f"{source.plant_name} has none")
    mass = source_params.pole_mass
    params = dict(source.plant_params, pole_mass=args.factor * mass)
    try:
        check_plant_params(source.plant_name, params)
    except OptionError as exc:
        raise OptionError(f"--factor {args.factor:g} gives no valid target: {exc}") from None
    episodes, max_iter, horizon, steps = args.episodes, args.max_iter, None, None
    if args.quick:
        episodes, max_iter, horizon, steps = 1, 3, 10, 10
    algos = [args.algorithm, "pilco"]
    print(f"Trapper Keeper transfer demo: source {source.plant_name} pole "
          f"{mass:g} kg ({source.m} transitions, source rewards "
          f"{', '.join(f'{r:.1f}' for r in source.episode_rewards)}) -> target pole "
          f"{params['pole_mass']:g} kg; {algos[0]} and {algos[1]}, {episodes + 1} target "
          f"episodes each, {max_iter} IPOPT iterations per search, seed {args.seed}"
          + (" (quick)" if args.quick else ""), flush=True)
    jobs = [{"source": str(src_dir), "plant": source.plant_name, "params": params,
             "algorithm": a, "episodes": episodes, "seed": args.seed, "max_iter": max_iter,
             "horizon": horizon, "episode_steps": steps, "label": a} for a in algos]
    t0 = time.perf_counter()
    results = run_in_processes(_one_run, jobs, processes=args.jobs)
    runs = [TransferRun.from_dict(r) for r in results]
    print(f"\nboth runs finished in {time.perf_counter() - t0:.0f} s\n")
    print(rpt_table(runs))
    print(f"\nSuccess: {_criterion(params, source.plant_name)}; success level "
          f"{_level(runs[0])} of at most {runs[0].scale['max_reward']:g} per episode.")
    print(MEASURES_NOTE)
    if args.plot:
        path = save_output(lambda p: plot_curves(runs, p, title=f"cart-pole, pole {mass:g} "
                                                 f"kg -> {params['pole_mass']:g} kg"),
                           args.plot, "plot")
        print(f"wrote {path}")
    if args.out:
        path = save_output(lambda p: write_json(p, [r.to_dict() for r in runs]), args.out,
                           "result file")
        print(f"wrote {path}")
    return 0


def add_commands(sub) -> dict:
    """Add ``source``, ``transfer`` and ``demo`` to the argparse sub-parsers; return the
    handlers by command name."""
    from tk_casadi.transfer.algorithms import ALGORITHMS

    p = sub.add_parser("source", help="run a source task and write a source artefact")
    p.add_argument("--plant", default="cartpole")
    p.add_argument("--param", action="append", metavar="NAME=VALUE")
    p.add_argument("--seed", type=int, default=4)
    p.add_argument("--random-episodes", type=int, default=1)
    p.add_argument("--episodes", type=int, default=6, help="controlled episodes")
    p.add_argument("--basis", type=int, default=50, help="RBF basis functions")
    p.add_argument("--max-iter", type=int, default=100, help="IPOPT iterations per search")
    p.add_argument("--horizon", type=int, default=None)
    p.add_argument("--episode-steps", type=int, default=None)
    p.add_argument("--out", required=True, help="artefact directory")

    p = sub.add_parser("transfer", help="run one transfer algorithm on a target task")
    p.add_argument("--source", required=True, action="append",
                   help="source artefact directory; repeat it for several sources (a "
                        "multi-source algorithm, docs/transfer.md)")
    p.add_argument("--plant", default="cartpole")
    p.add_argument("--param", action="append", metavar="NAME=VALUE",
                   help="target parameter, e.g. pole_mass=1.0")
    p.add_argument("--algorithm", default=None, choices=list(ALGORITHMS),
                   help="default: tk_simple for one source, tk_multi_best_fit for several")
    p.add_argument("--episodes", type=int, default=8,
                   help="controlled target episodes after the first")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-iter", type=int, default=None,
                   help="IPOPT iterations per search (default: the source run's)")
    p.add_argument("--horizon", type=int, default=None)
    p.add_argument("--episode-steps", type=int, default=None)
    p.add_argument("--out", default=None, help="write the run as JSON")
    p.add_argument("--plot", default=None, help="write the learning curve as PNG")

    p = sub.add_parser("demo", help="transfer demo: cart-pole pole 0.5 kg -> 1.0 kg, "
                                    "Trapper Keeper vs PILCO from scratch")
    p.add_argument("--algorithm", default=DEMO_ALGORITHM, choices=list(ALGORITHMS))
    p.add_argument("--episodes", type=int, default=DEMO_EPISODES,
                   help="controlled target episodes after the first")
    p.add_argument("--max-iter", type=int, default=DEMO_MAX_ITER,
                   help="IPOPT iterations per policy search")
    p.add_argument("--seed", type=int, default=DEMO_SEED)
    p.add_argument("--factor", type=float, default=2.0, help="target pole mass / source's")
    p.add_argument("--jobs", type=int, default=2, help="processes (the two algorithms)")
    p.add_argument("--source", default=None, help="source artefact (default: shipped)")
    p.add_argument("--plot", default="transfer_demo.png")
    p.add_argument("--out", default=None, help="write both runs as JSON")
    p.add_argument("--quick", action="store_true", help="CI size: tiny budgets, no claim")
    return {"source": _cmd_source, "transfer": _cmd_transfer, "demo": _cmd_demo}
