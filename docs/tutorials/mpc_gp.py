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
# # Model-predictive control with a transferred GP model
#
# PILCO's product is a policy, but its GP dynamics model is useful on its own. Here the
# model is one that **Trapper Keeper transferred**: the target GP of a run that started
# from the cart-pole with a 0.5 kg pole and learned the pole twice as heavy (1.0 kg) in
# five episodes, with prototypes made from the light pole's transitions filling its
# training set (see [the transfer tutorial](transfer_cartpole.py)). That model is the
# prediction model of an IPOPT-solved MPC that swings up and balances the heavy pole,
# compared in closed loop with the RBF policy the same run learned on it.
#
# **Formulation.** Every control step solves, with CasADi's `Opti` and IPOPT,
#
#     minimise    sum_{k=1..N} (1 - exp(-|tip(x_k) - tip*|^2 / (2 w^2))) + rho u_{k-1}^2
#     subject to  x_0 = measured state,  x_{k+1} = f(x_k, u_k),  -1 <= u_k <= 1,
#
# with **mean propagation**: `f` is the GP's predicted mean of the next state (the
# exported `cartpole_dynamics` function), so the MPC plans on the model's most likely
# trajectory and ignores its uncertainty (moment matching would carry the variance, at a
# higher cost per iteration). The cost is PILCO's saturating cost on the pole tip's
# distance to the upright target, with a wider `w` than the task's 0.25 m so that the
# gradient is informative from the bottom, plus a small action penalty. The first action
# is applied, the solution is shifted and reused as the next initial guess.
#
# The last part puts the cart on a **finite track** (the dm-control rail back at
# `|x| <= 0.4 m`) and gives the MPC the same chance constraint the policy search keeps
# (`tk_casadi.constraints.StateBound`, see the constraints guide): `|x_k| <= 0.4 m` with
# probability `>= 0.95` at every predicted step, through a propagated variance.
#
# `--quick` (or `TK_CASADI_QUICK=1`) runs one start for 3 s instead of ten starts for
# 4 s each.

# %%
# %matplotlib inline
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")
QUICK = "--quick" in sys.argv or os.environ.get("TK_CASADI_QUICK") == "1"
OUT = Path(os.environ.get("TK_CASADI_TUTORIAL_OUT") or tempfile.mkdtemp(prefix="tutorial_"))
OUT.mkdir(parents=True, exist_ok=True)


def tutorial_dir() -> Path:
    """This file's folder (also when run as a notebook from the repository or docs)."""
    if "__file__" in globals():
        return Path(__file__).resolve().parent
    for cand in (Path.cwd(), Path.cwd() / "docs" / "tutorials"):
        if (cand / "data").is_dir():
            return cand
    raise FileNotFoundError("run this tutorial from the repository or docs/tutorials")


import hashlib  # noqa: E402

import casadi as ca  # noqa: E402
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import models  # noqa: E402
from tk_casadi import export as ex  # noqa: E402
from tk_casadi.constraints import StateBound, nlp_constraints  # noqa: E402
from tk_casadi.errors import DataError  # noqa: E402
from tk_casadi.results import config_hash, read_json  # noqa: E402
from tk_casadi.transfer import ALGORITHMS, load_source, rpt, shipped_source  # noqa: E402
from tk_casadi.transfer.metrics import task_scale  # noqa: E402

STARTS = 1 if QUICK else 10      # initial states drawn from the plant's distribution
TRACK = 0.4                      # m, half length of the rail in the last part
STEPS = 30 if QUICK else 40      # closed-loop steps (dt = 0.1 s)
HORIZON = 15                     # MPC prediction steps (1.5 s)
WIDTH = 0.5                      # m, width of the MPC's saturating cost
RHO = 0.01                       # action penalty

