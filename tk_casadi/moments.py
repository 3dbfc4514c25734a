"""Exact moment matching of Gaussian inputs through GPs, squashing, trig and the reward.

Every function here is written once with CasADi operations, so it returns NumPy arrays
when called with numbers and CasADi expressions (SX or MX, whichever was passed) when
any argument is symbolic. The array layouts and conventions are MATLAB PILCO's:

============================  =============================  ==========================
function                      PILCO equivalent                returns
============================  =============================  ==========================
:func:`gp_moments`            ``gp0`` (``model_uncertainty``) ``M`` (E), ``S`` (E, E),
                              / ``gp2`` (without)             ``V`` (D, E)
:func:`squash_moments`        ``gSat``                        ``M`` (F), ``S`` (F, F),
                                                              ``C`` (F, F)
:func:`trig_moments`          ``gTrig``                       ``M`` (2A), ``V`` (2A, 2A),
                                                              ``C`` (D, 2A)
:func:`saturating_cost_moments` ``lossSat``                   ``L``, ``S`` (scalars)
============================  =============================  ==========================

``V`` and ``C`` are "``inv(s)`` times the input-output covariance". They are computed
without inverting ``s`` (Stein's lemma), so they stay defined when ``s`` is singular.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

from tk_casadi.errors import DataError
from tk_casadi.kernel import check_training_data, posterior

__all__ = [
    "GP2_JITTER",
    "pair_weights",
    "gp_moments",
    "gp_moments_graph",
    "saturating_cost_moments",
    "squash_moments",
    "trig_moments",
]

#: Diagonal jitter PILCO's ``gp2`` adds to the predictive covariance of the mean function.
GP2_JITTER = 1e-6

_Sym = (ca.SX, ca.MX)


# ----------------------------------------------------------------------------- helpers
def _symbolic_type(*args):
    """The CasADi symbolic type among ``args`` (SX or MX), or None if all are numbers."""
    kinds = {type(a) for a in args if isinstance(a, _Sym)}
    if len(kinds) > 1:
        raise TypeError("cannot mix SX and MX arguments in one call")
    return kinds.pop() if kinds else None


def _num(name: str, x, shape: tuple[int, ...] | None = None) -> ca.DM:
    a = np.asarray(x, dtype=float)
    if shape is not None:
        if a.size != int(np.prod(shape)):
            raise DataError(f"{name} must have shape {shape}, got {a.shape}")
        a = a.reshape(shape)
    if not np.all(np.isfinite(a)):
        raise DataError(f"{name} has non-finite (NaN/Inf) entries")
    return ca.DM(a)


def _arg(name: str, x, shape: tuple[int, int]):
    """Symbols are reshaped (column vectors stay columns); numbers become DM."""
    if isinstance(x, _Sym):
        if x.numel() != shape[0] * shape[1]:
            raise DataError(f"{name} must have {shape[0]}x{shape[1]} entries, got {x.shape}")
        return ca.reshape(x, shape[0], shape[1]) if x.shape != shape else x
    return _num(name, x, shape)


def _col_plus_row(c, r):
    """``c 1^T + 1 r^T`` for column vectors ``c`` (p) and ``r`` (q): a (p, q) matrix."""
    return ca.repmat(c, 1, r.shape[0]) + ca.repmat(r.T, c.shape[0], 1)


def _out(numeric: bool, *xs):
    """NumPy arrays for numeric calls: the first output (a mean) flattened to 1-D, the
    others kept as matrices, so that (1, 1) covariances and (D, 1) ``V``/``C`` keep their
    documented shapes."""
    if not numeric:
        return xs
    res = [np.array(ca.DM(x), dtype=float) for x in xs]
    res[0] = res[0].reshape(-1)
    return tuple(res)


def _out_scalar(numeric: bool, *xs):
    return tuple(float(x) for x in xs) if numeric else xs


# ----------------------------------------------------------------------- GP moments
def pair_weights(beta: np.ndarray, iK: np.ndarray | None, model_uncertainty: bool) -> dict:
    """Data-only weights ``W_ab = beta_a beta_b^T - delta_ab iK_a`` for ``b <= a``.

    With them, ``S_ab = |R|^-1/2 sum_ij W_ab,ij Q_ab,ij`` (before centring), which is what
    the compiled pair kernel of :mod:`tk_casadi.fastkernel` evaluates.
    """
    E = beta.shape[1]
    out = {}
    for a in range(E):
        for b in range(a + 1):
            W = np.outer(beta[:, a], beta[:, b])
            if a == b and model_uncertainty:
                W = W - iK[a]
            out[a, b] = W
    return out


def gp_moments_graph(X, beta, iK, log_hyp, m, s, model_uncertainty: bool = True,
                     pair_kernel=None, weights: dict | None = None):
    """Moment-matching graph of E independent SE-ARD GPs at ``x ~ N(m, s)``.

    The data-only quantities are passed in (numbers become constants of the graph,
    symbols stay free), which is how the policy-search rollout embeds fitted models.

    Parameters
    ----------
    X : (n, D) training inputs (DM, SX or MX)
    beta : (n, E) ``(K_a + sigma_a^2 I)^-1 y_a`` columns
    iK : sequence of E (n, n) matrices ``(K_a + sigma_a^2 I)^-1``; only read when
        ``model_uncertainty`` is true (may be None otherwise)
    log_hyp : (D+2, E) log-hyper-parameters (PILCO layout)
    m : (D, 1) input mean
    s : (D, D) input covariance
    model_uncertainty : bool
        True adds the GP's posterior variance (PILCO ``gp0``); False predicts with the
        posterior mean function only, plus PILCO ``gp2``'s diagonal jitter
        :data:`GP2_JITTER`.
    pair_kernel : callable ``(A, B, u, w, W) -> sum_ij W_ij exp(u_i + w_j + (A B^T)_ij)``,
        optional; e.g. :func:`tk_casadi.fastkernel.pair_kernel`. When given, ``weights``
        (from :func:`pair_weights`) must be too, and the O(n^2) part of ``S`` goes through
        it instead of n x n MX operations. The result is the same to rounding.

    Returns
    -------
    M : (E, 1), S : (E, E), V : (D, E) CasADi matrices of the common type.
    """
    n, D = X.shape
    E = beta.shape[1]
    eye = ca.DM.eye(D)
    inp = X - ca.repmat(m.T, n, 1)  # centred inputs, n x D
    ones = ca.DM.ones(n, 1)

    M_list, V_list, k_list, iell2 = [], [], [], []
    for a in range(E):
        iL = ca.diag(ca.exp(-log_hyp[:D, a]))
        sf2 = ca.exp(2 * log_hyp[D, a])
        scaled = ca.mtimes(inp, iL)
        B = ca.mtimes(ca.mtimes(iL, s), iL) + eye
        t = ca.transpose(ca.solve(B, scaled.T))  # scaled B^-1 (B symmetric)
        lb = ca.exp(-0.5 * ca.sum2(scaled * t)) * beta[:, a]
        c = sf2 / ca.sqrt(ca.det(B))
        M_list.append(c * ca.sum1(lb))
        V_list.append(c * ca.mtimes(iL, ca.mtimes(t.T, lb)))
        k_list.append(2 * log_hyp[D, a] - 0.5 * ca.sum2(scaled * scaled))
        iell2.append(ca.exp(-2 * log_hyp[:D, a]))
    M = ca.vertcat(*M_list)
    V = ca.horzcat(*V_list)

    S = [[None] * E for _ in range(E)]
    for a in range(E):
        ia = ca.mtimes(inp, ca.diag(iell2[a]))
        for b in range(a + 1):
            ib = ca.mtimes(inp, ca.diag(iell2[b]))
            R = ca.mtimes(s, ca.diag(iell2[a] + iell2[b])) + eye
            tR = 1.0 / ca.sqrt(ca.det(R))
            Qm = ca.solve(R, s) / 2
            aQ = ca.mtimes(ia, Qm)
            u = k_list[a] + ca.sum2(aQ * ia)
            w = k_list[b] + ca.sum2(ca.mtimes(ib, Qm) * ib)
            if pair_kernel is not None:
                # log Q = u 1^T + 1 w^T + 2 ia Qm ib^T, reduced against W_ab in one pass
                Wab = weights[a, b]
                Wab = Wab if isinstance(Wab, _Sym) else ca.DM(Wab)
                sab = tR * pair_kernel(2 * aQ, ib, u, w, Wab)
            else:
                # log Q as one product with inner size D + 2
                logQ = ca.mtimes(ca.horzcat(2 * aQ, u, ones), ca.horzcat(ib, ones, w).T)
                Q = ca.exp(logQ)
                sab = tR * ca.bilin(Q, beta[:, a], beta[:, b])
                if a == b and model_uncertainty:
                    sab = sab - tR * ca.dot(iK[a], Q)
            if a == b:
                sab = sab + (ca.exp(2 * log_hyp[D, a]) if model_uncertainty else GP2_JITTER)
            S[a][b] = sab
            S[b][a] = sab
    S = ca.vertcat(*[ca.horzcat(*row) for row in S]) - ca.mtimes(M, M.T)
    return M, S, V


def gp_moments(inputs, targets, log_hyp, m, s, model_uncertainty: bool = True):
    """Predictive moments of E independent SE-ARD GPs at an uncertain input ``N(m, s)``.

    Agrees with MATLAB PILCO's ``gp0`` (``model_uncertainty=True``: the variance holds the
    latent function's uncertainty, no observation noise) and ``gp2``
    (``model_uncertainty=False``: the mean function only, as an RBF network, plus a
    1e-6 diagonal jitter).

    Parameters
    ----------
    inputs : (n, D) training inputs
    targets : (n, E) training targets
    log_hyp : (D+2, E) rows ``log l_1..l_D, log alpha, log sigma_noise``
    m : (D,) input mean
    s : (D, D) input covariance
    model_uncertainty : bool

    Returns
    -------
    M : (E,) predictive mean
    S : (E, E) predictive covariance
    V : (D, E) ``inv(s) cov[x, f(x)]``

    NumPy arrays for numeric arguments; CasADi expressions (M as an (E, 1) column)
    when any argument is an SX or MX symbol.

    Examples
    --------
    >>> import numpy as np
    >>> X = np.linspace(-1, 1, 7)[:, None]; Y = np.sin(X)
    >>> H = np.array([[0.0], [0.0], [-3.0]])
    >>> M, S, V = gp_moments(X, Y, H, np.zeros(1), np.zeros((1, 1)))
    >>> bool(abs(M[0]) < 1e-3 and S[0, 0] < 1e-2)
    True
    """
    kind = _symbolic_type(inputs, targets, log_hyp, m, s)
    data_symbolic = any(isinstance(a, _Sym) for a in (inputs, targets, log_hyp))
    if not data_symbolic:
        X, Y, H = check_training_data(inputs, targets, log_hyp)
        n, D = X.shape
        E = Y.shape[1]
        post = posterior(X, Y, H)
        Xc, beta, Hc = ca.DM(X), ca.DM(post.beta), ca.DM(H)
        iK = [ca.DM(post.iK[a]) for a in range(E)] if model_uncertainty else None
    else:
        n, D = inputs.shape
        E = targets.shape[1] if len(targets.shape) > 1 else 1
        Xc = _arg("inputs", inputs, (n, D))
        Yc = _arg("targets", targets, (n, E))
        Hc = _arg("log_hyp", log_hyp, (D + 2, E))
        beta_cols, iK = [], []
        for a in range(E):
            iLa = ca.diag(ca.exp(-Hc[:D, a]))
            Z = ca.mtimes(Xc, iLa)
            sq = _col_plus_row(ca.sum2(Z * Z), ca.sum2(Z * Z)) - 2 * ca.mtimes(Z, Z.T)
            K = ca.exp(2 * Hc[D, a] - 0.5 * sq) + ca.exp(2 * Hc[D + 1, a]) * ca.DM.eye(n)
            iKa = ca.inv(K)
            iK.append(iKa)
            beta_cols.append(ca.mtimes(iKa, Yc[:, a]))
        beta = ca.horzcat(*beta_cols)
    mc = _arg("m", m, (D, 1))
    sc = _arg("s", s, (D, D))
    M, S, V = gp_moments_graph(Xc, beta, iK, Hc, mc, sc, model_uncertainty)
    return _out(kind is None, M, S, V)


# ------------------------------------------------------------------ sin / squash / trig
def _sin_moments(ma, va, e):
    """Moments of ``e_i sin(x_i)`` for all i, ``x ~ N(ma, va)`` (PILCO ``gSin``, all indices).

    Returns M (d, 1), V (d, d), and C (d, d) = E[d y / d x] (diagonal).
    """
    vii = ca.diag(va)
    M = e * ca.exp(-vii / 2) * ca.sin(ma)
    lq = -_col_plus_row(vii, vii) / 2
    q = ca.exp(lq)
    diff = _col_plus_row(ma, -ma)
    summ = _col_plus_row(ma, ma)
    V = (ca.exp(lq + va) - q) * ca.cos(diff) - (ca.exp(lq - va) - q) * ca.cos(summ)
    V = ca.mtimes(e, e.T) * V / 2
    C = ca.diag(e * ca.exp(-vii / 2) * ca.cos(ma))
    return M, V, C


def _squash_graph(m, v, u_max):
    F = m.shape[0]
    I = ca.DM.eye(F)
    P = ca.vertcat(I, 3 * I)  # x -> [x; 3x]
    ma = ca.mtimes(P, m)
    va = ca.mtimes(ca.mtimes(P, v), P.T)
    e = ca.vertcat(9 * u_max / 8, u_max / 8)
    M2, S2, C2 = _sin_moments(ma, va, e)
    Psum = ca.horzcat(I, I)
    M = ca.mtimes(Psum, M2)
    S = ca.mtimes(ca.mtimes(Psum, S2), Psum.T)
    C = ca.mtimes(ca.mtimes(P.T, C2), Psum.T)
    return M, (S + S.T) / 2, C


def squash_moments(m, v, u_max):
    """Moments of ``u_max (9 sin x + sin 3x) / 8`` for ``x ~ N(m, v)`` (PILCO ``gSat``).

    Parameters
    ----------
    m : (F,) mean of the unsquashed action
    v : (F, F) its covariance
    u_max : (F,) or scalar, the action bound (the squashed action lies in [-u_max, u_max])

    Returns
    -------
    M : (F,), S : (F, F), C : (F, F) = ``inv(v) cov[x, u]``
    """
    kind = _symbolic_type(m, v, u_max)
    F = m.numel() if isinstance(m, _Sym) else int(np.size(m))
    mc = _arg("m", m, (F, 1))
    vc = _arg("v", v, (F, F))
    if isinstance(u_max, _Sym):
        uc = u_max if u_max.numel() == F else ca.repmat(u_max, F, 1)
    else:
        uarr = np.broadcast_to(np.asarray(u_max, dtype=float).reshape(-1), (F,))
        uc = _num("u_max", uarr, (F, 1))
    M, S, C = _squash_graph(mc, vc, ca.reshape(uc, F, 1))
    return _out(kind is None, M, S, C)


def _trig_graph(m, v, angle_indices: Sequence[int]):
    D = m.shape[0]
    A = len(angle_indices)
    P = np.zeros((2 * A, D))
    offset = np.zeros((2 * A, 1))
    for j, i in enumerate(angle_indices):
        P[2 * j, i] = 1.0
        P[2 * j + 1, i] = 1.0
        offset[2 * j + 1] = np.pi / 2  # cos x = sin(x + pi/2)
    P = ca.DM(P)
    ma = ca.mtimes(P, m) + ca.DM(offset)
    va = ca.mtimes(ca.mtimes(P, v), P.T)
    M, V, C2 = _sin_moments(ma, va, ca.DM.ones(2 * A, 1))
    C = ca.mtimes(P.T, C2)
    return M, (V + V.T) / 2, C


def trig_moments(m, v, angle_indices: Sequence[int]):
    """Moments of ``[sin x_i, cos x_i]`` pairs for ``x ~ N(m, v)`` (PILCO ``gTrig``).

    The output is interleaved as PILCO orders it:
    ``[sin x_i1, cos x_i1, sin x_i2, cos x_i2, ...]``.

    Parameters
    ----------
    m : (D,) mean, v : (D, D) covariance, angle_indices : the A angle dimensions

    Returns
    -------
    M : (2A,), V : (2A, 2A), C : (D, 2A) = ``inv(v) cov[x, trig(x)]``
    """
    kind = _symbolic_type(m, v)
    D = int(np.prod(m.shape)) if hasattr(m, "shape") else len(m)
    idx = [int(i) for i in angle_indices]
    if any(i < 0 or i >= D for i in idx):
        raise DataError(f"angle_indices {idx} out of range for a {D}-dimensional input")
    mc = _arg("m", m, (D, 1))
    vc = _arg("v", v, (D, D))
    M, V, C = _trig_graph(mc, vc, idx)
    return _out(kind is None, M, V, C)


# -------------------------------------------------------------------------- reward
def _saturating_cost_graph(m, s, z, W):
    D = m.shape[0]
    I = ca.DM.eye(D)
    SW = ca.mtimes(s, W)
    dm = m - z
    # W (I + SW)^-1 = ((I + SW)^T \ W^T)^T
    iSpW = ca.solve((I + SW).T, W.T).T
    expected_r = ca.exp(-ca.bilin(iSpW, dm, dm) / 2) / ca.sqrt(ca.det(I + SW))
    i2SpW = ca.solve((I + 2 * SW).T, W.T).T
    r2 = ca.exp(-ca.bilin(i2SpW, dm, dm)) / ca.sqrt(ca.det(I + 2 * SW))
    var = r2 - expected_r**2
    var = ca.if_else(var < 1e-12, 0, var)  # as lossSat does, for numerical reasons
    return 1 - expected_r, var


def saturating_cost_moments(m, s, target, W):
    """Mean and variance of the cost ``1 - exp(-(x-z)^T W (x-z)/2)``, ``x ~ N(m, s)``.

    PILCO's ``lossSat``: the expected reward of paper eq. (10) is ``1 - L``.

    Parameters
    ----------
    m : (D,) mean, s : (D, D) covariance, target : (D,) the target ``z``, W : (D, D)

    Returns
    -------
    L : expected cost in [0, 1]; S : its variance (clamped to 0 below 1e-12, as lossSat)
    """
    kind = _symbolic_type(m, s, target, W)
    D = int(np.prod(m.shape)) if hasattr(m, "shape") else len(m)
    L, S = _saturating_cost_graph(
        _arg("m", m, (D, 1)), _arg("s", s, (D, D)), _arg("target", target, (D, 1)),
        _arg("W", W, (D, D)),
    )
    return _out_scalar(kind is None, L, S)
