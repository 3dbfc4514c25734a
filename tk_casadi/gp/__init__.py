"""Gaussian-process regression with the SE-ARD kernel, as CasADi graphs.

The package is split by mathematical object, lowest first:

* :mod:`~tk_casadi.gp.kernel`: the SE-ARD covariance function (one implementation for
  NumPy and CasADi);
* :mod:`~tk_casadi.gp.posterior`: training-data checks and the posterior weights
  (Cholesky with jitter escalation);
* :mod:`~tk_casadi.gp.likelihood`: the log marginal likelihood and its exact gradient;
* :mod:`~tk_casadi.gp.moment_matching`: prediction at a Gaussian input (PILCO ``gp0``/``gp2``);
* :mod:`~tk_casadi.gp.model`: :class:`GPModel`, the immutable fitted model;
* :mod:`~tk_casadi.gp.fit`: :func:`fit_gp`, hyper-parameters by IPOPT;
* :mod:`~tk_casadi.gp.fitc`: the FITC sparse approximation (PILCO ``gp1``/``fitc``): its
  posterior weights, log marginal likelihood and exact gradient;
* :mod:`~tk_casadi.gp.sparse`: :class:`SparseGPModel` and :func:`fit_sparse_gp` (inducing
  inputs and hyper-parameters by the FITC likelihood).

The names below are the package's public interface.
"""

from tk_casadi.gp.fit import GPFitOptions, fit_gp, initial_log_hyp
from tk_casadi.gp.fitc import FITC_RIDGE, SparsePosterior, fitc_lml_and_gradient, sparse_posterior
from tk_casadi.gp.kernel import se_ard
from tk_casadi.gp.likelihood import lml_and_gradient, lml_hessian
from tk_casadi.gp.model import FitReport, GPModel
from tk_casadi.gp.posterior import Posterior, check_training_data, posterior
from tk_casadi.gp.sparse import (
    SparseFitReport,
    SparseGPFitOptions,
    SparseGPModel,
    fit_sparse_gp,
    kmeans_inducing,
)

__all__ = [
    "FITC_RIDGE",
    "FitReport",
    "GPFitOptions",
    "GPModel",
    "Posterior",
    "SparseFitReport",
    "SparseGPFitOptions",
    "SparseGPModel",
    "SparsePosterior",
    "check_training_data",
    "fit_gp",
    "fit_sparse_gp",
    "fitc_lml_and_gradient",
    "initial_log_hyp",
    "kmeans_inducing",
    "lml_and_gradient",
    "lml_hessian",
    "posterior",
    "se_ard",
    "sparse_posterior",
]
