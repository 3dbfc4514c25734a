"""Tests of per-row noise variances (heteroscedastic rows) in the full and the FITC GP, and
of the weighted prototype rows that use them.

References are independent: the LML against SciPy's multivariate normal density of the
dense covariance, the posterior against a dense NumPy solve, the FITC model with every
training input as an inducing input against the full GP, gradients against central
differences, moment matching against Monte-Carlo sampling of the input. Closed-form pairs
agree within the measured rounding floor (:mod:`tests.reference.rounding`).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.stats

from tests.reference.rounding import assert_agree
from tk_casadi.errors import DataError
from tk_casadi.gp import (
    GPModel,
    SparseGPModel,
    fit_gp,
    fit_sparse_gp,
    lml_and_gradient,
    lml_hessian,
)
from tk_casadi.gp.fitc import fitc_lml_and_gradient
from tk_casadi.gp.kernel import se_ard
from tk_casadi.learner import TrainingData


def _data(n=25, seed=0):
    """Inputs (n, 2), one target column, per-row noise variances and log-hyper-parameters."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 2))
    y = np.sin(X[:, 0]) + 0.5 * X[:, 1] + 0.05 * rng.normal(size=n)
    r = rng.uniform(0.0, 0.4, size=n)
    h = np.array([0.2, -0.1, 0.0, -2.5])
    return X, y, r, h


def _dense_cov(X, h, r):
    D = X.shape[1]
    return se_ard(X, X, h) + np.diag(np.exp(2.0 * h[D + 1]) + r)


# ------------------------------------------------------------------- full GP
def test_lml_with_row_noise_is_the_gaussian_density_of_the_dense_covariance():
    X, y, r, h = _data()
    assert_agree(lambda X, y, h, r: lml_and_gradient(X, y, h, r)[0],
                 lambda X, y, h, r: scipy.stats.multivariate_normal(
                     np.zeros(len(y)), _dense_cov(X, h, r)).logpdf(y),
                 X, y, h, r, what="LML with row noise")


def test_lml_gradient_and_hessian_with_row_noise_match_central_differences():
    X, y, r, h = _data()
    lml, grad = lml_and_gradient(X, y, h, r)
    eps = 1e-6
    steps = np.eye(h.size) * eps
    fd = np.array([(lml_and_gradient(X, y, h + e, r)[0] - lml_and_gradient(X, y, h - e, r)[0])
                   / (2 * eps) for e in steps])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6)
    H = lml_hessian(X, y, h, r)
    fdH = np.column_stack([(lml_and_gradient(X, y, h + e, r)[1]
                            - lml_and_gradient(X, y, h - e, r)[1]) / (2 * eps) for e in steps])
    np.testing.assert_allclose(H, fdH, rtol=1e-6, atol=1e-6 * np.abs(fdH).max())
    # the row noise matters: without it the value and the noise gradient differ
    lml0, grad0 = lml_and_gradient(X, y, h)
    assert abs(lml - lml0) > 1.0 and abs(grad[-1] - grad0[-1]) > 1.0


def test_zero_row_noise_is_the_ordinary_gp_exactly():
    X, y, _, h = _data()
    a = lml_and_gradient(X, y, h)
    b = lml_and_gradient(X, y, h, np.zeros(len(y)))
    assert a[0] == b[0] and np.array_equal(a[1], b[1])
    m0 = GPModel.from_data(X, y[:, None], h[:, None])
    m1 = GPModel.from_data(X, y[:, None], h[:, None], row_noise=np.zeros((len(y), 1)))
    assert np.array_equal(m0.posterior.beta, m1.posterior.beta)
    assert np.array_equal(m0.posterior.iK, m1.posterior.iK)


