"""Gymnasium environments as plants: :class:`GymnasiumPlant`.

Any environment with Gymnasium's API (``reset(seed=...) -> (obs, info)``,
``step(a) -> (obs, reward, terminated, truncated, info)``) and continuous ``Box`` spaces
becomes a plant of the project's protocol (:class:`tk_casadi.plant.Plant`), so that
PILCO learns on it and Trapper Keeper transfers between two of its settings. Gymnasium is
an optional dependency (``pip install -e ".[gymnasium]"``); it is imported when a plant
is built, not when :mod:`models` is.

What the plant takes from the environment, and what the user supplies
-------------------------------------------------------------------
* **Actions**: a 1-D ``Box`` action space with finite bounds; the bounds are the plant's
  ``action_low`` and ``action_high`` (the policy's squashing range). Actions are clipped
  into them and passed in the space's dtype.
* **Time step**: ``env.unwrapped.dt`` where the environment has it (classic control's
  pendulum, the MuJoCo environments), else the argument ``dt`` is required.
  ``action_repeat`` holds each action for that many environment steps (a control period
  of ``action_repeat * dt``).
* **State**: the observation by default; where the observation is not the state, a
  function ``observation_to_state(obs) -> state``. Gymnasium's ``Pendulum-v1`` observes
  ``(cos θ, sin θ, θ̇)``; its state is ``(θ, θ̇)`` with ``θ = atan2(sin θ, cos θ)``
  and ``angle_indices = (0,)``. Angles are **unwrapped** along an episode (each new
  angle is taken within ±π of the previous one, the first within ±π of the initial
  mean), so a pendulum that swings through the bottom keeps a continuous angle and the
  dynamics model never sees a jump of 2π.
* **Reward**: the learner optimises the project's saturating reward
  ``exp(-d^2 / (2 w^2))`` on a ``target`` state the user gives, with ``d`` from
  ``reward_weights`` (:func:`models.base.distance_reward`) or a full ``reward``
  specification. The environment's own reward is recorded beside it: per control step
  (summed over the repeated environment steps) in :meth:`GymnasiumPlant.episode_log`,
  which the learner stores in each episode record.
* **Initial distribution**: the user gives ``initial_mean`` and ``initial_cov``, or it is
  estimated from :data:`INITIAL_DRAWS` (200) ``reset`` draws with the seeds 0 .. 199
  (angles averaged on the circle). An :class:`~tk_casadi.errors.InitialStateWarning`
  says when the draws are far from Gaussian (a Shapiro-Wilk test per state dimension at
  p < 0.001, e.g. a uniform start). With a ``set_state(env, x) -> obs`` function the
  plant can put the environment into a given state: episodes then start from draws of
  ``N(initial_mean, initial_cov)`` (when the user gave them) and ``reset(rng, x0)`` works;
  without it episodes start from the environment's own ``reset``.
* **Episode ends**: ``terminated`` or ``truncated`` before the learner's last step ends
  the episode as a plant failure does (:func:`tk_casadi.learner.run_episode`): a step
  whose control period was completed is data, the environment refuses the next step with
  :class:`~tk_casadi.errors.EpisodeEndError` and the rest of the episode scores 0; the
  reason is in the warning and in the episode log. A period cut short by the end (with
  ``action_repeat > 1``) is not data.
* **Seeding**: every ``reset(rng)`` calls ``env.reset(seed=s)`` with ``s`` drawn from the
  learner's generator, so a run is reproducible from its seed.
* **Parameters**: ``make_kwargs`` go to ``gymnasium.make``; ``attributes`` are set on
  ``env.unwrapped`` after it is made (each must exist already: a misspelt attribute is an
  error, not a silent no-op). Gymnasium's pendulum takes ``g`` in ``make`` and has its
  mass ``m`` and length ``l`` as attributes.

Bad inputs give one-line errors naming the space: a ``Discrete`` (or any non-``Box``)
space, an image observation space, an action space without finite bounds
(:class:`~tk_casadi.errors.SpaceError`), an observation of the wrong shape
(:class:`~tk_casadi.errors.SpaceError`) and a non-finite observation
(:class:`~tk_casadi.errors.NonFiniteStateError`, which ends an episode as a failure).

The registered examples (``gymnasium:Pendulum-v1``) are in :mod:`models.plants.pendulum`.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from models.base import Plant, resolve_reward
from tk_casadi.errors import (
    EpisodeEndError,
    InitialStateWarning,
    NonFiniteStateError,
    OptionError,
    OptionTypeError,
    PlantInputError,
    SpaceError,
)
from tk_casadi.plant import SaturatingReward
from tk_casadi.validation import check_covariance, check_finite

__all__ = ["INITIAL_DRAWS", "NORMALITY_P", "GymnasiumParams", "GymnasiumPlant",
           "import_gymnasium"]

#: ``reset`` draws from which the initial distribution is estimated when not given
INITIAL_DRAWS = 200
#: Shapiro-Wilk p-value below which a state dimension's draws are called non-Gaussian
NORMALITY_P = 1e-3


def import_gymnasium():
    """The ``gymnasium`` module, or an OptionError saying how to install it."""
    try:
        import gymnasium
    except ImportError as exc:
        raise OptionError('Gymnasium plants need the gymnasium package: '
                          'pip install -e ".[gymnasium]"') from exc
    return gymnasium


@dataclass(frozen=True)
class GymnasiumParams:
    """What a :class:`GymnasiumPlant` built without a parameter dataclass of its own was
    made from (recorded by source artefacts and result files).

    Attributes
    ----------
    env_id : str, the environment id
    make_kwargs : dict, keyword arguments of ``gymnasium.make``
    attributes : dict, attributes set on ``env.unwrapped``
    action_repeat : int, environment steps per control step
    """

    env_id: str = ""
    make_kwargs: dict = field(default_factory=dict)
    attributes: dict = field(default_factory=dict)
    action_repeat: int = 1


def _wrap(a):
    """Angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)


