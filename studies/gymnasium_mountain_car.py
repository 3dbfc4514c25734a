"""Another Gymnasium environment, brought as a user would: ``MountainCarContinuous-v0``.

Not a registered plant: the script builds it with :class:`models.gymnasium.GymnasiumPlant`
from what the environment does not say itself (the developer guide lists them):

* ``dt``: the environment has none (its physics is per step); ``dt=1.0`` per step and
  ``action_repeat=5``, so a control period is 5 of its steps and a 40-step episode 200 of
  them (its own limit is 999);
* the **target** and the reward's distance: the flag at ``x = 0.45``, at rest, the distance
  on the position only (``reward_weights=[1, 0]``), width 0.3;
* the **start**: Gymnasium's is uniform over ``x in [-0.6, -0.4]`` at rest; estimated from
  ``reset`` draws (the plant warns that it is not Gaussian) and used as given;
* ``goal_velocity=inf``: the environment ends an episode when the car reaches the flag,
  which the plant would treat as a failure (the rest scores 0); with an unreachable goal
  velocity it never ends early, and success is measured here instead.

**Success** (the environment's own task): the car reaches the flag (``x >= 0.45``) in the
episode. The learner is ``tk-casadi learn``'s defaults (:func:`cli_learn_options`: one
random and ``--episodes`` controlled episodes, 50 RBFs, 100 IPOPT iterations), without its
wall-clock limit per search so that the machine's load cannot change a result.

    python studies/gymnasium_mountain_car.py --seeds 10
    python studies/gymnasium_mountain_car.py --quick

Seed results go to ``<out>/seed_<k>.json`` with their configuration and are reused by a
rerun with the same one.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")

from models.gymnasium import GymnasiumPlant  # noqa: E402
from studies.gymnasium_pendulum import (  # noqa: E402
    cli_learn_options,
    run_seeds,
    wilson_interval,
)
from tk_casadi.cli.common import limit_blas_threads  # noqa: E402
from tk_casadi.errors import InitialStateWarning  # noqa: E402
from tk_casadi.learner import Learner  # noqa: E402

ENV = "MountainCarContinuous-v0"
GOAL = 0.45
#: everything a user supplies for this environment (GymnasiumPlant's keyword arguments)
PLANT_ARGS = {"dt": 1.0, "action_repeat": 5, "episode_steps": 40, "target": [GOAL, 0.0],
              "reward_weights": [1.0, 0.0], "reward_width": 0.3,
              "make_kwargs": {"goal_velocity": float("inf")},
              "state_names": ["x", "x_dot"], "action_names": ["force"]}


def make_plant(episode_steps: int = 40) -> GymnasiumPlant:
    args = {**PLANT_ARGS, "episode_steps": episode_steps}
    with warnings.catch_warnings():
        # the uniform start is expected (the docstring says so); the warning is for users
        warnings.simplefilter("ignore", InitialStateWarning)
        return GymnasiumPlant(ENV, **args)


def reached(states) -> bool:
    return bool(np.max(np.asarray(states)[:, 0]) >= GOAL)


def run_seed(seed: int, cfg: dict) -> dict:
    plant = make_plant(cfg["episode_steps"])
    opts = cli_learn_options(**cfg["learn"])

    def show(rec) -> None:
        print(f"  seed {seed} episode {rec.episode} ({rec.kind:6s}) reward {rec.reward:6.2f} "
              f"env {rec.plant_log.get('env_return', float('nan')):7.1f} max x "
              f"{rec.states[:, 0].max():5.2f} reached {reached(rec.states)} search "
              f"{rec.search_seconds:5.1f} s ({rec.search_status})", flush=True)

    t0 = time.perf_counter()
    log = Learner(plant, opts, on_episode=show).run(np.random.default_rng(seed))
    return {"seed": seed, "rewards": log.rewards.tolist(),
            "env_returns": [r.plant_log.get("env_return") for r in log.records],
            "reached_per_episode": [reached(r.states) for r in log.records],
            "max_x": [float(r.states[:, 0].max()) for r in log.records],
            "search_status": [r.search_status for r in log.records[1:]],
            "search_cpu_seconds": [r.search_cpu_seconds for r in log.records[1:]],
            "wall_seconds": time.perf_counter() - t0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0 .. N-1")
    ap.add_argument("--episodes", type=int, default=5, help="controlled episodes")
    ap.add_argument("--quick", action="store_true", help="1 seed, 2 episodes, 3 iterations")
    ap.add_argument("--out", default="results/gymnasium_mountain_car")
    args = ap.parse_args(argv)
    if args.seeds < 1 or args.episodes < 1:
        ap.error("--seeds and --episodes must be >= 1")
    limit_blas_threads()
    learn = {"episodes": args.episodes, "max_time": 1e9}
    steps, seeds, out = 40, range(args.seeds), Path(args.out)
    if args.quick:
        learn = {"episodes": 2, "basis": 5, "max_iter": 3, "max_time": 1e9}
        steps, seeds, out = 10, range(1), Path(str(out) + "_quick")
    cfg = {"study": "gymnasium_mountain_car", "env": ENV, "plant_args": PLANT_ARGS,
           "episode_steps": steps, "learn": learn,
           "options": cli_learn_options(**learn).identity()}
    results = run_seeds(out, cfg, seeds, run_seed)
    print("| seed | reward per episode | Gymnasium return per episode | largest x per episode "
          "| reached the flag |")
    print("| --- | --- | --- | --- | --- |")
    for r in results:
        print(f"| {r['seed']} | {', '.join(f'{x:.1f}' for x in r['rewards'])} | "
              f"{', '.join(f'{x:.0f}' for x in r['env_returns'])} | "
              f"{', '.join(f'{x:.2f}' for x in r['max_x'])} | "
              f"{''.join('y' if f else '.' for f in r['reached_per_episode'])} |")
    k = sum(r["reached_per_episode"][-1] for r in results)
    lo, hi = wilson_interval(k, len(results))
    print(f"\nreached the flag in the last episode: {k} of {len(results)} seeds, 95 % Wilson "
          f"interval {lo:.2f}-{hi:.2f}")
    wall = [r["wall_seconds"] for r in results]
    print(f"wall time per seed: median {np.median(wall):.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
