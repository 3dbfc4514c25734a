"""Cart-pole swing-up on a finite track: PILCO with and without chance constraints.

The swing-up study's task and learner settings (``studies/cartpole_swingup.py``: one
random 4 s episode, 50 RBFs, horizon 40, the issue 9 search with one random start), except
that there are six controlled episodes instead of four and that the search plans from the
plant's own initial distribution (the swing-up study widens it by 1.5), on the dm-control
cart-pole with its rail put back at ``|x| <= --track-limit`` (MuJoCo enforces it; each step
in which the cart reaches it is a ``"track_limit"`` event of the episode). Two arms, each
at every seed:

``unconstrained``
    the learner as in the swing-up study: it does not know about the rail;
``constrained``
    every policy search keeps the chance constraint ``|x_t| <= L`` with probability
    ``>= 1 - risk`` at every predicted step (``tk_casadi.constraints.StateBound``, the
    plant's own limit: ``bounds_from_plant``), with the risk of ``--risk-schedule`` per
    controlled episode: by default 1 for the first three (a margin of zero: the predicted
    mean must stay on the track), then ``--risk`` = 0.05. With 0.05 from the start (seeds
    0-2) and with 0.5, 0.5, 0.2 (seeds 0, 1, 5) the first searches found mostly policies
    that keep the cart still, predicted returns 0.00-0.2, and learned little.

Each arm's final policy is then run from ``--eval-trials`` fresh initial states (a
generator of their own, ``[seed, 7919]``, the swing-up study's catch-rate starts): an
evaluation episode *violates* when the cart reaches the rail, and *succeeds* when the pole
tip stays within 0.1 m of the target for the whole last second.

Each (arm, seed) result is written atomically to ``<out>/<arm>_seed_<k>.json`` with its
configuration (:mod:`tk_casadi.results`); a rerun reuses a valid file and redoes anything
else, so an interrupted study resumes. ``--workers`` does not change results and is not
part of the configuration.

    python -m studies.constrained_swingup --seeds 10            # the measurement
    python -m studies.constrained_swingup --quick               # CI size
"""

from __future__ import annotations

import argparse
import math
import os
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MUJOCO_GL", "disable")

import models  # noqa: E402
from studies.cartpole_swingup import (  # noqa: E402
    build_options,
    learned,
    wilson_interval,
)
from tk_casadi.cli.common import parse_risk_schedule  # noqa: E402
from tk_casadi.constraints import bounds_from_plant  # noqa: E402
from tk_casadi.errors import OptionError  # noqa: E402
from tk_casadi.learner import Learner, run_episode  # noqa: E402
from tk_casadi.results import load_result, read_json, write_result  # noqa: E402
from tk_casadi.search import (  # noqa: E402
    INFEASIBLE_STARTS,
    PHASE_ONE_MAX_ITER,
    PHASE_ONE_MAX_WALL_TIME,
)

ARMS = ("unconstrained", "constrained")
EVAL_SEED = 7919


def make_plant(cfg: dict):
    """The cart-pole with its rail at ``cfg["track_limit"]``."""
    return models.load("cartpole", track_limit=cfg["track_limit"])


def learner_options(cfg: dict, arm: str, plant):
    """The swing-up study's options, with the plant's track limit as a chance constraint
    for the constrained arm."""
    opts = build_options(cfg)
    if arm == "constrained":
        import dataclasses

        bounds = bounds_from_plant(plant, risk=cfg["risk"], kappa=cfg["kappa"],
                                   smoothing=cfg["smoothing"])
        schedule = tuple(cfg["risk_schedule"]) or None
        opts = dataclasses.replace(
            opts, constraints=bounds, constraint_risk_schedule=schedule,
            search=dataclasses.replace(opts.search, infeasible_start=cfg["infeasible_start"]))
    return opts


