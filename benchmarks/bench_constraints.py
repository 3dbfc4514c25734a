"""What a chance constraint costs the policy search (issue 27: <= 1.5x the unconstrained).

The models are those of one learning run on the cart-pole with its rail at
``--track-limit`` (the unconstrained learner of ``studies/constrained_swingup.py``, seed
``--seed``); the GP of each chosen episode is fitted on the episodes before it. On each
model, from the same starts (PILCO's initialisation, seeded; on the last model also the
run's last policy):

* per evaluation (CPU seconds, median of ``--repeats``): the return alone; the return with
  its gradient (the unconstrained NLP's shared sweep); the return and one smooth-max
  constraint row, alone and with the Jacobian of both (the constrained NLP's sweep); the
  same with the 80 per-step rows (``aggregate="none"``);
* whole searches with the study's settings, unconstrained and constrained: CPU seconds,
  IPOPT iterations (and phase-one iterations), objective evaluations, the predicted
  return reached and whether the result keeps the constraint.

    python -m benchmarks.bench_constraints                # seed 0, episodes 2 and 4
    python -m benchmarks.bench_constraints --quick        # CI size: tiny, no conclusions
"""

from __future__ import annotations

import argparse
import os
import time
import warnings

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")

import models  # noqa: E402
from tk_casadi.constraints import StateBound  # noqa: E402
from tk_casadi.errors import SearchWarning  # noqa: E402
from tk_casadi.gp import GPFitOptions, fit_gp  # noqa: E402
from tk_casadi.learner import Learner, LearnerOptions, transitions  # noqa: E402
from tk_casadi.rollout import DynamicsData  # noqa: E402
from tk_casadi.search import PolicySearch, SearchOptions  # noqa: E402


def cpu(fn, *args, repeats: int = 5) -> float:
    """Median CPU seconds of ``fn(*args)`` (after one warm-up call)."""
    fn(*args)
    times = []
    for _ in range(repeats):
        t0 = time.process_time()
        fn(*args)
        times.append(time.process_time() - t0)
    return float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--episodes", default="2,4", help="controlled episodes to take models of")
    ap.add_argument("--track-limit", type=float, default=0.5)
    ap.add_argument("--risk", type=float, default=0.05)
    ap.add_argument("--starts", type=int, default=1, help="random starts per model")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="CI size: tiny run, no conclusions")
    args = ap.parse_args(argv)
    episodes = [int(e) for e in args.episodes.split(",")]
    basis, max_iter, small = 50, 150, {}
    if args.quick:
        basis, max_iter, episodes, args.repeats = 5, 5, [1], 1
        small = dict(horizon=8, episode_steps=10, gp=GPFitOptions(max_iter=30))
    plant = models.load("cartpole", track_limit=args.track_limit)
    settings = SearchOptions(max_iter=max_iter, max_wall_time=3000.0, stall_iterations=25,
                             lbfgs_initialization="scalar2", min_improvement=0.05)
    learner = Learner(plant, LearnerOptions(episodes=max(episodes) - 1, n_basis=basis,
                                            search=settings, **small))
    log = learner.run(np.random.default_rng(args.seed))
    print(f"seed {args.seed}, rail at {args.track_limit} m: rewards "
          f"{', '.join(f'{r:.2f}' for r in log.rewards)}", flush=True)
    m0, s0 = plant.initial_mean, plant.initial_cov
    smooth = StateBound(0, -args.track_limit, args.track_limit, risk=args.risk)
    rows = StateBound(0, -args.track_limit, args.track_limit, risk=args.risk,
                      aggregate="none")
    for k in episodes:
        parts = [transitions(learner.spec, r.states, r.actions) for r in log.records[:k]]
        model = fit_gp(np.vstack([p[0] for p in parts]), np.vstack([p[1] for p in parts]),
                       learner.options.gp)
        data = DynamicsData.from_model(model)
        free = PolicySearch(data, learner.policy, learner.spec, settings)
        con = PolicySearch(data, learner.policy, learner.spec, settings, constraints=[smooth])
        per_step = PolicySearch(data, learner.policy, learner.spec, settings,
                                constraints=[rows])
        rng = np.random.default_rng(1000 + k)
        starts = [free.random_start(rng, m0, s0) for _ in range(args.starts)]
        if k == max(episodes):
            starts.append(np.asarray(log.theta, float))  # the run's last policy
        p = free._p(m0, s0)
        theta = starts[0]
        t_value = cpu(free._sweep._value, theta, p, repeats=args.repeats)
        t_grad = cpu(free._sweep._value_grad, theta, p, repeats=args.repeats)
        c_value = cpu(con._constrained_sweep._value, theta, p, repeats=args.repeats)
        c_jac = cpu(con._constrained_sweep._value_jac, theta, p, repeats=args.repeats)
        r_jac = cpu(per_step._constrained_sweep._value_jac, theta, p, repeats=args.repeats)
        print(f"episode {k} (n = {model.n_points}): per evaluation, CPU s: return "
              f"{t_value:.4f}, return + gradient {t_grad:.4f}; with the smooth-max row: value "
              f"{c_value:.4f} ({c_value / t_value:.2f}x), value + Jacobian {c_jac:.4f} "
              f"({c_jac / t_grad:.2f}x the return + gradient); 80 per-step rows: value + "
              f"Jacobian {r_jac:.4f} ({r_jac / t_grad:.2f}x)", flush=True)
        for j, theta0 in enumerate(starts):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", SearchWarning)
                a = free.solve(theta0, m0, s0)
                b = con.solve(theta0, m0, s0)
            print(f"  start {j}: unconstrained return {a.expected_return:6.2f}, it "
                  f"{a.iterations:3d}, ev {a.evaluations:4d}, CPU {a.cpu_time:6.1f} s, keeps "
                  f"the bound: {bool(con.constraint_values(a.theta, m0, s0).max() <= 0)}",
                  flush=True)
            print(f"           constrained return {b.expected_return:6.2f}, it "
                  f"{b.iterations:3d} (+{b.phase_one_iterations} phase one), ev "
                  f"{b.evaluations:4d}, CPU {b.cpu_time:6.1f} s ({b.cpu_time / a.cpu_time:.2f}x),"
                  f" feasible {b.feasible}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