# %% [markdown]
# ## The transferred model
#
# The run is stored in `data/cartpole_tk_run.json`, written by
# `python docs/tutorials/data/make_cartpole_tk_run.py` (about a minute on one core):
# `tk_simple_residual` (Trapper Keeper, naive filter, residual reading) from the source
# artefact shipped with the package to the 1.0 kg pole, 1 + 4 target episodes, 60 IPOPT
# iterations per policy search, seed 1 (the settings of `tk-casadi demo`; the same run as
# the `tk_simple_residual` row of the transfer tutorial at full size). It is a result
# file with its configuration and the configuration's SHA-256, and it holds the final GP
# model (real rows and the remaining prototypes, with the hyper-parameters) and policy in
# the layout `tk_casadi.export.read_run` reads.
#
# Before the model is used, `read_transfer_run` checks that the file is what it says: its
# configuration and its data match their SHA-256; it was made from *this* package's
# shipped source (the SHA-256 of the source's manifest), by a Trapper Keeper row, for a
# pole twice the source's; the recorded R/P/T are those of its rewards on the task's reward
# scale (40-step episodes, the cart-pole's success level); the model has as
# many rows as the run's last episode fitted; and `read_run` checks every array's shape.

# %%
RUN = tutorial_dir() / "data" / "cartpole_tk_run.json"


def read_transfer_run(path: Path) -> tuple[ex.ExportBundle, dict]:
    """The bundle (model, policy) of a stored Trapper Keeper run, after checking it."""
    rec = read_json(path)
    cfg = rec.get("config") if isinstance(rec, dict) else None
    if not isinstance(cfg, dict) or rec.get("config_hash") != config_hash(cfg):
        raise DataError(f"{path}: the configuration does not match its hash")
    data = {k: v for k, v in rec.items()
            if k not in ("config", "config_hash", "versions", "payload_sha256")}
    if rec.get("payload_sha256") != config_hash(data):
        raise DataError(f"{path}: the data were changed after the run wrote them")
    src_dir = shipped_source()
    src_sha = hashlib.sha256((src_dir / "manifest.json").read_bytes()).hexdigest()
    if cfg.get("source_manifest_sha256") != src_sha:
        raise DataError(f"{path}: made from another source artefact than {src_dir}")
    if cfg.get("algorithm") not in ALGORITHMS or not cfg["algorithm"].startswith("tk_"):
        raise DataError(f"{path}: not a Trapper Keeper run ({cfg.get('algorithm')!r})")
    source = load_source(src_dir)
    want = dict(source.plant_params, pole_mass=cfg["factor"] * source.plant_params["pole_mass"])
    if cfg["factor"] != 2.0 or cfg.get("plant_params") != want:
        raise DataError(f"{path}: the target is not the pole twice as heavy")
    run = rec["run"]
    b = ex.read_run(path)
    target = models.load(source.plant_name, **want)
    steps = rec["run_config"]["options"]["episode_steps"] or target.episode_steps
    if tuple(rpt(run["rewards"], **task_scale(target, steps))) != (run["R"], run["P"],
                                                                   run["T"]):
        raise DataError(f"{path}: the recorded R/P/T are not those of the rewards")
    last = run["episodes"][-1]
    if (b.plant.params != want or b.model.n_points != last["n_real"] + last["n_prototypes"]
            or b.theta.tolist() != run["theta"]):
        raise DataError(f"{path}: the model or policy is not the run's last one")
    return b, rec


bundle, record = read_transfer_run(RUN)
run = record["run"]
print(f"{record['config']['algorithm']} on {bundle.plant.name} {bundle.plant.params}")
print(f"target rewards per episode: {', '.join(f'{r:.1f}' for r in run['rewards'])} "
      f"(R {run['R']:.1f}, P {run['P']:.1f}, T {run['T']})")
last = run["episodes"][-1]
print(f"GP on {bundle.model.n_points} rows ({last['n_real']} real, {last['n_prototypes']} "
      f"prototypes); {type(bundle.policy).__name__}")

# %%
# the simulator: the heavy pole, built from the bundle's recorded parameters
plant = models.load(bundle.plant.name, **bundle.plant.params)
assert plant.params.pole_mass == 1.0

# %% [markdown]
# The MPC uses the exported, reloaded functions: what works here works for a CasADi
# program that only has the export folder.

# %%
ex.export(bundle, OUT / "mpc_export", formats=("casadi",))
loaded = ex.load(OUT / "mpc_export")
dynamics = loaded["dynamics"]   # (x, u) -> (mean of the next state, variance)
policy = loaded["policy"]       # x -> u
print(dynamics)

# %% [markdown]
# ## The MPC problem
#
# Built once with the initial state as a parameter; each control step only changes the
# parameter value and the initial guess.

# %%
l = plant.params.pole_length
D, F = plant.state_dim, plant.action_dim


