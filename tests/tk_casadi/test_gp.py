"""Tests of tk_casadi.gp: LML and gradient, IPOPT fitting, the immutable GPModel.

Values that two computations of the same formulas give (against the loop references below,
one path of the library against another) agree within
:data:`~tests.reference.rounding.MULTIPLE` times the rounding floor measured by evaluating
the reference side again with every input (data included) moved by an ulp
(:mod:`tests.reference.rounding`). Fits are compared at the optimiser's tolerances instead.
"""

from __future__ import annotations

import dataclasses
import warnings

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.reference.rounding import (
    MULTIPLE,
    assert_agree,
    assert_all_within_floor,
    assert_within_floor,
    floor_of,
)
from tk_casadi.errors import DataError, FitWarning, JitterWarning
from tk_casadi.gp import (
    GPFitOptions,
    GPModel,
    fit_gp,
    initial_log_hyp,
    lml_and_gradient,
    lml_hessian,
)
from tk_casadi.gp.likelihood import LMLCallback


# ------------------------------------------------------------- slow NumPy references
def ref_kernel(X1, X2, h):
    """Loop-based SE-ARD kernel ``alpha^2 exp(-1/2 sum_d ((x_d - x'_d) / l_d)^2)``."""
    D = X1.shape[1]
    K = np.empty((X1.shape[0], X2.shape[0]))
    for i in range(X1.shape[0]):
        for j in range(X2.shape[0]):
            r2 = sum(((X1[i, d] - X2[j, d]) / np.exp(h[d])) ** 2 for d in range(D))
            K[i, j] = np.exp(2 * h[D]) * np.exp(-0.5 * r2)
    return K


def ref_lml(X, y, h):
    n, D = X.shape
    K = ref_kernel(X, X, h) + np.exp(2 * h[D + 1]) * np.eye(n)
    _, logdet = np.linalg.slogdet(K)
    return -0.5 * y @ np.linalg.solve(K, y) - 0.5 * logdet - 0.5 * n * np.log(2 * np.pi)


def ref_lml_grad(X, y, h):
    """``1/2 tr((a a^T - K^-1) dK/dh)`` with each dK/dh built entry by entry."""
    n, D = X.shape
    Kf = ref_kernel(X, X, h)
    K = Kf + np.exp(2 * h[D + 1]) * np.eye(n)
    iK = np.linalg.inv(K)
    a = iK @ y
    W = np.outer(a, a) - iK
    dKs = []
    for d in range(D):
        dK = np.empty((n, n))
        for i in range(n):
            for j in range(n):
                dK[i, j] = Kf[i, j] * ((X[i, d] - X[j, d]) / np.exp(h[d])) ** 2
        dKs.append(dK)
    dKs.append(2 * Kf)
    dKs.append(2 * np.exp(2 * h[D + 1]) * np.eye(n))
    return np.array([0.5 * np.trace(W @ dK) for dK in dKs])


def ref_lml_hessian(X, y, h):
    """``d^2 L / dh_i dh_j = 1/2 tr(W K_ij) - a^T K_i K^-1 K_j a + 1/2 tr(K^-1 K_i K^-1 K_j)``
    with every first and second derivative of K built entry by entry."""
    n, D = X.shape
    p = D + 2
    Kf = ref_kernel(X, X, h)
    sn2 = np.exp(2 * h[D + 1])
    iK = np.linalg.inv(Kf + sn2 * np.eye(n))
    a = iK @ y
    W = np.outer(a, a) - iK
    S = np.empty((D, n, n))
    for d in range(D):
        for i in range(n):
            for j in range(n):
                S[d, i, j] = ((X[i, d] - X[j, d]) / np.exp(h[d])) ** 2
    dK = [Kf * S[d] for d in range(D)] + [2 * Kf, 2 * sn2 * np.eye(n)]
    H = np.empty((p, p))
    for i in range(p):
        for j in range(p):
            if i < D and j < D:
                Kij = Kf * S[i] * S[j] - (2 * Kf * S[i] if i == j else 0.0)
            elif i < D and j == D or j < D and i == D:
                Kij = 2 * Kf * S[min(i, j)]
            elif i == j == D:
                Kij = 4 * Kf
            elif i == j == D + 1:
                Kij = 4 * sn2 * np.eye(n)
            else:
                Kij = np.zeros((n, n))
            H[i, j] = (0.5 * np.trace(W @ Kij) - a @ dK[i] @ iK @ dK[j] @ a
                       + 0.5 * np.trace(iK @ dK[i] @ iK @ dK[j]))
    return H


