"""The FITC sparse GP (PILCO ``gp1``/``fitc``): posterior weights, marginal likelihood, gradient.

FITC (Snelson & Ghahramani 2006) replaces the prior covariance ``K_nn`` of the training
targets by ``Q_nn + Lambda`` with ``Q_nn = K_nm K_mm^-1 K_mn`` (M inducing inputs ``Z``,
shared by all outputs as in MATLAB PILCO) and the diagonal
``Lambda = diag(k(x_i, x_i) - Q_nn,ii) + sigma^2 I``. As PILCO does, a ridge of
:data:`FITC_RIDGE` is added to ``K_mm`` everywhere (also inside ``Q_nn``).

Posterior (per output, ``Q = K_mm + K_mn Lambda^-1 K_nm``):

* weights ``beta = Q^-1 K_mn Lambda^-1 y`` (M), so that the predictive mean at ``x`` is
  ``k(Z, x)^T beta``;
* ``iK = K_mm^-1 - Q^-1`` (M, M), so that the latent predictive variance is
  ``alpha^2 - k(Z, x)^T iK k(Z, x)`` (no noise).

These have the form of the full GP's ``beta`` and ``(K + sigma^2 I)^-1``, with the inducing
inputs in place of the data, which is why the exact moment matching of
:func:`tk_casadi.gp.moment_matching.gp_moments_graph` serves FITC unchanged (PILCO ``gp1``).

Everything goes through Cholesky factors (as ``gp1`` does): with ``L = chol(K_mm)``,
``V = L^-1 K_mn``, ``Vt = V Lambda^-1/2`` and ``A = I + Vt Vt^T = La La^T``,
``Q = (L La)(L La)^T``; ``beta = (L La)^-T La^-1 Vt Lambda^-1/2 y`` and
``iK = L^-T (I - A^-1) L^-1``. No M x M matrix is inverted explicitly.

Log marginal likelihood of one output, ``C = Q_nn + Lambda``:

    L = -1/2 y^T C^-1 y - 1/2 log |C| - n/2 log 2 pi,
    y^T C^-1 y = |Lambda^-1/2 y|^2 - |La^-1 Vt Lambda^-1/2 y|^2,
    log |C| = sum log Lambda_ii + 2 sum log diag La.

Its gradient, with ``a = C^-1 y``, ``W = a a^T - C^-1``, ``w = diag W`` and
``P = K_mm^-1 K_mn``, is ``dL = 1/2 tr(W dC)`` with
``dC = dQ_nn + diag(dk_nn - diag dQ_nn) + d sigma^2 I``, i.e.

    dL = <G_mn, dK_mn> - 1/2 <G_mm, dK_mm> + 1/2 w^T (dk_nn + d sigma^2 1),
    G_mn = P W~ = (P a) a^T - P C^-1 - P diag(w),      W~ = W - diag(w),
    G_mm = P W~ P^T = (P a)(P a)^T - iK - P diag(w) P^T,

where ``P C^-1 = (L La)^-T La^-1 Vt Lambda^-1/2`` and ``P C^-1 P^T = iK``. All of it costs
O(M^2 n) per output, like the value; the derivatives of ``K_mn`` and ``K_mm`` w.r.t. the
log length-scales, the log signal std and the inducing inputs are those of the SE-ARD
kernel, contracted with ``G_mn * K_mn`` and ``G_mm * K_mm`` (O(M n D)).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np
import scipy.linalg
from scipy.linalg.blas import dtrsm

from tk_casadi.errors import DataError, JitterWarning, NotPositiveDefiniteError
from tk_casadi.gp.kernel import scaled, sq_dist
from tk_casadi.gp.posterior import check_row_noise, check_training_data
from tk_casadi.validation import check_finite

__all__ = [
    "FITC_RIDGE",
    "SparsePosterior",
    "check_inducing",
    "fitc_gradient",
    "fitc_lml_and_gradient",
    "fitc_lml_total",
    "fitc_value",
    "sparse_posterior",
]

#: Ridge PILCO's ``gp1`` and ``fitc`` add to the diagonal of ``K_mm``.
FITC_RIDGE = 1e-6

_LOG_2PI = float(np.log(2.0 * np.pi))


def check_inducing(inducing, input_dim: int, n_points: int | None = None) -> np.ndarray:
    """Validate inducing inputs: an (M, D) finite matrix with 1 <= M (<= n when given).

    Parameters
    ----------
    inducing : (M, D) array_like
    input_dim : int, D of the training inputs
    n_points : int, optional; when given, ``M > n_points`` is an error (FITC with more
        inducing inputs than data is pointless: use the full GP)

    Returns
    -------
    (M, D) float array
    """
    Z = np.asarray(inducing, dtype=float)
    if Z.ndim != 2 or Z.shape[1] != input_dim:
        raise DataError(f"inducing inputs must be an (M, {input_dim}) matrix (the width of "
                        f"the training inputs), got shape {Z.shape}")
    if Z.shape[0] < 1:
        raise DataError("need at least one inducing input, got M = 0")
    if n_points is not None and Z.shape[0] > n_points:
        raise DataError(f"more inducing inputs than training points (M = {Z.shape[0]} > "
                        f"n = {n_points}); use the full GP instead")
    check_finite("inducing", Z)
    return Z


@dataclass(frozen=True)
class SparsePosterior:
    """Data-only quantities of a FITC GP with fixed hyper-parameters and inducing inputs.

    Attributes
    ----------
    beta : (M, E) array, FITC weights ``Q_a^-1 K_mn Lambda_a^-1 y_a`` per output
    iK : (E, M, M) array, ``K_mm,a^-1 - Q_a^-1`` (``K_mm`` with ridge and jitter)
    chol_mm : (E, M, M) array, lower Cholesky factors of ``K_mm,a + (ridge + jitter_a) I``
    chol_q : (E, M, M) array, lower Cholesky factors of ``Q_a``
    lam : (n, E) array, the FITC diagonal ``Lambda_a`` (noise + ``k_nn - Q_nn``, + the
        rows' extra noise variances when given)
    jitter : (E,) array, jitter added to ``K_mm`` beyond the ridge (0 when none)
    lml : (E,) array, FITC log marginal likelihood of each output
    """

    beta: np.ndarray
    iK: np.ndarray
    chol_mm: np.ndarray
    chol_q: np.ndarray
    lam: np.ndarray
    jitter: np.ndarray
    lml: np.ndarray


def _chol(A: np.ndarray) -> np.ndarray | None:
    L, info = scipy.linalg.lapack.dpotrf(A, lower=1, clean=1, overwrite_a=0)
    return L if info == 0 else None


def _tri(L: np.ndarray, B: np.ndarray, trans: bool = False) -> np.ndarray:
    """``L^-1 B`` (or ``L^-T B``) for lower-triangular ``L``.

    A matrix ``B`` goes to BLAS ``dtrsm`` as the right-side solve ``X^T L^T = B^T`` (or
    ``X^T L = B^T``): ``B^T`` of a C-ordered ``B`` is Fortran-ordered, so the (M, n)
    right-hand sides of the FITC fit are not copied (``solve_triangular`` copies them;
    measured 0.54 against 0.85 ms at M = 100, n = 1500)."""
    if B.ndim == 2:
        return dtrsm(1.0, np.asfortranarray(L), np.asarray(B).T, side=1, lower=1,
                     trans_a=0 if trans else 1).T
    return scipy.linalg.solve_triangular(L, B, lower=True, trans=1 if trans else 0,
                                         check_finite=False)


def _kernels(X: np.ndarray, Z: np.ndarray, h: np.ndarray):
    """Scaled inputs, ``alpha^2``, ``K_mm`` (no ridge) and ``K_mn`` of one output."""
    D = X.shape[1]
    Xs, Zs = scaled(X, h[:D]), scaled(Z, h[:D])
    sf2 = float(np.exp(2.0 * h[D]))
    Kmm0 = np.exp(2.0 * h[D] - 0.5 * sq_dist(Zs, Zs))
    np.fill_diagonal(Kmm0, sf2)
    Kmn = np.exp(2.0 * h[D] - 0.5 * sq_dist(Zs, Xs))
    return Xs, Zs, sf2, Kmm0, Kmn


def _factor(Kmm0, Kmn, sf2: float, sn2: float, y: np.ndarray, diag_add: float,
            r: np.ndarray | None = None):
    """Cholesky factors and the pieces of the LML; None if ``K_mm`` is not PD. ``r``: the
    rows' extra noise variances (n,), added to the FITC diagonal, or None."""
    m = Kmm0.shape[0]
    Kmm = Kmm0.copy()
    Kmm.flat[:: m + 1] += diag_add
    L = _chol(Kmm)
    if L is None:
        return None
    V = _tri(L, Kmn)
    lam = np.maximum(sf2 - (V * V).sum(0), 0.0) + sn2
    if r is not None:
        lam = lam + r
    sl = np.sqrt(lam)
    Vt = V / sl
    A = Vt @ Vt.T
    A.flat[:: m + 1] += 1.0
    La = _chol(A)
    if La is None:  # A = I + Vt Vt^T has eigenvalues >= 1: only NaNs get here
        raise NotPositiveDefiniteError("FITC: I + V Lambda^-1 V^T is not positive definite")
    yt = y / sl
    c = _tri(La, Vt @ yt)
    n = y.size
    lml = (-0.5 * (float(yt @ yt) - float(c @ c)) - 0.5 * float(np.log(lam).sum())
           - float(np.log(np.diag(La)).sum()) - 0.5 * n * _LOG_2PI)
    return lml, (L, V, lam, sl, Vt, La, c)


def _inv_diff(L: np.ndarray, La: np.ndarray) -> np.ndarray:
    """``iK = K_mm^-1 - Q^-1 = L^-T (I - A^-1) L^-1``, symmetrised."""
    m = L.shape[0]
    Lai = _tri(La, np.eye(m))  # La^-1
    inner = -(Lai.T @ Lai)  # -A^-1
    inner.flat[:: m + 1] += 1.0
    Li = _tri(L, np.eye(m))
    iK = Li.T @ inner @ Li
    return 0.5 * (iK + iK.T)


@dataclass(frozen=True)
class _Parts:
    """What the gradient of one output's FITC LML reuses from its value."""

    Xs: np.ndarray
    Zs: np.ndarray
    ell: np.ndarray
    sf2: float
    sn2: float
    Kmm0: np.ndarray
    Kmn: np.ndarray
    L: np.ndarray
    Vt: np.ndarray
    sl: np.ndarray
    La: np.ndarray
    c: np.ndarray
    y: np.ndarray


def fitc_value(inputs, y, log_hyp_a, inducing, ridge: float = FITC_RIDGE, row_noise=None):
    """FITC LML of one output and the pieces its gradient needs (:func:`fitc_gradient`).

    ``row_noise``: optional (n,) extra noise variances of the rows, added to the FITC
    diagonal ``Lambda`` (constants: the gradient keeps its form).

    Raises
    ------
    NotPositiveDefiniteError
        If ``K_mm + ridge I`` is not numerically positive definite (no jitter is added).
    """
    X = np.asarray(inputs, dtype=float)
    yv = np.asarray(y, dtype=float).reshape(-1)
    h = np.asarray(log_hyp_a, dtype=float).reshape(-1)
    Z = np.asarray(inducing, dtype=float)
    D = X.shape[1]
    Xs, Zs, sf2, Kmm0, Kmn = _kernels(X, Z, h)
    sn2 = float(np.exp(2.0 * h[D + 1]))
    r = None if row_noise is None else np.asarray(row_noise, dtype=float).reshape(-1)
    out = _factor(Kmm0, Kmn, sf2, sn2, yv, ridge, r)
    if out is None:
        raise NotPositiveDefiniteError(
            f"FITC: K_mm + {ridge:g} I is not positive definite (near-duplicate inducing "
            f"inputs?) at log_hyp {h.round(3).tolist()}")
    lml, (L, _, _, sl, Vt, La, c) = out
    return lml, _Parts(Xs=Xs, Zs=Zs, ell=np.exp(h[:D]), sf2=sf2, sn2=sn2, Kmm0=Kmm0,
                       Kmn=Kmn, L=L, Vt=Vt, sl=sl, La=La, c=c, y=yv)


def fitc_gradient(parts) -> tuple[np.ndarray, np.ndarray]:
    """Gradient ``(dL/d log_hyp_a (D+2,), dL/d inducing (M, D))`` from :func:`fitc_value`."""
    p = parts
    D = p.Xs.shape[1]
    sl, Vt, La, L = p.sl, p.Vt, p.La, p.L
    lam = sl * sl
    Tm = _tri(La, Vt)                                    # La^-1 Vt          (M, n)
    a = (p.y / sl - Vt.T @ _tri(La, p.c, trans=True)) / sl  # C^-1 y         (n,)
    w = a * a - (1.0 - (Tm * Tm).sum(0)) / lam           # diag(a a^T - C^-1)
    P = _tri(L, Vt * sl, trans=True)                     # K_mm^-1 K_mn      (M, n)
    PCi = _tri(L @ La, Tm, trans=True)                   # P C^-1 Lambda^1/2 (M, n)
    PCi /= sl
    Pa = P @ a
    Pw = P * w
    G_mm = np.outer(Pa, Pa) - _inv_diff(L, La) - Pw @ P.T
    # Hn = G_mn * K_mn with G_mn = Pa a^T - P C^-1 - P diag(w), built in place
    Hn = np.outer(Pa, a)
    Hn -= PCi
    Hn -= Pw
    Hn *= p.Kmn
    Hm = G_mm * p.Kmm0
    rn, cn, rm = Hn.sum(1), Hn.sum(0), Hm.sum(1)
    Xs, Zs = p.Xs, p.Zs
    HnX = Hn @ Xs
    HmZ = Hm @ Zs
    grad_h = np.empty(D + 2)
    # <G_mn, K_mn * (zs_d - xs_d)^2> - 1/2 <G_mm, K_mm * (zs_d - zs_d')^2>
    grad_h[:D] = (rn @ Zs**2 + cn @ Xs**2 - 2.0 * (Zs * HnX).sum(0)
                  - (rm @ Zs**2 - (Zs * HmZ).sum(0)))
    grad_h[D] = 2.0 * Hn.sum() - Hm.sum() + p.sf2 * float(w.sum())
    grad_h[D + 1] = p.sn2 * float(w.sum())
    grad_Z = ((HnX - rn[:, None] * Zs) - (HmZ - rm[:, None] * Zs)) / p.ell
    return grad_h, grad_Z


def fitc_lml_and_gradient(inputs, y, log_hyp_a, inducing, ridge: float = FITC_RIDGE,
                          gradient: bool = True, row_noise=None):
    """FITC log marginal likelihood of one output and its exact gradient.

    Parameters
    ----------
    inputs : (n, D) array
    y : (n,) array, one target column
    log_hyp_a : (D+2,) array, ``log l_1..l_D, log alpha, log sigma_noise``
    inducing : (M, D) array
    ridge : float, added to the diagonal of ``K_mm``
    gradient : bool, compute the gradient (False: ``grad_h`` and ``grad_Z`` are None)
    row_noise : optional (n,) extra noise variances of the rows (>= 0)

    Returns
    -------
    lml : float
    grad_h : (D+2,) array, ``dL/d log_hyp_a``
    grad_Z : (M, D) array, ``dL/d inducing``

    Raises
    ------
    NotPositiveDefiniteError
        If ``K_mm + ridge I`` is not numerically positive definite (no jitter is added).
    """
    lml, parts = fitc_value(inputs, y, log_hyp_a, inducing, ridge, row_noise)
    if not gradient:
        return lml, None, None
    return (lml, *fitc_gradient(parts))


def fitc_lml_total(inputs, targets, log_hyp, inducing, ridge: float = FITC_RIDGE,
                   gradient: bool = True, row_noise=None):
    """Sum over outputs of the FITC LML, with its gradient (inducing inputs shared).

    Parameters
    ----------
    inputs : (n, D), targets : (n, E), log_hyp : (D+2, E), inducing : (M, D)
    row_noise : optional (n, E) extra noise variances per row and output

    Returns
    -------
    lml : float
    grad_hyp : (D+2, E) array or None
    grad_Z : (M, D) array (summed over outputs) or None
    """
    X = np.asarray(inputs, dtype=float)
    Y = np.asarray(targets, dtype=float)
    H = np.asarray(log_hyp, dtype=float)
    Z = np.asarray(inducing, dtype=float)
    R = check_row_noise(row_noise, X.shape[0], Y.shape[1])
    total = 0.0
    gH = np.empty_like(H) if gradient else None
    gZ = np.zeros_like(Z) if gradient else None
    for a in range(Y.shape[1]):
        lml, gh, gz = fitc_lml_and_gradient(X, Y[:, a], H[:, a], Z, ridge, gradient,
                                            None if R is None else R[:, a])
        total += lml
        if gradient:
            gH[:, a] = gh
            gZ += gz
    return total, gH, gZ


def sparse_posterior(inputs, targets, log_hyp, inducing, ridge: float = FITC_RIDGE,
                     max_relative_jitter: float = 1e-2, row_noise=None) -> SparsePosterior:
    """FITC weights and ``K_mm^-1 - Q^-1`` for every output, through Cholesky factors.

    If ``K_mm + ridge I`` is not numerically positive definite (near-duplicate inducing
    inputs), jitter ``1e-10, 1e-9, ...`` times ``alpha^2`` is added until it is, with a
    :class:`~tk_casadi.errors.JitterWarning`; past ``max_relative_jitter`` a
    :class:`~tk_casadi.errors.NotPositiveDefiniteError` is raised.

    Parameters
    ----------
    inputs : (n, D), targets : (n, E), log_hyp : (D+2, E), inducing : (M, D) with M <= n
    ridge : float, PILCO's 1e-6 by default
    row_noise : optional (n, E) extra noise variances per row and output, added to
        ``Lambda`` (:func:`~tk_casadi.gp.posterior.check_row_noise`)

    Returns
    -------
    SparsePosterior
    """
    X, Y, H = check_training_data(inputs, targets, log_hyp)
    if H is None:
        raise DataError("log_hyp is required")
    n, D = X.shape
    Z = check_inducing(inducing, D, n)
    M, E = Z.shape[0], Y.shape[1]
    R = check_row_noise(row_noise, n, E)
    beta = np.empty((M, E))
    iK = np.empty((E, M, M))
    chol_mm = np.empty((E, M, M))
    chol_q = np.empty((E, M, M))
    lam = np.empty((n, E))
    jitter = np.zeros(E)
    lml = np.empty(E)
    for a in range(E):
        h = H[:, a]
        _, _, sf2, Kmm0, Kmn = _kernels(X, Z, h)
        sn2 = float(np.exp(2.0 * h[D + 1]))
        extra, rel = 0.0, 1e-10
        while True:
            out = _factor(Kmm0, Kmn, sf2, sn2, Y[:, a], ridge + extra,
                          None if R is None else R[:, a])
            if out is not None:
                break
            if rel > max_relative_jitter:
                raise NotPositiveDefiniteError(
                    f"FITC output {a}: K_mm is not positive definite even with jitter "
                    f"{extra:.3g} ({max_relative_jitter:g} of alpha^2) on top of the ridge "
                    f"{ridge:g}; check for duplicate inducing inputs")
            extra = rel * sf2
            rel *= 10.0
        if extra > 0.0:
            warnings.warn(f"FITC output {a}: added jitter {extra:.3g} to K_mm (ridge {ridge:g}) "
                          "to make it positive definite", JitterWarning, stacklevel=2)
        lml[a], (L, _, lam_a, _, _, La, c) = out
        Lq = L @ La
        beta[:, a] = _tri(Lq, c, trans=True)
        iK[a] = _inv_diff(L, La)
        chol_mm[a], chol_q[a], lam[:, a], jitter[a] = L, Lq, lam_a, extra
    return SparsePosterior(beta=beta, iK=iK, chol_mm=chol_mm, chol_q=chol_q, lam=lam,
                           jitter=jitter, lml=lml)