def evaluate(cfg: dict, plant, learner: Learner, theta: np.ndarray, seed: int) -> dict:
    """The final policy from ``cfg["eval_trials"]`` fresh initial states: per episode
    whether the cart reached the rail, whether the task was learned, the reward and the
    largest ``|x|``."""
    act = learner.controller(theta)
    rng = np.random.default_rng([seed, EVAL_SEED])
    steps = cfg["episode_steps"] or plant.episode_steps
    out = {"violated": [], "learned": [], "reward": [], "max_abs_x": [], "rail_steps": []}
    for _ in range(cfg["eval_trials"]):
        X, _, R = run_episode(plant, rng, steps, act)
        rail = [e for e in plant.events if e.kind == "track_limit"]
        out["violated"].append(bool(rail))
        out["rail_steps"].append(len(rail))
        out["learned"].append(learned(plant, X))
        out["reward"].append(float(R.sum()))
        out["max_abs_x"].append(float(np.abs(X[:, 0]).max()))
    return out


def run_arm(arm: str, seed: int, cfg: dict, workers: int = 1) -> dict:
    """Learn with one arm at one seed and evaluate the final policy."""
    plant = make_plant(cfg)
    opts = learner_options(cfg, arm, plant)
    if workers != opts.search.workers:
        import dataclasses

        opts = dataclasses.replace(opts, search=dataclasses.replace(opts.search,
                                                                     workers=workers))

    def show(rec) -> None:
        held = plant.success_criterion.hold_states(plant.dt)   # the last second's states
        dist = max(plant.distance(x) for x in rec.states[-held:])
        print(f"  {arm} seed {seed} episode {rec.episode} ({rec.kind:6s}) reward "
              f"{rec.reward:6.2f} predicted {rec.predicted_return:6.2f} tip {dist:6.3f} m "
              f"rail steps {len(rec.events):2d} max|x| {np.abs(rec.states[:, 0]).max():5.2f} "
              f"search {rec.search_seconds:5.1f} s (CPU {rec.search_cpu_seconds:5.1f} s) "
              f"feasible {rec.search_feasible}", flush=True)

    t0 = time.perf_counter()
    learner = Learner(plant, opts, on_episode=show)
    log = learner.run(np.random.default_rng(seed))
    controlled = [r for r in log.records if r.kind == "policy"]
    return {
        "arm": arm, "seed": seed,
        "rewards": log.rewards.tolist(),
        "learned_per_episode": [learned(plant, r.states) for r in log.records],
        "rail_steps_per_episode": [len(r.events) for r in log.records],
        "max_abs_x_per_episode": [float(np.abs(r.states[:, 0]).max()) for r in log.records],
        "search_seconds": [r.search_seconds for r in controlled],
        "search_cpu_seconds": [r.search_cpu_seconds for r in controlled],
        "search_iterations": [r.search_iterations for r in controlled],
        "search_evaluations": [r.search_evaluations for r in controlled],
        "search_status": [r.search_status for r in controlled],
        "search_feasible": [r.search_feasible for r in controlled],
        "search_constraint_violation": [r.search_constraint_violation for r in controlled],
        "fit_seconds": [r.fit_seconds for r in controlled],
        "theta": log.theta.tolist(),
        "evaluation": evaluate(cfg, plant, learner, log.theta, seed),
        "wall_seconds": time.perf_counter() - t0,
    }


#: settings only the constrained arm uses (left out of the unconstrained arm's configuration)
CONSTRAINT_SETTINGS = ("risk", "kappa", "smoothing", "risk_schedule", "infeasible_start",
                       "phase_one_budget")


def run_config(cfg: dict, arm: str, seed: int) -> dict:
    """The configuration one result file is made by."""
    own = {k: v for k, v in cfg.items()
           if arm == "constrained" or k not in CONSTRAINT_SETTINGS}
    return {"study": "constrained_swingup", "arm": arm, "seed": seed, **own}


