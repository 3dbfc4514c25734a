"""The FITC sparse GP: :mod:`tk_casadi.gp.fitc`, :class:`~tk_casadi.gp.SparseGPModel`,
:func:`~tk_casadi.gp.fit_sparse_gp` and :func:`tk_casadi.moments.fitc_moments`.

Checked against the dense n x n references of :mod:`tests.reference.fitc_reference`
(explicit ``C = Q_nn + Lambda``, inverses, determinants and entry-wise derivatives; the
code under test uses M x M Cholesky factors and Woodbury), finite differences, Monte-Carlo
sampling and, with the inducing inputs at the training inputs, the full GP.

Comparisons of two evaluations of the same formulas (against the dense references, the
NumPy rollout, one path of the library against another) allow
:data:`~tests.reference.rounding.MULTIPLE` times the rounding floor measured by
re-evaluating the reference with every input moved by an ulp
(:mod:`tests.reference.rounding`); the dense n x n references invert ill-conditioned
matrices, so their floors are far above machine precision. Comparisons of FITC with the
full GP at Z = X state the model difference the ridge makes, measured, plus that floor.
"""

from __future__ import annotations

import warnings

import casadi as ca
import numpy as np
import pytest

from tests.reference.fitc_reference import (
    fitc_lml_grad_ref,
    fitc_lml_ref,
    fitc_moments_ref,
    fitc_predict_ref,
    fitc_weights_ref,
)
from tests.reference.numpy_rollout import np_expected_return, np_gp
from tests.reference.rounding import (
    MULTIPLE,
    assert_agree,
    assert_all_within_floor,
    assert_within_floor,
    floor_of,
    floor_with_data,
)
from tests.tk_casadi.rollout_cases import (
    M0,
    S0,
    cartpole_model,
    cartpole_spec,
    rbf_policy,
    rbf_theta,
)
from tk_casadi.errors import DataError, FitWarning, JitterWarning, OptionError, OptionTypeError
from tk_casadi.gp import (
    FITC_RIDGE,
    GPFitOptions,
    GPModel,
    SparseGPFitOptions,
    SparseGPModel,
    fit_gp,
    fit_sparse_gp,
    fitc_lml_and_gradient,
    kmeans_inducing,
)
from tk_casadi.gp.fit import hyp_bounds, initial_log_hyp
from tk_casadi.gp.fitc import fitc_lml_total
from tk_casadi.learner import LearnerOptions
from tk_casadi.moments import fitc_moments
from tk_casadi.rollout import DynamicsData, build_return_function


