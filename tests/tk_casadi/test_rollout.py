"""Tests of :mod:`tk_casadi.rollout`: the Gaussian propagation through policy and GP.

Set-up (:mod:`tests.tk_casadi.rollout_cases`): a GP fitted on 40 noisy cart-pole
transitions, an RBF policy with 4 basis functions, horizons of 5-8 steps.

Tolerances and why:

* CasADi vs the independent NumPy rollout (``tests.reference.numpy_rollout``), with and without
  the compiled GP-moments routine, and that routine vs pure MX: within
  :data:`~tests.reference.rounding.MULTIPLE` times the rounding floor of the reference,
  measured here by evaluating it again with the training points reordered and every number
  moved by an ulp (:mod:`tests.reference.rounding`). The GP covariance is a small
  difference of large sums (``beta^T Q beta`` and ``alpha^2 - tr(iK Q)``, with ``|beta|``
  up to ~90 and ``kappa(K) ~ 1e3`` here): the floors are ~1e-9 relative for the horizon's
  means and variances, and the compiled routine (``-ffast-math``, CPU-dependent vector
  width) lands within 1-3 floors of NumPy on the builds measured; a formula error shows
  up at O(1), a relative change of 1e-6 in the model's weights at ~100 floors or more.
* Monte-Carlo (1e5 samples): within 5 standard errors
  estimated from the samples. One step is exact moment matching only when the GP input
  ``[z, u]`` is Gaussian: no angles and a constant action. With the angle's (sin, cos) and
  a state-dependent policy the GP sees a non-Gaussian input that moment matching treats as
  Gaussian; that error shrinks faster with the input variance than the MC error does, so
  the full case is run at a state std of 0.02 (the same check at std 0.1 is off by 13
  standard errors, at 0.07 by 5.6). Over a horizon the same holds step after step, so the
  multi-step check uses a gentle policy, std 0.02, 5 steps and a near-noise-free GP (at std
  0.05 step 4 is off by 5.3).
* Gradient vs central differences: the return carries ~1e-10 of rounding noise (above), so
  Richardson-extrapolated central differences with ``h = 2e-3`` (truncation O(h^4), noise
  ~1e-7); tolerance ``1e-6`` of the largest component, plus ``rtol = 1e-5``.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import models
from tests.reference.numpy_rollout import np_expected_return, np_step
from tests.reference.rounding import (
    MULTIPLE,
    assert_all_within_floor,
    assert_within_floor,
    floor_of,
    floor_with_data,
)
from tests.tk_casadi.rollout_cases import (
    M0,
    S0,
    STATE_DIM,
    action_np,
    assert_mc,
    cartpole_data,
    cartpole_model,
    cartpole_spec,
    cov_samples,
    near_deterministic_model,
    rbf_policy,
    rbf_theta,
)
from tk_casadi.native.fused_moments import compiled_gp_moments
from tk_casadi.plant import augment_angles
from tk_casadi.policy import LinearPolicy, LinearPolicyParams
from tk_casadi.rollout import (
    DynamicsData,
    RolloutSpec,
    augmented_inputs,
    build_return_function,
    build_step_function,
)


def np_step_outputs(data, policy, spec, theta, m, s):
    """NumPy's next mean and covariance and the expected reward of one step."""
    m1, s1 = np_step(data, policy, spec, theta, m, s)
    r1, _ = np_expected_return(data, policy, spec, theta, m, s)  # horizon 1
    return m1, s1, r1


def np_horizon_outputs(data, policy, spec, theta, m, s):
    """NumPy's return, means (H, D) and variances (H, D) over the horizon."""
    J, means = np_expected_return(data, policy, spec, theta, m, s)
    variances, mt, st_ = [], m, s
    for _ in range(spec.horizon):
        mt, st_ = np_step(data, policy, spec, theta, mt, st_)
        variances.append(np.diag(st_))
    return J, means, np.array(variances)


