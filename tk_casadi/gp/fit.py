"""Fitting GP hyper-parameters by maximising the log marginal likelihood with IPOPT.

:func:`fit_gp` fits one independent SE-ARD GP per output column by maximising the log
marginal likelihood (LML), as MATLAB PILCO's ``train.m`` does, and returns an immutable
:class:`GPModel`. The model carries its posterior (computed once) and builds its
prediction graphs once, as :class:`casadi.Function` objects that work on numbers and on
SX/MX symbols alike.

Hyper-parameters follow PILCO's layout: ``log_hyp[:, a] = [log l_1 .. log l_D, log alpha,
log sigma_noise]``, shape (D+2, E).

Fitting
-------
For each output the NLP over ``h = log_hyp[:, a]`` is

    minimise    -LML(h) + sum_d ((h_d - log std(x_d)) / log ls_max)^p
                        + ((h_D - h_{D+1}) / log snr_max)^p
    subject to  h_D - h_{D+1} <= log snr_max             (signal-to-noise ratio)
                h_{D+1} >= log(noise_floor std(y))       (noise floor), box bounds,

with PILCO ``hypCurb``'s penalty terms (power ``p = 30``). The penalty alone lets the SNR
drift past its nominal bound on noise-free data (the LML gains ~n per unit of
``log sigma_noise``), hence the hard linear constraint as well. Initialisation is
``train.m``'s: input stds as length-scales, target std as signal std, a tenth of it as noise.

Gradient method. The LML is a :class:`casadi.Callback` that factorises
``K + sigma^2 I`` with LAPACK (SciPy) and returns the analytic gradient
``dL/dh = 1/2 tr((a a^T - K^-1) dK/dh)`` through its Jacobian hook, so IPOPT gets exact
gradients (checked against finite differences in the tests); the penalty and constraint
are ordinary CasADi expressions. The alternative, CasADi AD through an MX graph with
``solve`` and ``log(det(K))``, was measured at n = 300, D = 6 (this machine, one run):
value and gradient took 78-160 ms against 3-4 ms for the Callback, and ``det`` overflowed
to ``-inf`` LML at signal std 30, noise std 3 (a valid point, LML -1208). So the Callback
is used. IPOPT runs with a limited-memory Hessian by default. The Callback also has the
exact Hessian (:func:`~tk_casadi.gp.lml_hessian`, ``GPFitOptions.hessian = "exact"``): it
halves the iterations but costs ``D`` extra n^3 products per iteration, so it pays only
for small n (measured in ``GPFitOptions.hessian``'s notes).

Fit times, measured with ``taskset -c 0 python -m benchmarks.bench_gp --n N --repeat 7``
(D = 6, E = 4, one BLAS thread, minimum CPU time of 7 fits, on the 2-core development
machine with the other job paused; the reference runs in the same process on the same
data): ``fit_gp`` against SciPy's L-BFGS-B on the same penalised objective plus the
posterior, 3.31x at n = 40, 1.35x at n = 150, 0.95x at n = 300; with ``hessian="exact"``
1.70x, 2.06x and 2.37x. IPOPT and L-BFGS-B reach the same objectives (n = 300: 64 IPOPT
iterations, 90 LML values and 68 gradients against 65 iterations and 88 value + gradient
pairs). Below n = 300 IPOPT's own cost per iteration dominates: the benchmark times it
on an objective that costs nothing, 0.34-0.62 ms against 0.04-0.08 ms for L-BFGS-B.
The settings that got there (each measured) are commented where they are set below.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass

import casadi as ca
import numpy as np

from tk_casadi.errors import FitWarning
from tk_casadi.gp.likelihood import LMLCallback
from tk_casadi.gp.model import FitReport, GPModel
from tk_casadi.gp.posterior import check_row_noise, check_training_data
from tk_casadi.validation import Fields

__all__ = ["FitReport", "GPFitOptions", "fit_gp", "hyp_bounds", "hyp_penalty", "initial_log_hyp",
           "project_hyp"]


@dataclass(frozen=True)
class GPFitOptions:
    """Settings of :func:`fit_gp`; validated on construction."""

    max_iter: int = 200
    """Maximum IPOPT iterations per output and start (> 0)."""
    tol: float = 1e-6
    """IPOPT's convergence tolerance per training point (> 0): ``ipopt.tol`` is
    ``tol * n`` for ``n`` fitting points (the LML and its rounding noise grow with n)."""
    acceptable_tol: float = 1e-4
    """IPOPT's ``ipopt.acceptable_tol`` per training point (> 0): IPOPT stops after 5
    consecutive iterations at this looser level (status ``Solved_To_Acceptable_Level``,
    counted as success)."""
    snr_max: float = 500.0
    """Bound on the signal-to-noise ratio ``alpha / sigma_noise`` (> 1): the scale of
    ``hypCurb``'s SNR penalty and a hard constraint of the NLP."""
    ls_max: float = 100.0
    """Scale of ``hypCurb``'s length-scale penalty (> 1): length-scales beyond ``ls_max``
    times (or below ``1/ls_max`` times) the input std are penalised steeply."""
    penalty_power: int = 30
    """Power ``p`` of both penalties (a positive even integer; PILCO uses 30)."""
    noise_floor: float = 1e-6
    """Lower bound on the noise std ``sigma_noise`` and on ``alpha`` (> 0), *relative to the
    target's std* (per output), so that data on any scale can be fitted: targets of size
    1e-7 are fitted as well as targets of size 1. (A floor in absolute units exceeded the
    signal of such data, and the fit then predicted nothing.)"""
    restarts: int = 0
    """Extra IPOPT starts from random perturbations of the initial point (>= 0); the start
    with the best penalised LML is kept."""
    restart_scale: float = 1.0
    """Std of the Gaussian perturbation of the log-hyper-parameters for restarts (> 0)."""
    max_points: int | None = None
    """If set (>= 2) and ``n > max_points``, hyper-parameters are fitted on a random subset
    of ``max_points`` training points (the posterior still uses all points). Off by default."""
    seed: int | None = 0
    """Seed of the :class:`numpy.random.Generator` for restarts and subsets."""
    verbose: bool = False
    """Print IPOPT's log and a per-output summary."""
    hessian: str = "limited-memory"
    """IPOPT's Hessian of the LML: ``"limited-memory"`` (L-BFGS from the exact gradients)
    or ``"exact"`` (the analytic Hessian, :func:`~tk_casadi.gp.lml_hessian`: Newton steps,
    about half the iterations, but ``D`` extra ``n^3`` products per iteration). Measured
    with ``python -m benchmarks.bench_gp`` (D = 6, E = 4): ``"exact"`` fits n = 40 in
    about half the time, is 1.2-1.5 times slower at n = 150 and 2.5 times slower at
    n = 300; see docs/pilco_engine.md. In :func:`~tk_casadi.gp.fit_sparse_gp` it applies to the
    initial full-GP fit only: the joint FITC fit has no analytic Hessian."""

    def __post_init__(self) -> None:
        f = Fields(self)
        f.integer("max_iter", minimum=1)
        f.real("tol", "acceptable_tol", above=0.0)
        f.real("snr_max", "ls_max", above=1.0)
        f.integer("penalty_power", minimum=2)
        f.require(self.penalty_power % 2 == 0,
                  f"must be even (a symmetric penalty), got {self.penalty_power}",
                  field="penalty_power")
        f.real("noise_floor", "restart_scale", above=0.0)
        f.integer("restarts", minimum=0)
        f.integer("max_points", minimum=2, optional=True)
        f.integer("seed", minimum=0, optional=True)
        f.boolean("verbose")
        f.choice("hessian", ("limited-memory", "exact"))
