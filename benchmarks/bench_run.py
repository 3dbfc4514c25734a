"""Whole learning runs at a study's settings, timed part by part (issue 22).

Run ``python -m benchmarks.bench_run`` from the repository root. By default three
cart-pole x2 runs of the ``cartpole`` study (the shipped source, pole 0.5 -> 1.0 kg,
1 + 8 target episodes, the source's learner settings through
:func:`tk_casadi.transfer.runner.target_options`, the library's defaults for everything
the source does not fix): ``pilco``, ``tk_simple_residual`` and ``tk_all``, seed 0.
``--helicopter`` adds one quadcopter -> helicopter ``tk_simple`` run at the helicopter
study's sizes (m = 1500 source rows, 1 + 24 target episodes, linear policy, 60 IPOPT
iterations, FITC above 300 rows); ``--quick`` is the CI size (the cart-pole study's
``--quick`` budgets: 60 source rows, 10-step episodes and horizon, 3 IPOPT iterations).

The process is pinned to one core (``os.sched_setaffinity``; ``--cpu``) and uses one BLAS
thread, so its CPU time is the run's cost on one core; wall time is printed beside it
because the machine may be shared (``uptime``'s load is printed at the start and end).

Per run and per episode it prints, as wall / CPU seconds:

* ``search``: the IPOPT solve(s) (:meth:`PolicySearch.solve`);
* ``build``: building the policy-search NLP for the episode's model (return graph,
  gradient, IPOPT), which the learner does once per episode;
* ``fit``: the dynamics GP fit (:func:`~tk_casadi.gp.fit_gp`, or the FITC fit above
  ``max_full_points`` rows);
* ``proto``: the ``training_set`` hook (prototype generation for Trapper Keeper: the
  source model on the first call, ``f_target``, ``f_tau``, the filter), with the GP fits
  inside it counted separately (``proto fits``);
* ``rest``: everything else (the plant's episodes, the predicted trajectory, Python).

and the counts that do not depend on the load: IPOPT iterations, objective evaluations
(``nlp_f`` calls, of which the shared sweep computed ``value only`` / ``value + gradient``),
gradient evaluations, evaluations per iteration; the CPU cost of one return + gradient
(and of one return) on that episode's model, measured after the search (minimum of
``--repeat`` calls; not counted in the run's time), and the ratio *search CPU /
(evaluations x return + gradient cost)*, and the finer *search CPU / own evaluations*
(each value-only call at the return's cost, each value + gradient call at the return +
gradient's). Then the run's rewards, so that a change in the learning shows at once.

``--settings before`` runs the search and GP settings the library had before issue 22
(``scalar1`` L-BFGS scaling, no stall stop, IPOPT's first-step scaling of 1, no fallback
solve, FITC with 300 inducing inputs from 301 rows), for before/after comparisons on the
same seeds; ``--settings scalar1`` and ``--settings no-stall`` revert one of those levers
alone, ``--settings absolute-stall`` the relative stall rule
(``SearchOptions.stall_relative``), ``no-fallback`` the fallback solve
(``SearchOptions.fallback_below``: the defaults before it); ``init-val-1e3`` runs the
defaults with a first L-BFGS step a thousand times shorter
(``SearchOptions.lbfgs_init_val``, measured and not kept).

    python -m benchmarks.bench_run                          # 3 cart-pole x2 runs, seed 0
    python -m benchmarks.bench_run --algorithms pilco --seeds 0 1 2
    python -m benchmarks.bench_run --settings before --algorithms tk_simple_residual
    python -m benchmarks.bench_run --helicopter             # + the helicopter run
    python -m benchmarks.bench_run --quick                  # CI size, no claim
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MUJOCO_GL", "disable")

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from contextlib import contextmanager  # noqa: E402

import numpy as np  # noqa: E402

import models  # noqa: E402
import tk_casadi.learner as learner_module  # noqa: E402
import tk_casadi.search as search_module  # noqa: E402
import tk_casadi.transfer.prototypes as prototypes_module  # noqa: E402
import tk_casadi.transfer.runner as runner_module  # noqa: E402
from tk_casadi.learner import EpisodeRecord, Learner, LearnerOptions, LearningLog  # noqa: E402
from tk_casadi.search import PolicySearch  # noqa: E402
from tk_casadi.study.catalog import get_study  # noqa: E402
from tk_casadi.transfer.artifact import (  # noqa: E402
    SourceArtifact,
    load_source,
    shipped_source,
    source_from_log,
)
from tk_casadi.transfer.runner import run_transfer, source_options, target_options  # noqa: E402

PARTS = ("search", "build", "fit", "proto", "rest")

#: the settings before issue 22, as changes of a run's LearnerOptions
BEFORE = {"search": {"lbfgs_initialization": "scalar1", "stall_iterations": 0,
                     "stall_relative": 0.0, "lbfgs_init_val": 1.0, "fallback_below": 0.0},
          "learner": {"max_full_points": 300, "n_inducing": 300}}
#: ``--settings``: the library's defaults, those before issue 22, or the defaults with one
#: of its levers reverted (to tell which lever changed a run)
SETTINGS = {"default": {"search": {}, "learner": {}},
            "before": BEFORE,
            "scalar1": {"search": {"lbfgs_initialization": "scalar1"}, "learner": {}},
            "no-stall": {"search": {"stall_iterations": 0}, "learner": {}},
            "absolute-stall": {"search": {"stall_relative": 0.0}, "learner": {}},
            "no-fallback": {"search": {"fallback_below": 0.0}, "learner": {}},
            # a short first step (measured, not the default: docs/pilco_engine.md)
            "init-val-1e3": {"search": {"lbfgs_init_val": 1e3}, "learner": {}}}


def _cpu() -> float:
    """CPU seconds of this process and of its finished children (the C compiler that
    builds a compiled routine the first time a model size is seen)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def _now() -> tuple[float, float]:
    return time.perf_counter(), _cpu()


