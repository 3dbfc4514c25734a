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
# # Transfer to a heavier pole with Trapper Keeper
#
# A PILCO run on the cart-pole with a 0.5 kg pole has already learned the swing-up; the
# package ships its transitions, GP hyper-parameters and final policy as a *source
# artefact*. The target task is the same cart-pole with a pole **twice as heavy**
# (1.0 kg). Trapper Keeper (Munoz de Cote, Garcia & Morales 2016) fills the target's GP
# training set, while the target has little data of its own, with *prototypes*: source
# inputs chosen by a filter, with state changes corrected towards the target's dynamics.
#
# This tutorial
#
# 1. loads the source artefact and runs its policy once on the heavy pole,
# 2. shows which source rows the naive filter and Lazaric's filter choose,
# 3. generates prototypes and measures their error against the *true* heavy-pole
#    dynamics (the simulator stepped from the same states and actions), beside the error
#    of the raw source rows,
# 4. runs PILCO from scratch and two Trapper Keeper variants for a few target episodes and
#    prints the paper's R/P/T table and the learning curves.
#
# **One seed is an illustration, not a claim.** Which algorithm wins on one seed depends
# on the seed; the multi-seed comparison, with the definitions of every row, is in
# [the transfer notes](../transfer.md).
#
# Sizes: the full size runs 1 + 4 target episodes per algorithm with 60 IPOPT iterations
# per policy search (the settings of `tk-casadi demo`), the three algorithms one after the
# other in one process: a few minutes (the run time is printed at the end). `--quick` (or
# `TK_CASADI_QUICK=1`) uses 10-step episodes, a horizon of 10 and 3 IPOPT iterations: it
# shows the mechanics in seconds and learns nothing.

# %%
# %matplotlib inline
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")  # no rendering needed here
QUICK = "--quick" in sys.argv or os.environ.get("TK_CASADI_QUICK") == "1"
OUT = Path(os.environ.get("TK_CASADI_TUTORIAL_OUT") or tempfile.mkdtemp(prefix="tutorial_"))
OUT.mkdir(parents=True, exist_ok=True)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import models  # noqa: E402
from tk_casadi.learner import run_episode, transitions  # noqa: E402
from tk_casadi.results import write_json_atomic  # noqa: E402
from tk_casadi.rollout import RolloutSpec, augmented_inputs  # noqa: E402
from tk_casadi.transfer import (  # noqa: E402
    fit_source_model,
    generate_prototypes,
    lazaric_filter,
    lazaric_scores,
    load_source,
    naive_filter,
    run_transfer,
    shipped_source,
)
from tk_casadi.transfer.algorithms import prototype_count  # noqa: E402
from tk_casadi.transfer.report import rpt_table  # noqa: E402
from tk_casadi.transfer.runner import target_options  # noqa: E402

SEED = 1                          # the seed of the target runs (the demo's)
EPISODES = 2 if QUICK else 4      # controlled target episodes after the first
MAX_ITER = 3 if QUICK else 60     # IPOPT iterations per policy search
SHORT = 10 if QUICK else None     # quick: 10-step episodes and horizon (None: the source's)
ALGOS = ("pilco", "tk_simple", "tk_simple_residual")
t_start = time.perf_counter()

# %% [markdown]
# ## 1. The source and the target
#
# `load_source` checks the artefact's manifest and the SHA-256 of each file before it
# reads anything. The target plant is built from the source's recorded parameters with
# the pole mass doubled.

# %%
source = load_source(shipped_source())
print(f"source: {source.plant_name}, pole {source.plant_params['pole_mass']} kg, "
      f"{source.m} transitions, seed {source.seed}; rewards per episode (max 40): "
      f"{', '.join(f'{r:.1f}' for r in source.episode_rewards)}")
target = models.load(source.plant_name,
                     **dict(source.plant_params, pole_mass=2 * source.plant_params["pole_mass"]))
spec = RolloutSpec.from_plant(target)
print(f"target: pole {target.params.pole_mass} kg; model inputs "
      f"[x, x_dot, theta_dot, sin theta, cos theta, force]")

# %% [markdown]
# The first target episode of every Trapper Keeper run is the source policy on the
# target. Here it is once, by hand, to have target transitions to filter against.

# %%
policy, theta = source.policy(), source.theta


def source_action(x):
    return policy.action(theta, augmented_inputs(spec, x)[0])


X_t, U_t, R_t = run_episode(target, np.random.default_rng(SEED), target.episode_steps,
                            source_action)
Z_t, Y_t = transitions(spec, X_t, U_t)   # target model inputs (40, 6) and state changes
print(f"source policy on the heavy pole: reward {R_t.sum():.1f} of {target.episode_steps} "
      f"(on its own pole the last source episode had {source.episode_rewards[-1]:.1f})")

