"""How close are prototypes from several sources to the target's true dynamics? (cart-pole)

The three cart-pole sources of the multi-source study (pole 0.25, 0.5 and 1.0 kg, 240 rows
each) and one target episode run with the first source's policy (1.0 kg) on a heavier
pole. Every prototype's true target delta is simulated (one step of the target plant from
the prototype's state and action, as in ``studies/prototype_error_cartpole.py``), so the
error of each selection rule can be measured directly, beside each single source's
prototypes (residual reading) and the default rule without the farthest source.

Errors are RMSE per state delta divided by that delta's std over the true target deltas at
all source inputs, averaged over the four deltas. Lazaric's filter, k = m - n = 200, the
filter's generator ``[seed, 1]`` as in a run.

``--coverage`` prints instead where each source's rows lie: the fraction of its rows with
the pole within 25.8 degrees of upright (``cos(theta) < -0.9``; upright is ``theta = pi``),
in all and per source episode, beside the source run's rewards (no target, no fit).

    python studies/prototype_error_multi.py                     # targets 1.5, 2.0 kg, seeds 0-4
    python studies/prototype_error_multi.py --masses 2.0 --seeds 0
    python studies/prototype_error_multi.py --coverage          # the sources' rows, seconds
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
from prototype_error_cartpole import score, true_deltas  # noqa: E402

import models  # noqa: E402
from tk_casadi.learner import run_episode, transitions  # noqa: E402
from tk_casadi.rollout import RolloutSpec, augmented_inputs  # noqa: E402
from tk_casadi.study.catalog import MULTI_SOURCES  # noqa: E402
from tk_casadi.transfer import fit_source_model, generate_prototypes, load_source  # noqa: E402
from tk_casadi.transfer.algorithms import prototype_count  # noqa: E402
from tk_casadi.transfer.artifact import shipped_source  # noqa: E402
from tk_casadi.transfer.multi import SET_RULES, generate_prototypes_multi  # noqa: E402

ORDER = ("1.0", "0.5", "0.25")   # as the study's multi-source rows: nearest first
#: upright within acos(0.9) = 25.8 degrees: cos(theta) below this (upright is theta = pi)
UPRIGHT_COS = -0.9


def coverage(srcs: dict) -> None:
    """Print where each source's rows lie: near upright in all and per source episode."""
    print("| source | rows | near upright | per source episode (rows near upright) | "
          "source run's rewards (max 40) |")
    print("| --- | --- | --- | --- | --- |")
    for key in sorted(srcs, key=float):
        src = srcs[key]
        # the model input holding cos(theta): augmented index D + 1 (sin, cos follow x)
        near = src.inputs[:, src.model_inputs.index(src.state_dim + 1)] < UPRIGHT_COS
        per = [int(near[src.episode == e].sum()) for e in np.unique(src.episode)]
        rewards = ", ".join(f"{r:.1f}" for r in src.episode_rewards)
        print(f"| {key} kg | {len(near)} | {near.mean():.2f} | "
              f"{' / '.join(map(str, per))} | {rewards} |")


def main(argv: list[str] | None = None) -> int:
    from tk_casadi.cli.common import limit_blas_threads

    limit_blas_threads()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--masses", type=float, nargs="+", default=[1.5, 2.0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--coverage", action="store_true",
                    help="only where each source's rows lie (near upright), no target")
    args = ap.parse_args(argv)
    srcs = {k: load_source(shipped_source(MULTI_SOURCES[k])) for k in ORDER}
    if args.coverage:
        if any(tuple(s.angle_indices) != (2,) for s in srcs.values()):
            raise SystemExit("--coverage reads the cart-pole layout (one angle, index 2)")
        coverage(srcs)
        return 0
    fss = {k: fit_source_model(s.inputs, s.targets, init_log_hyp=s.log_hyp)
           for k, s in srcs.items()}
    first = srcs[ORDER[0]]
    pol = first.policy()
    for mass in args.masses:
        plant = models.load("cartpole", **dict(first.plant_params, pole_mass=mass))
        spec = RolloutSpec.from_plant(plant)
        truth = {k: true_deltas(plant, spec, s.inputs) for k, s in srcs.items()}
        scale = np.vstack(list(truth.values())).std(0)
        k = prototype_count(first.m, plant.episode_steps)
        rows: dict[str, list[float]] = {}
        counts: dict[str, list[np.ndarray]] = {}
        for seed in args.seeds:
            X, U, _ = run_episode(plant, np.random.default_rng([seed, 3]), plant.episode_steps,
                                  lambda x, sp=spec: pol.action(first.theta,
                                                                augmented_inputs(sp, x)[0]))
            Z, Y = transitions(spec, X, U)
            for key in ORDER:
                P = generate_prototypes(srcs[key].inputs, srcs[key].targets, Z, Y, k,
                                        filter="lazaric", rng=np.random.default_rng([seed, 1]),
                                        reading="residual", f_source=fss[key])
                rows.setdefault(f"single source {key} kg", []).append(
                    score(P.targets, truth[key][P.source_indices], scale))
            for name, keys, rule in [(f"3 sources, {r}", ORDER, r) for r in SET_RULES] + [
                    ("2 sources (without 0.25 kg), best_fit", ORDER[:2], "best_fit")]:
                P = generate_prototypes_multi(
                    [(srcs[q].inputs, srcs[q].targets) for q in keys], Z, Y, k, rule=rule,
                    filter="lazaric", rng=np.random.default_rng([seed, 1]),
                    f_sources=[fss[q] for q in keys])
                t = np.array([truth[keys[s]][i] for s, i in zip(P.input_source, P.input_index,
                                                                 strict=True)])
                rows.setdefault(name, []).append(score(P.targets, t, scale))
                counts.setdefault(name, []).append(P.counts)
        print(f"\ntarget pole {mass:g} kg, k = {k}, seeds {args.seeds}: normalised RMSE of "
              f"the prototypes against the true target deltas (mean ± std over seeds); "
              f"sources listed {', '.join(ORDER)} kg\n")
        print("| prototypes | normalised RMSE | prototypes per source (mean) |")
        print("| --- | --- | --- |")
        for name, vals in rows.items():
            a = np.array(vals)
            c = (" / ".join(f"{v:.0f}" for v in np.mean(counts[name], axis=0))
                 if name in counts else "-")
            print(f"| {name} | {a.mean():.3f} ± {a.std():.3f} | {c} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
