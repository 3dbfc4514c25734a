"""Cart-pole swing-up learned from scratch with the PILCO loop (issue #3 and #9 targets).

The paper's source task: pole 0.5 kg, 0.6 m, cart 0.5 kg, friction 0.1, dt 0.1 s, 4 s
episodes, force ±10 N, on the dm-control (MuJoCo) cart-pole. One random 4 s episode, then
up to four controlled ones (20 s of interaction at most). A seed counts as *learned* in an
episode when the pole tip stays within 0.1 m of the upright target for the whole last
second of it (the cart-pole's ``success_criterion``, which the transfer measures' L uses
too); a seed *succeeds* when it has learned within 20 s of interaction and is still
learned in its last episode.

Each seed's result is written atomically (fsync, then rename) to ``<out>/seed_<k>.json``
with its configuration, the configuration's hash and the package versions
(:mod:`tk_casadi.results`). A rerun reuses a seed file only if it parses, was made by the
same configuration and seed, and holds a complete result; any other file is moved aside
(``seed_<k>.bad-<j>.json``, named in the log) and the seed is run again. So an interrupted
study resumes where it stopped, and a ``--quick`` or otherwise different result is never
reported as the current one.

    python studies/cartpole_swingup.py --seeds 10      # seeds 0-9, full settings
    python studies/cartpole_swingup.py --quick         # CI size: 1 seed, short episodes
    python studies/cartpole_swingup.py --seeds 10 --plot-seed 3   # predicted vs real
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")

import models  # noqa: E402
from tk_casadi.learner import Learner, LearnerOptions, run_episode  # noqa: E402
from tk_casadi.results import config_hash, load_result, write_result  # noqa: E402
from tk_casadi.search import SearchOptions  # noqa: E402
from tk_casadi.transfer.metrics import wilson_interval  # noqa: E402, F401  (re-exported)

INTERACTION_LIMIT = 20.0  # s


def learned(plant, states: np.ndarray) -> bool:
    """The plant's success criterion on an episode's states: for the cart-pole, the tip
    within 0.1 m of the target over the last second (``models.plants.cartpole.SUCCESS``)."""
    return plant.success_criterion.met(plant, states)


def build_options(cfg: dict) -> LearnerOptions:
    """The learner's options from a study configuration (see :func:`config_from_args`)."""
    return LearnerOptions(
        episodes=cfg["episodes"], initial_episodes=cfg["initial_episodes"],
        n_basis=cfg["basis"], horizon=cfg["horizon"], episode_steps=cfg["episode_steps"],
        horizon_schedule=None if not cfg["horizon_schedule"] else tuple(cfg["horizon_schedule"]),
        search=SearchOptions(max_iter=cfg["max_iter"], max_wall_time=cfg["max_time"],
                             restarts=cfg["restarts"], random_starts=cfg["random_starts"],
                             workers=cfg["workers"],
                             random_start_margin=cfg["random_start_margin"],
                             min_improvement=cfg["min_improvement"],
                             stall_iterations=cfg["stall_iterations"],
                             stall_tolerance=cfg["stall_tolerance"],
                             # the absolute rule alone unless the configuration says
                             # otherwise: its files record every search setting, and
                             # those made before the relative rule have no such key
                             stall_relative=cfg.get("stall_relative", 0.0),
                             # no fallback solve unless it says so (the same reason)
                             fallback_below=cfg.get("fallback_below", 0.0),
                             watchdog=cfg["watchdog"],
                             lbfgs_initialization=cfg["lbfgs_initialization"],
                             ipopt_options=dict(cfg["ipopt"])),
        planning_std_scale=cfg.get("planning_std_scale", 1.0))