def case(seed: int = 0, n: int = 30, D: int = 2, E: int = 2, M: int = 8, noise: float = 0.1):
    """Training data, hyper-parameters and inducing inputs (a random subset, jittered)."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-2.0, 2.0, size=(n, D))
    Y = np.sin(X @ rng.normal(size=(D, E))) + noise * rng.normal(size=(n, E))
    H = np.vstack([rng.uniform(-0.2, 0.5, size=(D, E)), rng.uniform(-0.2, 0.2, size=(1, E)),
                   np.full((1, E), np.log(noise))])
    Z = X[rng.choice(n, size=M, replace=False)] + 0.05 * rng.normal(size=(M, D))
    return X, Y, H, Z


def random_cov(rng, D, scale=0.1):
    A = rng.normal(size=(D, D))
    return scale * (A @ A.T / D + 0.2 * np.eye(D))


# --------------------------------------------------- likelihood and its gradient
@pytest.mark.parametrize("seed, ridge", [(0, FITC_RIDGE), (1, FITC_RIDGE), (2, 1e-4)])
def test_lml_and_gradient_match_dense_reference_and_finite_differences(seed, ridge):
    X, Y, H, Z = case(seed, n=25, D=3, E=1, M=6)
    y, h = Y[:, 0], H[:, 0]
    lml, gh, gz = fitc_lml_and_gradient(X, y, h, Z, ridge)
    args = (X, y, h, Z, ridge)
    assert_within_floor(lml, fitc_lml_ref(*args), floor_of(fitc_lml_ref, *args)[0],
                        what="lml")
    gh_ref, gz_ref = fitc_lml_grad_ref(*args)
    assert_all_within_floor([gh, gz], [gh_ref, gz_ref], floor_of(fitc_lml_grad_ref, *args),
                            what="gradient")
    scale = max(np.abs(gh_ref).max(), np.abs(gz_ref).max())
    # central differences of our own value (step 1e-5: error ~1e-9 relative here)
    eps = 1e-5
    fd_h = [(fitc_lml_and_gradient(X, y, h + eps * e, Z, ridge, False)[0]
             - fitc_lml_and_gradient(X, y, h - eps * e, Z, ridge, False)[0]) / (2 * eps)
            for e in np.eye(h.size)]
    assert np.allclose(gh, fd_h, rtol=1e-6, atol=1e-6 * scale)
    E_ = np.zeros_like(Z)
    E_[2, 1] = eps
    fd_z = (fitc_lml_and_gradient(X, y, h, Z + E_, ridge, False)[0]
            - fitc_lml_and_gradient(X, y, h, Z - E_, ridge, False)[0]) / (2 * eps)
    assert gz[2, 1] == pytest.approx(fd_z, rel=1e-6, abs=1e-6 * scale)


def test_total_lml_sums_outputs_and_shares_the_inducing_gradient():
    X, Y, H, Z = case(3, E=3)
    total, gH, gZ = fitc_lml_total(X, Y, H, Z)

    def summed_parts(X, Y, H, Z):
        parts = [fitc_lml_and_gradient(X, Y[:, a], H[:, a], Z) for a in range(3)]
        return (sum(p[0] for p in parts), np.stack([p[1] for p in parts], axis=1),
                sum(p[2] for p in parts))

    assert_all_within_floor([total, gH, gZ], summed_parts(X, Y, H, Z),
                            floor_of(summed_parts, X, Y, H, Z), what="lml, dH, dZ")


def test_model_lml_is_the_fitc_lml():
    X, Y, H, Z = case(4)
    model = SparseGPModel.from_data(X, Y, H, Z)

    def reference(X, Y, H, Z):
        ref = np.array([fitc_lml_ref(X, Y[:, a], H[:, a], Z) for a in range(2)])
        return ref, ref.sum()

    assert_all_within_floor(
        [model.log_marginal_likelihood(), model.log_marginal_likelihood(total=True)],
        reference(X, Y, H, Z), floor_of(reference, X, Y, H, Z), what="lml, total")


# ------------------------------------------------------------ posterior, prediction
def test_weights_and_prediction_match_dense_reference():
    X, Y, H, Z = case(5, E=2, M=10)
    model = SparseGPModel.from_data(X, Y, H, Z)
    assert_all_within_floor([model.posterior.beta, model.posterior.iK],
                            fitc_weights_ref(X, Y, H, Z),
                            floor_of(fitc_weights_ref, X, Y, H, Z), what="beta, iK")
    xs = np.random.default_rng(0).uniform(-2.5, 2.5, size=(15, 2))
    mean, var = model.predict(xs)
    assert_all_within_floor([mean, var], fitc_predict_ref(X, Y, H, Z, xs),
                            floor_of(fitc_predict_ref, X, Y, H, Z, xs), what="mean, var")
    assert np.all(var >= 0)

    def batch(X, Y, H, Z, x):  # the batch path, the library's other way to predict
        mean, var = SparseGPModel.from_data(X, Y, H, Z).predict(x[None, :])
        return mean[0], var[0], var[0] + np.exp(2 * H[-1])

    # one point, noise, and the CasADi Function agree with the batch path
    m1, v1 = model.predict(xs[3], include_noise=True)
    floors = floor_of(batch, X, Y, H, Z, xs[3])
    assert_all_within_floor([m1, v1], [mean[3], var[3] + np.exp(2 * H[-1])],
                            [floors[0], floors[2]], what="one point, with noise")
    fm, fv = model.predict_function(xs[3])
    assert_all_within_floor([np.array(fm).ravel(), np.array(fv).ravel()], [mean[3], var[3]],
                            floors[:2], what="predict_function")
    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], list(model.predict_function(x)))
    assert_within_floor(np.array(f(xs[3])[0]).ravel(), mean[3], floors[0], what="SX")


def test_sparse_equals_full_when_the_inducing_inputs_are_the_training_inputs():
    """With Z = X, FITC is the full GP up to the ridge: ``Lambda - sigma^2 I`` and the
    difference between ``C`` and ``K + sigma^2 I`` are O(ridge). At ridge 1e-10 everything
    agrees to ~1e-8; at PILCO's 1e-6 the difference is ~1e-4 here, which is how far a
    wrong answer (at O(1)) is from the tolerance."""
    X, Y, H, _ = case(6, n=25, D=2, E=2)
    full = GPModel.from_data(X, Y, H)
    sparse = SparseGPModel.from_data(X, Y, H, X, ridge=1e-10)
    rng = np.random.default_rng(1)
    xs = rng.uniform(-2, 2, size=(20, 2))
    mf, vf = full.predict(xs)
    ms, vs = sparse.predict(xs)
    assert np.abs(ms - mf).max() < 1e-6 * np.abs(mf).max()
    assert np.abs(vs - vf).max() < 1e-7
    assert np.allclose(sparse.log_marginal_likelihood(), full.log_marginal_likelihood(),
                       rtol=1e-9)
    m, s = np.array([0.3, -0.2]), random_cov(rng, 2)
    for a, b in zip(full.moments(m, s), sparse.moments(m, s), strict=True):
        assert np.abs(a - b).max() < 1e-6 * max(np.abs(a).max(), 1e-3)
    pilco = SparseGPModel.from_data(X, Y, H, X)  # ridge 1e-6
    err = np.abs(pilco.predict(xs)[0] - mf).max()
    assert 1e-7 < err < 1e-2


def test_sparse_equals_full_in_the_rollout():
    """The same expected return (and gradient) through DynamicsData.from_model and the
    compiled pair sum, for the cart-pole model of the rollout tests with Z = X.

    The ridge must be small against the smallest eigenvalue of the noise-free ``K``
    (~1e-8 here, condition numbers up to 1e10): the return then moves by
    -4e-4 / -1e-5 / -1e-7 / -1.4e-9 relative at ridge 1e-6 / 1e-8 / 1e-10 / 1e-12 (the last
    within the rounding floors of the two returns, ~1e-9 relative each). Allowed: 2e-8 of
    model difference plus the multiple of both returns' floors (NumPy's for the values, the
    library's, theta moved by an ulp, for the gradients)."""
    full = cartpole_model()
    sparse = SparseGPModel.from_data(full.inputs, full.targets, full.log_hyp, full.inputs,
                                     ridge=1e-12)
    spec, policy = cartpole_spec(8), rbf_policy()
    theta = rbf_theta(policy, 0)
    Jf = build_return_function(DynamicsData.from_model(full), policy, spec)
    Js = build_return_function(DynamicsData.from_model(sparse), policy, spec)
    th = ca.MX.sym("th", policy.n_params)
    grads = [ca.Function("g", [th], [ca.gradient(J(th, M0, S0)[0], th)]) for J in (Jf, Js)]
    jf, js = float(Jf(theta, M0, S0)[0]), float(Js(theta, M0, S0)[0])

    def J_np(d, *args):
        return float(np_expected_return(d, policy, spec, *args)[0])

    floor = sum(floor_with_data(J_np, DynamicsData.from_model(model), theta, M0, S0)[0]
                for model in (full, sparse))
    assert abs(js - jf) <= 2e-8 * abs(jf) + MULTIPLE * floor
    gf, gs = (np.array(g(theta)).ravel() for g in grads)
    g_floor = sum(floor_of(lambda t, g=g: np.array(g(t)).ravel(), theta)[0] for g in grads)
    assert np.abs(gs - gf).max() <= 1e-7 * np.abs(gf).max() + MULTIPLE * g_floor