class Clock:
    """Wall and CPU seconds per part, per episode (the current episode's bucket)."""

    def __init__(self) -> None:
        self.start = _now()  # of the current episode
        self.episodes: list[dict] = []
        self.current: dict = self._bucket()
        self.measure = np.zeros(2)  # time spent measuring costs: not the run's
        self.measured = np.zeros(2)  # the same over the whole run

    @staticmethod
    def _bucket() -> dict:
        return {p: np.zeros(2) for p in (*PARTS, "proto_fits")} | {"counts": {}, "model": "-"}

    @contextmanager
    def part(self, name: str):
        w, c = _now()
        try:
            yield
        finally:
            w1, c1 = _now()
            self.current[name] += (w1 - w, c1 - c)

    def close_episode(self) -> None:
        """End the current episode's bucket; ``rest`` is its time not in another part."""
        w1, c1 = _now()
        total = np.array([w1 - self.start[0], c1 - self.start[1]]) - self.measure
        self.measured += self.measure
        self.measure = np.zeros(2)
        known = sum(self.current[p] for p in PARTS if p != "rest")
        self.current["rest"] = total - known
        if self.current["rest"][0] < -0.05:  # the parts overlap: a timing error
            PROBLEMS.append(f"episode {len(self.episodes)}: the parts add up to more than "
                            f"the episode's wall time ({known[0]:.3f} > {total[0]:.3f} s)")
        self.current["total"] = total
        self.episodes.append(self.current)
        self.current = self._bucket()
        self.start = (w1, c1)


CLOCK: list[Clock] = []  # the clock of the run in progress (one slot)
PROBLEMS: list[str] = []  # failed self-checks; the benchmark exits non-zero


def _min_cpu(fn, repeat: int) -> float:
    best = np.inf
    for _ in range(repeat):
        c = time.process_time()
        fn()
        best = min(best, time.process_time() - c)
    return best


MILESTONES = (10, 25, 50, 75)


def _milestones(res) -> list[float]:
    k = max(res.best_start, 0)
    trace = np.asarray(res.trace[k], float) if res.trace else np.zeros(0)
    if trace.size == 0:
        return []
    best = np.maximum.accumulate(np.where(np.isfinite(trace), trace, -np.inf))
    return [float(best[min(i, best.size) - 1]) for i in MILESTONES]


#: (the shared sweep of the solve in progress, its evaluation count at each IPOPT iterate)
ITERATES: list = []


