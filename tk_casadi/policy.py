"""Policies: the RBF network of paper eq. (8) (PILCO's ``congp``) and a linear policy.

A policy maps the (trig-augmented) state to an unsquashed action ``a``, which is then
squashed into the bounds by ``u = u_max (9 sin a + sin 3a) / 8``. Its parameters live in a
typed object with a flat-vector view for the NLP; :meth:`moments` propagates a Gaussian
input ``N(m, s)`` exactly (RBF mean function, PILCO ``gp2``) followed by the squashing
(PILCO ``gSat``), returning the action mean, covariance and ``inv(s) cov[x, u]``.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import casadi as ca
import numpy as np

from tk_casadi.errors import DataError, OptionError
from tk_casadi.gp.kernel import se_ard
from tk_casadi.gp.moment_matching import gp_moments_graph
from tk_casadi.moments import squash_moments_graph
from tk_casadi.validation import check_int, check_real

__all__ = ["DemonstrationFit", "LinearPolicy", "LinearPolicyParams", "Policy", "RBFPolicy",
           "RBFPolicyParams", "fit_to_demonstrations"]

#: congp fixes the RBF network's signal std to 1 and its noise std to 0.01.
_RBF_LOG_SIGNAL = 0.0
_RBF_LOG_NOISE = float(np.log(0.01))


def _check_u_max(u_max) -> np.ndarray:
    u = np.atleast_1d(np.asarray(u_max, dtype=float))
    if u.ndim != 1 or not np.all(np.isfinite(u)) or np.any(u <= 0):
        raise OptionError(f"u_max must be a vector of positive action bounds, got {u_max!r}")
    return u


class Policy(abc.ABC):
    """Interface shared by all policies.

    Attributes
    ----------
    input_dim : int, ``d`` (length of the policy input)
    u_max : (F,) array, half-width of the action range
    u_offset : (F,) array, its centre: actions lie in ``u_offset ± u_max``
    """

    input_dim: int
    u_max: np.ndarray
    u_offset: np.ndarray

    def _set_bounds(self, u_max, u_offset) -> None:
        self.u_max = _check_u_max(u_max)
        off = np.zeros(self.u_max.size) if u_offset is None else np.asarray(u_offset, float)
        off = np.broadcast_to(off.reshape(-1), self.u_max.shape).copy()
        if not np.all(np.isfinite(off)):
            raise OptionError(f"u_offset must be finite, got {u_offset!r}")
        self.u_offset = off

    @classmethod
    def for_bounds(cls, input_dim: int, low, high, **kwargs):
        """A policy with actions in ``[low, high]`` (centre u_offset, half-width u_max)."""
        low = np.atleast_1d(np.asarray(low, float))
        high = np.atleast_1d(np.asarray(high, float))
        if low.shape != high.shape or np.any(high <= low):
            raise OptionError(f"action bounds must satisfy low < high, got {low} and {high}")
        return cls(input_dim, (high - low) / 2, u_offset=(high + low) / 2, **kwargs)

    @property
    def action_dim(self) -> int:
        return int(self.u_max.size)

    @property
    @abc.abstractmethod
    def n_params(self) -> int:
        """Length of the flat parameter vector."""

    @abc.abstractmethod
    def flatten(self, params) -> np.ndarray:
        """Typed parameters -> flat vector."""

    @abc.abstractmethod
    def unflatten(self, theta):
        """Flat vector -> typed parameters (numbers) or a dict of expressions (symbols)."""

    @abc.abstractmethod
    def initial_params(self, rng: np.random.Generator, mean: np.ndarray, cov: np.ndarray):
        """A random initial parameter set around the input distribution ``N(mean, cov)``."""

    @abc.abstractmethod
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds on the flat parameter vector (``±inf`` where free)."""

    @abc.abstractmethod
    def _unsquashed_moments(self, theta, m, s):
        """Mean (F,1), covariance (F,F) and inv(s) cov[x, a] (d,F) of the unsquashed action."""

    @abc.abstractmethod
    def _unsquashed_action(self, theta, x):
        """Unsquashed action (F,1) at a deterministic input ``x`` (d,1)."""

    def _check_theta(self, theta) -> None:
        """Raise DataError unless ``theta`` (numbers or symbols) has n_params entries."""
        size = theta.numel() if isinstance(theta, (ca.DM, ca.SX, ca.MX)) else np.size(theta)
        if size != self.n_params:
            raise DataError(f"expected {self.n_params} parameters, got {size}")

    def precompute(self, theta):
        """What :meth:`moments` needs of ``theta`` alone, whatever the input distribution
        (None: nothing). A rollout computes it once and hands it to every step's
        :meth:`moments` (``pre``), instead of repeating it in each of the H steps."""
        return None

    def moments(self, theta, m, s, pre=None):
        """Moments of the squashed action at ``x ~ N(m, s)``.

        Parameters
        ----------
        theta : (n_params,) flat parameters (numbers or symbols)
        m : (d, 1), s : (d, d)
        pre : optional, :meth:`precompute` of the same ``theta``

        Returns
        -------
        M : (F, 1), S : (F, F), C : (d, F) = ``inv(s) cov[x, u]``
        """
        self._check_theta(theta)
        Ma, Sa, Ca = (self._unsquashed_moments(theta, m, s) if pre is None
                      else self._unsquashed_moments(theta, m, s, pre))
        M, S, C2 = squash_moments_graph(Ma, Sa, ca.DM(self.u_max))
        return M + ca.DM(self.u_offset), S, ca.mtimes(Ca, C2)

    def action_function(self) -> ca.Function:
        """``casadi.Function`` ``(theta, x) -> u``: the squashed action at a known input."""
        fn = self.__dict__.get("_action_fn")
        if fn is None:
            th = ca.MX.sym("theta", self.n_params)
            x = ca.MX.sym("x", self.input_dim)
            a = self._unsquashed_action(th, x)
            u = ca.DM(self.u_offset) + ca.DM(self.u_max) * (9 * ca.sin(a) + ca.sin(3 * a)) / 8
            fn = ca.Function("policy_action", [th, x], [u], ["theta", "x"], ["u"])
            self.__dict__["_action_fn"] = fn
        return fn

    def action(self, theta: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Squashed action (F,) at input ``x`` (d,) with numeric parameters."""
        self._check_theta(theta)
        if np.size(x) != self.input_dim:
            raise DataError(f"x must have {self.input_dim} entries, got {np.size(x)}")
        return np.asarray(self.action_function()(theta, x)).reshape(-1)


# ------------------------------------------------------------------------------ RBF
@dataclass(frozen=True)
class RBFPolicyParams:
    """Parameters of the RBF policy.

    Attributes
    ----------
    inputs : (N, d) pseudo-inputs (basis-function centres)
    targets : (N, F) pseudo-targets
    log_lengthscales : (d, F) log length-scales of the basis functions
    """

    inputs: np.ndarray
    targets: np.ndarray
    log_lengthscales: np.ndarray


class RBFPolicy(Policy):
    """Radial-basis-function network policy (paper eq. 8; PILCO ``congp`` + ``gSat``).

    ``a(x) = sum_s beta_s k(x_s, x)``, ``beta = (K + 0.01^2 I)^-1 y`` over ``N`` pseudo
    inputs ``x_s`` with pseudo targets ``y``; SE kernel with unit signal variance and
    free length-scales, as in PILCO.

    Parameters
    ----------
    input_dim : int, ``d``
    u_max : (F,) action bounds
    n_basis : int, ``N`` (PILCO's cart-pole uses 50; 10 is enough for quick studies)
    max_log_lengthscale, min_log_lengthscale : bounds on the log length-scales
    """

    def __init__(self, input_dim: int, u_max, n_basis: int = 10,
                 min_log_lengthscale: float = float(np.log(1e-2)),
                 max_log_lengthscale: float = float(np.log(1e2)), u_offset=None) -> None:
        self.input_dim = check_int(input_dim, "RBFPolicy.input_dim", minimum=1)
        self.n_basis = check_int(n_basis, "RBFPolicy.n_basis", minimum=1)
        lo = check_real(min_log_lengthscale, "RBFPolicy.min_log_lengthscale")
        hi = check_real(max_log_lengthscale, "RBFPolicy.max_log_lengthscale", above=lo)
        self._set_bounds(u_max, u_offset)
        self._ll_bounds = (lo, hi)

    @property
    def n_params(self) -> int:
        N, d, F = self.n_basis, self.input_dim, self.action_dim
        return N * d + N * F + d * F

    def flatten(self, params: RBFPolicyParams) -> np.ndarray:
        N, d, F = self.n_basis, self.input_dim, self.action_dim
        shapes = {"inputs": (N, d), "targets": (N, F), "log_lengthscales": (d, F)}
        for name, shp in shapes.items():
            if np.shape(getattr(params, name)) != shp:
                raise DataError(f"RBFPolicyParams.{name} must have shape {shp}")
        return np.concatenate([np.ravel(params.inputs, order="F"),
                               np.ravel(params.targets, order="F"),
                               np.ravel(params.log_lengthscales, order="F")])

    def _split(self, theta):
        N, d, F = self.n_basis, self.input_dim, self.action_dim
        i1, i2 = N * d, N * d + N * F
        return (ca.reshape(theta[:i1], N, d), ca.reshape(theta[i1:i2], N, F),
                ca.reshape(theta[i2:], d, F))

    def unflatten(self, theta) -> RBFPolicyParams:
        th = np.asarray(theta, dtype=float).reshape(-1)
        if th.size != self.n_params:
            raise DataError(f"expected {self.n_params} parameters, got {th.size}")
        Xp, Yp, L = (np.array(a) for a in self._split(ca.DM(th)))
        return RBFPolicyParams(inputs=Xp, targets=Yp, log_lengthscales=L)

    def initial_params(self, rng: np.random.Generator, mean: np.ndarray,
                       cov: np.ndarray) -> np.ndarray:
        """Centres drawn from ``N(mean, cov)``, targets ``0.1 N(0, 1)``, length-scales 1.

        This is PILCO's initialisation of ``congp`` around the initial state.
        """
        mean = np.asarray(mean, dtype=float).reshape(-1)
        if mean.size != self.input_dim:
            raise DataError(f"mean must have {self.input_dim} entries")
        Xp = rng.multivariate_normal(mean, np.asarray(cov, dtype=float), size=self.n_basis)
        Yp = 0.1 * rng.standard_normal((self.n_basis, self.action_dim))
        L = np.zeros((self.input_dim, self.action_dim))
        return self.flatten(RBFPolicyParams(Xp, Yp, L))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        N, d, F = self.n_basis, self.input_dim, self.action_dim
        lb = np.full(self.n_params, -np.inf)
        ub = np.full(self.n_params, np.inf)
        lb[N * d + N * F:] = self._ll_bounds[0]
        ub[N * d + N * F:] = self._ll_bounds[1]
        return lb, ub

    def _log_hyp(self, L):
        F = self.action_dim
        return ca.vertcat(L, _RBF_LOG_SIGNAL * ca.DM.ones(1, F), _RBF_LOG_NOISE * ca.DM.ones(1, F))

    def _beta(self, Xp, Yp, L):
        cols = []
        N = self.n_basis
        H = self._log_hyp(L)
        for a in range(self.action_dim):
            K = se_ard(Xp, Xp, H[:, a]) + np.exp(2 * _RBF_LOG_NOISE) * ca.DM.eye(N)
            cols.append(ca.solve(K, Yp[:, a]))
        return ca.horzcat(*cols)

    def precompute(self, theta):
        """The weights ``beta = (K + 0.01^2 I)^-1 y`` (N, F): an N x N solve that does not
        depend on the input distribution. Computed once per rollout instead of in every
        step, a return + gradient of the swing-up's policy (N = 50, H = 40) costs
        less (issue 22: the repeated solves were a quarter of it at n = 40)."""
        Xp, Yp, L = self._split(theta)
        return self._beta(Xp, Yp, L)

    def _unsquashed_moments(self, theta, m, s, pre=None):
        Xp, Yp, L = self._split(theta)
        beta = self._beta(Xp, Yp, L) if pre is None else pre
        return gp_moments_graph(Xp, beta, None, self._log_hyp(L), m, s, model_uncertainty=False)

    def _unsquashed_action(self, theta, x):
        Xp, Yp, L = self._split(theta)
        beta = self._beta(Xp, Yp, L)
        H = self._log_hyp(L)
        outs = [ca.dot(se_ard(Xp, ca.reshape(x, 1, self.input_dim), H[:, a]), beta[:, a])
                for a in range(self.action_dim)]
        return ca.vertcat(*outs)


# --------------------------------------------------------------------------- linear
@dataclass(frozen=True)
class LinearPolicyParams:
    """``a = W x + b``.

    Attributes
    ----------
    W : (F, d) gain, b : (F,) offset
    """

    W: np.ndarray
    b: np.ndarray


class LinearPolicy(Policy):
    """Linear policy ``u = squash(W x + b)``; its Gaussian moments are closed-form."""

    def __init__(self, input_dim: int, u_max, u_offset=None) -> None:
        self.input_dim = check_int(input_dim, "LinearPolicy.input_dim", minimum=1)
        self._set_bounds(u_max, u_offset)

    @property
    def n_params(self) -> int:
        return self.action_dim * self.input_dim + self.action_dim

    def flatten(self, params: LinearPolicyParams) -> np.ndarray:
        F, d = self.action_dim, self.input_dim
        if np.shape(params.W) != (F, d) or np.size(params.b) != F:
            raise DataError(f"LinearPolicyParams needs W {(F, d)} and b ({F},)")
        return np.concatenate([np.ravel(params.W, order="F"), np.ravel(params.b)])

    def _split(self, theta):
        F, d = self.action_dim, self.input_dim
        return ca.reshape(theta[: F * d], F, d), ca.reshape(theta[F * d:], F, 1)

    def unflatten(self, theta) -> LinearPolicyParams:
        th = np.asarray(theta, dtype=float).reshape(-1)
        if th.size != self.n_params:
            raise DataError(f"expected {self.n_params} parameters, got {th.size}")
        W, b = self._split(ca.DM(th))
        return LinearPolicyParams(W=np.array(W), b=np.array(b).reshape(-1))

    def initial_params(self, rng: np.random.Generator, mean: np.ndarray,
                       cov: np.ndarray) -> np.ndarray:
        F, d = self.action_dim, self.input_dim
        scale = 0.1 / np.sqrt(np.maximum(np.diag(np.asarray(cov, dtype=float)), 1e-6))
        W = rng.standard_normal((F, d)) * scale
        return self.flatten(LinearPolicyParams(W=W, b=-W @ np.asarray(mean).reshape(-1)))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.full(self.n_params, -np.inf), np.full(self.n_params, np.inf)

    def _unsquashed_moments(self, theta, m, s):
        W, b = self._split(theta)
        return ca.mtimes(W, m) + b, ca.mtimes(ca.mtimes(W, s), W.T), W.T

    def _unsquashed_action(self, theta, x):
        W, b = self._split(theta)
        return ca.mtimes(W, x) + b


# ------------------------------------------------------------------ demonstrations
@dataclass(frozen=True)
class DemonstrationFit:
    """Result of :func:`fit_to_demonstrations`.

    Attributes
    ----------
    theta : (n_params,) fitted flat parameters
    error : float, mean over samples of ``sum_f ((u_f - u*_f) / u_max_f)^2`` at ``theta``
    initial_error : float, the same at the starting parameters
    status : str, IPOPT's return status
    iterations : int
    """

    theta: np.ndarray
    error: float
    initial_error: float
    status: str
    iterations: int


def _unsquash(v: np.ndarray) -> np.ndarray:
    """Inverse of ``(9 sin a + sin 3a) / 8`` on ``[-pi/2, pi/2]`` (``v`` clipped to [-1, 1])."""
    grid = np.linspace(-np.pi / 2, np.pi / 2, 4001)
    return np.interp(np.clip(v, -1.0, 1.0), (9 * np.sin(grid) + np.sin(3 * grid)) / 8, grid)


def _demonstration_start(policy: Policy, inputs: np.ndarray, actions: np.ndarray,
                         rng: np.random.Generator) -> np.ndarray:
    """A least-squares start for :func:`fit_to_demonstrations`.

    The demonstrated actions are unsquashed (``a* = squash^-1((u - u_offset) / u_max)``),
    so that with the nonlinear parameters fixed the unsquashed action is linear in the
    rest. Linear policy: ``W, b`` by least squares. RBF policy: centres by k-means on the
    standardised inputs (SciPy ``kmeans2``, ``++`` start), length-scales 3x the input
    std, then the weights ``beta`` by ridge least squares and the pseudo targets
    ``y = (K + 0.01^2 I) beta``.
    """
    from scipy.cluster.vq import kmeans2

    A = _unsquash((actions - policy.u_offset) / policy.u_max)
    n = inputs.shape[0]
    if isinstance(policy, LinearPolicy):
        Phi = np.hstack([inputs, np.ones((n, 1))])
        coef = np.linalg.lstsq(Phi, A, rcond=None)[0]
        return policy.flatten(LinearPolicyParams(W=coef[:-1].T, b=coef[-1]))
    if not isinstance(policy, RBFPolicy):
        return np.zeros(policy.n_params)
    mu, sd = inputs.mean(axis=0), np.maximum(inputs.std(axis=0), 1e-3)
    N = policy.n_basis
    if n >= N:
        seed = int(rng.integers(2**31 - 1))
        centres, _ = kmeans2((inputs - mu) / sd, N, minit="++", seed=seed)
        centres = centres * sd + mu
    else:
        centres = inputs[rng.choice(n, size=N, replace=True)]
    lo, hi = policy._ll_bounds
    ell = np.clip(np.log(3.0 * sd), lo, hi)
    hyp = np.concatenate([ell, [_RBF_LOG_SIGNAL, _RBF_LOG_NOISE]])   # congp's kernel
    Phi = se_ard(inputs, centres, hyp)                                   # (n, N)
    K = se_ard(centres, centres, hyp) + np.exp(2 * _RBF_LOG_NOISE) * np.eye(N)
    ridge = 1e-6 * n
    beta = np.linalg.solve(Phi.T @ Phi + ridge * np.eye(N), Phi.T @ A)  # (N, F)
    return policy.flatten(RBFPolicyParams(
        inputs=centres, targets=K @ beta,
        log_lengthscales=np.repeat(ell[:, None], policy.action_dim, axis=1)))


def fit_to_demonstrations(policy: Policy, inputs, actions, theta0=None,
                          rng: np.random.Generator | None = None,
                          max_iter: int = 150, starts: int = 1) -> DemonstrationFit:
    """Fit a policy's squashed action to demonstrated actions by least squares (IPOPT).

    Minimises ``mean_i sum_f ((pi_theta(z_i)_f - u_if) / u_max_f)^2`` over the flat
    parameters within :meth:`Policy.bounds`, with a limited-memory Hessian; the objective
    is the policy's own :meth:`Policy.action_function` mapped over the samples, so the
    fitted policy is exactly the one the search and the rollout use. This is behaviour
    cloning: it gives a first policy that already flies (the jump start of paper section
    4), which PILCO then improves on the learned model.

    Parameters
    ----------
    policy : Policy
    inputs : (n, d) policy inputs (``augmented_inputs`` of the demonstrated states)
    actions : (n, F) demonstrated actions, inside the policy's action bounds
    theta0 : optional starting parameters (default: a least-squares start, see
        :func:`_demonstration_start`)
    rng : numpy Generator for the default start's centres (default: seed 0)
    max_iter : IPOPT iteration limit
    starts : without ``theta0``, how many least-squares starts (k-means drawn anew each
        time) are optimised; the lowest error wins. The objective has many poor local
        minima (10-RBF clones of the quadcopter autopilot, 150 iterations, ended between
        0.010 and 0.098 over six starts on the same data), so a few starts pay.

    Raises
    ------
    DataError
        On wrong shapes, fewer than two samples, or non-finite entries.
    """
    Z = np.asarray(inputs, dtype=float)
    U = np.asarray(actions, dtype=float)
    if Z.ndim != 2 or Z.shape[1] != policy.input_dim:
        raise DataError(f"inputs must have shape (n, {policy.input_dim}), got {Z.shape}")
    if U.shape != (Z.shape[0], policy.action_dim):
        raise DataError(f"actions must have shape ({Z.shape[0]}, {policy.action_dim}), "
                        f"got {U.shape}")
    if Z.shape[0] < 2:
        raise DataError("fit_to_demonstrations needs at least two samples")
    if not (np.all(np.isfinite(Z)) and np.all(np.isfinite(U))):
        raise DataError("demonstrations contain NaN or Inf entries")
    check_int(max_iter, "fit_to_demonstrations.max_iter", minimum=1)
    check_int(starts, "fit_to_demonstrations.starts", minimum=1)
    if theta0 is None:
        rng = rng or np.random.default_rng(0)
        candidates = [_demonstration_start(policy, Z, U, rng) for _ in range(starts)]
    else:
        candidates = [np.asarray(theta0, dtype=float).reshape(-1)]
    for c in candidates:
        policy._check_theta(c)
    th = ca.MX.sym("theta", policy.n_params)
    pred = policy.action_function().map(Z.shape[0])(th, ca.DM(Z.T))
    err = (pred - ca.DM(U.T)) / ca.DM(policy.u_max)
    objective = ca.sumsqr(err) / Z.shape[0]
    solver = ca.nlpsol("demonstration_fit", "ipopt", {"x": th, "f": objective},
                       {"ipopt.max_iter": int(max_iter), "ipopt.print_level": 0,
                        "ipopt.sb": "yes", "print_time": False,
                        "ipopt.hessian_approximation": "limited-memory"})
    lb, ub = policy.bounds()
    f_obj = ca.Function("demonstration_error", [th], [objective])
    best = None
    for theta0 in candidates:
        sol = solver(x0=theta0, lbx=lb, ubx=ub)
        stats = solver.stats()
        fit = DemonstrationFit(theta=np.asarray(sol["x"], dtype=float).reshape(-1),
                               error=float(sol["f"]), initial_error=float(f_obj(theta0)),
                               status=str(stats["return_status"]),
                               iterations=int(stats.get("iter_count", 0)))
        if np.isfinite(fit.error) and (best is None or fit.error < best.error):
            best = fit
    if best is None:
        raise DataError("fit_to_demonstrations: every start ended with a non-finite error")
    return best
