"""Cart-pole swing-up learned from scratch with the PILCO loop (issue #3 target).

The paper's source task: pole 0.5 kg, 0.6 m, cart 0.5 kg, friction 0.1, dt 0.1 s, 4 s
episodes, force ±10 N, on the dm-control (MuJoCo) cart-pole. One random 4 s episode, then
up to four controlled ones (20 s of interaction at most). A seed counts as *learned* when
the pole tip stays within 0.1 m of the upright target for the whole last second of an
episode.

Each seed's result is written atomically to ``<out>/seed_<k>.json``; finished seeds are
skipped, so an interrupted study resumes where it stopped.

    python studies/cartpole_swingup.py                 # 5 seeds, full settings
    python studies/cartpole_swingup.py --quick         # CI size: 1 seed, short episodes
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")

import models  # noqa: E402
from tk_casadi.learner import Learner, LearnerOptions  # noqa: E402
from tk_casadi.search import SearchOptions  # noqa: E402

TIP_TOLERANCE = 0.1  # m
HOLD_STEPS = 10      # the last second at dt = 0.1 s


def learned(plant, states: np.ndarray) -> bool:
    """Tip within ``TIP_TOLERANCE`` of the target over the last ``HOLD_STEPS`` states."""
    return bool(max(plant.distance(x) for x in states[-HOLD_STEPS:]) < TIP_TOLERANCE)


def run_seed(seed: int, episodes: int, basis: int, max_iter: int, max_time: float,
             horizon: int | None, episode_steps: int | None, restarts: int = 0) -> dict:
    plant = models.load("cartpole")
    opts = LearnerOptions(episodes=episodes, n_basis=basis, horizon=horizon,
                          episode_steps=episode_steps,
                          search=SearchOptions(max_iter=max_iter, max_wall_time=max_time,
                                               restarts=restarts))

    def show(rec) -> None:
        dist = max(plant.distance(x) for x in rec.states[-HOLD_STEPS:])
        print(f"  seed {seed} episode {rec.episode} ({rec.kind:6s}) reward {rec.reward:6.2f} "
              f"predicted {rec.predicted_return:6.2f} last-second max tip distance "
              f"{dist:6.3f} m  search {rec.search_seconds:5.1f} s", flush=True)

    t0 = time.perf_counter()
    log = Learner(plant, opts, on_episode=show).run(np.random.default_rng(seed))
    flags = [learned(plant, r.states) for r in log.records]
    first = next((i for i, f in enumerate(flags) if f), None)
    return {
        "seed": seed,
        "rewards": log.rewards.tolist(),
        "predicted": [r.predicted_return for r in log.records],
        "learned_per_episode": flags,
        "first_learned_episode": first,
        "interaction_seconds_to_learn": None if first is None
        else round((first + 1) * plant.dt * log.records[0].actions.shape[0], 3),
        "search_seconds": [r.search_seconds for r in log.records],
        "search_status": [r.search_status for r in log.records],
        "wall_seconds": time.perf_counter() - t0,
    }


def _write_atomic(path: Path, payload: dict) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        json.dump(payload, fh, indent=2)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=4, help="controlled episodes")
    ap.add_argument("--basis", type=int, default=50)
    ap.add_argument("--max-iter", type=int, default=100)
    ap.add_argument("--max-time", type=float, default=120.0)
    ap.add_argument("--restarts", type=int, default=0,
                    help="extra IPOPT solves per episode from a perturbed best policy")
    ap.add_argument("--out", default="results/cartpole_swingup")
    ap.add_argument("--quick", action="store_true", help="CI size (no success claim)")
    args = ap.parse_args(argv)
    horizon = steps = None
    if args.quick:
        args.seeds, args.episodes, args.basis, args.max_iter = 1, 1, 5, 5
        horizon = steps = 10
        args.out = args.out + "_quick"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for seed in range(args.seeds):
        path = out / f"seed_{seed}.json"
        if path.exists():
            print(f"seed {seed}: done earlier ({path})")
            results.append(json.loads(path.read_text()))
            continue
        res = run_seed(seed, args.episodes, args.basis, args.max_iter, args.max_time,
                       horizon, steps, args.restarts)
        _write_atomic(path, res)
        results.append(res)
    print("\n| seed | rewards per episode | learned at episode | interaction to learn |")
    print("| --- | --- | --- | --- |")
    for r in results:
        ep = r["first_learned_episode"]
        print(f"| {r['seed']} | {', '.join(f'{x:.1f}' for x in r['rewards'])} | "
              f"{'-' if ep is None else ep} | "
              f"{'-' if ep is None else str(r['interaction_seconds_to_learn']) + ' s'} |")
    n_learned = sum(r["first_learned_episode"] is not None for r in results)
    print(f"\nlearned in {n_learned} of {len(results)} seeds "
          f"(target: at least 4 of 5 within 20 s of interaction)")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import matplotlib.ticker

        fig, ax = plt.subplots(figsize=(5.5, 3.5))
        for r in results:
            ax.plot(r["rewards"], "o-", label=f"seed {r['seed']}")
        ax.xaxis.set_major_locator(matplotlib.ticker.MaxNLocator(integer=True))
        ax.set_xlabel("episode (0 = random actions)")
        ax.set_ylabel("episode reward (max 40)")
        ax.set_title("PILCO cart-pole swing-up from scratch")
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "curves.png", dpi=120)
        print(f"wrote {out / 'curves.png'}")
    except ImportError:
        print("matplotlib missing: no plot", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