def test_sparse_rollout_matches_numpy_rollout_with_the_fitc_weights():
    full = cartpole_model()
    Z = kmeans_inducing(full.inputs, 12, np.random.default_rng(0))
    sparse = SparseGPModel.from_data(full.inputs, full.targets, full.log_hyp, Z)
    data = DynamicsData.from_model(sparse)
    assert data.inputs.shape == (12, full.input_dim)
    assert np.array_equal(data.beta, sparse.posterior.beta)
    spec, policy = cartpole_spec(6), rbf_policy()
    theta = rbf_theta(policy, 1)
    J = float(build_return_function(data, policy, spec)(theta, M0, S0)[0])

    def J_np(d, *args):
        return float(np_expected_return(d, policy, spec, *args)[0])

    assert_within_floor(J, J_np(data, theta, M0, S0),
                        floor_with_data(J_np, data, theta, M0, S0)[0], what="return")


def test_prediction_error_shrinks_as_the_number_of_inducing_inputs_grows():
    """Held-out error against the full GP's predictions, fixed hyper-parameters, nested
    inducing sets (the first M k-means++-ordered centres of 48): it falls by more than a
    factor 10 from M = 3 to M = 48."""
    rng = np.random.default_rng(7)
    n, D = 200, 2
    X = rng.uniform(-3, 3, size=(n, D))
    Y = (np.sin(X[:, :1]) * np.cos(X[:, 1:])) + 0.05 * rng.normal(size=(n, 1))
    H = np.array([[0.0], [0.0], [0.0], [np.log(0.05)]])
    full = GPModel.from_data(X, Y, H)
    xs = rng.uniform(-3, 3, size=(300, D))
    ref = full.predict(xs)[0]
    Zall = kmeans_inducing(X, 48, np.random.default_rng(0))
    errors = []
    for M in (3, 6, 12, 24, 48):
        model = SparseGPModel.from_data(X, Y, H, Zall[:M])
        errors.append(float(np.sqrt(np.mean((model.predict(xs)[0] - ref) ** 2))))
    assert all(b < a for a, b in zip(errors, errors[1:], strict=False)), errors
    assert errors[-1] < 0.1 * errors[0], errors


