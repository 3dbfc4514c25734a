"""Dense NumPy references for the FITC sparse GP (:mod:`tk_casadi.gp.fitc`).

Everything here is written with the n x n FITC prior covariance of the targets,
``C = Q_nn + diag(k_nn - Q_nn,ii) + sigma^2 I`` with ``Q_nn = K_nm K_mm^-1 K_mn``, and
explicit inverses and determinants (``numpy.linalg``), not with the M x M Cholesky and
Woodbury route of the code under test. The gradient differentiates ``C`` entry by entry
(``dC`` built as an n x n matrix for each parameter) and uses
``dL = 1/2 tr((a a^T - C^-1) dC)``. Small cases only (n of a few dozen).
"""

from __future__ import annotations

import numpy as np

from tests.reference.pilco_moments import gp_moments_from_weights_ref, se_ard_entry


def kernel_ref(A: np.ndarray, B: np.ndarray, h: np.ndarray) -> np.ndarray:
    """SE-ARD kernel matrix, entry by entry."""
    return np.array([[se_ard_entry(a, b, h) for b in B] for a in A])


def fitc_prior_ref(X, h, Z, ridge):
    """``K_mm + ridge I``, ``K_mn`` and the FITC prior covariance ``C`` (n, n) of one output."""
    D = X.shape[1]
    Kmm = kernel_ref(Z, Z, h) + ridge * np.eye(len(Z))
    Kmn = kernel_ref(Z, X, h)
    Qnn = Kmn.T @ np.linalg.inv(Kmm) @ Kmn
    C = Qnn + np.diag(np.exp(2 * h[D]) - np.diag(Qnn) + np.exp(2 * h[D + 1]))
    return Kmm, Kmn, C


def fitc_lml_ref(X, y, h, Z, ridge=1e-6) -> float:
    """``log N(y | 0, C)`` from the dense ``C``."""
    _, _, C = fitc_prior_ref(X, h, Z, ridge)
    sign, logdet = np.linalg.slogdet(C)
    assert sign > 0
    return float(-0.5 * y @ np.linalg.solve(C, y) - 0.5 * logdet
                 - 0.5 * len(y) * np.log(2 * np.pi))


def fitc_lml_grad_ref(X, y, h, Z, ridge=1e-6):
    """Gradient of :func:`fitc_lml_ref` w.r.t. ``h`` (D+2,) and ``Z`` (M, D), by matrix calculus.

    For each parameter the derivatives of ``K_mm``, ``K_mn``, ``k_nn`` and ``sigma^2`` are
    built entry by entry, then ``dQ_nn``, ``dC`` and ``1/2 tr((a a^T - C^-1) dC)``.
    """
    n, D = X.shape
    M = Z.shape[0]
    Kmm, Kmn, C = fitc_prior_ref(X, h, Z, ridge)
    Kmm0 = Kmm - ridge * np.eye(M)
    iKmm = np.linalg.inv(Kmm)
    iC = np.linalg.inv(C)
    a = iC @ y
    W = np.outer(a, a) - iC
    sf2, sn2 = np.exp(2 * h[D]), np.exp(2 * h[D + 1])
    ell = np.exp(h[:D])

    def contract(dKmm, dKmn, dknn, dsn2):
        dQ = dKmn.T @ iKmm @ Kmn + Kmn.T @ iKmm @ dKmn - Kmn.T @ iKmm @ dKmm @ iKmm @ Kmn
        dC = dQ + np.diag(dknn - np.diag(dQ)) + dsn2 * np.eye(n)
        return 0.5 * np.trace(W @ dC)

    grad_h = np.zeros(D + 2)
    for d in range(D):
        dmm = Kmm0 * (Z[:, d][:, None] - Z[:, d][None, :]) ** 2 / ell[d] ** 2
        dmn = Kmn * (Z[:, d][:, None] - X[:, d][None, :]) ** 2 / ell[d] ** 2
        grad_h[d] = contract(dmm, dmn, np.zeros(n), 0.0)
    grad_h[D] = contract(2 * Kmm0, 2 * Kmn, np.full(n, 2 * sf2), 0.0)
    grad_h[D + 1] = contract(np.zeros((M, M)), np.zeros((M, n)), np.zeros(n), 2 * sn2)
    grad_Z = np.zeros((M, D))
    for k in range(M):
        for d in range(D):
            dmm = np.zeros((M, M))
            dmm[k, :] = Kmm0[k, :] * (Z[:, d] - Z[k, d]) / ell[d] ** 2
            dmm[:, k] = dmm[k, :]
            dmm[k, k] = 0.0
            dmn = np.zeros((M, n))
            dmn[k, :] = Kmn[k, :] * (X[:, d] - Z[k, d]) / ell[d] ** 2
            grad_Z[k, d] = contract(dmm, dmn, np.zeros(n), 0.0)
    return grad_h, grad_Z


def fitc_weights_ref(X, Y, H, Z, ridge=1e-6):
    """``beta`` (M, E) and ``iK`` (E, M, M) from the dense ``C``.

    The FITC predictive mean is ``Q_*n C^-1 y = k_*^T K_mm^-1 K_mn C^-1 y`` and the latent
    variance ``alpha^2 - Q_*n C^-1 Q_n*``, so ``beta = K_mm^-1 K_mn C^-1 y`` and
    ``iK = K_mm^-1 K_mn C^-1 K_nm K_mm^-1``.
    """
    E = Y.shape[1]
    M = Z.shape[0]
    beta = np.empty((M, E))
    iK = np.empty((E, M, M))
    for a in range(E):
        Kmm, Kmn, C = fitc_prior_ref(X, H[:, a], Z, ridge)
        P = np.linalg.solve(Kmm, Kmn)
        iC = np.linalg.inv(C)
        beta[:, a] = P @ iC @ Y[:, a]
        iK[a] = P @ iC @ P.T
    return beta, iK


def fitc_predict_ref(X, Y, H, Z, xs, ridge=1e-6):
    """Dense FITC prediction at points ``xs`` (N, D): mean and latent variance, (N, E) each."""
    D = X.shape[1]
    E = Y.shape[1]
    mean = np.empty((len(xs), E))
    var = np.empty((len(xs), E))
    for a in range(E):
        h = H[:, a]
        Kmm, Kmn, C = fitc_prior_ref(X, h, Z, ridge)
        Qsn = kernel_ref(xs, Z, h) @ np.linalg.solve(Kmm, Kmn)
        mean[:, a] = Qsn @ np.linalg.solve(C, Y[:, a])
        var[:, a] = np.exp(2 * h[D]) - np.einsum("ij,ji->i", Qsn, np.linalg.solve(C, Qsn.T))
    return mean, var


def fitc_moments_ref(X, Y, H, Z, m, s, ridge=1e-6):
    """PILCO ``gp1``: the loop-based ``gp0`` moments with the dense FITC weights on ``Z``."""
    beta, iK = fitc_weights_ref(X, Y, H, Z, ridge)
    return gp_moments_from_weights_ref(Z, beta, iK, H, m, s, True)
