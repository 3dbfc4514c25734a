"""Pieces shared by the hand-derived aircraft (quadcopter, helicopter).

Everything here is written with CasADi operations only, so it builds SX/MX graphs or
returns numbers (``DM``) alike. See ``docs/aircraft_models.md`` for the derivations.

State convention (both aircraft), 12 entries::

    x, y, z          position of the landing-gear reference point, world frame, z up [m]
    phi, theta, psi  roll, pitch, yaw; ZYX Euler angles, R = Rz(psi) Ry(theta) Rx(phi) [rad]
    vx, vy, vz       linear velocity, world frame [m/s]
    p, q, r          body angular rates about body x (forward), y (left), z (up) [rad/s]

Action convention (both aircraft), 4 entries: throttle in [0, 1]; roll, pitch, yaw commands
in [-1, 1]. A positive roll/pitch/yaw command asks for a positive moment about the body
x/y/z axis (roll right side down, pitch nose down, yaw counter-clockwise seen from above).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import casadi as ca
import numpy as np

from models.base import rk4_step
from tk_casadi.errors import PhysicsError
from tk_casadi.plant import SaturatingReward, StateLimit, SuccessCriterion
from tk_casadi.validation import Fields

__all__ = [
    "ACTION_HIGH",
    "ACTION_LOW",
    "ACTION_NAMES",
    "ANGLE_INDICES",
    "AircraftMixin",
    "STATE_NAMES",
    "SUCCESS",
    "TARGET_POSITION",
    "GroundParams",
    "as_casadi",
    "contact_wrench",
    "ground_effect_gain",
    "rigid_body_derivative",
    "rotation_body_to_world",
    "smooth_clip01",
    "softplus",
    "task_spec",
]

STATE_NAMES: tuple[str, ...] = (
    "x", "y", "z", "phi", "theta", "psi", "vx", "vy", "vz", "p", "q", "r",
)
ACTION_NAMES: tuple[str, ...] = ("throttle", "roll", "pitch", "yaw")
ACTION_LOW = np.array([0.0, -1.0, -1.0, -1.0])
ACTION_HIGH = np.array([1.0, 1.0, 1.0, 1.0])
ANGLE_INDICES: tuple[int, ...] = (3, 4, 5)

#: Task of paper section 5.3: take off from the origin, reach and hold this position.
TARGET_POSITION = np.array([-1.0, -1.0, 1.5])

#: The task is done in an episode when the aircraft is within 0.1 m of the hover target
#: for the whole last second (the reward width is 0.25 m; the LQR autopilot of
#: :mod:`models.autopilot` is within 0.01 m after 3 s from the ground on both aircraft)
SUCCESS = SuccessCriterion(
    0.1, 1.0, "within 0.1 m of the hover target (-1, -1, 1.5) for the whole last second")


@dataclass(frozen=True)
class GroundParams:
    """Environment, ground-contact and task parameters shared by both aircraft.

    Attributes
    ----------
    gravity : float
        Gravitational acceleration [m/s^2].
    contact_frequency : float
        Natural frequency ``omega_c`` of the vertical ground spring [rad/s]; the spring
        stiffness is ``mass * omega_c**2`` whatever the mass (the spring is preloaded so the
        craft rests at exactly ``z = 0``; see :func:`contact_wrench`).
    contact_damping_ratio : float
        Damping ratio of the vertical ground spring-damper [-].
    contact_smoothing : float
        Width ``eps`` of the softplus penetration ``eps softplus(a0 - z / eps)`` [m].
    ground_friction : float
        Coulomb friction coefficient skid/ground, smoothed with ``tanh`` [-].
    friction_slip_speed : float
        Speed at which the smoothed friction reaches ``tanh(1)`` of its Coulomb value [m/s].
    levelling_frequency : float
        Natural frequency of the roll/pitch restoring moment of the landing gear while it
        carries the weight [rad/s].
    levelling_damping_ratio : float
        Damping ratio of that restoring moment (also used for yaw damping on the ground).
    ground_effect_cap : float
        Upper bound of ``(R / 4 z)^2`` in the ground-effect law, so the thrust gain stays
        below ``1 / (1 - cap)`` as the rotor approaches the ground [-].
    dt : float
        Control period [s].
    episode_steps : int
        Control steps per episode.
    reward_width : float
        Width ``w`` of the saturating reward on the position error [m].
    """

    gravity: float = 9.81
    contact_frequency: float = 150.0
    contact_damping_ratio: float = 0.7
    contact_smoothing: float = 1e-3
    ground_friction: float = 0.6
    friction_slip_speed: float = 0.05
    levelling_frequency: float = 20.0
    levelling_damping_ratio: float = 1.0
    ground_effect_cap: float = 0.5
    dt: float = 0.1
    episode_steps: int = 50
    reward_width: float = 0.25

    def __post_init__(self) -> None:
        f = Fields(self)
        f.real(*(fld.name for fld in dataclasses.fields(self) if fld.name != "episode_steps"))
        f.integer("episode_steps", minimum=1)
        f.real("ground_effect_cap", above=0.0, below=1.0)
        # negative damping or friction would feed energy into the craft
        f.real("contact_damping_ratio", "ground_friction", "levelling_damping_ratio",
               minimum=0.0)

    def _check_positive(self, *names: str) -> None:
        Fields(self).real(*names, above=0.0)

    def _check_non_negative(self, *names: str) -> None:
        Fields(self).real(*names, minimum=0.0)


def smooth_clip01(c, eps: float):
    """Smooth saturation of a rotor command to about ``[0, 1]``.

    ``s(c) = h(c) - h(c - 1)`` with the smooth ramp ``h(c) = (c + sqrt(c^2 + eps^2)) / 2``.
    Inside ``(0, 1)`` it differs from ``c`` by less than
    ``eps^2 / (4 min(c, 1 - c))``; it tends to 0 for ``c -> -inf`` and to 1 for
    ``c -> inf``, and ``s(0) = eps / 2 + O(eps^2)``. Defined and smooth for every real ``c``.

    Parameters
    ----------
    c : scalar CasADi expression or number
    eps : float, smoothing width (> 0)

    Returns
    -------
    scalar expression of the same kind
    """
    return 0.5 * (c + ca.sqrt(c**2 + eps**2)) - 0.5 * ((c - 1) + ca.sqrt((c - 1) ** 2 + eps**2))


def softplus(a):
    """Overflow-free ``log(1 + exp(a))``, smooth for every real ``a``.

    Computed as ``log1p(exp(min(a, 30))) + max(a - 30, 0)``; the two branches agree to
    1e-13 in value and slope at ``a = 30``, so the min/max introduce no visible kink.
    """
    return ca.log1p(ca.exp(ca.fmin(a, 30.0))) + ca.fmax(a - 30.0, 0.0)


def ground_effect_gain(rotor_height, rotor_radius: float, cap: float):
    """Cheeseman-Bennett thrust ratio ``T_IGE / T_OGE = 1 / (1 - (R / 4 h)^2)``, regularised.

    ``h`` (rotor height above the ground) is first floored smoothly at about
    ``0.025 R``; then ``rho2 = (R / 4 h)^2`` is capped smoothly by
    ``rho2 / (1 + (rho2 / cap)^4)^(1/4)`` so the gain is finite and smooth for every ``h``
    (at most ``1 / (1 - cap)``). Above ``h = 2 R`` the gain is below 1.016.

    Parameters
    ----------
    rotor_height : scalar expression or number, height of the rotor plane above z = 0 [m]
    rotor_radius : float [m]
    cap : float in (0, 1)

    Returns
    -------
    scalar expression, the thrust gain (>= 1)
    """
    floor = 0.05 * rotor_radius
    h = 0.5 * (rotor_height + ca.sqrt(rotor_height**2 + floor**2))
    rho2 = (rotor_radius / (4.0 * h)) ** 2
    rho2 = rho2 / (1.0 + (rho2 / cap) ** 4) ** 0.25
    return 1.0 / (1.0 - rho2)


def rotation_body_to_world(phi, theta, psi):
    """ZYX Euler rotation ``R = Rz(psi) Ry(theta) Rx(phi)`` (body to world).

    Returns
    -------
    (3, 3) CasADi expression
    """
    cf, sf = ca.cos(phi), ca.sin(phi)
    ct, st = ca.cos(theta), ca.sin(theta)
    cp, sp = ca.cos(psi), ca.sin(psi)
    return ca.vertcat(
        ca.horzcat(cp * ct, cp * st * sf - sp * cf, cp * st * cf + sp * sf),
        ca.horzcat(sp * ct, sp * st * sf + cp * cf, sp * st * cf - cp * sf),
        ca.horzcat(-st, ct * sf, ct * cf),
    )


def contact_wrench(x, mass: float, inertia: tuple[float, float, float], g: GroundParams):
    """Smooth ground reaction near ``z = 0``: spring-damper, friction, levelling moment.

    The penetration is a softplus ``d = eps softplus(a0 - z / eps)`` (a smooth
    ``max(-z, 0)``, exponentially small above ``z ~ 20 eps``), preloaded by
    ``a0 = log(expm1(d0 / eps))`` so that ``d(0) = d0 = gravity / omega_c^2``: the weight is
    carried exactly at ``z = 0``, which is therefore the rest state. With the load gate
    ``s = tanh(d / d0)`` (``tanh 1`` at rest, zero in flight):

    * vertical force ``m omega_c^2 d - 2 zeta m omega_c vz s``;
    * friction ``-mu m g s tanh(v_xy / v_s)`` on each horizontal velocity component;
    * body moments ``-s I_xx (omega_l^2 phi + 2 zeta_l omega_l p)`` (same for pitch) and
      ``-s I_zz 2 zeta_l omega_l r`` (yaw damping of the skids).

    The friction and moments are gated by the bounded ``s`` rather than by the spring
    force so that a hard landing cannot make them stiff enough to destabilise RK4.

    Parameters
    ----------
    x : (12,) state expression
    mass : float [kg]
    inertia : (Ixx, Iyy, Izz) [kg m^2]
    g : GroundParams

    Returns
    -------
    force_world : (3,) expression [N]
    moment_body : (3,) expression [N m]
    """
    z, phi, theta = x[2], x[3], x[4]
    vx, vy, vz = x[6], x[7], x[8]
    p, q, r = x[9], x[10], x[11]
    wc, zc = g.contact_frequency, g.contact_damping_ratio
    wl, zl = g.levelling_frequency, g.levelling_damping_ratio
    eps = g.contact_smoothing
    d0 = g.gravity / wc**2
    a0 = float(np.log(np.expm1(d0 / eps)))
    depth = eps * softplus(a0 - z / eps)
    gate = ca.tanh(depth / d0)
    fz = mass * wc**2 * depth - 2.0 * zc * mass * wc * vz * gate
    mu_n = g.ground_friction * mass * g.gravity * gate
    fx = -mu_n * ca.tanh(vx / g.friction_slip_speed)
    fy = -mu_n * ca.tanh(vy / g.friction_slip_speed)
    ixx, iyy, izz = inertia
    mx = -gate * ixx * (wl**2 * phi + 2.0 * zl * wl * p)
    my = -gate * iyy * (wl**2 * theta + 2.0 * zl * wl * q)
    mz = -gate * izz * 2.0 * zl * wl * r
    return ca.vertcat(fx, fy, fz), ca.vertcat(mx, my, mz)


def rigid_body_derivative(x, force_body, force_world, moment_body, mass: float,
                          inertia: tuple[float, float, float], gravity: float):
    """Newton-Euler equations of a rigid body with diagonal inertia, ZYX Euler kinematics.

    ``d(pos)/dt = v``; ``m dv/dt = R f_body + f_world - m g e_z``;
    ``d(phi, theta, psi)/dt = E(phi, theta) (p, q, r)``;
    ``I d(omega)/dt = M - omega x (I omega)``.

    Parameters
    ----------
    x : (12,) state expression
    force_body : (3,) expression, forces in body axes [N]
    force_world : (3,) expression, forces in world axes (drag, contact) [N]
    moment_body : (3,) expression, moments about the centre of mass, body axes [N m]
    mass : float [kg]
    inertia : (Ixx, Iyy, Izz) [kg m^2]
    gravity : float [m/s^2]

    Returns
    -------
    (12,) expression, ``dx/dt``
    """
    phi, theta, psi = x[3], x[4], x[5]
    p, q, r = x[9], x[10], x[11]
    R = rotation_body_to_world(phi, theta, psi)
    acc = (ca.mtimes(R, force_body) + force_world) / mass - ca.vertcat(0, 0, gravity)
    sf, cf = ca.sin(phi), ca.cos(phi)
    tt, ct = ca.tan(theta), ca.cos(theta)
    phi_dot = p + (q * sf + r * cf) * tt
    theta_dot = q * cf - r * sf
    psi_dot = (q * sf + r * cf) / ct
    ixx, iyy, izz = inertia
    p_dot = (moment_body[0] - (izz - iyy) * q * r) / ixx
    q_dot = (moment_body[1] - (ixx - izz) * p * r) / iyy
    r_dot = (moment_body[2] - (iyy - ixx) * p * q) / izz
    return ca.vertcat(x[6], x[7], x[8], phi_dot, theta_dot, psi_dot, acc,
                      p_dot, q_dot, r_dot)


def task_spec(g: GroundParams) -> dict:
    """Initial distribution, target and reward of the take-off-and-hold task (paper 5.3).

    Returns
    -------
    dict with ``initial_mean`` (12,), ``initial_cov`` (12, 12), ``target`` (12,) and
    ``C`` (3, 18), the rows of the augmented state (12 + 6 sin/cos entries) that pick
    ``x, y, z``.
    """
    initial_mean = np.zeros(len(STATE_NAMES))
    std = np.array([0.01, 0.01, 1e-3,          # x, y [m]; z kept tiny: craft on its gear
                    0.01, 0.01, 0.02,          # roll, pitch, yaw [rad]
                    0.01, 0.01, 0.01,          # velocities [m/s]
                    0.01, 0.01, 0.01])         # body rates [rad/s]
    target = np.zeros(len(STATE_NAMES))
    target[:3] = TARGET_POSITION
    C = np.zeros((3, len(STATE_NAMES) + 2 * len(ANGLE_INDICES)))
    C[0, 0] = C[1, 1] = C[2, 2] = 1.0
    return {"initial_mean": initial_mean, "initial_cov": np.diag(std**2),
            "target": target, "C": C}


def as_casadi(v):
    """Numbers and NumPy arrays to a ``DM`` column; CasADi objects unchanged."""
    if isinstance(v, (ca.SX, ca.MX, ca.DM)):
        return v
    return ca.DM(np.asarray(v, dtype=float).reshape(-1))


class AircraftMixin:
    """Sets the :class:`models.base.Plant` attributes common to both aircraft."""

    #: Runge-Kutta step used inside one control period [s] (stiff ground contact).
    rk4_step_size: float = 0.01
    #: Smallest ``cos(pitch)`` a step may end at (pitch within 84 degrees of level). The ZYX
    #: Euler-angle kinematics divide by ``cos(pitch)``; an aircraft pitched past this has
    #: flipped, and integrating on through the singularity drives the roll and yaw rates
    #: to 1e13 within a step (a learned helicopter policy, tumbling on the ground).
    min_cos_pitch: float = 0.1
    #: The ground as a state limit, ``z >= min_altitude`` [m] (``state_limits``), checked
    #: at every RK4 sub-step: a ``"ground"`` event for each control step in which the gear
    #: went deeper. The craft rests at ``z = 0`` on its contact spring, compressed 0.44 mm
    #: by its weight (``gravity / contact_frequency**2``). The damped spring stops a
    #: touchdown within about 0.03 s, so the state at the end of a 0.1 s control step is
    #: back near z = 0; at the 0.01 s sub-steps a fall with the rotor off from 0.5 m
    #: (3.1 m/s) reached -8 and -9.5 mm (quadcopter, helicopter), from 1 m (4.4 m/s) -14 and
    #: -11 mm. So the limit marks a crash, not resting or a firm landing.
    min_altitude: float = -0.01

    @property
    def substep_function(self) -> ca.Function:
        """``(x, u) -> (x_next, z at each RK4 sub-step)``: the same integration as
        :attr:`step_function` (the same expression for ``x_next``), with the altitudes in
        between (built once)."""
        fn = self.__dict__.get("_substep_fn")
        if fn is None:
            x = ca.SX.sym("x", self.state_dim)
            u = ca.SX.sym("u", self.action_dim)
            f, h, xk, zs = self.dynamics_function, self.dt / self.substeps, x, []
            for _ in range(self.substeps):
                xk = rk4_step(f, xk, u, h, 1)
                zs.append(xk[STATE_NAMES.index("z")])
            fn = ca.Function(f"{self.name}_substeps", [x, u], [xk, ca.vertcat(*zs)],
                             ["x", "u"], ["x_next", "z"])
            self.__dict__["_substep_fn"] = fn
        return fn

    def _advance(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        x_next, zs = self.substep_function(x, u)
        x_next = np.asarray(x_next).reshape(-1)
        zs = np.asarray(zs).reshape(-1)
        k = int(np.argmin(zs))
        if zs[k] < self.min_altitude:
            self._limit_reached(0, f"z = {zs[k]:.4g} m below the ground limit "
                                   f"{self.min_altitude:g} m (sub-step {k + 1} of {zs.size})")
        pitch = x_next[STATE_NAMES.index("theta")]
        if np.isfinite(pitch) and np.cos(pitch) < self.min_cos_pitch:
            raise PhysicsError(
                f"{self.name}: the aircraft flipped (pitch {np.degrees(pitch):.0f} degrees "
                f"after action {u}, from state {x}); the Euler-angle model is singular at "
                f"90 degrees and stops at cos(pitch) < {self.min_cos_pitch}")
        return x_next

    def _setup_task(self, params: GroundParams) -> None:
        self.state_names = STATE_NAMES
        self.action_names = ACTION_NAMES
        self.action_low = ACTION_LOW.copy()
        self.action_high = ACTION_HIGH.copy()
        self.angle_indices = ANGLE_INDICES
        self.dt = float(params.dt)
        self.episode_steps = int(params.episode_steps)
        self.substeps = max(1, int(np.ceil(self.dt / self.rk4_step_size - 1e-9)))
        spec = task_spec(params)
        self.initial_mean = spec["initial_mean"]
        self.initial_cov = spec["initial_cov"]
        self.target = spec["target"]
        self.reward_spec = SaturatingReward(spec["C"], float(params.reward_width))
        self.success_criterion = SUCCESS
        self.state_limits = (StateLimit(STATE_NAMES.index("z"), lower=self.min_altitude,
                                        name="ground"),)
