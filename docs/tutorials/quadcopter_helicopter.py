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
# # Quadcopter to helicopter: transfer with a sparse GP
#
# The paper's hardest task (section 5.3): take off from the ground, pass through the
# ground effect, fly to `(x, y, z) = (-1, -1, 1.5)` m and hold there. The policy is
# learned on a **quadcopter** (four fixed-pitch rotors; yaw from the rotors' torque
# difference) and transferred to a **helicopter** (one main rotor with collective and
# cyclic pitch; a tail rotor for yaw). Both have the same 12 states (position, roll /
# pitch / yaw, velocity, body rates) and 4 actions (throttle, roll, pitch, yaw commands),
# so Trapper Keeper applies as on the cart-pole, but the sizes are different: the GP has
# 12 outputs over 19 inputs (the three angles enter as sin/cos pairs), and the paper keeps
# `m = 1500` transitions. A full GP on 1500 points costs minutes per rollout, so above
# 300 points the learner switches to the **FITC sparse GP** (PILCO's `gp1`/`fitc`) with a
# fixed number of inducing inputs; the rollout and the policy search take it unchanged.
#
# This tutorial
#
# 1. flies both aircraft with the reference LQR autopilot (the paper's "V-REP autopilot"
#    reward is its counterpart),
# 2. measures how different the two aircraft's dynamics are at the same states and
#    actions,
# 3. learns the quadcopter source task with PILCO and stores it as a source artefact,
# 4. transfers it to the helicopter with Trapper Keeper (`tk_simple`) and prints R/P/T
#    beside the autopilot's reward.
#
# **Sizes, honestly.** `--quick` (or `TK_CASADI_QUICK=1`, what the test suite runs) uses
# 6-step episodes and horizon, 3 IPOPT iterations and a sparse GP with 5 inducing inputs
# above 8 points: it exercises every piece, including the switch to the sparse GP, in
# under a minute, and learns nothing. The full size is a third of the paper's source:
# 1 + 9 quadcopter episodes of 50 steps (m = 500 where the paper has 1500), 60 IPOPT
# iterations per search, FITC with 100 inducing inputs above 300 points, then 1 + 10
# helicopter episodes: measured on 2026-12-13 beside another job, 31 min for the source
# and 21.5 min for the rest of the tutorial (the transfer run ended at R 333.2, P 43.5,
# T 5 against the autopilot's 34.6; see the transfer notes). The same source is what
# `python studies/quadcopter_pilco.py --policy linear --init autopilot --episodes 9
# --n-inducing 100` writes; set `TK_CASADI_QUAD_SOURCE=DIR` to reuse such a source
# artefact (its `seed_0_source` folder) instead of learning it again here.
#
# **The jump start.** PILCO from random actions does not learn this task: the aircraft
# starts about 2 m from the target, where the reward `exp(-d^2 / (2 * 0.25^2))` is about
# `exp(-34)`, so the predicted return has no slope to climb. The paper starts its aircraft
# from a transferred policy for the same reason ("learning from scratch will crash the
# vehicle before learning"). Here the first quadcopter policy is a clone of the LQR
# autopilot (`Learner.imitate`: noisy autopilot flights, a least-squares fit of the
# policy's actions, one DAgger round), and PILCO improves it from its own flights. The
# policy is linear (PILCO's `conlin`): the autopilot is linear in its state error, and a
# 10-RBF network cloned it unreliably.

# %%
# %matplotlib inline
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")  # no rendering needed here
QUICK = "--quick" in sys.argv or os.environ.get("TK_CASADI_QUICK") == "1"
OUT = Path(os.environ.get("TK_CASADI_TUTORIAL_OUT") or tempfile.mkdtemp(prefix="tutorial_"))
OUT.mkdir(parents=True, exist_ok=True)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import models  # noqa: E402
from models.autopilot import Autopilot, fly  # noqa: E402
from tk_casadi.errors import FitWarning  # noqa: E402
from tk_casadi.gp import GPFitOptions, SparseGPFitOptions, SparseGPModel  # noqa: E402
from tk_casadi.learner import LearnerOptions  # noqa: E402
from tk_casadi.results import write_json_atomic  # noqa: E402
from tk_casadi.search import SearchOptions  # noqa: E402
from tk_casadi.transfer import load_source, run_source, run_transfer, save_source  # noqa: E402
from tk_casadi.transfer.report import rpt_table  # noqa: E402

if QUICK:
    STEPS, MAX_ITER = 6, 3                       # episode length = horizon; IPOPT
    SOURCE_EPISODES, TARGET_EPISODES = 2, 2      # controlled episodes after the first
    MAX_FULL, INDUCING, SPARSE_ITER, GP_ITER = 8, 5, 3, 20
    PILOT_SEEDS = 2
    # budgets this small never converge: hide the GP fits' warnings that say so (quick only)
    warnings.simplefilter("ignore", FitWarning)