# ---------------------------------------------------------------- moment matching
@pytest.mark.parametrize("seed, D, E, M", [(0, 2, 2, 6), (1, 3, 1, 9), (2, 1, 3, 4)])
def test_fitc_moments_match_loop_reference(seed, D, E, M):
    X, Y, H, Z = case(seed, n=20, D=D, E=E, M=M)
    rng = np.random.default_rng(seed)
    m, s = rng.normal(size=D) * 0.5, random_cov(rng, D, 0.2)
    args = (X, Y, H, Z, m, s)
    assert_all_within_floor(list(fitc_moments(*args)), fitc_moments_ref(*args),
                            floor_of(fitc_moments_ref, *args), what="M, S, V")
    assert_agree(lambda X, Y, H, Z, m, s: SparseGPModel.from_data(X, Y, H, Z).moments(m, s),
                 fitc_moments, *args, what="model.moments")


def test_fitc_moments_monte_carlo():
    """2e5 samples of ``x ~ N(m, s)`` through the dense FITC predictor: ``M`` and ``V``
    within 5 standard errors; ``S`` = Cov[mean(x)] + diag E[var(x)] likewise."""
    X, Y, H, Z = case(8, n=30, D=2, E=2, M=8)
    rng = np.random.default_rng(11)
    m, s = np.array([0.2, -0.4]), random_cov(rng, 2, 0.3)
    M, S, V = fitc_moments(X, Y, H, Z, m, s)
    beta, iK = fitc_weights_ref(X, Y, H, Z)
    N = 200_000
    xs = rng.multivariate_normal(m, s, size=N)
    mu = np.empty((N, 2))
    var = np.empty((N, 2))
    for a in range(2):
        ell = np.exp(H[:2, a])
        d2 = (((xs[:, None, :] - Z[None, :, :]) / ell) ** 2).sum(-1)
        k = np.exp(2 * H[2, a] - 0.5 * d2)
        mu[:, a] = k @ beta[:, a]
        var[:, a] = np.exp(2 * H[2, a]) - np.einsum("ij,jk,ik->i", k, iK[a], k)
    se = lambda v: v.std(0, ddof=1) / np.sqrt(N)  # noqa: E731
    assert np.all(np.abs(mu.mean(0) - M) < 5 * se(mu))
    centred = mu - mu.mean(0)
    for a in range(2):
        for b in range(2):
            prod = centred[:, a] * centred[:, b] + (var[:, a] if a == b else 0.0)
            assert abs(prod.mean() - S[a, b]) < 5 * se(prod) + 1e-12
    cov_xf = ((xs - xs.mean(0))[:, :, None] * centred[:, None, :])  # (N, D, E)
    est = np.linalg.solve(s, cov_xf.mean(0))
    se_xf = np.abs(np.linalg.solve(s, cov_xf.std(0, ddof=1) / np.sqrt(N)))
    # inv(s) mixes the entries: bound by the sum of the scaled standard errors
    bound = np.abs(np.linalg.inv(s)) @ (cov_xf.std(0, ddof=1) / np.sqrt(N))
    assert np.all(np.abs(est - V) < 5 * np.maximum(bound, se_xf))


