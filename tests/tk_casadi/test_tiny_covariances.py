"""Covariances with entries whose squares underflow (:func:`tk_casadi.symbolic.flush_tiny`).

CasADi 3.8.2's default MX ``solve`` and ``det`` return NaN/inf for
``[[1, 1e-160], [1e-160, 1]]``. Such entries come from the sine of an angle with a large
variance (``exp(-var/2)``); a quadcopter rollout became NaN at its 16th step that way. The
moment-matching graphs set entries below 1e-150 to zero first; these tests fail (NaN)
without that.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from tk_casadi.gp import SparseGPModel
from tk_casadi.moments import fitc_moments, gp_moments, saturating_cost_moments
from tk_casadi.symbolic import TINY, flush_tiny

S_TINY = np.array([[1.0, 1e-160], [1e-160, 1.0]])


def test_flush_tiny_zeroes_only_entries_below_the_threshold():
    x = ca.DM([[1e-160, -1e-151, 2.0], [TINY, -TINY / 2, 0.0]])
    y = np.array(flush_tiny(x))
    assert np.array_equal(y, [[0.0, 0.0, 2.0], [TINY, 0.0, 0.0]])
    sx = ca.SX.sym("x", 2)
    f = ca.Function("f", [sx], [flush_tiny(sx), ca.jacobian(flush_tiny(sx), sx)])
    val, jac = f([1e-200, 3.0])
    assert np.array_equal(np.array(val).ravel(), [0.0, 3.0])
    assert np.array_equal(np.array(jac), [[0.0, 0.0], [0.0, 1.0]])


def _data():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(12, 2))
    Y = np.hstack([np.sin(X[:, :1]), np.cos(X[:, 1:])])
    H = np.array([[0.0, 0.3], [0.0, -0.2], [0.0, 0.1], [-2.0, -2.0]])
    return X, Y, H


@pytest.mark.parametrize("which", ["gp0", "gp2", "gp1", "cost"])
def test_mx_moments_stay_finite_with_tiny_covariance_entries(which):
    X, Y, H = _data()
    m, s = ca.MX.sym("m", 2), ca.MX.sym("s", 2, 2)
    if which == "cost":
        out = saturating_cost_moments(m, s, np.ones(2), np.eye(2))
    elif which == "gp1":
        out = fitc_moments(X, Y, H, X[:6], m, s)
    else:
        out = gp_moments(X, Y, H, m, s, model_uncertainty=which == "gp0")
    f = ca.Function("f", [m, s], list(out))
    got = [np.array(v) for v in f(np.zeros(2), S_TINY)]
    want = [np.array(v) for v in f(np.zeros(2), np.eye(2))]
    for g, w in zip(got, want, strict=True):
        assert np.all(np.isfinite(g))
        assert np.allclose(g, w, rtol=1e-12, atol=1e-15)


def test_sparse_model_moments_function_with_tiny_entries():
    X, Y, H = _data()
    model = SparseGPModel.from_data(X, Y, H, X[:5])
    M, S, V = model.moments_function()(np.zeros(2), S_TINY)
    assert np.all(np.isfinite(np.array(S))) and np.all(np.isfinite(np.array(V)))