def linear_policy(theta_seed: int | None, angles=(2,)):
    """A linear policy on ``z[model_inputs]``; constant (``W = 0``) without a seed."""
    d = len(cartpole_spec(1, angles).model_inputs)
    policy = LinearPolicy.for_bounds(d, [-1.0], [1.0])
    if theta_seed is None:
        params = LinearPolicyParams(W=np.zeros((1, d)), b=np.array([0.7]))
    else:
        params = LinearPolicyParams(W=np.random.default_rng(theta_seed).normal(size=(1, d)),
                                    b=np.array([0.2]))
    return policy, policy.flatten(params)


def setup(name: str):
    """``(data, policy, theta, angles)`` of a named case."""
    if name == "angle+rbf":
        policy = rbf_policy(4)
        return cartpole_data(), policy, rbf_theta(policy, 1), (2,)
    if name == "angle+linear":
        return (cartpole_data(),) + linear_policy(3) + ((2,),)
    if name == "no angle+rbf":
        policy = rbf_policy(4, angles=())
        return cartpole_data(()), policy, rbf_theta(policy, 2, angles=()), ()
    raise KeyError(name)


def initial_distribution(which: str):
    if which == "initial":
        return M0, S0
    A = np.random.default_rng(11).normal(size=(STATE_DIM, STATE_DIM))
    return np.array([0.2, -0.3, 0.1, 0.5]), 0.05 * A @ A.T


def step_numbers(step, m, s, theta):
    m1, s1, r1 = step(m, s, theta)
    return np.array(m1).reshape(-1), np.array(s1), float(r1)


@pytest.fixture(scope="module")
def kernel_available():
    data = cartpole_data()
    if compiled_gp_moments(data.inputs, data.beta, data.iK) is None:
        pytest.skip("the compiled GP-moments routine is unavailable here")


# ------------------------------------------------------------ CasADi == NumPy
@pytest.mark.parametrize("use_kernel", [True, False])
@pytest.mark.parametrize("which", ["initial", "correlated"])
@pytest.mark.parametrize("case", ["angle+rbf", "angle+linear", "no angle+rbf"])
def test_step_matches_numpy_reference(case, which, use_kernel):
    data, policy, theta, angles = setup(case)
    spec = cartpole_spec(1, angles)
    m, s = initial_distribution(which)
    got = step_numbers(build_step_function(data, policy, spec, use_kernel), m, s, theta)
    args = (policy, spec, theta, m, s)
    assert_all_within_floor(got, np_step_outputs(data, *args),
                            floor_with_data(np_step_outputs, data, *args), what="m, s, r")


@pytest.mark.parametrize("use_kernel", [True, False])
@pytest.mark.parametrize("which", ["initial", "correlated"])
def test_return_matches_numpy_reference(which, use_kernel):
    data, policy, theta, angles = setup("angle+rbf")
    spec = cartpole_spec(6, angles)
    m, s = initial_distribution(which)
    J, means, variances = build_return_function(data, policy, spec, use_kernel=use_kernel)(
        theta, m, s)
    args = (policy, spec, theta, m, s)
    assert_all_within_floor([float(J), np.array(means).T, np.array(variances).T],
                            np_horizon_outputs(data, *args),
                            floor_with_data(np_horizon_outputs, data, *args),
                            what="J, means, variances")


def test_kernel_graph_equals_pure_mx(kernel_available):
    data, policy, theta, angles = setup("angle+rbf")
    spec = cartpole_spec(5, angles)
    m, s = initial_distribution("correlated")
    th = ca.MX.sym("theta", policy.n_params)

    def outputs(data, theta, m, s, use_kernel=False):
        J, _, variances = build_return_function(data, policy, spec, use_kernel=use_kernel)(
            th, m, s)
        fn = ca.Function("f", [th], [J, variances, ca.gradient(J, th)])
        return [np.array(v) for v in fn(theta)]

    # the pure-MX graph's own floor: its data and inputs moved by an ulp, points reordered
    assert_all_within_floor(outputs(data, theta, m, s, use_kernel=True),
                            outputs(data, theta, m, s),
                            floor_with_data(outputs, data, theta, m, s),
                            what="J, variances, gradient")


