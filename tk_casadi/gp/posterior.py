"""GP training data checks and the posterior (data-only precomputation, NumPy/SciPy).

For fixed hyper-parameters (PILCO layout, see :mod:`tk_casadi.gp.kernel`), the posterior
of each output is the Cholesky factor of ``K_a + sigma_a^2 I``, its inverse and the
weights ``beta_a = (K_a + sigma_a^2 I)^-1 y_a``. Prediction and moment matching embed these
numbers as constants.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from tk_casadi.errors import DataError, JitterWarning, NotPositiveDefiniteError
from tk_casadi.gp.kernel import se_ard
from tk_casadi.validation import check_finite

__all__ = ["Posterior", "check_row_noise", "check_training_data", "inverse_lower", "posterior"]


def check_training_data(inputs, targets, log_hyp=None, min_points: int = 1):
    """Validate and convert GP training data.

    Parameters
    ----------
    inputs : (n, D) array_like
    targets : (n, E) array_like (a 1-D array is read as E = 1)
    log_hyp : (D+2, E) array_like, optional
    min_points : int, the smallest acceptable ``n``

    Returns
    -------
    inputs (n, D), targets (n, E), log_hyp (D+2, E) or None, as float arrays.
    """
    X = np.asarray(inputs, dtype=float)
    Y = np.asarray(targets, dtype=float)
    if X.ndim != 2:
        raise DataError(f"inputs must be an (n, D) matrix, got shape {X.shape}")
    if Y.ndim == 1:
        Y = Y[:, None]
    if Y.ndim != 2:
        raise DataError(f"targets must be an (n, E) matrix, got shape {Y.shape}")
    if X.shape[0] != Y.shape[0]:
        raise DataError(
            f"inputs and targets disagree on the number of points: {X.shape[0]} vs {Y.shape[0]}"
        )
    if X.shape[0] < min_points:
        raise DataError(f"need at least {min_points} training points, got {X.shape[0]}")
    check_finite("inputs", X)
    check_finite("targets", Y)
    H = None
    if log_hyp is not None:
        H = np.asarray(log_hyp, dtype=float)
        if H.ndim == 1 and Y.shape[1] == 1:
            H = H[:, None]
        if H.shape != (X.shape[1] + 2, Y.shape[1]):
            raise DataError(
                f"log_hyp must have shape (D+2, E) = {(X.shape[1] + 2, Y.shape[1])}, got {H.shape}"
            )
        check_finite("log_hyp", H)
    return X, Y, H


def check_row_noise(row_noise, n: int, E: int) -> np.ndarray | None:
    """Validate per-row extra noise variances: None, or an (n, E) array (an (n,) one is
    read as the same variances for every output) of finite entries >= 0, as a float
    array (None stays None)."""
    if row_noise is None:
        return None
    R = np.asarray(row_noise, dtype=float)
    if R.ndim == 1 and R.shape == (n,):
        R = np.repeat(R[:, None], E, axis=1)
    if R.shape != (n, E):
        raise DataError(f"row_noise must have shape (n, E) = {(n, E)} (one extra noise "
                        f"variance per training row and output), got {R.shape}")
    check_finite("row_noise", R)
    if (R < 0.0).any():
        raise DataError(f"row_noise holds variances and must be >= 0, got min {R.min():.3g}")
    return R


def inverse_lower(L: np.ndarray) -> np.ndarray:
    """The lower triangle of ``K^-1`` from the lower Cholesky factor ``L`` of ``K``
    (LAPACK ``dpotri``; the strict upper triangle is that of ``L``, 0 for a cleaned one)."""
    iK, info = scipy.linalg.lapack.dpotri(L, lower=1)
    if info != 0:
        raise NotPositiveDefiniteError(
            "inverting the kernel matrix from its Cholesky factor failed"
        )
    return iK


@dataclass(frozen=True)
class Posterior:
    """Data-only quantities of a GP with fixed hyper-parameters.

    Attributes
    ----------
    beta : (n, E) array, ``(K_a + sigma_a^2 I)^-1 y_a`` per output (``+ diag(r_a)`` inside
        the inverse when the model has per-row noise, here and below)
    iK : (E, n, n) array, ``(K_a + sigma_a^2 I)^-1``
    chol : (E, n, n) array, lower Cholesky factors of ``K_a + (sigma_a^2 + jitter_a) I``
    jitter : (E,) array, jitter that had to be added to each diagonal (0 when none)
    """

    beta: np.ndarray
    iK: np.ndarray
    chol: np.ndarray
    jitter: np.ndarray


def posterior(inputs, targets, log_hyp, max_relative_jitter: float = 1e-2,
              factors=None, row_noise=None) -> Posterior:
    """Factorise ``K_a + sigma_a^2 I`` (``+ diag(r_a)`` with ``row_noise``) for every
    output, escalating jitter if needed.

    If a Cholesky factorisation fails (near-duplicate inputs with tiny noise), jitter
    ``j = 1e-10, 1e-9, ...`` times the mean diagonal is added until it succeeds, and a
    :class:`~tk_casadi.errors.JitterWarning` reports the amount. Past
    ``max_relative_jitter`` a :class:`~tk_casadi.errors.NotPositiveDefiniteError` is raised.

    Parameters
    ----------
    inputs : (n, D), targets : (n, E), log_hyp : (D+2, E)
    factors : sequence of E entries, optional
        Per output, None or ``(L, beta, iK_lower)`` already computed for exactly these
        data and hyper-parameters without jitter: the lower Cholesky factor (upper
        triangle zero), ``K^-1 y`` and the lower triangle of ``K^-1`` (None: computed
        here by ``dpotri``). :func:`~tk_casadi.gp.fit_gp` passes its last factorisation
        of the LML, so that the kernel matrix is not formed and factorised twice. Only
        the shapes are checked.
    row_noise : optional (n, E) extra noise variances per training row and output
        (:func:`check_row_noise`): rows known to be less certain than the GP's noise
        says, e.g. synthetic rows; 0 rows are ordinary ones.

    Returns
    -------
    Posterior
    """
    X, Y, H = check_training_data(inputs, targets, log_hyp)
    n, D = X.shape
    E = Y.shape[1]
    R = check_row_noise(row_noise, n, E)
    if factors is not None and len(factors) != E:
        raise DataError(f"factors must have one entry per output ({E}), got {len(factors)}")
    beta = np.empty((n, E))
    iK = np.empty((E, n, n))
    chol = np.empty((E, n, n))
    jitter = np.zeros(E)
    eye = np.eye(n)
    for a in range(E):
        if factors is not None and factors[a] is not None:
            L, b, iK_lower = factors[a]
            if np.shape(L) != (n, n) or np.shape(b) != (n,):
                raise DataError(f"factors of output {a} do not match {n} training points")
            if iK_lower is None:
                iK_lower = inverse_lower(L)
            chol[a] = L
            iK[a] = np.tril(iK_lower)
            iK[a] += np.tril(iK_lower, -1).T  # the upper triangle, mirrored
            beta[:, a] = b
            continue
        K = se_ard(X, X, H[:, a]) + np.exp(2.0 * H[D + 1, a]) * eye
        if R is not None:
            K.flat[:: n + 1] += R[:, a]
        scale = float(np.mean(np.diag(K)))
        extra = 0.0
        rel = 1e-10
        while True:
            try:
                L = scipy.linalg.cholesky(K + extra * eye, lower=True, check_finite=False)
                break
            except np.linalg.LinAlgError:
                if rel > max_relative_jitter:
                    raise NotPositiveDefiniteError(
                        f"kernel matrix of output {a} is not positive definite even with "
                        f"jitter {extra:.3g} ({max_relative_jitter:g} of its mean diagonal); "
                        "check for duplicate inputs or a vanishing noise level "
                        f"(log sigma_noise = {H[D + 1, a]:.3g})"
                    ) from None
                extra = rel * scale
                rel *= 10.0
        if extra > 0.0:
            warnings.warn(
                f"output {a}: added jitter {extra:.3g} to the kernel diagonal "
                f"(noise variance {np.exp(2.0 * H[D + 1, a]):.3g}) to make it positive definite",
                JitterWarning,
                stacklevel=2,
            )
        jitter[a] = extra
        chol[a] = L
        iK[a] = scipy.linalg.cho_solve((L, True), eye, check_finite=False)
        iK[a] = 0.5 * (iK[a] + iK[a].T)
        beta[:, a] = scipy.linalg.cho_solve((L, True), Y[:, a], check_finite=False)
    return Posterior(beta=beta, iK=iK, chol=chol, jitter=jitter)
