# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # A GP dynamics model as a CasADi graph
#
# PILCO learns a model of the dynamics from a handful of transitions: one Gaussian
# process per state dimension, predicting the state *change* `x_{t+1} - x_t` from the
# state and the action. In tk_casadi the fitted model is a `GPModel` whose predictions
# are `casadi.Function` objects: they work on numbers and on CasADi symbols alike, so the
# same model serves simulation, policy search, MPC and export.
#
# This tutorial
#
# 1. gathers random-action transitions of the dm-control cart-pole,
# 2. fits the GPs (hyper-parameters by IPOPT on the log marginal likelihood),
# 3. checks one-step predictions on held-out transitions,
# 4. propagates an *uncertain* input through the model by exact moment matching and
#    compares it with a Monte-Carlo simulation of the same model,
# 5. uses the prediction graph symbolically (a Jacobian).
#
# Run it as a script (`python docs/tutorials/gp_dynamics.py`, add `--quick` or set
# `TK_CASADI_QUICK=1` for the reduced size the test suite uses) or open it as a notebook
# with jupytext.

# %%
# %matplotlib inline
import os
import sys

os.environ.setdefault("MUJOCO_GL", "disable")  # no rendering needed here
QUICK = "--quick" in sys.argv or os.environ.get("TK_CASADI_QUICK") == "1"

import casadi as ca  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import models  # noqa: E402
from tk_casadi.gp import GPFitOptions, fit_gp  # noqa: E402
from tk_casadi.learner import initial_input_distribution, run_episode, transitions  # noqa: E402
from tk_casadi.rollout import RolloutSpec  # noqa: E402

EPISODES = 2 if QUICK else 5       # random-action episodes of 40 steps
MC_SAMPLES = 4000 if QUICK else 50000
rng = np.random.default_rng(1)

# %% [markdown]
# ## 1. Data
#
# The state is `[x, x_dot, theta, theta_dot]` (theta = 0 hanging down). The model sees the
# angle through `(sin theta, cos theta)` and not the raw angle: `RolloutSpec.model_inputs`
# lists which entries of the augmented state `[x, x_dot, theta, theta_dot, sin, cos]` are
# model inputs; the action is appended.

# %%
plant = models.load("cartpole")
spec = RolloutSpec.from_plant(plant)
parts = []
for _ in range(EPISODES):
    X, U, _ = run_episode(plant, rng, plant.episode_steps,
                          lambda x: rng.uniform(plant.action_low, plant.action_high))
    parts.append(transitions(spec, X, U))
Z = np.vstack([p[0] for p in parts])  # model inputs (n, 6)
Y = np.vstack([p[1] for p in parts])  # state changes (n, 4)
perm = rng.permutation(len(Z))
n_train = int(0.75 * len(Z))
train, test = perm[:n_train], perm[n_train:]
print(f"{len(Z)} transitions: {n_train} to fit, {len(test)} held out; inputs {Z.shape[1]}")

# %% [markdown]
# ## 2. Fit
#
# One SE-ARD GP per state dimension. `fit_gp` maximises the log marginal likelihood with
# IPOPT (exact gradients from a LAPACK callback) under PILCO's penalties on extreme
# length-scales and signal-to-noise ratios.

# %%
model = fit_gp(Z[train], Y[train], GPFitOptions())
print("fit status per output:", model.fit_status)
print("signal-to-noise ratios:", np.round(model.signal_to_noise, 1))

# %% [markdown]
# ## 3. One-step predictions on held-out transitions
#
# `model.predict` returns the mean and the latent variance; with `include_noise=True` the
# observation noise is added, which is the right spread for comparing with measured
# changes. Standardised errors `z` should be roughly standard normal.

# %%
names = plant.state_names
mean, var = model.predict(Z[test], include_noise=True)
err = Y[test] - mean
zscore = err / np.sqrt(var)
for j, name in enumerate(names):
    print(f"delta {name:9s}  RMSE {np.sqrt(np.mean(err[:, j] ** 2)):.4f}  "
          f"(std of the change {Y[test, j].std():.4f})  mean |z| "
          f"{np.mean(np.abs(zscore[:, j])):.2f}")
# a useful model explains most of the variance of every state change
assert np.all(np.sqrt(np.mean(err**2, 0)) < 0.5 * Y[test].std(0))

