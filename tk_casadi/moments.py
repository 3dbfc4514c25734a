"""Exact moment matching of Gaussian inputs through GPs, squashing, trig and the reward.

Every function here is written once with CasADi operations, so it returns NumPy arrays
when called with numbers and CasADi expressions (SX or MX, whichever was passed) when
any argument is symbolic. The array layouts and conventions are MATLAB PILCO's:

============================  =============================  ==========================
function                      PILCO equivalent                returns
============================  =============================  ==========================
:func:`gp_moments`            ``gp0`` (``model_uncertainty``) ``M`` (E), ``S`` (E, E),
                              / ``gp2`` (without)             ``V`` (D, E)
:func:`fitc_moments`          ``gp1`` (FITC sparse GP)        as :func:`gp_moments`
:func:`squash_moments`        ``gSat``                        ``M`` (F), ``S`` (F, F),
                                                              ``C`` (F, F)
:func:`trig_moments`          ``gTrig``                       ``M`` (2A), ``V`` (2A, 2A),
                                                              ``C`` (D, 2A)
:func:`saturating_cost_moments` ``lossSat``                   ``L``, ``S`` (scalars)
============================  =============================  ==========================

``V`` and ``C`` are "``inv(s)`` times the input-output covariance". They are computed
without inverting ``s`` (Stein's lemma), so they stay defined when ``s`` is singular.

Each entry point has a public ``*_graph`` twin (:func:`squash_moments_graph`,
:func:`trig_moments_graph`, :func:`saturating_cost_graph`, and
:func:`~tk_casadi.gp.moment_matching.gp_moments_graph`) that takes CasADi matrices and is
what the policy and the rollout embed.

Input checks: numeric covariances (``s``, ``v`` and the reward weight ``W``) must be
finite, symmetric to a relative 1e-8 and positive semi-definite
(:func:`tk_casadi.validation.check_covariance`), else :class:`~tk_casadi.errors.DataError`
names the argument. Symbolic arguments and the ``*_graph`` builders are not checked: a
graph cannot know the values its symbols will take.
"""

from __future__ import annotations

from collections.abc import Sequence

import casadi as ca
import numpy as np

from tk_casadi.errors import DataError
from tk_casadi.gp.fitc import FITC_RIDGE, sparse_posterior
from tk_casadi.gp.kernel import se_ard
from tk_casadi.gp.moment_matching import GP2_JITTER, gp_moments_graph, pair_weights
from tk_casadi.gp.posterior import check_training_data, posterior
from tk_casadi.symbolic import (
    as_covariance,
    as_matrix,
    col_plus_row,
    flush_tiny,
    is_symbolic,
    numeric_dm,
    numpy_outputs,
    numpy_scalars,
    symbolic_type,
)

__all__ = [
    "GP2_JITTER",
    "fitc_moments",
    "gp_moments",
    "gp_moments_graph",
    "pair_weights",
    "saturating_cost_graph",
    "saturating_cost_moments",
    "squash_moments",
    "squash_moments_graph",
    "trig_moments",
    "trig_moments_graph",
]


def _through_mx(build, *args):
    """``build(*args)`` evaluated as an MX Function when every argument is a DM.

    DM arithmetic computes ``det`` by expansion in minors (8 s at 9 x 9, growing
    factorially), while an MX graph evaluates it by a QR factorisation; so numeric calls
    build the graph on MX symbols of the arguments' shapes and evaluate it once. Symbolic
    arguments are passed straight through.
    """
    if any(is_symbolic(a) for a in args):
        return build(*args)
    syms = [ca.MX.sym(f"a{i}", *a.shape) for i, a in enumerate(args)]
    f = ca.Function("numeric_moments", syms, list(build(*syms)))
    return tuple(f(*args))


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
    kind = symbolic_type(inputs, targets, log_hyp, m, s)
    data_symbolic = any(is_symbolic(a) for a in (inputs, targets, log_hyp))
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
        Xc = as_matrix("inputs", inputs, (n, D))
        Yc = as_matrix("targets", targets, (n, E))
        Hc = as_matrix("log_hyp", log_hyp, (D + 2, E))
        beta_cols, iK = [], []
        for a in range(E):
            K = se_ard(Xc, Xc, Hc[:, a]) + ca.exp(2 * Hc[D + 1, a]) * ca.DM.eye(n)
            iKa = ca.inv(K)
            iK.append(iKa)
            beta_cols.append(ca.mtimes(iKa, Yc[:, a]))
        beta = ca.horzcat(*beta_cols)
    mc = as_matrix("m", m, (D, 1))
    sc = as_covariance("s", s, D)
    if data_symbolic:
        M, S, V = gp_moments_graph(Xc, beta, iK, Hc, mc, sc, model_uncertainty)
    else:
        M, S, V = _through_mx(
            lambda mm, ss: gp_moments_graph(Xc, beta, iK, Hc, mm, ss, model_uncertainty),
            mc, sc)
    return numpy_outputs(kind is None, M, S, V)