class CountingIterate(search_module._BestIterate):
    """The search's iteration callback, also noting how many objective evaluations the
    solve in progress had made at each iterate (the first iteration's line search shows
    in the difference between the first two)."""

    def eval(self, arg):
        if ITERATES:
            sweep, marks = ITERATES
            marks.append(sweep.n_value + sweep.n_value_grad)
        return super().eval(arg)


class TimedSearch(PolicySearch):
    """PolicySearch that times its build and its solves on the run's :class:`Clock`, and
    measures the cost of one return (+ gradient) at the solution afterwards."""

    repeat = 3

    def __init__(self, *args, **kwargs) -> None:
        with CLOCK[0].part("build"):
            super().__init__(*args, **kwargs)

    def solve(self, theta0, m0, s0, rng=None):
        clock = CLOCK[0]
        sweep = self._sweep
        n0 = (sweep.n_value, sweep.n_value_grad) if sweep is not None else (0, 0)
        marks: list[int] = []
        ITERATES[:] = [sweep, marks] if sweep is not None else []
        with clock.part("search"):
            res = super().solve(theta0, m0, s0, rng)
        ITERATES[:] = []
        w, c = _now()
        counts = {"iterations": res.iterations, "evaluations": res.evaluations,
                  "gradients": res.gradient_evaluations, "status": res.status,
                  "search_cpu": res.cpu_time, "initial_return": res.initial_return,
                  # the best predicted return after 25, 50, 75 iterations of the chosen solve
                  "best_at": _milestones(res),
                  # evaluations between the first solve's start point and its first
                  # accepted step (the first iteration's line search)
                  "first_iteration": int(marks[1] - marks[0]) if len(marks) > 1 else None}
        p = self._p(m0, s0)
        th = np.asarray(res.theta, float)
        if sweep is not None:
            counts["value_only"] = sweep.n_value - n0[0]
            counts["value_grad"] = sweep.n_value_grad - n0[1]
            counts["cost_rg"] = _min_cpu(lambda: sweep._value_grad(th, p), self.repeat)
            counts["cost_r"] = _min_cpu(lambda: sweep._value(th, p), self.repeat)
            # what was timed is the search's objective: the value-only Function is the
            # plain return's graph (equal to rounding), and the search's reported return
            # (from either branch) agrees with it to the branches' rounding: up to 8e-8
            # relative in most cart-pole searches, but 5.7e-6 (native build) and 2.4e-6
            # (x86-64-v3) in tk_all's first search, on a 280-row full GP of 240 prototypes
            # and 40 real rows (AVX-512 EPYC, 2026-12-25: the value + gradient branch and
            # the value-only one round differently on that ill-conditioned model, and 40
            # steps of moment matching carry it); 5e-5 here, 9x the largest seen
            J = -float(sweep._value(th, p))
            J_plain = self.expected_return(th, m0, s0)
            scale = max(1.0, abs(J))
            if abs(J - J_plain) > 1e-12 * scale or abs(J - res.expected_return) > 5e-5 * scale:
                PROBLEMS.append(f"the timed objective gives {J!r} at the search's result, "
                                f"the plain return {J_plain!r}, the search reported "
                                f"{res.expected_return!r}")
        clock.current["counts"] = counts
        w1, c1 = _now()
        clock.measure += (w1 - w, c1 - c)
        return res


class TimedLearner(Learner):
    """Learner whose ``training_set`` hook and GP fits are timed on the run's
    :class:`Clock`, and whose episodes close the clock's buckets."""

    def __init__(self, plant, options=None, training_set=None, on_episode=None) -> None:
        clock = CLOCK[0]
        timed = None
        if training_set is not None:
            def timed(inputs, targets, episode):
                with clock.part("proto"):
                    return training_set(inputs, targets, episode)

        def closing(rec: EpisodeRecord) -> None:
            clock.close_episode()
            if on_episode is not None:
                on_episode(rec)

        super().__init__(plant, options, training_set=timed, on_episode=closing)
        clock.start = _now()

    def _fit(self, data, init, previous):
        with CLOCK[0].part("fit"):
            model = super()._fit(data, init, previous)
        CLOCK[0].current["model"] = type(model).__name__
        return model