def run_seed(seed: int, cfg: dict) -> dict:
    """Run one seed of the study; a JSON-friendly result (trajectories included)."""
    plant = models.load("cartpole")
    opts = build_options(cfg)

    hold = plant.success_criterion.hold_states(plant.dt)

    def show(rec) -> None:
        dist = max(plant.distance(x) for x in rec.states[-hold:])
        print(f"  seed {seed} episode {rec.episode} ({rec.kind:6s}) reward {rec.reward:6.2f} "
              f"predicted {rec.predicted_return:6.2f} last-second max tip distance "
              f"{dist:6.3f} m  search {rec.search_seconds:5.1f} s "
              f"(CPU {rec.search_cpu_seconds:5.1f} s, {rec.search_iterations} it, "
              f"{rec.search_evaluations} ev)", flush=True)

    t0 = time.perf_counter()
    log = Learner(plant, opts, on_episode=show).run(np.random.default_rng(seed))
    flags = [learned(plant, r.states) for r in log.records]
    first = next((i for i, f in enumerate(flags) if f), None)
    episode_seconds = plant.dt * log.records[0].actions.shape[0]
    to_learn = None if first is None else round((first + 1) * episode_seconds, 3)
    controlled = [r for r in log.records if r.kind == "policy"]
    return {
        "seed": seed,
        "rewards": log.rewards.tolist(),
        "predicted": [r.predicted_return for r in log.records],
        "learned_per_episode": flags,
        "first_learned_episode": first,
        "interaction_seconds_to_learn": to_learn,
        "learned_last_episode": flags[-1],
        "success": bool(to_learn is not None and to_learn <= INTERACTION_LIMIT + 1e-9
                        and flags[-1]),
        "search_seconds": [r.search_seconds for r in controlled],
        "search_cpu_seconds": [r.search_cpu_seconds for r in controlled],
        "search_iterations": [r.search_iterations for r in controlled],
        "search_evaluations": [r.search_evaluations for r in controlled],
        "search_status": [r.search_status for r in controlled],
        "search_best_start": [r.search_best_start for r in controlled],
        "search_initial_return": [r.search_initial_return for r in controlled],
        "search_start_returns": [r.search_start_returns for r in controlled],
        "fit_seconds": [r.fit_seconds for r in controlled],
        "states": [r.states.tolist() for r in log.records],
        "predicted_means": [r.predicted_means.tolist() for r in controlled],
        "predicted_variances": [r.predicted_variances.tolist() for r in controlled],
        "theta": log.theta.tolist(),
        "wall_seconds": time.perf_counter() - t0,
    }


def catch_rate(result: dict, cfg: dict, trials: int) -> int:
    """From how many of ``trials`` fresh initial states the seed's final policy learns the
    task (the :func:`learned` test on a whole episode): its robustness, of which the
    seed's last episode is one draw. The starts come from their own generator
    (``[seed, 7919]``), not from the learning run's."""
    plant = models.load("cartpole")
    learner = Learner(plant, build_options(cfg))
    act = learner.controller(np.asarray(result["theta"], dtype=float))
    rng = np.random.default_rng([int(result["seed"]), 7919])
    steps = cfg["episode_steps"] or plant.episode_steps
    return sum(learned(plant, run_episode(plant, rng, steps, act)[0]) for _ in range(trials))


def catch_rates(results: list[dict], cfg: dict, trials: int, path: Path) -> dict:
    """``{seed: caught}`` for every result, cached in ``path`` (validated: same seed
    configurations and trials; recomputed otherwise)."""
    want = {"trials": trials,
            "seeds": {str(r["seed"]): config_hash(seed_config(cfg, r["seed"])) for r in results}}

    def check(rec: dict) -> None:
        for k in want["seeds"]:
            if not 0 <= int(rec["caught"][k]) <= trials:
                raise ValueError(f"seed {k}: caught out of range")

    old = load_result(path, want, validate=check)
    if old is not None:
        return {int(k): int(v) for k, v in old["caught"].items()}
    caught = {}
    for r in results:
        caught[int(r["seed"])] = catch_rate(r, cfg, trials)
        print(f"seed {r['seed']}: final policy learns the task from {caught[r['seed']]} of "
              f"{trials} initial states", flush=True)
    write_result(path, {"caught": {str(k): v for k, v in caught.items()}}, want)
    return caught


def seed_config(cfg: dict, seed: int) -> dict:
    """The configuration one seed file is made by."""
    return {"study": "cartpole_swingup", "seed": seed, **cfg}


