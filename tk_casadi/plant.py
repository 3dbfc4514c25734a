"""The plant protocol: everything the learning code knows about a controlled system.

``tk_casadi`` sees plants only through :class:`Plant`, a :class:`typing.Protocol`; it never
imports a concrete plant. The plant collection in ``models`` implements it
(``models.base.Plant``), and anything else with the same attributes and methods works too.
The angle augmentation and the saturating-reward specification, which the rollout needs
as well as the plants, live here beside the protocol, and so does the optional statement of
a task's success criterion (:class:`SuccessCriterion`), which the learner records per
episode and the transfer measures read (L, the episode from which the task stays learned).

Conventions
-----------
* argument order is ``(x, u)``: state first, then action;
* a state is a 1-D array of length ``state_dim``, an action one of length ``action_dim``;
* angles listed in ``angle_indices`` are seen by models and policies as ``(sin, cos)``
  pairs appended after the raw state in the order of ``angle_indices`` (PILCO's ``gTrig``
  order), see :func:`augment_angles`.

Optional attributes (read with ``getattr`` and a default, so a plant without them still
satisfies the protocol): ``state_limits``, a tuple of :class:`StateLimit` (where the state
must stay: a rail's ends, the ground), and ``events``, a list of :class:`PlantEvent`
recorded since the last ``reset`` (e.g. the cart hitting its rail). The learner turns the
limits into chance constraints only when asked (:mod:`tk_casadi.constraints`) and copies
the events into each episode's record.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from tk_casadi.errors import DataError, OptionTypeError
from tk_casadi.validation import Fields, check_finite

__all__ = ["Plant", "PlantEvent", "SaturatingReward", "StateLimit", "SuccessCriterion",
           "augment_angles", "episode_success", "params_identity", "success_criterion"]


def augment_angles(x, angle_indices: tuple[int, ...]) -> np.ndarray:
    """Append ``(sin x_i, cos x_i)`` for each ``i`` in ``angle_indices`` (PILCO order).

    Parameters
    ----------
    x : (D,) or (N, D) array
    angle_indices : indices of angle dimensions

    Returns
    -------
    (D + 2A,) or (N, D + 2A) array
    """
    x = np.asarray(x, dtype=float)
    idx = list(angle_indices)
    if not idx:
        return x.copy()
    ang = x[..., idx]
    pairs = np.stack([np.sin(ang), np.cos(ang)], axis=-1).reshape(*x.shape[:-1], 2 * len(idx))
    return np.concatenate([x, pairs], axis=-1)


def params_identity(params) -> dict:
    """A plant's parameter dataclass as a dict for result files and their configuration
    hashes: :func:`dataclasses.asdict`, except that fields the dataclass lists in its
    ``LATER_FIELDS`` class attribute (``{name: default}``, fields added after result files
    existed) are left out while at that default. So a file written before a field existed
    stays valid for runs that do not use it, and ``models.load(name, **identity)`` still
    rebuilds the same plant. Anything that is not a dataclass gives ``{}``.
    """
    if not dataclasses.is_dataclass(params) or isinstance(params, type):
        return {}
    d = dataclasses.asdict(params)
    for name, default in getattr(type(params), "LATER_FIELDS", {}).items():
        if name in d and d[name] == default:
            del d[name]
    return d


@dataclass(frozen=True)
class SaturatingReward:
    """Saturating reward ``r(x) = exp(-d^2 / (2 width^2))`` (paper eq. 10).

    The distance is ``d^2 = (phi(x) - phi(x*))^T C^T C (phi(x) - phi(x*))`` where ``phi``
    is :func:`augment_angles` with the plant's angle indices and ``x*`` the target state.
    In PILCO's ``lossSat`` convention this is ``exp(-(z - z*)^T W (z - z*) / 2)`` with
    ``W = C^T C / width^2`` on the augmented state ``z = phi(x)``.

    Attributes
    ----------
    C : (k, D + 2A) array
        Linear map from the augmented state error to the physical distance vector.
    width : float
        Width ``w`` of the saturating reward (same unit as ``d``), > 0.
    """

    C: np.ndarray
    width: float

    def __post_init__(self) -> None:
        C = np.atleast_2d(np.asarray(self.C, dtype=float))
        check_finite("SaturatingReward.C", C)
        object.__setattr__(self, "C", C)
        Fields(self).real("width", above=0)

    @property
    def W(self) -> np.ndarray:
        """``C^T C / width^2`` on the augmented state, shape (D + 2A, D + 2A)."""
        return self.C.T @ self.C / self.width**2


@dataclass(frozen=True)
class SuccessCriterion:
    """A task's success test on one episode: the distance ``d(x)`` to the target (the
    reward's distance, :meth:`Plant.distance`) stays below ``tolerance`` in every state of
    the episode's last ``hold_seconds``.

    The states tested are the last :meth:`hold_states` of the episode's ``T + 1`` states
    (``round(hold_seconds / dt)``: 10 at ``dt = 0.1`` s, as the cart-pole swing-up study
    has always counted "the whole last second").

    Attributes
    ----------
    tolerance : float, > 0, in the unit of ``d``
    hold_seconds : float, > 0
    description : str, the criterion in words for reports (e.g. "the pole tip within
        0.1 m of the upright target for the whole last second")
    """

    tolerance: float
    hold_seconds: float = 1.0
    description: str = ""

    def __post_init__(self) -> None:
        f = Fields(self)
        f.real("tolerance", "hold_seconds", above=0)
        if not isinstance(self.description, str):
            raise OptionTypeError(f"SuccessCriterion.description must be a string, got "
                                  f"{self.description!r}")

    def hold_states(self, dt: float) -> int:
        """How many final states the test covers at control period ``dt`` (>= 1)."""
        return max(1, int(round(self.hold_seconds / dt)))

    def met(self, plant, states) -> bool:
        """Whether the episode of ``states`` ((T+1, D), the first state first) meets it."""
        X = np.asarray(states, dtype=float)
        if X.ndim != 2 or len(X) == 0:
            raise DataError(f"{plant.name}: success test needs (T+1, D) states, got shape "
                            f"{X.shape}")
        tail = X[-self.hold_states(plant.dt):]
        return bool(max(plant.distance(x) for x in tail) < self.tolerance)

    def least_reward(self, plant, steps: int) -> float:
        """The least reward an episode of ``steps`` steps that meets the criterion earns
        (its success level): each tested state the reward counts (all but ``x_0``, which
        is tested only when ``steps`` is below the hold states) earns more than
        ``exp(-tolerance^2 / (2 width^2))`` of the saturating reward and every other
        state at least 0, so the bound is ``min(hold states, steps)`` times that."""
        held = min(self.hold_states(plant.dt), int(steps))
        return held * math.exp(-0.5 * self.tolerance**2 / plant.reward_spec.width**2)


def success_criterion(plant) -> SuccessCriterion | None:
    """The plant's optional ``success_criterion`` (None when it states none).

    Raises
    ------
    OptionTypeError
        If the attribute is there but not a :class:`SuccessCriterion`.
    """
    crit = getattr(plant, "success_criterion", None)
    if crit is not None and not isinstance(crit, SuccessCriterion):
        raise OptionTypeError(f"{plant.name}.success_criterion must be a SuccessCriterion "
                              f"or None, got {type(crit).__name__}")
    return crit


def episode_success(plant, states, steps: int) -> bool | None:
    """Whether an episode of ``steps`` planned steps met the plant's success criterion.

    None when the plant states no criterion; False when the episode stopped early (the
    plant failed: fewer than ``steps + 1`` states), since it did not reach its end.
    """
    crit = success_criterion(plant)
    if crit is None:
        return None
    if len(states) < int(steps) + 1:
        return False
    return crit.met(plant, states)


@dataclass(frozen=True)
class StateLimit:
    """A physical limit of one state entry, ``lower <= x[index] <= upper``.

    What a plant states about itself (its rail ends, the ground); the risk with which a
    learner plans to respect it belongs to the learner
    (:class:`tk_casadi.constraints.StateBound`).

    Attributes
    ----------
    index : int, the state entry (0-based)
    lower, upper : float, the limits in the state's units (``-inf`` / ``inf``: none on that
        side; at least one finite, ``lower < upper``)
    name : str, what the limit is (``"track_limit"``, ``"ground"``); also the ``kind`` of the
        :class:`PlantEvent` recorded when the plant reaches it
    """

    index: int
    lower: float = -np.inf
    upper: float = np.inf
    name: str = "state_limit"

    def __post_init__(self) -> None:
        f = Fields(self)
        f.integer("index", minimum=0)
        f.real("lower", "upper", finite=False)
        f.require(np.isfinite(self.lower) or np.isfinite(self.upper),
                  f"needs a finite lower or upper limit, got [{self.lower}, {self.upper}]")
        f.require(self.lower < self.upper,
                  f"lower must be below upper, got [{self.lower}, {self.upper}]")
        f.require(isinstance(self.name, str) and self.name != "",
                  f"must be a non-empty string, got {self.name!r}", field="name")

    def violated(self, x) -> bool:
        """Whether state ``x`` (D,) lies outside the limit."""
        v = float(np.asarray(x, dtype=float).reshape(-1)[self.index])
        return bool(v < self.lower or v > self.upper)


@dataclass(frozen=True)
class PlantEvent:
    """Something that happened in a plant during an episode (recorded in ``plant.events``).

    Attributes
    ----------
    step : int, the control step (1-based: step ``t`` leads from ``x_{t-1}`` to ``x_t``)
    kind : str, e.g. the :attr:`StateLimit.name` of the limit that was reached
    detail : str, a human-readable account (values and units)
    """

    step: int
    kind: str
    detail: str = ""


@runtime_checkable
class Plant(Protocol):
    """What the learner, rollout and transfer code need from a plant.

    Attributes
    ----------
    name : str
    state_names, action_names : tuple of str (their lengths are D and F)
    action_low, action_high : (F,) arrays, the action bounds
    dt : float, control period in seconds
    episode_steps : int, default number of control steps of one episode
    angle_indices : tuple of int, state dimensions that are angles
    initial_mean : (D,) array, mean of the initial-state distribution
    initial_cov : (D, D) array, its covariance
    target : (D,) array, the target state (only the dimensions the reward uses matter)
    reward_spec : SaturatingReward
    params : the plant's physical parameters (a frozen dataclass)

    Optional (not part of the runtime check, read through :func:`success_criterion`):
    ``success_criterion``, a :class:`SuccessCriterion` stating when an episode has done
    the task; without it episodes record no success and runs report no L.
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
    params: Any

    @property
    def state_dim(self) -> int:
        """D."""

    @property
    def action_dim(self) -> int:
        """F."""

    def reset(self, rng: np.random.Generator, x0: np.ndarray | None = None) -> np.ndarray:
        """Start an episode from ``x0`` or a draw of the initial distribution; the state."""

    def step(self, u: np.ndarray) -> np.ndarray:
        """Apply action ``u`` (F,) for one period ``dt``; return the next state (D,)."""

    def clip_action(self, u: np.ndarray) -> np.ndarray:
        """``u`` checked (finite, shape (F,)) and clipped into the action bounds."""

    def reward(self, x: np.ndarray) -> float:
        """The saturating reward of state ``x`` in [0, 1]."""

    def distance(self, x: np.ndarray) -> float:
        """The physical distance ``d`` of state ``x`` to the target."""
