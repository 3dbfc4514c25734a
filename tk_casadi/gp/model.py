"""The GP dynamics model: E independent SE-ARD GPs with fixed hyper-parameters.

:class:`GPModel` is immutable and carries its posterior (computed once on construction);
its prediction and moment-matching graphs are built once, as :class:`casadi.Function`
objects that work on numbers and on SX/MX symbols alike. Models come from
:func:`tk_casadi.gp.fit_gp` (hyper-parameters by maximum likelihood) or from
:meth:`GPModel.from_data` (hyper-parameters given).
"""

from __future__ import annotations

from dataclasses import InitVar, dataclass, field

import casadi as ca
import numpy as np

from tk_casadi.errors import DataError
from tk_casadi.gp.base import KernelExpansionGP, readonly
from tk_casadi.gp.likelihood import LOG_2PI
from tk_casadi.gp.posterior import Posterior, check_row_noise, check_training_data, posterior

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


@dataclass(frozen=True, eq=False)
class GPModel(KernelExpansionGP):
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
    row_noise : (n, E) extra noise variances of the training rows, or None (keyword
        only): the posterior is that of ``K_a + sigma_a^2 I + diag(row_noise[:, a])``, a
        heteroscedastic GP whose per-row part is known (e.g. the predictive variance of
        synthetic rows). Prediction and moment matching use the posterior's ``beta`` and
        ``iK``, so they need nothing else; a new point's noise is still ``sigma_a^2``.
    """

    inputs: np.ndarray
    targets: np.ndarray
    log_hyp: np.ndarray
    fit_report: FitReport | None = None
    posterior: Posterior = field(init=False, repr=False)
    row_noise: np.ndarray | None = field(default=None, kw_only=True, repr=False)
    factors: InitVar[tuple | None] = field(default=None, kw_only=True)
    """Per-output factorisations already computed for these exact data and
    hyper-parameters (see :func:`~tk_casadi.gp.posterior.posterior`); :func:`fit_gp` passes
    its own. Not stored."""

    def __post_init__(self, factors=None) -> None:
        X, Y, H = check_training_data(self.inputs, self.targets, self.log_hyp)
        if H is None:
            raise DataError("log_hyp is required")
        object.__setattr__(self, "inputs", readonly(X))
        object.__setattr__(self, "targets", readonly(Y))
        object.__setattr__(self, "log_hyp", readonly(H))
        R = check_row_noise(self.row_noise, X.shape[0], Y.shape[1])
        object.__setattr__(self, "row_noise", None if R is None else readonly(R))
        post = posterior(X, Y, H, factors=factors, row_noise=R)
        for name in ("beta", "iK", "chol", "jitter"):
            getattr(post, name).setflags(write=False)
        object.__setattr__(self, "posterior", post)
        object.__setattr__(self, "_moment_fns", {})

    @classmethod
    def from_data(cls, inputs, targets, log_hyp, row_noise=None) -> GPModel:
        """Model with given hyper-parameters, without fitting.

        Parameters
        ----------
        inputs : (n, D), targets : (n, E), log_hyp : (D+2, E)
        row_noise : optional (n, E) extra noise variances per row (see the class)
        """
        return cls(inputs, targets, log_hyp, row_noise=row_noise)

    # -------------------------------------------------------------- sizes and fit info
    @property
    def centres(self) -> np.ndarray:
        """The training inputs: the full GP's prediction is a kernel expansion over them."""
        return self.inputs

    @property
    def fit_status(self) -> tuple[str, ...]:
        """IPOPT status per output, or ``("not fitted",) * E`` for :meth:`from_data`."""
        if self.fit_report is None:
            return ("not fitted",) * self.output_dim
        return self.fit_report.status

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

    def moments_function(self, model_uncertainty: bool = True) -> ca.Function:
        """``casadi.Function`` ``(m[D], s[D, D]) -> (M[E], S[E, E], V[D, E])``, cached.

        Exact moment matching at ``x ~ N(m, s)`` via
        :func:`tk_casadi.gp.moment_matching.gp_moments_graph`, with this model's posterior
        as constants.
        """
        return self._moments_function(model_uncertainty)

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
        return self._moments(m, s, model_uncertainty)