def test_step_function_interface():
    data, policy, theta, angles = setup("angle+rbf")
    step = build_step_function(data, policy, cartpole_spec(1, angles), use_kernel=False)
    assert step.name_in() == ["m", "s", "theta"]
    assert step.name_out() == ["m_next", "s_next", "r_next"]
    # pure MX: serialisable and identical after a round trip
    again = ca.Function.deserialize(step.serialize())
    m, s = initial_distribution("correlated")
    for a, b in zip(step_numbers(step, m, s, theta), step_numbers(again, m, s, theta),
                    strict=True):
        np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------- Monte-Carlo
def mc_transition(model, policy, theta, spec, X, rng=None):
    """One step of the process the rollout approximates, for samples X (N, D):
    ``x' = x + mu(z, u) [+ eps]`` with ``u`` the deterministic policy and ``eps`` the GP's
    latent std times N(0, I) when ``rng`` is given. Also returns the latent variances."""
    Z = augmented_inputs(spec, X)
    U = action_np(policy, theta, Z)
    mu, var = model.predict(np.hstack([Z, U]))
    Xn = X + mu
    if rng is not None:
        Xn = Xn + np.sqrt(var) * rng.standard_normal(Xn.shape)
    return Xn, var


@pytest.mark.parametrize(("case", "std"), [("exact", 0.2), ("angle+rbf", 0.02)])
def test_one_step_moments_match_monte_carlo(case, std):
    """Mean: ``E[x + mu(x)]``; covariance by the law of total variance:
    ``Cov[x + mu(x)] + diag E[sigma^2(x)]`` (latent variance, independent outputs)."""
    if case == "exact":  # Gaussian GP input: no angles, constant action
        angles = ()
        model = cartpole_model(())
        policy, theta = linear_policy(None, angles)
    else:
        angles = (2,)
        model = cartpole_model()
        policy = rbf_policy(4)
        theta = rbf_theta(policy, 1)
    spec = cartpole_spec(1, angles)
    m = np.array([0.1, -0.2, 0.05, 0.3])
    s = std**2 * (np.eye(STATE_DIM) + 0.3 * np.ones((STATE_DIM, STATE_DIM)))
    step = build_step_function(DynamicsData.from_model(model), policy, spec)
    m1, s1, _ = step_numbers(step, m, s, theta)
    X = np.random.default_rng(21).multivariate_normal(m, s, size=100_000)
    Y, var = mc_transition(model, policy, theta, spec, X)
    assert_mc(m1, Y, "next-state mean")
    assert_mc(s1, cov_samples(Y) + var[:, :, None] * np.eye(STATE_DIM), "next-state covariance")


def test_horizon_means_match_monte_carlo():
    model = near_deterministic_model()
    policy = rbf_policy(4)
    theta = rbf_theta(policy, 1, target_scale=0.1)
    H, N = 5, 100_000
    spec = cartpole_spec(H)
    s0 = 0.02**2 * np.eye(STATE_DIM)
    R = build_return_function(DynamicsData.from_model(model), policy, spec)
    _, means, _ = R(theta, M0, s0)
    means = np.array(means)
    rng = np.random.default_rng(31)
    X = rng.multivariate_normal(M0, s0, size=N)
    moved = 0.0
    for t in range(H):
        X, _ = mc_transition(model, policy, theta, spec, X, rng)
        assert_mc(means[:, t], X, f"mean at step {t + 1}")
        moved = max(moved, float(np.max(np.abs(means[:, t] - M0))))
    assert moved > 0.1  # the check is not about a state that stays put


