"""Shared set-ups for the policy, rollout and search tests.

A cart-pole-like task: the hand-derived cart-pole plant (state ``[x, x_dot, theta,
theta_dot]``, angle index 2, action in [-1, 1]) supplies transitions of a known smooth map;
a GP is fitted once per test session with :func:`tk_casadi.gp.fit_gp` on
``[z[model_inputs], u] -> x_next - x``. The targets carry 0.05 observation noise, as
measured data would; it also keeps ``K + sigma^2 I`` well conditioned (kappa ~ 1e3), so
two double-precision evaluations of the same formulas agree to ~1e-10.

The reward target is the pole hanging down with the cart at ``x = 0.5``: from the initial
state ``N(0, 0.1^2 I)`` the expected reward is informative (about 0.05-0.2 per step) and
a short horizon can improve it, which the search tests need.

Also here: a vectorised NumPy evaluation of the policies' deterministic actions, written
from the formulas (not from the library's graphs), and the Monte-Carlo assertion.
"""

from __future__ import annotations

from functools import cache

import numpy as np

import models
from tk_casadi.gp import GPModel, fit_gp, initial_log_hyp
from tk_casadi.plant import augment_angles
from tk_casadi.policy import LinearPolicy, Policy, RBFPolicy
from tk_casadi.rollout import DynamicsData, RolloutSpec, augmented_inputs

STATE_DIM = 4
ANGLES = (2,)
N_TRAIN = 40
#: spread of the training states around the initial state (x, x_dot, theta, theta_dot)
TRAIN_STD = np.array([0.4, 0.8, 0.4, 1.2])
TARGET_NOISE = 0.05
CART_TARGET = np.array([0.5, 0.0, 0.0, 0.0])
M0 = np.zeros(STATE_DIM)
S0 = 0.1**2 * np.eye(STATE_DIM)
#: Monte-Carlo checks pass when within this many standard errors
MC_NSE = 5.0


def cartpole_spec(horizon: int, angles: tuple[int, ...] = ANGLES) -> RolloutSpec:
    """The cart-pole reward (tip distance, width 0.25 m) around :data:`CART_TARGET`."""
    plant = models.load("cartpole_symbolic")
    W = plant.reward_spec.W
    if not angles:  # a reward on the raw state instead: cart position plus pole angle
        C = np.array([[1.0, 0.0, 1.0, 0.0]])
        W = C.T @ C / plant.reward_spec.width**2
    return RolloutSpec(state_dim=STATE_DIM, angle_indices=angles, horizon=horizon,
                       reward_W=W, reward_target=augment_angles(CART_TARGET, angles))


