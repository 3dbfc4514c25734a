"""Gaussian propagation of the state distribution through policy and GP dynamics.

One control step (PILCO's ``propagate``), for a state ``x ~ N(m, s)`` of dimension D:

1. trig augmentation: ``z = [x, sin x_i, cos x_i, ...]`` (D1 = D + 2A), with cross terms;
2. the policy acts on ``z[policy_inputs]``: ``u ~ N(Mu, Su)``, with ``cov[z, u]``;
3. the GP dynamics model acts on ``[z[gp_inputs], u]`` and predicts the delta ``Δ``;
4. ``m' = m + M_Δ``, ``s' = s + S_Δ + C + C^T`` with ``C = cov[x, Δ]``.

The expected reward of eq. (10) is taken at every predicted state (``t = 1..H``) from the
trig-augmented distribution. One step is one ``casadi.Function``; the horizon expands it
``H`` times into one MX graph (see :func:`build_return_function` for why this beats ``H``
call nodes or ``mapaccum`` here).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from tk_casadi.gp import GPModel, SparseGPModel
from tk_casadi.gp.moment_matching import gp_moments_graph
from tk_casadi.moments import saturating_cost_graph, trig_moments_graph
from tk_casadi.native.fused_moments import fused_gp_moments
from tk_casadi.plant import Plant, augment_angles
from tk_casadi.policy import Policy
from tk_casadi.validation import Fields

__all__ = ["DynamicsData", "RolloutSpec", "augmented_inputs", "augmented_moments",
           "build_return_function", "build_step_function"]


@dataclass(frozen=True)
class RolloutSpec:
    """What the rollout needs to know about the task.

    Attributes
    ----------
    state_dim : int, D
    angle_indices : tuple of int, angle dimensions of the state
    horizon : int, H (number of predicted steps)
    reward_W : (D1, D1) weight of the saturating reward on the augmented state
    reward_target : (D1,) augmented target ``phi(x*)``
    """

    state_dim: int
    angle_indices: tuple[int, ...]
    horizon: int
    reward_W: np.ndarray
    reward_target: np.ndarray

    def __post_init__(self) -> None:
        f = Fields(self)
        f.integer("state_dim", "horizon", minimum=1)
        object.__setattr__(self, "angle_indices", tuple(self.angle_indices))
        f.require(all(isinstance(i, (int, np.integer)) and 0 <= i < self.state_dim
                      for i in self.angle_indices),
                  f"angle_indices {self.angle_indices} out of range for state_dim "
                  f"{self.state_dim}")
        D1 = self.aug_dim
        W = np.asarray(self.reward_W, dtype=float)
        z = np.asarray(self.reward_target, dtype=float).reshape(-1)
        f.require(W.shape == (D1, D1) and z.shape == (D1,),
                  f"reward_W must be {(D1, D1)} and reward_target ({D1},) on the augmented "
                  f"state, got {W.shape} and {z.shape}")
        object.__setattr__(self, "reward_W", W)
        object.__setattr__(self, "reward_target", z)

    @property
    def aug_dim(self) -> int:
        """D1 = D + 2A."""
        return self.state_dim + 2 * len(self.angle_indices)

    @property
    def model_inputs(self) -> tuple[int, ...]:
        """Indices into the augmented state seen by policy and GP: raw angles are dropped
        and replaced by their ``(sin, cos)`` pairs (PILCO's ``poli``/``dyni``)."""
        keep = [i for i in range(self.state_dim) if i not in self.angle_indices]
        return tuple(keep) + tuple(range(self.state_dim, self.aug_dim))

    @classmethod
    def from_plant(cls, plant: Plant, horizon: int | None = None) -> RolloutSpec:
        """Build the spec from a plant (see :class:`tk_casadi.plant.Plant`)."""
        return cls(state_dim=plant.state_dim, angle_indices=tuple(plant.angle_indices),
                   horizon=plant.episode_steps if horizon is None else horizon,
                   reward_W=plant.reward_spec.W,
                   reward_target=augment_angles(plant.target, plant.angle_indices))


def augmented_inputs(spec: RolloutSpec, X: np.ndarray) -> np.ndarray:
    """The model input ``z[model_inputs]`` of states ``X`` (N, D) -> (N, len(model_inputs))."""
    X = np.atleast_2d(np.asarray(X, dtype=float))
    parts = [X]
    for i in spec.angle_indices:
        parts.append(np.stack([np.sin(X[:, i]), np.cos(X[:, i])], axis=1))
    Z = np.concatenate(parts, axis=1)
    return Z[:, list(spec.model_inputs)]


@dataclass(frozen=True)
class DynamicsData:
    """The numbers of a fitted GP dynamics model, as the rollout embeds them.

    Attributes
    ----------
    inputs : (n, d_z + F) training inputs ``[z[model_inputs], u]`` (for a sparse model the
        M inducing inputs, and n reads M below)
    beta : (n, D) posterior weights, one column per state delta
    iK : (D, n, n) inverse kernel matrices (for the model-uncertainty term)
    log_hyp : (d_z + F + 2, D)
    """

    inputs: np.ndarray
    beta: np.ndarray
    iK: np.ndarray
    log_hyp: np.ndarray

    @classmethod
    def from_model(cls, model: GPModel | SparseGPModel) -> DynamicsData:
        """From a full or a sparse (FITC) GP model.

        A :class:`~tk_casadi.gp.SparseGPModel` enters with its inducing inputs as
        ``inputs``, its FITC weights as ``beta`` and ``K_mm^-1 - Q^-1`` as ``iK`` (PILCO
        ``gp1``); the step graph and the compiled routines are the same.
        """
        post = model.posterior
        centres = model.inducing if isinstance(model, SparseGPModel) else model.inputs
        return cls(inputs=np.asarray(centres), beta=post.beta, iK=post.iK,
                   log_hyp=np.asarray(model.log_hyp))


def _step_graph(data: DynamicsData, policy: Policy, spec: RolloutSpec, m, s, theta,
                use_kernel: bool = True, pre=None):
    D, D1 = spec.state_dim, spec.aug_dim
    F = policy.action_dim
    mi = list(spec.model_inputs)
    # 1. trig augmentation
    ma, sa = _augment_graph(spec, m, s)
    # 2. policy on z[mi]
    mp, sp = ma[mi], sa[mi, mi]
    Mu, Su, Cu = policy.moments(theta, mp, sp, pre)
    czu = ca.mtimes(sa[:, mi], Cu)  # cov[z, u], D1 x F
    mj = ca.vertcat(ma, Mu)
    sj = ca.vertcat(ca.horzcat(sa, czu), ca.horzcat(czu.T, Su))
    # 3. GP on [z[mi], u]
    gi = mi + list(range(D1, D1 + F))
    fused = fused_gp_moments(data.inputs, data.beta, data.iK, data.log_hyp, mj[gi],
                             sj[gi, gi], True) if use_kernel else None
    if fused is not None:  # all n-point work in one compiled node
        Md, Sd, Vd = fused
    else:
        Md, Sd, Vd = gp_moments_graph(
            ca.DM(data.inputs), ca.DM(data.beta), [ca.DM(data.iK[a]) for a in range(D)],
            ca.DM(data.log_hyp), mj[gi], sj[gi, gi], True)
    C = ca.mtimes(sj[:D, gi], Vd)  # cov[x, Δ]
    # 4. next state
    m_next = m + Md
    s_next = s + Sd + C + C.T
    s_next = (s_next + s_next.T) / 2
    return m_next, s_next, Mu, Su


def _augment_graph(spec: RolloutSpec, m, s):
    """Joint moments of ``z = [x, sin x_i, cos x_i, ...]`` for ``x ~ N(m, s)`` (CasADi)."""
    if not spec.angle_indices:
        return m, s
    Mt, Vt, Ct = trig_moments_graph(m, s, list(spec.angle_indices))
    sc = ca.mtimes(s, Ct)
    return ca.vertcat(m, Mt), ca.vertcat(ca.horzcat(s, sc), ca.horzcat(sc.T, Vt))


def augmented_moments(spec: RolloutSpec, m, s):
    """Mean (D1,) and covariance (D1, D1) of the trig-augmented state at ``x ~ N(m, s)``.

    Numbers in, NumPy out; CasADi symbols in, expressions out.
    """
    if isinstance(m, (ca.SX, ca.MX)) or isinstance(s, (ca.SX, ca.MX)):
        return _augment_graph(spec, m, s)
    D = spec.state_dim
    ma, sa = _augment_graph(spec, ca.DM(np.reshape(np.asarray(m, float), (D, 1))),
                            ca.DM(np.asarray(s, float)))
    return np.array(ma).reshape(-1), np.array(sa)


def _expected_reward_graph(spec: RolloutSpec, m, s):
    ma, sa = _augment_graph(spec, m, s)
    L, _ = saturating_cost_graph(ma, sa, ca.DM(spec.reward_target), ca.DM(spec.reward_W))
    return 1 - L


def build_step_function(data: DynamicsData, policy: Policy, spec: RolloutSpec,
                        use_kernel: bool = True) -> ca.Function:
    """One propagation step ``(m, s, theta) -> (m_next, s_next, r_next)`` as an MX Function.

    ``r_next`` is the expected reward (eq. 10) at the predicted state. With
    ``use_kernel`` (default) the n-point part of the GP moment matching runs in the
    compiled routine of :mod:`tk_casadi.native.fused_moments` when it can be built (first
    derivatives only); ``use_kernel=False`` keeps the graph pure MX (what symbolic export
    and ``serialize`` need).
    """
    D = spec.state_dim
    m = ca.MX.sym("m", D)
    s = ca.MX.sym("s", D, D)
    theta = ca.MX.sym("theta", policy.n_params)
    m1, s1, _, _ = _step_graph(data, policy, spec, m, s, theta, use_kernel)
    r1 = _expected_reward_graph(spec, m1, s1)
    return ca.Function("rollout_step", [m, s, theta], [m1, s1, r1],
                       ["m", "s", "theta"], ["m_next", "s_next", "r_next"])


def _step_function_pre(data: DynamicsData, policy: Policy, spec: RolloutSpec,
                       use_kernel: bool, pre_shape) -> ca.Function:
    """:func:`build_step_function` with the policy's :meth:`~Policy.precompute` as a
    fourth input ``(m, s, theta, pre)``."""
    D = spec.state_dim
    m = ca.MX.sym("m", D)
    s = ca.MX.sym("s", D, D)
    theta = ca.MX.sym("theta", policy.n_params)
    pre = ca.MX.sym("pre", *pre_shape)
    m1, s1, _, _ = _step_graph(data, policy, spec, m, s, theta, use_kernel, pre)
    r1 = _expected_reward_graph(spec, m1, s1)
    return ca.Function("rollout_step", [m, s, theta, pre], [m1, s1, r1],
                       ["m", "s", "theta", "pre"], ["m_next", "s_next", "r_next"])


def build_return_function(data: DynamicsData, policy: Policy, spec: RolloutSpec,
                          step: ca.Function | None = None,
                          use_kernel: bool = True, inline: bool = True,
                          precompute_policy: bool = False) -> ca.Function:
    """Expected return ``(theta, m0, s0) -> J = sum_{t=1..H} E[r(x_t)]`` as an MX Function.

    Also returns the predicted means (D, H) and variances (D, H) of the trajectory.

    With ``inline`` (default) the step graph is expanded ``H`` times into one MX graph
    (about 0.9k instructions per step, built in a fraction of a second). Reverse mode then
    reuses the one forward sweep; with ``inline=False`` the horizon holds ``H`` call nodes
    of the step Function, whose adjoints each re-run the step's forward sweep. Measured at
    n = 300, H = 40: return + gradient 0.24 s inlined against 0.40 s with call nodes.

    With ``precompute_policy`` (and no ``step`` given) the policy's theta-only part
    (:meth:`~tk_casadi.policy.Policy.precompute`: the RBF network's N x N solve for its
    weights) is computed once and fed to every step, instead of once per step. The
    return is bit-identical; the gradient differs by rounding (2e-13 relative measured),
    which is enough to move IPOPT's path. Measured (cart-pole, 50 RBFs, H = 40, CPU):
    return + gradient 0.0285 -> 0.0178 s at n = 40, about 10 ms less at every n.
    """
    D = spec.state_dim
    theta = ca.MX.sym("theta", policy.n_params)
    pre = policy.precompute(theta) if step is None and precompute_policy else None
    if step is None:
        step = (build_step_function(data, policy, spec, use_kernel) if pre is None
                else _step_function_pre(data, policy, spec, use_kernel, pre.shape))
    extra = [] if pre is None else [pre]  # the policy's theta-only part, once (not H times)
    m0 = ca.MX.sym("m0", D)
    s0 = ca.MX.sym("s0", D, D)
    m, s = m0, s0
    J = 0
    means, variances = [], []
    for _ in range(spec.horizon):
        m, s, r = step.call([m, s, theta, *extra], inline, False)
        J = J + r
        means.append(m)
        variances.append(ca.diag(s))
    return ca.Function("expected_return", [theta, m0, s0],
                       [J, ca.horzcat(*means), ca.horzcat(*variances)],
                       ["theta", "m0", "s0"], ["J", "means", "variances"])
