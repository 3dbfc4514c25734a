"""The quadcopter take-off-and-hold task learned from scratch with PILCO (issue 11).

The source task of paper section 5.3 (``models.load("quadcopter")``: 12 states, 3 angles,
4 actions, dt 0.1 s, 50-step episodes, target position (-1, -1, 1.5)). One random episode,
then controlled ones; the full GP is used up to ``--max-full-points`` transitions (PILCO:
300) and the FITC sparse GP with ``--n-inducing`` inducing inputs above. The autopilot's
reference reward (``models.autopilot.reference_reward``) is printed for comparison.

Per seed, ``<out>/seed_<k>_progress.json`` is rewritten after every episode (rewards,
predicted returns, timings, model kind), and at the end ``<out>/seed_<k>.json`` and the
source artefact ``<out>/seed_<k>_source.npz`` (final policy parameters and its settings,
all real transitions, the final model's hyper-parameters and inducing inputs) are written
atomically. Finished seeds are skipped.

    python studies/quadcopter_pilco.py --seeds 1 --episodes 30
    python studies/quadcopter_pilco.py --quick      # CI size: tiny episodes, no claim
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")

import models  # noqa: E402
from models.autopilot import Autopilot, reference_reward  # noqa: E402
from tk_casadi.cli.common import parse_params  # noqa: E402
from tk_casadi.gp import GPFitOptions, SparseGPFitOptions, SparseGPModel  # noqa: E402
from tk_casadi.learner import Learner, LearnerOptions  # noqa: E402
from tk_casadi.results import load_result, write_json_atomic, write_result  # noqa: E402
from tk_casadi.search import SearchOptions  # noqa: E402
from tk_casadi.transfer.artifact import save_source  # noqa: E402


def _save_npz_atomic(path: Path, **arrays) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz")
    os.close(fd)
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def options(args) -> LearnerOptions:
    return LearnerOptions(
        episodes=args.episodes, horizon=args.horizon, episode_steps=args.episode_steps,
        policy=args.policy, n_basis=args.basis, gp=GPFitOptions(max_iter=args.gp_iters),
        search=SearchOptions(max_iter=args.max_iter, max_wall_time=args.max_time),
        max_full_points=args.max_full_points, n_inducing=args.n_inducing,
        sparse_gp=SparseGPFitOptions(max_iter=args.sparse_iters))


def seed_config(args, seed: int) -> dict:
    """Everything that determines one seed's result (the resume key)."""
    cfg = {k: v for k, v in vars(args).items() if k not in ("out", "seeds", "first_seed")}
    return {**cfg, "seed": seed}


def _check_seed_result(record: dict) -> None:
    """A stored seed result is complete: one reward per episode, the source files exist."""
    cfg = record["config"]
    if len(record["rewards"]) != cfg["episodes"] + 1 or len(record["episodes"]) != len(
            record["rewards"]):
        raise ValueError("incomplete: wrong number of episodes")


def plant_overrides(args) -> dict:
    """The ``--param NAME=VALUE`` overrides of the quadcopter's parameters."""
    return parse_params(args.param, "quadcopter")