def ref_predict(X, Y, H, x):
    """Plain GP prediction at one input: mean and latent variance per output."""
    D, E = X.shape[1], Y.shape[1]
    mean, var = np.empty(E), np.empty(E)
    for a in range(E):
        K = ref_kernel(X, X, H[:, a]) + np.exp(2 * H[D + 1, a]) * np.eye(X.shape[0])
        k = ref_kernel(X, x[None, :], H[:, a])[:, 0]
        mean[a] = k @ np.linalg.solve(K, Y[:, a])
        var[a] = np.exp(2 * H[D, a]) - k @ np.linalg.solve(K, k)
    return mean, var


def ref_penalty(h, log_std_x, opts: GPFitOptions):
    """hypCurb's penalties: length-scales around the input std, and the SNR."""
    D = log_std_x.size
    p = opts.penalty_power
    ls = np.sum(((h[:D] - log_std_x) / np.log(opts.ls_max)) ** p)
    return ls + ((h[D] - h[D + 1]) / np.log(opts.snr_max)) ** p


def toy_data(rng, n=40, D=2, E=2, noise=0.05):
    X = rng.uniform(-2, 2, size=(n, D))
    Y = np.column_stack([np.sin(X[:, 0] + a) + 0.3 * X[:, -1] for a in range(E)])
    return X, Y + noise * rng.standard_normal(Y.shape)


@pytest.fixture(scope="module")
def fitted():
    rng = np.random.default_rng(1)
    X, Y = toy_data(rng)
    with warnings.catch_warnings():
        warnings.simplefilter("error", FitWarning)
        model = fit_gp(X, Y)
    return X, Y, model


