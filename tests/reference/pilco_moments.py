"""Slow, loop-based NumPy references for :mod:`tk_casadi.moments`.

Each function follows the documented algorithm of MATLAB PILCO (``gp0``, ``gp2``,
``gSat``, ``gTrig``, ``lossSat``) and the formulas in ``docs/architecture.md`` entry by
entry, with plain loops, so that it shares no vectorisation (and no CasADi) with the code
under test. They are meant for small cases only (n of a few dozen).

Conventions are PILCO's: ``log_hyp[:, a] = [log l_1 .. log l_D, log alpha, log sigma]``,
``V``/``C`` are ``inv(s)`` times the input-output covariance, trig outputs are interleaved
``[sin x_i1, cos x_i1, sin x_i2, ...]``.
"""

from __future__ import annotations

import math

import numpy as np

#: PILCO ``gp2`` adds this to the diagonal of the predictive covariance.
GP2_DIAGONAL_JITTER = 1e-6


# --------------------------------------------------------------------------- GPs
def se_ard_entry(xa: np.ndarray, xb: np.ndarray, log_hyp_a: np.ndarray) -> float:
    """``alpha^2 exp(-1/2 sum_d ((xa_d - xb_d) / l_d)^2)`` for two (D,) points."""
    D = xa.shape[0]
    acc = 0.0
    for d in range(D):
        r = (xa[d] - xb[d]) / math.exp(log_hyp_a[d])
        acc += r * r
    return math.exp(2.0 * log_hyp_a[D]) * math.exp(-0.5 * acc)


def gp_train_ref(X: np.ndarray, Y: np.ndarray, log_hyp: np.ndarray):
    """Kernel-plus-noise matrices, their inverses and ``beta`` for each output.

    Returns
    -------
    Kn : (E, n, n), iK : (E, n, n), beta : (n, E)
    """
    n, D = X.shape
    E = Y.shape[1]
    Kn = np.empty((E, n, n))
    for a in range(E):
        for i in range(n):
            for j in range(n):
                Kn[a, i, j] = se_ard_entry(X[i], X[j], log_hyp[:, a])
            Kn[a, i, i] += math.exp(2.0 * log_hyp[D + 1, a])
    iK = np.stack([np.linalg.inv(Kn[a]) for a in range(E)])
    beta = np.stack([np.linalg.solve(Kn[a], Y[:, a]) for a in range(E)], axis=1)
    return Kn, iK, beta


def gp_predict_ref(X, Y, log_hyp, x):
    """Deterministic GP prediction at a point ``x`` (D,): mean (E,), latent variance (E,).

    Mean ``k_*^T beta``, variance ``alpha^2 - k_*^T (K + sigma^2 I)^-1 k_*`` (no noise).
    """
    n, D = X.shape
    E = Y.shape[1]
    _, iK, beta = gp_train_ref(X, Y, log_hyp)
    mean = np.empty(E)
    var = np.empty(E)
    for a in range(E):
        k = np.array([se_ard_entry(X[i], x, log_hyp[:, a]) for i in range(n)])
        mean[a] = k @ beta[:, a]
        var[a] = math.exp(2.0 * log_hyp[D, a]) - k @ iK[a] @ k
    return mean, var


def gp_moments_ref(X, Y, log_hyp, m, s, model_uncertainty=True):
    """Exact moment matching of E SE-ARD GPs at ``x ~ N(m, s)`` (PILCO ``gp0``/``gp2``).

    Parameters
    ----------
    X : (n, D), Y : (n, E), log_hyp : (D+2, E), m : (D,), s : (D, D)
    model_uncertainty : True for ``gp0`` (adds ``alpha^2 - tr(iK Q)`` on the diagonal),
        False for ``gp2`` (mean function only, plus a 1e-6 diagonal jitter).

    Returns
    -------
    M : (E,), S : (E, E), V : (D, E)
    """
    X = np.asarray(X, float)
    Y = np.asarray(Y, float).reshape(X.shape[0], -1)
    H = np.asarray(log_hyp, float).reshape(X.shape[1] + 2, -1)
    _, iK, beta = gp_train_ref(X, Y, H)
    return gp_moments_from_weights_ref(X, beta, iK, H, m, s, model_uncertainty)