def tip_error(x):
    """Pole tip minus the upright target tip (0, l) (theta = pi upright)."""
    return ca.vertcat(x[0] + l * ca.sin(x[2]), -l * ca.cos(x[2]) - l)


# one step of the model with the Jacobian of its mean with respect to the state, for the
# variance propagation of the constrained MPC below
xs, us = ca.MX.sym("x", D), ca.MX.sym("u", F)
mean_s, var_s = dynamics(xs, us)
dynamics_jac = ca.Function("dynamics_jac", [xs, us], [mean_s, var_s, ca.jacobian(mean_s, xs)])


def plan_variances(X: np.ndarray, U: np.ndarray, error_var: np.ndarray) -> np.ndarray:
    """State variances (D, N) along a plan, linearised: ``S_0 = 0`` (the state is measured),
    ``S_{k+1} = A_k S_k A_k^T + diag(var_k + error_var)`` with ``A_k`` the Jacobian of the
    GP mean and ``var_k`` its latent variance at ``(X_k, U_k)``, and ``error_var`` (D,) the
    variance of the model's one-step errors measured on the plant so far."""
    S, out = np.zeros((D, D)), []
    for k in range(HORIZON):
        _, var, A = (np.array(v, dtype=float) for v in dynamics_jac(X[:, k], U[:, k]))
        S = A @ S @ A.T + np.diag(var.ravel() + error_var)
        out.append(np.diag(S))
    return np.array(out).T


def build_mpc(bounds=()):
    """The MPC's Opti problem (built once): variables, parameters and solver; with
    ``bounds`` (StateBound), their chance constraints on the predicted states, whose
    variances are a parameter set before each solve."""
    opti = ca.Opti()
    X = opti.variable(D, HORIZON + 1)
    U = opti.variable(F, HORIZON)
    x_now = opti.parameter(D)
    V = opti.parameter(D, HORIZON) if bounds else None
    cost = 0
    opti.subject_to(X[:, 0] == x_now)
    for k in range(HORIZON):
        opti.subject_to(X[:, k + 1] == dynamics(X[:, k], U[:, k])[0])
        cost += 1 - ca.exp(-ca.sumsqr(tip_error(X[:, k + 1])) / (2 * WIDTH**2))
        cost += RHO * ca.sumsqr(U[:, k])
    if bounds:
        opti.subject_to(nlp_constraints(bounds, X[:, 1:], V) <= 0)
    opti.subject_to(opti.bounded(plant.action_low[0], U, plant.action_high[0]))
    opti.minimize(cost)
    # expand: evaluate the NLP as a scalar (SX) graph, ~1.4x faster here than the MX graph
    opti.solver("ipopt", {"print_time": False, "expand": True},
                {"print_level": 0, "sb": "yes", "max_iter": 100, "tol": 1e-6,
                 "acceptable_tol": 1e-4})
    return opti, X, U, x_now, V


FREE = build_mpc()


class MPC:
    """Receding-horizon controller with a shifted warm start."""

    def __init__(self, x0: np.ndarray, problem=FREE) -> None:
        self.problem = problem
        self.X = np.tile(np.asarray(x0, float)[:, None], (1, HORIZON + 1))
        self.U = np.zeros((F, HORIZON))
        self.iterations: list[int] = []
        self.seconds: list[float] = []
        self.errors: list[np.ndarray] = []  # the model's one-step errors on the plant

    def __call__(self, x: np.ndarray) -> np.ndarray:
        opti, X, U, x_now, V = self.problem
        if self.iterations:  # the last plan's first prediction against what happened
            self.errors.append(x - self.X[:, 0])
        self.X[:, 0] = x
        opti.set_value(x_now, x)
        if V is not None:  # the margins of this solve: variances along the shifted plan
            error_var = np.mean(np.square(self.errors), axis=0) if self.errors \
                else np.zeros(D)
            opti.set_value(V, plan_variances(self.X, self.U, error_var))
        opti.set_initial(X, self.X)
        opti.set_initial(U, self.U)
        t0 = time.perf_counter()
        try:
            sol = opti.solve()
            Xs, Us = sol.value(X), sol.value(U)
        except RuntimeError:  # no convergence in max_iter: use the last iterate
            Xs, Us = opti.debug.value(X), opti.debug.value(U)
        self.seconds.append(time.perf_counter() - t0)
        self.iterations.append(int(opti.stats()["iter_count"]))
        Us = np.reshape(Us, (F, HORIZON))
        self.X = np.hstack([Xs[:, 1:], Xs[:, -1:]])
        self.U = np.hstack([Us[:, 1:], Us[:, -1:]])
        return Us[:, 0]