def test_posterior_and_prediction_with_row_noise_match_a_dense_solve():
    X, y, r, h = _data()
    model = GPModel.from_data(X, y[:, None], h[:, None], row_noise=r[:, None])
    xs = np.random.default_rng(3).normal(size=(6, 2))

    def reference(X, y, h, r, xs):
        K = _dense_cov(X, h, r)
        ks = se_ard(xs, X, h)
        return ks @ np.linalg.solve(K, y), np.exp(2 * h[2]) - np.einsum(
            "ij,ji->i", ks, np.linalg.solve(K, ks.T))

    def library(X, y, h, r, xs):
        mean, var = GPModel.from_data(X, y[:, None], h[:, None], row_noise=r[:, None]).predict(xs)
        return mean[:, 0], var[:, 0]

    assert_agree(library, reference, X, y, h, r, xs, what="prediction with row noise")
    assert model.row_noise.shape == (len(y), 1) and not model.row_noise.flags.writeable
    # the model's LML is the dense density too (through its Cholesky factors)
    want = scipy.stats.multivariate_normal(np.zeros(len(y)), _dense_cov(X, h, r)).logpdf(y)
    np.testing.assert_allclose(model.log_marginal_likelihood(total=True), want, rtol=1e-12)


def test_a_row_with_huge_noise_is_ignored_by_the_posterior():
    X, y, _, h = _data()
    r = np.zeros(len(y))
    r[0] = 1e12
    y_bad = y.copy()
    y_bad[0] += 100.0  # a far-off row that should not matter
    with_row = GPModel.from_data(X, y_bad[:, None], h[:, None], row_noise=r[:, None])
    without = GPModel.from_data(X[1:], y[1:, None], h[:, None])
    xs = np.random.default_rng(4).normal(size=(5, 2))
    for a, b in zip(with_row.predict(xs), without.predict(xs), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-8)


def test_fit_gp_with_row_noise_fits_the_heteroscedastic_likelihood():
    X, y, r, _ = _data(n=40)
    model = fit_gp(X, y[:, None], row_noise=r[:, None])
    assert model.fit_report.success == (True,)
    np.testing.assert_array_equal(model.row_noise[:, 0], r)
    h = model.log_hyp[:, 0]
    # a stationary point of the heteroscedastic LML (the penalty is flat there) ...
    _, grad = lml_and_gradient(X, y, h, r)
    assert np.abs(grad).max() < 1e-2 * len(y)
    # ... and not of the homoscedastic one
    fit0 = fit_gp(X, y[:, None])
    assert not np.allclose(fit0.log_hyp, model.log_hyp, atol=1e-3)


def test_fit_gp_with_a_subset_uses_the_subset_rows_noise():
    from tk_casadi.gp import GPFitOptions

    X, y, r, _ = _data(n=40)
    model = fit_gp(X, y[:, None], GPFitOptions(max_points=20), row_noise=r[:, None])
    assert model.fit_report.n_fit_points == 20
    np.testing.assert_array_equal(model.row_noise[:, 0], r)


@pytest.mark.parametrize("bad, match", [
    (np.full((25, 1), -0.1), ">= 0"),
    (np.full((25, 1), np.nan), "non-finite"),
    (np.zeros((24, 1)), "shape"),
    (np.zeros((25, 2)), "shape"),
])
def test_bad_row_noise_is_a_data_error(bad, match):
    X, y, _, h = _data()
    with pytest.raises(DataError, match=match):
        GPModel.from_data(X, y[:, None], h[:, None], row_noise=bad)
    with pytest.raises(DataError, match=match):
        fit_gp(X, y[:, None], row_noise=bad)
    with pytest.raises(DataError, match=match):
        SparseGPModel.from_data(X, y[:, None], h[:, None], X[:5], row_noise=bad)
    if bad.shape[0] == 25 and bad.shape[1] == 1:
        with pytest.raises(DataError, match=match):
            lml_and_gradient(X, y, h, bad[:, 0])


def test_moment_matching_with_row_noise_matches_monte_carlo():
    X, y, r, h = _data(n=30)
    model = GPModel.from_data(X, y[:, None], h[:, None], row_noise=r[:, None])
    m = np.array([0.3, -0.2])
    s = np.array([[0.2, 0.05], [0.05, 0.1]])
    M, S, V = model.moments(m, s)
    rng = np.random.default_rng(5)
    xs = rng.multivariate_normal(m, s, size=200_000)
    mean, var = model.predict(xs)
    mc_M = mean.mean(0)
    mc_S = mean.var(0) + var.mean(0)  # law of total variance (latent, no noise)
    se_M = mean.std(0) / np.sqrt(len(xs))
    assert abs(M[0] - mc_M[0]) < 5 * se_M[0]
    np.testing.assert_allclose(S[0, 0], mc_S[0], rtol=2e-2)
    # and the moments differ from the model without the row noise
    M0, S0, _ = GPModel.from_data(X, y[:, None], h[:, None]).moments(m, s)
    assert abs(M0[0] - M[0]) > 10 * se_M[0] or abs(S0[0, 0] - S[0, 0]) > 0.05 * S[0, 0]