def fitc_moments(inputs, targets, log_hyp, inducing, m, s, ridge: float = FITC_RIDGE):
    """Predictive moments of E FITC sparse GPs at an uncertain input ``N(m, s)`` (PILCO ``gp1``).

    The inducing inputs are shared by all outputs; ``K_mm`` gets a ridge of 1e-6; the
    covariance holds the latent functions' uncertainty and no observation noise. The FITC
    weights and ``K_mm^-1 - Q^-1`` come from Cholesky factors
    (:func:`tk_casadi.gp.fitc.sparse_posterior`) and enter the moment matching of the full
    GP (:func:`~tk_casadi.gp.moment_matching.gp_moments_graph`) in place of the training
    inputs, ``beta`` and ``(K + sigma^2 I)^-1``.

    Parameters
    ----------
    inputs : (n, D) training inputs
    targets : (n, E) training targets
    log_hyp : (D+2, E) rows ``log l_1..l_D, log alpha, log sigma_noise``
    inducing : (M, D) inducing inputs, ``1 <= M <= n``
    m : (D,) input mean (numbers, or an SX/MX symbol)
    s : (D, D) input covariance (numbers, or an SX/MX symbol)
    ridge : float, added to the diagonal of ``K_mm`` (PILCO: 1e-6)

    Returns
    -------
    M : (E,), S : (E, E), V : (D, E) ``inv(s) cov[x, f(x)]``

    NumPy arrays for numeric ``m`` and ``s``; CasADi expressions of their type otherwise.
    The training data and inducing inputs must be numbers.

    Examples
    --------
    >>> import numpy as np
    >>> X = np.linspace(-1, 1, 9)[:, None]; Y = np.sin(X)
    >>> H = np.array([[0.0], [0.0], [-3.0]])
    >>> M, S, V = fitc_moments(X, Y, H, X[::2], np.zeros(1), np.zeros((1, 1)))
    >>> bool(abs(M[0]) < 1e-3 and S[0, 0] < 1e-2)
    True
    """
    if any(is_symbolic(a) for a in (inputs, targets, log_hyp, inducing)):
        raise TypeError("fitc_moments needs numeric training data and inducing inputs "
                        "(only m and s may be symbolic)")
    kind = symbolic_type(m, s)
    X, Y, H = check_training_data(inputs, targets, log_hyp)
    if H is None:
        raise DataError("log_hyp is required")
    post = sparse_posterior(X, Y, H, inducing, ridge)
    D, E = X.shape[1], Y.shape[1]
    iK = [ca.DM(post.iK[a]) for a in range(E)]
    mc = as_matrix("m", m, (D, 1))
    sc = as_covariance("s", s, D)
    Z = np.asarray(inducing, dtype=float)
    M, S, V = _through_mx(
        lambda mm, ss: gp_moments_graph(ca.DM(Z), ca.DM(post.beta), iK, ca.DM(H), mm, ss, True),
        mc, sc)
    return numpy_outputs(kind is None, M, S, V)