def _safe_std(A: np.ndarray) -> np.ndarray:
    s = A.std(0, ddof=1) if A.shape[0] > 1 else np.zeros(A.shape[1])
    return np.where(np.isfinite(s) & (s > 0.0), s, 1.0)


def initial_log_hyp(inputs, targets) -> np.ndarray:
    """PILCO ``train.m``'s initial log-hyper-parameters.

    Length-scales = input std per dimension, signal std = target std, noise std = a tenth
    of the target std (stds with ``ddof=1`` as MATLAB's ``std``; a zero std is read as 1).

    Parameters
    ----------
    inputs : (n, D), targets : (n, E)

    Returns
    -------
    (D+2, E) array
    """
    X, Y, _ = check_training_data(inputs, targets)
    sx, sy = _safe_std(X), _safe_std(Y)
    E = Y.shape[1]
    return np.vstack([np.repeat(np.log(sx)[:, None], E, 1), np.log(sy), np.log(sy / 10.0)])


def hyp_penalty(h, log_std_x: np.ndarray, opts: GPFitOptions):
    """PILCO ``hypCurb``'s penalty of one output's log-hyper-parameters (a CasADi expression).

    ``sum_d ((h_d - log std(x_d)) / log ls_max)^p + ((h_D - h_{D+1}) / log snr_max)^p``
    for ``h`` a (D+2,) CasADi vector; also used by the sparse fit.
    """
    D = log_std_x.size
    p = opts.penalty_power
    ls = ca.sum1(((h[:D] - ca.DM(log_std_x)) / np.log(opts.ls_max)) ** p)
    snr = ((h[D] - h[D + 1]) / np.log(opts.snr_max)) ** p
    return ls + snr