def test_fitc_moments_at_zero_variance_are_the_prediction_and_accept_symbols():
    X, Y, H, Z = case(9)
    x = np.array([0.4, -0.1])

    def at_zero_variance(X, Y, H, Z, x):
        M, S, _ = fitc_moments(X, Y, H, Z, x, np.zeros((2, 2)))
        return M, np.diag(S), S[0, 1]

    def prediction(X, Y, H, Z, x):
        mean, var = SparseGPModel.from_data(X, Y, H, Z).predict(x)
        return mean, var, 0.0

    assert_agree(at_zero_variance, prediction, X, Y, H, Z, x, what="M, diag S, S_01")
    for sym in (ca.SX, ca.MX):
        m_s, s_s = sym.sym("m", 2), sym.sym("s", 2, 2)
        out = fitc_moments(X, Y, H, Z, m_s, s_s)
        f = ca.Function("f", [m_s, s_s], list(out))
        s_num = random_cov(np.random.default_rng(0), 2)
        want = fitc_moments(X, Y, H, Z, x, s_num)
        got = [np.array(a).reshape(b.shape) for a, b in zip(f(x, s_num), want, strict=True)]
        assert_all_within_floor(got, list(want), floor_of(fitc_moments, X, Y, H, Z, x, s_num),
                                what=sym.__name__)
    with pytest.raises(TypeError, match="numeric training data"):
        fitc_moments(ca.SX.sym("X", 30, 2), Y, H, Z, x, np.eye(2))


# ------------------------------------------------------------------------- fitting
@pytest.fixture(scope="module")
def fitted():
    rng = np.random.default_rng(12)
    X = rng.uniform(-3, 3, size=(150, 2))
    Y = np.hstack([np.sin(X[:, :1]) + 0.5 * X[:, 1:], np.cos(X[:, 1:])])
    Y = Y + 0.05 * rng.normal(size=Y.shape)
    return X, Y, fit_sparse_gp(X, Y, 12, SparseGPFitOptions(max_iter=60, hyp_points=60))


def test_fit_improves_the_fitc_objective_and_the_predictions(fitted):
    X, Y, model = fitted
    rep = model.fit_report
    assert rep.objective < rep.objective_init - 1.0
    assert not rep.kept_initial and rep.iterations > 0 and rep.hyp_fit is not None
    assert rep.lml_evaluations >= rep.gradient_evaluations > 0
    assert model.n_inducing == 12 and model.n_points == 150
    # the same M with the full GP's hyper-parameters and unoptimised k-means centres
    start = SparseGPModel.from_data(X, Y, fit_gp(X, Y).log_hyp, kmeans_inducing(
        X, 12, np.random.default_rng(0)))
    rng = np.random.default_rng(0)
    xs = rng.uniform(-3, 3, size=(200, 2))
    truth = np.hstack([np.sin(xs[:, :1]) + 0.5 * xs[:, 1:], np.cos(xs[:, 1:])])
    err = lambda m: np.sqrt(np.mean((m.predict(xs)[0] - truth) ** 2))  # noqa: E731
    assert err(model) < err(start)
    assert err(model) < 0.1
    # the bounds and the SNR limit of fit_gp hold
    D = 2
    lsx = np.log(X.std(0, ddof=1))
    go = GPFitOptions()
    for a in range(2):
        lb, ub = hyp_bounds(lsx, float(np.log(Y[:, a].std(ddof=1))), go)
        h = model.log_hyp[:, a]
        assert np.all(h >= lb - 1e-12) and np.all(h <= ub + 1e-12)
        assert h[D] - h[D + 1] <= np.log(go.snr_max) + 1e-12


def test_fit_is_seeded_and_warm_starts(fitted):
    X, Y, model = fitted
    opts = SparseGPFitOptions(max_iter=5, hyp_points=60)
    a = fit_sparse_gp(X, Y, 12, opts)
    b = fit_sparse_gp(X, Y, 12, opts)
    assert np.array_equal(a.inducing, b.inducing) and np.array_equal(a.log_hyp, b.log_hyp)
    warm = fit_sparse_gp(X, Y, np.array(model.inducing), SparseGPFitOptions(max_iter=5),
                         init_log_hyp=model.log_hyp)
    assert warm.fit_report.hyp_fit is None
    assert warm.fit_report.objective <= warm.fit_report.objective_init
    assert warm.fit_report.objective_init == pytest.approx(model.fit_report.objective, rel=1e-3)


