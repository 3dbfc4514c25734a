"""Gymnasium's pendulum, as the Gymnasium environment and as a CasADi ODE.

Two registered plants share the physics of Gymnasium's ``Pendulum-v1`` (a uniform rod of
mass ``m`` and length ``l`` on a motor, ``θ = 0`` upright):

``gymnasium:Pendulum-v1``
    The Gymnasium environment itself through :class:`models.gymnasium.GymnasiumPlant`
    (needs the ``gymnasium`` extra). ``g`` goes to ``gymnasium.make``; ``m`` and ``l`` are
    set on the environment after it is made (Gymnasium exposes them as attributes).
``pendulum_ode``
    The same equation of motion written once as a CasADi expression,
    ``θ̈ = 3 g / (2 l) sin θ + 3 / (m l^2) τ``, and made a plant by
    :class:`models.ode.ODEPlant` (RK4). Gymnasium integrates it with one semi-implicit
    Euler step of 0.05 s and clips the speed to 8 rad/s; :func:`pendulum_gym_step` is that
    discrete map, exactly, for comparisons.

Conventions
-----------
* State ``[θ, θ̇]`` (rad, rad/s), ``θ = 0`` upright, ``θ = π`` hanging; ``θ`` is an angle
  (``angle_indices = (0,)``), continuous along an episode (not wrapped).
  Gymnasium observes ``(cos θ, sin θ, θ̇)``: :func:`pendulum_observation_to_state`.
* Action: the torque ``τ`` in ``[-max_torque, max_torque]`` (Gymnasium: 2 N m).
* Control period ``dt = 0.05 s * action_repeat`` (Gymnasium's 0.05 s step, each action
  held for ``action_repeat`` steps; default 2, i.e. 0.1 s), ``episode_steps`` per episode.
* Task (the registered default, a **swing-up**): start hanging, ``N((π, 0),
  initial_std^2 I)``, put into the environment with :func:`pendulum_set_state`
  (``start = "reset"`` uses Gymnasium's own start instead: uniform in ``θ`` over
  ``[-π, π]`` and in ``θ̇`` over ``[-1, 1]``, whose Gaussian estimate warns). Reward
  ``exp(-d^2 / (2 w^2))`` with ``d`` the distance of the rod's tip to the upright tip
  (``l`` times the chord between ``θ`` and 0), ``w = reward_width``.
* "Learned" (:func:`pendulum_upright`): the rod is within ``upright_angle`` (0.3 rad) of
  upright at every control step of the episode's last second.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from models.base import distance_reward
from models.registry import register
from tk_casadi.plant import SuccessCriterion
from tk_casadi.validation import Fields

__all__ = [
    "GYM_DT",
    "GymPendulumParams",
    "PendulumODEParams",
    "make_gym_pendulum",
    "make_pendulum_ode",
    "pendulum_gym_step",
    "pendulum_observation_to_state",
    "pendulum_ode",
    "pendulum_set_state",
    "pendulum_upright",
]

#: Gymnasium's pendulum time step (``PendulumEnv.dt``), s
GYM_DT = 0.05
#: Gymnasium's speed limit (``PendulumEnv.max_speed``), rad/s
GYM_MAX_SPEED = 8.0


@dataclass(frozen=True)
class GymPendulumParams:
    """Physical and task parameters of the pendulum (defaults: Gymnasium's ``Pendulum-v1``
    physics, the swing-up task of the module docstring).

    Attributes
    ----------
    g : float
        Gravitational acceleration in m/s^2 (``gymnasium.make`` argument; Gymnasium's 10).
    m : float
        Mass of the rod in kg (environment attribute; the transfer parameter).
    l : float
        Length of the rod in m (environment attribute).
    max_torque : float
        Torque bound in N m (environment attribute; the action space is rebuilt from it).
    action_repeat : int
        Gymnasium steps of 0.05 s per control step.
    episode_steps : int
        Control steps in one episode.
    reward_width : float
        Width ``w`` (m) of the saturating reward on the tip distance.
    start : str
        ``"hanging"`` (``N((π, 0), initial_std^2 I)``, set into the environment) or
        ``"reset"`` (Gymnasium's uniform start, estimated as a Gaussian from 200 resets).
    initial_std : float
        Standard deviation of both state entries at a hanging start.
    upright_angle : float
        Largest distance from upright (rad) over the last second that counts as learned.
    """

    g: float = 10.0
    m: float = 1.0
    l: float = 1.0
    max_torque: float = 2.0
    action_repeat: int = 2
    episode_steps: int = 40
    reward_width: float = 0.5
    start: str = "hanging"
    initial_std: float = 0.1
    upright_angle: float = 0.3

    def __post_init__(self) -> None:
        f = Fields(self)
        f.real("g", minimum=0.0)
        f.real("m", "l", "max_torque", "reward_width", "initial_std", "upright_angle",
               above=0.0)
        f.integer("action_repeat", "episode_steps", minimum=1)
        f.choice("start", ("hanging", "reset"))


@dataclass(frozen=True)
class PendulumODEParams(GymPendulumParams):
    """:class:`GymPendulumParams` plus the integration of the ODE plant.

    Attributes
    ----------
    substeps : int
        RK4 steps per control period.
    """

    substeps: int = 10

    def __post_init__(self) -> None:
        super().__post_init__()
        Fields(self).integer("substeps", minimum=1)
        Fields(self).require(self.start == "hanging", "the ODE plant starts hanging only",
                             field="start")


def pendulum_ode(x, u, p: GymPendulumParams):
    """``d[θ, θ̇]/dt`` of Gymnasium's pendulum (CasADi operations only).

    ``θ̈ = 3 g / (2 l) sin θ + 3 / (m l^2) τ``: a uniform rod (inertia ``m l^2 / 3`` about
    the pivot) with ``θ = 0`` upright. The torque is not clipped here (the plant clips
    actions), so the map stays smooth.
    """
    return ca.vertcat(x[1], 3 * p.g / (2 * p.l) * ca.sin(x[0]) + 3 / (p.m * p.l**2) * u[0])


def pendulum_gym_step(x, u, p: GymPendulumParams):
    """Gymnasium's own step over one control period, as a CasADi expression.

    ``action_repeat`` times: ``θ̇ <- clip(θ̇ + dt θ̈(θ, τ), ±8)``, then ``θ <- θ + dt θ̇``
    (semi-implicit Euler with ``dt = 0.05`` s), with ``τ`` clipped to ``±max_torque``.
    """
    tau = ca.fmin(ca.fmax(u[0], -p.max_torque), p.max_torque)
    th, thd = x[0], x[1]
    for _ in range(p.action_repeat):
        thd = thd + (3 * p.g / (2 * p.l) * ca.sin(th) + 3 / (p.m * p.l**2) * tau) * GYM_DT
        thd = ca.fmin(ca.fmax(thd, -GYM_MAX_SPEED), GYM_MAX_SPEED)
        th = th + thd * GYM_DT
    return ca.vertcat(th, thd)


def pendulum_observation_to_state(obs: np.ndarray) -> np.ndarray:
    """Gymnasium's observation ``(cos θ, sin θ, θ̇)`` to the state ``(θ, θ̇)``."""
    return np.array([np.arctan2(obs[1], obs[0]), obs[2]])


def pendulum_set_state(env, x: np.ndarray) -> np.ndarray:
    """Put Gymnasium's pendulum into state ``x = (θ, θ̇)``; return its observation."""
    env.unwrapped.state = np.array([float(x[0]), float(x[1])])
    return np.array([np.cos(x[0]), np.sin(x[0]), x[1]], dtype=np.float32)


def pendulum_upright(states: np.ndarray, dt: float, angle: float = 0.3,
                     seconds: float = 1.0) -> bool:
    """Whether a pendulum episode ends balanced: ``|θ|`` (wrapped) at most ``angle`` at
    every control step of the last ``seconds`` (the states after ``t = T - seconds``).

    Parameters
    ----------
    states : (T+1, 2) states ``[θ, θ̇]`` of an episode
    dt : control period in s
    angle : largest distance from upright in rad
    seconds : the final stretch that must stay upright

    Examples
    --------
    >>> X = np.array([[np.pi, 0.0]] * 30 + [[2 * np.pi + 0.1, 0.0]] * 11)
    >>> pendulum_upright(X, 0.1), pendulum_upright(X[:-5], 0.1)
    (True, False)
    """
    X = np.asarray(states, dtype=float)
    k = int(round(seconds / dt))
    if len(X) < k + 1:
        return False
    theta = np.pi - np.mod(np.pi - X[-k:, 0], 2 * np.pi)
    return bool(np.all(np.abs(theta) <= angle))


def pendulum_success(p: GymPendulumParams) -> SuccessCriterion:
    """The pendulum's success criterion (issue 23's L) on the reward's distance: the tip
    within the chord ``2 l sin(upright_angle / 2)`` of the upright tip, i.e. ``|θ|`` below
    ``upright_angle``, in every state of the last second (what :func:`pendulum_upright`
    tests on the angle)."""
    return SuccessCriterion(
        tolerance=2 * p.l * math.sin(p.upright_angle / 2), hold_seconds=1.0,
        description=f"the rod within {p.upright_angle:g} rad of upright for the whole last "
                    "second")


def _task(p: GymPendulumParams) -> dict:
    """The arguments both pendulum plants share."""
    return {
        "target": np.zeros(2),
        "reward": distance_reward([p.l, 0.0], (0,), p.reward_width),
        "angle_indices": (0,),
        "state_names": ("theta", "theta_dot"),
        "action_names": ("torque",),
        "episode_steps": p.episode_steps,
    }


def _hanging(p: GymPendulumParams) -> dict:
    return {"initial_mean": np.array([np.pi, 0.0]),
            "initial_cov": p.initial_std**2 * np.eye(2)}


@register("gymnasium:Pendulum-v1", GymPendulumParams,
          "Gymnasium's Pendulum-v1 (needs the gymnasium extra): swing-up from hanging, "
          "state (theta, theta_dot) from its (cos, sin, theta_dot) observation")
def make_gym_pendulum(p: GymPendulumParams):
    """Gymnasium's ``Pendulum-v1`` as a plant (:class:`models.gymnasium.GymnasiumPlant`)."""
    from models.gymnasium import GymnasiumPlant, import_gymnasium

    gym = import_gymnasium()
    env = gym.make("Pendulum-v1", g=p.g)
    base = env.unwrapped
    base.m, base.l, base.max_torque = p.m, p.l, p.max_torque
    base.action_space = gym.spaces.Box(-p.max_torque, p.max_torque, shape=(1,),
                                       dtype=np.float32)
    start = _hanging(p) if p.start == "hanging" else {}
    plant = GymnasiumPlant(env, observation_to_state=pendulum_observation_to_state,
                           set_state=pendulum_set_state, action_repeat=p.action_repeat,
                           name="gymnasium:Pendulum-v1", params=p, **_task(p), **start)
    plant.success_criterion = pendulum_success(p)
    return plant


@register("pendulum_ode", PendulumODEParams,
          "Gymnasium's pendulum physics written as a CasADi ODE (models.ode.ODEPlant, RK4)")
def make_pendulum_ode(p: PendulumODEParams):
    """The pendulum's ODE as a plant (:class:`models.ode.ODEPlant`)."""
    from models.ode import ODEPlant

    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("pendulum_ode", [x, u], [pendulum_ode(x, u, p)], ["x", "u"], ["xdot"])
    plant = ODEPlant(f, GYM_DT * p.action_repeat, action_low=[-p.max_torque],
                     action_high=[p.max_torque], substeps=p.substeps, name="pendulum_ode",
                     params=p, **_task(p), **_hanging(p))
    plant.success_criterion = pendulum_success(p)
    return plant
