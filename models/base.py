"""Base classes of the plants: :class:`Plant` implements :class:`tk_casadi.plant.Plant`.

A plant is a controlled dynamical system sampled every ``dt`` seconds. ``tk_casadi``
knows plants only through the protocol :class:`tk_casadi.plant.Plant`, which every plant
here implements by subclassing :class:`Plant`; it never imports this package below its
command-line and study layers. Hand-derived plants additionally subclass
:class:`SymbolicPlant`, which supplies a pure continuous-time ``dynamics(x, u)``
written with CasADi operations only, so the same code returns numbers or builds
SX/MX graphs.

Conventions (used everywhere in the project)
--------------------------------------------
* argument order is always ``(x, u)`` -- state first, then action;
* a state is a 1-D array of length ``state_dim``; an action of length ``action_dim``;
* actions outside ``[action_low, action_high]`` are clipped by :meth:`Plant.step`
  (documented, not an error); NaN or infinite actions raise :class:`PlantInputError`;
* angles listed in ``angle_indices`` are wrapped to ``(-pi, pi]`` only where a plant says
  so; models and policies see them as ``(sin, cos)`` pairs (PILCO's ``gTrig`` order:
  the pairs are appended after the raw state in the order of ``angle_indices``).
"""

from __future__ import annotations

import abc

import casadi as ca
import numpy as np

from tk_casadi.errors import (
    NonFiniteStateError,
    OptionError,
    OptionTypeError,
    PhysicsError,
    PlantInputError,
)
from tk_casadi.plant import (
    PlantEvent,
    SaturatingReward,
    StateLimit,
    SuccessCriterion,
    augment_angles,
)

__all__ = [
    "Plant",
    "PlantEvent",
    "PlantInputError",
    "SaturatingReward",
    "StateLimit",
    "SymbolicPlant",
    "augment_angles",
    "distance_reward",
    "rk4_step",
]