# %%
fig, axes = plt.subplots(1, 4, figsize=(13, 3))
for j, ax in enumerate(axes):
    ax.errorbar(Y[test, j], mean[:, j], yerr=2 * np.sqrt(var[:, j]), fmt="o", ms=3,
                alpha=0.6, lw=0.8)
    lim = [Y[test, j].min(), Y[test, j].max()]
    ax.plot(lim, lim, "k--", lw=0.8)
    ax.set_xlabel(f"true change of {names[j]}")
    ax.set_ylabel("predicted ± 2σ")
fig.suptitle("one-step predictions on held-out transitions")
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 4. Moment matching at an uncertain input
#
# In the policy search the state is a Gaussian, not a point. For an input
# `x ~ N(m, s)` the mean and covariance of the GP prediction have closed forms (PILCO's
# `gp0`; formulas in the architecture notes). Here the input distribution is the
# cart-pole's initial-state distribution carried through the `(sin, cos)` augmentation
# (`initial_input_distribution`: exact first and second moments), with a fixed push
# `u = 0.5`. The Monte-Carlo check samples that Gaussian input, predicts at each draw and
# combines (law of total variance: `var = var(mean) + mean(var)`); it is exact up to
# sampling error, so the two must agree within a few standard errors.

# %%
m0, s0 = plant.initial_mean, plant.initial_cov
u = np.array([0.5])
mz, sz = initial_input_distribution(spec, m0, s0)
m_in = np.concatenate([mz, u])
s_in = np.zeros((len(m_in), len(m_in)))
s_in[:-1, :-1] = sz
M, S, V = model.moments(m_in, s_in)

zs = rng.multivariate_normal(m_in, s_in, size=MC_SAMPLES, method="eigh")
f_mean, f_var = model.predict(zs)  # latent: moment matching excludes the noise too
mc_mean = f_mean.mean(0)
mc_var = f_mean.var(0) + f_var.mean(0)
se_mean = np.sqrt(mc_var / MC_SAMPLES)
# mc_var is (about) the mean of q = (f - mean)^2 + v over the draws: its standard error
se_var = ((f_mean - mc_mean) ** 2 + f_var).std(0) / np.sqrt(MC_SAMPLES)
for j, name in enumerate(names):
    print(f"delta {name:9s} mean {M[j]: .5f} (MC {mc_mean[j]: .5f} ± {se_mean[j]:.5f})   "
          f"var {S[j, j]:.4e} (MC {mc_var[j]:.4e} ± {se_var[j]:.1e})")
assert np.all(np.abs(M - mc_mean) < 5 * se_mean)  # within 5 standard errors
assert np.all(np.abs(np.diag(S) - mc_var) < 5 * se_var)

# %% [markdown]
# The rollout feeds the moment-matched Gaussian on to the next step; the real
# distribution of `(sin theta, cos theta)` is not Gaussian, which is the approximation
# PILCO makes (small here: the initial angle spread is 0.1 rad).

# %%
j = 3  # theta_dot: the most non-linear output here
samples = f_mean[:, j] + np.sqrt(f_var[:, j]) * rng.standard_normal(MC_SAMPLES)
grid = np.linspace(samples.min(), samples.max(), 200)
fig, ax = plt.subplots(figsize=(5, 3))
ax.hist(samples, bins=60, density=True, alpha=0.5, label="Monte-Carlo")
ax.plot(grid, np.exp(-0.5 * (grid - M[j]) ** 2 / S[j, j]) / np.sqrt(2 * np.pi * S[j, j]),
        label="moment matching")
ax.set_xlabel(f"change of {names[j]} in one step")
ax.legend()
fig.tight_layout()
plt.show()

# %% [markdown]
# ## 5. The model is a CasADi graph
#
# `predict_function` and `moments_function()` are `casadi.Function`s with the training
# data inside as constants. Called on symbols they build expressions: here the Jacobian
# of the predicted mean with respect to the input, checked against central differences.

# %%
f = model.predict_function
print(f)
x_sym = ca.MX.sym("x", model.input_dim)
J = ca.Function("J", [x_sym], [ca.jacobian(f(x_sym)[0], x_sym)])
x0 = Z[test[0]]
Jn = np.array(J(x0))
h = 1e-6
fd = np.column_stack([(model.predict(x0 + h * e)[0] - model.predict(x0 - h * e)[0]) / (2 * h)
                      for e in np.eye(model.input_dim)])
print("max |Jacobian - central difference|:", np.abs(Jn - fd).max())
assert np.abs(Jn - fd).max() < 1e-5

# %% [markdown]
# Next: [PILCO on the cart-pole](pilco_cartpole.py) uses such a model, rebuilt after each
# episode, to optimise a policy.