def hyp_bounds(log_std_x: np.ndarray, log_std_y: float, opts: GPFitOptions):
    """Box bounds ``(lbx, ubx)``, each (D+2,), on one output's log-hyper-parameters.

    Length-scales within ``ls_max^2`` times the input std either way; ``alpha`` and
    ``sigma_noise`` between ``noise_floor`` and ``1e4`` times the target std.
    """
    span = 2.0 * np.log(opts.ls_max)
    lo_sig = np.log(opts.noise_floor) + log_std_y
    hi_sig = max(log_std_y + np.log(1e4), lo_sig + 1.0)
    lbx = np.r_[log_std_x - span, lo_sig, lo_sig]
    ubx = np.r_[log_std_x + span, hi_sig, hi_sig]
    return lbx, ubx


def project_hyp(h0: np.ndarray, lbx, ubx, log_snr_max: float) -> np.ndarray:
    """``h0`` (D+2,) clipped to the bounds, with the noise raised to meet the SNR bound."""
    D = h0.size - 2
    h = np.clip(h0, lbx, ubx)
    if h[D] - h[D + 1] > log_snr_max:  # raise the noise to meet the SNR bound
        h[D + 1] = h[D] - log_snr_max
        h = np.clip(h, lbx, ubx)
        h[D] = min(h[D], h[D + 1] + log_snr_max)
    return h


