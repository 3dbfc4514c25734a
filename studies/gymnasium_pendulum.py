"""Swing-up success of ``tk-casadi learn --plant gymnasium:Pendulum-v1 --episodes 5``.

Each seed runs the learning loop with the options ``tk-casadi learn`` uses by default
(:func:`cli_learn_options`; a test compares them with the command's result file): one
random episode, five controlled ones, 50 RBF basis functions, 100 IPOPT iterations per
policy search, the plant's own horizon (40 steps of 0.1 s), one BLAS thread. The one
difference: the command also stops a search after 120 s of wall time, which on a loaded
machine cuts searches short; the study has no wall limit by default (``--max-time``), so
the 100 iterations decide, as they do on an unloaded machine (a search's CPU time is
recorded beside each result).

**Learned** (:func:`models.plants.pendulum.pendulum_upright`): the rod is within
``upright_angle`` = 0.3 rad (17 degrees) of upright at every control step of the
episode's last second (10 steps). A seed **succeeds** when its last episode is learned.
Beside it, each seed's final policy is run from ``--catch-trials`` fresh hanging starts
(generator ``[seed, 7919]``), to show how robust the policy behind that one episode is.

Seed results are written with their configuration (:mod:`tk_casadi.results`) to
``<out>/seed_<k>.json`` and reused by a rerun with the same configuration.

    python studies/gymnasium_pendulum.py --seeds 10          # seeds 0-9
    python studies/gymnasium_pendulum.py --quick             # CI size: 1 seed, tiny budgets
    python studies/gymnasium_pendulum.py --seeds 10 --param start=reset   # Gymnasium's start
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")

import models  # noqa: E402
from models.plants.pendulum import pendulum_upright  # noqa: E402
from tk_casadi.cli.common import limit_blas_threads, parse_params  # noqa: E402
from tk_casadi.gp import GPFitOptions  # noqa: E402
from tk_casadi.learner import Learner, LearnerOptions, run_episode  # noqa: E402
from tk_casadi.results import load_result, write_result  # noqa: E402
from tk_casadi.search import SearchOptions  # noqa: E402

PLANT = "gymnasium:Pendulum-v1"


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % for the default ``z``)."""
    if trials < 1 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials >= 1, got {successes} of {trials}")
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return (0.0 if successes == 0 else max(0.0, centre - half),
            1.0 if successes == trials else min(1.0, centre + half))


def cli_learn_options(episodes: int = 5, basis: int = 50, max_iter: int = 100,
                      max_time: float = 120.0, horizon: int | None = None) -> LearnerOptions:
    """The options ``tk-casadi learn`` builds from its defaults (see ``_cmd_learn``)."""
    return LearnerOptions(episodes=episodes, n_basis=basis, horizon=horizon, gp=GPFitOptions(),
                          search=SearchOptions(max_iter=max_iter, max_wall_time=max_time))


def learned(plant, states) -> bool:
    return pendulum_upright(states, plant.dt, plant.params.upright_angle)


def run_seed(seed: int, cfg: dict) -> dict:
    plant = models.load(PLANT, **cfg["params"])
    opts = cli_learn_options(**cfg["learn"])

    def show(rec) -> None:
        print(f"  seed {seed} episode {rec.episode} ({rec.kind:6s}) reward {rec.reward:6.2f} "
              f"env {rec.plant_log.get('env_return', float('nan')):8.1f} predicted "
              f"{rec.predicted_return:6.2f} learned {learned(plant, rec.states)} search "
              f"{rec.search_seconds:5.1f} s ({rec.search_status})", flush=True)

    t0 = time.perf_counter()
    log = Learner(plant, opts, on_episode=show).run(np.random.default_rng(seed))
    learner = Learner(plant, opts)
    act = learner.controller(log.theta)
    rng = np.random.default_rng([seed, 7919])
    steps = plant.episode_steps
    catches = [learned(plant, run_episode(plant, rng, steps, act)[0])
               for _ in range(cfg["catch_trials"])]
    return {"seed": seed, "rewards": log.rewards.tolist(),
            "env_returns": [r.plant_log.get("env_return") for r in log.records],
            "learned_per_episode": [learned(plant, r.states) for r in log.records],
            "search_status": [r.search_status for r in log.records[1:]],
            "search_seconds": [r.search_seconds for r in log.records[1:]],
            "search_cpu_seconds": [r.search_cpu_seconds for r in log.records[1:]],
            "last_states": log.records[-1].states.tolist(), "theta": log.theta.tolist(),
            "caught": int(sum(catches)), "wall_seconds": time.perf_counter() - t0}


