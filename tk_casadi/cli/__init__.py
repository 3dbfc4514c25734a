"""The ``tk-casadi`` command: the library's jobs from a shell.

* ``plants`` lists the registered plants and their parameters.
* ``demo`` is the main job, the Trapper Keeper transfer demo (cart-pole pole 0.5 kg ->
  1.0 kg against PILCO from scratch); ``source`` and ``transfer`` make a source artefact
  and run one transfer algorithm (all three in :mod:`tk_casadi.cli.transfer`).
* ``learn`` runs the PILCO loop on a plant and writes the episode log as JSON.
* ``gp-demo`` gathers random-action transitions of the cart-pole, fits the GP dynamics
  model, checks one-step predictions on held-out transitions, and propagates an uncertain
  state through the model by exact moment matching against a Monte-Carlo simulation.
* ``export`` writes a run's GP model and policy as CasADi files or C code
  (:mod:`tk_casadi.cli.export`, which also writes ``learn``'s files, plots and videos).
* ``study`` runs one of the paper's studies, resumable, on local processes or a Dask
  cluster (:mod:`tk_casadi.cli.study`).

``tk-casadi --help`` shows :data:`DESCRIPTION` and :data:`EPILOG` (plain text).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

__all__ = ["DESCRIPTION", "EPILOG", "main"]

#: what ``tk-casadi --help`` says first
DESCRIPTION = ("Trapper Keeper transfer learning on a PILCO-style learner: Gaussian-process "
               "dynamics models, moment matching and policy search written as CasADi "
               "graphs and solved with IPOPT.")
#: what ``tk-casadi --help`` says last: where to start
EPILOG = """\
examples:
  tk-casadi demo                          transfer a cart-pole policy to a pole twice as
                                          heavy, against PILCO from scratch
  tk-casadi learn --plant cartpole --out run.json
                                          learn a swing-up, keep model and policy
  tk-casadi export run.json --format c --out run_export
                                          the learned model and policy as C code
  tk-casadi study cartpole --quick        a small version of one of the paper's studies

