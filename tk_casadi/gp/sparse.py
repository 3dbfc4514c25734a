"""Sparse GP dynamics models (FITC, as MATLAB PILCO's ``gp1``/``fitc``) and their fit.

:class:`SparseGPModel` is E independent SE-ARD GPs under the FITC approximation, with M
inducing inputs shared by all outputs (:mod:`tk_casadi.gp.fitc`). Its prediction and
moment matching have the form of the full GP's with the inducing inputs in place of the
training inputs, the FITC weights in place of ``beta`` and ``K_mm^-1 - Q^-1`` in place of
``(K + sigma^2 I)^-1``; moment matching is
:func:`~tk_casadi.gp.moment_matching.gp_moments_graph` itself, so
``tk_casadi.rollout.DynamicsData.from_model`` and the policy search take either model.

:func:`fit_sparse_gp` chooses the inducing inputs and the hyper-parameters:

1. initial hyper-parameters: a full GP fitted with :func:`~tk_casadi.gp.fit_gp` on a
   random subset of ``hyp_points`` training points (or the ``init_log_hyp`` given, e.g.
   the previous episode's);
2. initial inducing inputs: k-means centres of the standardised inputs (default) or a
   random subset of the training inputs (PILCO's ``train.m``), or the array given;
3. both optimised jointly on the sum over outputs of the FITC log marginal likelihood
   with ``hypCurb``'s penalties, the SNR constraint and the bounds of ``fit_gp`` (IPOPT,
   limited-memory Hessian, exact gradients w.r.t. hyper-parameters and inducing inputs).
   PILCO's ``train.m`` trains the full GP's hyper-parameters on all points and then the
   inducing inputs only; ``optimise_hyperparameters=False`` does the latter.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from tk_casadi.errors import DataError, FitWarning, NotPositiveDefiniteError
from tk_casadi.gp.base import KernelExpansionGP, readonly
from tk_casadi.gp.fit import (
    GPFitOptions,
    fit_gp,
    hyp_bounds,
    hyp_penalty,
    initial_log_hyp,
    project_hyp,
)
from tk_casadi.gp.fitc import (
    FITC_RIDGE,
    SparsePosterior,
    check_inducing,
    fitc_gradient,
    fitc_value,
    sparse_posterior,
)
from tk_casadi.gp.model import FitReport
from tk_casadi.gp.posterior import check_row_noise, check_training_data
from tk_casadi.symbolic import ValueGradientCallback
from tk_casadi.validation import Fields

__all__ = ["SparseFitReport", "SparseGPFitOptions", "SparseGPModel", "fit_sparse_gp",
           "kmeans_inducing"]


# ------------------------------------------------------------------------ options
@dataclass(frozen=True)
class SparseGPFitOptions:
    """Settings of :func:`fit_sparse_gp`; validated on construction."""

    init: str = "kmeans"
    """How the initial inducing inputs are chosen when only their number is given:
    ``"kmeans"`` (k-means centres of the inputs divided by their stds) or ``"subset"``
    (a random subset of the training inputs, as PILCO's ``train.m``)."""
    max_iter: int = 150
    """IPOPT iterations of the joint optimisation (>= 0; 0 keeps the initial point)."""
    tol: float = 1e-6
    """IPOPT's ``tol`` (> 0)."""
    acceptable_tol: float = 1e-4
    """IPOPT's ``acceptable_tol`` (> 0)."""
    max_wall_time: float = 600.0
    """Wall-clock budget of the joint optimisation in seconds (> 0)."""
    optimise_hyperparameters: bool = True
    """Optimise the hyper-parameters with the inducing inputs (False: PILCO's ``train.m``,
    inducing inputs only, hyper-parameters from the full GP)."""
    optimise_inducing: bool = True
    """Optimise the inducing inputs (False: keep the initial ones)."""
    hyp_points: int = 300
    """Training points (a random subset) of the full GP that gives the initial
    hyper-parameters when no ``init_log_hyp`` is given (>= 2)."""
    kmeans_iterations: int = 30
    """Lloyd iterations of the k-means initialisation (>= 1)."""
    ridge: float = FITC_RIDGE
    """Ridge added to the diagonal of ``K_mm`` (> 0; PILCO: 1e-6)."""
    gp: GPFitOptions = field(default_factory=GPFitOptions)
    """Penalties, bounds and SNR limit (shared with the full GP) and the options of the
    initial full-GP fit."""
    seed: int = 0
    """Seed of the :class:`numpy.random.Generator` for subsets and k-means (>= 0)."""
    verbose: bool = False
    """Print IPOPT's log."""

    def __post_init__(self) -> None:
        f = Fields(self)
        f.choice("init", ("kmeans", "subset"))
        f.integer("max_iter", minimum=0)
        f.real("tol", "acceptable_tol", "max_wall_time", "ridge", above=0.0)
        f.boolean("optimise_hyperparameters", "optimise_inducing", "verbose")
        f.integer("hyp_points", minimum=2)
        f.integer("kmeans_iterations", minimum=1)
        f.instance("gp", GPFitOptions)
        f.integer("seed", minimum=0)


@dataclass(frozen=True)
class SparseFitReport:
    """What happened in :func:`fit_sparse_gp`.

    Attributes
    ----------
    status : IPOPT's ``return_status`` of the joint optimisation ("not run" if skipped)
    success : whether IPOPT reported success
    iterations : IPOPT iterations
    objective_init : penalised negative FITC LML (summed over outputs) at the initial point
    objective : the same at the returned point
    kept_initial : True when IPOPT's point was worse and the initial point was kept
    lml_evaluations, gradient_evaluations : FITC LML values / gradients computed
    init_seconds : wall time of the initialisation (full-GP fit on a subset, k-means)
    seconds : wall time of the whole fit
    hyp_fit : FitReport of the initial full-GP fit, or None when ``init_log_hyp`` was given
    """

    status: str
    success: bool
    iterations: int
    objective_init: float
    objective: float
    kept_initial: bool
    lml_evaluations: int
    gradient_evaluations: int
    init_seconds: float
    seconds: float
    hyp_fit: FitReport | None = None


# -------------------------------------------------------------------------- model
@dataclass(frozen=True, eq=False)
class SparseGPModel(KernelExpansionGP):
    """E independent SE-ARD GPs under FITC, with shared inducing inputs (PILCO ``gp1``).

    Immutable, like :class:`~tk_casadi.gp.GPModel`: the arrays are read-only copies and
    the posterior and CasADi Functions are computed once.

    Attributes
    ----------
    inputs : (n, D) training inputs
    targets : (n, E) training targets
    log_hyp : (D+2, E) log-hyper-parameters (PILCO layout)
    inducing : (M, D) inducing inputs, ``1 <= M <= n``
    ridge : float, added to the diagonal of ``K_mm`` (PILCO: 1e-6)
    fit_report : SparseFitReport or None (None when built by :meth:`from_data`)
    posterior : SparsePosterior, ``beta`` (M, E) and ``iK`` (E, M, M), computed on
        construction (a :class:`~tk_casadi.errors.JitterWarning` reports any jitter)
    row_noise : (n, E) extra noise variances of the rows, added to ``Lambda``, or None
        (keyword only; see :class:`~tk_casadi.gp.GPModel`)

    Examples
    --------
    >>> import numpy as np
    >>> X = np.linspace(-2, 2, 40)[:, None]
    >>> H = np.array([[0.0], [0.0], [-3.0]])
    >>> model = SparseGPModel.from_data(X, np.sin(X), H, X[::4])
    >>> mean, var = model.predict(np.array([0.5]))
    >>> bool(abs(mean[0] - np.sin(0.5)) < 1e-2), model.n_inducing
    (True, 10)
    """

    inputs: np.ndarray
    targets: np.ndarray
    log_hyp: np.ndarray
    inducing: np.ndarray
    ridge: float = FITC_RIDGE
    fit_report: SparseFitReport | None = None
    posterior: SparsePosterior = field(init=False, repr=False)
    row_noise: np.ndarray | None = field(default=None, kw_only=True, repr=False)

    _PREDICT_NAME = "sparse_gp_predict"
    _MOMENTS_NAME = "sparse_gp_moments"
    _SINGLE_INPUT_BY_FUNCTION = False

    def __post_init__(self) -> None:
        X, Y, H = check_training_data(self.inputs, self.targets, self.log_hyp)
        if H is None:
            raise DataError("log_hyp is required")
        Z = check_inducing(self.inducing, X.shape[1], X.shape[0])
        ridge = float(self.ridge)
        if not (np.isfinite(ridge) and ridge > 0.0):
            raise DataError(f"ridge must be a finite number > 0, got {self.ridge!r}")
        for name, A in (("inputs", X), ("targets", Y), ("log_hyp", H), ("inducing", Z)):
            object.__setattr__(self, name, readonly(A))
        object.__setattr__(self, "ridge", ridge)
        R = check_row_noise(self.row_noise, X.shape[0], Y.shape[1])
        object.__setattr__(self, "row_noise", None if R is None else readonly(R))
        post = sparse_posterior(X, Y, H, Z, ridge, row_noise=R)
        for name in ("beta", "iK", "chol_mm", "chol_q", "lam", "jitter", "lml"):
            getattr(post, name).setflags(write=False)
        object.__setattr__(self, "posterior", post)
        object.__setattr__(self, "_moment_fns", {})

    @classmethod
    def from_data(cls, inputs, targets, log_hyp, inducing,
                  ridge: float = FITC_RIDGE, row_noise=None) -> SparseGPModel:
        """Model with given hyper-parameters and inducing inputs, without fitting.

        Parameters
        ----------
        inputs : (n, D), targets : (n, E), log_hyp : (D+2, E), inducing : (M, D)
        ridge : float, PILCO's 1e-6 by default
        row_noise : optional (n, E) extra noise variances per row
        """
        return cls(inputs, targets, log_hyp, inducing, ridge, row_noise=row_noise)

    @classmethod
    def fit(cls, inputs, targets, inducing=300, options: SparseGPFitOptions | None = None,
            init_log_hyp=None, row_noise=None) -> SparseGPModel:
        """:func:`fit_sparse_gp` (inducing inputs and hyper-parameters by FITC LML)."""
        return fit_sparse_gp(inputs, targets, inducing, options, init_log_hyp, row_noise)

    # -------------------------------------------------------------- sizes and fit info
    @property
    def centres(self) -> np.ndarray:
        """The inducing inputs: FITC's prediction is a kernel expansion over them."""
        return self.inducing

    @property
    def n_inducing(self) -> int:
        """Number of inducing inputs M."""
        return int(self.inducing.shape[0])

    @property
    def fit_status(self) -> tuple[str, ...]:
        """IPOPT status (one joint fit, repeated per output), or ``"not fitted"``."""
        if self.fit_report is None:
            return ("not fitted",) * self.output_dim
        return (self.fit_report.status,) * self.output_dim

    def log_marginal_likelihood(self, total: bool = False):
        """FITC log marginal likelihood of the training targets, per output (E,) or summed."""
        per = np.array(self.posterior.lml)
        return float(per.sum()) if total else per

    def moments_function(self) -> ca.Function:
        """``casadi.Function`` ``(m[D], s[D, D]) -> (M[E], S[E, E], V[D, E])``, cached.

        PILCO ``gp1``: :func:`~tk_casadi.gp.moment_matching.gp_moments_graph` with the
        inducing inputs, the FITC weights and ``K_mm^-1 - Q^-1`` as constants.
        """
        return self._moments_function(True)

    def moments(self, m, s):
        """Predictive moments at ``x ~ N(m, s)``, with model uncertainty (PILCO ``gp1``).

        Parameters
        ----------
        m : (D,) mean; s : (D, D) covariance (numbers, or SX/MX symbols)

        Returns
        -------
        M : (E,), S : (E, E) (no noise), V : (D, E) ``inv(s) cov[x, f]``
            NumPy arrays for numeric arguments; CasADi expressions otherwise.
        """
        return self._moments(m, s, True)


# ------------------------------------------------------------------- initialisation
def kmeans_inducing(inputs, n_inducing: int, rng: np.random.Generator,
                    iterations: int = 30) -> np.ndarray:
    """k-means centres of the inputs (divided by their stds), as initial inducing inputs.

    k-means++ seeding, then Lloyd iterations; an empty cluster is re-seeded at the point
    farthest from its centre.

    Parameters
    ----------
    inputs : (n, D) array, n >= n_inducing
    n_inducing : int, M >= 1
    rng : numpy.random.Generator
    iterations : int, Lloyd iterations

    Returns
    -------
    (M, D) array in the units of ``inputs``
    """
    X = np.asarray(inputs, dtype=float)
    n = X.shape[0]
    M = int(n_inducing)
    if not 1 <= M <= n:
        raise DataError(f"k-means needs 1 <= M <= n, got M = {M}, n = {n}")
    scale = X.std(0)
    scale = np.where(scale > 0.0, scale, 1.0)
    Xs = X / scale
    sq = (Xs * Xs).sum(1)
    centres = np.empty((M, X.shape[1]))
    centres[0] = Xs[rng.integers(n)]
    d2 = ((Xs - centres[0]) ** 2).sum(1)
    for k in range(1, M):
        total = d2.sum()
        i = rng.choice(n, p=d2 / total) if total > 0.0 else rng.integers(n)
        centres[k] = Xs[i]
        d2 = np.minimum(d2, ((Xs - centres[k]) ** 2).sum(1))
    for _ in range(iterations):
        dist = sq[:, None] + (centres * centres).sum(1)[None, :] - 2.0 * Xs @ centres.T
        label = dist.argmin(1)
        counts = np.bincount(label, minlength=M)
        new = np.zeros_like(centres)
        np.add.at(new, label, Xs)
        empty = counts == 0
        new[~empty] /= counts[~empty, None]
        if empty.any():
            far = np.argsort(dist[np.arange(n), label])[::-1]
            new[empty] = Xs[far[: int(empty.sum())]]
        if np.allclose(new, centres, rtol=0.0, atol=1e-12):
            centres = new
            break
        centres = new
    return centres * scale


# ---------------------------------------------------------------------- the fit
#: The initial point's ``log(alpha / sigma)`` is kept this far below ``log snr_max``.
_SNR_MARGIN = 0.01

class _FITCObjective(ValueGradientCallback):
    """``z -> sum_a FITC LML_a`` with an exact Jacobian (NumPy), over
    ``z = [log_hyp[:, 0]; ...; log_hyp[:, E-1]; inducing.ravel()]``.

    A non-positive-definite ``K_mm`` gives ``-inf``. The factorisations of the last point
    are kept, so the gradient IPOPT asks for at an accepted point costs only its own part.
    """

    def __init__(self, name: str, X: np.ndarray, Y: np.ndarray, M: int, ridge: float,
                 row_noise: np.ndarray | None = None):
        ca.Callback.__init__(self)
        self._X, self._Y, self._ridge, self._R = X, Y, ridge, row_noise
        self._D, self._E, self._M = X.shape[1], Y.shape[1], M
        self.nz = self._E * (self._D + 2) + M * self._D
        self._key: bytes | None = None
        self._val = 0.0
        self._grad: np.ndarray | None = None
        self._parts: list | None = None
        self.n_value = 0
        self.n_grad = 0
        self.n_vars = self.nz
        self.construct(name, {})

    def split(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``z`` -> (log_hyp (D+2, E), inducing (M, D))."""
        D, E = self._D, self._E
        nh = E * (D + 2)
        return z[:nh].reshape(E, D + 2).T.copy(), z[nh:].reshape(self._M, D).copy()

    def _at(self, z: np.ndarray) -> None:
        """Value at ``z``, keeping each output's factorisation for the gradient."""
        key = z.tobytes()
        if key == self._key:
            return
        self.n_value += 1
        H, Z = self.split(z)
        total, parts = 0.0, []
        try:
            for a in range(self._E):
                lml, pa = fitc_value(self._X, self._Y[:, a], H[:, a], Z, self._ridge,
                                     None if self._R is None else self._R[:, a])
                total += lml
                parts.append(pa)
        except NotPositiveDefiniteError:
            total, parts = -np.inf, None
        self._key, self._val, self._parts, self._grad = key, total, parts, None

    def value(self, z: np.ndarray) -> float:
        self._at(z)
        return self._val

    def gradient(self, z: np.ndarray) -> np.ndarray:
        self._at(z)
        if self._grad is None:
            self.n_grad += 1
            if self._parts is None:
                self._grad = np.full(self.nz, np.nan)
            else:
                gH = np.empty((self._D + 2, self._E))
                gZ = np.zeros((self._M, self._D))
                for a, pa in enumerate(self._parts):
                    gH[:, a], gz = fitc_gradient(pa)
                    gZ += gz
                self._grad = np.concatenate([gH.T.ravel(), gZ.ravel()])
            self._parts = None  # the factors are large (M x n per output)
        return self._grad


def fit_sparse_gp(inputs, targets, inducing=300, options: SparseGPFitOptions | None = None,
                  init_log_hyp=None, row_noise=None) -> SparseGPModel:
    """Fit a FITC sparse GP: inducing inputs and hyper-parameters by the FITC LML.

    Parameters
    ----------
    inputs : (n, D) array_like, n >= 2
    targets : (n, E) array_like (a 1-D array is read as E = 1)
    inducing : int M (1 <= M <= n; initial inducing inputs by ``options.init``) or an
        (M, D) array of initial inducing inputs (e.g. the previous episode's)
    options : SparseGPFitOptions, optional
    init_log_hyp : (D+2, E) array_like, optional; without it a full GP is fitted on a
        random subset of ``options.hyp_points`` points to give the initial point
    row_noise : (n, E) array_like, optional; known extra noise variances per row and
        output (>= 0), added to FITC's diagonal ``Lambda`` in the fit and the posterior
        (as :func:`~tk_casadi.gp.fit_gp`'s); the model keeps them

    Returns
    -------
    SparseGPModel
        With a :class:`SparseFitReport`. A failed IPOPT status does not raise: the better
        of IPOPT's point and the initial point is kept, with a
        :class:`~tk_casadi.errors.FitWarning`.

    Raises
    ------
    DataError
        Malformed data (as :func:`~tk_casadi.gp.fit_gp`), ``M`` outside ``[1, n]``,
        inducing inputs of the wrong width or with NaN/Inf entries.
    """
    t_start = time.perf_counter()
    opts = SparseGPFitOptions() if options is None else options
    if not isinstance(opts, SparseGPFitOptions):
        raise TypeError(f"options must be a SparseGPFitOptions, got {type(opts).__name__}")
    X, Y, H0 = check_training_data(inputs, targets, init_log_hyp, min_points=2)
    H0 = None if H0 is None else np.array(H0, dtype=float)  # projected in place below
    n, D = X.shape
    E = Y.shape[1]
    R = check_row_noise(row_noise, n, E)
    rng = np.random.default_rng(opts.seed)
    if isinstance(inducing, (int, np.integer)) and not isinstance(inducing, bool):
        M = int(inducing)
        if M < 1:
            raise DataError(f"need at least one inducing input, got M = {M}")
        if M > n:
            raise DataError(f"more inducing inputs than training points (M = {M} > n = {n}); "
                            "use the full GP instead")
        if opts.init == "kmeans":
            Z0 = kmeans_inducing(X, M, rng, opts.kmeans_iterations)
        else:
            Z0 = X[np.sort(rng.choice(n, size=M, replace=False))]
    else:
        Z0 = check_inducing(inducing, D, n)
        M = Z0.shape[0]
    hyp_fit = None
    if H0 is None:
        if n > opts.hyp_points:
            idx = np.sort(rng.choice(n, size=opts.hyp_points, replace=False))
        else:
            idx = np.arange(n)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FitWarning)  # the joint fit follows
            full = fit_gp(X[idx], Y[idx], opts.gp,
                          row_noise=None if R is None else R[idx])
        H0, hyp_fit = np.array(full.log_hyp), full.fit_report
    init_seconds = time.perf_counter() - t_start

    # bounds, penalty and SNR constraint of fit_gp, per output
    gopts = opts.gp
    log_std = initial_log_hyp(X, Y)  # rows: log std(x_d), log std(y), log std(y) - log 10
    log_std_x, log_std_y = log_std[:D, 0], log_std[D]
    log_snr_max = float(np.log(gopts.snr_max))
    lb_h, ub_h = np.empty((D + 2, E)), np.empty((D + 2, E))
    for a in range(E):
        lb_h[:, a], ub_h[:, a] = hyp_bounds(log_std_x, float(log_std_y[a]), gopts)
        # strictly inside the SNR bound: IPOPT starts at an interior point
        H0[:, a] = project_hyp(H0[:, a], lb_h[:, a], ub_h[:, a], log_snr_max - _SNR_MARGIN)
    if not opts.optimise_hyperparameters:
        lb_h, ub_h = H0.copy(), H0.copy()
    z0 = np.concatenate([H0.T.ravel(), Z0.ravel()])
    lbz = np.concatenate([lb_h.T.ravel(), np.full(M * D, -np.inf) if opts.optimise_inducing
                          else Z0.ravel()])
    ubz = np.concatenate([ub_h.T.ravel(), np.full(M * D, np.inf) if opts.optimise_inducing
                          else Z0.ravel()])

    lml = _FITCObjective("fitc_lml", X, Y, M, opts.ridge, R)
    z = ca.MX.sym("z", lml.nz)
    nh = D + 2
    penalty = sum(hyp_penalty(z[a * nh:(a + 1) * nh], log_std_x, gopts) for a in range(E))
    f_expr = -lml(z) + penalty
    g_expr = ca.vertcat(*[z[a * nh + D] - z[a * nh + D + 1] for a in range(E)])
    objective = ca.Function("fitc_objective", [z], [f_expr])
    f_init = float(objective(z0))

    status, success, iters = "not run", True, 0
    z_best, f_best = z0, f_init
    if opts.max_iter > 0 and (opts.optimise_hyperparameters or opts.optimise_inducing):
        solver = ca.nlpsol("fitc_fit", "ipopt", {"x": z, "f": f_expr, "g": g_expr}, {
            "ipopt.print_level": 5 if opts.verbose else 0,
            "print_time": opts.verbose,
            "ipopt.sb": "yes",
            "ipopt.hessian_approximation": "limited-memory",
            "ipopt.limited_memory_max_history": 20,
            # measured on a FITC fit (n = 800, D = 6, M = 60): after 150 iterations
            # -1760.7 instead of -1765.0 for 160 instead of 495 LML values
            "ipopt.limited_memory_initialization": "scalar2",
            "ipopt.max_soc": 0,
            # The first L-BFGS step is -grad / init_val on IPOPT's scaled problem (largest
            # gradient entry 100). With the default 1 it was a step of 100 in a log
            # length-scale, deep into hypCurb's x^30 penalty (objective -1.1e4 -> +5e7 on
            # helicopter data, n = 600, M = 50), and 30 iterations did not recover the
            # start; 1e3 gave -1.34e4 in the same 30 iterations.
            "ipopt.limited_memory_init_val": 1e3,
            "ipopt.max_iter": int(opts.max_iter),
            "ipopt.max_wall_time": float(opts.max_wall_time),
            "ipopt.tol": float(opts.tol),
            "ipopt.acceptable_tol": float(opts.acceptable_tol),
            "ipopt.acceptable_iter": 5,
            "error_on_fail": False,
        })
        sol = solver(x0=z0, lbx=lbz, ubx=ubz, lbg=-np.inf, ubg=log_snr_max)
        st = solver.stats()
        status, success = str(st["return_status"]), bool(st["success"])
        iters = int(st.get("iter_count", 0))
        zx = np.array(sol["x"], dtype=float).reshape(-1)
        Hx, _ = lml.split(zx)
        for a in range(E):  # IPOPT may relax bounds by ~1e-8: project
            Hx[:, a] = project_hyp(Hx[:, a], lb_h[:, a], ub_h[:, a], log_snr_max)
        zx[: E * nh] = Hx.T.ravel()
        fx = float(objective(zx))
        if np.isfinite(fx) and fx <= f_init:
            z_best, f_best = zx, fx
        if not success:
            warnings.warn(f"sparse GP fit: IPOPT returned '{status}' after {iters} iterations; "
                          + ("kept the initial point (IPOPT's point was worse)"
                             if z_best is z0 else "kept IPOPT's iterate"),
                          FitWarning, stacklevel=2)
    H, Z = lml.split(z_best)
    report = SparseFitReport(
        status=status, success=success, iterations=iters, objective_init=f_init,
        objective=f_best, kept_initial=z_best is z0, lml_evaluations=lml.n_value,
        gradient_evaluations=lml.n_grad, init_seconds=init_seconds,
        seconds=time.perf_counter() - t_start, hyp_fit=hyp_fit)
    return SparseGPModel(X, Y, H, Z, opts.ridge, fit_report=report, row_noise=R)