def run_seeds(out: Path, cfg: dict, seeds, run) -> list[dict]:
    """``run(seed, cfg)`` for each seed, its result written to ``<out>/seed_<k>.json`` with
    the configuration; a file whose configuration is this one is reused instead."""
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for seed in seeds:
        path = out / f"seed_{seed}.json"
        rec = load_result(path, {**cfg, "seed": seed})
        if rec is None:
            rec = run(seed, cfg)
            write_result(path, rec, {**cfg, "seed": seed})
        else:
            print(f"seed {seed}: done earlier ({path})")
        results.append(rec)
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0 .. N-1")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--catch-trials", type=int, default=10)
    ap.add_argument("--param", action="append", metavar="NAME=VALUE",
                    help="a parameter of the plant, as tk-casadi learn --param")
    ap.add_argument("--max-time", type=float, default=1e9,
                    help="wall seconds per policy search (tk-casadi learn: 120; the default "
                         "here is no limit, so that the iteration budget decides as it does "
                         "on an unloaded machine and the result does not depend on the load)")
    ap.add_argument("--quick", action="store_true", help="1 seed, 2 episodes, 3 iterations")
    ap.add_argument("--out", default="results/gymnasium_pendulum")
    args = ap.parse_args(argv)
    limit_blas_threads()   # as tk-casadi does: the same numbers, and no BLAS threads fight
    params = parse_params(args.param, PLANT)
    learn = {"episodes": 5, "max_time": args.max_time}
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    out = Path(args.out)
    if args.quick:
        learn = {"episodes": 2, "basis": 5, "max_iter": 3, "max_time": args.max_time}
        params = {"episode_steps": 10, **params}
        seeds, out = range(1), Path(str(out) + "_quick")
        args.catch_trials = min(args.catch_trials, 2)
    # the learner's whole options (their identity): a result file made under other
    # defaults (the search settings changed in issue 22) is not reused
    cfg = {"study": "gymnasium_pendulum", "learn": learn, "params": params,
           "plant_params": dataclasses.asdict(models.load(PLANT, **params).params),
           "options": cli_learn_options(**learn).identity(),
           "catch_trials": args.catch_trials}
    results = run_seeds(out, cfg, seeds, run_seed)
    print("| seed | reward per episode | Gymnasium return per episode | learned per episode "
          "| final policy learned from | search status |")
    print("| --- | --- | --- | --- | --- | --- |")
    for r in results:
        print(f"| {r['seed']} | {', '.join(f'{x:.1f}' for x in r['rewards'])} | "
              f"{', '.join(f'{x:.0f}' for x in r['env_returns'])} | "
              f"{''.join('y' if f else '.' for f in r['learned_per_episode'])} | "
              f"{r['caught']} of {args.catch_trials} | "
              f"{', '.join(sorted(set(r['search_status'])))} |")
    k = sum(r["learned_per_episode"][-1] for r in results)
    lo, hi = wilson_interval(k, len(results))
    caught = sum(r["caught"] for r in results)
    total = args.catch_trials * len(results)
    lo2, hi2 = wilson_interval(caught, total) if total else (float("nan"),) * 2
    print(f"\nlearned in the last episode: {k} of {len(results)} seeds, 95 % Wilson interval "
          f"{lo:.2f}-{hi:.2f}")
    if total:
        print(f"final policies from fresh starts: {caught} of {total} episodes "
              f"(pooled 95 % Wilson interval {lo2:.2f}-{hi2:.2f})")
    wall = [r["wall_seconds"] for r in results]
    print(f"wall time per seed: median {np.median(wall):.0f} s (range {min(wall):.0f}-"
          f"{max(wall):.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