else:
    STEPS, MAX_ITER = 50, 60
    SOURCE_EPISODES, TARGET_EPISODES = 9, 10     # source: 10 x 50 = 500 transitions
    MAX_FULL, INDUCING, SPARSE_ITER, GP_ITER = 300, 100, 50, 200
    PILOT_SEEDS = 10
SEED = 0
t_start = time.perf_counter()

# %% [markdown]
# ## 1. The two aircraft and the autopilot
#
# Both plants are hand-derived CasADi models (derivations and parameter sources in
# [the aircraft notes](../aircraft_models.md)). The autopilot is a discrete LQR designed
# on each plant's linearisation at hover, with a set-point logic for the take-off; its
# reward is the reference the learners are compared with (50-step episodes, reward
# `exp(-d^2 / (2 * 0.25^2))` on the distance `d` to the target position, at most 50).

# %%
quad, heli = models.load("quadcopter"), models.load("helicopter")
print("states ", quad.state_names)
print("actions", quad.action_names, "low", quad.action_low, "high", quad.action_high)
flights, reference = {}, {}
for plant in (quad, heli):
    pilot = Autopilot(plant)
    runs = [fly(plant, np.random.default_rng(s), autopilot=pilot) for s in range(PILOT_SEEDS)]
    flights[plant.name] = runs[0]
    reference[plant.name] = [float(r[2].sum()) for r in runs]
    print(f"{plant.name:10s} mass {plant.params.mass} kg, hover trim {np.round(pilot.trim.u, 3)}; "
          f"autopilot reward over {PILOT_SEEDS} seeds: {np.mean(reference[plant.name]):.1f} "
          f"(min {min(reference[plant.name]):.1f})")

t = quad.dt * np.arange(quad.episode_steps + 1)
fig, axes = plt.subplots(1, 4, figsize=(14, 3.2))
for name, ls in (("quadcopter", "-"), ("helicopter", "--")):
    X, U, _ = flights[name]
    for i, ax in enumerate(axes[:3]):
        ax.plot(t, X[:, i], ls, label=name)
    axes[3].plot(t[:-1], U[:, 0], ls, label=f"{name} throttle")
for i, ax in enumerate(axes[:3]):
    ax.axhline(quad.target[i], color="k", ls=":", lw=0.8)
    ax.set_ylabel(f"{quad.state_names[i]} (m)")
axes[3].set_ylabel("throttle")
for ax in axes:
    ax.set_xlabel("time (s)")
axes[0].legend(fontsize=8)
fig.suptitle("the LQR autopilot on both aircraft (dotted: target)")
fig.tight_layout()
fig.savefig(OUT / "aircraft_autopilot.png", dpi=110)
plt.show()

# %% [markdown]
# ## 2. How different are the dynamics?
#
# What the prototypes have to correct: from the states and actions of a quadcopter flight
# (the autopilot with random action noise, so that the actions vary), step each plant
# once and compare the state changes. The number per state is the RMS difference between
# the two aircraft's changes divided by the RMS of the quadcopter's change (0: the same
# dynamics).

# %%
rng = np.random.default_rng(SEED)
pilot = Autopilot(quad)
x = quad.reset(rng)
pilot.start(x)
pairs = []
for _ in range(quad.episode_steps):
    u = np.clip(pilot.action(x) + rng.normal(0, 0.1, 4), quad.action_low, quad.action_high)
    pairs.append((x, u))
    x = quad.step(u)


def delta(plant, x, u):
    plant.reset(np.random.default_rng(0), x0=x)
    return plant.step(u) - x


dq = np.array([delta(quad, x, u) for x, u in pairs])
dh = np.array([delta(heli, x, u) for x, u in pairs])
rel = np.sqrt(((dh - dq) ** 2).mean(0)) / np.maximum(np.sqrt((dq**2).mean(0)), 1e-12)
for name, r in zip(quad.state_names, rel, strict=True):
    print(f"  {name:5s} {r:6.2f}")

fig, ax = plt.subplots(figsize=(7, 3))
ax.bar(quad.state_names, rel)
ax.set_ylabel("RMS(heli - quad) / RMS(quad)")
ax.set_title("one-step state changes at the same states and actions")
fig.tight_layout()
fig.savefig(OUT / "aircraft_dynamics_difference.png", dpi=110)
plt.show()

# %% [markdown]
# ## 3. The source task: PILCO on the quadcopter
#
# `LearnerOptions.max_full_points` is the largest training set fitted with the full GP;
# above it the learner fits a FITC sparse GP with `n_inducing` inducing inputs (chosen by
# k-means, then optimised jointly with the hyper-parameters on the FITC likelihood).
# `run_source(..., expert=...)` clones the expert first (the jump start above) and flies
# the clone as the first episode. The source artefact stores these options, and the
# target run below takes its own from it, so both get the same budgets.

