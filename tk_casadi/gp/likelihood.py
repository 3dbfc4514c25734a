"""The log marginal likelihood of an SE-ARD GP and its exact gradient.

``L = -1/2 y^T a - sum log diag(chol) - n/2 log 2 pi`` with ``a = K^-1 y`` and
``dL/dh = 1/2 tr((a a^T - K^-1) dK/dh)``, where ``K = K_f + sigma^2 I + diag(r)`` and ``h`` is
one column of ``log_hyp`` (PILCO layout). ``r`` (0 unless given) is a known extra noise
variance per training row, as for synthetic rows less certain than measured ones (a
heteroscedastic GP with the per-row part fixed); it does not depend on ``h``, so the
gradient keeps its form. :class:`LMLCallback` hands both to CasADi, so that
IPOPT gets exact gradients without CasADi differentiating through a factorisation.

Why a Callback and not MX AD (measured at n = 300, D = 6 on the development machine):
value and gradient took 78-160 ms through MX ``solve`` and ``log(det(K))`` against
3-4 ms here, and ``det`` overflowed to ``-inf`` at signal std 30, noise std 3 (a valid
point with LML -1208).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.linalg

from tk_casadi.errors import NotPositiveDefiniteError
from tk_casadi.gp.kernel import scaled, sq_dist
from tk_casadi.gp.posterior import check_row_noise, inverse_lower
from tk_casadi.symbolic import ValueGradientCallback

__all__ = ["LOG_2PI", "LMLCallback", "lml_and_gradient", "lml_hessian"]

#: ``log(2 pi)``, the constant of the Gaussian log density.
LOG_2PI = float(np.log(2.0 * np.pi))


def _lml_value(X: np.ndarray, y: np.ndarray, h: np.ndarray, r: np.ndarray | None = None):
    """LML and the pieces its gradient needs: ``(lml, (L, a, Kf, Z, sn2, r))``; ``r`` the
    per-row extra noise variances (n,) or None."""
    n, D = X.shape
    Z = scaled(X, h[:D])
    Kf = np.exp(2.0 * h[D] - 0.5 * sq_dist(Z, Z))
    sn2 = float(np.exp(2.0 * h[D + 1]))
    K = Kf.copy()
    K.flat[:: n + 1] += sn2 if r is None else sn2 + r
    L, info = scipy.linalg.lapack.dpotrf(K, lower=1, clean=1, overwrite_a=1)
    if info != 0:
        raise NotPositiveDefiniteError(
            f"kernel matrix not positive definite at log_hyp {h.round(3).tolist()}"
        )
    a = scipy.linalg.cho_solve((L, True), y, check_finite=False)
    lml = -0.5 * float(y @ a) - float(np.log(np.diag(L)).sum()) - 0.5 * n * LOG_2PI
    return lml, (L, a, Kf, Z, sn2, r)


def _lml_gradient(parts) -> tuple[np.ndarray, np.ndarray]:
    """``dL/dh = 1/2 tr((a a^T - K^-1) dK/dh)`` from the pieces of :func:`_lml_value`,
    and the lower triangle of ``K^-1`` it needed."""
    L, a, Kf, Z, sn2, _ = parts
    D = Z.shape[1]
    iK = inverse_lower(L)
    # WK = (a a^T - K^-1) * K_f (symmetric) is never formed: its row sums r and WK Z come
    # from the rank-one part and from M, the lower triangle of K^-1 * K_f (dpotri leaves the
    # upper triangle of the cleaned factor at 0), as M + M^T - diag(M): 20 % less time at
    # n = 300 than symmetrising K^-1 first
    M = iK * Kf
    dM = np.diag(M)
    aZ = a[:, None] * Z
    r = a * (Kf @ a) - (M.sum(1) + M.sum(0) - dM)
    WKZ = a[:, None] * (Kf @ aZ) - (M @ Z + M.T @ Z - dM[:, None] * Z)
    grad = np.empty(D + 2)
    # 1/2 sum_ij WK_ij (z_id - z_jd)^2 = r^T z_d^2 - z_d^T WK z_d  (WK symmetric)
    grad[:D] = r @ Z**2 - (Z * WKZ).sum(0)
    grad[D] = float(r.sum())  # 1/2 tr(W 2 K_f)
    grad[D + 1] = sn2 * (float(a @ a) - float(np.trace(iK)))  # 1/2 tr(W 2 sigma^2 I)
    return grad, iK


def _lml_hessian(parts, iK_lower: np.ndarray, grad: np.ndarray) -> np.ndarray:
    """The exact Hessian ``d^2 L / dh dh^T`` (D+2, D+2) from the pieces of
    :func:`_lml_value` and :func:`_lml_gradient` at the same point.

    With ``W = a a^T - K^-1`` and ``K_i = dK/dh_i``,
    ``H_ij = 1/2 tr(W K_ij) - a^T K_i K^-1 K_j a + 1/2 tr(K^-1 K_i K^-1 K_j)``. For the
    SE-ARD kernel in log parameters ``K_d = K_f o S_d`` (``S_d`` the squared scaled
    distances in dimension d), ``K_alpha = 2 K_f`` and ``K_noise = 2 sigma^2 I`` (the
    per-row variances ``r`` are constants); the
    second derivatives are ``K_f o S_d o S_e`` less ``2 K_d`` on the diagonal,
    ``2 K_d``, ``4 K_f`` and ``4 sigma^2 I``, so ``1/2 tr(W K_ij)`` is a sum over
    ``W o K_f o S_d o S_e`` plus multiples of the gradient. The cost is dominated by the
    D products ``K^-1 K_d`` (``K^-1 K_alpha = 2 (I - K^-1 diag(sigma^2 + r))`` needs none):
    ``D n^3`` flops against the gradient's ``n^3 / 3``.
    """
    L, a, Kf, Z, sn2, r = parts
    n, D = Z.shape
    p = D + 2
    iK = iK_lower + iK_lower.T
    iK.flat[:: n + 1] = np.diag(iK_lower)
    S = (Z.T[:, :, None] - Z.T[:, None, :]) ** 2  # (D, n, n)
    B = np.empty((p, n, n))  # K^-1 K_i
    KS = np.empty((n, n))
    V = np.empty((n, p))  # K_i a
    for d in range(D):
        np.multiply(Kf, S[d], out=KS)
        np.matmul(iK, KS, out=B[d])
        V[:, d] = KS @ a
    # K^-1 K_alpha = 2 K^-1 K_f = 2 (I - K^-1 diag(sigma^2 + r))
    B[D] = -2.0 * iK * (sn2 if r is None else (sn2 + r)[None, :])
    B[D].flat[:: n + 1] += 2.0
    B[D + 1] = 2.0 * sn2 * iK
    V[:, D] = 2.0 * (Kf @ a)
    V[:, D + 1] = 2.0 * sn2 * a
    Bf = B.reshape(p, -1)
    T = Bf @ B.transpose(0, 2, 1).reshape(p, -1).T  # tr(K^-1 K_i K^-1 K_j)
    Q = V.T @ (iK @ V)  # a^T K_i K^-1 K_j a
    Sf = S.reshape(D, -1)
    WK = (np.outer(a, a) - iK) * Kf
    R = np.zeros((p, p))  # 1/2 tr(W K_ij)
    R[:D, :D] = 0.5 * (Sf * WK.reshape(1, -1)) @ Sf.T - 2.0 * np.diag(grad[:D])
    R[:D, D] = R[D, :D] = 2.0 * grad[:D]
    R[D, D] = 2.0 * grad[D]
    R[D + 1, D + 1] = 2.0 * grad[D + 1]
    H = R - Q + 0.5 * T
    return 0.5 * (H + H.T)


def _row_noise_column(row_noise, n: int) -> np.ndarray | None:
    """One output's per-row noise variances (n,), checked as the models check theirs."""
    R = check_row_noise(None if row_noise is None else np.reshape(row_noise, -1), n, 1)
    return None if R is None else R[:, 0]


