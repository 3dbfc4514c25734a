"""Continuous mountain car (paper section 5.2; Sutton & Barto 1998, section 8.2).

Sutton & Barto's car moves on the curve ``h(x) = sin(3 x)`` and is updated once per time
step ``k`` by::

    v_{k+1} = bound(v_k + 0.001 a_k - 0.0025 cos(3 x_k)),  x_{k+1} = bound(x_k + v_{k+1})

with ``a_k`` in ``{-1, 0, 1}``, ``x`` in ``[-1.2, 0.5]`` and ``v`` in ``[-0.07, 0.07]``
(per step). Here the force is continuous, ``f`` in ``[-1, 1]``, scaled by an
``engine_power`` multiplier (source task 1; the paper's targets 0.5, 1.5, 3).

Continuous-time model
---------------------
The S&B update is one symplectic-Euler step of the ODE ``x'' = 0.001 P f - 0.0025 cos 3x``
with time measured in S&B steps. We give that ODE a time unit: one S&B step lasts
``step_time`` seconds (0.05 s), so, in seconds and with ``v`` in position units per second,

    dx/dt = v,    dv/dt = (thrust * P * f - gravity * cos(hill_frequency * x)) / step_time^2

(``thrust = 0.001``, ``gravity = 0.0025``, ``hill_frequency = 3`` are S&B's constants,
i.e. ``dv/dt = 0.4 P f - cos 3x`` in units/s^2). It is integrated with RK4 at
``dt / substeps = 0.05`` s (one S&B step per RK4 step), so the plant follows the smooth
trajectory S&B's first-order update approximates; with S&B velocities converted
(``v_S&B = v * step_time``) the two agree to within a few per cent of the swing over an
episode (see ``tests/models/test_mountain_car.py``). The control period ``dt = 0.25`` s
spans 5 S&B steps, so an episode of 40 control steps (the paper's ``n = 40`` samples per
episode) lasts 10 s = 200 S&B steps: enough for S&B's car (power 1) to pump energy and
reach ``x >= 0.5`` (about 130 S&B steps from the valley bottom).

Bounds: S&B's position and velocity bounds (and the inelastic wall at ``x = -1.2``) are
non-smooth, so they are **not** modelled: the paper states ``x`` in ``(-inf, inf)``, and
the plant stays smooth for Jacobians. Consequences: ``h`` is periodic, the left hill top
is at ``x = -pi/2`` (not a wall at -1.2), and a car with enough energy can go over either
hill top (right at ``x = pi/6 ~ 0.524``) into the next valley.

Readings of the paper
---------------------
* Start state: the paper prints ``x0 = (-5, 0)``; we read it as ``(-0.5, 0)`` (S&B's start
  near the valley bottom ``x = -pi/6 ~ -0.524``; -5 lies on a slope of another valley of
  the periodic curve). Initial distribution ``N((-0.5, 0), diag(0.05^2, 0.05^2))``.
* Target: the paper's ``x_target = (1, 0)``, reward eq. (10) with ``d = x - 1`` (position
  only; velocity does not enter). Note ``x = 1`` lies *beyond* the right hill top, on
  the downslope to the next valley: holding the car there needs
  ``f = gravity cos(3) / (thrust P) = -2.47 / P``, possible with ``|f| <= 1`` only for
  ``P >= 2.47``. ``target_position`` is a parameter (0.5 gives S&B's goal).
* Reward width: the paper's ``a = 0.25`` read as the width ``w = 0.25`` of
  ``exp(-d^2 / (2 w^2))`` (as for the cart-pole; PILCO's ``cost.width``).
* S&B's success test ``x >= 0.5`` is :data:`GOAL_POSITION`.
* Success of an episode (the plant's ``success_criterion``): the car within
  :data:`SUCCESS_TOLERANCE` = 0.5 of the target for the whole last second (the last 4
  states at ``dt = 0.25`` s). With the paper's target ``x = 1`` that is
  ``0.5 < x < 1.5``: past S&B's flag, on the right hill and short of the next valley's
  bottom (``x = pi/2 ~ 1.57``), i.e. the paper's "take the car up to the right side hill
  and stay on top". Holding ``x = 1`` itself needs an engine power of at least 2.47 (see
  above); holding the car past the flag needs ``|cos 3x| <= 0.4 P``, which every power
  the studies use (0.5 to 3) allows near the hill top ``x = pi/6``, so every target task
  can be learned by this test, while a car that went over the hill into the next valley,
  or that stops short of the flag, has not done the task.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from models.base import SymbolicPlant
from models.registry import register
from tk_casadi.plant import SaturatingReward, SuccessCriterion
from tk_casadi.validation import Fields

__all__ = ["GOAL_POSITION", "MountainCar", "MountainCarParams", "SUCCESS_TOLERANCE",
           "mountain_car_ode"]

#: Sutton & Barto's goal: the episode succeeds once ``x >= 0.5``.
GOAL_POSITION = 0.5

#: Half-width of the band around the target position the car must stay in over the last
#: second of an episode to have done the task (with the target at 1: past the flag at 0.5)
SUCCESS_TOLERANCE = 0.5


@dataclass(frozen=True)
class MountainCarParams:
    """Parameters of the continuous mountain car (defaults: S&B's constants).

    Attributes
    ----------
    engine_power : float
        Multiplier ``P`` of the engine force (the paper's transfer parameter).
    thrust : float
        S&B's velocity change per step per unit force (0.001).
    gravity : float
        S&B's gravity coefficient per step (0.0025).
    hill_frequency : float
        Spatial frequency of the hills ``h(x) = sin(hill_frequency x)`` (3).
    step_time : float
        Duration in s of one S&B time step; sets the time unit of the ODE.
    dt : float
        Control period in s.
    substeps : int
        RK4 steps per control period.
    episode_steps : int
        Control steps in one episode.
    start_position : float
        Mean initial position (the paper's "-5" read as -0.5).
    target_position : float
        Target position of the reward (the paper's 1).
    reward_width : float
        Width ``w`` of the saturating reward on ``d = x - target_position``.
    initial_std_position, initial_std_velocity : float
        Standard deviations of the initial position and velocity (units/s).
    """

    engine_power: float = 1.0
    thrust: float = 0.001
    gravity: float = 0.0025
    hill_frequency: float = 3.0
    step_time: float = 0.05
    dt: float = 0.25
    substeps: int = 5
    episode_steps: int = 40
    start_position: float = -0.5
    target_position: float = 1.0
    reward_width: float = 0.25
    initial_std_position: float = 0.05
    initial_std_velocity: float = 0.05

    def __post_init__(self) -> None:
        f = Fields(self)
        f.real("engine_power", "thrust", "hill_frequency", "step_time", "dt", "reward_width",
               "initial_std_position", "initial_std_velocity", above=0.0)
        f.real("gravity", minimum=0.0)
        f.real("start_position", "target_position")
        f.integer("episode_steps", "substeps", minimum=1)
        for name in ("initial_std_position", "initial_std_velocity"):
            with np.errstate(over="ignore"):
                variance = np.float64(getattr(self, name)) ** 2
            f.require(bool(np.isfinite(variance)), f"is too large: its square, an initial "
                      f"variance, overflows (got {getattr(self, name)!r})", field=name)


def mountain_car_ode(x, u, p: MountainCarParams):
    """Continuous-time mountain car ``dx/dt`` (CasADi operations only).

    Parameters
    ----------
    x : (2,) SX, MX, DM or array
        State ``[position, velocity]`` (velocity in position units per second).
    u : (1,) SX, MX, DM or array
        Force ``f`` in ``[-1, 1]`` (not clipped here).
    p : MountainCarParams

    Returns
    -------
    (2, 1) CasADi expression or DM
    """
    accel = (p.thrust * p.engine_power * u[0]
             - p.gravity * ca.cos(p.hill_frequency * x[0])) / p.step_time**2
    return ca.vertcat(x[1], accel)


@register("mountain_car", MountainCarParams,
          "continuous mountain car (Sutton & Barto dynamics as a smooth ODE, RK4)")
class MountainCar(SymbolicPlant):
    """The continuous mountain car (see the module docstring for all conventions).

    State ``[x, x_dot]``; action ``[f]`` in ``[-1, 1]``; no angles.

    Parameters
    ----------
    params : MountainCarParams
    """

    def __init__(self, params: MountainCarParams | None = None) -> None:
        p = MountainCarParams() if params is None else params
        self.name = "mountain_car"
        self.params = p
        self.state_names = ("x", "x_dot")
        self.action_names = ("force",)
        self.action_low = np.array([-1.0])
        self.action_high = np.array([1.0])
        self.dt = p.dt
        self.substeps = p.substeps
        self.episode_steps = p.episode_steps
        self.angle_indices = ()
        self.initial_mean = np.array([p.start_position, 0.0])
        self.initial_cov = np.diag([p.initial_std_position**2, p.initial_std_velocity**2])
        self.target = np.array([p.target_position, 0.0])
        self.reward_spec = SaturatingReward(np.array([[1.0, 0.0]]), p.reward_width)
        self.success_criterion = SuccessCriterion(
            SUCCESS_TOLERANCE, 1.0,
            f"the car within {SUCCESS_TOLERANCE:g} of the target x = {p.target_position:g} "
            f"(past the flag at x = {GOAL_POSITION:g} for the default target 1) for the "
            "whole last second")

    def dynamics(self, x, u):
        """``dx/dt`` at state ``x`` (2,), action ``u`` (1,); see :func:`mountain_car_ode`."""
        return mountain_car_ode(x, u, self.params)
