"""A small single-rotor RC helicopter (Align T-Rex 450 class) as a hand-derived CasADi ODE.

Target task of paper section 5.3. Main rotor thrust set by collective (the throttle
channel), tilted by cyclic (roll/pitch channels); main-rotor reaction torque on yaw
balanced by a tail rotor whose pitch is mixed with collective and offset by the pedal (yaw
channel). The mix cancels the torque exactly at one thrust only, so changing throttle
without pedal makes the helicopter yaw. Derivation and parameter sources:
``docs/aircraft_models.md``.

Examples
--------
>>> import numpy as np
>>> import models
>>> heli = models.load("helicopter")
>>> heli.state_dim, heli.action_dim, heli.params.mass
(12, 4, 0.7)
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca

from models.base import SymbolicPlant
from models.plants import _aircraft as air
from models.registry import register

__all__ = ["Helicopter", "HelicopterParams"]


@dataclass(frozen=True)
class HelicopterParams(air.GroundParams):
    """Physical parameters of the helicopter (values and sources: docs/aircraft_models.md).

    Attributes
    ----------
    mass : float
        Flying mass [kg].
    inertia_xx, inertia_yy, inertia_zz : float
        Principal moments of inertia of the fuselage about body x, y, z [kg m^2].
    rotor_radius : float
        Main-rotor radius [m].
    rotor_height : float
        Height of the main-rotor disc above the ground when standing on the skids [m].
    hub_height : float
        Height of the main-rotor hub above the centre of mass [m].
    max_thrust : float
        Main-rotor thrust at full collective (throttle 1), out of ground effect [N].
    hub_stiffness : float
        Rotor-hub flapping stiffness: moment per radian of disc tilt [N m/rad].
    max_cyclic_tilt : float
        Disc tilt at full cyclic command [rad].
    torque_linear, torque_quadratic : float
        Main-rotor reaction torque ``Q = k1 T + k2 T^2`` coefficients [m], [m/N]
        (a fit of momentum-theory power ``T^1.5`` at the governed head speed).
    tail_arm : float
        Distance of the tail-rotor hub behind the centre of mass [m].
    tail_height : float
        Height of the tail-rotor hub above the centre of mass [m].
    tail_mix : float
        Tail-rotor thrust per unit main-rotor thrust from the collective-to-tail-pitch mix
        (pedal centred) [-].
    pedal_thrust : float
        Tail-rotor thrust change at full pedal (yaw command 1) [N].
    linear_drag : float
        Translational drag per unit velocity, world axes [N s/m].
    roll_pitch_damping : float
        Rotor damping of roll and pitch rates [N m s/rad].
    yaw_damping : float
        Tail-rotor damping of the yaw rate [N m s/rad].
    """

    mass: float = 0.7
    inertia_xx: float = 4.5e-3
    inertia_yy: float = 1.4e-2
    inertia_zz: float = 1.1e-2
    rotor_radius: float = 0.355
    rotor_height: float = 0.19
    hub_height: float = 0.12
    max_thrust: float = 14.0
    hub_stiffness: float = 1.5
    max_cyclic_tilt: float = 0.14
    torque_linear: float = 7.6e-3
    torque_quadratic: float = 1.1e-3
    tail_arm: float = 0.42
    tail_height: float = 0.05
    tail_mix: float = 0.030
    pedal_thrust: float = 1.2
    linear_drag: float = 0.15
    roll_pitch_damping: float = 0.02
    yaw_damping: float = 0.01

    def __post_init__(self) -> None:
        super().__post_init__()
        self._check_positive(
            "mass", "inertia_xx", "inertia_yy", "inertia_zz", "rotor_radius", "rotor_height",
            "max_thrust", "max_cyclic_tilt", "tail_arm", "pedal_thrust", "gravity",
            "contact_frequency", "contact_smoothing", "friction_slip_speed",
            "levelling_frequency", "dt", "reward_width",
        )
        # drag and damping take energy out: negative values would feed it in
        self._check_non_negative("linear_drag", "roll_pitch_damping", "yaw_damping")


class Helicopter(air.AircraftMixin, SymbolicPlant):
    """Single main rotor with cyclic and collective, mixed tail rotor, rigid body.

    Parameters
    ----------
    params : HelicopterParams
    """

    name = "helicopter"

    def __init__(self, params: HelicopterParams) -> None:
        self.params = params
        self._setup_task(params)

    def main_rotor(self, x, u):
        """Main-rotor thrust in and out of ground effect and its reaction torque.

        Parameters
        ----------
        x : (12,) state expression
        u : (4,) action expression

        Returns
        -------
        thrust : scalar, ``k_GE(z) T_max throttle`` [N]
        thrust_oge : scalar, ``T_max throttle`` [N]
        torque : scalar, ``k1 T_oge + k2 T_oge^2`` [N m] (ground effect gives more thrust
            at the same power, so the torque follows the out-of-ground-effect thrust)
        """
        P = self.params
        t_oge = P.max_thrust * u[0]
        gain = air.ground_effect_gain(x[2] + P.rotor_height, P.rotor_radius,
                                      P.ground_effect_cap)
        torque = P.torque_linear * t_oge + P.torque_quadratic * t_oge**2
        return gain * t_oge, t_oge, torque

    def tail_thrust(self, x, u):
        """Tail-rotor thrust towards body +y: ``tail_mix T_oge - pedal_thrust * yaw`` [N]."""
        P = self.params
        return P.tail_mix * P.max_thrust * u[0] - P.pedal_thrust * u[3]

    def dynamics(self, x, u):
        """Continuous-time ``dx/dt`` of the helicopter.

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
        thrust, _, torque = self.main_rotor(x, u)
        b_roll = P.max_cyclic_tilt * u[1]
        b_pitch = P.max_cyclic_tilt * u[2]
        # Unit thrust direction of the tilted disc, body axes (x forward, y left, z up).
        n = ca.vertcat(ca.sin(b_pitch) * ca.cos(b_roll), -ca.sin(b_roll),
                       ca.cos(b_pitch) * ca.cos(b_roll))
        f_main = thrust * n
        # Thrust acting at the hub (0, 0, h): moment r x f; plus the hub spring.
        h = P.hub_height
        m_main = ca.vertcat(-h * f_main[1] + P.hub_stiffness * b_roll,
                            h * f_main[0] + P.hub_stiffness * b_pitch,
                            torque)                   # clockwise rotor: reaction is +z
        f_tail = self.tail_thrust(x, u)
        # Tail force (0, f_tail, 0) at (-l_t, 0, h_t): moment r x f.
        m_tail = ca.vertcat(-P.tail_height * f_tail, 0, -P.tail_arm * f_tail)
        damping = ca.vertcat(P.roll_pitch_damping * x[9], P.roll_pitch_damping * x[10],
                             P.yaw_damping * x[11])
        inertia = (P.inertia_xx, P.inertia_yy, P.inertia_zz)
        f_contact, m_contact = air.contact_wrench(x, P.mass, inertia, P)
        f_body = f_main + ca.vertcat(0, f_tail, 0)
        f_world = -P.linear_drag * x[6:9] + f_contact
        m_body = m_main + m_tail - damping + m_contact
        return air.rigid_body_derivative(x, f_body, f_world, m_body, P.mass, inertia,
                                         P.gravity)


@register("helicopter", HelicopterParams,
          "single-rotor RC helicopter (T-Rex 450 class): take off and hold (-1, -1, 1.5)")
def _make_helicopter(params: HelicopterParams) -> Helicopter:
    return Helicopter(params)

