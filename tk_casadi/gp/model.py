"""The GP dynamics model: E independent SE-ARD GPs with fixed hyper-parameters.

:class:`GPModel` is immutable and carries its posterior (computed once on construction);
its prediction and moment-matching graphs are built once, as :class:`casadi.Function`
objects that work on numbers and on SX/MX symbols alike. Models come from
:func:`tk_casadi.gp.fit_gp` (hyper-parameters by maximum likelihood) or from
:meth:`GPModel.from_data` (hyper-parameters given).
"""

from __future__ import annotations

from dataclasses import InitVar, dataclass, field
from functools import cached_property

import casadi as ca
import numpy as np

from tk_casadi.errors import DataError
from tk_casadi.gp.kernel import se_ard
from tk_casadi.gp.likelihood import LOG_2PI
from tk_casadi.gp.moment_matching import gp_moments_graph
from tk_casadi.gp.posterior import Posterior, check_training_data, posterior
from tk_casadi.symbolic import as_covariance, is_symbolic, symbolic_type
from tk_casadi.validation import check_finite

__all__ = ["FitReport", "GPModel"]


@dataclass(frozen=True)
class FitReport:
    """What happened in :func:`fit_gp`, per output.

    Attributes
    ----------
    status : IPOPT's ``return_status`` of the kept start, per output (E)
    success : whether IPOPT reported success for the kept start, per output (E)
    iterations : IPOPT iterations of the kept start, per output (E)
    objective_init : (E,) penalised negative LML at the (projected) initial point
    objective : (E,) penalised negative LML at the returned hyper-parameters
    kept_initial : per output, True when IPOPT's point was worse than the initial point
        and the initial point was kept
    lml_evaluations : LML values computed per output (all starts, line searches included)
    gradient_evaluations : LML gradients computed per output
    n_fit_points : number of training points used for fitting
    seconds : wall time of the whole fit
    hessian_evaluations : LML Hessians computed per output (0 unless
        ``GPFitOptions.hessian == "exact"``)
    """

    status: tuple[str, ...]
    success: tuple[bool, ...]
    iterations: tuple[int, ...]
    objective_init: np.ndarray
    objective: np.ndarray
    kept_initial: tuple[bool, ...]
    lml_evaluations: tuple[int, ...]
    gradient_evaluations: tuple[int, ...]
    n_fit_points: int
    seconds: float
    hessian_evaluations: tuple[int, ...] = ()


def _readonly(A: np.ndarray) -> np.ndarray:
    A = np.array(A, dtype=float, copy=True)
    A.setflags(write=False)
    return A