def test_horizon_covariances_match_monte_carlo():
    """The full state covariance at every step of the horizon, against the sample
    covariance of trajectories of the process the rollout approximates: GP posterior mean
    plus its latent noise, and the RBF policy's unsquashed action plus PILCO gp2's
    ``GP2_JITTER`` variance (which the policy moments add; at this input std it is a
    visible part of the action's variance). The step function's covariances are those
    of the return function (its diagonal, exactly).

    Why std 0.005 (measured with N = 1e5): moment matching's error in the covariances
    grows with the input spread (with a noise std of 1e-3, the worst entry at std 0.02 was
    11-12 standard errors at step 5, at 0.01 3.5-6.5, over 5 sample seeds each), while at
    0.005 the worst of the 50 entries over 5 steps is 1.4-3.1 standard errors over 12
    sample seeds (noise std 1e-2, :func:`near_deterministic_model`), the spread of pure
    Monte-Carlo noise.
    The covariance grows 100-fold over the horizon, through the propagated and the
    latent-variance terms alike."""
    from tests.tk_casadi.rollout_cases import squash_np, unsquashed_action_np
    from tk_casadi.gp.moment_matching import GP2_JITTER

    model = near_deterministic_model()
    policy = rbf_policy(4)
    theta = rbf_theta(policy, 1, target_scale=0.1)
    H, N = 5, 100_000
    s0 = 0.005**2 * np.eye(STATE_DIM)
    data = DynamicsData.from_model(model)
    _, means, variances = build_return_function(data, policy, cartpole_spec(H))(theta, M0, s0)
    means, variances = np.array(means), np.array(variances)
    spec = cartpole_spec(1)
    step = build_step_function(data, policy, spec)
    rng = np.random.default_rng(31)
    X = rng.multivariate_normal(M0, s0, size=N)
    m, s = M0, s0
    for t in range(H):
        m, s, _ = step_numbers(step, m, s, theta)
        np.testing.assert_array_equal(m, means[:, t])
        np.testing.assert_array_equal(np.diag(s), variances[:, t])
        Z = augmented_inputs(spec, X)
        A = unsquashed_action_np(policy, theta, Z)
        A = A + np.sqrt(GP2_JITTER) * rng.standard_normal(A.shape)
        mu, var = model.predict(np.hstack([Z, squash_np(A, policy.u_max, policy.u_offset)]))
        X = X + mu + np.sqrt(var) * rng.standard_normal(X.shape)
        assert_mc(m, X, f"mean at step {t + 1}")
        assert_mc(s, cov_samples(X), f"covariance at step {t + 1}")
    assert np.abs(s - np.diag(np.diag(s))).max() > 0.1 * np.abs(s).max()  # correlated
    assert np.abs(s).max() > 50 * s0.max()


def test_expected_rewards_and_return_match_monte_carlo():
    """The return is scored at the predicted states x_1..x_H, each E[r(x_t)] agrees with
    the mean reward over sampled trajectories (GP posterior mean plus its latent noise,
    step after step), and J is their sum. This is the independent check of *which* states
    are scored: the NumPy rollout mirrors the CasADi one, so an off-by-one (x_0..x_{H-1})
    would pass every comparison between the two. Here it is off by many standard errors
    (asserted below): the reward is on the cart position, which moves steadily towards the
    reward's peak at the last predicted position.
    """
    model = near_deterministic_model()
    policy = rbf_policy(4)
    theta = rbf_theta(policy, 1, target_scale=0.1)
    H, N = 5, 100_000
    s0 = 0.02**2 * np.eye(STATE_DIM)
    base = cartpole_spec(H)
    data = DynamicsData.from_model(model)
    means = np.array(build_return_function(data, policy, base)(theta, M0, s0)[1])
    target = means[:, -1]  # a reward on the cart position, peaked where it is at step H
    W = np.zeros((6, 6))
    W[0, 0] = 1 / 0.05**2
    spec = RolloutSpec(state_dim=STATE_DIM, angle_indices=base.angle_indices, horizon=H,
                       reward_W=W, reward_target=augment_angles(target, base.angle_indices))
    step = build_step_function(data, policy, spec)
    m, s, r_pred = M0, s0, []
    for _ in range(H):
        m, s, r = step_numbers(step, m, s, theta)
        r_pred.append(r)
    J_fn = build_return_function(data, policy, spec)
    J = float(J_fn(theta, M0, s0)[0])
    # step by step or in one graph: the same sums, rounded alike up to the return's floor
    assert_within_floor(J, sum(r_pred), floor_of(lambda *a: float(J_fn(*a)[0]), theta, M0,
                                                 s0)[0], what="J vs the sum of E[r_t]")

    def reward(X):
        dz = augment_angles(X, spec.angle_indices) - spec.reward_target
        return np.exp(-0.5 * np.einsum("ni,ij,nj->n", dz, spec.reward_W, dz))

    rng = np.random.default_rng(41)
    X = rng.multivariate_normal(M0, s0, size=N)
    R = [reward(X)]  # r(x_0), for the off-by-one comparison only
    for _ in range(H):
        X, _ = mc_transition(model, policy, theta, spec, X, rng)
        R.append(reward(X))
    R = np.array(R).T  # (N, H + 1)
    # moment matching treats the non-Gaussian state as Gaussian: measured 5.1 standard
    # errors (0.5 % of the reward) at step 3 with this seed, so 8 here; the off-by-one
    # reading is off by more than 50
    assert_mc(r_pred, R[:, 1:], "expected reward per step", nse=8.0)
    assert_mc(J, R[:, 1:].sum(1), "expected return", nse=8.0)
    assert np.ptp(r_pred) > 0.2  # rewards that tell the steps apart
    se = R[:, :-1].std(0, ddof=1) / np.sqrt(N)
    off_by_one = np.abs(np.array(r_pred) - R[:, :-1].mean(0)) / se
    assert off_by_one.max() > 50, off_by_one