# %% [markdown]
# ## 2. Which source rows the filters choose
#
# Trapper Keeper keeps `m = 240` rows in the target's training set: after `t` target
# episodes of `n = 40` steps, `t n` real rows and `m - t n` prototypes. The filter decides
# which source inputs become prototypes.
#
# * The **naive filter** (paper Algorithm 3) takes the source rows whose nearest target
#   row is farthest away: the target data cover the rest.
# * **Lazaric's filter** (Algorithm 4) draws rows in proportion to their *relevance*, high
#   for rows in regions where the target data agree with the source or where there are no
#   target data.
#
# The picture below asks each filter for half of the source rows (120) so that the
# choice is visible, in two state coordinates: the pole angle (from `sin`, `cos`; π is
# upright) and its angular velocity.

# %%
k_plot = source.m // 2
naive_idx = naive_filter(source.inputs, Z_t, k_plot)
laz_idx = lazaric_filter(source.inputs, source.targets, Z_t, Y_t, k_plot,
                         np.random.default_rng([SEED, 1]))
scores = lazaric_scores(source.inputs, source.targets, Z_t, Y_t)
print(f"Lazaric task compliance {scores.task_compliance:.2f} (1: the source explains the "
      f"target transitions); relevance of the source rows between "
      f"{scores.relevance.min():.2f} and {scores.relevance.max():.2f}")


def angle(Z):
    """Pole angle in [0, 2 pi) from the (sin, cos) columns of model inputs."""
    return np.mod(np.arctan2(Z[:, 3], Z[:, 4]), 2 * np.pi)


fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharex=True, sharey=True)
for ax, idx, name in ((axes[0], naive_idx, "naive filter"),
                      (axes[1], laz_idx, "Lazaric's filter")):
    ax.scatter(angle(source.inputs), source.inputs[:, 2], s=10, c="0.8",
               label="source rows")
    ax.scatter(angle(source.inputs[idx]), source.inputs[idx, 2], s=12, c="C0",
               label=f"chosen ({len(idx)})")
    ax.scatter(angle(Z_t), Z_t[:, 2], s=22, c="k", marker="x", label="target episode")
    ax.set_title(name)
    ax.set_xlabel("pole angle theta (rad, pi upright)")
axes[0].set_ylabel("theta_dot (rad/s)")
axes[0].legend(fontsize=8, loc="upper left", scatterpoints=1)
fig.tight_layout()
fig.savefig(OUT / "transfer_filters.png", dpi=110)
plt.show()

# %% [markdown]
# The naive filter's distance is taken in all six input columns (cart position and
# velocity, angular velocity, `sin`, `cos`, force) in their raw units, so a row that looks
# close to the target episode in this picture can be far from it in the others. In this run
# most of the rows it keeps are the source's balancing rows near θ = π: the heavy pole
# passed the top too, but with the cart drifting more than a metre to the side, where
# the source never balanced it. Lazaric's relevance is close to 1 for almost every row
# (6 input dimensions, 40 target rows: few source rows have target rows within a kernel
# width), so its draw is nearly uniform.

# %% [markdown]
# ## 3. How good are the prototypes?
#
# For every source row the simulator gives the *true* heavy-pole state change: reset the
# target plant to the row's state (the angle recovered from `sin`, `cos`) and step it with
# the row's action. The error measure is the RMSE of each state change divided by that
# change's standard deviation, averaged over the four state dimensions (1 would be as bad
# as predicting the mean).
#
# `generate_prototypes` implements Algorithm 2 in two readings: `"paper"` as printed
# (the prototypes are a smoothed target-model prediction at the source inputs, which is
# the prior mean 0 far from the target data) and `"residual"` (a GP of the difference
# fitted on the target rows, which reverts to the source model far from them); the
# transfer notes explain both. `k` is the schedule's count after the first target
# episode.

# %%
def true_deltas(plant, inputs: np.ndarray) -> np.ndarray:
    """(n, D) state changes of ``plant`` from each model input's state and action."""
    out = np.empty((len(inputs), plant.state_dim))
    rng = np.random.default_rng(0)   # reset needs one; x0 fixes the state
    for r, row in enumerate(inputs):
        x = np.array([row[0], row[1], np.arctan2(row[3], row[4]), row[2]])
        plant.reset(rng, x0=x)
        out[r] = plant.step(row[-plant.action_dim:]) - x
    return out


def error(pred: np.ndarray, truth: np.ndarray, scale: np.ndarray) -> float:
    return float(np.mean(np.sqrt(np.mean((pred - truth) ** 2, axis=0)) / scale))


truth = true_deltas(target, source.inputs)
scale = truth.std(axis=0)
k = prototype_count(source.m, len(Z_t))
f_source = fit_source_model(source.inputs, source.targets, init_log_hyp=source.log_hyp)
errors, protos = {}, {}
for filt in ("naive", "lazaric"):
    for reading in ("paper", "residual"):
        P = generate_prototypes(source.inputs, source.targets, Z_t, Y_t, k, filter=filt,
                                rng=np.random.default_rng([SEED, 1]), reading=reading,
                                f_source=f_source)
        protos[filt, reading] = P
        rows = P.source_indices
        errors[f"prototypes ({reading} reading), {filt} filter"] = error(
            P.targets, truth[rows], scale)
    errors[f"source rows as they are, {filt} filter"] = error(
        source.targets[rows], truth[rows], scale)
