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
# # Your own system: a Gymnasium environment, and the same system as a CasADi ODE
#
# The plants that ship with the package are one way in; the other is to bring your own.
# This tutorial takes Gymnasium's `Pendulum-v1` (a rod on a motor too weak to lift it
# directly: it has to swing up) and
#
# 1. makes it a plant with `models.gymnasium.GymnasiumPlant`: the state from the
#    observation, the reward, the initial distribution, what happens when the environment
#    ends an episode;
# 2. learns the swing-up with PILCO;
# 3. transfers what it learned to a **heavier** pendulum with Trapper Keeper, against
#    PILCO from scratch (the R/P/T table and the learning curves);
# 4. writes the same pendulum once as a CasADi expression and makes it a plant with
#    `models.ode.ODEPlant`, which keeps the symbolic form (Jacobians, MPC, C code).
#
# It needs the `gymnasium` extra: `pip install -e ".[gymnasium]"`.
#
# Sizes: the full size learns the source for 1 random and 5 controlled episodes of 4 s
# and runs 1 + 4 target episodes per algorithm, with 100 IPOPT iterations per policy
# search: a few minutes of CPU (the time is printed at the end). `--quick` (or
# `TK_CASADI_QUICK=1`) uses 1-second episodes and 3 IPOPT iterations: it shows the
# mechanics in seconds and learns nothing. **One seed is an illustration, not a claim**;
# the swing-up's success rate over ten seeds is in
# [the developer guide](../developing.md), in its section on bringing your own system.

# %%
# %matplotlib inline
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

QUICK = "--quick" in sys.argv or os.environ.get("TK_CASADI_QUICK") == "1"
OUT = Path(os.environ.get("TK_CASADI_TUTORIAL_OUT") or tempfile.mkdtemp(prefix="tutorial_"))
OUT.mkdir(parents=True, exist_ok=True)

import casadi as ca  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from models.gymnasium import GymnasiumPlant  # noqa: E402
from models.ode import ODEPlant  # noqa: E402
from models.plants.pendulum import pendulum_upright  # noqa: E402
from tk_casadi.errors import InitialStateWarning  # noqa: E402
from tk_casadi.learner import run_episode  # noqa: E402
from tk_casadi.results import write_json_atomic  # noqa: E402
from tk_casadi.rollout import augmented_inputs  # noqa: E402
from tk_casadi.transfer import load_source, run_source, run_transfer, save_source  # noqa: E402
from tk_casadi.transfer.report import rpt_table  # noqa: E402
from tk_casadi.transfer.runner import source_options, target_options  # noqa: E402

SEED = 0
STEPS = 10 if QUICK else 40          # control steps of 0.1 s per episode
SOURCE_EPISODES = 2 if QUICK else 5  # controlled source episodes after a random one
TARGET_EPISODES = 2 if QUICK else 4  # controlled target episodes after the first
MAX_ITER = 3 if QUICK else 100       # IPOPT iterations per policy search
BASIS = 5 if QUICK else 50           # RBF basis functions of the policy
SOURCE_MASS, TARGET_MASS = 1.0, 1.3  # kg
t_start = time.perf_counter()