# ------------------------------------------------------------------- FITC
def test_fitc_lml_with_row_noise_is_the_density_of_its_covariance():
    X, y, r, h = _data()
    Z = X[::3]

    def reference(X, y, h, r, Z):
        Kmm = se_ard(Z, Z, h) + 1e-6 * np.eye(len(Z))
        Kmn = se_ard(Z, X, h)
        Q = Kmn.T @ np.linalg.solve(Kmm, Kmn)
        C = Q + np.diag(np.exp(2 * h[2]) - np.diag(Q) + np.exp(2 * h[3]) + r)
        return scipy.stats.multivariate_normal(np.zeros(len(y)), C).logpdf(y)

    assert_agree(lambda X, y, h, r, Z: fitc_lml_and_gradient(X, y, h, Z, row_noise=r)[0],
                 reference, X, y, h, r, Z, what="FITC LML with row noise")
    _, grad, grad_Z = fitc_lml_and_gradient(X, y, h, Z, row_noise=r)
    eps = 1e-6
    fd = np.array([(fitc_lml_and_gradient(X, y, h + e, Z, gradient=False, row_noise=r)[0]
                    - fitc_lml_and_gradient(X, y, h - e, Z, gradient=False, row_noise=r)[0])
                   / (2 * eps) for e in np.eye(h.size) * eps])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-5)
    E = np.zeros_like(Z)
    E[2, 1] = eps
    fdz = (fitc_lml_and_gradient(X, y, h, Z + E, gradient=False, row_noise=r)[0]
           - fitc_lml_and_gradient(X, y, h, Z - E, gradient=False, row_noise=r)[0]) / (2 * eps)
    np.testing.assert_allclose(grad_Z[2, 1], fdz, rtol=1e-5, atol=1e-5)


