"""Benchmark the FITC sparse GP against the full GP at the helicopter's sizes (issue 11).

Run ``python -m benchmarks.bench_sparse`` from the repository root; ``--quick`` is the
CI-sized run (n = 150, a 60-point full GP, M = 15/30, H = 8, a few iterations, well under
a minute);
``--full`` also times the full GP's return + gradient at n = 1500 (minutes). One BLAS
thread unless ``OMP_NUM_THREADS``/``OPENBLAS_NUM_THREADS`` say otherwise.

Problem: the ``helicopter`` plant of ``models`` (12 states, 3 angles, 4 actions): 12 GP
outputs over 19 inputs (9 states, the sin/cos of the 3 angles, 4 actions), horizon
H = 50, an RBF policy with 10 basis functions on the 15 policy inputs, starting from
PILCO's initialisation around the initial state. The data are 50-step episodes flown by
the reference autopilot (:mod:`models.autopilot`) with Gaussian action noise of 5, 10,
20 and 30 % of the half action range in turn (flight data, as a learner sees once its
policies fly): n = 1500 training transitions and 500 held-out ones from further
episodes.

Models (rows):

* ``full 300``: :func:`~tk_casadi.gp.fit_gp` on a random 300-point subset; its
  hyper-parameters are also the starting point of every sparse fit, and its rollout
  times are the reference of the ratio columns (the model PILCO uses up to 300 points);
* ``full 1500``: the same hyper-parameters with the posterior on all n points;
* ``FITC M``: :func:`~tk_casadi.gp.fit_sparse_gp` with M inducing inputs (k-means start,
  ``--fit-iters`` IPOPT iterations on the FITC likelihood, hyper-parameters and inducing
  inputs jointly).

Columns: fit time, held-out error (root-mean-square error of the predictive mean over the
500 held-out transitions divided by each output's std, averaged over the 12 outputs; and
the same against the full-1500 model's predictions), the time to build the policy-search
NLP (return Function and IPOPT), (a) the expected return, (b) return + gradient (minimum
of ``--repeat`` runs), (c) one policy optimisation (:meth:`PolicySearch.solve`,
``--opt-iters`` IPOPT iterations, no wall-time limit) with its start and end return, as
wall time and as CPU time. (a) and (b) are CPU times (``time.process_time`` of this
single-threaded process) unless ``--wall``: on the shared 2-core machine other jobs
time-slice the benchmark and inflate wall times at random, but not CPU times.
Before timing, every sparse model's return is checked against the NumPy rollout of
``tests/reference/numpy_rollout.py`` on the same FITC weights, to ``MULTIPLE`` (100, the
test suite's rule, ``tests/reference/rounding.py``) times the change that reordering and
rounding the model makes in the NumPy return itself (:func:`rounding_floor`),
and the first one's gradient against a central difference of that NumPy return.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MUJOCO_GL", "disable")

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

import models  # noqa: E402
from benchmarks.timing import CLOCK, best_time  # noqa: E402
from models.autopilot import Autopilot  # noqa: E402
from tests.reference.numpy_rollout import np_expected_return  # noqa: E402
from tests.reference.rounding import MULTIPLE, floor_with_data  # noqa: E402
from tk_casadi.errors import FitWarning, SearchWarning  # noqa: E402
from tk_casadi.gp import (  # noqa: E402
    GPFitOptions,
    GPModel,
    SparseGPFitOptions,
    fit_gp,
    fit_sparse_gp,
)
from tk_casadi.learner import initial_input_distribution, transitions  # noqa: E402
from tk_casadi.policy import RBFPolicy  # noqa: E402
from tk_casadi.rollout import DynamicsData, RolloutSpec  # noqa: E402
from tk_casadi.search import PolicySearch, SearchOptions  # noqa: E402

NOISE_LEVELS = (0.05, 0.10, 0.20, 0.30)  # action noise, fraction of the half range
N_BASIS = 10
HYP_POINTS = 300  # PILCO's threshold between the full and the sparse GP
ROUNDING_PERMUTATIONS = 3  # variants of the model for its rounding floor (rounding_floor)
TABLE_HEADER = ("| model | n | M | fit s | err/std | err vs full | build s | (a) J s | (a)/ref "
                "| (b) J+grad s | (b)/ref | (c) opt s | (c) CPU s | iters | J start -> end |")


@dataclass
class Row:
    name: str
    n: int
    M: int | None
    fit_s: float = np.nan
    err: float = np.nan
    err_full: float = np.nan
    build_s: float = np.nan
    fwd_s: float = np.nan
    grad_s: float = np.nan
    opt_s: float = np.nan
    opt_cpu_s: float = np.nan
    iters: int | None = None
    J0: float = np.nan
    J1: float = np.nan
    notes: list[str] = field(default_factory=list)


def rounding_floor(data: DynamicsData, policy, spec: RolloutSpec, theta, m0, s0,
                   J: float) -> float:
    """Largest relative change of the NumPy return when the inducing inputs are summed in
    another order and the model's numbers, ``theta``, ``m0`` and ``s0`` move by an ulp
    (:func:`tests.reference.rounding.floor_with_data`): the rounding noise of the problem
    itself. The FITC sums cancel large terms (``iK`` holds ``K_mm^-1 - Q^-1``): with
    M = 100 this moves the 50-step return by 1e-8 to 3e-8 relative, so a fixed tolerance
    would flag summation order.
    """
    def ret(d, th, m, s):
        return float(np_expected_return(d, policy, spec, th, m, s)[0])

    floor = floor_with_data(ret, data, theta, m0, s0, trials=ROUNDING_PERMUTATIONS)[0]
    return floor / max(abs(J), 1e-300)


def flight_data(plant, spec: RolloutSpec, episodes: int, rng: np.random.Generator):
    """Model inputs and state deltas of autopilot episodes with action noise."""
    pilot = Autopilot(plant)
    half = (plant.action_high - plant.action_low) / 2
    inputs, targets = [], []
    for ep in range(episodes):
        noise = NOISE_LEVELS[ep % len(NOISE_LEVELS)]
        x = plant.reset(rng)
        pilot.start(x)
        X, U = [x], []
        for _ in range(plant.episode_steps):
            u = plant.clip_action(pilot.action(x) + noise * half * rng.standard_normal(4))
            x = plant.step(u)
            X.append(x)
            U.append(u)
        Z, dX = transitions(spec, np.array(X), np.array(U))
        inputs.append(Z)
        targets.append(dX)
    return np.vstack(inputs), np.vstack(targets)


def held_out_error(model, Xt: np.ndarray, Yt: np.ndarray, ref_mean=None):
    mean, _ = model.predict(Xt)
    err = float(np.mean(np.sqrt(np.mean((mean - Yt) ** 2, 0)) / Yt.std(0)))
    err_ref = np.nan if ref_mean is None else float(
        np.mean(np.sqrt(np.mean((mean - ref_mean) ** 2, 0)) / Yt.std(0)))
    return err, err_ref, mean


def fmt(v, spec: str = ".3g") -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "-"
    return format(v, spec)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="CI size (well under a minute)")
    parser.add_argument("--full", action="store_true",
                        help="also time the full GP's return + gradient at n (minutes)")
    parser.add_argument("--n", type=int, default=None, help="training points (1500)")
    parser.add_argument("--sizes", type=int, nargs="+", default=None,
                        help="numbers of inducing inputs (100 200 300)")
    parser.add_argument("--horizon", type=int, default=None, help="H (50)")
    parser.add_argument("--fit-iters", type=int, default=None, help="sparse fit iterations (30)")
    parser.add_argument("--opt-iters", type=int, default=None,
                        help="policy optimisation iterations (20)")
    parser.add_argument("--repeat", type=int, default=None, help="timing repetitions (2)")
    parser.add_argument("--hyp-points", type=int, default=None,
                        help="subset of the full GP whose hyper-parameters all models use (300)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--wall", action="store_true",
                        help="time (a) and (b) on the wall clock instead of CPU time")
    args = parser.parse_args(argv)
    if args.wall:
        CLOCK[0] = time.perf_counter
    quick = args.quick
    n = args.n or (150 if quick else 1500)
    n_test = 60 if quick else 500
    sizes = args.sizes or ([15, 30] if quick else [100, 200, 300])
    H = args.horizon or (8 if quick else 50)
    fit_iters = args.fit_iters if args.fit_iters is not None else (5 if quick else 30)
    opt_iters = args.opt_iters if args.opt_iters is not None else (3 if quick else 20)
    repeat = args.repeat or (1 if quick else 2)
    if any(M > n for M in sizes):
        parser.error(f"every M in --sizes must be <= n = {n}")
    t_start = time.perf_counter()

    plant = models.load("helicopter")
    spec = RolloutSpec.from_plant(plant, horizon=H)
    rng = np.random.default_rng(args.seed)
    steps = plant.episode_steps
    X, Y = flight_data(plant, spec, -(-n // steps), rng)
    Xt, Yt = flight_data(plant, spec, -(-n_test // steps), rng)
    X, Y, Xt, Yt = X[:n], Y[:n], Xt[:n_test], Yt[:n_test]
    D_in, E = X.shape[1], Y.shape[1]
    load = os.getloadavg()
    print(f"Sparse-GP benchmark: helicopter, E = {E} outputs, {D_in} GP inputs, "
          f"{len(spec.model_inputs)} policy inputs, H = {H}, {N_BASIS} RBFs; n = {n} training, "
          f"{n_test} held-out transitions; BLAS threads {os.environ.get('OPENBLAS_NUM_THREADS')}, "
          f"casadi {ca.__version__}; (a), (b) on {'wall' if args.wall else 'CPU'} time; "
          f"load average {load[0]:.1f} {load[1]:.1f} {load[2]:.1f} "
          f"on {os.cpu_count()} cores", flush=True)

    policy = RBFPolicy.for_bounds(len(spec.model_inputs), plant.action_low, plant.action_high,
                                  n_basis=N_BASIS)
    m0 = np.asarray(plant.initial_mean, float)
    s0 = np.asarray(plant.initial_cov, float)
    mz, sz = initial_input_distribution(spec, m0, s0)
    theta0 = policy.initial_params(np.random.default_rng(1), mz, sz)

    rows: list[Row] = []
    # ------------------------------------------------------------------ models
    k = min(args.hyp_points or (60 if quick else HYP_POINTS), n)
    sub = np.sort(np.random.default_rng(args.seed + 1).choice(n, size=k, replace=False))
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)
        small = fit_gp(X[sub], Y[sub], GPFitOptions(max_iter=100 if not quick else 20))
    r_small = Row(f"full {k}", k, None, fit_s=time.perf_counter() - t)
    t = time.perf_counter()
    full = GPModel.from_data(X, Y, small.log_hyp)
    r_full = Row(f"full {n}", n, None, fit_s=time.perf_counter() - t)
    r_full.notes.append("fit s = posterior only (hyper-parameters of the subset fit)")
    r_full.err, _, full_mean = held_out_error(full, Xt, Yt)
    r_small.err, r_small.err_full, _ = held_out_error(small, Xt, Yt, full_mean)
    models_: list[tuple[Row, object]] = [(r_small, small)]
    for M in sizes:
        t = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FitWarning)  # a fixed iteration budget
            sp = fit_sparse_gp(X, Y, M, SparseGPFitOptions(max_iter=fit_iters),
                               init_log_hyp=small.log_hyp)
        row = Row(f"FITC {M}", n, M, fit_s=time.perf_counter() - t)
        row.err, row.err_full, _ = held_out_error(sp, Xt, Yt, full_mean)
        rep = sp.fit_report
        row.notes.append(f"FITC objective {rep.objective_init:.6g} -> {rep.objective:.6g} in "
                         f"{rep.iterations} iterations ({rep.lml_evaluations} LML values, "
                         f"{rep.gradient_evaluations} gradients)")
        models_.append((row, sp))
        print(f"  fitted {row.name}: {row.fit_s:.1f} s, err/std {row.err:.4f} "
              f"(full {n}: {r_full.err:.4f}, full {k}: {r_small.err:.4f})", flush=True)
    models_.append((r_full, full))

    # -------------------------------------------------------------- rollouts
    ok = True
    checked_gradient = False
    th = ca.MX.sym("theta", policy.n_params)
    for row, model in models_:
        data = DynamicsData.from_model(model)
        is_full_n = row is r_full
        t = time.perf_counter()
        search = PolicySearch(data, policy, spec,
                              SearchOptions(max_iter=opt_iters, max_wall_time=1e5))
        row.build_s = time.perf_counter() - t
        ret = search.return_function
        J_fn = ca.Function("J", [th], [ret(th, m0, s0)[0]])
        grad_fn = ca.Function("dJ", [th], [ca.gradient(J_fn(th), th)])
        J = float(J_fn(theta0))
        if row.M is not None:  # check against NumPy before timing
            J_np, _ = np_expected_return(data, policy, spec, theta0, m0, s0)
            diff = abs(J - J_np) / max(abs(J_np), 1e-300)
            floor = rounding_floor(data, policy, spec, theta0, m0, s0, J_np)
            tol = MULTIPLE * floor
            row.notes.append(f"return {J:.10g} vs NumPy {J_np:.10g} (rel diff {diff:.1e}; "
                             f"NumPy's own rounding floor {floor:.1e}, tolerance {tol:.1e})")
            if diff > tol:
                ok = False
                row.notes.append("FAILED: return disagrees with NumPy")
            if not checked_gradient:
                v = np.random.default_rng(2).standard_normal(theta0.size)
                v /= np.linalg.norm(v)
                def central(h, v=v, data=data):
                    return (np_expected_return(data, policy, spec, theta0 + h * v, m0, s0)[0]
                            - np_expected_return(data, policy, spec, theta0 - h * v, m0,
                                                 s0)[0]) / (2 * h)

                d1, d2 = central(1e-4), central(5e-5)
                fd = (4 * d2 - d1) / 3  # Richardson: O(h^4)
                g = float(np.array(grad_fn(theta0)).ravel() @ v)
                gdiff = abs(g - fd) / max(abs(fd), 1e-300)
                tol = max(1e-5, 10 * abs(d1 - d2) / max(abs(fd), 1e-300) / 3)
                row.notes.append(f"directional derivative {g:.8g} vs NumPy central "
                                 f"difference (Richardson) {fd:.8g} (rel diff {gdiff:.1e}, "
                                 f"tolerance {tol:.1e})")
                if gdiff > tol:
                    ok = False
                    row.notes.append("FAILED: gradient disagrees with finite differences")
                checked_gradient = True
        row.fwd_s = best_time(lambda f=J_fn: f(theta0), 1 if is_full_n else repeat)
        if not is_full_n or args.full:
            row.grad_s = best_time(lambda g=grad_fn: g(theta0), 1 if is_full_n else repeat)
        if not is_full_n:
            t, c = time.perf_counter(), time.process_time()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", SearchWarning)  # a fixed iteration budget
                res = search.solve(theta0, m0, s0)
            row.opt_s = time.perf_counter() - t
            row.opt_cpu_s = time.process_time() - c
            row.iters, row.J0, row.J1 = res.iterations, res.initial_return, res.expected_return
        else:
            grad = row.grad_s if np.isfinite(row.grad_s) else (
                row.fwd_s * r_small.grad_s / r_small.fwd_s)
            per_iter = grad + 1.5 * row.fwd_s  # a gradient and ~1.5 returns per iteration
            row.notes.append(f"optimisation not run: about {opt_iters} x {per_iter:.0f} s = "
                             f"{opt_iters * per_iter / 60:.0f} min (one gradient and ~1.5 "
                             "returns per IPOPT iteration"
                             + ("" if np.isfinite(row.grad_s) else
                                f"; gradient estimated from the {r_small.name} ratio") + ")")
        print(f"  {row.name:10s} build {row.build_s:6.1f} s, (a) {row.fwd_s:8.3f} s, "
              f"(b) {fmt(row.grad_s, '.3f'):>8s} s, (c) {fmt(row.opt_s, '.1f')} s "
              f"(CPU {fmt(row.opt_cpu_s, '.1f')} s) {fmt(row.iters, 'd')} iterations",
              flush=True)
        rows.append(row)

    ref = r_small
    print("\n" + TABLE_HEADER)
    print("|" + "---|" * (TABLE_HEADER.count("|") - 1))
    for r in rows:
        print(f"| {r.name} | {r.n} | {fmt(r.M, 'd')} | {fmt(r.fit_s, '.1f')} | "
              f"{fmt(r.err, '.4f')} | {fmt(r.err_full, '.4f')} | {fmt(r.build_s, '.1f')} | "
              f"{fmt(r.fwd_s, '.3f')} | {fmt(r.fwd_s / ref.fwd_s, '.2f')} | "
              f"{fmt(r.grad_s, '.3f')} | {fmt(r.grad_s / ref.grad_s, '.2f')} | "
              f"{fmt(r.opt_s, '.1f')} | {fmt(r.opt_cpu_s, '.1f')} | {fmt(r.iters, 'd')} | "
              f"{fmt(r.J0, '.4g')} -> {fmt(r.J1, '.4g')} |")
    print("\nNotes:")
    for r in rows:
        for note in r.notes:
            print(f"  {r.name}: {note}")
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s; load average at the end "
          f"{os.getloadavg()[0]:.1f}")
    if not ok:
        print("CHECK FAILED", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
