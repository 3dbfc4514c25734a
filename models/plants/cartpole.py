"""Cart-pole swing-up (paper section 5.1; PILCO's cart-pole).

Two plants share :class:`CartPoleParams` and one state convention:

``cartpole_symbolic``
    Hand-derived equations of motion (PILCO's ``dynamics_cp``) integrated with RK4.
``cartpole``
    The dm-control suite cart-pole (MuJoCo), its MJCF edited to the same masses,
    length, friction and force range, so both plants simulate the same system.

Conventions
-----------
* State ``[x, x_dot, theta, theta_dot]`` (cart position in m, cart velocity in m/s, pole
  angle in rad, pole angular velocity in rad/s). This is PILCO's physics in the order
  position, velocity, angle, angular velocity (PILCO itself stores ``[x, dx, dtheta,
  theta]``).
* ``theta = 0`` is the pole hanging straight down and ``theta = pi`` upright (PILCO's
  convention). ``theta`` grows when the pole tip moves towards ``+x`` from hanging: the tip
  is at ``(x + l sin theta, -l cos theta)`` relative to the rail (the pivot). Angles are
  **not wrapped**: ``theta`` is continuous, so the upright target at ``pi`` is not on a
  wrapping seam; models see ``(sin theta, cos theta)`` through ``angle_indices = (2,)``.
* Action: one channel ``u`` in ``[-1, 1]``; the horizontal force on the cart is
  ``u * max_force`` (N). Out-of-range actions are clipped by :meth:`Plant.step`.
* Track: unbounded by default (the paper's ``x`` is); with ``track_limit = L`` the
  dm-control plant has its rail back, ``|x| <= L`` enforced by MuJoCo's joint limit
  (the suite's soft limit), each step in which the cart reaches it recorded as a
  ``"track_limit"`` :class:`~tk_casadi.plant.PlantEvent`, and the plant states the limit
  in ``state_limits``.
* Episode: ``dt = 0.1`` s, 40 steps (4 s). Initial state ``N(0, initial_std**2 I)``: at rest
  hanging down, ``initial_std = 0.1`` as PILCO's ``S0 = diag([0.1 0.1 0.1 0.1].^2)``.
* Success (:data:`SUCCESS`): the pole tip within 0.1 m of the upright target position for
  the whole last second of the episode (the last 10 states), the swing-up study's
  "learned" since it began.
* Reward (paper eq. 10): ``r = exp(-d^2 / (2 w^2))`` with ``d`` the distance of the pole tip
  to the target tip position ``(0, l)`` (pole upright above the cart at ``x = 0``). The
  paper writes ``exp(-a d^2 / 2)`` with ``a = 0.25`` and
  ``d^2 = x^2 + 2 x l sin theta + 2 l^2 + 2 l^2 cos theta``; we read ``a = 0.25`` as PILCO's
  cost *width* ``w = 0.25`` m (PILCO's ``cost.width = 0.25`` for this task), not as a
  precision (the literal reading would be a width of 2 m, wider than the whole swing).
  The paper's ``d^2`` is exactly the squared tip distance in our convention.

  On the augmented state ``z = [x, x_dot, theta, theta_dot, sin theta, cos theta]`` the
  tip error is linear: with ``z*`` the augmented target (``sin theta* = 0``,
  ``cos theta* = -1``), ``d = C (z - z*)`` where the rows of ``C`` are
  ``tip_x - 0 = x + l sin theta`` and ``tip_y - l = -l cos theta - l``.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from typing import ClassVar

import casadi as ca
import numpy as np

from models.base import Plant, SymbolicPlant
from models.registry import register
from tk_casadi.errors import OptionError, PhysicsError
from tk_casadi.plant import SaturatingReward, StateLimit, SuccessCriterion
from tk_casadi.validation import Fields

os.environ.setdefault("MUJOCO_GL", "disable")

from dm_control import mujoco as dm_mujoco  # noqa: E402  (needs MUJOCO_GL set first)
from dm_control.rl.control import PhysicsError as dm_control_PhysicsError  # noqa: E402
from dm_control.suite import cartpole as dm_cartpole  # noqa: E402

__all__ = [
    "CartPoleMujoco",
    "CartPoleParams",
    "CartPoleSymbolic",
    "SUCCESS",
    "cartpole_energy",
    "cartpole_mjcf",
    "cartpole_ode",
]

STATE_NAMES = ("x", "x_dot", "theta", "theta_dot")
ACTION_NAMES = ("force",)

#: The task is done in an episode when the pole tip stays within 0.1 m of the upright
#: target for the whole last second: 0.4 reward widths, so a held pole earns more than
#: exp(-0.08) = 0.92 per step there.
SUCCESS = SuccessCriterion(
    0.1, 1.0, "the pole tip within 0.1 m of the upright target for the whole last second")


@dataclass(frozen=True)
class CartPoleParams:
    """Physical and task parameters of the cart-pole (defaults: PILCO's cart-pole).

    Attributes
    ----------
    cart_mass : float
        Mass of the cart ``M`` in kg.
    pole_mass : float
        Mass of the pole ``m`` in kg (a uniform rod; the paper's transfer parameter).
    pole_length : float
        Length ``l`` of the pole in m (pivot to tip).
    friction : float
        Viscous friction coefficient ``b`` of the cart on the rail, N/(m/s).
    max_force : float
        Force in N applied for action ``u = 1``.
    gravity : float
        Gravitational acceleration in m/s^2.
    dt : float
        Control period in s.
    episode_steps : int
        Control steps in one episode.
    substeps : int
        Integration steps per control period (RK4 steps for the symbolic plant, MuJoCo
        steps for the dm-control plant); ``dt / substeps`` is the integration step.
    reward_width : float
        Width ``w`` (m) of the saturating reward on the tip distance.
    initial_std : float
        Standard deviation of every state entry in the initial-state distribution.
    track_limit : float or None
        Half length ``L`` of the rail in m: the cart stays in ``|x| <= L`` (None: no rail,
        the paper's unbounded ``x``). Only the dm-control plant simulates the rail (the
        suite's own is ``L = 1.8``).
    """

    cart_mass: float = 0.5
    pole_mass: float = 0.5
    pole_length: float = 0.6
    friction: float = 0.1
    max_force: float = 10.0
    gravity: float = 9.82
    dt: float = 0.1
    episode_steps: int = 40
    substeps: int = 10
    reward_width: float = 0.25
    initial_std: float = 0.1
    track_limit: float | None = None

    #: fields added after result files existed, left out of their configuration while at
    #: these defaults (:func:`tk_casadi.plant.params_identity`)
    LATER_FIELDS: ClassVar[dict] = {"track_limit": None}

    def __post_init__(self) -> None:
        f = Fields(self)
        f.real("cart_mass", "pole_mass", "pole_length", "max_force", "dt", "reward_width",
               "initial_std", above=0.0)
        f.real("track_limit", above=0.0, optional=True)
        f.real("friction", "gravity", minimum=0.0)
        f.integer("episode_steps", "substeps", minimum=1)
        with np.errstate(over="ignore"):  # quantities the plants compute from these
            variance = np.float64(self.initial_std) ** 2
            inertia = np.float64(self.pole_mass) * np.float64(self.pole_length) ** 2
        f.require(bool(np.isfinite(variance)), f"is too large: its square, the initial "
                  f"variance, overflows (got {self.initial_std!r})", field="initial_std")
        f.require(bool(np.isfinite(inertia)), f"pole_mass * pole_length**2 (the pole's "
                  f"inertia) overflows (pole_mass = {self.pole_mass!r}, pole_length = "
                  f"{self.pole_length!r})")


def cartpole_ode(x, u, p: CartPoleParams):
    """Continuous-time cart-pole dynamics ``dx/dt`` (CasADi operations only).

    Lagrangian mechanics of a cart (mass ``M``, viscous friction ``b``) carrying a
    uniform rod (mass ``m``, length ``l``, inertia ``m l^2 / 12`` about its centre)
    on a frictionless pivot; with ``F = u max_force``::

        x_ddot     = (2 m l theta_dot^2 sin + 3 m g sin cos + 4 (F - b x_dot))
                     / (4 (M + m) - 3 m cos^2)
        theta_ddot = -(3 m l theta_dot^2 sin cos + 6 (M + m) g sin + 6 (F - b x_dot) cos)
                     / (4 l (M + m) - 3 m l cos^2)

    Parameters
    ----------
    x : (4,) SX, MX, DM or array
        State ``[x, x_dot, theta, theta_dot]``.
    u : (1,) SX, MX, DM or array
        Action in ``[-1, 1]`` (not clipped here, so the map stays smooth).
    p : CartPoleParams

    Returns
    -------
    (4, 1) CasADi expression or DM
    """
    M, m, l, b, g = p.cart_mass, p.pole_mass, p.pole_length, p.friction, p.gravity
    xd, th, thd = x[1], x[2], x[3]
    force = p.max_force * u[0] - b * xd
    s, c = ca.sin(th), ca.cos(th)
    xdd = (2 * m * l * thd**2 * s + 3 * m * g * s * c + 4 * force) / (4 * (M + m) - 3 * m * c**2)
    thdd = -(3 * m * l * thd**2 * s * c + 6 * (M + m) * g * s + 6 * force * c) / (
        4 * l * (M + m) - 3 * m * l * c**2
    )
    return ca.vertcat(xd, xdd, thd, thdd)


def cartpole_energy(X: np.ndarray, p: CartPoleParams) -> np.ndarray:
    """Total mechanical energy (J) of cart-pole states, zero potential at the pivot.

    Parameters
    ----------
    X : (4,) or (N, 4) array
        States ``[x, x_dot, theta, theta_dot]``.
    p : CartPoleParams

    Returns
    -------
    float or (N,) array
    """
    X = np.asarray(X, dtype=float)
    M, m, l, g = p.cart_mass, p.pole_mass, p.pole_length, p.gravity
    xd, th, thd = X[..., 1], X[..., 2], X[..., 3]
    kinetic = (0.5 * (M + m) * xd**2 + 0.5 * m * l * np.cos(th) * xd * thd
               + m * l**2 * thd**2 / 6)
    potential = -0.5 * m * g * l * np.cos(th)
    return kinetic + potential


def _setup(plant: Plant, name: str, p: CartPoleParams) -> None:
    """Set the attributes both cart-pole plants share."""
    plant.name = name
    plant.params = p
    plant.state_names = STATE_NAMES
    plant.action_names = ACTION_NAMES
    plant.action_low = np.array([-1.0])
    plant.action_high = np.array([1.0])
    plant.dt = p.dt
    plant.episode_steps = p.episode_steps
    plant.angle_indices = (2,)
    plant.initial_mean = np.zeros(4)
    plant.initial_cov = p.initial_std**2 * np.eye(4)
    plant.target = np.array([0.0, 0.0, np.pi, 0.0])
    l = p.pole_length
    # Rows: tip_x error = x + l sin(theta), tip_y error = -l cos(theta) - l, as a linear
    # map of z - z* on z = [x, x_dot, theta, theta_dot, sin theta, cos theta].
    C = np.array([[1.0, 0.0, 0.0, 0.0, l, 0.0],
                  [0.0, 0.0, 0.0, 0.0, 0.0, -l]])
    plant.reward_spec = SaturatingReward(C, p.reward_width)
    plant.success_criterion = SUCCESS
    plant.state_limits = (() if p.track_limit is None else
                          (StateLimit(0, -p.track_limit, p.track_limit, "track_limit"),))


@register("cartpole_symbolic", CartPoleParams,
          "cart-pole swing-up, hand-derived uniform-rod dynamics, RK4 (PILCO dynamics_cp)")
class CartPoleSymbolic(SymbolicPlant):
    """Hand-derived cart-pole (see :func:`cartpole_ode`), ``substeps`` RK4 steps per ``dt``.

    Parameters
    ----------
    params : CartPoleParams
    """

    def __init__(self, params: CartPoleParams | None = None) -> None:
        p = CartPoleParams() if params is None else params
        if p.track_limit is not None:
            raise OptionError(f"cartpole_symbolic: track_limit = {p.track_limit} needs the "
                              "rail, which only the MuJoCo plant 'cartpole' simulates")
        _setup(self, "cartpole_symbolic", p)
        self.substeps = p.substeps

    def dynamics(self, x, u):
        """``dx/dt`` at state ``x`` (4,), action ``u`` (1,); see :func:`cartpole_ode`."""
        return cartpole_ode(x, u, self.params)


def cartpole_mjcf(p: CartPoleParams) -> tuple[str, dict[str, bytes]]:
    """The dm-control suite cart-pole MJCF edited to the parameters ``p``.

    Edits (each brings MuJoCo's model to the equations of :func:`cartpole_ode`):

    * ``<option>``: ``timestep = dt / substeps`` (0.01 s by default, the suite's own),
      RK4 as in the suite, gravity ``p.gravity``;
    * slider: no joint limits (the paper's ``x`` is unbounded; the suite's +-1.8 m rail is
      a soft constraint), damping ``p.friction`` (viscous cart friction); contacts are
      already disabled in the suite model, so the rail is contact-free. With
      ``p.track_limit = L`` the rail is back: the slider is limited to ``[-L, L]`` with the
      suite's soft limit (``solreflimit = "0.08 1"``: a critically damped spring with a 0.08
      s time constant, so a fast cart overshoots the end by a few cm before it is stopped),
      and the two rail geoms (visual only) are cut to the same length;
    * cart geom mass ``p.cart_mass``;
    * pole: hinge damping 0 (PILCO's pivot is frictionless; the suite uses 2e-6), geom
      length ``p.pole_length`` (visual only) and an explicit ``<inertial>``: mass
      ``p.pole_mass`` at ``l / 2`` with inertia ``m l^2 / 12`` about the hinge-parallel
      axes, i.e. a uniform rod instead of the suite's 0.1 kg capsule;
    * motor: ``gear = p.max_force`` and ``ctrlrange = [-1, 1]``.

    Parameters
    ----------
    p : CartPoleParams

    Returns
    -------
    xml : str
    assets : dict of str to bytes, the suite's include files
    """
    xml_bytes, assets = dm_cartpole.get_model_and_assets()
    root = ET.fromstring(xml_bytes)

    option = root.find("option")
    option.set("timestep", repr(p.dt / p.substeps))
    option.set("integrator", "RK4")
    option.set("gravity", f"0 0 {-p.gravity!r}")

    pole_default = root.find("./default/default[@class='pole']")
    pole_default.find("joint").set("damping", "0")
    pole_geom = pole_default.find("geom")
    pole_geom.set("fromto", f"0 0 0 0 0 {p.pole_length!r}")

    slider = root.find(".//joint[@name='slider']")
    if p.track_limit is None:
        for attr in ("range", "solreflimit"):
            slider.attrib.pop(attr, None)
        slider.set("limited", "false")
    else:
        L = p.track_limit
        slider.set("limited", "true")
        slider.set("range", f"{-L!r} {L!r}")
        slider.set("solreflimit", "0.08 1")  # the suite's own value, written out
        half_cart = float(root.find(".//geom[@name='cart']").get("size").split()[0])
        for name in ("rail1", "rail2"):
            geom = root.find(f".//geom[@name='{name}']")
            radius = geom.get("size").split()[0]
            geom.set("size", f"{radius} {L + half_cart!r}")
    slider.set("damping", repr(p.friction))
    slider.set("armature", "0")

    root.find(".//geom[@name='cart']").set("mass", repr(p.cart_mass))

    pole = root.find(".//body[@name='pole_1']")
    m, l = p.pole_mass, p.pole_length
    i_rod = m * l**2 / 12
    i_axial = 1e-6 * i_rod  # a thin rod has ~no inertia about its axis; MuJoCo needs > 0
    inertial = ET.Element("inertial", {
        "pos": f"0 0 {l / 2!r}",
        "mass": repr(m),
        "diaginertia": f"{i_rod!r} {i_rod!r} {i_axial!r}",
    })
    pole.insert(0, inertial)

    motor = root.find("./actuator/motor[@name='slide']")
    motor.set("gear", repr(p.max_force))
    motor.set("ctrllimited", "true")
    motor.set("ctrlrange", "-1 1")

    return ET.tostring(root, encoding="unicode"), dict(assets)


@register("cartpole", CartPoleParams,
          "cart-pole swing-up, dm-control suite MuJoCo physics edited to PILCO's parameters")
class CartPoleMujoco(Plant):
    """The dm-control cart-pole physics (see :func:`cartpole_mjcf`).

    Coordinates: MuJoCo's ``qpos = [slider, hinge]`` with hinge angle ``phi = 0`` upright
    and ``phi`` positive rotating the pole about ``+y`` (tip towards ``+x``), mapped as

    ``x = qpos[0]``, ``theta = pi - qpos[1]``, ``x_dot = qvel[0]``,
    ``theta_dot = -qvel[1]``

    (the tip is at ``x + l sin phi = x + l sin theta``, height ``l cos phi = -l cos theta``).
    ``theta`` is not wrapped, matching the symbolic plant.

    Parameters
    ----------
    params : CartPoleParams
    """

    def __init__(self, params: CartPoleParams | None = None) -> None:
        p = CartPoleParams() if params is None else params
        _setup(self, "cartpole", p)
        xml, assets = cartpole_mjcf(p)
        try:
            self.physics = dm_mujoco.Physics.from_xml_string(xml, assets)
        except ValueError as exc:  # MuJoCo's model compiler, e.g. a mass below its minimum
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else repr(exc)
            raise OptionError(f"cartpole: MuJoCo refuses the parameters ({first}); {p}"
                              ) from None
        self._n_sub = p.substeps

    @staticmethod
    def to_mujoco(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Our state (4,) to MuJoCo ``(qpos, qvel)``, each (2,)."""
        return np.array([x[0], np.pi - x[2]]), np.array([x[1], -x[3]])

    @staticmethod
    def from_mujoco(qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
        """MuJoCo ``qpos`` (2,), ``qvel`` (2,) to our state (4,)."""
        return np.array([qpos[0], qvel[0], np.pi - qpos[1], -qvel[1]])

    def _set_state(self, x: np.ndarray) -> np.ndarray:
        qpos, qvel = self.to_mujoco(x)
        data = self.physics.data
        data.qpos[:] = qpos
        data.qvel[:] = qvel
        data.ctrl[:] = 0.0
        data.time = 0.0
        self.physics.forward()
        return self.from_mujoco(data.qpos, data.qvel)

    def _advance(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        data = self.physics.data
        # The simulator normally already holds x; write it only if someone moved it.
        if not np.array_equal(self.from_mujoco(data.qpos, data.qvel), x):
            self._set_state(x)
        self.physics.set_control(u)
        try:
            if self.params.track_limit is None:
                self.physics.step(self._n_sub)
            else:  # one MuJoCo step at a time, to see the cart reach the rail between them
                L = self.params.track_limit
                for k in range(self._n_sub):
                    self.physics.step()
                    if abs(data.qpos[0]) > L:
                        self._limit_reached(0, f"x = {data.qpos[0]:.4g} m beyond the track "
                                               f"limit {L:g} m (sub-step {k + 1} of "
                                               f"{self._n_sub})")
        except dm_control_PhysicsError as exc:
            # dm-control has reset the simulator (to the upright pole, reward 1): the
            # state it now holds is not a result of this step, so nothing may read it
            raise PhysicsError(f"{self.name}: MuJoCo failed stepping from state {x} "
                               f"with action {u}: {exc}") from exc
        return self.from_mujoco(data.qpos, data.qvel)