print(f"k = {k} prototypes; normalised RMSE against the true heavy-pole state changes:")
for name, e in sorted(errors.items(), key=lambda kv: kv[1]):
    print(f"  {e:.3f}  {name}")

# %% [markdown]
# The state change most affected by the heavier pole is that of `theta_dot`. Predicted
# against true, for the naive filter's rows:

# %%
P = protos["naive", "residual"]
rows = P.source_indices
fig, ax = plt.subplots(figsize=(5, 4.5))
ax.scatter(truth[rows, 3], source.targets[rows, 3], s=10, c="0.6", label="source rows")
ax.scatter(truth[rows, 3], protos["naive", "paper"].targets[:, 3], s=10, c="C1",
           label="prototypes, paper reading")
ax.scatter(truth[rows, 3], P.targets[:, 3], s=10, c="C0", label="prototypes, residual")
lim = np.abs(truth[rows, 3]).max() * 1.1
ax.plot([-lim, lim], [-lim, lim], "k:", lw=0.8)
ax.set_xlabel("true heavy-pole change of theta_dot (rad/s)")
ax.set_ylabel("training target")
ax.legend(fontsize=8)
fig.tight_layout()
fig.savefig(OUT / "transfer_prototypes.png", dpi=110)
plt.show()

# %% [markdown]
# ## 4. Learning on the target: PILCO from scratch against Trapper Keeper
#
# `run_transfer` runs one registered algorithm on the target plant with the source run's
# learner settings (50 RBF basis functions, horizon 40, the same GP options), so every
# algorithm gets the same budgets. PILCO starts with one random episode; the Trapper
# Keeper rows start with the source policy and fill the training set with prototypes
# (`tk_simple`: naive filter, paper reading; `tk_simple_residual`: naive filter,
# residual reading, the row `tk-casadi demo` runs).

# %%
options = target_options(source, EPISODES, max_iter=MAX_ITER)
if SHORT:
    options = dataclasses.replace(options, horizon=SHORT, episode_steps=SHORT)


def progress(label):
    def show(rec):
        print(f"[{label:18s}] episode {rec.episode + 1} ({rec.kind:12s}) reward "
              f"{rec.reward:5.1f}  rows {rec.n_real:3d} real + {rec.n_prototypes:3d} "
              f"synthetic  search {rec.search_seconds:5.1f} s", flush=True)
    return show


runs = [run_transfer(target, source, a, EPISODES, SEED, options=options,
                     on_episode=progress(a)) for a in ALGOS]

# %% [markdown]
# The paper's measures of a learning curve: **R** the summed reward over the target
# episodes, **P** the mean of the last three, **T** the first episode reaching 95 % of P
# ("NC" when the last three episodes do not agree within 10 %, i.e. the curve has not
# settled, or when P is at most 5 % of the best possible episode; "†" when P is below the
# task's success level), and **L**, the first target episode from which every later one
# met the task's success criterion (the pole tip within 0.1 m of upright for the whole
# last second; "never" if the last episode did not).

# %%
print(rpt_table(runs))

# %%
fig, ax = plt.subplots(figsize=(6.4, 4))
for run in runs:
    R, P_, T = run.rpt
    ax.plot(np.arange(1, len(run.rewards) + 1), run.rewards, "o-",
            label=f"{run.algorithm} (R {R:.0f}, P {P_:.1f}, T {'NC' if T is None else T})")
ax.set_xlabel("target episode (1 = first)")
ax.set_ylabel("episode reward")
ax.set_xticks(np.arange(1, EPISODES + 2))
ax.set_title(f"cart-pole, pole {source.plant_params['pole_mass']} kg -> "
             f"{target.params.pole_mass} kg, seed {SEED}")
ax.legend(fontsize=8)
fig.tight_layout()
fig.savefig(OUT / "transfer_curves.png", dpi=110)
plt.show()

# %%
seconds = time.perf_counter() - t_start
write_json_atomic(OUT / "transfer_cartpole.json", {
    "quick": QUICK, "seed": SEED, "seconds": seconds, "k_plot": k_plot,
    "target_inputs": Z_t.tolist(), "naive_plot_rows": naive_idx.tolist(),
    "lazaric_plot_rows": laz_idx.tolist(), "k": k, "errors": errors,
    "runs": [r.to_dict() for r in runs]})
print(f"this tutorial took {seconds:.0f} s")

# %% [markdown]
# One seed, a few episodes: read the curves as what the algorithms *do* (Trapper Keeper
# starts from the source policy and a full training set; PILCO starts from random
# actions and 40 rows), not as which is better. The comparison over seeds, with
# intervals, and the reasons behind the residual reading are in
# [the transfer notes](../transfer.md); `tk-casadi demo` runs the two-algorithm version of
# this section in two processes, and `python studies/transfer_cartpole.py` the whole
# comparison.
#
# Next: [MPC on the model a Trapper Keeper run learned](mpc_gp.py).