def gp_moments_from_weights_ref(X, beta, iK, log_hyp, m, s, model_uncertainty=True):
    """:func:`gp_moments_ref` from given weights ``beta`` (n, E) and ``iK`` (E, n, n).

    With the inducing inputs as ``X``, the FITC weights as ``beta`` and
    ``K_mm^-1 - Q^-1`` as ``iK`` this is PILCO's ``gp1``.
    """
    X = np.asarray(X, float)
    H = np.asarray(log_hyp, float).reshape(X.shape[1] + 2, -1)
    m = np.asarray(m, float).reshape(-1)
    s = np.asarray(s, float).reshape(m.size, m.size)
    n, D = X.shape
    E = H.shape[1]
    I = np.eye(D)
    nu = [X[i] - m for i in range(n)]
    lam = [np.diag(np.exp(2.0 * H[:D, a])) for a in range(E)]
    ilam = [np.diag(np.exp(-2.0 * H[:D, a])) for a in range(E)]

    M = np.zeros(E)
    V = np.zeros((D, E))
    for a in range(E):
        sf2 = math.exp(2.0 * H[D, a])
        factor = sf2 / math.sqrt(np.linalg.det(s @ ilam[a] + I))
        SpL = s + lam[a]
        w = np.zeros(D)
        for i in range(n):
            q = factor * math.exp(-0.5 * nu[i] @ np.linalg.solve(SpL, nu[i]))
            M[a] += beta[i, a] * q
            w += beta[i, a] * q * nu[i]
        # cov[x, f_a] = s (s + Lambda)^-1 w, so inv(s) cov[x, f_a] = (s + Lambda)^-1 w
        V[:, a] = np.linalg.solve(SpL, w)

    S = np.zeros((E, E))
    for a in range(E):
        for b in range(E):
            R = s @ (ilam[a] + ilam[b]) + I
            iRS = np.linalg.solve(R, s)
            tR = 1.0 / math.sqrt(np.linalg.det(R))
            Q = np.empty((n, n))
            for i in range(n):
                ka = se_ard_entry(X[i], m, H[:, a])
                for j in range(n):
                    kb = se_ard_entry(X[j], m, H[:, b])
                    z = ilam[a] @ nu[i] + ilam[b] @ nu[j]
                    Q[i, j] = ka * kb * tR * math.exp(0.5 * z @ iRS @ z)
            S[a, b] = beta[:, a] @ Q @ beta[:, b] - M[a] * M[b]
            if a == b:
                if model_uncertainty:
                    S[a, a] += math.exp(2.0 * H[D, a]) - np.trace(iK[a] @ Q)
                else:
                    S[a, a] += GP2_DIAGONAL_JITTER
    return M, S, V


# ------------------------------------------------------------- Gaussian trig identities
def _e_sin(mu: float, var: float) -> float:
    """``E[sin c]`` for ``c ~ N(mu, var)``."""
    return math.exp(-0.5 * var) * math.sin(mu)


def _e_cos(mu: float, var: float) -> float:
    """``E[cos c]`` for ``c ~ N(mu, var)``."""
    return math.exp(-0.5 * var) * math.cos(mu)


def _cov_sin_sin(ma, mb, vaa, vbb, vab):
    """``Cov[sin a, sin b]``: ``sin a sin b = (cos(a-b) - cos(a+b)) / 2``."""
    e_prod = 0.5 * (_e_cos(ma - mb, vaa + vbb - 2 * vab) - _e_cos(ma + mb, vaa + vbb + 2 * vab))
    return e_prod - _e_sin(ma, vaa) * _e_sin(mb, vbb)


def _cov_cos_cos(ma, mb, vaa, vbb, vab):
    """``Cov[cos a, cos b]``: ``cos a cos b = (cos(a-b) + cos(a+b)) / 2``."""
    e_prod = 0.5 * (_e_cos(ma - mb, vaa + vbb - 2 * vab) + _e_cos(ma + mb, vaa + vbb + 2 * vab))
    return e_prod - _e_cos(ma, vaa) * _e_cos(mb, vbb)


def _cov_sin_cos(ma, mb, vaa, vbb, vab):
    """``Cov[sin a, cos b]``: ``sin a cos b = (sin(a+b) + sin(a-b)) / 2``."""
    e_prod = 0.5 * (_e_sin(ma + mb, vaa + vbb + 2 * vab) + _e_sin(ma - mb, vaa + vbb - 2 * vab))
    return e_prod - _e_sin(ma, vaa) * _e_cos(mb, vbb)