def lml_and_gradient(inputs, y, log_hyp_a, row_noise=None) -> tuple[float, np.ndarray]:
    """Log marginal likelihood of one SE-ARD GP and its exact gradient.

    ``L = -1/2 y^T a - sum log diag(chol) - n/2 log 2 pi`` with ``a = K^-1 y`` and
    ``dL/dh = 1/2 tr((a a^T - K^-1) dK/dh)``, where ``K = K_f + sigma^2 I + diag(r)``.

    Parameters
    ----------
    inputs : (n, D) array
    y : (n,) array, one target column
    log_hyp_a : (D+2,) array, ``log l_1..l_D, log alpha, log sigma_noise``
    row_noise : optional (n,) array ``r`` of extra noise variances per row (>= 0)

    Returns
    -------
    lml : float
    grad : (D+2,) array, ``dL/d log_hyp_a``

    Raises
    ------
    NotPositiveDefiniteError
        If ``K`` is not numerically positive definite (no jitter is added here).
    """
    X = np.asarray(inputs, dtype=float)
    yv = np.asarray(y, dtype=float).reshape(-1)
    h = np.asarray(log_hyp_a, dtype=float).reshape(-1)
    lml, parts = _lml_value(X, yv, h, _row_noise_column(row_noise, X.shape[0]))
    return lml, _lml_gradient(parts)[0]