# %%
options = LearnerOptions(
    episodes=SOURCE_EPISODES, policy="linear", horizon=STEPS, episode_steps=STEPS,
    gp=GPFitOptions(max_iter=GP_ITER),
    search=SearchOptions(max_iter=MAX_ITER, max_wall_time=300.0),
    max_full_points=MAX_FULL, n_inducing=INDUCING,
    sparse_gp=SparseGPFitOptions(max_iter=SPARSE_ITER))


def progress(label):
    def show(rec):
        print(f"[{label}] episode {rec.episode + 1:2d} ({rec.kind:12s}) reward "
              f"{rec.reward:5.2f}  rows {rec.n_real:4d} real + {rec.n_prototypes:4d} "
              f"synthetic  fit {rec.fit_seconds:5.1f} s  search {rec.search_seconds:6.1f} s",
              flush=True)
    return show


reuse = os.environ.get("TK_CASADI_QUAD_SOURCE")
if reuse:
    src_dir = Path(reuse)
    print(f"reusing the source artefact {src_dir}")
else:
    quad_pilot = Autopilot(quad)
    log = run_source(quad, options, SEED, on_episode=progress("quadcopter"),
                     expert=quad_pilot.action, expert_start=quad_pilot.start)
    src_dir = OUT / "quadcopter_source"
    save_source(log, src_dir, seed=SEED)
    kind = type(log.model).__name__
    extra = (f" with {log.model.n_inducing} inducing inputs"
             if isinstance(log.model, SparseGPModel) else "")
    print(f"final source model: {kind} on {log.model.n_points} points{extra}")
source = load_source(src_dir)
print(f"source artefact: {source.m} transitions, rewards "
      f"{', '.join(f'{r:.1f}' for r in source.episode_rewards)}")

# %% [markdown]
# ## 4. Transfer to the helicopter
#
# `tk_simple` (naive filter, prototypes in the paper's reading) keeps `m` rows in the
# target's training set: `t n` real helicopter rows after `t` episodes and `m - t n`
# prototypes, so the training set stays above `max_full_points` and every target model
# is a sparse GP. The first episode flies the quadcopter's policy on the helicopter.

# %%
# the source's settings with TARGET_EPISODES episodes (and no wall-time stop)
run = run_transfer(heli, source, "tk_simple", TARGET_EPISODES, SEED,
                   on_episode=progress("helicopter"))
target_model = run.log.model
print(f"final target model: {type(target_model).__name__} on {target_model.n_points} points"
      + (f", {target_model.n_inducing} inducing inputs"
         if isinstance(target_model, SparseGPModel) else ""))
print()
print(rpt_table([run]))
print(f"\nautopilot on the helicopter: {np.mean(reference['helicopter']):.1f} per episode "
      f"(of {heli.episode_steps} steps; the runs above have {STEPS}-step episodes)")

# %%
X = run.log.records[-1].states
fig, axes = plt.subplots(1, 2, figsize=(11, 3.4))
axes[0].plot(np.arange(1, len(run.rewards) + 1), run.rewards, "o-", label="tk_simple")
if STEPS == heli.episode_steps:
    axes[0].axhline(np.mean(reference["helicopter"]), color="k", ls=":", label="autopilot")
axes[0].set_xlabel("helicopter episode (1 = the quadcopter's policy)")
axes[0].set_ylabel("episode reward")
axes[0].set_xticks(np.arange(1, len(run.rewards) + 1))
axes[0].legend(fontsize=8)
tt = heli.dt * np.arange(len(X))
for i in range(3):
    axes[1].plot(tt, X[:, i], label=heli.state_names[i])
    axes[1].axhline(heli.target[i], color=f"C{i}", ls=":", lw=0.8)
axes[1].set_xlabel("time (s)")
axes[1].set_ylabel("position (m)")
axes[1].set_title("last helicopter episode")
axes[1].legend(fontsize=8)
fig.tight_layout()
fig.savefig(OUT / "quadcopter_helicopter.png", dpi=110)
plt.show()

# %%
seconds = time.perf_counter() - t_start
write_json_atomic(OUT / "quadcopter_helicopter.json", {
    "quick": QUICK, "seconds": seconds, "reference": reference,
    "dynamics_difference": dict(zip(quad.state_names, rel.tolist(), strict=True)),
    "source_m": source.m, "source_rewards": source.episode_rewards.tolist(),
    "max_full_points": MAX_FULL, "n_inducing": INDUCING,
    "target_model": type(target_model).__name__,
    "target_model_inducing": getattr(target_model, "n_inducing", None),
    "target_model_points": target_model.n_points, "run": run.to_dict()})
print(f"this tutorial took {seconds:.0f} s")

# %% [markdown]
# At the quick size the numbers above show the mechanics only (6-step episodes cannot
# reach a target 1.5 m up). One full-size run would be one seed: an illustration, not a
# comparison. The Trapper Keeper machinery, its readings and the cart-pole comparison
# over seeds are in [the transfer notes](../transfer.md); the sparse GP's formulas and
# measured costs in [the engine notes](../pilco_engine.md).