def test_fit_can_keep_hyperparameters_or_inducing_inputs_fixed(fitted):
    X, Y, model = fitted
    H0 = np.array(model.log_hyp)
    only_z = fit_sparse_gp(X, Y, 12, SparseGPFitOptions(
        max_iter=5, init="subset", optimise_hyperparameters=False), init_log_hyp=H0)
    assert np.allclose(only_z.log_hyp, H0, atol=1e-10)
    Z0 = np.array(model.inducing)
    only_h = fit_sparse_gp(X, Y, Z0, SparseGPFitOptions(max_iter=5, optimise_inducing=False),
                           init_log_hyp=H0)
    assert np.array_equal(only_h.inducing, Z0)
    none = fit_sparse_gp(X, Y, Z0, SparseGPFitOptions(max_iter=0), init_log_hyp=H0)
    assert none.fit_report.status == "not run"
    assert np.array_equal(none.inducing, Z0)


def test_fit_failure_is_reported_not_raised(fitted):
    X, Y, _ = fitted
    with pytest.warns(FitWarning, match="IPOPT returned"):
        model = fit_sparse_gp(X, Y, 6, SparseGPFitOptions(max_iter=1, hyp_points=40))
    assert not model.fit_report.success
    assert np.all(np.isfinite(model.log_hyp))


def test_kmeans_inducing_is_seeded_and_spread_over_the_data():
    rng = np.random.default_rng(0)
    X = np.vstack([rng.normal(c, 0.1, size=(50, 2)) for c in ([0, 0], [5, 0], [0, 5])])
    Z = kmeans_inducing(X, 3, np.random.default_rng(1))
    assert np.array_equal(Z, kmeans_inducing(X, 3, np.random.default_rng(1)))
    centres = np.array([[0, 0], [5, 0], [0, 5]])
    d = np.linalg.norm(Z[:, None] - centres[None], axis=-1)
    assert np.all(d.min(0) < 0.1)  # one centre per cluster
    Zd = kmeans_inducing(np.repeat(X[:2], 10, axis=0), 2, np.random.default_rng(0))
    assert len(np.unique(Zd.round(12), axis=0)) == 2


def test_near_duplicate_inducing_inputs_warn_and_stay_finite():
    X, Y, H, _ = case(10, n=20)
    Z = np.repeat(X[:3], 2, axis=0)  # exact duplicates: K_mm is singular
    with pytest.warns(JitterWarning, match="added jitter"):  # a ridge far below rounding
        model = SparseGPModel.from_data(X, Y, H, Z, ridge=1e-30)
    assert np.all(model.posterior.jitter > 0)
    assert np.all(np.isfinite(model.predict(X)[0]))


# ------------------------------------------------------------------ bad settings
@pytest.mark.parametrize("Z, match", [
    (np.zeros((0, 2)), "at least one inducing input"),
    (np.zeros((31, 2)), "more inducing inputs than training points"),
    (np.zeros((5, 3)), r"\(M, 2\) matrix"),
    (np.zeros(5), r"\(M, 2\) matrix"),
    (np.array([[0.0, np.nan], [1.0, 1.0]]), "inducing has 1 non-finite"),
])
def test_bad_inducing_inputs_raise_data_error(Z, match):
    X, Y, H, _ = case(0)
    with pytest.raises(DataError, match=match):
        SparseGPModel.from_data(X, Y, H, Z)
    with pytest.raises(DataError, match=match):
        fitc_moments(X, Y, H, Z, np.zeros(2), np.eye(2))


@pytest.mark.parametrize("M, match", [(0, "at least one"), (31, "more inducing inputs"),
                                      (-2, "at least one")])
def test_bad_number_of_inducing_inputs_for_the_fit(M, match):
    X, Y, _, _ = case(0)
    with pytest.raises(DataError, match=match):
        fit_sparse_gp(X, Y, M)