def run_seed(seed: int, args, out: Path) -> dict:
    plant = models.load("quadcopter", **plant_overrides(args))
    opts = options(args)
    rows: list[dict] = []
    progress = out / f"seed_{seed}_progress.json"
    t0 = time.perf_counter()

    def show(rec) -> None:
        rows.append({"episode": rec.episode, "kind": rec.kind, "reward": rec.reward,
                     "predicted_return": rec.predicted_return,
                     "start_predicted_return": rec.search_initial_return,
                     "n_real": rec.n_real, "fit_seconds": rec.fit_seconds,
                     "search_seconds": rec.search_seconds, "search_status": rec.search_status,
                     "final_distance": float(plant.distance(rec.states[-1])),
                     "wall_seconds": time.perf_counter() - t0})
        write_json_atomic(progress, {"seed": seed, "episodes": rows})
        print(f"  seed {seed} episode {rec.episode:2d} ({rec.kind:6s}) reward {rec.reward:6.2f} "
              f"predicted {rec.predicted_return:7.3f} (start {rec.search_initial_return:7.3f}) "
              f"final distance {rows[-1]['final_distance']:5.2f} m  n = {rec.n_real:4d}  "
              f"fit {rec.fit_seconds:5.1f} s  search {rec.search_seconds:5.1f} s "
              f"[{rec.search_status}]", flush=True)

    learner = Learner(plant, opts, on_episode=show)
    theta0, imitation = None, None
    if args.init == "autopilot":   # the jump start: clone the autopilot (DAgger), then PILCO
        pilot = Autopilot(plant)
        im = learner.imitate(pilot.action, np.random.default_rng([seed, 2]),
                             rounds=args.imitation_rounds, start=pilot.start)
        theta0, imitation = im.theta, im.to_dict()
        last = im.rounds[-1]
        print(f"  seed {seed} autopilot clone: {im.flights} flights, error {last['error']:.4f}, "
              f"clone rewards {', '.join(f'{r:.1f}' for r in last['clone_rewards'])} "
              f"(autopilot {', '.join(f'{r:.1f}' for r in im.expert_rewards)} with action "
              f"noise), {im.seconds:.1f} s", flush=True)
    log = learner.run(np.random.default_rng(seed), theta0=theta0)
    X, Y = log.inputs_targets()
    model = log.model
    sparse = isinstance(model, SparseGPModel)
    _save_npz_atomic(
        out / f"seed_{seed}_source.npz", theta=log.theta, policy=np.array(opts.policy),
        n_basis=opts.n_basis, action_low=plant.action_low, action_high=plant.action_high,
        inputs=X, targets=Y, log_hyp=np.asarray(model.log_hyp) if model is not None else [],
        inducing=np.asarray(model.inducing) if sparse else np.zeros((0, X.shape[1])),
        rewards=log.rewards)
    if model is not None:  # the source artefact a transfer run reads (tk_casadi.transfer)
        save_source(log, out / f"seed_{seed}_source", seed=seed)
    return {"seed": seed, "rewards": log.rewards.tolist(), "episodes": rows,
            "final_model": "sparse" if sparse else "full", "imitation": imitation,
            "options": seed_config(args, seed),
            "wall_seconds": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> int:
    from tk_casadi.cli.common import limit_blas_threads

    limit_blas_threads()   # one BLAS thread unless OMP/OPENBLAS/MKL_NUM_THREADS say otherwise
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=30, help="controlled episodes")
    ap.add_argument("--policy", choices=("rbf", "linear"), default="rbf",
                    help="policy class (linear: PILCO's conlin, which can copy the LQR "
                         "autopilot)")
    ap.add_argument("--init", choices=("random", "autopilot"), default="random",
                    help="first policy: PILCO's random episode, or a clone of the autopilot "
                         "(Learner.imitate; the jump start of paper section 4)")
    ap.add_argument("--imitation-rounds", type=int, default=2,
                    help="fits of the autopilot clone (the first on noisy autopilot flights, "
                         "then DAgger rounds)")
    ap.add_argument("--basis", type=int, default=10)
    ap.add_argument("--horizon", type=int, default=None, help="planning horizon (50)")
    ap.add_argument("--episode-steps", type=int, default=None, help="episode length (50)")
    ap.add_argument("--max-iter", type=int, default=60, help="IPOPT iterations per search")
    ap.add_argument("--max-time", type=float, default=300.0, help="seconds per search")
    ap.add_argument("--gp-iters", type=int, default=200, help="full-GP fit iterations")
    ap.add_argument("--sparse-iters", type=int, default=50, help="sparse-GP fit iterations")
    ap.add_argument("--max-full-points", type=int, default=300)
    ap.add_argument("--n-inducing", type=int, default=300)
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="quadcopter parameter override, e.g. reward_width=1.0 (repeatable)")
    ap.add_argument("--reference-seeds", type=int, default=10)
    ap.add_argument("--out", default="results/quadcopter_pilco")
    ap.add_argument("--quick", action="store_true", help="CI size (no success claim)")
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.episodes, args.basis, args.max_iter = 1, 2, 3, 3
        args.horizon = args.episode_steps = 6
        args.max_full_points, args.n_inducing, args.sparse_iters = 8, 5, 3
        args.gp_iters, args.reference_seeds = 20, 1
        args.out = args.out + "_quick"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    overrides = plant_overrides(args)
    steps = args.episode_steps or models.load("quadcopter", **overrides).episode_steps
    ref = reference_reward("quadcopter", seeds=range(args.reference_seeds),
                           **{**overrides, "episode_steps": steps})
    print(f"autopilot reference reward over {args.reference_seeds} seeds: {ref.mean():.2f} "
          f"(min {ref.min():.2f}, max {ref.max():.2f}) of {steps}", flush=True)
    results = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        path = out / f"seed_{seed}.json"
        old = load_result(path, seed_config(args, seed), validate=_check_seed_result)
        if old is not None:
            print(f"seed {seed}: done earlier ({path})")
            results.append(old)
            continue
        res = run_seed(seed, args, out)
        res["autopilot_reference"] = float(ref.mean())
        write_result(path, res, seed_config(args, seed))
        results.append(res)
    print("\n| seed | rewards per episode | best | last | autopilot | wall |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in results:
        rw = r["rewards"]
        print(f"| {r['seed']} | {', '.join(f'{x:.1f}' for x in rw)} | {max(rw):.1f} | "
              f"{rw[-1]:.1f} | {ref.mean():.1f} | {r['wall_seconds'] / 60:.0f} min |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
