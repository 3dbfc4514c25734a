"""A ~1 kg X-configuration quadrotor (DJI F450 class) as a hand-derived CasADi ODE.

Source task of paper section 5.3. Derivation, parameter sources and the ground-effect and
contact models: ``docs/aircraft_models.md``. State and action conventions:
:mod:`models.plants._aircraft`.

Examples
--------
>>> import numpy as np
>>> import models
>>> quad = models.load("quadcopter")
>>> quad.state_dim, quad.action_dim, quad.dt, quad.episode_steps
(12, 4, 0.1, 50)
>>> x0 = quad.reset(np.random.default_rng(0))
>>> quad.step(np.zeros(4)).shape
(12,)
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from models.base import SymbolicPlant
from models.plants import _aircraft as air
from models.registry import register

__all__ = ["Quadcopter", "QuadcopterParams", "ROTOR_LAYOUT"]

#: Rotor layout (X configuration, body x forward, y left). Columns: sign of the rotor's
#: x and y arm coordinates and its spin (+1: clockwise seen from above, whose reaction
#: torque on the body is counter-clockwise, i.e. a positive yaw moment).
#: Rotors: 1 front-left, 2 front-right, 3 rear-right, 4 rear-left.
ROTOR_LAYOUT = np.array([
    # x-sign, y-sign, spin
    [+1.0, +1.0, -1.0],
    [+1.0, -1.0, +1.0],
    [-1.0, -1.0, -1.0],
    [-1.0, +1.0, +1.0],
])


@dataclass(frozen=True)
class QuadcopterParams(air.GroundParams):
    """Physical parameters of the quadrotor (values and sources: docs/aircraft_models.md).

    Attributes
    ----------
    mass : float
        Take-off mass [kg].
    inertia_xx, inertia_yy, inertia_zz : float
        Principal moments of inertia about body x, y, z [kg m^2].
    arm_length : float
        Distance from the centre to each rotor axis (half the 450 mm wheelbase) [m].
    rotor_radius : float
        Propeller radius (10 in propeller) [m].
    rotor_height : float
        Height of the rotor plane above the ground when standing on the gear [m].
    max_rotor_thrust : float
        Static thrust of one rotor at full command, out of ground effect [N].
    torque_thrust_ratio : float
        Reaction (drag) torque per unit thrust of one rotor [m].
    mix_roll, mix_pitch, mix_yaw : float
        Mixer gains: rotor command change per unit roll/pitch/yaw command [-].
    command_smoothing : float
        Width of the smooth saturation of each rotor command to [0, 1] [-].
    linear_drag : float
        Translational drag per unit velocity (rotor induced drag), world axes [N s/m].
    angular_drag : float
        Rotational drag per unit body rate [N m s/rad].
    """

    mass: float = 1.0
    inertia_xx: float = 8.0e-3
    inertia_yy: float = 8.0e-3
    inertia_zz: float = 1.4e-2
    arm_length: float = 0.225
    rotor_radius: float = 0.127
    rotor_height: float = 0.12
    max_rotor_thrust: float = 8.3
    torque_thrust_ratio: float = 0.016
    mix_roll: float = 0.15
    mix_pitch: float = 0.15
    mix_yaw: float = 0.25
    command_smoothing: float = 0.05
    linear_drag: float = 0.25
    angular_drag: float = 3.0e-3

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_positive(
            "mass", "inertia_xx", "inertia_yy", "inertia_zz", "arm_length", "rotor_radius",
            "rotor_height", "max_rotor_thrust", "command_smoothing", "gravity",
            "contact_frequency", "contact_smoothing", "friction_slip_speed",
            "levelling_frequency", "dt", "reward_width",
        )
        # drag and damping take energy out: negative values would feed it in
        self._check_non_negative("linear_drag", "angular_drag")


class Quadcopter(air.AircraftMixin, SymbolicPlant):
    """X-configuration quadrotor: mixer, four rotors, Newton-Euler rigid body.

    Parameters
    ----------
    params : QuadcopterParams
    """

    name = "quadcopter"

    def __init__(self, params: QuadcopterParams) -> None:
        self.params = params
        self._setup_task(params)

    def rotor_commands(self, u):
        """The mixer: ``(throttle, roll, pitch, yaw)`` to the four rotor commands.

        ``c_i = throttle + k_r s_y,i roll - k_p s_x,i pitch + k_y spin_i yaw`` (signs from
        :data:`ROTOR_LAYOUT`), then smoothly saturated to about [0, 1]
        (:func:`models.plants._aircraft.smooth_clip01`).

        Parameters
        ----------
        u : (4,) action expression

        Returns
        -------
        list of 4 scalar expressions
        """
        P = self.params
        out = []
        for sx, sy, spin in ROTOR_LAYOUT:
            c = u[0] + P.mix_roll * sy * u[1] - P.mix_pitch * sx * u[2] + P.mix_yaw * spin * u[3]
            out.append(air.smooth_clip01(c, P.command_smoothing))
        return out

    def rotor_thrusts(self, x, u):
        """Thrust of each rotor ``T_i = k_GE(z) T_max (c_i^2 - c_0^2)`` [N], 4 expressions.

        ``c_i`` are the smoothly saturated rotor commands and ``c_0`` that of a zero
        command (about ``command_smoothing / 2``), so zero commands give exactly zero
        thrust; a negative mixed command gives at most ``T_max c_0^2`` (5 mN) of negative
        thrust.
        """
        P = self.params
        gain = air.ground_effect_gain(x[2] + P.rotor_height, P.rotor_radius,
                                      P.ground_effect_cap)
        c0_sq = float(air.smooth_clip01(ca.DM(0.0), P.command_smoothing)) ** 2
        return [gain * P.max_rotor_thrust * (c**2 - c0_sq) for c in self.rotor_commands(u)]

    def dynamics(self, x, u):
        """Continuous-time ``dx/dt`` of the quadrotor.

        Parameters
        ----------
        x : (12,) state (DM, SX or MX)
        u : (4,) action

        Returns
        -------
        (12,) expression of the same kind
        """
        P = self.params
        x, u = air.as_casadi(x), air.as_casadi(u)
        thrusts = self.rotor_thrusts(x, u)
        a = P.arm_length / np.sqrt(2.0)
        total = thrusts[0] + thrusts[1] + thrusts[2] + thrusts[3]
        m_roll = sum(a * sy * T for (sx, sy, spin), T in zip(ROTOR_LAYOUT, thrusts, strict=True))
        m_pitch = sum(-a * sx * T for (sx, sy, spin), T in zip(ROTOR_LAYOUT, thrusts, strict=True))
        m_yaw = sum(P.torque_thrust_ratio * spin * T
                    for (sx, sy, spin), T in zip(ROTOR_LAYOUT, thrusts, strict=True))
        inertia = (P.inertia_xx, P.inertia_yy, P.inertia_zz)
        f_contact, m_contact = air.contact_wrench(x, P.mass, inertia, P)
        f_world = -P.linear_drag * x[6:9] + f_contact
        m_body = ca.vertcat(m_roll, m_pitch, m_yaw) - P.angular_drag * x[9:12] + m_contact
        return air.rigid_body_derivative(x, ca.vertcat(0, 0, total), f_world, m_body,
                                         P.mass, inertia, P.gravity)


@register("quadcopter", QuadcopterParams,
          "X-configuration ~1 kg quadrotor (F450 class): take off and hold (-1, -1, 1.5)")
def _make_quadcopter(params: QuadcopterParams) -> Quadcopter:
    return Quadcopter(params)