@cache
def transitions() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(X (n, 4), U (n, 1), dX (n, 4), dX_noisy (n, 4))``: deltas of the cart-pole step,
    exact and with :data:`TARGET_NOISE` added."""
    plant = models.load("cartpole_symbolic")
    rng = np.random.default_rng(20240603)
    X = rng.standard_normal((N_TRAIN, STATE_DIM)) * TRAIN_STD
    U = rng.uniform(-1.0, 1.0, size=(N_TRAIN, 1))
    dX = np.array(plant.step_function.map(N_TRAIN)(X.T, U.T)).T - X
    return X, U, dX, dX + TARGET_NOISE * rng.standard_normal(X.shape)


@cache
def cartpole_model(angles: tuple[int, ...] = ANGLES) -> GPModel:
    """GP on ``[z[model_inputs], u] -> noisy deltas`` of :func:`transitions`.

    With the angle: fitted by :func:`fit_gp` (once per session). Without angles (raw
    ``theta`` as an input): PILCO's initial hyper-parameters (input stds as length-scales,
    target std as signal std, a tenth of it as noise), which needs no fitting.
    """
    X, U, _, dX = transitions()
    Z = np.hstack([augmented_inputs(cartpole_spec(1, angles), X), U])
    if angles:
        return fit_gp(Z, dX)
    return GPModel.from_data(Z, dX, initial_log_hyp(Z, dX))


@cache
def near_deterministic_model() -> GPModel:
    """The fitted model's length-scales and signal stds on the exact deltas, with a noise
    std of 1e-2: its latent variance near the data is small.

    Not smaller: the latent variance ``alpha^2 - k^T iK k`` is a difference of numbers
    that are ~1e7 times larger than itself at a noise std of 1e-3 (signal variance 21,
    latent variance 5.6e-6 for the angular velocity), and its rounding then moved the
    predicted covariance at step 5 by 1.8 % between a native and an x86-64-v2 build of the
    compiled routines, several Monte-Carlo standard errors. At 1e-2 the builds (native,
    x86-64-v2, pure MX) agree to 4e-5 relative, 0.01 standard errors."""
    X, U, dX, _ = transitions()
    Z = np.hstack([augmented_inputs(cartpole_spec(1), X), U])
    log_hyp = np.array(cartpole_model().log_hyp)
    log_hyp[-1] = np.log(1e-2)
    return GPModel.from_data(Z, dX, log_hyp)


def cartpole_data(angles: tuple[int, ...] = ANGLES) -> DynamicsData:
    """:func:`cartpole_model` as the rollout embeds it."""
    return DynamicsData.from_model(cartpole_model(angles))


def rbf_policy(n_basis: int = 4, angles: tuple[int, ...] = ANGLES) -> RBFPolicy:
    """An RBF policy on ``z[model_inputs]`` with actions in [-1, 1]."""
    spec = cartpole_spec(1, angles)
    return RBFPolicy.for_bounds(len(spec.model_inputs), [-1.0], [1.0], n_basis=n_basis)


def rbf_theta(policy: RBFPolicy, seed: int, angles: tuple[int, ...] = ANGLES,
              target_scale: float = 1.0) -> np.ndarray:
    """PILCO's initialisation around the initial state, with pseudo-targets scaled up so
    the actions are not all near zero."""
    spec = cartpole_spec(1, angles)
    rng = np.random.default_rng(seed)
    Z0 = augmented_inputs(spec, rng.multivariate_normal(M0, 4 * S0, size=200))
    theta = policy.initial_params(rng, Z0.mean(0), np.cov(Z0.T) + 1e-4 * np.eye(Z0.shape[1]))
    p = policy.unflatten(theta)
    targets = target_scale * 10 * p.targets
    return policy.flatten(type(p)(p.inputs, targets, p.log_lengthscales))


# ----------------------------------------------------------- NumPy policy reference
def squash_np(a: np.ndarray, u_max: np.ndarray, u_offset: np.ndarray) -> np.ndarray:
    """``u_offset + u_max (9 sin a + sin 3a) / 8``, broadcast over rows."""
    return u_offset + u_max * (9 * np.sin(a) + np.sin(3 * a)) / 8


def unsquashed_action_np(policy: Policy, theta: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """Unsquashed actions (N, F) at inputs ``Z`` (N, d), from the policy's formulas.

    RBF: ``a_f(z) = sum_s beta_sf exp(-1/2 |(z - x_s) / l_f|^2)``,
    ``beta_f = (K_f + 0.01^2 I)^-1 y_f`` with unit signal variance (PILCO ``congp``).
    """
    Z = np.atleast_2d(Z)
    p = policy.unflatten(theta)
    if isinstance(policy, LinearPolicy):
        return Z @ p.W.T + p.b
    N, F = policy.n_basis, policy.action_dim
    out = np.empty((Z.shape[0], F))
    for f in range(F):
        ell = np.exp(p.log_lengthscales[:, f])
        d2 = (((p.inputs[:, None, :] - p.inputs[None, :, :]) / ell) ** 2).sum(-1)
        beta = np.linalg.solve(np.exp(-0.5 * d2) + 0.01**2 * np.eye(N), p.targets[:, f])
        dz2 = (((Z[:, None, :] - p.inputs[None, :, :]) / ell) ** 2).sum(-1)
        out[:, f] = np.exp(-0.5 * dz2) @ beta
    return out


def action_np(policy: Policy, theta: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """Squashed actions (N, F) at inputs ``Z`` (N, d)."""
    return squash_np(unsquashed_action_np(policy, theta, Z), policy.u_max, policy.u_offset)


# ------------------------------------------------------------------- Monte-Carlo
def assert_mc(predicted, per_sample: np.ndarray, what: str, nse: float = MC_NSE) -> None:
    """``predicted`` equals the mean of ``per_sample`` (N, ...) within ``nse`` standard
    errors estimated from the samples themselves (entries with zero spread must match to
    rounding)."""
    predicted = np.asarray(predicted, float)
    est = per_sample.mean(axis=0)
    se = per_sample.std(axis=0, ddof=1) / np.sqrt(per_sample.shape[0])
    assert predicted.shape == est.shape, what
    z = np.abs(predicted - est) / np.maximum(se, 1e-12 * (1 + np.abs(est)))
    assert np.all(z <= nse), (f"{what}: predicted {predicted}, Monte-Carlo {est} "
                              f"± {se} (worst {z.max():.2f} standard errors)")


def cov_samples(Y: np.ndarray) -> np.ndarray:
    """Per-sample ``(y - ybar)(y - ybar)^T`` (N, k, k); its mean is the (biased) covariance."""
    Yc = Y - Y.mean(axis=0)
    return Yc[:, :, None] * Yc[:, None, :]