# %% [markdown]
# ## 1. A Gymnasium environment as a plant
#
# A plant is what the learner needs to know about a system (`tk_casadi.plant.Plant`): the
# state and action, the control period, the initial-state distribution, the reward. For
# a Gymnasium environment, `GymnasiumPlant` takes most of it from the environment and
# asks for the rest:
#
# * **action bounds**: from the `Box` action space (the torque in [-2, 2] N m);
# * **control period**: Gymnasium's pendulum says `dt = 0.05` s; each action is held for
#   `action_repeat = 2` steps, a control period of 0.1 s (PILCO plans over whole episodes,
#   and 40 steps of 0.1 s are cheaper to plan than 80 of 0.05 s);
# * **state**: the pendulum *observes* `(cos θ, sin θ, θ̇)`; the state is `(θ, θ̇)`, with
#   θ an angle (`angle_indices = (0,)`), which models and policies then see as
#   `(sin θ, cos θ)`. The plant keeps θ continuous along an episode, so a swing through
#   the bottom is no jump of 2π;
# * **reward**: the learner's saturating reward `exp(-d² / (2 w²))` on a target the user
#   gives: upright, `θ = 0`, with `d` the distance of the rod's tip from the upright tip
#   (`reward_weights = (l, 0)`: `l` times the chord between θ and 0, nothing on θ̇) and
#   width `w = 0.5` m. Gymnasium's own reward (`-(θ² + 0.1 θ̇² + 0.001 τ²)`) is recorded
#   beside it;
# * **initial distribution**: Gymnasium starts the pendulum anywhere (uniform in θ); the
#   swing-up starts it hanging, `θ ~ N(π, 0.1²)`, `θ̇ ~ N(0, 0.1²)`, which needs a
#   `set_state` function that puts the environment into a given state.
#
# Gymnasium's pendulum exposes its mass `m` and length `l` as attributes; the plant sets
# them after `gymnasium.make` (and refuses names the environment does not have).

# %%
def observation_to_state(obs):
    """(cos θ, sin θ, θ̇) -> (θ, θ̇)."""
    return np.array([np.arctan2(obs[1], obs[0]), obs[2]])


def set_state(env, x):
    """Put Gymnasium's pendulum into state x = (θ, θ̇); return the observation."""
    env.unwrapped.state = np.array([x[0], x[1]], dtype=float)
    return np.array([np.cos(x[0]), np.sin(x[0]), x[1]], dtype=np.float32)


def gym_pendulum(mass: float) -> GymnasiumPlant:
    return GymnasiumPlant(
        "Pendulum-v1", make_kwargs={"g": 10.0}, attributes={"m": mass},
        observation_to_state=observation_to_state, state_names=("theta", "theta_dot"),
        action_names=("torque",), angle_indices=(0,), target=[0.0, 0.0],
        reward_weights=[1.0, 0.0], reward_width=0.5,
        initial_mean=[np.pi, 0.0], initial_cov=0.1**2 * np.eye(2), set_state=set_state,
        action_repeat=2, episode_steps=STEPS, name=f"pendulum {mass} kg")


source_plant = gym_pendulum(SOURCE_MASS)
print(f"{source_plant.name}: state {source_plant.state_names}, action "
      f"{source_plant.action_names} in [{source_plant.action_low[0]}, "
      f"{source_plant.action_high[0]}], dt {source_plant.dt:.2f} s, "
      f"{source_plant.episode_steps} steps")

# %% [markdown]
# The same plant is registered as `gymnasium:Pendulum-v1` (its parameters `g`, `m`, `l`,
# `action_repeat`, `episode_steps`, `reward_width`, `start` ... are listed by
# `tk-casadi plants`), so `tk-casadi learn --plant gymnasium:Pendulum-v1` runs it from the
# command line and `models.load("gymnasium:Pendulum-v1", m=1.6)` builds the heavy one.
#
# Without `initial_mean` and `initial_cov`, the plant estimates them from 200 `reset`
# draws, and warns when the draws are far from Gaussian, as Gymnasium's uniform start is:

# %%
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always", InitialStateWarning)
    uniform = GymnasiumPlant("Pendulum-v1", observation_to_state=observation_to_state,
                             state_names=("theta", "theta_dot"), angle_indices=(0,),
                             target=[0.0, 0.0], reward_weights=[1, 0])
print(f"estimated from {uniform.initial_draws} resets: mean {np.round(uniform.initial_mean, 2)}, "
      f"standard deviations {np.round(np.sqrt(np.diag(uniform.initial_cov)), 2)}")
print(f"warning: {caught[0].message}" if caught else "no warning")

