"""Covariances with entries whose squares underflow (:func:`tk_casadi.symbolic.flush_tiny`).

CasADi 3.8.2's default MX ``solve`` and ``det`` return NaN/inf for
``[[1, 1e-160], [1e-160, 1]]``. Such entries come from the sine of an angle with a large
variance (``exp(-var/2)``); quadcopter rollouts became NaN that way (value and gradient).
The moment-matching graphs set entries below 1e-20 of the ``I + PSD`` matrices they
factorise to zero first; these tests fail (NaN) without that. Values are compared within
:data:`~tests.reference.rounding.MULTIPLE` times the rounding floor of the clean case
(its inputs moved by an ulp; :mod:`tests.reference.rounding`).
"""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from tests.reference.rounding import assert_agree, assert_all_within_floor, floor_of
from tk_casadi.gp import SparseGPModel
from tk_casadi.moments import fitc_moments, gp_moments, saturating_cost_moments
from tk_casadi.symbolic import TINY, flush_tiny

S_TINY = np.array([[1.0, 1e-160], [1e-160, 1.0]])


def test_flush_tiny_zeroes_only_entries_below_the_threshold():
    x = ca.DM([[1e-160, -1e-21, 2.0], [TINY, -TINY / 2, 0.0]])
    y = np.array(flush_tiny(x))
    assert np.array_equal(y, [[0.0, 0.0, 2.0], [TINY, 0.0, 0.0]])
    sx = ca.SX.sym("x", 2)
    f = ca.Function("f", [sx], [flush_tiny(sx), ca.jacobian(flush_tiny(sx), sx)])
    val, jac = f([1e-30, 3.0])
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
    m, s = ca.MX.sym("m", 2), ca.MX.sym("s", 2, 2)

    def outputs(X, Y, H, s_num):
        if which == "cost":
            out = saturating_cost_moments(m, s, np.ones(2), np.eye(2))
        elif which == "gp1":
            out = fitc_moments(X, Y, H, X[:6], m, s)
        else:
            out = gp_moments(X, Y, H, m, s, model_uncertainty=which == "gp0")
        return [np.array(v) for v in ca.Function("f", [m, s], list(out))(np.zeros(2), s_num)]

    X, Y, H = _data()
    got = outputs(X, Y, H, S_TINY)
    assert all(np.all(np.isfinite(g)) for g in got)
    assert_all_within_floor(got, outputs(X, Y, H, np.eye(2)),
                            floor_of(outputs, X, Y, H, np.eye(2)), what=which)


def test_sparse_model_moments_function_with_tiny_entries():
    X, Y, H = _data()
    model = SparseGPModel.from_data(X, Y, H, X[:5])
    M, S, V = model.moments_function()(np.zeros(2), S_TINY)
    assert np.all(np.isfinite(np.array(S))) and np.all(np.isfinite(np.array(V)))


def test_reward_and_its_gradient_stay_finite_in_the_recorded_quadcopter_step():
    """The augmented state distribution of the quadcopter rollout step whose reward
    gradient was NaN: entries of ~5e-82 between the yaw sin/cos and the position; none is
    in the underflow band itself, but products of them are during CasADi's QR (MX ``det``
    of ``I + s W`` returned inf against NumPy's 11.59)."""
    data = np.loadtxt(Path(__file__).with_name("data") / "quadcopter_tiny_entries.txt")
    m_num, s_num = data[0], data[1:]
    D = m_num.size
    W = np.zeros((D, D))
    W[:3, :3] = np.eye(3) / 0.25**2  # the aircraft reward: position, width 0.25 m
    target = np.zeros(D)
    target[:3] = [-1.0, -1.0, 1.5]
    m, s = ca.MX.sym("m", D), ca.MX.sym("s", D, D)
    L, _ = saturating_cost_moments(m, s, target, W)
    f = ca.Function("f", [m, s], [L, ca.gradient(L, ca.vertcat(m, ca.vec(s)))])
    clean = np.where(np.abs(s_num) < 1e-20, 0.0, s_num)

    def outputs(m, s):
        return [np.array(v) for v in f(m, s)]

    got = outputs(m_num, s_num)
    assert all(np.all(np.isfinite(a)) for a in got)
    assert_all_within_floor(got, outputs(m_num, clean), floor_of(outputs, m_num, clean),
                            what="value, gradient")

    # the closed form in NumPy, and the numeric entry point (evaluated through MX: DM's
    # det expands an 18 x 18 determinant by minors and would not finish)
    def closed_form(m, s):
        """``1 - r`` and its gradient in ``m``, ``r W (I + s W)^-1 (m - z)``: r is ~2e-10
        here, below the rounding of ``1 - r``, so the gradient carries the check of r."""
        A = np.eye(D) + s @ W
        dm = m - target
        r = np.exp(-0.5 * dm @ W @ np.linalg.solve(A, dm)) / np.sqrt(np.linalg.det(A))
        return 1.0 - r, r * np.linalg.solve(A.T, W.T).T @ dm

    def library(m, s):
        L, grad = f(m, s)
        return float(L), np.array(grad).ravel()[:D]

    assert_agree(library, closed_form, m_num, s_num, what="MX value, gradient in m")
    closed_form_value = lambda m, s: closed_form(m, s)[0]  # noqa: E731
    assert_agree(lambda m, s: saturating_cost_moments(m, s, target, W)[0], closed_form_value,
                 m_num, s_num, what="numeric")


def test_numeric_gp_and_fitc_moments_at_the_helicopter_input_size():
    """D = 19 numeric calls finish quickly (DM det would take hours) and agree with MX."""
    rng = np.random.default_rng(3)
    X = rng.normal(size=(30, 19))
    Y = np.sin(X[:, :2])
    H = np.vstack([np.full((19, 2), 1.5), np.zeros((1, 2)), np.full((1, 2), -2.0)])
    m_num, s_num = np.zeros(19), 0.05 * np.eye(19)
    m, s = ca.MX.sym("m", 19), ca.MX.sym("s", 19, 19)
    for fn in (lambda X, Y, H, a, b: gp_moments(X, Y, H, a, b),
               lambda X, Y, H, a, b: fitc_moments(X, Y, H, X[:10], a, b)):
        got = fn(X, Y, H, m_num, s_num)
        ref = ca.Function("ref", [m, s], list(fn(X, Y, H, m, s)))(m_num, s_num)
        ref = [np.array(r).reshape(g.shape) for g, r in zip(got, ref, strict=True)]
        assert_all_within_floor(list(got), ref, floor_of(fn, X, Y, H, m_num, s_num),
                                what="numeric vs MX")