# %% [markdown]
# ## Closed loop on the simulator
#
# Both controllers start from the same initial states, drawn from the plant's
# initial-state distribution `N(0, 0.1^2 I)` (pole hanging down).

# %%
def run(controller, x0: np.ndarray, on=plant) -> np.ndarray:
    x = on.reset(np.random.default_rng(0), x0=x0)
    states = [x]
    for _ in range(STEPS):
        x = on.step(np.clip(controller(x), on.action_low, on.action_high))
        states.append(x)
    return np.array(states)


def reward(states: np.ndarray) -> float:
    return float(sum(plant.reward(x) for x in states[1:]))


def tip_distance(states: np.ndarray) -> np.ndarray:
    return np.array([plant.distance(x) for x in states])


starts = np.random.default_rng(2026).multivariate_normal(plant.initial_mean,
                                                         plant.initial_cov, size=STARTS)
results = []
for i, x0 in enumerate(starts):
    mpc = MPC(x0)
    X_mpc = run(mpc, x0)
    X_pol = run(lambda x: np.array(policy(x)).ravel(), x0)
    results.append((X_mpc, X_pol, mpc))
    print(f"start {i}: reward MPC {reward(X_mpc):5.1f}, RBF policy {reward(X_pol):5.1f}   "
          f"(MPC: median {np.median(mpc.seconds):.2f} s, {int(np.median(mpc.iterations))} "
          f"IPOPT iterations per step; tip in the last second <= "
          f"{tip_distance(X_mpc)[-10:].max():.3f} m)")

# %% [markdown]
# The task's success criterion: the tip within 0.1 m of the target for the whole last
# second.

# %%
up_mpc = [bool(tip_distance(r[0])[-10:].max() < 0.1) for r in results]
up_pol = [bool(tip_distance(r[1])[-10:].max() < 0.1) for r in results]
print(f"upright at the end: MPC {sum(up_mpc)} of {STARTS}, RBF policy {sum(up_pol)} of "
      f"{STARTS}")
assert up_mpc[0], "the MPC did not bring the pole upright from the first start"
if STARTS > 1:
    from scipy import stats

    diff = np.array([reward(a) - reward(b) for a, b, _ in results])
    half = stats.t.ppf(0.975, STARTS - 1) * diff.std(ddof=1) / np.sqrt(STARTS)
    print(f"reward MPC - RBF policy over {STARTS} starts: {diff.mean():.2f} "
          f"(95 % interval {diff.mean() - half:.2f} .. {diff.mean() + half:.2f})")

# %%
t = plant.dt * np.arange(STEPS + 1)
fig, axes = plt.subplots(1, 3, figsize=(13, 3.2))
for i, (X_mpc, X_pol, _) in enumerate(results):
    kw = {"alpha": 0.8 if i == 0 else 0.3, "lw": 1.5 if i == 0 else 0.8}
    axes[0].plot(t, tip_distance(X_mpc), "C0", label="MPC" if i == 0 else None, **kw)
    axes[0].plot(t, tip_distance(X_pol), "C1", label="RBF policy" if i == 0 else None, **kw)
    axes[1].plot(t, X_mpc[:, 2], "C0", **kw)
    axes[1].plot(t, X_pol[:, 2], "C1", **kw)
    axes[2].plot(t, X_mpc[:, 0], "C0", **kw)
    axes[2].plot(t, X_pol[:, 0], "C1", **kw)
axes[0].axhline(0.1, color="k", ls=":", lw=0.8)
axes[0].set_ylabel("tip distance to target (m)")
axes[1].set_ylabel("theta (rad)")
axes[2].set_ylabel("cart position x (m)")
for ax in axes:
    ax.set_xlabel("time (s)")
axes[0].legend()
fig.suptitle("closed loop, cart-pole with a 1.0 kg pole: MPC on the transferred GP's "
             "mean vs the RBF policy of the same run")
fig.tight_layout()
fig.savefig(OUT / "mpc_gp.png", dpi=110)
plt.show()