class Plant(abc.ABC):
    """Base class of every plant.

    Subclasses set the attributes below in ``__init__`` and implement
    :meth:`_advance` (one control step from the current internal state).

    Attributes
    ----------
    name : str
    state_names, action_names : tuple of str
    action_low, action_high : (F,) arrays, the action bounds
    dt : float, control period in seconds
    episode_steps : int, default number of control steps in one episode
    angle_indices : tuple of int, state dimensions that are angles
    initial_mean : (D,) array, mean of the initial-state distribution
    initial_cov : (D, D) array, covariance of the initial-state distribution
    target : (D,) array, the target state (only the dimensions the reward uses matter)
    reward_spec : SaturatingReward
    params : the frozen dataclass of physical parameters the plant was built from
    success_criterion : SuccessCriterion or None, when an episode has done the task (every
        plant of the collection states one; see :mod:`tk_casadi.plant`)
    state_limits : tuple of StateLimit, where the state must stay (a rail's ends, the
        ground); empty by default
    events : list of PlantEvent, recorded since the last :meth:`reset`: one per control
        step in which a state limit was reached (at the step's end, or at any moment during
        it that the subclass reports through :meth:`_limit_reached`)
    """

    name: str
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    action_low: np.ndarray
    action_high: np.ndarray
    dt: float
    episode_steps: int
    angle_indices: tuple[int, ...]
    initial_mean: np.ndarray
    initial_cov: np.ndarray
    target: np.ndarray
    reward_spec: SaturatingReward
    params: object
    success_criterion: SuccessCriterion | None = None

    state_limits: tuple[StateLimit, ...] = ()
    events: list[PlantEvent] | tuple = ()

    _state: np.ndarray | None = None
    _failure: str | None = None
    _steps: int = 0

    # ------------------------------------------------------------------ shapes
    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    # ------------------------------------------------------------- simulation
    @property
    def state(self) -> np.ndarray:
        """The current state (a copy); raises if :meth:`reset` was never called."""
        if self._state is None:
            raise RuntimeError(f"{self.name}: call reset(rng) before reading the state")
        return self._state.copy()

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """Draw ``x0 ~ N(initial_mean, initial_cov)``."""
        return rng.multivariate_normal(self.initial_mean, self.initial_cov)

    def reset(self, rng: np.random.Generator, x0: np.ndarray | None = None) -> np.ndarray:
        """Start an episode from ``x0`` or from a draw of the initial distribution."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError("reset needs a numpy.random.Generator (no global random state)")
        x = self.sample_initial_state(rng) if x0 is None else self.check_state(x0)
        self._failure = None
        self._state = self._set_state(x)
        self.events: list[PlantEvent] = []
        self._steps = 0
        return self.state

    def step(self, u: np.ndarray) -> np.ndarray:
        """Apply action ``u`` for one control period ``dt``; return the next state.

        Out-of-range actions are clipped to ``[action_low, action_high]``; NaN or
        infinite actions raise :class:`PlantInputError`.

        Raises
        ------
        PhysicsError
            The simulator failed during this step, or failed earlier and the plant was not
            :meth:`reset` since: a failed plant refuses to step, so that whatever state the
            simulator falls back to is never recorded as data.
        NonFiniteStateError
            The state became NaN or infinite (the plant then refuses to step as well).
        """
        if self._failure is not None:
            raise PhysicsError(f"{self.name}: refusing to step after a failure "
                               f"({self._failure}); call reset(rng) first")
        if self._state is None:
            raise RuntimeError(f"{self.name}: call reset(rng) before step(u)")
        u = self.clip_action(u)
        self._reached: dict[int, str] = {}
        try:
            x_next = np.asarray(self._advance(self._state, u), dtype=float).reshape(-1)
        except PhysicsError as exc:
            self._failure = str(exc)
            raise
        if not np.all(np.isfinite(x_next)):
            self._failure = f"non-finite state after action {u}"
            raise NonFiniteStateError(
                f"{self.name}: the state became non-finite after action {u}; "
                f"previous state {self._state}"
            )
        self._state = x_next
        self._steps += 1
        self._record_limits(x_next)
        return self.state

    def _limit_reached(self, k: int, detail: str) -> None:
        """For :meth:`_advance`: ``state_limits[k]`` was reached during the step (e.g. at a
        simulator sub-step), although the state at the step's end may be back inside."""
        self._reached.setdefault(k, detail)

    def _record_limits(self, x: np.ndarray) -> None:
        """One :class:`PlantEvent` per limit reached in the step just taken."""
        for k, lim in enumerate(self.state_limits):
            detail = self._reached.get(k)
            if detail is None and lim.violated(x):
                detail = (f"{self.state_names[lim.index]} = {x[lim.index]:.4g} outside "
                          f"[{lim.lower:g}, {lim.upper:g}] at the end of the step")
            if detail is not None:
                self.events.append(PlantEvent(self._steps, lim.name, detail))

    def check_state(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.shape != (self.state_dim,):
            raise PlantInputError(
                f"{self.name}: state must have {self.state_dim} entries "
                f"{self.state_names}, got shape {np.shape(x)}"
            )
        bad = np.flatnonzero(~np.isfinite(x))
        if bad.size:
            names = [self.state_names[i] for i in bad]
            raise PlantInputError(f"{self.name}: non-finite state entries {names}: {x}")
        return x

    def clip_action(self, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=float).reshape(-1)
        if u.shape != (self.action_dim,):
            raise PlantInputError(
                f"{self.name}: action must have {self.action_dim} entries "
                f"{self.action_names}, got shape {np.shape(u)}"
            )
        bad = np.flatnonzero(~np.isfinite(u))
        if bad.size:
            names = [self.action_names[i] for i in bad]
            raise PlantInputError(f"{self.name}: non-finite action entries {names}: {u}")
        return np.clip(u, self.action_low, self.action_high)

    # ------------------------------------------------------------------ reward
    def distance(self, x: np.ndarray) -> float:
        """The physical distance ``d`` of state ``x`` to the target (paper eq. 10)."""
        z = augment_angles(np.asarray(x, dtype=float), self.angle_indices)
        zt = augment_angles(self.target, self.angle_indices)
        return float(np.linalg.norm(self.reward_spec.C @ (z - zt)))

    def reward(self, x: np.ndarray) -> float:
        """``exp(-d^2 / (2 w^2))`` in [0, 1]."""
        d = self.distance(x)
        return float(np.exp(-0.5 * d**2 / self.reward_spec.width**2))

    # ------------------------------------------------------- subclass hooks
    def _set_state(self, x: np.ndarray) -> np.ndarray:
        """Put the simulator in state ``x``; return the state actually set."""
        return x.copy()

    @abc.abstractmethod
    def _advance(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Advance one control period from state ``x`` with (clipped) action ``u``.

        A simulator failure must be raised as :class:`~tk_casadi.errors.PhysicsError`
        (naming the state and action), never hidden behind a reset state.
        """


def distance_reward(weights, angle_indices: tuple[int, ...], width: float) -> SaturatingReward:
    """A :class:`SaturatingReward` on a weighted distance of the state to the target.

    ``d^2 = sum_i w_i^2 (x_i - x*_i)^2`` over the non-angle dimensions plus
    ``sum_j w_j^2 ((sin x_j - sin x*_j)^2 + (cos x_j - cos x*_j)^2)`` over the angles
    (the chord between the two angles on a circle of radius ``w_j``). A weight 0 leaves
    its dimension out. For a pendulum of length ``l`` with the angle first, weights
    ``(l, 0)`` make ``d`` the distance of the tip to the target tip.

    Parameters
    ----------
    weights : (D,) array of non-negative weights, at least one positive
    angle_indices : the plant's angle dimensions
    width : width ``w`` of ``exp(-d^2 / (2 w^2))``, in the unit of ``d``

    Returns
    -------
    SaturatingReward with ``C`` of shape (rows, D + 2A)

    Examples
    --------
    >>> r = distance_reward([2.0, 0.0], (0,), 0.5)
    >>> r.C
    array([[0., 0., 2., 0.],
           [0., 0., 0., 2.]])
    """
    w = np.asarray(weights, dtype=float).reshape(-1)
    if not np.all(np.isfinite(w)) or np.any(w < 0) or not np.any(w > 0):
        raise PlantInputError(f"reward weights must be finite, >= 0 and not all 0, got {w}")
    D, angles = w.size, list(angle_indices)
    if any(not 0 <= i < D for i in angles):
        raise PlantInputError(f"angle indices {tuple(angles)} do not fit {D} state entries")
    rows = []
    for i in range(D):
        if w[i] == 0:
            continue
        cols = [i] if i not in angles else [D + 2 * angles.index(i), D + 2 * angles.index(i) + 1]
        for c in cols:
            row = np.zeros(D + 2 * len(angles))
            row[c] = w[i]
            rows.append(row)
    return SaturatingReward(np.array(rows), width)


def resolve_reward(owner: str, reward, weights, width: float,
                   angle_indices: tuple[int, ...], state_dim: int) -> SaturatingReward:
    """A user plant's reward: ``reward`` if given (checked to be a
    :class:`SaturatingReward` whose ``C`` fits the augmented state), else
    :func:`distance_reward` of ``weights`` ((D,), already checked; None: all ones) and
    ``width``. ``owner`` names the plant in the errors."""
    if reward is None:
        w = np.ones(state_dim) if weights is None else weights
        reward = distance_reward(w, angle_indices, width)
    elif not isinstance(reward, SaturatingReward):
        raise OptionTypeError(f"{owner}: reward must be a SaturatingReward, got "
                              f"{type(reward).__name__}")
    columns = state_dim + 2 * len(angle_indices)
    if reward.C.shape[1] != columns:
        raise OptionError(f"{owner}: reward.C has {reward.C.shape[1]} columns; the "
                          f"augmented state has {columns}")
    return reward


def rk4_step(f: ca.Function, x, u, h: float, substeps: int = 1):
    """Classical fourth-order Runge-Kutta for ``dx/dt = f(x, u)`` over ``substeps * h``.

    Works on numbers and on CasADi symbols alike (``u`` held constant).
    """
    for _ in range(substeps):
        k1 = f(x, u)
        k2 = f(x + h / 2 * k1, u)
        k3 = f(x + h / 2 * k2, u)
        k4 = f(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


class SymbolicPlant(Plant):
    """A plant with hand-derived continuous-time dynamics.

    Subclasses implement :meth:`dynamics` with CasADi operations only and set
    ``substeps`` (RK4 steps per control period). :attr:`step_function` is the
    discrete map ``x_{t+1} = F(x_t, u_t)`` as a ``casadi.Function``.
    """

    substeps: int = 10

    @abc.abstractmethod
    def dynamics(self, x, u):
        """Continuous-time ``dx/dt`` (CasADi expression or DM) at state ``x``, action ``u``."""

    def _discrete(self, x, u):
        """Hook for subclasses with contact or other non-smooth post-processing."""
        f = self.dynamics_function
        return rk4_step(f, x, u, self.dt / self.substeps, self.substeps)

    @property
    def dynamics_function(self) -> ca.Function:
        """``dynamics`` as a ``casadi.Function`` ``(x, u) -> xdot`` (built once)."""
        fn = self.__dict__.get("_dyn_fn")
        if fn is None:
            x = ca.SX.sym("x", self.state_dim)
            u = ca.SX.sym("u", self.action_dim)
            fn = ca.Function(f"{self.name}_dynamics", [x, u], [self.dynamics(x, u)],
                             ["x", "u"], ["xdot"])
            self.__dict__["_dyn_fn"] = fn
        return fn

    @property
    def step_function(self) -> ca.Function:
        """One control period as a ``casadi.Function`` ``(x, u) -> x_next`` (built once)."""
        fn = self.__dict__.get("_step_fn")
        if fn is None:
            x = ca.SX.sym("x", self.state_dim)
            u = ca.SX.sym("u", self.action_dim)
            fn = ca.Function(f"{self.name}_step", [x, u], [self._discrete(x, u)],
                             ["x", "u"], ["x_next"])
            self.__dict__["_step_fn"] = fn
        return fn

    def _advance(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        return np.asarray(self.step_function(x, u)).reshape(-1)