@pytest.mark.parametrize("use_kernel", [True, False])
def test_precomputed_policy_weights_give_the_same_return_and_gradient(use_kernel):
    """precompute_policy computes the RBF weights once per return: the same return (the
    same operations on the same numbers), the gradient equal to rounding (its adjoint
    sums over the steps in another order; 2e-13 relative measured at n = 40-240), one
    N x N solve in the graph instead of H (issue 22)."""
    data, policy, theta, angles = setup("angle+rbf")
    spec = cartpole_spec(6, angles)
    m, s = initial_distribution("correlated")
    th = ca.MX.sym("theta", policy.n_params)
    outs, sizes, fns = [], [], []
    for pre in (False, True):
        R = build_return_function(data, policy, spec, use_kernel=use_kernel,
                                  precompute_policy=pre)
        J, means, variances = R(th, m, s)
        fn = ca.Function("f", [th], [J, means, variances, ca.gradient(J, th)])
        outs.append([np.array(v) for v in fn(theta)])
        fns.append(fn)
        sizes.append(R.n_instructions())
    (J0, M0_, V0, g0), (J1, M1, V1, g1) = outs
    assert J1 == J0 and np.array_equal(M1, M0_) and np.array_equal(V1, V0)
    # the gradient: within the rounding floor of the per-step graph's own gradient
    floor = floor_of(lambda t: np.array(fns[0](t)[3]), theta)[0]
    assert_within_floor(g1, g0, floor, what="gradient with the weights precomputed")
    assert np.max(np.abs(g0)) > 1e-2
    assert sizes[1] < sizes[0]
    # the linear policy has nothing to precompute: the same graph
    lin, lin_theta = linear_policy(1, angles)
    a = build_return_function(data, lin, spec, precompute_policy=True)(lin_theta, m, s)[0]
    b = build_return_function(data, lin, spec)(lin_theta, m, s)[0]
    assert float(a) == float(b) and lin.precompute(lin_theta) is None
    np.testing.assert_array_equal(np.array(policy.precompute(ca.DM(theta))),
                                  np.array(policy._beta(*policy._split(ca.DM(theta)))))


# ------------------------------------------------------------ gradient vs FD
@pytest.mark.parametrize("use_kernel", [True, False])
def test_return_gradient_matches_finite_differences(use_kernel):
    data, policy, theta, angles = setup("angle+rbf")
    spec = cartpole_spec(5, angles)
    m, s = initial_distribution("initial")
    R = build_return_function(data, policy, spec, use_kernel=use_kernel)
    th = ca.MX.sym("theta", policy.n_params)
    J = ca.Function("J", [th], [R(th, m, s)[0]])
    grad = np.array(ca.Function("g", [th], [ca.gradient(J(th), th)])(theta)).reshape(-1)

    def central(h):
        E = np.eye(theta.size)
        return np.array([(float(J(theta + h * e)) - float(J(theta - h * e))) / (2 * h)
                         for e in E])

    h = 2e-3
    fd = (4 * central(h / 2) - central(h)) / 3
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-6 * np.max(np.abs(fd)))
    assert np.max(np.abs(fd)) > 1e-2  # a gradient worth checking