def check_seed_result(cfg: dict):
    """A validator for :func:`tk_casadi.results.load_result`: the record is complete."""
    n_episodes = cfg["initial_episodes"] + cfg["episodes"]

    def check(record: dict) -> None:
        for key in ("rewards", "learned_per_episode", "predicted", "states"):
            if len(record.get(key) or []) != n_episodes:
                raise ValueError(f"{key} does not hold {n_episodes} episodes")
        for key in ("search_seconds", "search_iterations", "search_evaluations"):
            if len(record.get(key) or []) != cfg["episodes"]:
                raise ValueError(f"{key} does not hold {cfg['episodes']} searches")
        if record.get("success") not in (True, False) or not record.get("theta"):
            raise ValueError("incomplete record")
        if any(r is None or not math.isfinite(r) for r in record["rewards"]):
            raise ValueError("non-finite episode reward")

    return check


def summarise(results: list[dict], caught: dict | None = None, trials: int = 0) -> str:
    """Target 1's per-seed table with the Wilson interval, and target 2's search times;
    with ``caught`` (:func:`catch_rates`), each final policy's catch rate too."""
    extra = " final policy learns from |" if caught else ""
    lines = ["| seed | reward per episode | learned at episode | still learned at the end | "
             "interaction to learn | policy search per episode | IPOPT iterations | "
             "objective evaluations |" + extra,
             "| --- | --- | --- | --- | --- | --- | --- | --- |" + (" --- |" if caught else "")]
    for r in results:
        ep = r["first_learned_episode"]
        t = r["search_seconds"]
        lines.append(
            f"| {r['seed']} | {', '.join(f'{x:.1f}' for x in r['rewards'])} | "
            f"{'-' if ep is None else ep} | {'yes' if r['learned_last_episode'] else 'no'} | "
            f"{'-' if ep is None else str(r['interaction_seconds_to_learn']) + ' s'} | "
            f"{min(t):.1f}-{max(t):.1f} s | "
            f"{', '.join(str(i) for i in r['search_iterations'])} | "
            f"{', '.join(str(i) for i in r['search_evaluations'])} |"
            + (f" {caught[r['seed']]} of {trials} starts |" if caught else ""))
    k, n = sum(r["success"] for r in results), len(results)
    lo, hi = wilson_interval(k, n)
    lost = [r["seed"] for r in results
            if r["first_learned_episode"] is not None and not r["learned_last_episode"]]
    dropped = [f"{r['seed']} (episode {e})" for r in results
               if r["first_learned_episode"] is not None
               for e in range(r["first_learned_episode"] + 1, len(r["learned_per_episode"]))
               if not r["learned_per_episode"][e]]
    times = np.concatenate([r["search_seconds"] for r in results])
    cpu = np.concatenate([r.get("search_cpu_seconds", [np.nan]) for r in results])
    iters = np.concatenate([r["search_iterations"] for r in results])
    evals = np.concatenate([r["search_evaluations"] for r in results])
    lines += [
        "",
        f"success (learned within {INTERACTION_LIMIT:g} s of interaction and still learned in "
        f"the last episode): {k} of {n} seeds, rate {k / n:.2f}, 95 % Wilson interval "
        f"{lo:.2f}-{hi:.2f}",
        f"seeds that learned and then lost the task at the end: {lost if lost else 'none'}; "
        f"episodes without the task after it was first learned: "
        f"{', '.join(dropped) if dropped else 'none'}",
        f"policy search per episode over {times.size} searches: median {np.median(times):.1f} s "
        f"(range {times.min():.1f}-{times.max():.1f} s); CPU on the critical path median "
        f"{np.median(cpu):.1f} s (range {cpu.min():.1f}-{cpu.max():.1f} s); IPOPT iterations "
        f"median {np.median(iters):.0f} (range {iters.min()}-{iters.max()}); objective evaluations "
        f"median {np.median(evals):.0f} (range {evals.min()}-{evals.max()})",
    ]
    if caught:
        rates = np.array([caught[r["seed"]] / trials for r in results])
        lo, hi = wilson_interval(int(sum(caught[r["seed"]] for r in results)), trials * n)
        lines.append(
            f"final policies, each run from {trials} fresh initial states: mean catch rate "
            f"{rates.mean():.2f} (seeds {rates.min():.2f}-{rates.max():.2f}; pooled 95 % "
            f"Wilson interval {lo:.2f}-{hi:.2f}, treating the {trials * n} episodes as one "
            f"binomial sample); the chance that all {n} last episodes succeed given these "
            f"policies is {np.prod(rates):.2f}")
    return "\n".join(lines)


