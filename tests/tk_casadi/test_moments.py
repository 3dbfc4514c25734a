"""Tests of :mod:`tk_casadi.moments`: exact moment matching through GPs, squash, trig, reward.

Checked three ways (as GPflow's uncertain-conditional tests do) plus properties:

* against the slow loop-based NumPy references in :mod:`tests.reference.pilco_moments`,
  which follow MATLAB PILCO's ``gp0``/``gp2``/``gSat``/``gTrig``/``lossSat`` literally:
  within :data:`~tests.reference.rounding.MULTIPLE` times the reference's rounding floor,
  measured by evaluating it again with every input moved by an ulp
  (:mod:`tests.reference.rounding`; it carries the conditioning of ``K + sigma^2 I``).
  Comparisons between two evaluations of the library (numbers, SX, MX, a saved Function,
  zero input variance against the plain prediction) use the same rule, with the floor of
  the side named in each test; a formula error shows up at O(1);
* against Monte-Carlo with 2e5 samples, to within 5 standard errors estimated from the
  samples themselves;
* at zero input variance, against the deterministic prediction computed with NumPy here;
* covariances symmetric positive semi-definite (hypothesis): asymmetry within the multiple
  of the floor, eigenvalues above minus that multiple of ``D`` floors (Weyl's bound);
* CasADi Jacobians against central finite differences; numbers == SX == MX; save/load.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.reference.pilco_moments import (
    gp_moments_ref,
    gp_predict_ref,
    saturating_cost_moments_ref,
    squash_moments_ref,
    trig_moments_ref,
)
from tests.reference.rounding import (
    MULTIPLE,
    assert_agree,
    assert_all_within_floor,
    assert_within_floor,
    floor_of,
)
from tk_casadi.errors import DataError
from tk_casadi.moments import (
    GP2_JITTER,
    gp_moments,
    saturating_cost_moments,
    squash_moments,
    trig_moments,
)

MC_SAMPLES = 200_000
MC_NSE = 5.0


# ----------------------------------------------------------------------------- cases
def random_cov(rng: np.random.Generator, D: int, scale: float = 0.2) -> np.ndarray:
    """A random correlated (D, D) covariance with eigenvalues roughly ``scale * [0.2, 3]``."""
    A = rng.normal(size=(D, D))
    return scale * (A @ A.T / D + 0.2 * np.eye(D))


def gp_case(seed: int, n: int, D: int, E: int):
    """Training data, hyper-parameters and an input distribution for E GPs on D inputs."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, D))
    Y = np.sin(X @ rng.normal(size=(D, E))) + 0.1 * rng.normal(size=(n, E))
    H = np.vstack([
        rng.uniform(-0.3, 0.5, size=(D, E)),  # log length-scales
        rng.uniform(-0.5, 0.5, size=(1, E)),  # log alpha
        rng.uniform(np.log(0.05), np.log(0.3), size=(1, E)),  # log sigma_noise
    ])
    m = 0.5 * rng.normal(size=D)
    s = random_cov(rng, D)
    return X, Y, H, m, s


def assert_matches(got, reference, *args, **kwargs):
    """The outputs ``got`` equal ``reference(*args, **kwargs)`` within the multiple of the
    reference's rounding floor."""
    want = reference(*args, **kwargs)
    want = want if isinstance(want, (tuple, list)) else (want,)
    got = got if isinstance(got, (tuple, list)) else (got,)
    assert [np.shape(g) for g in got] == [np.shape(w) for w in want]
    assert_all_within_floor(got, want, floor_of(reference, *args, **kwargs),
                            what=getattr(reference, "__name__", "reference"))


def assert_mc(predicted, per_sample: np.ndarray, what: str):
    """``predicted`` equals the mean of ``per_sample`` (N, ...) within MC_NSE std errors."""
    predicted = np.asarray(predicted, float)
    est = per_sample.mean(axis=0)
    se = per_sample.std(axis=0, ddof=1) / np.sqrt(per_sample.shape[0])
    assert np.all(se > 0), f"{what}: degenerate samples"
    err = np.abs(predicted - est)
    assert np.all(err <= MC_NSE * se), (
        f"{what}: predicted {predicted}, Monte-Carlo {est} +- {se} (errors {err / se} se)"
    )


