"""Benchmark GP fitting and prediction (n = 300, D = 6, E = 4) against NumPy/SciPy.

Run ``python -m benchmarks.bench_gp`` from the repository root (``--n``, ``--D``, ``--E`` to
change sizes). One BLAS thread unless ``OMP_NUM_THREADS``/``OPENBLAS_NUM_THREADS`` say
otherwise. Prints a table of wall times with the ratio ``tk_casadi / reference``; the
references run in the same process on the same data:

* LML value + gradient: the Callback's NumPy/SciPy evaluation vs CasADi AD through an MX
  graph with ``solve`` and ``log(det(K))`` (the alternative the Callback replaced);
* fitting: :func:`tk_casadi.gp.fit_gp` (IPOPT) vs ``scipy.optimize.minimize`` L-BFGS-B on
  the same penalised objective with the same analytic gradient and box bounds (the SNR
  bound is then only the penalty: L-BFGS-B has no general constraints), followed by
  :meth:`tk_casadi.gp.GPModel.from_data`, so that both sides end with a model and its
  posterior (``fit_gp`` returns one); minimum CPU time of ``--repeat`` fits each
  (``time.process_time``: other jobs on the shared machine time-slice wall times); the
  same with ``GPFitOptions(hessian="exact")``;
* IPOPT's fixed cost: CPU time per iteration of IPOPT, with the fit's options, on an
  objective that costs microseconds through the same kind of Callback, against L-BFGS-B's
  per iteration on it (the floor that decides the fit's speed at small n);
* prediction: ``predict_function`` and ``moments`` (cached CasADi Functions) vs plain
  NumPy written here.

The numbers are checked before the table is trusted: values that two computations of the
same formulas give (LML and gradient, prediction, moments) must agree within ``MULTIPLE``
(100) times their measured rounding floor (each side evaluated again with its inputs, the
data included, moved by an ulp; ``tests/reference/rounding.py``, the test suite's rule);
the fits within 1e-3 of each other's objective (optimiser tolerances).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse  # noqa: E402
import time  # noqa: E402

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

from tests.reference.numpy_rollout import np_gp as np_moments  # noqa: E402
from tests.reference.rounding import MULTIPLE, floor_of  # noqa: E402
from tk_casadi.errors import NotPositiveDefiniteError  # noqa: E402
from tk_casadi.gp import (  # noqa: E402
    GPFitOptions,
    GPModel,
    fit_gp,
    initial_log_hyp,
    lml_and_gradient,
    se_ard,
)
from tk_casadi.moments import gp_moments  # noqa: E402
from tk_casadi.symbolic import ValueGradientCallback  # noqa: E402


def best_cpu(fn, repeat: int) -> float:
    """Smallest CPU time of ``repeat`` calls (seconds)."""
    best = np.inf
    for _ in range(repeat):
        t = time.process_time()
        fn()
        best = min(best, time.process_time() - t)
    return best


def best_time(fn, repeat: int = 5, number: int = 1) -> float:
    """Smallest mean wall time of ``number`` calls over ``repeat`` rounds (seconds)."""
    best = np.inf
    for _ in range(repeat):
        t = time.perf_counter()
        for _ in range(number):
            fn()
        best = min(best, (time.perf_counter() - t) / number)
    return best


def make_data(n: int, D: int, E: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = rng.standard_normal((n, D))
    W = rng.standard_normal((D, E)) / np.sqrt(D)
    Y = np.sin(X @ W) + 0.2 * np.cos(2 * X[:, :1])
    return X, Y + 0.05 * rng.standard_normal((n, E))


# ----------------------------------------------------------------- NumPy references
def np_penalised_objective(h, X, y, log_std_x, opts: GPFitOptions):
    """``-LML + hypCurb penalties`` and gradient, for SciPy."""
    try:
        lml, g = lml_and_gradient(X, y, h)
    except NotPositiveDefiniteError:  # a trial point past the numerically PD region
        return np.inf, np.zeros_like(h)
    D, p = X.shape[1], opts.penalty_power
    c_ls, c_snr = np.log(opts.ls_max), np.log(opts.snr_max)
    u = (h[:D] - log_std_x) / c_ls
    r = (h[D] - h[D + 1]) / c_snr
    f = -lml + np.sum(u**p) + r**p
    grad = -g
    grad[:D] += p * u ** (p - 1) / c_ls
    grad[D] += p * r ** (p - 1) / c_snr
    grad[D + 1] -= p * r ** (p - 1) / c_snr
    return f, grad


def np_predict(X, beta, iK, H, x):
    """Mean and latent variance at one input or a batch (N, D)."""
    xq = np.atleast_2d(x)
    D, E = X.shape[1], beta.shape[1]
    mean = np.empty((xq.shape[0], E))
    var = np.empty((xq.shape[0], E))
    for a in range(E):
        Ks = se_ard(xq, X, H[:, a])
        mean[:, a] = Ks @ beta[:, a]
        var[:, a] = np.exp(2 * H[D, a]) - np.sum((Ks @ iK[a]) * Ks, 1)
    return mean, var


def mx_ad_lml(X, y):
    """LML + gradient by CasADi AD through MX ``solve`` and ``log(det(K))``."""
    n, D = X.shape
    h = ca.MX.sym("h", D + 2)
    Z = ca.mtimes(ca.DM(X), ca.diag(ca.exp(-h[:D])))
    r = ca.sum2(Z * Z)
    sq = ca.repmat(r, 1, n) + ca.repmat(r.T, n, 1) - 2 * ca.mtimes(Z, Z.T)
    K = ca.exp(2 * h[D] - 0.5 * sq) + ca.exp(2 * h[D + 1]) * ca.DM.eye(n)
    yc = ca.DM(y)
    lml = -0.5 * ca.dot(yc, ca.solve(K, yc)) - 0.5 * ca.log(ca.det(K)) - n / 2 * np.log(2 * np.pi)
    return ca.Function("mx_lml", [h], [lml, ca.gradient(lml, h)])


class _Quartic(ValueGradientCallback):
    """``sum_i (i+1) x_i^2 / 2 - x_i + x_i^4 / 10``: an objective whose evaluation costs
    next to nothing, to time IPOPT's and the Callback's own cost per iteration."""

    def __init__(self, n_vars: int):
        ca.Callback.__init__(self)
        self.n_vars = n_vars
        self.w = np.arange(1.0, n_vars + 1.0)
        self.construct("quartic", {})

    def value(self, x):
        return float(0.5 * self.w @ x**2 - x.sum() + 0.1 * np.sum(x**4))

    def gradient(self, x):
        return self.w * x - 1.0 + 0.4 * x**3


def ipopt_floor(n_vars: int, repeat: int):
    """CPU seconds per iteration of IPOPT (the fit's settings: limited-memory Hessian,
    history 20, extended augmented system, no SOC) and of L-BFGS-B on
    :class:`_Quartic` with one linear constraint like the fit's SNR bound."""
    cb = _Quartic(n_vars)
    x = ca.MX.sym("x", n_vars)
    solver = ca.nlpsol("floor", "ipopt", {"x": x, "f": cb(x), "g": x[-2] - x[-1]}, {
        "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
        "ipopt.hessian_approximation": "limited-memory", "ipopt.tol": 1e-8,
        "ipopt.limited_memory_max_history": 20,
        "ipopt.limited_memory_aug_solver": "extended", "ipopt.max_soc": 0,
    })
    x0 = np.full(n_vars, 3.0)

    def run_ipopt():
        solver(x0=x0, lbx=-5.0, ubx=5.0, lbg=-np.inf, ubg=3.0)

    run_ipopt()
    it_ipopt = int(solver.stats()["iter_count"])
    t_ipopt = best_cpu(run_ipopt, repeat)

    def fg(v):
        return cb.value(v), cb.gradient(v)

    res = scipy.optimize.minimize(fg, x0, jac=True, method="L-BFGS-B",
                                  bounds=[(-5.0, 5.0)] * n_vars)
    t_ref = best_cpu(lambda: scipy.optimize.minimize(
        fg, x0, jac=True, method="L-BFGS-B", bounds=[(-5.0, 5.0)] * n_vars), repeat)
    return t_ipopt / it_ipopt, it_ipopt, t_ref / res.nit, int(res.nit)