@dataclass(frozen=True, eq=False)
class GPModel:
    """E independent SE-ARD GPs with fixed hyper-parameters and a cached posterior.

    Immutable: new data or hyper-parameters make a new model (the arrays are read-only
    copies), so the cached posterior and CasADi Functions can never go stale.

    Attributes
    ----------
    inputs : (n, D) training inputs
    targets : (n, E) training targets
    log_hyp : (D+2, E) log-hyper-parameters (PILCO layout)
    fit_report : FitReport or None (None when built by :meth:`from_data`)
    posterior : Posterior, ``beta`` (n, E) and ``iK`` (E, n, n), computed on construction
        (a :class:`~tk_casadi.errors.JitterWarning` reports any jitter it needed)
    """

    inputs: np.ndarray
    targets: np.ndarray
    log_hyp: np.ndarray
    fit_report: FitReport | None = None
    posterior: Posterior = field(init=False, repr=False)
    factors: InitVar[tuple | None] = field(default=None, kw_only=True)
    """Per-output factorisations already computed for these exact data and
    hyper-parameters (see :func:`~tk_casadi.gp.posterior.posterior`); :func:`fit_gp` passes
    its own. Not stored."""

    def __post_init__(self, factors=None) -> None:
        X, Y, H = check_training_data(self.inputs, self.targets, self.log_hyp)
        if H is None:
            raise DataError("log_hyp is required")
        object.__setattr__(self, "inputs", _readonly(X))
        object.__setattr__(self, "targets", _readonly(Y))
        object.__setattr__(self, "log_hyp", _readonly(H))
        post = posterior(X, Y, H, factors=factors)
        for name in ("beta", "iK", "chol", "jitter"):
            getattr(post, name).setflags(write=False)
        object.__setattr__(self, "posterior", post)
        object.__setattr__(self, "_moment_fns", {})

    @classmethod
    def from_data(cls, inputs, targets, log_hyp) -> GPModel:
        """Model with given hyper-parameters, without fitting.

        Parameters
        ----------
        inputs : (n, D), targets : (n, E), log_hyp : (D+2, E)
        """
        return cls(inputs, targets, log_hyp)

    # -------------------------------------------------------------- sizes and fit info
    @property
    def n_points(self) -> int:
        """Number of training points n."""
        return int(self.inputs.shape[0])

    @property
    def input_dim(self) -> int:
        """Input dimension D."""
        return int(self.inputs.shape[1])

    @property
    def output_dim(self) -> int:
        """Number of outputs E."""
        return int(self.targets.shape[1])

    @property
    def fit_status(self) -> tuple[str, ...]:
        """IPOPT status per output, or ``("not fitted",) * E`` for :meth:`from_data`."""
        if self.fit_report is None:
            return ("not fitted",) * self.output_dim
        return self.fit_report.status

    @property
    def signal_to_noise(self) -> np.ndarray:
        """(E,) signal-to-noise ratios ``alpha_a / sigma_a``."""
        D = self.input_dim
        return np.exp(self.log_hyp[D] - self.log_hyp[D + 1])

    def log_marginal_likelihood(self, total: bool = False):
        """Log marginal likelihood of the training targets, per output.

        Uses the posterior's Cholesky factors, so it includes any jitter reported on
        construction.

        Parameters
        ----------
        total : bool
            Return the sum over outputs (float) instead of the (E,) array.
        """
        post = self.posterior
        n = self.n_points
        per = np.array([
            -0.5 * float(self.targets[:, a] @ post.beta[:, a])
            - float(np.log(np.diag(post.chol[a])).sum()) - 0.5 * n * LOG_2PI
            for a in range(self.output_dim)
        ])
        return float(per.sum()) if total else per

    # ---------------------------------------------------------------------- prediction
    @cached_property
    def predict_function(self) -> ca.Function:
        """``casadi.Function`` ``(x[D]) -> (mean[E], var[E])`` at a deterministic input.

        ``var`` is the latent variance ``alpha^2 - k*^T iK k*`` (no observation noise).
        An MX graph with the data as constants, built once per model; callable with
        numbers (DM results), SX or MX symbols.
        """
        D, E = self.input_dim, self.output_dim
        x = ca.MX.sym("x", D)
        Xc = ca.DM(self.inputs)
        means, variances = [], []
        for a in range(E):
            h = self.log_hyp[:, a]
            k = se_ard(Xc, x.T, h)  # (n, 1)
            means.append(ca.dot(ca.DM(self.posterior.beta[:, a]), k))
            variances.append(np.exp(2.0 * h[D]) - ca.bilin(ca.DM(self.posterior.iK[a]), k, k))
        return ca.Function(
            "gp_predict", [x], [ca.vertcat(*means), ca.vertcat(*variances)],
            ["x"], ["mean", "var"],
        )

    def predict(self, x, include_noise: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Numeric prediction at one input (D,) or a batch (N, D).

        Parameters
        ----------
        x : (D,) or (N, D) array_like
        include_noise : bool
            Add the observation-noise variance ``sigma_a^2`` to the latent variance.

        Returns
        -------
        mean, var : (E,) each for one input, (N, E) each for a batch.
        """
        D = self.input_dim
        xa = np.asarray(x, dtype=float)
        if xa.ndim not in (1, 2) or xa.shape[-1] != D:
            raise DataError(f"x must have shape ({D},) or (N, {D}), got {xa.shape}")
        check_finite("x", xa)
        noise = np.exp(2.0 * self.log_hyp[D + 1]) if include_noise else 0.0
        if xa.ndim == 1:
            mean, var = self.predict_function(xa)
            return np.array(mean).reshape(-1), np.array(var).reshape(-1) + noise
        E = self.output_dim
        mean = np.empty((xa.shape[0], E))
        var = np.empty((xa.shape[0], E))
        for a in range(E):
            Ks = se_ard(xa, self.inputs, self.log_hyp[:, a])
            mean[:, a] = Ks @ self.posterior.beta[:, a]
            var[:, a] = np.exp(2.0 * self.log_hyp[D, a]) - ((Ks @ self.posterior.iK[a]) * Ks).sum(1)
        return mean, var + noise

    def moments_function(self, model_uncertainty: bool = True) -> ca.Function:
        """``casadi.Function`` ``(m[D], s[D, D]) -> (M[E], S[E, E], V[D, E])``, cached.

        Exact moment matching at ``x ~ N(m, s)`` via
        :func:`tk_casadi.gp.moment_matching.gp_moments_graph`, with this model's posterior
        as constants.
        """
        cache = self._moment_fns
        key = bool(model_uncertainty)
        if key not in cache:
            D = self.input_dim
            m = ca.MX.sym("m", D)
            s = ca.MX.sym("s", D, D)
            M, S, V = self._moments_graph(m, s, key)
            cache[key] = ca.Function(
                "gp_moments", [m, s], [M, S, V], ["m", "s"], ["M", "S", "V"]
            )
        return cache[key]

    def _moments_graph(self, m, s, model_uncertainty: bool):
        post = self.posterior
        iK = [ca.DM(post.iK[a]) for a in range(self.output_dim)] if model_uncertainty else None
        return gp_moments_graph(
            ca.DM(self.inputs), ca.DM(post.beta), iK, ca.DM(self.log_hyp), m, s,
            model_uncertainty,
        )

    def moments(self, m, s, model_uncertainty: bool = True):
        """Predictive moments at an uncertain input ``x ~ N(m, s)`` (PILCO ``gp0``/``gp2``).

        Parameters
        ----------
        m : (D,) mean; s : (D, D) covariance (numbers, or SX/MX symbols)
        model_uncertainty : bool
            Include the GP's posterior variance (``gp0``) or not (``gp2``).

        Returns
        -------
        M : (E,), S : (E, E), V : (D, E) ``inv(s) cov[x, f]``
            NumPy arrays for numeric arguments; CasADi expressions (``M`` an (E, 1)
            column) of the symbols' type otherwise.
        """
        D = self.input_dim
        kind = symbolic_type(m, s)
        if kind is not None:
            mm = ca.reshape(m, D, 1) if is_symbolic(m) else ca.DM(self._num("m", m, (D,)))
            ss = as_covariance("s", s, D)
            if kind is ca.MX:
                return tuple(self.moments_function(model_uncertainty)(mm, ss))
            return self._moments_graph(mm, ss, model_uncertainty)  # MX solve has no SX form
        M, S, V = self.moments_function(model_uncertainty)(
            self._num("m", m, (D,)), np.array(as_covariance("s", s, D))
        )
        return np.array(M).reshape(-1), np.array(S), np.array(V)

    @staticmethod
    def _num(name: str, v, shape: tuple[int, ...]) -> np.ndarray:
        a = np.asarray(v, dtype=float)
        if a.size != int(np.prod(shape)):
            raise DataError(f"{name} must have shape {shape}, got {a.shape}")
        a = a.reshape(shape)
        check_finite(name, a)
        return a