def products(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Per-sample centred products (N, p, q) whose mean is the sample cross-covariance."""
    Ac, Bc = A - A.mean(0), B - B.mean(0)
    return Ac[:, :, None] * Bc[:, None, :]


def mean_function(X, Y, H, Xq):
    """NumPy GP posterior mean (N, E) and latent variance (N, E) at query points Xq (N, D)."""
    n, D = X.shape
    E = Y.shape[1]
    mean = np.empty((Xq.shape[0], E))
    var = np.empty((Xq.shape[0], E))
    for a in range(E):
        il = np.exp(-H[:D, a])
        sf2 = np.exp(2 * H[D, a])
        K = sf2 * np.exp(-0.5 * (((X[:, None, :] - X[None, :, :]) * il) ** 2).sum(-1))
        K += np.exp(2 * H[D + 1, a]) * np.eye(n)
        iK = np.linalg.inv(K)
        kq = sf2 * np.exp(-0.5 * (((Xq[:, None, :] - X[None, :, :]) * il) ** 2).sum(-1))
        mean[:, a] = kq @ np.linalg.solve(K, Y[:, a])
        var[:, a] = sf2 - np.einsum("ij,jk,ik->i", kq, iK, kq)
    return mean, var


def squash(x, u_max):
    return u_max * (9 * np.sin(x) + np.sin(3 * x)) / 8


GP_SIZES = [(10, 1, 1), (15, 3, 2), (12, 2, 3), (8, 4, 1), (20, 1, 2)]


# ------------------------------------------------------------------ vs the reference
@pytest.mark.parametrize("model_uncertainty", [True, False], ids=["gp0", "gp2"])
@pytest.mark.parametrize("n,D,E", GP_SIZES)
@pytest.mark.parametrize("seed", [0, 1])
def test_gp_moments_match_reference(seed, n, D, E, model_uncertainty):
    X, Y, H, m, s = gp_case(seed, n, D, E)
    got = gp_moments(X, Y, H, m, s, model_uncertainty=model_uncertainty)
    assert [g.shape for g in got] == [(E,), (E, E), (D, E)]
    assert_matches(got, gp_moments_ref, X, Y, H, m, s, model_uncertainty=model_uncertainty)


@pytest.mark.parametrize("F,u_max", [(1, 2.5), (2, 1.0), (3, np.array([1.0, 4.0, 0.3]))])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_squash_moments_match_reference(seed, F, u_max):
    rng = np.random.default_rng(100 + seed)
    m = rng.normal(size=F)
    v = random_cov(rng, F, scale=0.5)
    got = squash_moments(m, v, u_max)
    assert [g.shape for g in got] == [(F,), (F, F), (F, F)]
    assert_matches(got, squash_moments_ref, m, v, u_max)


TRIG_CASES = [(1, [0]), (3, [0, 2]), (4, [1, 2, 3]), (3, [2, 0]), (5, [4])]


@pytest.mark.parametrize("D,angles", TRIG_CASES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_trig_moments_match_reference(seed, D, angles):
    rng = np.random.default_rng(200 + seed)
    m = 2.0 * rng.normal(size=D)
    v = random_cov(rng, D, scale=0.5)
    got = trig_moments(m, v, angles)
    A = len(angles)
    assert [g.shape for g in got] == [(2 * A,), (2 * A, 2 * A), (D, 2 * A)]
    assert_matches(got, trig_moments_ref, m, v, angles)


@pytest.mark.parametrize("D", [1, 2, 4])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_saturating_cost_moments_match_reference(seed, D):
    rng = np.random.default_rng(300 + seed)
    m = rng.normal(size=D)
    s = random_cov(rng, D, scale=0.3)
    z = rng.normal(size=D)
    B = rng.normal(size=(D, D))
    W = B @ B.T / D + 0.5 * np.eye(D)
    L, S = saturating_cost_moments(m, s, z, W)
    assert isinstance(L, float) and isinstance(S, float)
    assert_matches((L, S), saturating_cost_moments_ref, m, s, z, W)


def test_saturating_cost_variance_clamped_like_lossSat():
    # at the target with no spread the variance is exactly 0 (lossSat's 1e-12 clamp)
    D = 2
    args = (np.ones(D), 1e-9 * np.eye(D), np.ones(D), np.eye(D))
    L, S = saturating_cost_moments(*args)
    assert_matches((L, S), saturating_cost_moments_ref, *args)
    assert S == 0.0


@pytest.mark.parametrize(
    "call",
    [
        lambda m, s: squash_moments(m, s, [1.0, 2.0]),
        lambda m, s: trig_moments(m, s, [1]),
        lambda m, s: saturating_cost_moments(m, s, [0.1, 0.2], np.eye(2)),
        lambda m, s: gp_moments(np.eye(3, 2), np.ones((3, 1)), np.zeros((4, 1)), m, s),
    ],
    ids=["squash", "trig", "cost", "gp"],
)
def test_lists_and_columns_are_accepted(call):
    """PILCO passes means as D x 1 columns; lists must work as well as 1-D arrays."""
    m = [0.3, -0.2]
    s = [[0.2, 0.05], [0.05, 0.1]]
    want = call(np.array(m), np.array(s))
    for mm in (m, np.array(m)[:, None]):
        got = call(mm, s)
        for g, w in zip(got, want, strict=True):
            np.testing.assert_array_equal(g, w)


# --------------------------------------------------------------------- Monte-Carlo
@pytest.mark.parametrize("model_uncertainty", [True, False], ids=["gp0", "gp2"])
def test_gp_moments_monte_carlo(model_uncertainty):
    X, Y, H, m, s = gp_case(7, 15, 2, 2)
    M, S, V = gp_moments(X, Y, H, m, s, model_uncertainty=model_uncertainty)
    rng = np.random.default_rng(17)
    x = rng.multivariate_normal(m, s, size=MC_SAMPLES)
    f, latent_var = mean_function(X, Y, H, x)
    assert_mc(M, f, "mean")
    # law of total variance: Var f = Var E[f|x] + E Var[f|x]; independent GPs add no
    # posterior term to off-diagonal covariances
    per_sample = products(f, f)
    if model_uncertainty:
        idx = np.arange(f.shape[1])
        per_sample[:, idx, idx] += latent_var
        S_mean_fn = S
    else:
        S_mean_fn = S - GP2_JITTER * np.eye(S.shape[0])
    assert_mc(S_mean_fn, per_sample, "covariance")
    # cov[x, f] = s V
    assert_mc(s @ V, products(x, f), "input-output covariance")


@pytest.mark.parametrize("F,u_max", [(1, 2.0), (2, np.array([1.0, 3.0]))])
def test_squash_moments_monte_carlo(F, u_max):
    rng = np.random.default_rng(40 + F)
    m = rng.normal(size=F)
    v = random_cov(rng, F, scale=0.8)
    M, S, C = squash_moments(m, v, u_max)
    x = rng.multivariate_normal(m, v, size=MC_SAMPLES)
    u = squash(x, u_max)
    assert_mc(M, u, "mean")
    assert_mc(S, products(u, u), "covariance")
    assert_mc(v @ C, products(x, u), "input-output covariance")


@pytest.mark.parametrize("D,angles", [(1, [0]), (3, [0, 2])])
def test_trig_moments_monte_carlo(D, angles):
    rng = np.random.default_rng(50 + D)
    m = rng.normal(size=D)
    v = random_cov(rng, D, scale=0.8)
    M, V, C = trig_moments(m, v, angles)
    x = rng.multivariate_normal(m, v, size=MC_SAMPLES)
    y = np.stack([g(x[:, i]) for i in angles for g in (np.sin, np.cos)], axis=1)
    assert_mc(M, y, "mean")
    assert_mc(V, products(y, y), "covariance")
    assert_mc(v @ C, products(x, y), "input-output covariance")


@pytest.mark.parametrize("D", [1, 3])
def test_saturating_cost_monte_carlo(D):
    rng = np.random.default_rng(60 + D)
    m = rng.normal(size=D)
    s = random_cov(rng, D, scale=0.5)
    z = m + 0.5 * rng.normal(size=D)
    W = np.diag(rng.uniform(0.5, 2.0, size=D))
    L, S = saturating_cost_moments(m, s, z, W)
    x = rng.multivariate_normal(m, s, size=MC_SAMPLES)
    c = 1 - np.exp(-0.5 * np.einsum("ni,ij,nj->n", x - z, W, x - z))
    assert_mc(L, c, "mean")
    assert_mc(S, (c - c.mean()) ** 2, "variance")


# --------------------------------------------------------------- zero input variance
@pytest.mark.parametrize("model_uncertainty", [True, False], ids=["gp0", "gp2"])
@pytest.mark.parametrize("n,D,E", [(10, 1, 1), (15, 3, 2)])
def test_gp_zero_input_variance_is_plain_prediction(n, D, E, model_uncertainty):
    X, Y, H, m, _ = gp_case(3, n, D, E)
    zero = np.zeros((D, D))

    def library(X, Y, H, m):
        return gp_moments(X, Y, H, m, zero, model_uncertainty=model_uncertainty)

    def plain(X, Y, H, m):
        """Mean, variance (or gp2's jitter) and, for V = inv(s) cov[x, f] -> E[grad f]
        (Stein), the gradient of the mean function at m."""
        mean, var = mean_function(X, Y, H, m[None, :])
        S = np.diag(var[0]) if model_uncertainty else GP2_JITTER * np.eye(E)
        grad = np.empty((D, E))
        for a in range(E):
            il2 = np.exp(-2 * H[:D, a])
            k = np.exp(2 * H[D, a] - 0.5 * (((X - m) ** 2) * il2).sum(1))
            beta = np.linalg.solve(
                np.exp(2 * H[D, a]) * np.exp(-0.5 * (((X[:, None] - X[None]) ** 2) * il2
                                                     ).sum(-1))
                + np.exp(2 * H[D + 1, a]) * np.eye(n),
                Y[:, a],
            )
            grad[:, a] = il2 * ((X - m) * (k * beta)[:, None]).sum(0)
        return mean[0], S, grad

    assert_agree(library, plain, X, Y, H, m, what="M, S, V")
    # the reference's deterministic predictor agrees too
    assert_agree(lambda *a: gp_predict_ref(*a), lambda *a: [v[0] for v in mean_function(
        *a[:3], a[3][None, :])], X, Y, H, m, what="gp_predict_ref")


def test_squash_trig_cost_zero_input_variance_are_plain_functions():
    m = np.array([0.4, -1.3, 2.0])
    zero = np.zeros((3, 3))
    u_max = np.array([1.0, 2.0, 0.5])

    def plain_squash(m, u_max):
        dsquash = u_max * (9 * np.cos(m) + 3 * np.cos(3 * m)) / 8
        return squash(m, u_max), zero, np.diag(dsquash)

    assert_agree(lambda m, u: squash_moments(m, zero, u), plain_squash, m, u_max,
                 what="squash")

    def plain_trig(m):
        C = np.zeros((3, 4))
        C[0, :2] = [np.cos(m[0]), -np.sin(m[0])]
        C[2, 2:] = [np.cos(m[2]), -np.sin(m[2])]
        return [np.sin(m[0]), np.cos(m[0]), np.sin(m[2]), np.cos(m[2])], np.zeros((4, 4)), C

    assert_agree(lambda m: trig_moments(m, zero, [0, 2]), plain_trig, m, what="trig")

    z = np.array([0.1, 0.2, 0.3])
    W = np.diag([1.0, 2.0, 3.0])
    assert_agree(lambda m, z, W: saturating_cost_moments(m, zero, z, W),
                 lambda m, z, W: (1 - np.exp(-0.5 * (m - z) @ W @ (m - z)), 0.0), m, z, W,
                 what="cost")
    assert saturating_cost_moments(m, zero, z, W)[1] == 0.0


# ----------------------------------------------------------------- PSD (hypothesis)
def assert_sym_psd(covariances, *args, what: tuple[str, ...]):
    """Each matrix of ``covariances(*args)`` is symmetric within the multiple of its
    rounding floor, and its eigenvalues are above minus that multiple of ``dim`` floors
    (rounding moves an eigenvalue by at most ``||dA||_2 <= dim max |dA_ij|``, Weyl)."""
    mats = [np.asarray(A, float) for A in covariances(*args)]
    for A, floor, name in zip(mats, floor_of(covariances, *args), what, strict=True):
        assert_within_floor(A, A.T, floor, what=f"{name}: symmetry")
        lo = np.linalg.eigvalsh((A + A.T) / 2).min()
        assert lo >= -MULTIPLE * A.shape[0] * floor, f"{name}: min eigenvalue {lo}"


@settings(max_examples=25, deadline=None, derandomize=True, database=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 10),
    D=st.integers(1, 3),
    E=st.integers(1, 3),
    model_uncertainty=st.booleans(),
    s_scale=st.floats(1e-3, 3.0),
)
def test_gp_covariances_symmetric_psd(seed, n, D, E, model_uncertainty, s_scale):
    X, Y, H, m, _ = gp_case(seed, n, D, E)
    s = random_cov(np.random.default_rng(seed + 1), D, scale=s_scale)

    def covariances(X, Y, H, m, s):
        M, S, V = gp_moments(X, Y, H, m, s, model_uncertainty=model_uncertainty)
        return S, np.block([[s, s @ V], [(s @ V).T, S]])

    assert_sym_psd(covariances, X, Y, H, m, s, what=("S", "joint covariance of (x, f)"))


@settings(max_examples=25, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 2**31 - 1), D=st.integers(1, 4), v_scale=st.floats(1e-3, 5.0))
def test_squash_and_trig_covariances_symmetric_psd(seed, D, v_scale):
    rng = np.random.default_rng(seed)
    m = 2 * rng.normal(size=D)
    v = random_cov(rng, D, scale=v_scale)

    def joint(moments):
        def covariances(m, v, *rest):
            _, S, C = moments(m, v, *rest)
            return S, np.block([[v, v @ C], [(v @ C).T, S]])
        return covariances

    u_max = rng.uniform(0.5, 3.0, size=D)
    assert_sym_psd(joint(squash_moments), m, v, u_max, what=("squash S", "joint of (x, u)"))
    angles = sorted(rng.choice(D, size=rng.integers(1, D + 1), replace=False).tolist())
    assert_sym_psd(joint(trig_moments), m, v, angles, what=("trig V", "joint of (x, trig x)"))


# ------------------------------------------------------------ gradients vs FD
def _flat(outs) -> np.ndarray:
    return np.concatenate([np.ravel(np.asarray(o, float), order="F") for o in outs])


def _check_jacobian(numeric, symbolic, m0, s0, h=1e-5):
    """CasADi Jacobian of ``symbolic(m, s)`` (MX) vs central FD of ``numeric(m, s)``.

    ``s`` is treated as symmetric: its (i, j) and (j, i) entries move together, so the FD
    derivative is compared with the sum of the two partial derivatives.
    """
    D = m0.size
    m = ca.MX.sym("m", D)
    s = ca.MX.sym("s", D, D)
    y = ca.vertcat(*[ca.vec(o) for o in symbolic(m, s)])
    J_fun = ca.Function("J", [m, s], [y, ca.jacobian(y, ca.vertcat(m, ca.vec(s)))])
    y0, J = (np.array(a) for a in J_fun(m0, s0))
    assert_within_floor(y0.ravel(), _flat(numeric(m0, s0)),
                        floor_of(lambda *a: _flat(numeric(*a)), m0, s0)[0], what="values")
    scale = max(1.0, np.max(np.abs(J)))
    for i in range(D):
        e = np.zeros(D)
        e[i] = h
        fd = (_flat(numeric(m0 + e, s0)) - _flat(numeric(m0 - e, s0))) / (2 * h)
        np.testing.assert_allclose(J[:, i], fd, rtol=1e-6, atol=1e-7 * scale)
    for i in range(D):
        for j in range(i + 1):
            E_ = np.zeros((D, D))
            E_[i, j] = E_[j, i] = h
            fd = (_flat(numeric(m0, s0 + E_)) - _flat(numeric(m0, s0 - E_))) / (2 * h)
            cols = {D + i + j * D, D + j + i * D}  # column-major vec(s)
            ad = sum(J[:, c] for c in cols)
            np.testing.assert_allclose(ad, fd, rtol=1e-6, atol=1e-7 * scale)


@pytest.mark.parametrize("model_uncertainty", [True, False], ids=["gp0", "gp2"])
@pytest.mark.parametrize("D,E", [(1, 1), (3, 2)])
def test_gp_gradients_match_finite_differences(D, E, model_uncertainty):
    X, Y, H, m, s = gp_case(11, 8, D, E)

    def f(mm, ss):
        return gp_moments(X, Y, H, mm, ss, model_uncertainty=model_uncertainty)

    _check_jacobian(f, f, m, s)


@pytest.mark.parametrize("which", ["squash", "trig", "cost"])
def test_other_gradients_match_finite_differences(which):
    rng = np.random.default_rng(5)
    D = 3
    m0 = rng.normal(size=D)
    s0 = random_cov(rng, D, scale=0.5)
    z, W = rng.normal(size=D), np.diag([1.0, 0.5, 2.0])
    f = {
        "squash": lambda mm, ss: squash_moments(mm, ss, np.array([1.0, 2.0, 0.5])),
        "trig": lambda mm, ss: trig_moments(mm, ss, [0, 2]),
        "cost": lambda mm, ss: saturating_cost_moments(mm, ss, z, W),
    }[which]
    _check_jacobian(f, f, m0, s0)


# ------------------------------------------------------- numbers == SX == MX, save/load
CALLS = {
    "gp0": lambda X, Y, H, m, s: gp_moments(X, Y, H, m, s, model_uncertainty=True),
    "gp2": lambda X, Y, H, m, s: gp_moments(X, Y, H, m, s, model_uncertainty=False),
    "squash": lambda X, Y, H, m, s: squash_moments(m, s, 1.5),
    "trig": lambda X, Y, H, m, s: trig_moments(m, s, [0, 2]),
    "cost": lambda X, Y, H, m, s: saturating_cost_moments(m, s, np.ones(3), np.eye(3)),
}


@pytest.mark.parametrize("sym", [ca.SX, ca.MX], ids=["SX", "MX"])
@pytest.mark.parametrize("which", list(CALLS))
def test_numbers_sx_mx_agree(which, sym):
    X, Y, H, m0, s0 = gp_case(21, 10, 3, 2)
    call = CALLS[which]
    want = call(X, Y, H, m0, s0)
    m, s = sym.sym("m", 3), sym.sym("s", 3, 3)
    outs = call(X, Y, H, m, s)
    assert all(isinstance(o, sym) for o in outs)
    got = ca.Function("f", [m, s], list(outs))(m0, s0)
    got = got if isinstance(got, tuple) else (got,)
    got = [np.array(g).reshape(np.shape(w)) for g, w in zip(got, want, strict=True)]
    assert_matches(got, call, X, Y, H, m0, s0)  # the numeric call's floor


@pytest.mark.parametrize("model_uncertainty", [True, False], ids=["gp0", "gp2"])
@pytest.mark.parametrize("sym", [ca.SX, ca.MX], ids=["SX", "MX"])
def test_symbolic_training_data_agrees(sym, model_uncertainty):
    n, D, E = 5, 2, 2
    X0, Y0, H0, m0, s0 = gp_case(31, n, D, E)
    want = gp_moments(X0, Y0, H0, m0, s0, model_uncertainty=model_uncertainty)
    X, Y, H = sym.sym("X", n, D), sym.sym("Y", n, E), sym.sym("H", D + 2, E)
    m, s = sym.sym("m", D), sym.sym("s", D, D)
    outs = gp_moments(X, Y, H, m, s, model_uncertainty=model_uncertainty)
    got = ca.Function("f", [X, Y, H, m, s], list(outs))(X0, Y0, H0, m0, s0)
    got = [np.array(g).reshape(w.shape) for g, w in zip(got, want, strict=True)]
    # the symbolic path inverts K directly instead of by Cholesky: the numeric call's
    # floor, with the data moved by an ulp, carries the conditioning of K
    assert_matches(got, lambda *a: gp_moments(*a, model_uncertainty=model_uncertainty),
                   X0, Y0, H0, m0, s0)


def test_function_save_load_round_trip(tmp_path):
    X, Y, H, m0, s0 = gp_case(41, 12, 3, 2)
    m, s = ca.MX.sym("m", 3), ca.MX.sym("s", 3, 3)
    f = ca.Function("gp", [m, s], list(gp_moments(X, Y, H, m, s)))
    path = str(tmp_path / "gp.casadi")
    f.save(path)
    g = ca.Function.load(path)
    for a, b in zip(f(m0, s0), g(m0, s0), strict=True):
        np.testing.assert_array_equal(np.array(a), np.array(b))
    want = gp_moments(X, Y, H, m0, s0)
    got = [np.array(a).reshape(w.shape) for a, w in zip(g(m0, s0), want, strict=True)]
    assert_matches(got, gp_moments, X, Y, H, m0, s0)


# ---------------------------------------------------------------------- stale cache
def test_changed_data_changes_prediction_and_back():
    X, Y, H, m, s = gp_case(51, 12, 2, 2)
    before = gp_moments(X, Y, H, m, s)
    Y2 = Y.copy()
    Y2[4, 1] += 1.0
    changed = gp_moments(X, Y2, H, m, s)
    assert not np.allclose(changed[0], before[0], rtol=1e-6, atol=0)
    assert_matches(changed, gp_moments_ref, X, Y2, H, m, s)
    again = gp_moments(X, Y, H, m, s)
    for a, b in zip(again, before, strict=True):
        np.testing.assert_array_equal(a, b)


# ----------------------------------------------------------------------- bad input
def test_nan_target_raises_data_error_naming_the_row():
    X, Y, H, m, s = gp_case(61, 8, 2, 2)
    Y[5, 1] = np.nan
    with pytest.raises(DataError, match=r"targets.*rows \[5\]"):
        gp_moments(X, Y, H, m, s)


@pytest.mark.parametrize(
    "bad",
    [
        {"X": np.zeros((8, 2, 1))},  # inputs not a matrix
        {"Y": np.zeros((7, 2))},  # targets with a different number of points
        {"H": np.zeros((3, 2))},  # log_hyp not (D+2, E)
        {"m": np.zeros(3)},  # mean of the wrong length
        {"s": np.eye(3)},  # covariance of the wrong size
    ],
    ids=["inputs", "targets", "log_hyp", "m", "s"],
)
def test_wrong_shapes_raise_data_error(bad):
    X, Y, H, m, s = gp_case(71, 8, 2, 2)
    args = {"X": X, "Y": Y, "H": H, "m": m, "s": s} | bad
    with pytest.raises(DataError):
        gp_moments(args["X"], args["Y"], args["H"], args["m"], args["s"])


@pytest.mark.parametrize(
    "call",
    [
        lambda: squash_moments(np.zeros(2), np.eye(3), 1.0),
        lambda: trig_moments(np.zeros(2), np.eye(2), [2]),
        lambda: trig_moments(np.zeros(2), np.eye(3), [0]),
        lambda: saturating_cost_moments(np.zeros(2), np.eye(2), np.zeros(3), np.eye(2)),
        lambda: squash_moments(np.array([0.0, np.nan]), np.eye(2), 1.0),
    ],
    ids=["squash-v", "trig-index", "trig-v", "cost-target", "squash-nan"],
)
def test_other_bad_input_raises_data_error(call):
    with pytest.raises(DataError):
        call()


@pytest.mark.parametrize(
    "call",
    [
        lambda m, s: gp_moments(np.eye(3, 2), np.ones((3, 1)), np.zeros((4, 1)), m, s),
        lambda m, s: squash_moments(m, s, 1.0),
        lambda m, s: trig_moments(m, s, [0]),
        lambda m, s: saturating_cost_moments(m, s, np.zeros(2), np.eye(2)),
    ],
    ids=["gp", "squash", "trig", "cost"],
)
def test_mixing_sx_and_mx_raises_type_error(call):
    with pytest.raises(TypeError):
        call(ca.SX.sym("m", 2), ca.MX.sym("s", 2, 2))


def test_pair_sum_path_matches_plain_graph_with_numeric_and_symbolic_weights():
    """gp_moments_graph through a pair kernel (here the pure-MX reduction of
    tk_casadi.native.pairsum) equals the plain graph, with weights given as numbers or as
    MX symbols bound later."""
    import casadi as ca

    from tk_casadi.gp import posterior
    from tk_casadi.moments import gp_moments_graph, pair_weights
    from tk_casadi.native.pairsum import pair_sum_mx

    rng = np.random.default_rng(11)
    n, D, E = 15, 3, 2
    X = rng.normal(size=(n, D))
    Y = np.sin(X @ rng.normal(size=(D, E)))
    H = np.vstack([np.zeros((D, E)), np.zeros((1, E)), -2 * np.ones((1, E))])
    post = posterior(X, Y, H)
    m = ca.MX.sym("m", D)
    s = ca.MX.sym("s", D, D)
    args = [ca.DM(X), ca.DM(post.beta), [ca.DM(post.iK[a]) for a in range(E)], ca.DM(H), m, s]
    W = pair_weights(post.beta, post.iK, True)
    numeric = ca.Function("num", [m, s], list(gp_moments_graph(
        *args, True, pair_sum=pair_sum_mx, weights=W)))
    Wsym = {k: ca.MX.sym(f"W{k}", n, n) for k in W}
    symbolic = ca.Function("sym", [m, s, *Wsym.values()], list(gp_moments_graph(
        *args, True, pair_sum=pair_sum_mx, weights=Wsym)))
    mv = rng.normal(size=D) * 0.3
    A = rng.normal(size=(D, D))
    sv = 0.1 * A @ A.T

    def plain_outputs(X, beta, iK, H, mv, sv):  # the plain graph, built for these data
        args = [ca.DM(X), ca.DM(beta), [ca.DM(k) for k in iK], ca.DM(H), m, s]
        return [np.array(o) for o in ca.Function("plain", [m, s], list(
            gp_moments_graph(*args, True)))(mv, sv)]

    data = (X, post.beta, post.iK, H, mv, sv)
    floors = floor_of(plain_outputs, *data)
    for got in (numeric(mv, sv), symbolic(mv, sv, *[W[k] for k in Wsym])):
        assert_all_within_floor([np.array(g) for g in got], plain_outputs(*data), floors,
                                what="M, S, V")


_BAD_COVARIANCES = [
    (-2 * np.eye(2), "not positive semi-definite"),
    (np.array([[1.0, 0.2], [0.0, 1.0]]), "not symmetric"),
    (np.array([[1.0, 2.0], [2.0, 1.0]]), "not positive semi-definite"),
    (np.array([[np.nan, 0.0], [0.0, 1.0]]), "non-finite"),
]


@pytest.mark.parametrize("S, match", _BAD_COVARIANCES)
@pytest.mark.parametrize("which", ["gp", "squash", "trig", "cost_s", "cost_W"])
def test_numeric_entry_points_reject_invalid_covariances(which, S, match):
    """Negative, asymmetric or indefinite covariances used to give negative variances,
    costs outside [0, 1] or NaN; each entry point now names the bad argument."""
    rng = np.random.default_rng(0)
    X = rng.standard_normal((8, 2))
    Y = np.sin(X[:, :1])
    H = np.array([[0.0], [0.0], [0.0], [-2.0]])
    m = np.zeros(2)
    calls = {
        "gp": (lambda: gp_moments(X, Y, H, m, S), "s"),
        "squash": (lambda: squash_moments(m, S, 1.0), "v"),
        "trig": (lambda: trig_moments(m, S, [0]), "v"),
        "cost_s": (lambda: saturating_cost_moments(m, S, m, np.eye(2)), "s"),
        "cost_W": (lambda: saturating_cost_moments(m, np.eye(2), m, S), "W"),
    }
    fn, name = calls[which]
    with pytest.raises(DataError, match=f"^{name} .*{match}|^{name} has"):
        fn()


def test_symbolic_covariances_are_not_checked():
    """A graph cannot know the values its symbols will take: symbolic arguments pass."""
    s = ca.MX.sym("s", 2, 2)
    M, S, C = squash_moments(np.zeros(2), s, 1.0)
    assert isinstance(S, ca.MX)
