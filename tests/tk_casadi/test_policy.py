"""Tests of :mod:`tk_casadi.policy`: parameter layout, actions, Gaussian moments, bounds.

* ``flatten``/``unflatten`` are inverse to each other (exactly: they only move numbers).
* ``action`` equals a NumPy evaluation of the formulas (RBF network with
  ``beta = (K + 0.01^2 I)^-1 y`` and unit signal variance, then
  ``u_offset + u_max (9 sin a + sin 3a) / 8``) to ``rtol = 1e-12`` (same arithmetic in a
  different order; the only conditioning is that of ``K + 1e-4 I``, kappa < 1e4 here).
* ``moments`` against Monte-Carlo of the deterministic policy under ``x ~ N(m, s)`` with
  2e5 samples, within 5 standard errors estimated from the samples, for the mean, the
  covariance and ``C = inv(s) cov[x, u]``. Exact cases: the linear policy (its unsquashed
  action is Gaussian, so gSat's closed form is exact) and the RBF network's unsquashed
  moments (PILCO gp2 is exact for a Gaussian input). The squashed RBF moments are an
  approximation (gSat treats the non-Gaussian ``a(x)`` as Gaussian; that error shrinks
  faster with the input variance than the MC error does): checked at an input std of 0.02,
  where it is below the MC error (the same check is off by 11 standard errors at std 0.05
  and by 42 at std 0.2).
* At zero input variance ``moments`` gives the deterministic action, gp2's jitter as the
  only variance, and ``C`` equal to the action's Jacobian (Stein's lemma at s = 0).
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from tests.tk_casadi.rollout_cases import action_np, assert_mc, cov_samples, unsquashed_action_np
from tk_casadi.moments import GP2_JITTER
from tk_casadi.policy import LinearPolicy, LinearPolicyParams, RBFPolicy, RBFPolicyParams

MC_SAMPLES = 200_000


# ----------------------------------------------------------------------------- cases
def make_policy(kind: str, seed: int, d: int = 3, F: int = 1, n_basis: int = 5,
                low=None, high=None):
    """A policy with bounds ``[low, high]`` (default ``[-1, 2]`` per action) and a random
    parameter vector whose actions span a good part of the range."""
    rng = np.random.default_rng(seed)
    low = -np.ones(F) if low is None else np.asarray(low, float)
    high = 2 * np.ones(F) if high is None else np.asarray(high, float)
    if kind == "rbf":
        policy = RBFPolicy.for_bounds(d, low, high, n_basis=n_basis)
        params = RBFPolicyParams(inputs=rng.normal(size=(n_basis, d)),
                                 targets=rng.normal(size=(n_basis, F)),
                                 log_lengthscales=rng.uniform(-0.3, 0.3, size=(d, F)))
    else:
        policy = LinearPolicy.for_bounds(d, low, high)
        params = LinearPolicyParams(W=rng.normal(size=(F, d)), b=rng.normal(size=F))
    return policy, policy.flatten(params)


def input_distribution(seed: int, d: int, std: float):
    """A correlated Gaussian input ``N(m, s)`` with marginal stds of about ``std``."""
    rng = np.random.default_rng(seed + 1000)
    A = rng.normal(size=(d, d))
    return 0.5 * rng.normal(size=d), std**2 * (A @ A.T / d + 0.3 * np.eye(d))


def numeric_moments(policy, theta, m, s):
    M, S, C = policy.moments(theta, ca.DM(m), ca.DM(s))
    return np.array(M).reshape(-1), np.array(S), np.array(C)


def assert_mc_moments(M, S, C, X, U, s):
    """``(M, S, C)`` against the MC mean, covariance and ``inv(s) cov[x, u]`` of (X, U)."""
    assert_mc(M, U, "mean")
    assert_mc(S, cov_samples(U), "covariance")
    Xc, Uc = X - X.mean(0), U - U.mean(0)
    assert_mc(C, np.linalg.solve(s, Xc.T).T[:, :, None] * Uc[:, None, :], "inv(s) cov[x, u]")


# ------------------------------------------------------------- flatten / unflatten
@pytest.mark.parametrize("kind", ["rbf", "linear"])
@pytest.mark.parametrize("F", [1, 2])
def test_flatten_unflatten_round_trip(kind, F):
    policy, theta = make_policy(kind, seed=F, F=F)
    params = policy.unflatten(theta)
    assert theta.shape == (policy.n_params,)
    np.testing.assert_array_equal(policy.flatten(params), theta)
    again = policy.unflatten(policy.flatten(params))
    for name in vars(params):
        np.testing.assert_array_equal(getattr(again, name), getattr(params, name))


def test_rbf_parameter_count_and_bounds():
    policy = RBFPolicy(4, [1.0, 2.0], n_basis=3)
    N, d, F = 3, 4, 2
    assert policy.n_params == N * d + N * F + d * F
    lb, ub = policy.bounds()
    # only the log length-scales (the last d F entries) are bounded
    assert np.all(np.isinf(lb[: N * d + N * F])) and np.all(np.isfinite(lb[N * d + N * F:]))
    assert np.all(lb < ub)


@pytest.mark.parametrize("kind", ["rbf", "linear"])
def test_flatten_rejects_wrong_shapes(kind):
    policy, theta = make_policy(kind, seed=0, F=2)
    params = policy.unflatten(theta)
    first = next(iter(vars(params)))
    bad = type(params)(**{**vars(params), first: getattr(params, first)[:1]})
    with pytest.raises(ValueError, match="shape|needs"):
        policy.flatten(bad)


# --------------------------------------------------------------------------- action
@pytest.mark.parametrize("kind", ["rbf", "linear"])
@pytest.mark.parametrize("F", [1, 2])
def test_action_matches_numpy(kind, F):
    policy, theta = make_policy(kind, seed=10 + F, F=F)
    X = np.random.default_rng(3).normal(size=(20, policy.input_dim))
    got = np.array([policy.action(theta, x) for x in X])
    np.testing.assert_allclose(got, action_np(policy, theta, X), rtol=1e-12, atol=1e-13)


@pytest.mark.parametrize("kind", ["rbf", "linear"])
def test_actions_stay_within_asymmetric_bounds(kind):
    low, high = np.array([0.0, -3.0]), np.array([1.0, 0.5])
    policy, theta = make_policy(kind, seed=4, F=2, low=low, high=high)
    np.testing.assert_allclose(policy.u_max, (high - low) / 2)
    np.testing.assert_allclose(policy.u_offset, (high + low) / 2)
    X = 3 * np.random.default_rng(5).normal(size=(200, policy.input_dim))
    U = np.array([policy.action(theta, x) for x in X])  # the library's action, not a helper
    np.testing.assert_allclose(U, action_np(policy, theta, X), rtol=1e-10, atol=1e-12)
    assert np.all(U >= low - 1e-12) and np.all(U <= high + 1e-12)
    # the bounds are really used: the actions reach into both ends of each range
    span = high - low
    assert np.all(U.min(0) < low + 0.25 * span) and np.all(U.max(0) > high - 0.25 * span)


@pytest.mark.parametrize(("b", "expected"), [(np.pi / 2, "high"), (-np.pi / 2, "low"),
                                             (0.0, "centre")])
def test_for_bounds_reaches_the_ends_of_the_range(b, expected):
    """The squashing peaks at ``a = ±pi/2`` with value ``±u_max``, so a constant linear
    policy with ``b = ±pi/2`` acts exactly at the bounds; ``b = 0`` at the centre."""
    low, high = np.array([0.0]), np.array([1.0])
    policy = LinearPolicy.for_bounds(2, low, high)
    theta = policy.flatten(LinearPolicyParams(W=np.zeros((1, 2)), b=np.array([b])))
    want = {"high": high, "low": low, "centre": (low + high) / 2}[expected]
    np.testing.assert_allclose(policy.action(theta, np.array([0.3, -2.0])), want, atol=1e-15)


# -------------------------------------------------------------------------- moments
@pytest.mark.parametrize(("kind", "std"), [("linear", 0.8), ("rbf", 0.02)])
@pytest.mark.parametrize("F", [1, 2])
def test_moments_match_monte_carlo(kind, std, F):
    policy, theta = make_policy(kind, seed=20 + F, F=F)
    m, s = input_distribution(F, policy.input_dim, std)
    rng = np.random.default_rng(30 + F)
    X = rng.multivariate_normal(m, s, size=MC_SAMPLES)
    U = action_np(policy, theta, X)
    if kind == "linear":  # make sure the squashing is far from linear here
        assert np.std(unsquashed_action_np(policy, theta, X)) > 1.0
    assert_mc_moments(*numeric_moments(policy, theta, m, s), X, U, s)


@pytest.mark.parametrize("F", [1, 2])
def test_rbf_unsquashed_moments_match_monte_carlo(F):
    """gp2 on the RBF network is exact for a Gaussian input: checked at a wide input."""
    policy, theta = make_policy("rbf", seed=40 + F, F=F)
    m, s = input_distribution(F, policy.input_dim, 0.6)
    X = np.random.default_rng(50 + F).multivariate_normal(m, s, size=MC_SAMPLES)
    A = unsquashed_action_np(policy, theta, X)
    Ma, Sa, Ca = policy._unsquashed_moments(theta, ca.DM(m), ca.DM(s))
    # gp2's jitter is ~1e-6, far below the MC error of the variance (~1e-4 here)
    assert_mc_moments(np.array(Ma).reshape(-1), np.array(Sa), np.array(Ca), X, A, s)


@pytest.mark.parametrize("kind", ["rbf", "linear"])
@pytest.mark.parametrize("F", [1, 2])
def test_zero_input_variance_gives_the_deterministic_action(kind, F):
    policy, theta = make_policy(kind, seed=60 + F, F=F)
    d = policy.input_dim
    m = np.random.default_rng(7).normal(size=d)
    M, S, C = numeric_moments(policy, theta, m, np.zeros((d, d)))
    # the only variance left is gp2's jitter v on the unsquashed action a (RBF only):
    # E[sin(k a)] = exp(-k^2 v / 2) sin(k a) gives the mean exactly, and the variance is
    # v times the squashing's squared slope u_max (9 cos a + 3 cos 3a) / 8, to O(v^2)
    v = GP2_JITTER if kind == "rbf" else 0.0
    a = unsquashed_action_np(policy, theta, m[None])[0]
    mean = policy.u_offset + policy.u_max * (9 * np.exp(-v / 2) * np.sin(a)
                                             + np.exp(-9 * v / 2) * np.sin(3 * a)) / 8
    np.testing.assert_allclose(M, mean, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(M, policy.action(theta, m), rtol=0, atol=10 * v + 1e-15)
    slope = policy.u_max * (9 * np.cos(a) + 3 * np.cos(3 * a)) / 8
    np.testing.assert_allclose(S, np.diag(v * slope**2), rtol=1e-4, atol=1e-12)
    # C = inv(s) cov[x, u] -> E[du/dx] = the Jacobian (d, F), by central differences
    h = 1e-6
    J = np.stack([(action_np(policy, theta, (m + h * e)[None])[0]
                   - action_np(policy, theta, (m - h * e)[None])[0]) / (2 * h)
                  for e in np.eye(d)])
    np.testing.assert_allclose(C, J, rtol=1e-5, atol=1e-8)  # O(v) from the jitter


def test_linear_moments_closed_form():
    """The unsquashed action ``W x + b`` of the linear policy is N(W m + b, W s W^T)."""
    policy, theta = make_policy("linear", seed=70, F=2)
    p = policy.unflatten(theta)
    m, s = input_distribution(3, policy.input_dim, 0.5)
    Ma, Sa, Ca = policy._unsquashed_moments(theta, ca.DM(m), ca.DM(s))
    np.testing.assert_allclose(np.array(Ma).reshape(-1), p.W @ m + p.b, rtol=1e-14)
    np.testing.assert_allclose(np.array(Sa), p.W @ s @ p.W.T, rtol=1e-14)
    np.testing.assert_allclose(np.array(Ca), p.W.T, rtol=1e-14)


def test_moments_accept_symbols():
    """The same graph with MX symbols (what the rollout does) gives the same numbers."""
    policy, theta = make_policy("rbf", seed=80, F=2)
    d = policy.input_dim
    m, s = input_distribution(0, d, 0.3)
    th, ms, ss = ca.MX.sym("theta", policy.n_params), ca.MX.sym("m", d), ca.MX.sym("s", d, d)
    fn = ca.Function("moments", [th, ms, ss], list(policy.moments(th, ms, ss)))
    for got, want in zip(fn(theta, m, s), numeric_moments(policy, theta, m, s), strict=True):
        np.testing.assert_allclose(np.array(got).reshape(np.shape(want)), want, rtol=1e-12,
                                   atol=1e-15)


# -------------------------------------------------------------------- bad arguments
@pytest.mark.parametrize("cls", [RBFPolicy, LinearPolicy])
@pytest.mark.parametrize("u_max", [0.0, -1.0, [1.0, 0.0], np.nan])
def test_nonpositive_u_max_is_rejected(cls, u_max):
    with pytest.raises(ValueError, match="u_max"):
        cls(3, u_max)


@pytest.mark.parametrize("cls", [RBFPolicy, LinearPolicy])
@pytest.mark.parametrize(("low", "high"), [([0.0], [0.0]), ([1.0], [0.0]),
                                           ([0.0, 0.0], [1.0, 0.0]), ([0.0], [1.0, 2.0])])
def test_empty_or_reversed_action_bounds_are_rejected(cls, low, high):
    with pytest.raises(ValueError, match="low < high"):
        cls.for_bounds(3, low, high)


@pytest.mark.parametrize("n_basis", [0, -2])
def test_nonpositive_n_basis_is_rejected(n_basis):
    with pytest.raises(ValueError, match="n_basis"):
        RBFPolicy(3, [1.0], n_basis=n_basis)


@pytest.mark.parametrize("cls", [RBFPolicy, LinearPolicy])
def test_nonpositive_input_dim_is_rejected(cls):
    with pytest.raises(ValueError, match="input_dim"):
        cls(0, [1.0])


def test_nonfinite_u_offset_is_rejected():
    with pytest.raises(ValueError, match="u_offset"):
        RBFPolicy(3, [1.0], u_offset=[np.inf])


@pytest.mark.parametrize("kind", ["rbf", "linear"])
@pytest.mark.parametrize("delta", [-1, 1])
@pytest.mark.parametrize("method", ["unflatten", "action", "moments"])
def test_wrong_theta_length_is_rejected(kind, delta, method):
    policy, theta = make_policy(kind, seed=90)
    d = policy.input_dim
    bad = np.zeros(policy.n_params + delta)
    call = {"unflatten": lambda: policy.unflatten(bad),
            "action": lambda: policy.action(bad, np.zeros(d)),
            "moments": lambda: policy.moments(bad, ca.DM.zeros(d, 1), ca.DM.eye(d))}[method]
    with pytest.raises(ValueError, match=f"{policy.n_params} parameters"):
        call()


@pytest.mark.parametrize("kind", ["rbf", "linear"])
def test_wrong_action_input_length_is_rejected(kind):
    policy, theta = make_policy(kind, seed=91)
    with pytest.raises(ValueError, match=f"{policy.input_dim} entries"):
        policy.action(theta, np.zeros(policy.input_dim + 1))


# ------------------------------------------------------------------ demonstrations
def test_unsquash_inverts_the_sine_squashing():
    from tk_casadi.policy import _unsquash

    a = np.linspace(-np.pi / 2, np.pi / 2, 301)
    v = (9 * np.sin(a) + np.sin(3 * a)) / 8
    np.testing.assert_allclose(_unsquash(v), a, atol=2e-3)   # flat ends: a moves, v barely
    np.testing.assert_allclose((9 * np.sin(_unsquash(v)) + np.sin(3 * _unsquash(v))) / 8, v,
                               atol=1e-6)


def test_linear_policy_recovers_actions_made_by_a_linear_policy():
    from tk_casadi.policy import fit_to_demonstrations

    rng = np.random.default_rng(0)
    pol = LinearPolicy.for_bounds(3, [0.0, -2.0], [1.0, 2.0])
    true = pol.flatten(LinearPolicyParams(W=0.4 * rng.standard_normal((2, 3)),
                                          b=np.array([0.1, -0.2])))
    Z = rng.standard_normal((80, 3))
    U = np.array([pol.action(true, z) for z in Z])
    fit = fit_to_demonstrations(pol, Z, U)
    assert fit.error < 1e-10 and fit.initial_error < 1e-10   # the least-squares start is exact
    held_out = rng.standard_normal((20, 3))
    for z in held_out:
        np.testing.assert_allclose(pol.action(fit.theta, z), pol.action(true, z), atol=1e-5)


def test_rbf_fit_lowers_the_error_and_reproduces_an_rbf_teacher():
    from tk_casadi.policy import fit_to_demonstrations

    rng = np.random.default_rng(1)
    pol = RBFPolicy.for_bounds(2, [-1.0], [1.0], n_basis=4)
    teacher = pol.initial_params(rng, np.zeros(2), np.eye(2))
    Z = rng.uniform(-2, 2, size=(120, 2))
    U = np.array([pol.action(teacher, z) for z in Z])
    fit = fit_to_demonstrations(pol, Z, U, rng=np.random.default_rng(2), starts=3,
                                max_iter=300)
    assert fit.error < fit.initial_error
    pred = np.array([pol.action(fit.theta, z) for z in Z])
    assert fit.error == pytest.approx(float(((pred - U) ** 2).sum(axis=1).mean()), rel=1e-6)
    assert fit.error < 0.05 * float((U ** 2).sum(axis=1).mean())


@pytest.mark.parametrize("Z, U, match", [
    (np.ones((5, 2)), np.zeros((5, 1)), "inputs must have shape"),
    (np.ones((5, 3)), np.zeros((4, 1)), "actions must have shape"),
    (np.ones((1, 3)), np.zeros((1, 1)), "at least two"),
    (np.full((5, 3), np.nan), np.zeros((5, 1)), "NaN"),
])
def test_fit_to_demonstrations_rejects_bad_data(Z, U, match):
    from tk_casadi.errors import DataError
    from tk_casadi.policy import fit_to_demonstrations

    with pytest.raises(DataError, match=match):
        fit_to_demonstrations(LinearPolicy(3, [1.0]), Z, U)