def test_nan_data_and_queries_raise_data_error():
    X, Y, H, Z = case(0)
    Xb = np.array(X)
    Xb[3, 1] = np.nan
    with pytest.raises(DataError, match="inputs has 1 non-finite"):
        SparseGPModel.from_data(Xb, Y, H, Z)
    with pytest.raises(DataError, match="inputs has 1 non-finite"):
        fit_sparse_gp(Xb, Y, 5)
    model = SparseGPModel.from_data(X, Y, H, Z)
    with pytest.raises(DataError, match="x has 1 non-finite"):
        model.predict(np.array([np.nan, 0.0]))
    with pytest.raises(DataError, match=r"x must have shape \(2,\)"):
        model.predict(np.zeros(3))
    with pytest.raises(DataError, match="not symmetric"):
        model.moments(np.zeros(2), np.array([[1.0, 0.5], [0.0, 1.0]]))
    with pytest.raises(DataError, match="ridge"):
        SparseGPModel.from_data(X, Y, H, Z, ridge=0.0)


@pytest.mark.parametrize("field, value, exc", [
    ("init", "random", OptionError), ("max_iter", -1, OptionError),
    ("ridge", 0.0, OptionError), ("hyp_points", 1, OptionError),
    ("gp", None, OptionTypeError), ("optimise_inducing", 1, OptionTypeError),
])
def test_bad_fit_options_name_the_field(field, value, exc):
    with pytest.raises(exc, match=f"SparseGPFitOptions.{field}"):
        SparseGPFitOptions(**{field: value})


@pytest.mark.parametrize("kw, match", [
    ({"n_inducing": 0}, "LearnerOptions.n_inducing"),
    ({"max_full_points": 100, "n_inducing": 200}, "LearnerOptions.n_inducing .*<= max_full"),
    ({"max_full_points": 0}, "LearnerOptions.max_full_points"),
    ({"sparse_gp": GPFitOptions()}, "LearnerOptions.sparse_gp"),
])
def test_bad_learner_sparse_options(kw, match):
    with pytest.raises(OptionError, match=match):
        LearnerOptions(**kw)


def test_learner_defaults():
    """PILCO's threshold of 300 rows; 100 inducing inputs, not PILCO's 300 (issue 22)."""
    o = LearnerOptions()
    assert o.max_full_points == 300 and o.n_inducing == 100
    assert LearnerOptions(max_full_points=None).max_full_points is None


def test_initial_log_hyp_gives_the_stds_the_bounds_use():
    """fit_sparse_gp reads the input and target stds from initial_log_hyp's rows."""
    X, Y, _, _ = case(0)
    H = initial_log_hyp(X, Y)
    assert np.allclose(H[:2, 0], np.log(X.std(0, ddof=1)))
    assert np.allclose(H[2], np.log(Y.std(0, ddof=1)))


def test_np_gp_reference_agrees_with_the_loop_reference_for_fitc_weights():
    """The vectorised NumPy moments used by the rollout reference accept FITC weights."""
    X, Y, H, Z = case(13, n=20, D=2, E=2, M=6)
    m, s = np.array([0.1, 0.2]), random_cov(np.random.default_rng(2), 2)

    def vectorised(X, Y, H, Z, m, s):
        return np_gp(Z, *fitc_weights_ref(X, Y, H, Z), H, m, s)

    assert_agree(vectorised, fitc_moments_ref, X, Y, H, Z, m, s, what="np_gp")


def test_learner_switches_to_the_sparse_gp_above_max_full_points():
    """12 points after the random episode (full GP), 24 after the first policy episode:
    above max_full_points = 20 the last model is a FITC GP with 10 inducing inputs, fitted
    from the previous (full) model's hyper-parameters, so without an initial full-GP fit."""
    import models
    from tk_casadi.learner import Learner
    from tk_casadi.search import SearchOptions

    plant = models.load("cartpole_symbolic")
    opts = LearnerOptions(episodes=2, horizon=12, episode_steps=12, n_basis=8,
                          gp=GPFitOptions(max_iter=60), search=SearchOptions(max_iter=10),
                          max_full_points=20, n_inducing=10,
                          sparse_gp=SparseGPFitOptions(max_iter=20))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FitWarning)  # 20 iterations may not converge
        log = Learner(plant, opts).run(np.random.default_rng(0))
    assert [r.n_real for r in log.records] == [0, 12, 24]
    assert isinstance(log.model, SparseGPModel)
    assert log.model.n_points == 24 and log.model.n_inducing == 10
    assert log.model.fit_report.hyp_fit is None  # warm-started from the full GP
    assert np.isfinite(log.records[-1].predicted_return)