# %% [markdown]
# ## On a finite track: the MPC with a chance constraint
#
# The same simulator with its rail back at `|x| <= 0.4 m` (`track_limit`; MuJoCo's joint
# limit stops the cart, and every step in which it reaches the end is a `track_limit`
# event of the plant). The unconstrained MPC above moves the cart up to 0.45 m from the
# first start while it swings the pole up. The constrained MPC adds, for every predicted
# step `k`,
#
#     m_k + kappa sqrt(S_k) <= 0.4   and   -0.4 <= m_k - kappa sqrt(S_k)
#
# on the cart position, with `kappa = 1.96` (a risk of 0.05 split over the two sides; the
# Gaussian quantile) and `S_k` the variance propagated by linearising the GP mean,
# `S_{k+1} = A_k S_k A_k^T + diag(var_k + e)` with `A_k` its Jacobian, `var_k` its latent
# variance and `e` the variance of the model's one-step errors on the plant, measured by
# the controller as it runs (the shifted plan's first state against the state that
# followed; zero before the first step). The GP's own variance is not enough: near its
# data it is tiny (its noise standard deviation for `x` is 0.2 mm per step), while the
# transferred model's mean is off the heavy pole's physics by up to centimetres over a
# swing, and with the GP's variance alone the constrained MPC reached the rail in 4 steps
# against the free MPC's 5. A constraint on the model's prediction is only as good as the
# model (see "What moment matching's Gaussian can and cannot promise" in the constraints
# guide).
#
# The variances are evaluated along the previous plan (shifted) before each solve and enter
# the NLP as parameters, so each solve constrains the planned means with a fixed margin:
# with the propagation inside the NLP, its exact Hessian (expanded to a scalar graph) took
# 4 GB and minutes to build. (The policy search propagates by moment matching instead.)
# The rows are those of the policy search's `StateBound`, one per step
# (`aggregate="none"`: here the states are NLP variables, so each row's Jacobian is cheap).

# %%
railed = models.load(bundle.plant.name, **dict(bundle.plant.params, track_limit=TRACK))
track = StateBound(0, -TRACK, TRACK, risk=0.05, aggregate="none")
CONSTRAINED = build_mpc([track])
on_track = []
for i, x0 in enumerate(starts):
    free, constrained = MPC(x0), MPC(x0, CONSTRAINED)
    X_free = run(free, x0, railed)
    hits_free = len(railed.events)
    X_con = run(constrained, x0, railed)
    hits_con = len(railed.events)
    on_track.append((X_free, X_con, hits_free, hits_con))
    print(f"start {i}: steps at the rail: MPC {hits_free}, constrained MPC {hits_con}; "
          f"max |x| {np.abs(X_free[:, 0]).max():.3f} / {np.abs(X_con[:, 0]).max():.3f} m; "
          f"reward {reward(X_free):5.1f} / {reward(X_con):5.1f} (constrained: median "
          f"{np.median(constrained.seconds):.2f} s per step)")
print(f"steps at the rail over {STARTS} starts: MPC {sum(r[2] for r in on_track)}, "
      f"constrained MPC {sum(r[3] for r in on_track)}")
assert on_track[0][2] > 0, "the unconstrained MPC did not reach the rail"
assert on_track[0][3] < on_track[0][2], "the constrained MPC reached the rail as often"

# %%
fig, ax = plt.subplots(figsize=(6, 3.2))
for i, (X_free, X_con, _, _) in enumerate(on_track):
    kw = {"alpha": 0.8 if i == 0 else 0.3, "lw": 1.5 if i == 0 else 0.8}
    ax.plot(t, X_free[:, 0], "C0", label="MPC" if i == 0 else None, **kw)
    ax.plot(t, X_con[:, 0], "C2", label="MPC with the chance constraint" if i == 0 else None,
            **kw)
for y in (-TRACK, TRACK):
    ax.axhline(y, color="k", lw=0.8)
ax.set_xlabel("time (s)")
ax.set_ylabel("cart position x (m)")
ax.legend(fontsize=8)
ax.set_title(f"the rail at |x| <= {TRACK} m")
fig.tight_layout()
fig.savefig(OUT / "mpc_gp_track.png", dpi=110)
plt.show()

# %% [markdown]
# **Cost.** The MPC solves a 79-variable NLP at every control step (the median time per
# step is printed above; compare it with the control period `dt = 0.1 s`), while the
# policy is one evaluation of an RBF network. The MPC needs no policy search, only the
# model; the policy needs no solver on board.