# %% [markdown]
# ## 2. PILCO learns the swing-up
#
# `run_source` is the learning loop with iteration budgets only (no wall-clock limit),
# so the run is reproducible from its seed: the random actions, the initial states and
# Gymnasium's own `reset(seed=...)` all come from the generator of that seed.

# %%
opts = source_options(episodes=SOURCE_EPISODES, n_basis=BASIS, max_iter=MAX_ITER)


def show(label):
    def f(rec):
        print(f"[{label:10s}] episode {rec.episode} ({rec.kind:12s}) reward {rec.reward:5.1f} "
              f"of {STEPS}, Gymnasium's reward {rec.plant_log['env_return']:7.1f}, "
              f"upright at the end: {pendulum_upright(rec.states, 0.1)}", flush=True)
    return f


log = run_source(source_plant, opts, SEED, on_episode=show("source"))
save_source(log, OUT / "pendulum_source", seed=SEED)
source = load_source(OUT / "pendulum_source")
print(f"source artefact: {source.m} transitions, model inputs "
      f"[theta_dot, sin theta, cos theta, torque]")

# %% [markdown]
# "Learned" means: the rod within 0.3 rad (17°) of upright at every step of the episode's
# last second (`models.plants.pendulum.pendulum_upright`). The learner's reward counts
# the steps near the top; Gymnasium's reward is a cost that also charges speed and
# torque, so a good swing-up has a reward near the number of steps it spends upright and
# a Gymnasium reward closer to zero.
#
# ## 3. Trapper Keeper to a heavier pendulum
#
# The target pendulum is 30 % heavier: with the same 2 N m the motor turns it less, so
# the source policy's swing is too weak. (At 60 % heavier neither algorithm learned the
# swing-up within four 4-second target episodes in a trial run: a simple energy-pumping
# controller needs the whole 4 s to get that rod up, against 3 s for this one.) Trapper
# Keeper starts the target with the source policy and fills the GP training set with
# prototypes (source transitions corrected towards the target's dynamics); PILCO starts
# from one random episode. Both get the source's learner settings.

# %%
target_plant = gym_pendulum(TARGET_MASS)
t_opts = target_options(source, TARGET_EPISODES, max_iter=MAX_ITER)
runs = [run_transfer(target_plant, source, a, TARGET_EPISODES, SEED, options=t_opts,
                     on_episode=show(a[:10]))
        for a in ("pilco", "tk_simple_residual")]

# %% [markdown]
# The paper's measures of a learning curve: **R** the summed reward over the target
# episodes, **P** the mean of the last three, **T** the first episode reaching 95 % of P
# ("NC" when the last three episodes do not agree within 10 %).

# %%
print(rpt_table(runs))

# %%
fig, axes = plt.subplots(1, 2, figsize=(11, 4))
last = log.records[-1]
t = source_plant.dt * np.arange(len(last.states))
axes[0].plot(t, np.degrees(np.pi - np.mod(np.pi - last.states[:, 0], 2 * np.pi)), "k-",
             label=f"source ({SOURCE_MASS} kg), last episode")
for run in runs:
    rec = run.log.records[-1]
    axes[0].plot(t[:len(rec.states)],
                 np.degrees(np.pi - np.mod(np.pi - rec.states[:, 0], 2 * np.pi)),
                 label=f"{run.algorithm} on {TARGET_MASS} kg, last episode")
axes[0].axhspan(-17, 17, color="0.9")
axes[0].set_xlabel("time (s)")
axes[0].set_ylabel("angle from upright (degrees)")
axes[0].legend(fontsize=8)
for run in runs:
    R, P, T = run.rpt
    axes[1].plot(np.arange(1, len(run.rewards) + 1), run.rewards, "o-",
                 label=f"{run.algorithm} (R {R:.0f}, P {P:.1f}, T {'NC' if T is None else T})")
