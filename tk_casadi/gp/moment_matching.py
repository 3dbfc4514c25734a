"""Exact moment matching of a Gaussian input through E independent SE-ARD GPs.

For ``x ~ N(m, s)`` and GPs with posterior weights ``beta`` (and inverse kernel matrices
``iK`` for the model-uncertainty term), :func:`gp_moments_graph` builds the predictive
mean ``M``, covariance ``S`` and ``V = inv(s) cov[x, f(x)]`` as a CasADi graph, in the
layout of MATLAB PILCO's ``gp0`` (with model uncertainty) and ``gp2`` (the mean function
only). The data-only quantities are arguments, so fitted models enter as constants and
the RBF policy (whose pseudo-data are decision variables) enters as symbols.

With ``nu_i = x_i - m``, ``Lambda_a = diag(l_a^2)``:

* ``q_ai = alpha_a^2 |s Lambda_a^-1 + I|^-1/2 exp(-1/2 nu_i^T (s + Lambda_a)^-1 nu_i)``,
  ``M_a = beta_a^T q_a``;
* ``cov[x, f_a] = s (s + Lambda_a)^-1 sum_i beta_ai q_ai nu_i`` (``V`` is computed without
  inverting ``s``, so it stays defined when ``s`` is singular);
* with ``R = s (Lambda_a^-1 + Lambda_b^-1) + I`` and
  ``z_ij = Lambda_a^-1 nu_i + Lambda_b^-1 nu_j``:
  ``Q_ij = k_a(x_i, m) k_b(x_j, m) |R|^-1/2 exp(1/2 z_ij^T R^-1 s z_ij)`` and
  ``S_ab = beta_a^T Q beta_b - M_a M_b + delta_ab (alpha_a^2 - tr(iK_a Q))``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from tk_casadi.gp.kernel import log_se_ard_scaled
from tk_casadi.symbolic import flush_tiny, is_symbolic

__all__ = ["GP2_JITTER", "gp_moments_graph", "pair_weights"]

#: Diagonal jitter PILCO's ``gp2`` adds to the predictive covariance of the mean function.
GP2_JITTER = 1e-6


def pair_weights(beta: np.ndarray, iK: np.ndarray | None, model_uncertainty: bool) -> dict:
    """Data-only weights ``W_ab = beta_a beta_b^T - delta_ab iK_a`` for ``b <= a``.

    With them, ``S_ab = |R|^-1/2 sum_ij W_ab,ij Q_ab,ij`` (before centring), which is what
    the compiled pair-sum routine of :mod:`tk_casadi.native.pairsum` evaluates.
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
                     pair_sum=None, weights: dict | None = None):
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
    pair_sum : callable ``(A, B, u, w, W) -> sum_ij W_ij exp(u_i + w_j + (A B^T)_ij)``,
        optional; e.g. the compiled :func:`tk_casadi.native.pairsum.pair_sum`. When given,
        ``weights`` (from :func:`pair_weights`) must be too, and the O(n^2) part of ``S``
        goes through it instead of n x n MX operations. The result is the same to rounding.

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
        # flush_tiny: CasADi's QR (MX solve and det) fails on tiny sub-diagonal entries
        B = flush_tiny(ca.mtimes(ca.mtimes(iL, s), iL) + eye)
        t = ca.transpose(ca.solve(B, scaled.T))  # scaled B^-1 (B symmetric)
        lb = ca.exp(-0.5 * ca.sum2(scaled * t)) * beta[:, a]
        c = sf2 / ca.sqrt(ca.det(B))
        M_list.append(c * ca.sum1(lb))
        V_list.append(c * ca.mtimes(iL, ca.mtimes(t.T, lb)))
        k_list.append(log_se_ard_scaled(scaled, log_hyp[D, a]))  # log k_a(x_i, m)
        iell2.append(ca.exp(-2 * log_hyp[:D, a]))
    M = ca.vertcat(*M_list)
    V = ca.horzcat(*V_list)

    S = [[None] * E for _ in range(E)]
    for a in range(E):
        ia = ca.mtimes(inp, ca.diag(iell2[a]))
        for b in range(a + 1):
            ib = ca.mtimes(inp, ca.diag(iell2[b]))
            R = flush_tiny(ca.mtimes(s, ca.diag(iell2[a] + iell2[b])) + eye)
            tR = 1.0 / ca.sqrt(ca.det(R))
            Qm = ca.solve(R, s) / 2
            aQ = ca.mtimes(ia, Qm)
            u = k_list[a] + ca.sum2(aQ * ia)
            w = k_list[b] + ca.sum2(ca.mtimes(ib, Qm) * ib)
            if pair_sum is not None:
                # log Q = u 1^T + 1 w^T + 2 ia Qm ib^T, reduced against W_ab in one pass
                Wab = weights[a, b]
                Wab = Wab if is_symbolic(Wab) else ca.DM(Wab)
                sab = tR * pair_sum(2 * aQ, ib, u, w, Wab)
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