# ------------------------------------------------------------------------------ main
def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=300)
    parser.add_argument("--D", type=int, default=6)
    parser.add_argument("--E", type=int, default=4)
    parser.add_argument("--repeat", type=int, default=3, help="fits timed per method")
    args = parser.parse_args()
    n, D, E = args.n, args.D, args.E
    X, Y = make_data(n, D, E)
    opts = GPFitOptions()
    rows: list[tuple[str, float, str, float, str]] = []

    # LML + gradient: Callback (NumPy) vs MX AD
    H0 = initial_log_hyp(X, Y)
    h0 = H0[:, 0]
    t_np = best_time(lambda: lml_and_gradient(X, Y[:, 0], h0))
    F = mx_ad_lml(X, Y[:, 0])
    t_mx = best_time(lambda: F(h0), repeat=3)
    v_np, g_np = lml_and_gradient(X, Y[:, 0], h0)
    v_mx, g_mx = (np.array(v).ravel() for v in F(h0))
    big = h0.copy()
    big[D], big[D + 1] = np.log(30.0), np.log(3.0)
    note = (f"|dLML| {abs(v_np - v_mx[0]):.1e}, |dgrad| {np.abs(g_np - g_mx).max():.1e}; "
            f"at alpha=30, sigma=3 MX gives {float(F(big)[0]):.4g}, "
            f"NumPy {lml_and_gradient(X, Y[:, 0], big)[0]:.4g}")
    rows.append(("LML + gradient, one output", t_np, "MX AD (solve, det)", t_mx, note))

    # fitting: IPOPT vs SciPy L-BFGS-B (+ the posterior, which fit_gp computes too)
    log_std_x = np.log(X.std(0, ddof=1))

    def scipy_fit():
        f_sum, nfev, nit, H = 0.0, 0, 0, np.empty_like(H0)
        for a in range(E):
            # the same box as fit_gp: the noise floor is relative to the target's std
            lo_sig = np.log(opts.noise_floor) + np.log(Y[:, a].std(ddof=1))
            hi_sig = np.log(Y[:, a].std(ddof=1)) + np.log(1e4)
            span = 2 * np.log(opts.ls_max)
            bounds = [(v - span, v + span) for v in log_std_x] + [(lo_sig, hi_sig)] * 2
            res = scipy.optimize.minimize(
                np_penalised_objective, H0[:, a], args=(X, Y[:, a], log_std_x, opts),
                jac=True, method="L-BFGS-B", bounds=bounds,
                options={"maxiter": opts.max_iter},
            )
            f_sum += float(res.fun)
            nfev += int(res.nfev)
            nit += int(res.nit)
            H[:, a] = res.x
        GPModel.from_data(X, Y, H)
        return f_sum, nfev, nit

    model = fit_gp(X, Y, opts)
    t_fit = best_cpu(lambda: fit_gp(X, Y, opts), args.repeat)
    f_scipy, nfev, nit = scipy_fit()
    t_scipy = best_cpu(scipy_fit, args.repeat)
    rep = model.fit_report
    rows.append((
        f"fit_gp, {E} outputs (CPU)", t_fit, "SciPy L-BFGS-B + posterior", t_scipy,
        f"objective {rep.objective.sum():.6g} vs {f_scipy:.6g}; IPOPT: "
        f"{sum(rep.iterations)} iterations, {sum(rep.lml_evaluations)} LML values, "
        f"{sum(rep.gradient_evaluations)} gradients; SciPy: {nit} iterations, {nfev} "
        f"value+gradient evaluations; {rep.status}",
    ))
    ex_opts = GPFitOptions(hessian="exact")
    exact = fit_gp(X, Y, ex_opts)
    t_ex = best_cpu(lambda: fit_gp(X, Y, ex_opts), args.repeat)
    rex = exact.fit_report
    rows.append((
        "fit_gp, hessian='exact' (CPU)", t_ex, "SciPy L-BFGS-B + posterior", t_scipy,
        f"objective {rex.objective.sum():.6g}; {sum(rex.iterations)} iterations, "
        f"{sum(rex.lml_evaluations)} LML values, {sum(rex.hessian_evaluations)} Hessians; "
        f"{rex.status}",
    ))
    t_it, it_ipopt, t_it_ref, it_ref = ipopt_floor(D + 2, args.repeat)
    rows.append((
        "IPOPT per iteration, free objective", t_it, "L-BFGS-B per iteration", t_it_ref,
        f"{D + 2} variables, a quartic that costs microseconds, through the fit's "
        f"Callback and IPOPT options: {it_ipopt} IPOPT, {it_ref} L-BFGS-B iterations "
        "(the fixed cost of an IPOPT iteration, against which small fits are measured)",
    ))

    # prediction
    post = model.posterior
    x = X[0] + 0.1
    pf = model.predict_function
    t_pf = best_time(lambda: pf(x), number=50)
    t_npp = best_time(lambda: np_predict(X, post.beta, post.iK, model.log_hyp, x), number=50)
    err_pf = np.abs(np.array(pf(x)[0]).ravel() - np_predict(X, post.beta, post.iK,
                                                            model.log_hyp, x)[0][0]).max()
    rows.append(("predict_function, one point", t_pf, "NumPy", t_npp,
                 f"|dmean| {err_pf:.1e}"))
    Xq = X[:100] + 0.05
    t_pb = best_time(lambda: model.predict(Xq), number=5)
    t_npb = best_time(lambda: np_predict(X, post.beta, post.iK, model.log_hyp, Xq), number=5)
    rows.append(("predict, batch of 100", t_pb, "NumPy", t_npb, ""))

    m = X[0]
    s = 0.1 * np.eye(D) + 0.02
    model.moments(m, s)  # build the cached Function
    t_mom = best_time(lambda: model.moments(m, s), number=10)
    t_npm = best_time(lambda: np_moments(X, post.beta, post.iK, model.log_hyp, m, s), number=10)
    Mc, Sc, Vc = model.moments(m, s)
    Mn, Sn, Vn = np_moments(X, post.beta, post.iK, model.log_hyp, m, s)
    err = max(np.abs(Mc - Mn).max(), np.abs(Sc - Sn).max(), np.abs(Vc - Vn).max())
    rows.append(("moments (cached Function)", t_mom, "NumPy", t_npm, f"max |diff| {err:.1e}"))
    t_gpm = best_time(lambda: gp_moments(X, Y, model.log_hyp, m, s), repeat=2)
    rows.append(("gp_moments (posterior + graph each call)", t_gpm, "NumPy", t_npm, ""))
    t_new = best_time(lambda: GPModel.from_data(X, Y, model.log_hyp), repeat=3)
    rows.append(("GPModel.from_data (posterior)", t_new, "-", np.nan, ""))

    # rounding floors of both sides (NumPy's with the data moved by an ulp, MX's with h)
    fl_np = floor_of(lambda X, y, h: lml_and_gradient(X, y, h), X, Y[:, 0], h0)
    fl_mx = floor_of(lambda h: [np.array(v).ravel() for v in F(h)], h0)
    fl_pf = floor_of(lambda *a: np_predict(*a)[0][0], X, post.beta, post.iK, model.log_hyp,
                     x)[0]
    fl_mom = floor_of(np_moments, X, post.beta, post.iK, model.log_hyp, m, s)
    # the benchmark times nothing wrong: each pair must agree, else it exits non-zero
    checks = [
        ("LML: Callback vs MX AD", abs(v_np - v_mx[0]), MULTIPLE * max(fl_np[0], fl_mx[0])),
        ("LML gradient: Callback vs MX AD", float(np.abs(g_np - g_mx).max()),
         MULTIPLE * max(fl_np[1], fl_mx[1])),
        ("fit objective: IPOPT vs L-BFGS-B", abs(rep.objective.sum() - f_scipy),
         1e-3 * abs(f_scipy)),
        ("fit objective: exact Hessian vs L-BFGS", abs(rex.objective.sum() - rep.objective.sum()),
         1e-3 * abs(rep.objective.sum())),
        ("predict_function vs NumPy", float(err_pf), MULTIPLE * fl_pf),
        *[(f"moments vs NumPy: {name}", float(np.abs(c - r).max()), MULTIPLE * fl)
          for name, c, r, fl in zip("MSV", (Mc, Sc, Vc), (Mn, Sn, Vn), fl_mom, strict=True)],
    ]
    failed = [(what, got, tol) for what, got, tol in checks if not got <= tol]
    print(f"GP benchmark: n = {n}, D = {D}, E = {E}, "
          f"BLAS threads {os.environ.get('OPENBLAS_NUM_THREADS')}, casadi {ca.__version__}")
    print(f"{'what':42s} {'time [ms]':>10s}  {'reference':22s} {'ref [ms]':>9s} {'ratio':>7s}")
    for what, t_ours, ref, t_ref, extra in rows:
        ratio = t_ours / t_ref if np.isfinite(t_ref) else np.nan
        print(f"{what:42s} {1e3 * t_ours:10.3f}  {ref:22s} {1e3 * t_ref:9.3f} {ratio:7.2f}")
        if extra:
            print(f"    {extra}")
    for what, got, tol in checks:
        print(f"check {what}: {got:.2e} (tolerance {tol:.2e}) "
              f"{'ok' if got <= tol else 'FAILED'}")
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