@contextmanager
def instrumented():
    """:func:`~tk_casadi.transfer.runner.run_transfer` builds a :class:`TimedLearner`,
    whose loop builds :class:`TimedSearch`; the GP fits inside prototype generation are
    timed too (all restored afterwards)."""
    real_fit = prototypes_module.fit_gp

    def timed_fit(*args, **kwargs):
        with CLOCK[0].part("proto_fits"):
            return real_fit(*args, **kwargs)

    real_iterate = search_module._BestIterate
    runner_module.Learner = TimedLearner
    learner_module.PolicySearch = TimedSearch
    prototypes_module.fit_gp = timed_fit
    search_module._BestIterate = CountingIterate
    try:
        yield
    finally:
        runner_module.Learner = Learner
        learner_module.PolicySearch = PolicySearch
        prototypes_module.fit_gp = real_fit
        search_module._BestIterate = real_iterate


def apply_settings(opts: LearnerOptions, settings: str) -> LearnerOptions:
    """``opts`` with the changes of ``SETTINGS[settings]``."""
    change = SETTINGS[settings]
    search = dataclasses.replace(opts.search, **change["search"])
    return dataclasses.replace(opts, search=search, **change["learner"])


def run_one(plant, source: SourceArtifact, algorithm: str, episodes: int, seed: int,
            opts: LearnerOptions, repeat: int) -> dict:
    """One run of :func:`tk_casadi.transfer.runner.run_transfer` (what a study runs),
    timed part by part."""
    clock = Clock()
    CLOCK[:] = [clock]
    TimedSearch.repeat = repeat
    w0, c0 = _now()
    with instrumented(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        log = run_transfer(plant, source, algorithm, episodes, seed, options=opts).log
    w1, c1 = _now()
    eps = []
    for rec, t in zip(log.records, clock.episodes, strict=True):
        eps.append({"episode": rec.episode, "reward": rec.reward,
                    "predicted": rec.predicted_return, "rows": rec.n_real + rec.n_prototypes,
                    "n_real": rec.n_real, "n_prototypes": rec.n_prototypes,
                    "model": t["model"], "states": rec.states.tolist(),
                    "actions": rec.actions.tolist(),
                    **{p: t[p].tolist() for p in (*PARTS, "proto_fits", "total")},
                    **t["counts"]})
    return {"algorithm": algorithm, "seed": seed, "episodes": eps,
            "rewards": [float(r) for r in log.rewards],
            "wall": w1 - w0 - clock.measured[0], "cpu": c1 - c0 - clock.measured[1]}


def _fmt(pair) -> str:
    return f"{pair[0]:6.1f}/{pair[1]:6.1f}"


def report(run: dict, out=sys.stdout) -> None:
    """The per-episode table and the run's totals."""
    print(f"\n### {run['label']} seed {run['seed']}", file=out)
    print("| ep | rows (real+proto) | reward | predicted | status | it | ev (value/v+g) | "
          "ev/it | grad | r+g cost s | search s | search/(ev x r+g) | search/own ev | "
          "build s | fit s | proto s (fits) | rest s |", file=out)
    print("| --- " * 17 + "|", file=out)
    tot = {p: np.zeros(2) for p in (*PARTS, "proto_fits")}
    it = ev = 0
    own = 0.0
    search_cpu = 0.0
    for e in run["episodes"]:
        for p in tot:
            tot[p] += e[p]
        if "iterations" in e:
            it += e["iterations"]
            ev += e["evaluations"]
            rg = e.get("cost_rg", np.nan)
            own_e = e.get("value_only", 0) * e.get("cost_r", np.nan) + e.get(
                "value_grad", 0) * rg
            own += own_e
            search_cpu += e["search"][1]
            line = (f"{e['status'][:12]} | {e['iterations']} | {e['evaluations']} "
                    f"({e.get('value_only', '-')}/{e.get('value_grad', '-')}) | "
                    f"{e['evaluations'] / max(e['iterations'], 1):.2f} | {e['gradients']} | "
                    f"{rg:.4f} | {_fmt(e['search'])} | "
                    f"{e['search'][1] / (e['evaluations'] * rg):.2f} | "
                    f"{e['search'][1] / own_e:.2f}")
        else:
            line = "- | - | - | - | - | - | - | - | -"
        pred = "-" if not np.isfinite(e["predicted"]) else f"{e['predicted']:.2f}"
        kind = {"GPModel": " full", "SparseGPModel": " FITC"}.get(e["model"], "")
        print(f"| {e['episode']} | {e['rows']} ({e['n_real']}+{e['n_prototypes']}){kind} | "
              f"{e['reward']:.2f} | {pred} | {line} | {_fmt(e['build'])} | {_fmt(e['fit'])} | "
              f"{_fmt(e['proto'])} ({e['proto_fits'][1]:.1f}) | {_fmt(e['rest'])} |", file=out)
    progress = [e for e in run["episodes"] if e.get("best_at")]
    if progress:
        print("\nsearch progress (predicted return of the chosen solve): start, best after "
              f"{', '.join(str(i) for i in MILESTONES)} iterations, end", file=out)
        for e in progress:
            print(f"  ep {e['episode']}: {e['initial_return']:.3f} -> "
                  f"{' -> '.join(f'{v:.3f}' for v in e['best_at'])} -> {e['predicted']:.3f}",
                  file=out)
    print(f"\nrun: wall {run['wall']:.1f} s, CPU {run['cpu']:.1f} s; search "
          f"{_fmt(tot['search'])}, build {_fmt(tot['build'])}, fit {_fmt(tot['fit'])}, "
          f"proto {_fmt(tot['proto'])} (of it GP fits CPU {tot['proto_fits'][1]:.1f}), rest "
          f"{_fmt(tot['rest'])} (wall/CPU s)", file=out)
    if it:
        print(f"IPOPT: {it} iterations, {ev} objective evaluations, {ev / it:.2f} per "
              f"iteration; search CPU / own evaluations {search_cpu / own:.2f}", file=out)
        first = [e["first_iteration"] for e in run["episodes"]
                 if e.get("first_iteration") is not None]
        if first:
            print(f"first iteration's line search: {', '.join(map(str, first))} "
                  f"evaluations (mean {np.mean(first):.1f} per search)", file=out)
    print(f"rewards: {', '.join(f'{r:.2f}' for r in run['rewards'])}  (sum "
          f"{sum(run['rewards']):.2f})", file=out, flush=True)
    run["summary"] = {"search": tot["search"].tolist(), "build": tot["build"].tolist(),
                      "fit": tot["fit"].tolist(), "proto": tot["proto"].tolist(),
                      "rest": tot["rest"].tolist(), "iterations": it, "evaluations": ev,
                      "search_over_own": search_cpu / own if own else None}


def cartpole_setup(quick: bool):
    """The cart-pole study's x2 target: plant, source (its ``m`` rows) and options."""
    cfg = get_study("cartpole", quick=quick)
    target = next(t for t in cfg.targets if t.name == "x2")
    source = load_source(shipped_source(cfg.source.shipped))
    if cfg.m is not None and cfg.m < source.m:
        source = dataclasses.replace(source, inputs=source.inputs[:cfg.m],
                                     targets=source.targets[:cfg.m],
                                     episode=source.episode[:cfg.m])
    return _target(cfg, target, source)


def _target(cfg, target, source):
    # what tk_casadi.study.runner does for a target: the source's settings, the study's
    # budgets
    b = cfg.budgets
    opts = target_options(source, cfg.episodes, max_iter=b.max_iter)
    changes = {k: v for k, v in (("horizon", b.horizon), ("episode_steps", b.episode_steps))
               if v is not None}
    if b.gp_max_iter is not None:
        changes["gp"] = dataclasses.replace(opts.gp, max_iter=b.gp_max_iter)
    opts = dataclasses.replace(opts, **changes)
    base = dict(source.plant_params) if target.plant == cfg.plant else {}
    plant = models.load(target.plant, **{**base, **target.params})
    return plant, source, opts, cfg.episodes


def helicopter_source(path: str | None, quick: bool, seed: int = 0) -> SourceArtifact:
    """The helicopter study's source, or a stand-in of the same size.

    With ``path``: that artefact (e.g. ``results/helicopter/source``, learned by
    ``tk-casadi study helicopter``). Without: a stand-in made in seconds instead of the
    study's hours: the linear clone of the LQR autopilot as the policy (the study's jump
    start), and 1 + 29 fifty-step quadcopter flights of the autopilot with action noise
    of 0-20 % of the half range as the m = 1500 rows, labelled with the study's source
    options. The target run's sizes and settings are the study's; its rewards are not.
    """
    if path:
        return load_source(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # short fits of the CI size hit their limits
        return _stand_in_source(quick, seed)


def _stand_in_source(quick: bool, seed: int) -> SourceArtifact:
    from models.autopilot import Autopilot

    src = get_study("helicopter", quick=quick).source
    kw = src.options_kwargs()
    gp_max_iter, _ = kw.pop("gp_max_iter"), kw.pop("init")
    opts = source_options(**kw)
    if gp_max_iter is not None:
        opts = dataclasses.replace(opts, gp=dataclasses.replace(opts.gp, max_iter=gp_max_iter))
    plant = models.load("quadcopter", **src.params)
    learner = Learner(plant, opts)
    pilot = Autopilot(plant)
    rng = np.random.default_rng([seed, 22])
    small = dict(max_iter=20, starts=1, rounds=1) if quick else {}
    theta = learner.imitate(pilot.action, rng, start=pilot.start, **small).theta
    half = (np.asarray(plant.action_high) - np.asarray(plant.action_low)) / 2
    records = []
    for k in range(1 + opts.episodes):
        sigma = (0.0, 0.05, 0.1, 0.2)[k % 4]
        started = []

        def act(x, sigma=sigma, started=started):
            if not started:
                pilot.start(x)
                started.append(True)
            return pilot.action(x) + sigma * half * rng.standard_normal(half.size)

        X, U, R = learner_module.run_episode(plant, rng, learner.steps, act)
        records.append(EpisodeRecord(
            episode=k, kind="policy", reward=float(R.sum()), predicted_return=np.nan,
            n_real=0, n_prototypes=0, fit_seconds=0.0, search_seconds=0.0,
            interaction_seconds=0.0, search_status="", states=X, actions=U, rewards=R))
    parts = [learner_module.transitions(learner.spec, r.states, r.actions) for r in records]
    Xs, Ys = np.vstack([p[0] for p in parts]), np.vstack([p[1] for p in parts])
    idx = np.random.default_rng(seed).choice(len(Xs), size=min(300, len(Xs)), replace=False)
    from tk_casadi.gp import fit_gp

    model = fit_gp(Xs[idx], Ys[idx], opts.gp)
    log = LearningLog(plant_name=plant.name, records=records, policy=learner.policy,
                      theta=theta, model=model, spec=learner.spec, options=opts,
                      plant_params=plant.params)
    return source_from_log(log, seed=seed)


def helicopter_setup(path: str | None, quick: bool):
    cfg = get_study("helicopter", quick=quick)
    source = helicopter_source(path, quick)
    return _target(cfg, cfg.targets[0], source)


def _load() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--algorithms", nargs="+",
                    default=["pilco", "tk_simple_residual", "tk_all"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--settings", choices=tuple(SETTINGS), default="default",
                    help="the library's settings, those before issue 22, or the defaults "
                         "with the L-BFGS scaling (scalar1) or the stall stop (no-stall) "
                         "of before, or with the stall stop's absolute tolerance alone "
                         "(absolute-stall), or without the fallback solve (no-fallback: "
                         "the defaults before it), or with a 1000x shorter first L-BFGS "
                         "step (init-val-1e3)")
    ap.add_argument("--helicopter", action="store_true",
                    help="also one quadcopter -> helicopter tk_simple run")
    ap.add_argument("--helicopter-only", action="store_true", help="only that run")
    ap.add_argument("--helicopter-source", default=None,
                    help="source artefact of the helicopter study (default: a stand-in)")
    ap.add_argument("--episodes", type=int, default=None,
                    help="controlled target episodes (default: the study's, 8 for the "
                         "cart-pole and 24 for the helicopter): fewer, to measure the "
                         "per-episode costs of a long run")
    ap.add_argument("--cpu", type=int, default=None,
                    help="core to pin to (default: the last one this process may use)")
    ap.add_argument("--repeat", type=int, default=3,
                    help="calls per cost measurement of one return (+ gradient)")
    ap.add_argument("--json", default=None, help="also write the results to this file")
    ap.add_argument("--quick", action="store_true", help="CI size: tiny budgets, no claim")
    args = ap.parse_args(argv)
    if args.episodes is not None and args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    if hasattr(os, "sched_setaffinity"):
        allowed = sorted(os.sched_getaffinity(0))
        cpu = allowed[-1] if args.cpu is None else args.cpu
        if cpu not in allowed:
            ap.error(f"--cpu {cpu}: this process may use cores {allowed}")
        os.sched_setaffinity(0, {cpu})
        pinned = f"pinned to core {cpu}"
    else:
        pinned = "not pinned (no sched_setaffinity)"
    from tk_casadi.cli.common import limit_blas_threads

    limit_blas_threads()
    print(f"bench_run: settings {args.settings!r}, {pinned}, load average {_load()}"
          f"{', quick (no claim)' if args.quick else ''}", flush=True)
    jobs = []
    if not args.helicopter_only:
        plant, source, opts, episodes = cartpole_setup(args.quick)
        for seed in args.seeds:
            for algo in args.algorithms:
                jobs.append((f"cart-pole x2 {algo}", plant, source, algo, episodes, seed, opts))
    if args.helicopter or args.helicopter_only:
        w0, c0 = _now()
        plant, source, opts, episodes = helicopter_setup(args.helicopter_source, args.quick)
        w1, c1 = _now()
        print(f"helicopter source: {'stand-in' if not args.helicopter_source else 'loaded'}"
              f", m = {source.m} rows ({w1 - w0:.1f} s wall, {c1 - c0:.1f} s CPU)",
              flush=True)
        jobs.append(("quadcopter -> helicopter tk_simple", plant, source, "tk_simple",
                     episodes, args.seeds[0], opts))
    runs = []
    for label, plant, source, algo, episodes, seed, opts in jobs:
        if args.episodes is not None:
            episodes = args.episodes
        o = dataclasses.replace(apply_settings(opts, args.settings), episodes=episodes)
        print(f"\n{label}, seed {seed}: 1 + {episodes} episodes, m = {source.m}, "
              f"{o.policy} policy{f' ({o.n_basis} RBFs)' if o.policy == 'rbf' else ''}, "
              f"horizon {o.horizon or o.episode_steps or plant.episode_steps}, search "
              f"max_iter {o.search.max_iter} {o.search.lbfgs_initialization} stall "
              f"{o.search.stall_iterations}, full GP up to {o.max_full_points} rows then "
              f"FITC with {o.n_inducing}; load average {_load()}", flush=True)
        run = run_one(plant, source, algo, episodes, seed, o, args.repeat)
        run["label"] = label
        report(run)
        runs.append(run)
    print(f"\n## Summary (settings {args.settings!r}, load average at the end {_load()})")
    print("| run | seed | wall s | CPU s | search CPU s | build CPU s | fit CPU s | "
          "proto CPU s | rest CPU s | ev/it | search/own ev | sum of rewards |")
    print("| --- " * 12 + "|")
    for r in runs:
        s = r["summary"]
        evit = f"{s['evaluations'] / s['iterations']:.2f}" if s["iterations"] else "-"
        own = f"{s['search_over_own']:.2f}" if s["search_over_own"] else "-"
        print(f"| {r['label']} | {r['seed']} | {r['wall']:.1f} | {r['cpu']:.1f} | "
              f"{s['search'][1]:.1f} | {s['build'][1]:.1f} | {s['fit'][1]:.1f} | "
              f"{s['proto'][1]:.1f} | {s['rest'][1]:.1f} | {evit} | {own} | "
              f"{sum(r['rewards']):.2f} |")
    by_label: dict[str, list[float]] = {}
    for r in runs:
        by_label.setdefault(r["label"], []).append(r["wall"])
    for label, walls in by_label.items():
        print(f"{label}: median wall {np.median(walls):.1f} s over {len(walls)} seed(s)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"settings": args.settings, "runs": runs}, fh, indent=1)
    for problem in PROBLEMS:
        print(f"FAILED: {problem}")
    return 1 if PROBLEMS else 0


if __name__ == "__main__":
    raise SystemExit(main())