class GymnasiumPlant(Plant):
    """A Gymnasium environment as a plant (see the module docstring for every rule).

    Parameters
    ----------
    env : a ``gymnasium.Env`` or an environment id for ``gymnasium.make``
    target : (D,) target state of the learner's saturating reward
    reward : optional SaturatingReward; without it
        ``distance_reward(reward_weights, angle_indices, reward_width)``
    reward_weights : (D,) distance weights (default 1 for every state dimension)
    reward_width : float, width of the saturating reward
    observation_to_state : optional ``obs -> state`` (default: the observation)
    state_names : names of the D state entries (default ``s0, s1, ...``)
    action_names : names of the F actions (default ``a0, a1, ...``)
    angle_indices : state dimensions that are angles
    unwrap_angles : keep angles continuous along an episode (default True)
    initial_mean, initial_cov : the initial-state distribution (both or neither; neither:
        estimated from ``initial_draws`` resets)
    initial_draws : resets used for the estimate
    set_state : optional ``(env, x) -> obs`` putting the environment into state ``x``
    dt : control period of one environment step in s, required when the environment
        has no ``unwrapped.dt`` (and must agree with it when it has)
    action_repeat : environment steps per control step
    episode_steps : control steps of an episode (default: the environment's time limit
        divided by ``action_repeat``; required when it has none)
    make_kwargs : keyword arguments of ``gymnasium.make`` (with an id only)
    attributes : ``{name: value}`` set on ``env.unwrapped`` after it is made
    reset_options : the ``options`` argument of every ``env.reset``
    name : the plant's name (default ``gymnasium:<id>``)
    params : the frozen parameter dataclass the plant was built from (default: a
        dataclass of ``make_kwargs``, ``attributes`` and ``action_repeat``)
    """

    def __init__(self, env, *, target: Sequence[float],
                 reward: SaturatingReward | None = None,
                 reward_weights: Sequence[float] | None = None, reward_width: float = 1.0,
                 observation_to_state: Callable[[np.ndarray], np.ndarray] | None = None,
                 state_names: Sequence[str] | None = None,
                 action_names: Sequence[str] | None = None,
                 angle_indices: Sequence[int] = (), unwrap_angles: bool = True,
                 initial_mean: Sequence[float] | None = None, initial_cov=None,
                 initial_draws: int = INITIAL_DRAWS,
                 set_state: Callable[[object, np.ndarray], np.ndarray] | None = None,
                 dt: float | None = None, action_repeat: int = 1,
                 episode_steps: int | None = None, make_kwargs: dict | None = None,
                 attributes: dict | None = None, reset_options: dict | None = None,
                 name: str | None = None, params=None) -> None:
        gym = import_gymnasium()
        if isinstance(env, str):
            env_id = env
            try:
                env = gym.make(env_id, **(make_kwargs or {}))
            except gym.error.Error as exc:
                raise OptionError(f"gymnasium.make({env_id!r}): {exc}") from None
        else:
            if make_kwargs:
                raise OptionError("GymnasiumPlant: make_kwargs need an environment id, "
                                  "not an environment object")
            if not isinstance(env, gym.Env):
                raise OptionTypeError(f"GymnasiumPlant: env must be a gymnasium.Env or an "
                                      f"environment id, got {type(env).__name__}")
            env_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
        self.env = env
        self.env_id = env_id
        self.name = name or f"gymnasium:{env_id}"
        self._gym = gym
        self._set_attributes(attributes or {})
        self._obs_space = self._check_observation_space(env.observation_space)
        self._act_space = self._check_action_space(env.action_space)
        self.action_low = np.asarray(self._act_space.low, dtype=float).copy()
        self.action_high = np.asarray(self._act_space.high, dtype=float).copy()
        F = self.action_low.size

        self.action_repeat = int(action_repeat)
        if self.action_repeat != action_repeat or self.action_repeat < 1:
            raise OptionError(f"{self.name}: action_repeat must be an integer >= 1, "
                              f"got {action_repeat!r}")
        self.dt = self._control_period(dt) * self.action_repeat
        if episode_steps is None:
            limit = env.spec.max_episode_steps if env.spec is not None else None
            if limit is None:
                raise OptionError(f"{self.name}: the environment has no time limit; give "
                                  f"episode_steps")
            episode_steps = max(1, limit // self.action_repeat)
        if int(episode_steps) != episode_steps or episode_steps < 1:
            raise OptionError(f"{self.name}: episode_steps must be an integer >= 1, got "
                              f"{episode_steps!r}")
        self.episode_steps = int(episode_steps)
        self._to_state = observation_to_state
        self._set_state_fn = set_state
        self._reset_options = reset_options
        self.unwrap_angles = bool(unwrap_angles)

        # the state's size from one observation (seed 0)
        obs, _ = env.reset(seed=0, options=reset_options)
        D = self._raw_state(obs).size
        self.state_names = (tuple(state_names) if state_names is not None
                            else tuple(f"s{i}" for i in range(D)))
        self.action_names = (tuple(action_names) if action_names is not None
                             else tuple(f"a{i}" for i in range(F)))
        if len(self.state_names) != D or len(self.action_names) != F:
            raise OptionError(f"{self.name}: {len(self.state_names)} state names and "
                              f"{len(self.action_names)} action names for {D} state entries "
                              f"and {F} actions")
        self.angle_indices = tuple(int(i) for i in angle_indices)
        if any(not 0 <= i < D for i in self.angle_indices) or len(
                set(self.angle_indices)) != len(self.angle_indices):
            raise OptionError(f"{self.name}: angle_indices {self.angle_indices} must be "
                              f"distinct state indices below {D}")
        self.target = self._vector("target", target, D)
        w = None if reward is not None or reward_weights is None else self._vector(
            "reward_weights", reward_weights, D)
        self.reward_spec = resolve_reward(self.name, reward, w, reward_width,
                                          self.angle_indices, D)

        if (initial_mean is None) != (initial_cov is None):
            raise OptionError(f"{self.name}: give initial_mean and initial_cov together "
                              f"(or neither, to estimate them from reset draws)")
        self.initial_given = initial_mean is not None
        if self.initial_given:
            self.initial_mean = self._vector("initial_mean", initial_mean, D)
            self.initial_cov = check_covariance(f"{self.name}.initial_cov", initial_cov, dim=D)
            self.initial_draws = 0
        else:
            if int(initial_draws) != initial_draws or initial_draws < 2:
                raise OptionError(f"{self.name}: initial_draws must be an integer >= 2, "
                                  f"got {initial_draws!r}")
            self.initial_draws = int(initial_draws)
            self.initial_mean, self.initial_cov = self._estimate_initial(self.initial_draws)
        if params is None:
            params = GymnasiumParams(env_id=env_id, make_kwargs=dict(make_kwargs or {}),
                                     attributes=dict(attributes or {}),
                                     action_repeat=self.action_repeat)
        self.params = params
        self._ended: str | None = None
        self._log: dict = {"env_rewards": [], "end": None}

    # ---------------------------------------------------------------- checks
    def _check_observation_space(self, space):
        Box = self._gym.spaces.Box
        if not isinstance(space, Box):
            raise SpaceError(f"{self.name}: observation space {space} is not a continuous "
                             f"Box (Discrete, Dict and other spaces are not supported)")
        if len(space.shape) != 1 or space.dtype == np.uint8:
            raise SpaceError(f"{self.name}: observation space {space} is an image or "
                             f"array, not a 1-D vector; give the plant a low-dimensional "
                             f"state (e.g. the environment's state observations)")
        return space

    def _check_action_space(self, space):
        Box = self._gym.spaces.Box
        if not isinstance(space, Box):
            raise SpaceError(f"{self.name}: action space {space} is not a continuous Box "
                             f"(Discrete and other spaces are not supported)")
        if len(space.shape) != 1:
            raise SpaceError(f"{self.name}: action space {space} is not a 1-D vector")
        if not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
            raise SpaceError(f"{self.name}: action space {space} has unbounded entries; "
                             f"the policy needs finite bounds (wrap the environment, e.g. "
                             f"gymnasium.wrappers.ClipAction on a bounded copy)")
        return space

    def _set_attributes(self, attributes: dict) -> None:
        base = self.env.unwrapped
        for key, value in attributes.items():
            if not hasattr(base, key):
                raise OptionError(f"{self.name}: the environment has no attribute {key!r} "
                                  f"to set")
            setattr(base, key, value)

    def _control_period(self, dt: float | None) -> float:
        env_dt = getattr(self.env.unwrapped, "dt", None)
        if env_dt is not None and not (np.isfinite(env_dt) and env_dt > 0):
            env_dt = None
        if dt is None:
            if env_dt is None:
                raise OptionError(f"{self.name}: the environment does not state its time "
                                  f"step (no env.unwrapped.dt); give dt")
            return float(env_dt)
        if not (np.isfinite(dt) and dt > 0):
            raise OptionError(f"{self.name}: dt must be > 0, got {dt!r}")
        if env_dt is not None and not np.isclose(dt, env_dt, rtol=1e-12, atol=0):
            raise OptionError(f"{self.name}: dt = {dt} but the environment steps "
                              f"{env_dt} s (env.unwrapped.dt); leave dt out")
        return float(dt)

    def _vector(self, name: str, value, size: int) -> np.ndarray:
        v = np.asarray(value, dtype=float).reshape(-1)
        if v.size != size:
            raise OptionError(f"{self.name}: {name} must have {size} entries, got {v.size}")
        check_finite(f"{self.name}.{name}", v)
        return v

    def _raw_state(self, obs) -> np.ndarray:
        """The checked observation mapped to a state (angles not unwrapped yet)."""
        space = self._obs_space
        o = np.asarray(obs)
        if o.shape != space.shape:
            raise SpaceError(f"{self.name}: observation of shape {o.shape} does not fit "
                             f"the observation space {space}")
        o = o.astype(float)
        if not np.all(np.isfinite(o)):
            raise NonFiniteStateError(f"{self.name}: non-finite observation {o} in the "
                                      f"observation space {space}")
        x = o if self._to_state is None else np.asarray(self._to_state(o), dtype=float)
        x = x.reshape(-1)
        if not np.all(np.isfinite(x)):
            raise NonFiniteStateError(f"{self.name}: observation_to_state gave the "
                                      f"non-finite state {x} from observation {o}")
        if hasattr(self, "state_names") and x.size != len(self.state_names):
            raise SpaceError(f"{self.name}: observation_to_state gave {x.size} entries, "
                             f"the plant's state has {len(self.state_names)} "
                             f"(observation space {space})")
        return x

    def _observed_state(self, obs, reference: np.ndarray | None) -> np.ndarray:
        """The state of an observation, angles unwrapped to within pi of ``reference``."""
        x = self._raw_state(obs)
        if self.unwrap_angles and reference is not None:
            for i in self.angle_indices:
                x[i] = reference[i] + _wrap(x[i] - reference[i])
        return x

    def _estimate_initial(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of ``n`` reset draws (seeds 0 .. n-1); warns when a state
        dimension is far from Gaussian."""
        from scipy import stats

        X = np.array([self._raw_state(self.env.reset(seed=s, options=self._reset_options)[0])
                      for s in range(n)])
        spread = {}
        for i in self.angle_indices:   # centre each angle on its circular mean
            s, c = np.sin(X[:, i]).mean(), np.cos(X[:, i]).mean()
            centre = np.arctan2(s, c)
            X[:, i] = centre + _wrap(X[:, i] - centre)
            spread[i] = float(np.hypot(s, c))   # mean resultant length, 1: no spread
        mean = X.mean(axis=0)
        cov = np.cov(X, rowvar=False).reshape(X.shape[1], X.shape[1])
        cov = (cov + cov.T) / 2
        bad = []
        for i in range(X.shape[1]):
            if np.ptp(X[:, i]) <= 1e-12 * max(1.0, np.abs(X[:, i]).max()):
                continue   # a constant start
            p = stats.shapiro(X[:, i]).pvalue
            if p < NORMALITY_P:
                kurt = stats.kurtosis(X[:, i])
                shape = " (flat, like a uniform)" if kurt < -0.8 else ""
                if spread.get(i, 1.0) < 0.3:
                    shape += (f", spread round the whole circle (mean resultant length "
                              f"{spread[i]:.2f})")
                bad.append(f"{self.state_names[i]}: Shapiro-Wilk p = {p:.1e}, "
                           f"excess kurtosis {kurt:.2f}{shape}")
        if bad:
            warnings.warn(f"{self.name}: the {n} reset draws of the initial state are far "
                          f"from Gaussian ({'; '.join(bad)}); the learner plans from "
                          f"N(mean, cov) of these draws. Give initial_mean and initial_cov "
                          f"(with set_state, to start episodes from them) if that is not "
                          f"what you want", InitialStateWarning, stacklevel=3)
        return mean, cov

    # ------------------------------------------------------------ simulation
    def _seed(self, rng: np.random.Generator) -> int:
        return int(rng.integers(0, 2**31 - 1))

    def reset(self, rng: np.random.Generator, x0: np.ndarray | None = None) -> np.ndarray:
        """Start an episode: ``env.reset(seed=s)`` with ``s`` from ``rng``; then, with
        ``set_state``, the environment is put into ``x0`` or into a draw of the initial
        distribution the user gave."""
        if not isinstance(rng, np.random.Generator):
            raise TypeError("reset needs a numpy.random.Generator (no global random state)")
        if x0 is not None:
            x0 = self.check_state(x0)
            if self._set_state_fn is None:
                raise PlantInputError(f"{self.name}: cannot start from a given state: the "
                                      f"plant has no set_state function")
        elif self._set_state_fn is not None and self.initial_given:
            x0 = self.sample_initial_state(rng)
        obs, _ = self.env.reset(seed=self._seed(rng), options=self._reset_options)
        if x0 is not None:
            obs = self._set_state_fn(self.env, x0)
        self._failure = None
        self._ended = None
        self._log = {"env_rewards": [], "end": None}
        self._state = self._observed_state(obs, x0 if x0 is not None else self.initial_mean)
        return self.state

    def step(self, u: np.ndarray) -> np.ndarray:
        """One control step (``action_repeat`` environment steps with action ``u``).

        Raises
        ------
        EpisodeEndError
            The environment ended the episode (terminated or truncated) at the previous
            step, or during this one before its control period was complete.
        """
        if self._ended is not None and self._failure is None:
            raise EpisodeEndError(f"{self.name}: {self._ended}; no further steps")
        try:
            return super().step(u)
        except NonFiniteStateError as exc:   # a non-finite observation: refuse to go on
            self._failure = str(exc)
            raise

    def _advance(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        a = u.astype(self._act_space.dtype)
        total = 0.0
        for k in range(self.action_repeat):
            obs, r, terminated, truncated, info = self.env.step(a)
            total += float(r)
            if terminated or truncated:
                what = "terminated" if terminated else "truncated"
                step = len(self._log["env_rewards"]) + 1
                self._ended = (f"the environment {what} the episode at control step "
                               f"{step} (environment step {k + 1} of its "
                               f"{self.action_repeat})")
                self._log["end"] = self._ended
                if k + 1 < self.action_repeat:
                    self._log["env_rewards"].append(total)
                    raise EpisodeEndError(f"{self.name}: {self._ended}, before the control "
                                          f"period was complete; that step is not data")
                break
        self._log["env_rewards"].append(total)
        return self._observed_state(obs, x)

    def episode_log(self) -> dict:
        """What the environment reported in the current episode (JSON-friendly).

        ``env_rewards``: the environment's own reward of each control step (summed over
        the repeated environment steps); ``env_return``: their sum; ``end``: why the
        environment ended the episode early (None if it did not).
        """
        rewards = [float(r) for r in self._log["env_rewards"]]
        return {"env_rewards": rewards, "env_return": float(sum(rewards)),
                "end": self._log["end"]}

    def close(self) -> None:
        """Close the environment."""
        self.env.close()