Each command has its own options: tk-casadi COMMAND --help.
"""


def _cmd_plants(args) -> int:
    import models
    from tk_casadi.errors import OptionError

    for name in models.registered():
        try:
            plant = models.load(name)
        except OptionError as exc:   # e.g. an optional dependency is not installed
            print(f"{name}: not available: {exc}")
            continue
        print(f"{name}: state {plant.state_names}, action {plant.action_names} in "
              f"[{plant.action_low}, {plant.action_high}], dt {plant.dt} s, "
              f"{plant.episode_steps} steps")
        print(f"    {plant.params}")
    return 0


def _cmd_demo(args) -> int:
    import models
    from tk_casadi.gp import GPFitOptions, fit_gp
    from tk_casadi.learner import initial_input_distribution, run_episode, transitions
    from tk_casadi.rollout import RolloutSpec, augmented_inputs

    rng = np.random.default_rng(args.seed)
    plant = models.load("cartpole")
    spec = RolloutSpec.from_plant(plant)
    print(f"[1/4] {args.episodes} random-action episodes on the dm-control cart-pole "
          f"({plant.episode_steps} steps of {plant.dt} s each)")
    parts = []
    for _ in range(args.episodes):
        X, U, _ = run_episode(plant, rng, plant.episode_steps,
                              lambda x: rng.uniform(plant.action_low, plant.action_high))
        parts.append(transitions(spec, X, U))
    Z = np.vstack([p[0] for p in parts])
    Y = np.vstack([p[1] for p in parts])
    n_train = int(0.8 * len(Z))
    perm = rng.permutation(len(Z))
    tr, te = perm[:n_train], perm[n_train:]
    print(f"[2/4] fitting 4 SE-ARD GPs (IPOPT) on {n_train} transitions, "
          f"{Z.shape[1]} inputs")
    t0 = time.perf_counter()
    model = fit_gp(Z[tr], Y[tr], GPFitOptions())
    print(f"      fitted in {time.perf_counter() - t0:.2f} s; signal/noise ratios "
          f"{np.round(model.signal_to_noise, 1)}")
    mean, var = model.predict(Z[te])
    err = Y[te] - mean
    z = err / np.sqrt(var + np.exp(2 * model.log_hyp[-1]))
    for j, nm in enumerate(plant.state_names):
        print(f"      held-out delta {nm:10s}: RMSE {np.sqrt(np.mean(err[:, j] ** 2)):.4f} "
              f"(target std {Y[te, j].std():.4f}), mean |z| {np.mean(np.abs(z[:, j])):.2f}")
    print("[3/4] one-step moment matching at an uncertain state vs 20000 Monte-Carlo draws")
    x0 = plant.initial_mean
    s0 = plant.initial_cov
    u = np.array([0.5])
    mz0, sz0 = initial_input_distribution(spec, x0, s0)
    mz = np.concatenate([mz0, u])
    sz = np.zeros((len(mz), len(mz)))
    sz[:-1, :-1] = sz0
    M, S, V = model.moments(mz, sz)
    xs = rng.multivariate_normal(x0, s0, size=20000)
    zs = np.hstack([augmented_inputs(spec, xs), np.tile(u, (len(xs), 1))])
    fm, fv = model.predict(zs)
    mc_mean = fm.mean(0)
    mc_var = fm.var(0) + fv.mean(0)
    for j, nm in enumerate(plant.state_names):
        print(f"      delta {nm:10s}: mean {M[j]: .5f} (MC {mc_mean[j]: .5f}), "
              f"var {S[j, j]:.3e} (MC {mc_var[j]:.3e})")
    print("[4/4] done: the model is a casadi.Function usable on numbers and symbols")
    print(f"      {model.predict_function}")
    return 0


def _learn_constraints(args, plant) -> tuple:
    """The chance constraints ``learn`` was asked for: ``--constrained`` (the plant's own
    limits) and every ``--constraint``."""
    from tk_casadi.cli.common import parse_constraint
    from tk_casadi.constraints import bounds_from_plant
    from tk_casadi.errors import OptionError

    bounds: list = []
    if args.constrained:
        if not getattr(plant, "state_limits", ()):
            raise OptionError(f"--constrained: {plant.name} states no limits with these "
                              f"parameters (for the cart-pole set --param track_limit=L); "
                              f"give --constraint instead")
        bounds += bounds_from_plant(plant, risk=args.risk, kappa=args.kappa)
    bounds += [parse_constraint(c, tuple(plant.state_names), args.risk, args.kappa)
               for c in args.constraint or []]
    return tuple(bounds)


def _risk_schedule(args, constraints) -> tuple[float, ...] | None:
    """``--risk-schedule`` as ``LearnerOptions.constraint_risk_schedule``: its risks, then
    ``--risk`` (None without the option)."""
    from tk_casadi.cli.common import parse_risk_schedule
    from tk_casadi.errors import OptionError

    if args.risk_schedule is None:
        return None
    if not constraints:
        raise OptionError("--risk-schedule acts on constraints only; give --constraint or "
                          "--constrained")
    schedule = parse_risk_schedule(args.risk_schedule, args.risk)
    if not schedule:
        raise OptionError("--risk-schedule is empty")
    return schedule


def _cmd_learn(args) -> int:
    from dataclasses import replace

    import models
    from tk_casadi.cli.common import check_writable, parse_params
    from tk_casadi.errors import OptionError
    from tk_casadi.gp import GPFitOptions
    from tk_casadi.learner import Learner, LearnerOptions
    from tk_casadi.search import SearchOptions

    overrides = parse_params(args.param, args.plant)
    check_writable(args.out, args.plot, args.video)
    plant = models.load(args.plant, **overrides)
    if args.video:
        from tk_casadi.viz import check_video

        check_video(plant, args.video)
    constraints = _learn_constraints(args, plant)
    schedule = _risk_schedule(args, constraints)
    search = SearchOptions(max_iter=args.max_iter, max_wall_time=args.max_time)
    if args.infeasible_start is not None:
        if not constraints:
            raise OptionError("--infeasible-start acts on constraints only; give "
                              "--constraint or --constrained")
        search = replace(search, infeasible_start=args.infeasible_start)
    opts = LearnerOptions(episodes=args.episodes, n_basis=args.basis, horizon=args.horizon,
                          gp=GPFitOptions(), search=search, constraints=constraints,
                          constraint_risk_schedule=schedule)
    for b in constraints:
        print(f"constraint: {plant.state_names[b.index]} in [{b.lower:g}, {b.upper:g}] with "
              f"probability >= {1 - b.risk:g} at every predicted step ({b.kappa} margin "
              f"{b.margin:.3g} sd per side)")

    def show(rec) -> None:
        env = rec.plant_log.get("env_return")   # a Gymnasium environment's own reward
        extra = ""
        if constraints:
            extra = (f"  events {len(rec.events)}"
                     + ("" if rec.search_feasible else "  search INFEASIBLE"))
        print(f"episode {rec.episode:2d} ({rec.kind:12s}) reward {rec.reward:7.3f}  "
              + (f"env reward {env:9.2f}  " if env is not None else "")
              + f"predicted {rec.predicted_return:7.3f}  data {rec.n_real:4d}  "
              f"fit {rec.fit_seconds:5.1f} s  search {rec.search_seconds:5.1f} s  "
              f"{rec.search_status}{extra}", flush=True)

    log = Learner(plant, opts, on_episode=show).run(np.random.default_rng(args.seed))
    from tk_casadi.cli.export import write_learn_outputs

    write_learn_outputs(args, plant, opts, overrides, log)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``tk-casadi`` command."""
    import textwrap

    from tk_casadi.search import INFEASIBLE_STARTS

    parser = argparse.ArgumentParser(prog="tk-casadi",
                                     description=textwrap.fill(DESCRIPTION, 79),
                                     epilog=EPILOG,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("plants", help="list the registered plants")
    p = sub.add_parser("gp-demo", help="short GP-dynamics demo on the cart-pole")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=4, help="random episodes to gather")
    p = sub.add_parser("learn", help="run the PILCO loop on a plant")
    p.add_argument("--plant", default="cartpole")
    p.add_argument("--param", action="append", metavar="NAME=VALUE",
                   help="override a physical parameter, e.g. pole_mass=1.0")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--basis", type=int, default=50, help="RBF basis functions")
    p.add_argument("--horizon", type=int, default=None)
    p.add_argument("--max-iter", type=int, default=100, help="IPOPT iterations per episode")
    p.add_argument("--max-time", type=float, default=120.0, help="seconds per policy search")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--constraint", action="append", metavar="STATE:LOWER:UPPER[:RISK]",
                   help="chance constraint on a state at every predicted step, e.g. "
                        "x:-0.5:0.5 or x0:-0.5:0.5 (repeatable; an empty bound is open)")
    p.add_argument("--constrained", action="store_true",
                   help="keep the plant's own state limits as chance constraints (the "
                        "cart-pole's rail with --param track_limit=L, an aircraft's ground)")
    p.add_argument("--risk", type=float, default=0.05,
                   help="allowed probability of breaking a constraint at one step")
    p.add_argument("--kappa", default="gaussian", choices=("gaussian", "cantelli"),
                   help="margin of the chance constraints (see docs/constraints.md)")
    p.add_argument("--risk-schedule", default=None, metavar="R1,R2,...",
                   help="risks of the first controlled episodes, after which --risk holds, "
                        "for every constraint (a --constraint's own RISK included; e.g. "
                        "1,1,1: only the predicted mean must keep the constraints while the "
                        "model is young; default: each constraint's risk from the start)")
    p.add_argument("--infeasible-start", default=None,
                   choices=INFEASIBLE_STARTS,
                   help="a constrained search from a start that breaks the constraints "
                        "(SearchOptions.infeasible_start; see docs/constraints.md)")
    p.add_argument("--out", default=None,
                   help="write the episode log, model and policy as JSON (export reads it)")
    p.add_argument("--plot", default=None,
                   help="write the reward curve and the last episode's predicted trajectory "
                        "as PNG")
    p.add_argument("--video", default=None, metavar="FILE",
                   help="render the last episode to FILE (.gif, or .mp4 with ffmpeg); needs "
                        "MUJOCO_GL=egl or osmesa (set to egl if unset)")
    from tk_casadi.cli import export as cli_export
    from tk_casadi.cli import study as cli_study
    from tk_casadi.cli.transfer import add_commands

    handlers = {"plants": _cmd_plants, "gp-demo": _cmd_demo, "learn": _cmd_learn,
                **add_commands(sub), **cli_export.add_commands(sub),
                **cli_study.add_commands(sub)}
    args = parser.parse_args(argv)
    os.environ.setdefault("MUJOCO_GL", "egl" if getattr(args, "video", None) else "disable")
    from tk_casadi.cli.common import REPORTED_ERRORS, limit_blas_threads

    limit_blas_threads()

    try:
        return handlers[args.command](args)
    except REPORTED_ERRORS as exc:  # the library's own errors; bugs keep their traceback
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"tk-casadi: error: {text}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("tk-casadi: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