# -------------------------------------------------------------------- LML and gradient
def test_lml_and_gradient_match_loop_reference_and_finite_differences():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(25, 3))
    y = np.sin(X[:, 0]) + 0.1 * rng.standard_normal(25)
    h = np.array([0.2, -0.3, 0.5, 0.1, -1.5])
    lml, grad = lml_and_gradient(X, y, h)
    assert_within_floor(lml, ref_lml(X, y, h), floor_of(ref_lml, X, y, h)[0], what="lml")
    assert_within_floor(grad, ref_lml_grad(X, y, h), floor_of(ref_lml_grad, X, y, h)[0],
                        what="gradient")
    eps = 1e-5
    fd = np.array([
        (ref_lml(X, y, h + eps * e) - ref_lml(X, y, h - eps * e)) / (2 * eps)
        for e in np.eye(h.size)
    ])
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("n, D", [(18, 3), (9, 1)])
def test_lml_hessian_matches_loop_reference_and_finite_differences(n, D):
    rng = np.random.default_rng(n)
    X = rng.normal(size=(n, D))
    y = np.sin(X.sum(1)) + 0.1 * rng.standard_normal(n)
    h = np.r_[rng.normal(0.0, 0.3, D), 0.2, -1.2]
    H = lml_hessian(X, y, h)
    floor = floor_of(ref_lml_hessian, X, y, h)[0]
    assert_within_floor(H, H.T, floor, what="symmetry")
    assert_within_floor(H, ref_lml_hessian(X, y, h), floor, what="Hessian")
    eps = 1e-5
    fd = np.column_stack([
        (lml_and_gradient(X, y, h + eps * e)[1] - lml_and_gradient(X, y, h - eps * e)[1])
        / (2 * eps)
        for e in np.eye(h.size)
    ])
    np.testing.assert_allclose(H, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_lml_callback_gives_casadi_the_exact_hessian():
    rng = np.random.default_rng(4)
    X = rng.normal(size=(16, 2))
    y = np.cos(X[:, 1]) + 0.1 * rng.standard_normal(16)
    h = ca.MX.sym("h", 4)
    h0 = np.array([0.1, 0.4, -0.2, -2.0])
    cb = LMLCallback("lml_hess", X, y, hessian=True)
    f = ca.Function("f", [h], [ca.hessian(cb(h), h)[0]])
    assert_within_floor(np.array(f(h0)), ref_lml_hessian(X, y, h0),
                        floor_of(ref_lml_hessian, X, y, h0)[0], what="Hessian")
    assert cb.n_hess == 1
    # without hessian=True CasADi has no second derivatives of the callback
    plain = LMLCallback("lml_plain", X, y)
    with pytest.raises(RuntimeError):
        ca.Function("g", [h], [ca.hessian(plain(h), h)[0]])(h0)


def test_lml_callback_buffer_and_dm_paths_agree():
    """The callback reads CasADi's buffers (eval_buffer); DM calls go through eval."""
    rng = np.random.default_rng(6)
    X = rng.normal(size=(12, 2))
    y = np.sin(X[:, 0]) + 0.1 * rng.standard_normal(12)
    cb = LMLCallback("lml_buf", X, y, hessian=True)
    h0 = np.array([0.3, -0.2, 0.1, -1.8])
    assert cb.has_eval_buffer()
    direct = [np.array(v).ravel() for v in cb.eval([ca.DM(h0)])]
    through = float(ca.Function("f", [hs := ca.MX.sym("h", 4)], [cb(hs)])(h0))
    assert direct[0][0] == through
    assert_within_floor(through, ref_lml(X, y, h0), floor_of(ref_lml, X, y, h0)[0])


def test_lml_callback_gives_casadi_the_exact_gradient():
    rng = np.random.default_rng(2)
    X = rng.normal(size=(20, 2))
    y = np.cos(X[:, 1]) + 0.1 * rng.standard_normal(20)
    cb = LMLCallback("lml_test", X, y)
    h = ca.MX.sym("h", 4)
    f = ca.Function("f", [h], [cb(h), ca.gradient(cb(h), h)])
    h0 = np.array([0.1, 0.4, -0.2, -2.0])
    val, grad = f(h0)
    assert_within_floor(float(val), ref_lml(X, y, h0), floor_of(ref_lml, X, y, h0)[0])
    assert_within_floor(np.array(grad).ravel(), ref_lml_grad(X, y, h0),
                        floor_of(ref_lml_grad, X, y, h0)[0])


def test_lml_callback_switches_target_and_resets_its_cache():
    rng = np.random.default_rng(5)
    X = rng.normal(size=(15, 2))
    Y = np.column_stack([np.sin(X[:, 0]), X[:, 1] ** 2]) + 0.05 * rng.standard_normal((15, 2))
    cb = LMLCallback("lml_switch", X, Y[:, 0])
    h = ca.MX.sym("h", 4)
    f = ca.Function("f", [h], [cb(h), ca.gradient(cb(h), h)])
    h0 = np.array([0.2, -0.1, 0.0, -1.5])
    f(h0)
    cb.set_target(Y[:, 1])
    assert (cb.n_value, cb.n_grad) == (0, 0)
    val, grad = f(h0)  # the same point: must not reuse the first column's factor
    y = Y[:, 1]
    assert_within_floor(float(val), ref_lml(X, y, h0), floor_of(ref_lml, X, y, h0)[0])
    assert_within_floor(np.array(grad).ravel(), ref_lml_grad(X, y, h0),
                        floor_of(ref_lml_grad, X, y, h0)[0])
    with pytest.raises(ValueError, match="15 entries"):
        cb.set_target(Y[:5, 0])


# ----------------------------------------------------------------------------- fitting
def test_recovers_hyperparameters_of_gp_prior_samples():
    rng = np.random.default_rng(3)
    n, h_true = 200, np.array([np.log(0.8), np.log(2.0), np.log(1.5), np.log(0.1)])
    X = rng.uniform(-3, 3, size=(n, 2))
    K = ref_kernel(X, X, h_true) + np.exp(2 * h_true[3]) * np.eye(n)
    y = np.linalg.cholesky(K) @ rng.standard_normal(n)
    model = fit_gp(X, y)
    h = model.log_hyp[:, 0]
    # sampling variability: the Fisher information (minus the LML Hessian at the optimum)
    eps = 1e-4
    hess = np.array([
        (lml_and_gradient(X, y, h + eps * e)[1] - lml_and_gradient(X, y, h - eps * e)[1])
        / (2 * eps)
        for e in np.eye(4)
    ])
    std = np.sqrt(np.diag(np.linalg.inv(-0.5 * (hess + hess.T))))
    assert np.all(std < 0.5), std  # the data do pin the hyper-parameters down
    assert np.all(np.abs(h - h_true) < 4 * std), (h, h_true, std)


def test_fit_improves_on_initial_point_and_is_a_local_optimum(fitted):
    X, Y, model = fitted
    opts = GPFitOptions()
    log_std_x = np.log(X.std(0, ddof=1))
    H0 = initial_log_hyp(X, Y)
    rng = np.random.default_rng(4)
    for a in range(Y.shape[1]):
        h = model.log_hyp[:, a]

        def obj(v, a=a):
            return -lml_and_gradient(X, Y[:, a], v)[0] + ref_penalty(v, log_std_x, opts)

        assert_within_floor(model.fit_report.objective[a], obj(h), floor_of(obj, h)[0])
        assert_within_floor(model.fit_report.objective_init[a], obj(H0[:, a]),
                            floor_of(obj, H0[:, a])[0])
        assert model.log_marginal_likelihood()[a] > lml_and_gradient(X, Y[:, a], H0[:, a])[0]
        for _ in range(20):
            step = 0.05 * rng.standard_normal(h.size)
            assert obj(h) <= obj(h + step) + 1e-6
        assert model.fit_report.success[a]


def test_exact_hessian_fit_reaches_the_same_optimum(fitted):
    X, Y, model = fitted
    with warnings.catch_warnings():
        warnings.simplefilter("error", FitWarning)
        exact = fit_gp(X, Y, GPFitOptions(hessian="exact"))
    rep, rep0 = exact.fit_report, model.fit_report
    np.testing.assert_allclose(rep.objective, rep0.objective, rtol=1e-6)
    np.testing.assert_allclose(exact.log_hyp, model.log_hyp, atol=1e-3)
    assert all(k > 0 for k in rep.hessian_evaluations)
    assert rep0.hessian_evaluations == (0,) * Y.shape[1]
    assert sum(rep.iterations) < sum(rep0.iterations)  # Newton against L-BFGS


def test_warm_start_from_optimum_stays_there(fitted):
    X, Y, model = fitted
    warm = fit_gp(X, Y, init_log_hyp=model.log_hyp)
    np.testing.assert_allclose(warm.fit_report.objective, model.fit_report.objective, atol=1e-4)
    assert max(warm.fit_report.iterations) <= max(model.fit_report.iterations)


def test_restarts_keep_the_best_and_are_seeded(fitted):
    X, Y, model = fitted
    opts = GPFitOptions(restarts=2, seed=7)
    r1 = fit_gp(X, Y, opts)
    r2 = fit_gp(X, Y, opts)
    np.testing.assert_array_equal(r1.log_hyp, r2.log_hyp)
    assert np.all(r1.fit_report.objective <= model.fit_report.objective + 1e-8)


@pytest.mark.parametrize("max_points", [None, 30])
def test_fit_posterior_equals_a_fresh_factorisation(max_points, monkeypatch):
    # fit_gp reuses the LML's last factorisation for the posterior (all points only)
    import tk_casadi.gp.model as gp_model
    seen = []

    def recording(*args, factors=None, **kw):
        seen.append(factors)
        return real(*args, factors=factors, **kw)

    real = gp_model.posterior
    monkeypatch.setattr(gp_model, "posterior", recording)
    rng = np.random.default_rng(7)
    X = rng.normal(size=(60, 3))
    Y = np.column_stack([np.sin(X[:, 0]) + X[:, 2], np.cos(X[:, 1])])
    Y = Y + 0.05 * rng.standard_normal(Y.shape)
    model = fit_gp(X, Y, GPFitOptions(max_points=max_points))
    if max_points is None:  # both outputs' factors were reused
        assert len(seen[0]) == 2 and all(f is not None for f in seen[0])
    else:
        assert seen[0] is None

    def fresh(X, Y, H):  # a fresh factorisation, and L L^T K^-1, which should be I
        post = GPModel.from_data(X, Y, H).posterior
        return (post.beta, post.iK, post.chol,
                np.array([L @ L.T @ iK for L, iK in zip(post.chol, post.iK, strict=True)]))

    post = model.posterior
    floors = floor_of(fresh, X, Y, model.log_hyp)
    assert_all_within_floor([post.beta, post.iK, post.chol], fresh(X, Y, model.log_hyp)[:3],
                            floors[:3], what="beta, iK, chol")
    np.testing.assert_array_equal(post.iK, np.transpose(post.iK, (0, 2, 1)))
    np.testing.assert_array_equal(post.jitter, 0.0)
    n = X.shape[0]
    # the reused pieces fit together: L L^T K^-1 = I, up to a fresh factorisation's floor
    # of the same product (it carries the conditioning of K)
    eye = np.broadcast_to(np.eye(n), post.iK.shape)
    assert_within_floor([L @ L.T @ iK for L, iK in zip(post.chol, post.iK, strict=True)],
                        eye, floors[3] + np.abs(fresh(X, Y, model.log_hyp)[3] - eye).max(),
                        what="L L^T K^-1")


def test_posterior_rejects_factors_of_the_wrong_size(fitted):
    from tk_casadi.gp.posterior import posterior
    X, Y, model = fitted
    H = model.log_hyp
    L = model.posterior.chol[0]
    with pytest.raises(DataError, match="one entry per output"):
        posterior(X, Y, H, factors=[None])
    bad = [(L[:-1, :-1], model.posterior.beta[:-1, 0], None)] + [None] * (Y.shape[1] - 1)
    with pytest.raises(DataError, match="do not match"):
        posterior(X, Y, H, factors=bad)


def test_subsample_fits_on_max_points_but_predicts_with_all():
    rng = np.random.default_rng(5)
    X, Y = toy_data(rng, n=80, E=1)
    model = fit_gp(X, Y, GPFitOptions(max_points=30, seed=1))
    assert model.fit_report.n_fit_points == 30
    assert model.n_points == 80
    assert model.posterior.beta.shape == (80, 1)


def test_snr_bound_holds_on_noise_free_data():
    X = np.linspace(-3, 3, 60)[:, None]
    y = np.sin(X[:, 0])
    loose = fit_gp(X, y, GPFitOptions(snr_max=1e5))
    assert loose.signal_to_noise[0] > 200  # the data do push the SNR up ...
    tight = fit_gp(X, y, GPFitOptions(snr_max=100))
    assert tight.signal_to_noise[0] <= 100 * (1 + 1e-6)  # ... and the bound holds
    assert tight.signal_to_noise[0] > 50


def test_ipopt_failure_is_reported_not_raised(fitted):
    X, Y, _ = fitted
    with pytest.warns(FitWarning, match="Maximum_Iterations_Exceeded"):
        model = fit_gp(X, Y, GPFitOptions(max_iter=1))
    assert model.fit_status == ("Maximum_Iterations_Exceeded",) * 2
    assert not any(model.fit_report.success)
    assert np.all(model.fit_report.objective <= model.fit_report.objective_init)
    assert np.all(np.isfinite(model.predict(X[:3])[0]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_worse_ipopt_point_falls_back_to_the_initial_point(seed):
    """Start at an optimum that lies on the SNR constraint (noise-free data): an
    interior-point iterate is strictly inside the constraint, so one IPOPT iteration
    from there is worse, and the initial point must be kept."""
    rng = np.random.default_rng(seed)
    X = rng.uniform(-2, 2, (40, 2))
    Y = np.c_[np.sin(X[:, 0]) * np.cos(X[:, 1]), X[:, 0] ** 2 / 4]
    model = fit_gp(X, Y, GPFitOptions(snr_max=50))
    np.testing.assert_allclose(model.signal_to_noise, 50, rtol=1e-6)  # constraint active
    with pytest.warns(FitWarning) as record:
        warm = fit_gp(X, Y, GPFitOptions(max_iter=1, snr_max=50), init_log_hyp=model.log_hyp)
    assert any("kept the initial hyper-parameters" in str(w.message) for w in record)
    rep = warm.fit_report
    assert all(rep.kept_initial)
    np.testing.assert_array_equal(warm.log_hyp, model.log_hyp)
    np.testing.assert_array_equal(rep.objective, rep.objective_init)


# ------------------------------------------------------------------------- bad input
def test_nan_in_data_names_the_row():
    rng = np.random.default_rng(6)
    X, Y = toy_data(rng, n=20)
    X[7, 1] = np.nan
    with pytest.raises(DataError, match=r"inputs .*rows \[7\]"):
        fit_gp(X, Y)
    X[7, 1] = 0.0
    Y[3, 0] = np.inf
    with pytest.raises(DataError, match=r"targets .*rows \[3\]"):
        GPModel.from_data(X, Y, initial_log_hyp(X, np.zeros_like(Y)))


@pytest.mark.parametrize(
    "X, Y, H, match",
    [
        (np.zeros((5, 2)), np.zeros((4, 1)), None, "number of points"),
        (np.zeros((1, 2)), np.zeros((1, 1)), None, "at least 2"),
        (np.zeros(5), np.zeros((5, 1)), None, r"\(n, D\)"),
        (np.arange(10.0).reshape(5, 2), np.zeros((5, 1)), np.zeros((3, 1)), "log_hyp"),
    ],
)
def test_bad_shapes_raise_data_error(X, Y, H, match):
    with pytest.raises(DataError, match=match):
        fit_gp(X, Y, init_log_hyp=H)


def test_near_duplicate_inputs_with_tiny_noise_warn_and_stay_finite():
    X = np.array([[0.0], [1e-9], [1.0], [1.0 + 1e-10], [2.0]])
    y = np.array([0.0, 0.0, 1.0, 1.0, 0.5])
    H = np.array([[0.0], [0.0], [np.log(1e-9)]])
    with pytest.warns(JitterWarning, match="output 0"):
        model = GPModel.from_data(X, y, H)
    assert model.posterior.jitter[0] > 0
    mean, var = model.predict(np.linspace(-1, 3, 9)[:, None])
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(var))
    # the jittered model still interpolates the (consistent) duplicated targets
    assert mean[4, 0] == pytest.approx(1.0, abs=1e-3)
    assert abs(var[4, 0]) < 1e-3


@pytest.mark.parametrize(
    "field, value",
    [
        ("max_iter", 0),
        ("max_iter", 2.5),
        ("tol", -1.0),
        ("snr_max", 1.0),
        ("ls_max", 0.5),
        ("penalty_power", 3),
        ("noise_floor", 0.0),
        ("restarts", -1),
        ("restart_scale", float("nan")),
        ("max_points", 1),
        ("seed", -3),
        ("verbose", 1),
        ("hessian", "bfgs"),
    ],
)
def test_bad_options_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"GPFitOptions.{field}"):
        GPFitOptions(**{field: value})


def test_options_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        GPFitOptions().max_iter = 3


# ------------------------------------------------------------------------ prediction
def test_predict_matches_slow_reference(fitted):
    X, Y, model = fitted
    rng = np.random.default_rng(8)
    Xq = rng.uniform(-2.5, 2.5, size=(5, 2))
    mean_b, var_b = model.predict(Xq)

    def single(X, Y, H, x):
        return GPModel.from_data(X, Y, H).predict(x)

    for i, x in enumerate(Xq):
        args = (X, Y, model.log_hyp, x)
        m1, v1 = model.predict(x)
        # the latent variance alpha^2 - k^T K^-1 k cancels: both sides' floors count
        assert_agree(single, ref_predict, *args, what="one point vs reference")
        assert_all_within_floor([mean_b[i], var_b[i]], [m1, v1], floor_of(single, *args),
                                what="batch vs one point")
    _, vn = model.predict(Xq, include_noise=True)
    np.testing.assert_allclose(vn - var_b, np.exp(2 * model.log_hyp[-1])[None, :].repeat(5, 0))


def test_predict_function_numeric_sx_mx_agree(fitted):
    _, _, model = fitted
    F = model.predict_function
    assert F is model.predict_function  # built once
    x = np.array([0.3, -1.1])
    num = [np.array(v).ravel() for v in F(x)]
    X, Y = model.inputs, model.targets
    floors = floor_of(lambda X, Y, H, x: [np.array(v).ravel() for v in GPModel.from_data(
        X, Y, H).predict_function(x)], X, Y, model.log_hyp, x)
    for sym in (ca.SX, ca.MX):
        xs = sym.sym("x", 2)
        mean, var = F(xs)
        assert isinstance(mean, sym)
        out = ca.Function("g", [xs], [mean, var])(x)
        assert_all_within_floor([np.array(a).ravel() for a in out], num, floors,
                                what=sym.__name__)


def test_predict_function_save_load_round_trip(fitted, tmp_path):
    _, _, model = fitted
    path = str(tmp_path / "gp_predict.casadi")
    model.predict_function.save(path)
    G = ca.Function.load(path)
    x = np.array([-0.7, 0.4])
    for a, b in zip(G(x), model.predict_function(x), strict=True):
        np.testing.assert_array_equal(np.array(a), np.array(b))


def test_new_data_gives_new_model_and_old_predictions_are_unchanged(fitted):
    X, Y, model = fitted
    x = np.array([0.5, 0.5])
    before = model.predict(x)
    fn_before = model.predict_function
    X2, Y2 = X.copy(), Y.copy()
    Y2[:, 0] += 1.0
    other = GPModel.from_data(X2, Y2, model.log_hyp)
    assert not np.allclose(other.predict(x)[0], before[0])
    after = model.predict(x)
    np.testing.assert_array_equal(after[0], before[0])
    np.testing.assert_array_equal(after[1], before[1])
    assert model.predict_function is fn_before
    # the model holds read-only copies: neither the caller's arrays nor its own can change it
    X2[:] = 0.0
    np.testing.assert_array_equal(other.predict(x)[0], GPModel.from_data(
        X, Y2, model.log_hyp).predict(x)[0])
    with pytest.raises(ValueError):
        model.inputs[0, 0] = 9.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        model.log_hyp = np.zeros_like(model.log_hyp)


def test_zero_variance_moments_equal_predict(fitted):
    _, _, model = fitted
    x = np.array([0.2, -0.6])
    zero = np.zeros((2, 2))

    def moments(X, Y, H, x):
        gp = GPModel.from_data(X, Y, H)
        M, S, V = gp.moments(x, zero)
        M2 = gp.moments(x, zero, model_uncertainty=False)[0]
        return M, np.diag(S), S - np.diag(np.diag(S)), V, M2

    def prediction(X, Y, H, x):
        """Mean, latent variance, no covariance, and (V = inv(s) cov[x, f] tends to the
        Jacobian of the mean, Stein's lemma) that Jacobian."""
        gp = GPModel.from_data(X, Y, H)
        mean, var = gp.predict(x)
        xs = ca.MX.sym("x", 2)
        J = ca.Function("J", [xs], [ca.jacobian(gp.predict_function(xs)[0], xs)])(x)
        return mean, var, np.zeros((2, 2)), np.array(J).T, mean

    assert_agree(moments, prediction, model.inputs, model.targets, model.log_hyp, x,
                 what="M, diag S, off-diagonal S, V, M (gp2)")


def test_moments_numeric_sx_mx_agree(fitted):
    _, _, model = fitted
    m = np.array([0.1, 0.3])
    s = np.array([[0.2, 0.05], [0.05, 0.1]])
    num = model.moments(m, s)
    floors = floor_of(lambda X, Y, H, m, s: GPModel.from_data(X, Y, H).moments(m, s),
                      model.inputs, model.targets, model.log_hyp, m, s)
    for sym in (ca.SX, ca.MX):
        ms, ss = sym.sym("m", 2), sym.sym("s", 2, 2)
        out = model.moments(ms, ss)
        assert isinstance(out[0], sym)
        vals = ca.Function("g", [ms, ss], list(out))(m, s)
        assert_all_within_floor([np.array(a).reshape(b.shape) for a, b in
                                 zip(vals, num, strict=True)], list(num), floors,
                                what=sym.__name__)


def test_lml_snr_and_sizes(fitted):
    X, Y, model = fitted
    per = model.log_marginal_likelihood()
    for a in range(2):
        assert per[a] == pytest.approx(lml_and_gradient(X, Y[:, a], model.log_hyp[:, a])[0])
    assert model.log_marginal_likelihood(total=True) == pytest.approx(per.sum())
    np.testing.assert_allclose(model.signal_to_noise,
                               np.exp(model.log_hyp[2] - model.log_hyp[3]))
    assert (model.n_points, model.input_dim, model.output_dim) == (40, 2, 2)
    assert GPModel.from_data(X, Y, model.log_hyp).fit_status == ("not fitted",) * 2


@settings(max_examples=15, deadline=None, derandomize=True, database=None)
@given(
    st.lists(st.floats(-2, 2), min_size=2, max_size=2),
    st.lists(st.floats(-1, 1), min_size=4, max_size=4),
)
def test_moments_covariance_is_symmetric_psd(fitted, m, a):
    _, _, model = fitted
    A = np.array(a).reshape(2, 2)
    s = A @ A.T
    m = np.array(m)
    _, S, _ = model.moments(m, s)
    floor = floor_of(lambda m, s: model.moments(m, s)[1], m, s)[0]
    assert_within_floor(S, S.T, floor, what="symmetry")
    # rounding moves an eigenvalue by at most ||dS||_2 <= 2 max |dS_ij| (Weyl)
    assert np.linalg.eigvalsh(S).min() >= -MULTIPLE * 2 * floor


@pytest.mark.parametrize("scale", [1e-7, 1e5])
def test_fit_works_on_any_target_scale(scale):
    """The noise floor is relative to the target's std: targets of size 1e-7 used to be
    fitted as pure noise (relative RMSE 0.99, reported as a success)."""
    rng = np.random.default_rng(0)
    X = rng.uniform(-3, 3, (40, 1))
    Xt = np.linspace(-2.5, 2.5, 50)[:, None]
    errors = []
    for s in (1.0, scale):
        mean, _ = fit_gp(X, s * np.sin(X)).predict(Xt)
        errors.append(np.sqrt(np.mean((mean[:, 0] - s * np.sin(Xt[:, 0])) ** 2)) / s)
    assert errors[0] < 1e-3
    assert errors[1] == pytest.approx(errors[0], rel=1e-3)


def test_non_finite_queries_raise_data_error_naming_the_position(fitted):
    """check_finite used to crash with TypeError on 1-D arrays."""
    model = fitted[2]
    with pytest.raises(DataError, match=r"x has 1 non-finite .* indices \[0\]"):
        model.predict(np.array([np.nan, 0.0]))
    with pytest.raises(DataError, match=r"m has 1 non-finite"):
        model.moments(np.array([np.nan, 0.0]), np.eye(2))


@pytest.mark.parametrize("s, match", [
    (-2 * np.eye(2), "s is not positive semi-definite"),
    (np.array([[1.0, 0.5], [0.0, 1.0]]), "s is not symmetric"),
    (np.array([[1.0, 3.0], [3.0, 1.0]]), "s is not positive semi-definite"),
])
def test_model_moments_reject_invalid_covariances(fitted, s, match):
    with pytest.raises(DataError, match=match):
        fitted[2].moments(np.zeros(2), s)