def test_fitc_with_every_input_inducing_is_the_full_gp_with_row_noise():
    X, y, r, h = _data()
    full = GPModel.from_data(X, y[:, None], h[:, None], row_noise=r[:, None])
    sparse = SparseGPModel.from_data(X, y[:, None], h[:, None], X, ridge=1e-10,
                                     row_noise=r[:, None])
    xs = np.random.default_rng(6).normal(size=(5, 2))
    for a, b in zip(sparse.predict(xs), full.predict(xs), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(sparse.log_marginal_likelihood(), full.log_marginal_likelihood(),
                               rtol=1e-7)


def test_fit_sparse_gp_keeps_and_uses_the_row_noise():
    from tk_casadi.gp import SparseGPFitOptions

    X, y, r, _ = _data(n=60)
    R = np.column_stack([r, 2 * r])
    Y = np.column_stack([y, np.cos(X[:, 1])])
    model = fit_sparse_gp(X, Y, 12, SparseGPFitOptions(max_iter=30), row_noise=R)
    np.testing.assert_array_equal(model.row_noise, R)
    again = SparseGPModel.from_data(X, Y, model.log_hyp, model.inducing, row_noise=R)
    np.testing.assert_array_equal(again.posterior.beta, model.posterior.beta)
    plain = SparseGPModel.from_data(X, Y, model.log_hyp, model.inducing)
    assert not np.allclose(plain.posterior.beta, model.posterior.beta)


# ------------------------------------------------------------------- prototypes and rows
@pytest.fixture(scope="module")
def task_pair():
    rng = np.random.default_rng(11)
    XS = rng.uniform(-3, 3, size=(80, 1))
    XT = rng.uniform(-0.5, 0.5, size=(15, 1))  # target data only near the origin
    YS = np.sin(XS)
    YT = np.sin(XT) + 0.5 * np.sin(6 * XT)  # the source plus a wiggle f_tau must learn
    return XS, YS, XT, YT


def test_prototype_variances_are_the_two_models_latent_variances(task_pair):
    from tk_casadi.transfer import generate_prototypes

    XS, YS, XT, YT = task_pair
    p = generate_prototypes(XS, YS, XT, YT, 40, filter="naive", reading="residual")
    want = p.f_source.predict(p.inputs)[1] + p.f_tau.predict(p.inputs)[1]
    np.testing.assert_allclose(p.variances, np.maximum(want, 0.0), rtol=1e-12, atol=1e-15)
    # far from the target data f_tau knows nothing: the variance is its prior's there
    far = generate_prototypes(XS, YS, XT, YT, None, filter="all", reading="residual")
    d = np.abs(far.inputs[:, 0])
    alpha2 = float(np.exp(2 * far.f_tau.log_hyp[-2, 0]))
    assert far.variances[d < 0.3].max() < 1e-3 * alpha2
    np.testing.assert_allclose(far.variances[d > 2.8], alpha2, rtol=1e-3)


def test_weighted_prototype_rows_carry_their_variances_and_real_rows_zero(task_pair):
    from tk_casadi.transfer.algorithms import ALGORITHMS, PrototypeSet

    XS, YS, XT, YT = task_pair
    rng = np.random.default_rng(0)
    plain = PrototypeSet(XS, YS, "naive", "residual", rng)(XT, YT, 1)
    weighted = PrototypeSet(XS, YS, "naive", "residual", np.random.default_rng(0),
                            weighted=True)(XT, YT, 1)
    assert plain.row_noise is None
    assert isinstance(weighted, TrainingData)
    np.testing.assert_array_equal(weighted.inputs, plain.inputs)
    np.testing.assert_array_equal(weighted.targets, plain.targets)
    n = len(XT)
    assert weighted.row_noise.shape == (len(weighted.inputs), 1)
    assert np.all(weighted.row_noise[:n] == 0.0) and np.all(weighted.row_noise[n:] > 0.0)
    assert ALGORITHMS["tk_simple_weighted"].weighted and ALGORITHMS["tk_laza_weighted"].weighted
    assert not ALGORITHMS["tk_simple_residual"].weighted


def test_weighted_rows_make_the_target_model_follow_the_real_data(task_pair):
    """Near the target data the heteroscedastic fit trusts the real rows: its error there
    is at most that of the unweighted fit, and its variance far away is larger (the
    prototypes there count for less than real rows would)."""
    from tk_casadi.transfer.algorithms import PrototypeSet

    XS, YS, XT, YT = task_pair
    sets = {w: PrototypeSet(XS, YS, "naive", "residual", np.random.default_rng(0),
                            weighted=w)(XT, YT, 1) for w in (False, True)}
    models = {w: fit_gp(d.inputs, d.targets, row_noise=d.row_noise) for w, d in sets.items()}
    near = np.linspace(-0.4, 0.4, 9)[:, None]
    truth = np.sin(near) + 0.5 * np.sin(6 * near)
    err = {w: np.abs(m.predict(near)[0] - truth).max() for w, m in models.items()}
    assert err[True] <= err[False] + 1e-3
    far = np.array([[2.9], [-2.9]])
    assert np.all(models[True].predict(far)[1] > models[False].predict(far)[1])


def test_the_learner_fits_with_the_rows_noise_on_both_gp_paths():
    import models
    from tk_casadi.learner import Learner, LearnerOptions

    plant = models.load("cartpole_symbolic")
    learner = Learner(plant, LearnerOptions(episodes=1, max_full_points=30, n_inducing=10))
    rng = np.random.default_rng(1)
    n_in = len(learner.spec.model_inputs) + plant.action_dim
    for n in (20, 40):  # the full GP, then FITC (above max_full_points)
        X = rng.normal(size=(n, n_in))
        Y = rng.normal(size=(n, plant.state_dim)) * 0.1
        R = np.zeros_like(Y)
        R[n // 2:] = 0.5
        model = learner._fit(TrainingData(X, Y, n_prototypes=n - n // 2, row_noise=R),
                             None, None)
        np.testing.assert_array_equal(model.row_noise, R)
        assert isinstance(model, SparseGPModel) == (n > 30)