def fit_gp(
    inputs, targets, options: GPFitOptions | None = None, init_log_hyp=None, row_noise=None
) -> GPModel:
    """Fit one SE-ARD GP per output column by maximising the penalised LML with IPOPT.

    Parameters
    ----------
    inputs : (n, D) array_like, n >= 2
    targets : (n, E) array_like (a 1-D array is read as E = 1)
    options : GPFitOptions, optional
    init_log_hyp : (D+2, E) array_like, optional
        Initial point (warm start, QTL transfer); PILCO's initialisation
        (:func:`initial_log_hyp`) when omitted. It is projected onto the bounds and the
        SNR constraint before use.
    row_noise : (n, E) array_like, optional
        Known extra noise variances per training row and output (>= 0): the LML and the
        posterior are those of ``K + sigma^2 I + diag(row_noise[:, a])``, so a row with a
        large entry weighs less (synthetic rows, :mod:`tk_casadi.transfer`). The model
        keeps them (``GPModel.row_noise``).

    Returns
    -------
    GPModel
        With ``fit_report`` describing IPOPT's outcome. A failed IPOPT status does not
        raise: the better of IPOPT's point and the initial point is kept, and a
        :class:`FitWarning` names the output and status.

    Raises
    ------
    DataError
        NaN/Inf entries (naming rows and columns), mismatched shapes, fewer than 2 points,
        an ``init_log_hyp`` of the wrong shape, or a ``row_noise`` of the wrong shape or
        with negative or non-finite entries.

    Examples
    --------
    >>> import numpy as np
    >>> X = np.linspace(-2, 2, 20)[:, None]
    >>> model = fit_gp(X, np.sin(X))
    >>> mean, var = model.predict(np.array([0.5]))
    >>> bool(abs(mean[0] - np.sin(0.5)) < 1e-2), model.fit_report.success
    (True, (True,))
    """
    t_start = time.perf_counter()
    opts = GPFitOptions() if options is None else options
    if not isinstance(opts, GPFitOptions):
        raise TypeError(f"options must be a GPFitOptions, got {type(opts).__name__}")
    X, Y, H0 = check_training_data(inputs, targets, init_log_hyp, min_points=2)
    n, D = X.shape
    E = Y.shape[1]
    R = check_row_noise(row_noise, n, E)
    if H0 is None:
        H0 = initial_log_hyp(X, Y)
    rng = np.random.default_rng(opts.seed)
    if opts.max_points is not None and n > opts.max_points:
        idx = np.sort(rng.choice(n, size=opts.max_points, replace=False))
        Xf, Yf = X[idx], Y[idx]
        Rf = None if R is None else R[idx]
    else:
        Xf, Yf, Rf = X, Y, R
    log_std_x = np.log(_safe_std(X))
    log_std_y = np.log(_safe_std(Y))
    log_snr_max = float(np.log(opts.snr_max))
    exact = opts.hessian == "exact"
    ipopt_opts = {
        "ipopt.print_level": 5 if opts.verbose else 0,
        "print_time": opts.verbose,
        "ipopt.sb": "yes",
        "ipopt.hessian_approximation": opts.hessian,
        "ipopt.max_iter": int(opts.max_iter),
        # per training point (the LML is a sum over them): unscaled, the LML's rounding
        # noise (~1e-13 |LML|) exceeded the decrease a step at dual infeasibility 1e-4
        # can make, so IPOPT stalled in backtracking line searches (once 200 iterations
        # and 5 s in a swing-up fit at n = 160)
        "ipopt.tol": float(opts.tol) * Xf.shape[0],
        "ipopt.acceptable_tol": float(opts.acceptable_tol) * Xf.shape[0],
        "ipopt.acceptable_iter": 5,
        # no second-order correction steps: on the LML they cost an evaluation each and were
        # rejected (measured on 4 fits, n = 80-300: 439 -> 397 LML values, the same
        # iterations and optima)
        "ipopt.max_soc": 0,
    }
    if not exact:
        ipopt_opts.update({
            # measured at n = 300, D = 6, E = 4: 120 LML values + 82 gradients instead of
            # 221 + 110 with IPOPT's default history of 6
            "ipopt.limited_memory_max_history": 20,
            # the L-BFGS update as extra rows of one KKT factorisation instead of IPOPT's
            # default Sherman-Morrison solves (2 x history back-solves per iteration): the
            # same steps up to rounding, 0.9 -> 0.65 ms of IPOPT's own time per iteration
            # at n = 300
            "ipopt.limited_memory_aug_solver": "extended",
        })

    H = np.empty((D + 2, E))
    status, success, iters, kept, n_val, n_grad, n_hess = [], [], [], [], [], [], []
    # the LML's last factorisation per output, for the posterior (when the fit used every point)
    factors: list | None = [] if Xf is X else None
    obj0, obj = np.empty(E), np.empty(E)
    # one NLP for all outputs: only the callback's target column and the bounds change
    lml_cb = LMLCallback("lml", Xf, Yf[:, 0], hessian=exact,
                         row_noise=None if Rf is None else Rf[:, 0])
    h = ca.MX.sym("h", D + 2)
    f_expr = -lml_cb(h) + hyp_penalty(h, log_std_x, opts)
    g_expr = h[D] - h[D + 1]
    solver = ca.nlpsol("gp_fit", "ipopt", {"x": h, "f": f_expr, "g": g_expr}, ipopt_opts)
    objective = ca.Function("gp_obj", [h], [f_expr])
    for a in range(E):
        lml_cb.set_target(Yf[:, a], None if Rf is None else Rf[:, a])
        lbx, ubx = hyp_bounds(log_std_x, float(log_std_y[a]), opts)

        h_init = project_hyp(H0[:, a], lbx, ubx, log_snr_max)
        f_init = float(objective(h_init))
        starts = [h_init] + [
            project_hyp(h_init + opts.restart_scale * rng.standard_normal(D + 2), lbx, ubx,
                     log_snr_max)
            for _ in range(opts.restarts)
        ]
        best = None  # (objective, h, status, success, iterations) of the best start
        for x0 in starts:
            sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=-np.inf, ubg=log_snr_max)
            st = solver.stats()
            # IPOPT may relax bounds by ~1e-8: project, so the bounds hold exactly
            x = project_hyp(np.array(sol["x"], dtype=float).reshape(-1), lbx, ubx, log_snr_max)
            fx = float(objective(x))
            fx = fx if np.isfinite(fx) else np.inf
            if best is None or fx < best[0]:
                best = (fx, x, str(st["return_status"]), bool(st["success"]),
                        int(st.get("iter_count", 0)))
        kept_a = not best[0] <= f_init
        f_best, h_best = (f_init, h_init) if kept_a else best[:2]
        st_a, ok_a, it_a = best[2:]
        H[:, a] = h_best
        if factors is not None:
            factors.append(lml_cb.factors_at(h_best))
        obj0[a], obj[a] = f_init, f_best
        status.append(st_a)
        success.append(ok_a)
        iters.append(it_a)
        kept.append(kept_a)
        n_val.append(lml_cb.n_value)
        n_grad.append(lml_cb.n_grad)
        n_hess.append(lml_cb.n_hess)
        if not ok_a:
            warnings.warn(
                f"GP output {a}: IPOPT returned '{st_a}' after {it_a} iterations; "
                + ("kept the initial hyper-parameters (IPOPT's point was worse)"
                   if kept_a else "kept IPOPT's best iterate"),
                FitWarning,
                stacklevel=2,
            )
        if opts.verbose:
            print(f"GP output {a}: {st_a}, {it_a} iterations, "
                  f"penalised -LML {f_init:.6g} -> {f_best:.6g}")
    report = FitReport(
        status=tuple(status), success=tuple(success), iterations=tuple(iters),
        objective_init=obj0, objective=obj, kept_initial=tuple(kept),
        lml_evaluations=tuple(n_val), gradient_evaluations=tuple(n_grad),
        n_fit_points=Xf.shape[0], seconds=time.perf_counter() - t_start,
        hessian_evaluations=tuple(n_hess),
    )
    return GPModel(X, Y, H, fit_report=report, factors=factors, row_noise=R)