def check_result(cfg: dict):
    """A validator for :func:`tk_casadi.results.load_result`: the record is complete."""
    n_episodes = cfg["initial_episodes"] + cfg["episodes"]

    def check(record: dict) -> None:
        for key in ("rewards", "learned_per_episode", "rail_steps_per_episode"):
            if len(record.get(key) or []) != n_episodes:
                raise ValueError(f"{key} does not hold {n_episodes} episodes")
        for key in ("search_seconds", "search_cpu_seconds", "search_feasible"):
            if len(record.get(key) or []) != cfg["episodes"]:
                raise ValueError(f"{key} does not hold {cfg['episodes']} searches")
        ev = record.get("evaluation") or {}
        for key in ("violated", "learned", "reward", "max_abs_x"):
            if len(ev.get(key) or []) != cfg["eval_trials"]:
                raise ValueError(f"evaluation {key} does not hold {cfg['eval_trials']} episodes")
        if not record.get("theta"):
            raise ValueError("incomplete record")

    return check


def _t_interval(values: np.ndarray) -> tuple[float, float, float]:
    """Mean and 95 % Student-t interval over seeds (NaN half-width for one value)."""
    from scipy import stats

    v = np.asarray(values, dtype=float)
    if v.size < 2:
        return float(v.mean()), float("nan"), float("nan")
    half = stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size)
    return float(v.mean()), float(v.mean() - half), float(v.mean() + half)


def _newcombe(k1: int, n1: int, k2: int, n2: int) -> tuple[float, float, float]:
    """Difference of two proportions ``k1/n1 - k2/n2`` with Newcombe's hybrid score interval
    (from the two Wilson intervals)."""
    p1, p2 = k1 / n1, k2 / n2
    l1, u1 = wilson_interval(k1, n1)
    l2, u2 = wilson_interval(k2, n2)
    d = p1 - p2
    return d, d - math.sqrt((p1 - l1) ** 2 + (u2 - p2) ** 2), \
        d + math.sqrt((u1 - p1) ** 2 + (p2 - l2) ** 2)


def _paired_rates(mine: dict[int, dict], other: dict[int, dict], key: str):
    """The seeds both ``{seed: record}`` maps hold and, on them, each side's rate of
    evaluation ``key`` (the fraction of evaluation episodes where it holds)."""
    seeds = sorted(set(mine) & set(other))
    def rates(by_seed):
        return np.array([np.mean(by_seed[s]["evaluation"][key]) for s in seeds], dtype=float)
    return seeds, rates(mine), rates(other)


def _by_seed(results: dict[str, list[dict]], arm: str) -> dict[int, dict]:
    return {r["seed"]: r for r in results.get(arm, [])}


def _seed_paired(results: dict[str, list[dict]], key: str) -> tuple[float, float, float, int]:
    """Constrained minus unconstrained rate of evaluation ``key`` per seed, over the seeds
    both arms hold: mean, 95 % t-interval (NaN for one seed) and the number of seeds."""
    seeds, con, unc = _paired_rates(_by_seed(results, "constrained"),
                                    _by_seed(results, "unconstrained"), key)
    if not seeds:
        return float("nan"), float("nan"), float("nan"), 0
    return (*_t_interval(con - unc), len(seeds))


