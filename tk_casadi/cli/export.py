"""Command-line side of export: ``tk-casadi export`` and what ``learn`` writes for it.

* ``export RUN --format casadi|c --out DIR`` writes the learned model and policy of RUN
  (a ``tk-casadi learn --out`` result file, or a source-artefact folder of
  :mod:`tk_casadi.transfer`) with :func:`tk_casadi.export.export`;
* :func:`write_learn_outputs` is ``learn``'s ``--out`` (the result file, with the
  sections export reads), ``--plot`` (reward curve beside the last episode's predicted
  trajectory) and ``--video`` (the last episode rendered by MuJoCo).

This is the CLI layer: plants are chosen here by name (``models.load``).
"""

from __future__ import annotations

from pathlib import Path

from tk_casadi.errors import OptionError

__all__ = ["add_commands", "write_learn_outputs"]


def write_learn_outputs(args, plant, options, overrides: dict, log) -> None:
    """Write ``learn``'s ``--out``, ``--plot`` and ``--video`` files (those given)."""
    from tk_casadi.cli.common import save_output
    from tk_casadi.export import run_record
    from tk_casadi.results import write_json_atomic

    if args.out:
        payload = {"plant": args.plant, "overrides": overrides, "seed": args.seed,
                   "options": options.identity(), "episodes": log.summary(),
                   "theta": log.theta.tolist()}
        if options.constraints or any(r.events for r in log.records):
            payload["constraints"] = [
                {"events": [{"step": e.step, "kind": e.kind, "detail": e.detail}
                            for e in r.events],
                 "search_feasible": r.search_feasible,
                 "search_constraint_violation": r.search_constraint_violation}
                for r in log.records]
        if log.model is not None:
            payload.update(run_record(log, plant))
        path = save_output(lambda p: write_json_atomic(p, payload), args.out, "result file")
        print(f"wrote {path}")
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        from tk_casadi.viz import plot_learning

        path = save_output(lambda p: plot_learning(log, p, state_names=plant.state_names,
                                                   dt=plant.dt,
                                                   title=f"PILCO on {args.plant}"),
                           args.plot, "plot")
        print(f"wrote {path}")
    if getattr(args, "video", None):
        from tk_casadi.viz import render_episode

        path = save_output(lambda p: render_episode(plant, log.records[-1].states, p),
                           args.video, "video")
        print(f"wrote {path} (episode {log.records[-1].episode})")


def _bundle(run: Path):
    import models
    from tk_casadi.export import ExportBundle, read_run

    if run.is_dir():
        try:
            from tk_casadi.transfer import load_source
        except ImportError:
            raise OptionError(f"{run} is a folder: reading source artefacts needs "
                              f"tk_casadi.transfer, which this installation lacks") from None
        art = load_source(run)
        plant = models.load(art.plant_name, **art.plant_params)
        return ExportBundle.from_source_artifact(art, plant, path=run)
    if not run.is_file():
        raise OptionError(f"RUN {str(run)!r} is neither a result file nor a folder")
    return read_run(run)


def _cmd_export(args) -> int:
    from tk_casadi.export import export

    bundle = _bundle(Path(args.run))
    formats = args.format or ["casadi"]
    manifest = export(bundle, args.out, formats)
    print(f"wrote {manifest.parent}/ ({', '.join(formats)}): "
          f"{bundle.model.n_points} training points, {type(bundle.policy).__name__} with "
          f"{bundle.policy.n_params} parameters")
    for name in ("gp_predict", "gp_moments", "dynamics", "policy", "closed_loop_step"):
        print(f"    {bundle.prefix}_{name}")
    if "c" in formats:
        print(f"build the example: cd {Path(args.out) / 'c'} && "
              f"gcc -O2 -o {bundle.prefix}_example main.c {bundle.prefix}.c -lm")
    return 0


def add_commands(sub) -> dict:
    """Add ``export`` to the ``tk-casadi`` sub-parsers; return its handler by name."""
    p = sub.add_parser("export", help="export a run's GP model and policy (CasADi or C)")
    p.add_argument("run", metavar="RUN",
                   help="a `tk-casadi learn --out` result file or a source-artefact folder")
    p.add_argument("--format", action="append", choices=("casadi", "c"),
                   help="casadi (.casadi files) or c (C code); repeat for both "
                        "(default casadi)")
    p.add_argument("--out", required=True, metavar="DIR", help="export folder")
    return {"export": _cmd_export}

