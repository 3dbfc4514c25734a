"""Policy-search settings compared on the models of a swing-up study seed (issue 9 levers).

The data are those of one seed of ``studies/cartpole_swingup.py`` run with the settings
before issue 9 (IPOPT's watchdog on, ``scalar1``, 100 iterations, one start); the GP of
each chosen episode is fitted on the episodes before it. Every variant then solves from
the same random starts (PILCO's initialisation, seeded), so the variants differ only in
their settings.
Printed per solve: the predicted return reached, the best return after 50/100/150/...
iterations (from the objective trace), IPOPT iterations, objective evaluations and CPU
seconds.

With ``--compare-gradient`` every solve is repeated with
``SearchOptions(value_with_gradient=False)`` (IPOPT asks CasADi's gradient Function, which
runs the forward pass again) and the line after it gives the CPU ratio of the two and
whether they end at the same policy.

    python -m benchmarks.bench_search --seed 0 --episodes 2,4
    python -m benchmarks.bench_search --variants scalar2-150 --episodes 1,4 --compare-gradient
    python -m benchmarks.bench_search --quick          # CI size
"""

from __future__ import annotations

import argparse
import os
import warnings

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")

import models  # noqa: E402
from tk_casadi.errors import SearchWarning  # noqa: E402
from tk_casadi.gp import GPFitOptions, fit_gp  # noqa: E402
from tk_casadi.learner import Learner, LearnerOptions, transitions  # noqa: E402
from tk_casadi.rollout import DynamicsData  # noqa: E402
from tk_casadi.search import PolicySearch, SearchOptions  # noqa: E402

#: name -> SearchOptions keywords (max_iter is set by --max-iter unless given here); no
#: stall stop in any, so that each runs its iterations as when the variants were compared
VARIANTS = {
    "old": dict(watchdog=True, lbfgs_initialization="scalar1", max_iter=100,
                stall_iterations=0),
    "no-watchdog": dict(lbfgs_initialization="scalar1", max_iter=100, stall_iterations=0),
    "scalar2-100": dict(lbfgs_initialization="scalar2", max_iter=100, stall_iterations=0),
    "scalar2-150": dict(lbfgs_initialization="scalar2", max_iter=150, stall_iterations=0),
    "scalar2-300": dict(lbfgs_initialization="scalar2", max_iter=300, stall_iterations=0),
}


def episode_models(states: list[np.ndarray], actions: list[np.ndarray], learner: Learner,
                   episodes: list[int], gp: GPFitOptions):
    """The GP each listed episode's search used: fitted on the episodes before it."""
    out = {}
    for k in episodes:
        parts = [transitions(learner.spec, X, U) for X, U in zip(states[:k], actions[:k],
                                                                   strict=True)]
        Xi = np.vstack([p[0] for p in parts])
        Yi = np.vstack([p[1] for p in parts])
        out[k] = fit_gp(Xi, Yi, gp)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0, help="study seed whose data are used")
    ap.add_argument("--episodes", default="2,4", help="controlled episodes to take models of")
    ap.add_argument("--starts", type=int, default=2, help="random starts per model")
    ap.add_argument("--variants", default="old,no-watchdog,scalar2-100,scalar2-150",
                    help=f"comma-separated, from {', '.join(VARIANTS)}")
    ap.add_argument("--basis", type=int, default=50)
    ap.add_argument("--compare-gradient", action="store_true",
                    help="repeat every solve with value_with_gradient=False and compare")
    ap.add_argument("--quick", action="store_true", help="CI size: tiny run, no conclusions")
    args = ap.parse_args(argv)
    plant = models.load("cartpole")
    names = args.variants.split(",")
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        ap.error(f"unknown variants {unknown}; known: {list(VARIANTS)}")
    episodes = [int(e) for e in args.episodes.split(",")]
    if args.quick:
        args.basis, args.starts, episodes = 5, 1, [1]
    small = dict(horizon=8, episode_steps=10, gp=GPFitOptions(max_iter=30)) if args.quick \
        else {}
    # the data: the study's seed run with the settings before issue 9 (IPOPT's watchdog,
    # scalar1, 100 iterations, one start), up to the last episode asked for
    old = SearchOptions(**dict(VARIANTS["old"], max_iter=5 if args.quick else 100,
                               max_wall_time=600.0))
    learner = Learner(plant, LearnerOptions(episodes=max(episodes) - 1, n_basis=args.basis,
                                            search=old, **small))
    log = learner.run(np.random.default_rng(args.seed))
    print(f"seed {args.seed} with the old settings: rewards "
          f"{', '.join(f'{r:.2f}' for r in log.rewards)}", flush=True)
    states = [r.states for r in log.records]
    actions = [r.actions for r in log.records]
    fitted = episode_models(states, actions, learner, episodes, learner.options.gp)
    m0, s0 = plant.initial_mean, plant.initial_cov
    for k, model in fitted.items():
        data = DynamicsData.from_model(model)
        for name in names:
            kw = dict(VARIANTS[name], max_wall_time=600.0)
            if args.quick:
                kw["max_iter"] = 5
            search = PolicySearch(data, learner.policy, learner.spec, SearchOptions(**kw))
            plain = PolicySearch(data, learner.policy, learner.spec,
                                 SearchOptions(**kw, value_with_gradient=False)) \
                if args.compare_gradient else None
            rng = np.random.default_rng(1000 + k)  # the same starts for every variant
            for j in range(args.starts):
                theta0 = search.random_start(rng, m0, s0)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", SearchWarning)
                    r = search.solve(theta0, m0, s0)
                    r0 = None if plain is None else plain.solve(theta0, m0, s0)
                best = np.maximum.accumulate(r.trace[0])
                marks = [f"{best[min(i, best.size - 1)]:.2f}" for i in (50, 100, 150, 300)
                         if i <= kw["max_iter"]]
                print(f"episode {k} (n = {model.n_points}) start {j} {name:12s} return "
                      f"{r.expected_return:6.2f}  best at 50/100/150/300 it: "
                      f"{', '.join(marks):24s} it {r.iterations:3d}  ev {r.evaluations:4d}  "
                      f"CPU {r.cpu_time:5.1f} s", flush=True)
                if r0 is not None:
                    same = np.array_equal(r.theta, r0.theta)
                    print(f"    value with gradient: CPU {r.cpu_time:.2f} s against CasADi's "
                          f"gradient Function {r0.cpu_time:.2f} s, ratio "
                          f"{r.cpu_time / r0.cpu_time:.2f}; same policy: "
                          f"{'yes, bit for bit' if same else 'no'} (returns "
                          f"{r.expected_return!r} and {r0.expected_return!r})", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