axes[1].set_xlabel("target episode (1 = first)")
axes[1].set_ylabel("episode reward")
axes[1].set_title(f"pendulum {SOURCE_MASS} kg -> {TARGET_MASS} kg, seed {SEED}")
axes[1].legend(fontsize=8)
fig.tight_layout()
fig.savefig(OUT / "your_own_plant.png", dpi=110)
plt.show()

# %% [markdown]
# ## 4. The same pendulum as a CasADi ODE
#
# Where the equations are known, write them once as a `casadi.Function` `f(x, u) -> ẋ`.
# Gymnasium's pendulum is a uniform rod (inertia `m l² / 3` about the pivot) with θ = 0
# upright: `θ̈ = 3 g / (2 l) sin θ + 3 / (m l²) τ`. `ODEPlant` integrates it with RK4 (10
# steps per control period) and takes the rest of the task as arguments, the same as the
# Gymnasium plant's.

# %%
def pendulum_function(m: float, g: float = 10.0, l: float = 1.0) -> ca.Function:
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    xdot = ca.vertcat(x[1], 3 * g / (2 * l) * ca.sin(x[0]) + 3 / (m * l**2) * u[0])
    return ca.Function("pendulum", [x, u], [xdot], ["x", "u"], ["xdot"])


ode_plant = ODEPlant(pendulum_function(SOURCE_MASS), 0.1, action_low=[-2.0],
                     action_high=[2.0], initial_mean=[np.pi, 0.0],
                     initial_cov=0.1**2 * np.eye(2), target=[0.0, 0.0],
                     reward_weights=[1.0, 0.0], reward_width=0.5, angle_indices=(0,),
                     state_names=("theta", "theta_dot"), action_names=("torque",),
                     episode_steps=STEPS, name="pendulum ODE")

# %% [markdown]
# Is it the same system? Gymnasium does not integrate this ODE finely: it takes one
# semi-implicit Euler step of 0.05 s (`θ̇ += 0.05 θ̈`, then `θ += 0.05 θ̇`) and caps the
# speed at 8 rad/s. That map is a second `casadi.Function`, a *discrete* one, and
# `ODEPlant(..., discrete=True)` makes it a plant too. Run the source's final policy on
# all three from the same start:

# %%
def gymnasium_step(m: float, g: float = 10.0, l: float = 1.0) -> ca.Function:
    """Gymnasium's update over one control period (two steps of 0.05 s)."""
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    theta, theta_dot = x[0], x[1]
    tau = ca.fmin(ca.fmax(u[0], -2.0), 2.0)
    for _ in range(2):
        theta_dot = theta_dot + 0.05 * (3 * g / (2 * l) * ca.sin(theta) + 3 / (m * l**2) * tau)
        theta_dot = ca.fmin(ca.fmax(theta_dot, -8.0), 8.0)
        theta = theta + 0.05 * theta_dot
    return ca.Function("gymnasium_step", [x, u], [ca.vertcat(theta, theta_dot)])


euler_plant = ODEPlant(gymnasium_step(SOURCE_MASS), 0.1, discrete=True, action_low=[-2.0],
                       action_high=[2.0], initial_mean=[np.pi, 0.0],
                       initial_cov=0.1**2 * np.eye(2), target=[0.0, 0.0],
                       reward_weights=[1.0, 0.0], reward_width=0.5, angle_indices=(0,),
                       episode_steps=STEPS, name="pendulum Euler map")
act = log.policy.action
spec = log.spec


def policy(x):
    return act(log.theta, augmented_inputs(spec, x)[0])


same_start = {}
for plant in (source_plant, euler_plant, ode_plant):
    X, U, R = run_episode(plant, np.random.default_rng(SEED + 100), STEPS, policy)
    same_start[plant.name] = (X, R)
    print(f"{plant.name:20s}: reward {R.sum():5.2f}, angle after 0.4 s "
          f"{X[min(4, STEPS), 0]:.4f} rad, |θ̇| up to {np.abs(X[:, 1]).max():.1f} rad/s")