# ------------------------------------------------------------------ sin / squash / trig
def _sin_moments(ma, va, e):
    """Moments of ``e_i sin(x_i)`` for all i, ``x ~ N(ma, va)`` (PILCO ``gSin``, all indices).

    Returns M (d, 1), V (d, d), and C (d, d) = E[d y / d x] (diagonal).
    """
    vii = ca.diag(va)
    M = e * ca.exp(-vii / 2) * ca.sin(ma)
    lq = -col_plus_row(vii, vii) / 2
    q = ca.exp(lq)
    diff = col_plus_row(ma, -ma)
    summ = col_plus_row(ma, ma)
    V = (ca.exp(lq + va) - q) * ca.cos(diff) - (ca.exp(lq - va) - q) * ca.cos(summ)
    V = ca.mtimes(e, e.T) * V / 2
    C = ca.diag(e * ca.exp(-vii / 2) * ca.cos(ma))
    return M, V, C


def squash_moments_graph(m, v, u_max):
    """Graph of :func:`squash_moments`: ``m`` (F, 1), ``v`` (F, F), ``u_max`` (F, 1).

    Returns
    -------
    M (F, 1), S (F, F), C (F, F) = ``inv(v) cov[x, u]`` (CasADi matrices)
    """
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
    kind = symbolic_type(m, v, u_max)
    F = m.numel() if is_symbolic(m) else int(np.size(m))
    mc = as_matrix("m", m, (F, 1))
    vc = as_covariance("v", v, F)
    if is_symbolic(u_max):
        uc = u_max if u_max.numel() == F else ca.repmat(u_max, F, 1)
    else:
        uarr = np.broadcast_to(np.asarray(u_max, dtype=float).reshape(-1), (F,))
        uc = numeric_dm("u_max", uarr, (F, 1))
    M, S, C = squash_moments_graph(mc, vc, ca.reshape(uc, F, 1))
    return numpy_outputs(kind is None, M, S, C)


def trig_moments_graph(m, v, angle_indices: Sequence[int]):
    """Graph of :func:`trig_moments`: ``m`` (D, 1), ``v`` (D, D), the A angle indices.

    Returns
    -------
    M (2A, 1), V (2A, 2A), C (D, 2A) (CasADi matrices)
    """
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
    kind = symbolic_type(m, v)
    D = int(np.prod(m.shape)) if hasattr(m, "shape") else len(m)
    idx = [int(i) for i in angle_indices]
    if any(i < 0 or i >= D for i in idx):
        raise DataError(f"angle_indices {idx} out of range for a {D}-dimensional input")
    mc = as_matrix("m", m, (D, 1))
    vc = as_covariance("v", v, D)
    M, V, C = trig_moments_graph(mc, vc, idx)
    return numpy_outputs(kind is None, M, V, C)


# -------------------------------------------------------------------------- reward
def saturating_cost_graph(m, s, z, W):
    """Graph of :func:`saturating_cost_moments`: ``m`` (D, 1), ``s`` (D, D), ``z`` (D, 1),
    ``W`` (D, D); returns the expected cost and its variance (CasADi scalars)."""
    D = m.shape[0]
    I = ca.DM.eye(D)
    SW = ca.mtimes(s, W)
    A1 = flush_tiny(I + SW)  # see symbolic.flush_tiny: CasADi's QR and tiny entries
    A2 = flush_tiny(I + 2 * SW)
    dm = m - z
    # W (I + SW)^-1 = ((I + SW)^T \ W^T)^T
    iSpW = ca.solve(A1.T, W.T).T
    expected_r = ca.exp(-ca.bilin(iSpW, dm, dm) / 2) / ca.sqrt(ca.det(A1))
    i2SpW = ca.solve(A2.T, W.T).T
    r2 = ca.exp(-ca.bilin(i2SpW, dm, dm)) / ca.sqrt(ca.det(A2))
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
    kind = symbolic_type(m, s, target, W)
    D = int(np.prod(m.shape)) if hasattr(m, "shape") else len(m)
    L, S = _through_mx(
        saturating_cost_graph,
        as_matrix("m", m, (D, 1)), as_covariance("s", s, D),
        as_matrix("target", target, (D, 1)), as_covariance("W", W, D),
    )
    return numpy_scalars(kind is None, L, S)