# ------------------------------------------------------------------------- squash
def squash_moments_ref(m, v, u_max):
    """Moments of ``u = u_max (9 sin x + sin 3x) / 8``, ``x ~ N(m, v)`` (PILCO ``gSat``).

    Parameters
    ----------
    m : (F,), v : (F, F), u_max : (F,) or scalar

    Returns
    -------
    M : (F,), S : (F, F), C : (F, F) = ``inv(v) cov[x, u]`` (needs ``v`` invertible)
    """
    m = np.asarray(m, float).reshape(-1)
    F = m.size
    v = np.asarray(v, float).reshape(F, F)
    e = np.broadcast_to(np.asarray(u_max, float).reshape(-1), (F,))
    # u_i = sum_k c_ik sin(w_k x_i) with (c, w) = (9 e_i / 8, 1) and (e_i / 8, 3)
    terms = [(9.0 / 8.0, 1.0), (1.0 / 8.0, 3.0)]
    M = np.zeros(F)
    S = np.zeros((F, F))
    cov_xu = np.zeros((F, F))
    for i in range(F):
        for c, w in terms:
            M[i] += e[i] * c * _e_sin(w * m[i], w * w * v[i, i])
            # Stein: cov[x_k, sin(w x_i)] = w v_ki E[cos(w x_i)]
            for k in range(F):
                cov_xu[k, i] += e[i] * c * w * v[k, i] * _e_cos(w * m[i], w * w * v[i, i])
        for j in range(F):
            for ci, wi in terms:
                for cj, wj in terms:
                    S[i, j] += e[i] * ci * e[j] * cj * _cov_sin_sin(
                        wi * m[i], wj * m[j], wi * wi * v[i, i], wj * wj * v[j, j],
                        wi * wj * v[i, j],
                    )
    C = np.linalg.solve(v, cov_xu)
    return M, S, C


# --------------------------------------------------------------------------- trig
def trig_moments_ref(m, v, angle_indices):
    """Moments of ``[sin x_i1, cos x_i1, sin x_i2, ...]``, ``x ~ N(m, v)`` (PILCO ``gTrig``).

    Parameters
    ----------
    m : (D,), v : (D, D), angle_indices : sequence of A indices

    Returns
    -------
    M : (2A,), V : (2A, 2A), C : (D, 2A) = ``inv(v) cov[x, trig(x)]`` (needs ``v``
    invertible)
    """
    m = np.asarray(m, float).reshape(-1)
    D = m.size
    v = np.asarray(v, float).reshape(D, D)
    idx = [int(i) for i in angle_indices]
    # output p is (kind, input index): kind "s" for sin, "c" for cos, interleaved
    outs = [(kind, i) for i in idx for kind in ("s", "c")]
    P = len(outs)
    M = np.empty(P)
    V = np.empty((P, P))
    cov_xy = np.empty((D, P))
    for p, (kind, i) in enumerate(outs):
        if kind == "s":
            M[p] = _e_sin(m[i], v[i, i])
        else:
            M[p] = _e_cos(m[i], v[i, i])
        for k in range(D):
            # Stein: cov[x_k, g(x_i)] = v_ki E[g'(x_i)]
            if kind == "s":
                cov_xy[k, p] = v[k, i] * _e_cos(m[i], v[i, i])
            else:
                cov_xy[k, p] = -v[k, i] * _e_sin(m[i], v[i, i])
        for q, (kind_q, j) in enumerate(outs):
            args = (m[i], m[j], v[i, i], v[j, j], v[i, j])
            if kind == "s" and kind_q == "s":
                V[p, q] = _cov_sin_sin(*args)
            elif kind == "c" and kind_q == "c":
                V[p, q] = _cov_cos_cos(*args)
            elif kind == "s":
                V[p, q] = _cov_sin_cos(*args)
            else:
                V[p, q] = _cov_sin_cos(m[j], m[i], v[j, j], v[i, i], v[i, j])
    C = np.linalg.solve(v, cov_xy)
    return M, V, C


# ------------------------------------------------------------------------- reward
def _expected_sat(m, s, z, W):
    """``E[exp(-(x-z)^T W (x-z)/2)] = |I + sW|^-1/2 exp(-(m-z)^T W (I + sW)^-1 (m-z)/2)``."""
    D = m.size
    A = np.eye(D) + s @ W
    dm = m - z
    WiA = W @ np.linalg.inv(A)
    quad = 0.0
    for i in range(D):
        for j in range(D):
            quad += dm[i] * WiA[i, j] * dm[j]
    return math.exp(-0.5 * quad) / math.sqrt(np.linalg.det(A))


def saturating_cost_moments_ref(m, s, target, W):
    """Mean and variance of ``1 - exp(-(x-z)^T W (x-z)/2)``, ``x ~ N(m, s)`` (``lossSat``).

    ``E[r^2]`` is ``E[r]`` with ``W`` doubled; the variance is set to 0 below 1e-12, as
    ``lossSat`` does.

    Returns
    -------
    L : float, S : float
    """
    m = np.asarray(m, float).reshape(-1)
    D = m.size
    s = np.asarray(s, float).reshape(D, D)
    z = np.asarray(target, float).reshape(D)
    W = np.asarray(W, float).reshape(D, D)
    r1 = _expected_sat(m, s, z, W)
    r2 = _expected_sat(m, s, z, 2.0 * W)
    var = r2 - r1 * r1
    if var < 1e-12:
        var = 0.0
    return 1.0 - r1, var