(X_gym, R_gym), (X_euler, R_euler), (X_ode, R_ode) = same_start.values()
gap_euler = float(np.abs(X_gym - X_euler).max())
gap = np.abs(X_gym[:, 0] - X_ode[:, 0])
print(f"largest difference from Gymnasium: the Euler map {gap_euler:.1e}, the ODE "
      f"{gap.max():.3f} rad (after 0.4 s: {gap[min(4, STEPS)]:.3f} rad)")

# %% [markdown]
# The discrete map *is* Gymnasium's pendulum: the same episode to float32 rounding (the
# environment's observation is float32). The ODE is the physics the map approximates,
# and the two part within the first swing: semi-implicit Euler is a first-order method,
# off by about `0.05² θ̈ / 2` per step (a few mrad at the torques of a swing-up), and a
# swing-up is sensitive to where the rod is when it reaches the top. In the full-size run
# the policy learned on Gymnasium swings the pendulum up there, and on the ODE it
# overshoots and spins it round: a policy is learned for the step it was trained on.
# The gap between a simulator and the physics it approximates is itself a transfer
# problem, of the kind Trapper Keeper addresses.

# %% [markdown]
# The ODE plant keeps the symbolic form: `step_function` is an SX `casadi.Function`
# (the RK4 steps written out), so CasADi differentiates it, embeds it in an MPC problem
# and generates C from it, as for the hand-derived plants. Its linearisation at the top:

# %%
xs, us = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
step = ode_plant.step_function
x_next = step(xs, us)
jac = ca.Function("linearise", [xs, us], [ca.jacobian(x_next, xs), ca.jacobian(x_next, us)])
A, B = (np.asarray(M) for M in jac([0.0, 0.0], [0.0]))
print(f"x_next ≈ A x + B u at the top: A = {np.round(A, 3).tolist()}, "
      f"B = {np.round(B, 4).ravel().tolist()}; "
      f"unstable eigenvalue {np.abs(np.linalg.eigvals(A)).max():.3f} per step")
gen = ca.CodeGenerator("pendulum_step.c")
gen.add(step)
print(f"C code of the step: {len(gen.dump().splitlines())} lines")

# %% [markdown]
# The registered `pendulum_ode` plant is this pendulum's ODE (with `m`, `l`, `g` as
# parameters), and `models.plants.pendulum.pendulum_gym_step` is the Euler map above.

# %%
seconds = time.perf_counter() - t_start
write_json_atomic(OUT / "your_own_plant.json", {
    "quick": QUICK, "seed": SEED, "seconds": seconds, "steps": STEPS,
    "source_rewards": log.rewards.tolist(),
    "source_env_returns": [r.plant_log["env_return"] for r in log.records],
    "source_learned": [pendulum_upright(r.states, 0.1) for r in log.records],
    "runs": [r.to_dict() for r in runs],
    "same_start": {"gym_reward": float(R_gym.sum()), "euler_reward": float(R_euler.sum()),
                   "ode_reward": float(R_ode.sum()), "euler_gap": gap_euler,
                   "max_angle_gap": float(gap.max()), "gap_04": float(gap[min(4, STEPS)])},
    "initial_warning": bool(caught), "jacobian_A": A.tolist(), "jacobian_B": B.tolist()})
print(f"this tutorial took {seconds:.0f} s")

# %% [markdown]
# To bring your own environment, the things to decide are the ones in section 1: the
# state (and a function from the observation when they differ), the angles, the target
# and the distance the reward measures, the initial distribution (given, or estimated
# and checked), the control period and the episode length; and what the environment's
# `terminated` and `truncated` mean for your task (the plant treats them as a failure:
# the rest of the episode scores 0). [The developer guide](../developing.md) lists what
# each registered plant is built from, and what another environment,
# `MountainCarContinuous-v0`, needed.