def plot_seed(result: dict, path: Path) -> None:
    """Predicted (mean ± 2 sd) against real cart position and pole angle per episode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    means = [np.array(m) for m in result["predicted_means"]]
    variances = [np.array(v) for v in result["predicted_variances"]]
    states = [np.array(s) for s in result["states"]][-len(means):]
    dt = 0.1
    fig, axes = plt.subplots(2, len(means), figsize=(3 * len(means), 5), squeeze=False,
                             sharey="row")
    for j, (m, v, x) in enumerate(zip(means, variances, states, strict=True)):
        t_pred = dt * np.arange(1, len(m) + 1)
        t_real = dt * np.arange(len(x))
        for row, (dim, name) in enumerate([(2, "pole angle (rad)"), (0, "cart position (m)")]):
            ax = axes[row, j]
            sd = np.sqrt(np.maximum(v[:, dim], 0))
            ax.fill_between(t_pred, m[:, dim] - 2 * sd, m[:, dim] + 2 * sd, alpha=0.3,
                            label="predicted ± 2 sd")
            ax.plot(t_pred, m[:, dim], label="predicted mean")
            ax.plot(t_real, x[:, dim], "k.", ms=3, label="real")
            if row == 0:
                ax.axhline(np.pi, color="grey", lw=0.5)
                ax.set_title(f"episode {j + len(result['rewards']) - len(means)}: "
                             f"{result['rewards'][j - len(means)]:.1f} "
                             f"(pred. {result['predicted'][j - len(means)]:.1f})", fontsize=9)
            if j == 0:
                ax.set_ylabel(name)
            if row == 1:
                ax.set_xlabel("time (s)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"seed {result['seed']}: model prediction of the policy run vs the plant")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _int_list(text: str) -> list[int]:
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise SystemExit(f"expected comma-separated integers, got {text!r}") from None


def config_from_args(args: argparse.Namespace) -> dict:
    """Everything that determines a seed's result (stored in every seed file)."""
    ipopt = {}
    for item in args.ipopt:
        key, _, value = item.partition("=")
        if not key or not value:
            raise SystemExit(f"--ipopt needs KEY=VALUE, got {item!r}")
        try:
            ipopt[key] = int(value)
        except ValueError:
            try:
                ipopt[key] = float(value)
            except ValueError:
                ipopt[key] = value
    return {"episodes": args.episodes, "initial_episodes": args.initial_episodes,
            "basis": args.basis, "horizon": args.horizon, "episode_steps": args.episode_steps,
            "horizon_schedule": _int_list(args.horizon_schedule),
            "max_iter": args.max_iter, "max_time": args.max_time, "restarts": args.restarts,
            "random_starts": args.random_starts, "workers": args.workers,
            "random_start_margin": args.random_start_margin,
            "min_improvement": args.min_improvement,
            "stall_iterations": args.stall_iterations, "stall_tolerance": args.stall_tolerance,
            "watchdog": args.watchdog, "lbfgs_initialization": args.lbfgs_init, "ipopt": ipopt,
            # only when used, so that seed files written before the option stay valid
            **({} if args.planning_std_scale == 1.0
               else {"planning_std_scale": args.planning_std_scale})}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The study's command line, with ``--quick``'s sizes applied."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10,
                    help="how many seeds: FIRST_SEED .. FIRST_SEED + SEEDS - 1")
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--episodes", type=int, default=4, help="controlled episodes")
    ap.add_argument("--initial-episodes", type=int, default=1, help="random-action episodes")
    ap.add_argument("--basis", type=int, default=50)
    ap.add_argument("--horizon", type=int, default=None, help="planning steps (default 40)")
    ap.add_argument("--episode-steps", type=int, default=None)
    ap.add_argument("--horizon-schedule", default="",
                    help="planning horizon per controlled episode, e.g. 25,30,35,40")
    ap.add_argument("--max-iter", type=int, default=150)
    ap.add_argument("--max-time", type=float, default=120.0)
    ap.add_argument("--restarts", type=int, default=0,
                    help="extra IPOPT solves per episode from a perturbed best policy")
    ap.add_argument("--random-starts", type=int, default=1,
                    help="extra IPOPT solves per episode from fresh random policies")
    ap.add_argument("--workers", type=int, default=2,
                    help="processes for the warm start and random starts")
    ap.add_argument("--random-start-margin", type=float, default=0.0,
                    help="relative margin by which a random start must beat the warm start")
    ap.add_argument("--min-improvement", type=float, default=0.05,
                    help="keep the last policy unless the predicted gain exceeds this fraction")
    ap.add_argument("--stall-iterations", type=int, default=25)
    ap.add_argument("--stall-tolerance", type=float, default=1e-2)
    ap.add_argument("--watchdog", action="store_true", help="keep IPOPT's watchdog")
    ap.add_argument("--lbfgs-init", default="scalar2",
                    help="IPOPT limited_memory_initialization (scalar1, scalar2, ...)")
    ap.add_argument("--ipopt", action="append", default=[], metavar="KEY=VALUE",
                    help="extra IPOPT option (repeatable)")
    ap.add_argument("--planning-std-scale", type=float, default=1.5,
                    help="plan from the initial-state distribution with its std scaled by "
                         "this (1: PILCO's own; 1.5, the default, made the final policies "
                         "catch the pole from 99 %% instead of 93 %% of the initial states)")
    ap.add_argument("--catch-trials", type=int, default=0,
                    help="also run each seed's final policy from this many fresh initial "
                         "states and report how often it learns the task")
    ap.add_argument("--out", default="results/cartpole_swingup")
    ap.add_argument("--plot-seed", type=int, default=None,
                    help="also plot that seed's predicted vs real trajectories")
    ap.add_argument("--quick", action="store_true", help="CI size (no success claim)")
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.episodes, args.basis, args.max_iter = 1, 1, 5, 5
        args.horizon = args.episode_steps = 10
        args.out = args.out + "_quick"
    if args.catch_trials < 0:
        ap.error(f"--catch-trials must be >= 0, got {args.catch_trials}")
    return args


