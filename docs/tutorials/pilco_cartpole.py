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
# # PILCO on the cart-pole
#
# The swing-up of the dm-control cart-pole from about 20 s of interaction: one episode
# of random actions, then episodes of the learned policy; after each episode the GP
# dynamics model is refitted on all transitions so far and the policy is re-optimised on
# the model's *predicted* expected return (a rollout of Gaussian state distributions by
# moment matching, solved with IPOPT).
#
# At full size this runs the configuration of the swing-up study (50 RBF basis
# functions, horizon 40, up to 150 IPOPT iterations from the previous policy and from one
# fresh random policy, on two processes): a few minutes on two cores. That study reports
# 9 of 10 seeds learning the swing-up within 20 s of interaction; one run is not a
# success rate. `--quick` (or `TK_CASADI_QUICK=1`) runs a toy size that only shows the
# mechanics.

# %%
# %matplotlib inline
import os
import sys
import tempfile
from pathlib import Path

# MuJoCo picks its OpenGL backend when it is first imported: EGL for the video below
os.environ.setdefault("MUJOCO_GL", "egl")
QUICK = "--quick" in sys.argv or os.environ.get("TK_CASADI_QUICK") == "1"
OUT = Path(os.environ.get("TK_CASADI_TUTORIAL_OUT") or tempfile.mkdtemp(prefix="tutorial_"))
OUT.mkdir(parents=True, exist_ok=True)

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import models  # noqa: E402
from tk_casadi.errors import OptionError  # noqa: E402
from tk_casadi.learner import Learner, LearnerOptions  # noqa: E402
from tk_casadi.search import SearchOptions  # noqa: E402
from tk_casadi.viz import plot_learning, render_episode  # noqa: E402

# %% [markdown]
# ## Settings
#
# `LearnerOptions` holds the loop's settings and `SearchOptions` the policy search's; both
# are frozen dataclasses validated on construction.

# %%
if QUICK:
    options = LearnerOptions(episodes=1, n_basis=5, horizon=10,
                             search=SearchOptions(max_iter=5))
else:
    options = LearnerOptions(
        episodes=4, n_basis=50, horizon=40,
        search=SearchOptions(max_iter=150, max_wall_time=300.0, random_starts=1, workers=2,
                             min_improvement=0.05, stall_iterations=25,
                             lbfgs_initialization="scalar2"))
plant = models.load("cartpole")
print(plant.name, plant.state_names, "dt", plant.dt, "s,", plant.episode_steps, "steps")

# %% [markdown]
# ## Learn
#
# `Learner.run` returns a `LearningLog`: one `EpisodeRecord` per episode (real and
# predicted reward, data size, timings, IPOPT's status, the trajectory and the model's
# predicted trajectory), the final policy and the final model.

# %%
def show(rec):
    print(f"episode {rec.episode} ({rec.kind:6s}) reward {rec.reward:6.2f}  predicted "
          f"{rec.predicted_return:6.2f}  transitions {rec.n_real:3d}  search "
          f"{rec.search_seconds:5.1f} s  {rec.search_status}", flush=True)


log = Learner(plant, options, on_episode=show).run(np.random.default_rng(4))

# %% [markdown]
# The task counts as *learned* in an episode when the pole tip stays within 0.1 m of the
# upright target for the whole last second.

# %%
last = log.records[-1]
tip = np.array([plant.distance(x) for x in last.states])
learned = bool(tip[-10:].max() < 0.1)
print(f"last episode: reward {last.reward:.1f} of {plant.episode_steps}, tip distance in "
      f"the last second <= {tip[-10:].max():.3f} m: learned = {learned}")

# %% [markdown]
# ## What the model predicted and what happened
#
# Left: real and predicted reward per episode. Right: the last episode's states (blue)
# against the model's predicted mean ± 2σ for the policy that ran (orange): the picture
# PILCO users know. `tk-casadi learn --plot FILE` draws the same figure.

# %%
fig = plot_learning(log, OUT / "pilco_cartpole.png", state_names=plant.state_names,
                    dt=plant.dt)
plt.show()

# %% [markdown]
# ## A video of the last episode
#
# `render_episode` replays the states through MuJoCo's offscreen renderer (needs
# `MUJOCO_GL=egl` or `osmesa`; `tk-casadi learn --video FILE` does the same).

# %%
try:
    gif = render_episode(plant, last.states, OUT / "pilco_cartpole.gif", width=200,
                         height=150)
    print(f"wrote {gif} ({gif.stat().st_size / 1e3:.0f} kB)")
    if "ipykernel" in sys.modules:  # in a notebook: show it
        import base64

        from IPython.display import HTML, display

        data = base64.b64encode(gif.read_bytes()).decode()
        display(HTML(f'<img src="data:image/gif;base64,{data}" alt="last episode">'))
except OptionError as exc:
    print(f"no video here: {exc}")

# %% [markdown]
# ## Keep the result
#
# `tk-casadi learn --out run.json` writes the episode log together with the final model's
# training data and hyper-parameters and the policy's parameters, which is what
# `tk-casadi export` reads. From Python the same record is
# `tk_casadi.export.run_record(log, plant)`:

# %%
from tk_casadi.export import ExportBundle, run_record  # noqa: E402
from tk_casadi.results import write_json_atomic  # noqa: E402

record = {"plant": plant.name, "seed": 4, "theta": log.theta.tolist(),
          "episodes": log.summary(), **run_record(log, plant)}
path = write_json_atomic(OUT / "pilco_cartpole_run.json", record)
bundle = ExportBundle.from_log(log, plant)
print(f"wrote {path}: {bundle.model.n_points} transitions in the final model, policy with "
      f"{bundle.policy.n_params} parameters")

# %% [markdown]
# Next: [export the policy and call it from C](export_c.py), or
# [control the cart-pole with MPC on the learned model](mpc_gp.py).