def lml_hessian(inputs, y, log_hyp_a, row_noise=None) -> np.ndarray:
    """The exact Hessian ``d^2 L / d log_hyp_a^2`` (D+2, D+2) of :func:`lml_and_gradient`'s
    log marginal likelihood (same arguments and errors)."""
    X = np.asarray(inputs, dtype=float)
    yv = np.asarray(y, dtype=float).reshape(-1)
    h = np.asarray(log_hyp_a, dtype=float).reshape(-1)
    _, parts = _lml_value(X, yv, h, _row_noise_column(row_noise, X.shape[0]))
    grad, iK = _lml_gradient(parts)
    return _lml_hessian(parts, iK, grad)


class LMLCallback(ValueGradientCallback):
    """``h (D+2) -> LML(h)`` with an exact Jacobian, evaluated in NumPy/SciPy.

    A non-positive-definite kernel matrix gives ``-inf`` (IPOPT then cuts its step back).
    The factorisation at the last point is cached: IPOPT's line search asks for values
    only, and for the gradient at the accepted point, whose factor is then reused.
    """

    def __init__(self, name: str, X: np.ndarray, y: np.ndarray, *, hessian: bool = False,
                 row_noise: np.ndarray | None = None):
        ca.Callback.__init__(self)
        self._X = X
        self._lml = 0.0
        self.n_vars = X.shape[1] + 2
        self.has_hessian = bool(hessian)
        self.set_target(y, row_noise)  # the target, an empty cache and zero counts
        self.construct(name, {})

    def set_target(self, y: np.ndarray, row_noise: np.ndarray | None = None) -> None:
        """Evaluate the LML of another target column (with its per-row extra noise
        variances, if any) from now on (same inputs), with the cache and the evaluation
        counters reset: one NLP serves every output."""
        y = np.asarray(y, dtype=float).reshape(-1)
        if y.shape != (self._X.shape[0],):
            raise ValueError(f"target must have {self._X.shape[0]} entries, got {y.shape}")
        self._y = y
        self._r = _row_noise_column(row_noise, self._X.shape[0])
        self._key: bytes | None = None
        self._parts = None
        self._grad: np.ndarray | None = None
        self._iK_lower: np.ndarray | None = None
        self._hess: np.ndarray | None = None
        self.n_value = 0
        self.n_grad = 0
        self.n_hess = 0

    def _at(self, h: np.ndarray) -> None:
        key = h.tobytes()
        if key != self._key:
            self.n_value += 1
            try:
                self._lml, self._parts = _lml_value(self._X, self._y, h, self._r)
            except NotPositiveDefiniteError:
                self._lml, self._parts = -np.inf, None
            self._grad = None
            self._iK_lower = None
            self._hess = None
            self._key = key

    def value(self, h: np.ndarray) -> float:
        self._at(h)
        return self._lml

    def gradient(self, h: np.ndarray) -> np.ndarray:
        self._at(h)
        if self._grad is None:
            self.n_grad += 1
            if self._parts is None:
                self._grad = np.full(self.n_vars, np.nan)
            else:
                self._grad, self._iK_lower = _lml_gradient(self._parts)
        return self._grad

    def hessian(self, h: np.ndarray) -> np.ndarray:
        """The exact Hessian at ``h`` (NaN where the kernel matrix is not positive definite);
        used by CasADi when the callback was built with ``hessian=True``."""
        grad = self.gradient(h)
        if self._hess is None:
            self.n_hess += 1
            if self._parts is None:
                self._hess = np.full((self.n_vars, self.n_vars), np.nan)
            else:
                self._hess = _lml_hessian(self._parts, self._iK_lower, grad)
        return self._hess

    def factors_at(self, h: np.ndarray):
        """``(L, K^-1 y, lower triangle of K^-1 or None)`` computed at exactly ``h`` (the
        last point evaluated), or None: :func:`~tk_casadi.gp.posterior.posterior` reuses
        them instead of factorising the kernel matrix again."""
        h = np.asarray(h, dtype=float).reshape(-1)
        if self._parts is None or h.tobytes() != self._key:
            return None
        return self._parts[0], self._parts[1], self._iK_lower