def main(argv: list[str] | None = None) -> int:
    from tk_casadi.cli.common import limit_blas_threads

    limit_blas_threads()   # one BLAS thread unless OMP/OPENBLAS/MKL_NUM_THREADS say otherwise
    args = parse_args(argv)
    cfg = config_from_args(args)
    build_options(cfg)  # bad settings fail here, before any seed runs
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        path = out / f"seed_{seed}.json"
        old = load_result(path, seed_config(cfg, seed), validate=check_seed_result(cfg))
        if old is not None:
            print(f"seed {seed}: done earlier ({path})")
            results.append(old)
            continue
        res = run_seed(seed, cfg)
        write_result(path, res, seed_config(cfg, seed))
        results.append(res)
    caught = None
    if args.catch_trials:
        caught = catch_rates(results, cfg, args.catch_trials, out / "catch_rates.json")
    print()
    print(summarise(results, caught, args.catch_trials))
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
        ax.legend(fontsize=7, ncol=2)
        fig.tight_layout()
        fig.savefig(out / "curves.png", dpi=120)
        print(f"wrote {out / 'curves.png'}")
        if args.plot_seed is not None:
            match = [r for r in results if r["seed"] == args.plot_seed]
            if not match:
                print(f"--plot-seed {args.plot_seed}: no such seed in this run", file=sys.stderr)
                return 2
            plot_seed(match[0], out / f"seed_{args.plot_seed}_trajectories.png")
            print(f"wrote {out / f'seed_{args.plot_seed}_trajectories.png'}")
    except ImportError:
        print("matplotlib missing: no plot", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