def summarise(results: dict[str, list[dict]], cfg: dict) -> str:
    """Per-seed table and the pooled rates, rewards and search times of both arms."""
    n_trials = cfg["eval_trials"]
    lines = ["| arm | seed | episode rewards | rail steps per episode | final policy: "
             "violates | final policy: swings up | final policy: mean reward | "
             "search CPU per episode |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for arm in ARMS:
        for r in results.get(arm, []):
            ev = r["evaluation"]
            lines.append(
                f"| {arm} | {r['seed']} | {', '.join(f'{x:.1f}' for x in r['rewards'])} | "
                f"{', '.join(str(x) for x in r['rail_steps_per_episode'])} | "
                f"{sum(ev['violated'])} of {n_trials} | {sum(ev['learned'])} of {n_trials} | "
                f"{np.mean(ev['reward']):.1f} | "
                f"{', '.join(f'{x:.1f}' for x in r['search_cpu_seconds'])} s |")
    lines.append("")
    pooled = {}
    for arm in ARMS:
        rs = results.get(arm, [])
        if not rs:
            continue
        viol = sum(sum(r["evaluation"]["violated"]) for r in rs)
        succ = sum(sum(r["evaluation"]["learned"]) for r in rs)
        n = n_trials * len(rs)
        pooled[arm] = (viol, succ, n)
        vl, vh = wilson_interval(viol, n)
        sl, sh = wilson_interval(succ, n)
        rew = _t_interval([np.mean(r["evaluation"]["reward"]) for r in rs])
        vseed = _t_interval([np.mean(r["evaluation"]["violated"]) for r in rs])
        cpu = np.concatenate([r["search_cpu_seconds"] for r in rs])
        wall = np.concatenate([r["search_seconds"] for r in rs])
        infeasible = sum(not f for r in rs for f in r["search_feasible"])
        lines += [
            f"{arm}, {len(rs)} seeds x {n_trials} evaluation episodes:",
            f"  violates the track limit in {viol} of {n} ({viol / n:.1%}, 95 % Wilson "
            f"{vl:.1%}-{vh:.1%}; per-seed mean {vseed[0]:.1%}, t-interval over seeds "
            f"{vseed[1]:.1%}-{vseed[2]:.1%})",
            f"  swings up in {succ} of {n} ({succ / n:.1%}, 95 % Wilson {sl:.1%}-{sh:.1%})",
            f"  mean reward per episode {rew[0]:.2f} (95 % t-interval over seeds "
            f"{rew[1]:.2f}-{rew[2]:.2f})",
            f"  policy search CPU per episode: mean {cpu.mean():.1f} s, median "
            f"{np.median(cpu):.1f} s (wall median {np.median(wall):.1f} s) over {cpu.size} "
            f"searches; {infeasible} searches ended infeasible",
        ]
    if len(pooled) == 2:
        (vu, su, nu), (vc, sc, nc) = pooled["unconstrained"], pooled["constrained"]
        d, lo, hi = _newcombe(sc, nc, su, nu)
        dv, lov, hiv = _newcombe(vc, nc, vu, nu)
        cu = np.concatenate([r["search_cpu_seconds"] for r in results["unconstrained"]])
        cc = np.concatenate([r["search_cpu_seconds"] for r in results["constrained"]])
        rng = np.random.default_rng(0)
        boots = [rng.choice(cc, cc.size).mean() / rng.choice(cu, cu.size).mean()
                 for _ in range(2000)]
        paired = _seed_paired(results, "learned")
        lines += [
            f"track violations, constrained minus unconstrained: {dv:+.1%} (Newcombe 95 % "
            f"{lov:+.1%} to {hiv:+.1%})",
            f"swing-up success, constrained minus unconstrained: {d:+.1%} (Newcombe 95 % "
            f"{lo:+.1%} to {hi:+.1%}; pooled episodes, so the interval ignores the "
            f"clustering by seed)",
            f"swing-up success paired by seed ({paired[3]} seeds in both arms): mean "
            f"difference {paired[0]:+.1%} (95 % t-interval over seeds {paired[1]:+.1%} to "
            f"{paired[2]:+.1%}; the seed is the unit, its 50 evaluations share one policy)",
            f"search CPU, constrained / unconstrained: {cc.mean() / cu.mean():.2f} (ratio of "
            f"means; bootstrap 95 % {np.quantile(boots, 0.025):.2f}-"
            f"{np.quantile(boots, 0.975):.2f}); ratio of medians "
            f"{np.median(cc) / np.median(cu):.2f}",
        ]
    return "\n".join(lines)


def load_other_rule(folder: Path, cfg: dict, seeds) -> tuple[dict[int, dict], str]:
    """The constrained arm's files of ``folder`` for ``seeds``, made by the same study
    settings as ``cfg`` except the constraint's own (:data:`CONSTRAINT_SETTINGS`, read from
    each file; one the file does not record was added to the study after it was made):
    ``{seed: record}`` and a line saying which constraint settings differ.
    Each file is validated as the study's own are (configuration hash, completeness) and
    left in place if rejected."""
    found, differ = {}, set()
    for seed in seeds:
        path = Path(folder) / f"constrained_seed_{seed}.json"
        if not path.is_file():
            continue
        try:
            theirs = read_json(path).get("config", {})
        except (OSError, ValueError):
            theirs = {}
        # a constraint setting the file does not record was made before it existed
        other = {k: v for k, v in cfg.items() if k not in CONSTRAINT_SETTINGS or k in theirs}
        other.update({k: theirs[k] for k in CONSTRAINT_SETTINGS if k in theirs})
        rec = load_result(path, run_config(other, "constrained", seed),
                          validate=check_result(other), move_bad=False)
        if rec is not None:
            found[seed] = rec
            differ |= {f"{k} {cfg[k]!r} here, " + (f"{other[k]!r} there" if k in other
                                                   else "not recorded there")
                       for k in CONSTRAINT_SETTINGS if k in cfg and other.get(k) != cfg[k]}
    return found, "; ".join(sorted(differ)) or "none"


def compare_rules(results: dict[str, list[dict]], other: dict[int, dict], folder,
                  differ: str) -> str:
    """This study's constrained arm against another rule's (``other``, by seed): per seed
    the swing-ups and rail contacts of both, and the mean difference (this − other) of the
    per-seed rates with a Student-t interval and a percentile bootstrap over seeds."""
    mine = _by_seed(results, "constrained")
    seeds = sorted(set(mine) & set(other))
    lines = [f"constrained arm against {folder}'s (constraint settings that differ: "
             f"{differ}), {len(seeds)} seeds in both:"]
    if not seeds:
        return "\n".join(lines + ["  no seed in both"])
    rng = np.random.default_rng(0)
    for key, what in (("learned", "swing-ups"), ("violated", "rail contacts")):
        _, a, b = _paired_rates(mine, other, key)
        d = a - b
        mean, lo, hi = _t_interval(d)
        boot = rng.choice(d, (10_000, d.size)).mean(axis=1)
        n = len(mine[seeds[0]]["evaluation"][key])
        per = ", ".join(f"{s}: {round(x * n)}/{round(y * n)}" for s, x, y in zip(seeds, a, b,
                                                                               strict=True))
        lines += [f"  {what} of {n} per seed, here/there: {per}",
                  f"  {what}, here minus there, paired by seed: {mean:+.1%} (95 % t-interval "
                  f"{lo:+.1%} to {hi:+.1%}; bootstrap over seeds "
                  f"{np.quantile(boot, 0.025):+.1%} to {np.quantile(boot, 0.975):+.1%})"]
    return "\n".join(lines)


def config_from_args(args: argparse.Namespace) -> dict:
    """Everything that determines a result (stored in every result file)."""
    return {"episodes": args.episodes, "initial_episodes": 1, "basis": args.basis,
            "horizon": args.horizon, "episode_steps": args.episode_steps,
            "horizon_schedule": [], "max_iter": args.max_iter, "max_time": args.max_time,
            "restarts": 0, "random_starts": args.random_starts, "workers": 1,
            "random_start_margin": 0.0, "min_improvement": 0.05, "stall_iterations": 25,
            "stall_tolerance": 1e-2, "watchdog": False, "lbfgs_initialization": "scalar2",
            "ipopt": {}, "planning_std_scale": args.planning_std_scale,
            "track_limit": args.track_limit, "risk": args.risk, "kappa": args.kappa,
            "smoothing": args.smoothing, "eval_trials": args.eval_trials,
            "risk_schedule": _risks(args.risk_schedule, args.risk),
            "infeasible_start": args.infeasible_start,
            # the search's phase-one limits (constants of tk_casadi.search; files made
            # before they existed are not reused)
            "phase_one_budget": [PHASE_ONE_MAX_ITER, PHASE_ONE_MAX_WALL_TIME]}


def _risks(text: str, final: float) -> list[float]:
    """``--risk-schedule`` as a list of risks ending with ``final`` (empty: none)."""
    try:
        return list(parse_risk_schedule(text, final))
    except OptionError as exc:
        raise SystemExit(str(exc)) from None


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The study's command line, with ``--quick``'s sizes applied."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--arms", default=",".join(ARMS),
                    help="comma-separated subset of " + ", ".join(ARMS))
    ap.add_argument("--track-limit", type=float, default=0.5, help="rail half-length L (m)")
    ap.add_argument("--risk", type=float, default=0.05,
                    help="allowed probability of leaving the track at one predicted step")
    ap.add_argument("--risk-schedule", default="1,1,1",
                    help="risks of the first controlled episodes, before --risk holds "
                         "(empty: --risk from the start)")
    ap.add_argument("--kappa", default="gaussian", choices=("gaussian", "cantelli"))
    ap.add_argument("--infeasible-start", default="both",
                    choices=INFEASIBLE_STARTS,
                    help="a search from a start that breaks the constraint: IPOPT from it "
                         "and from a phase one's point, the better kept (default), or one "
                         "of the single rules (SearchOptions.infeasible_start)")
    ap.add_argument("--smoothing", type=float, default=0.25,
                    help="width of the constraint's smooth maximum, in standard deviations")
    ap.add_argument("--episodes", type=int, default=6,
                    help="controlled episodes (the swing-up study has 4; on the 0.5 m track "
                         "neither arm had learned after 4 at seeds 0-2)")
    ap.add_argument("--basis", type=int, default=50)
    ap.add_argument("--horizon", type=int, default=None)
    ap.add_argument("--episode-steps", type=int, default=None)
    ap.add_argument("--max-iter", type=int, default=150)
    ap.add_argument("--max-time", type=float, default=3000.0,
                    help="wall-clock seconds per IPOPT solve: large, so that the results do "
                         "not depend on the machine's load")
    ap.add_argument("--random-starts", type=int, default=1)
    ap.add_argument("--planning-std-scale", type=float, default=1.0,
                    help="plan from the initial distribution with its std scaled by this (1, "
                         "PILCO's: the swing-up study's 1.5 and the chance constraint "
                         "together left no room for a swing-up on a 0.5 m track)")
    ap.add_argument("--eval-trials", type=int, default=50)
    ap.add_argument("--workers", type=int, default=1,
                    help="processes per search (results do not depend on it)")
    ap.add_argument("--out", default="results/constrained_swingup")
    ap.add_argument("--quick", action="store_true", help="CI size (no claim)")
    ap.add_argument("--compare-with", metavar="DIR", default=None,
                    help="after the summary, pair the constrained arm seed by seed with the "
                         "constrained arm in DIR (another --infeasible-start, --risk, ...; "
                         "the other settings must be the same)")
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.episodes, args.basis, args.max_iter = 1, 1, 5, 5
        args.horizon = args.episode_steps = 10
        args.eval_trials = 3
        args.out = args.out + "_quick"
    arms = [a for a in args.arms.split(",") if a]
    if not arms or any(a not in ARMS for a in arms):
        ap.error(f"--arms must name some of {', '.join(ARMS)}, got {args.arms!r}")
    args.arms = arms
    if args.eval_trials < 1:
        ap.error(f"--eval-trials must be >= 1, got {args.eval_trials}")
    return args


def main(argv: list[str] | None = None) -> int:
    from tk_casadi.cli.common import limit_blas_threads

    limit_blas_threads()
    args = parse_args(argv)
    cfg = config_from_args(args)
    plant = make_plant(cfg)
    for arm in args.arms:
        learner_options(cfg, arm, plant)  # bad settings fail here, before any run
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict[str, list[dict]] = {arm: [] for arm in args.arms}
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        for arm in args.arms:
            path = out / f"{arm}_seed_{seed}.json"
            rc = run_config(cfg, arm, seed)
            old = load_result(path, rc, validate=check_result(cfg))
            if old is not None:
                print(f"{arm} seed {seed}: done earlier ({path})")
                results[arm].append(old)
                continue
            res = run_arm(arm, seed, cfg, args.workers)
            write_result(path, res, rc)
            results[arm].append(res)
    print()
    print(summarise(results, cfg))
    if args.compare_with:
        seeds = range(args.first_seed, args.first_seed + args.seeds)
        other, differ = load_other_rule(Path(args.compare_with), cfg, seeds)
        print()
        print(compare_rules(results, other, args.compare_with, differ))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
