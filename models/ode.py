"""Plants from a CasADi function: :class:`ODEPlant` turns ``f(x, u) -> xdot`` into a plant.

A user who knows the equations of motion writes them once as a ``casadi.Function`` and
gets a plant that learns, transfers, plans (MPC) and exports like the hand-derived plants
of :mod:`models.plants`: :class:`ODEPlant` is a :class:`~models.base.SymbolicPlant`, so
``dynamics(x, u)`` is the user's function, ``dynamics_function`` and ``step_function``
are ``casadi.Function`` objects built from it (SX graphs where the function allows), and
Jacobians come from CasADi's automatic differentiation.

Integration
-----------
``integrator="rk4"`` (the default) is classical Runge-Kutta with ``substeps`` steps per
control period, written out in CasADi operations (:func:`models.base.rk4_step`), the
scheme of every hand-derived plant. Any other value is the name of a
``casadi.integrator`` plugin (``"cvodes"``, ``"idas"``, ``"collocation"``, ``"rk"``), for
stiff systems or where an error-controlled step is wanted. RK4 is the default because

* its step is an SX expression, so ``step_function`` can be exported as C code
  (``Function.generate``) and embedded in an SX MPC graph; a SUNDIALS integrator is an
  opaque node that needs the SUNDIALS libraries at run time and an MX graph;
* it is accurate and fast at the control periods of the learning tasks. Measured on a
  damped oscillator ``A = [[0, 1], [-4, -0.3]]`` over ``dt = 0.1`` s against the matrix
  exponential (``python -m benchmarks.bench_ode``, CPU time of one numeric step; 2-core
  AMD EPYC at load 14): RK4 with 10 substeps has a largest error of 2.9e-10 at 90 us per
  step (1 substep: 3.4e-6 at 82 us), CVODES with CasADi's default tolerances 1.9e-6 at
  276 us, CVODES at tolerances 1e-12 1.9e-11 at 394 us, collocation with 5 elements
  4.4e-12 at 431 us. The step's cost is mostly the Python call, so RK4's substeps are
  almost free.

``discrete=True`` reads ``f`` as the discrete map ``x_next = f(x, u)`` over one control
period instead (e.g. a simulator's own semi-implicit Euler step); the plant then has no
continuous ``dynamics``.

Examples
--------
A damped oscillator, its position as the reward:

>>> import casadi as ca
>>> import numpy as np
>>> from models.ode import ODEPlant
>>> x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
>>> f = ca.Function("osc", [x, u], [ca.vertcat(x[1], -4 * x[0] - 0.3 * x[1] + u[0])])
>>> plant = ODEPlant(f, 0.1, action_low=[-1.0], action_high=[1.0],
...                  initial_mean=[1.0, 0.0], initial_cov=0.01 * np.eye(2),
...                  target=[0.0, 0.0], reward_weights=[1.0, 0.0], reward_width=0.5)
>>> plant.state_dim, plant.action_dim, plant.substeps
(2, 1, 10)
>>> plant.reset(np.random.default_rng(0), x0=np.array([1.0, 0.0]))
array([1., 0.])
>>> np.round(plant.step(np.array([0.0])), 4)
array([ 0.9803, -0.3914])
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from models.base import SymbolicPlant, resolve_reward, rk4_step
from tk_casadi.errors import OptionError, OptionTypeError
from tk_casadi.plant import SaturatingReward
from tk_casadi.validation import Fields, check_covariance, check_finite

__all__ = ["INTEGRATORS", "ODEParams", "ODEPlant"]

#: values of ``integrator``: ``"rk4"`` or a ``casadi.integrator`` plugin
INTEGRATORS = ("rk4", "cvodes", "idas", "collocation", "rk")


@dataclass(frozen=True)
class ODEParams:
    """The settings of an :class:`ODEPlant` built without a parameter dataclass of its own.

    Attributes
    ----------
    dt : float
        Control period in s.
    episode_steps : int
        Control steps in one episode.
    substeps : int
        RK4 steps per control period (1 for a discrete map or a ``casadi.integrator``).
    integrator : str
        One of :data:`INTEGRATORS`.
    discrete : bool
        Whether ``f`` is the discrete map over one period.
    """

    dt: float = 0.1
    episode_steps: int = 40
    substeps: int = 10
    integrator: str = "rk4"
    discrete: bool = False

    def __post_init__(self) -> None:
        f = Fields(self)
        f.real("dt", above=0.0)
        f.integer("episode_steps", "substeps", minimum=1)
        f.choice("integrator", INTEGRATORS)
        f.boolean("discrete")


def _vector(name: str, value, size: int | None = None) -> np.ndarray:
    v = np.asarray(value, dtype=float).reshape(-1)
    check_finite(f"ODEPlant.{name}", v)
    if size is not None and v.size != size:
        raise OptionError(f"ODEPlant.{name} must have {size} entries, got {v.size}")
    return v


class ODEPlant(SymbolicPlant):
    """A plant from a ``casadi.Function`` ``f(x, u) -> xdot`` (or a discrete map).

    Parameters
    ----------
    f : casadi.Function with inputs ``x`` (D, 1) and ``u`` (F, 1) and first output (D, 1):
        ``dx/dt`` (or ``x_next`` with ``discrete=True``). An MX function is expanded to SX
        where it can be; otherwise the plant's functions are MX graphs.
    dt : float, control period in s
    action_low, action_high : (F,) action bounds (actions are clipped into them)
    initial_mean : (D,) mean of the initial-state distribution
    initial_cov : (D, D) its covariance (symmetric positive semi-definite)
    target : (D,) target state of the reward
    reward : optional SaturatingReward (its ``C`` on the augmented state); without it,
        :func:`models.base.distance_reward` of ``reward_weights`` and ``reward_width``
    reward_weights : (D,) weights of the distance (default: 1 for every dimension)
    reward_width : float, width of the saturating reward
    angle_indices : state dimensions that are angles (models see them as sin, cos)
    state_names, action_names : optional names (default ``x0, x1, ...``, ``u0, ...``)
    episode_steps : control steps in one episode
    substeps : RK4 steps per period (``integrator="rk4"`` only)
    integrator : ``"rk4"`` or a ``casadi.integrator`` plugin (see the module docstring)
    discrete : read ``f`` as the discrete map over one period
    name : the plant's name
    params : the frozen dataclass of the physical parameters ``f`` was built from (what
        the registry and the source artefacts record; default :class:`ODEParams`)
    """

    def __init__(self, f: ca.Function, dt: float, *, action_low: Sequence[float],
                 action_high: Sequence[float], initial_mean: Sequence[float],
                 initial_cov, target: Sequence[float], reward: SaturatingReward | None = None,
                 reward_weights: Sequence[float] | None = None, reward_width: float = 1.0,
                 angle_indices: Sequence[int] = (), state_names: Sequence[str] | None = None,
                 action_names: Sequence[str] | None = None, episode_steps: int = 40,
                 substeps: int = 10, integrator: str = "rk4", discrete: bool = False,
                 name: str = "ode", params=None) -> None:
        if not isinstance(f, ca.Function):
            raise OptionTypeError(f"ODEPlant: f must be a casadi.Function f(x, u) -> xdot, "
                                  f"got {type(f).__name__}")
        if f.n_in() != 2 or f.n_out() < 1:
            raise OptionError(f"ODEPlant: f must take (x, u) and return xdot; {f.name()} has "
                              f"{f.n_in()} inputs and {f.n_out()} outputs")
        D, F = f.numel_in(0), f.numel_in(1)
        shapes = (f.size_in(0), f.size_in(1), f.size_out(0))
        if shapes != ((D, 1), (F, 1), (D, 1)):
            raise OptionError(f"ODEPlant: f must map a (D, 1) state and an (F, 1) action to "
                              f"a (D, 1) {'next state' if discrete else 'xdot'}; "
                              f"{f.name()} maps {shapes[0]} and {shapes[1]} to {shapes[2]}")
        if discrete or integrator != "rk4":
            substeps = 1
        settings = ODEParams(dt=dt, episode_steps=episode_steps, substeps=substeps,
                             integrator=integrator, discrete=discrete)
        if discrete and integrator != "rk4":
            raise OptionError("ODEPlant: a discrete map is not integrated; leave integrator "
                              "at 'rk4'")
        self._f = self._as_sx(f)
        self._sym = ca.SX if self._f.is_a("SXFunction") else ca.MX
        if integrator != "rk4":
            self._sym = ca.MX  # an integrator node lives in MX graphs only
        self.name = str(name)
        # CasADi's Function names: a letter, then letters, digits, single underscores
        self._fname = "_".join(filter(None, re.split(r"[^A-Za-z0-9]+", self.name))) or "ode"
        if not self._fname[0].isalpha():
            self._fname = "ode_" + self._fname
        self.params = settings if params is None else params
        self.settings = settings
        self.dt = settings.dt
        self.episode_steps = settings.episode_steps
        self.substeps = settings.substeps
        self.state_names = tuple(state_names) if state_names is not None else tuple(
            f"x{i}" for i in range(D))
        self.action_names = tuple(action_names) if action_names is not None else tuple(
            f"u{i}" for i in range(F))
        if (len(self.state_names), len(self.action_names)) != (D, F):
            raise OptionError(f"ODEPlant: {len(self.state_names)} state names and "
                              f"{len(self.action_names)} action names for f with D = {D}, "
                              f"F = {F}")
        self.action_low = _vector("action_low", action_low, F)
        self.action_high = _vector("action_high", action_high, F)
        if not np.all(self.action_low < self.action_high):
            raise OptionError(f"ODEPlant: action_low {self.action_low} must lie below "
                              f"action_high {self.action_high}")
        self.angle_indices = tuple(int(i) for i in angle_indices)
        if any(not 0 <= i < D for i in self.angle_indices) or len(
                set(self.angle_indices)) != len(self.angle_indices):
            raise OptionError(f"ODEPlant: angle_indices {self.angle_indices} must be distinct "
                              f"state indices below {D}")
        self.initial_mean = _vector("initial_mean", initial_mean, D)
        cov = np.asarray(initial_cov, dtype=float)
        if cov.shape != (D, D):
            raise OptionError(f"ODEPlant.initial_cov must be ({D}, {D}), got {cov.shape}")
        self.initial_cov = check_covariance("ODEPlant.initial_cov", cov, dim=D)
        self.target = _vector("target", target, D)
        w = None if reward is not None or reward_weights is None else _vector(
            "reward_weights", reward_weights, D)
        self.reward_spec = resolve_reward("ODEPlant", reward, w, reward_width,
                                          self.angle_indices, D)
        value = np.asarray(self._f(self.initial_mean, (self.action_low + self.action_high) / 2))
        if not np.all(np.isfinite(value)):
            raise OptionError(f"ODEPlant: f({self.initial_mean}, mid-range action) is not "
                              f"finite: {value.ravel()}")

    @staticmethod
    def _as_sx(f: ca.Function) -> ca.Function:
        """``f`` as an SX function when it can be expanded (an MX graph of plain
        operations), else ``f`` itself."""
        if f.is_a("SXFunction"):
            return f
        try:
            return f.expand()
        except RuntimeError:
            return f

    @property
    def f(self) -> ca.Function:
        """The user's function (expanded to SX where possible)."""
        return self._f

    def dynamics(self, x, u):
        """``dx/dt`` at state ``x`` (D,), action ``u`` (F,): the user's function ``f``."""
        if self.settings.discrete:
            raise OptionError(f"{self.name}: built from a discrete map, it has no "
                              f"continuous dynamics (use step_function)")
        return self._f(x, u)

    def _discrete(self, x, u):
        if self.settings.discrete:
            return self._f(x, u)
        if self.settings.integrator == "rk4":
            return rk4_step(self._f, x, u, self.dt / self.substeps, self.substeps)
        return self._integrator(x0=x, u=u)["xf"]

    @property
    def _integrator(self) -> ca.Function:
        fn = self.__dict__.get("_integrator_fn")
        if fn is None:
            xs = ca.MX.sym("x", self.state_dim)
            us = ca.MX.sym("u", self.action_dim)
            fn = ca.integrator(f"{self._fname}_integrator", self.settings.integrator,
                               {"x": xs, "u": us, "ode": self._f(xs, us)}, 0.0, self.dt)
            self.__dict__["_integrator_fn"] = fn
        return fn

    @property
    def dynamics_function(self) -> ca.Function:
        """``f`` as ``(x, u) -> xdot`` named after the plant (built once)."""
        fn = self.__dict__.get("_dyn_fn")
        if fn is None:
            x = self._sym.sym("x", self.state_dim)
            u = self._sym.sym("u", self.action_dim)
            fn = ca.Function(f"{self._fname}_dynamics", [x, u], [self.dynamics(x, u)],
                             ["x", "u"], ["xdot"])
            self.__dict__["_dyn_fn"] = fn
        return fn

    @property
    def step_function(self) -> ca.Function:
        """One control period as ``(x, u) -> x_next`` (SX for RK4 on an SX-capable ``f``
        and for discrete maps, MX otherwise; built once)."""
        fn = self.__dict__.get("_step_fn")
        if fn is None:
            x = self._sym.sym("x", self.state_dim)
            u = self._sym.sym("u", self.action_dim)
            fn = ca.Function(f"{self._fname}_step", [x, u], [self._discrete(x, u)],
                             ["x", "u"], ["x_next"])
            self.__dict__["_step_fn"] = fn
        return fn