# ------------------------------------------------------------------- PSD
@pytest.fixture(scope="module")
def psd_step():
    data, policy, _, angles = setup("angle+rbf")
    return policy, build_step_function(data, policy, cartpole_spec(1, angles))


@settings(max_examples=12, deadline=None, derandomize=True, database=None)
@given(seed=st.integers(0, 2**31 - 1), std=st.floats(0.01, 0.5),
       target_scale=st.floats(0.1, 3.0))
def test_predicted_covariances_stay_symmetric_psd(psd_step, seed, std, target_scale):
    policy, step = psd_step
    theta = rbf_theta(policy, seed, target_scale=target_scale)
    m, s = M0, std**2 * np.eye(STATE_DIM)
    for t in range(8):
        # rounding in s moves its eigenvalues by at most ||dS||_2 <= D max |dS_ij| (Weyl)
        floor = floor_of(lambda *a: step_numbers(step, *a)[1], m, s, theta)[0]
        m, s, r = step_numbers(step, m, s, theta)
        assert np.all(np.isfinite(m)) and np.all(np.isfinite(s)), t
        np.testing.assert_array_equal(s, s.T)
        lam = np.linalg.eigvalsh(s)
        assert lam.min() >= -MULTIPLE * STATE_DIM * floor, (t, lam, floor)
        assert 0.0 <= r <= 1.0


# ---------------------------------------------------------------- spec and options
def test_spec_from_plant():
    plant = models.load("cartpole_symbolic")
    spec = RolloutSpec.from_plant(plant, horizon=7)
    assert (spec.state_dim, spec.angle_indices, spec.horizon) == (4, (2,), 7)
    assert spec.aug_dim == 6 and spec.model_inputs == (0, 1, 3, 4, 5)
    np.testing.assert_allclose(spec.reward_target, [0, 0, np.pi, 0, 0, -1], atol=1e-15)
    assert RolloutSpec.from_plant(plant).horizon == plant.episode_steps
    X = np.random.default_rng(0).normal(size=(3, 4))
    Z = augmented_inputs(spec, X)
    np.testing.assert_allclose(Z, np.column_stack([X[:, [0, 1, 3]], np.sin(X[:, 2]),
                                                   np.cos(X[:, 2])]))


def test_dynamics_data_from_model():
    model = cartpole_model()
    data = DynamicsData.from_model(model)
    n, k = model.inputs.shape
    assert data.beta.shape == (n, STATE_DIM) and data.iK.shape == (STATE_DIM, n, n)
    assert data.log_hyp.shape == (k + 2, STATE_DIM)


def spec_kwargs(**overrides):
    kw = dict(state_dim=4, angle_indices=(2,), horizon=5, reward_W=np.eye(6),
              reward_target=np.zeros(6))
    kw.update(overrides)
    return kw


@pytest.mark.parametrize(("overrides", "field"), [
    ({"horizon": 0}, "horizon"),
    ({"horizon": -3}, "horizon"),
    ({"horizon": 2.5}, "horizon"),
    ({"state_dim": 0}, "state_dim"),
    ({"reward_W": np.eye(4)}, "reward_W"),
    ({"reward_W": np.eye(6)[:, :5]}, "reward_W"),
    ({"reward_target": np.zeros(4)}, "reward_target"),
    ({"angle_indices": (4,)}, "angle_indices"),
    ({"angle_indices": (-1,)}, "angle_indices"),
])
def test_bad_spec_is_rejected_naming_the_field(overrides, field):
    with pytest.raises(ValueError, match=f"RolloutSpec.*{field}"):
        RolloutSpec(**spec_kwargs(**overrides))


def test_numpy_integer_horizon_is_accepted():
    assert RolloutSpec(**spec_kwargs(horizon=np.int64(3))).horizon == 3
