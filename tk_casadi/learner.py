"""The PILCO learning loop: interact, fit the GP dynamics, search the policy, repeat.

:class:`Learner` runs the loop on any plant (see :class:`tk_casadi.plant.Plant`). Transfer
methods plug in through ``training_set``: a callable that turns the real transitions
gathered so far into the data the dynamics GP is fitted on (Trapper Keeper adds prototypes
and keeps a fixed total of ``m`` instances; QTL supplies initial hyper-parameters). The
default uses the real transitions as they are.

Every episode is recorded in an :class:`EpisodeRecord`: real reward, the model's
predicted return, data sizes, timings, the IPOPT status, the trajectory and whether the
episode met the plant's success criterion.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from tk_casadi.constraints import StateBound
from tk_casadi.errors import (
    DataError,
    EpisodeWarning,
    NonFiniteStateError,
    OptionError,
    PhysicsError,
    SearchWarning,
)
from tk_casadi.gp import (
    GPFitOptions,
    GPModel,
    SparseGPFitOptions,
    SparseGPModel,
    fit_gp,
    fit_sparse_gp,
)
from tk_casadi.plant import Plant, PlantEvent, episode_success
from tk_casadi.policy import LinearPolicy, Policy, RBFPolicy, fit_to_demonstrations
from tk_casadi.rollout import DynamicsData, RolloutSpec, augmented_inputs, augmented_moments
from tk_casadi.search import PolicySearch, SearchOptions
from tk_casadi.validation import Fields, check_int, check_real

__all__ = [
    "EpisodeRecord",
    "Imitation",
    "Learner",
    "LearnerOptions",
    "LearningLog",
    "TrainingData",
    "initial_input_distribution",
    "run_episode",
    "transitions",
]


@dataclass(frozen=True)
class TrainingData:
    """What the dynamics GP of one episode is fitted on.

    Attributes
    ----------
    inputs : (n, d_z + F) model inputs ``[z[model_inputs], u]``
    targets : (n, D) state deltas
    init_log_hyp : optional (d_z + F + 2, D) starting hyper-parameters for the fit
    n_prototypes : how many of the ``n`` rows are synthetic (prototypes)
    row_noise : optional (n, D) extra noise variances of the rows (0 for real ones), for
        the GP fit and posterior (``fit_gp(..., row_noise=...)``): synthetic rows that
        carry their own uncertainty
    """

    inputs: np.ndarray
    targets: np.ndarray
    init_log_hyp: np.ndarray | None = None
    n_prototypes: int = 0
    row_noise: np.ndarray | None = None


#: ``training_set(real_inputs, real_targets, episode) -> TrainingData`` or a tuple of
#: them: candidates, each fitted and searched; the policy with the highest predicted
#: return runs (:meth:`Learner.run`)
TrainingSetFn = Callable[[np.ndarray, np.ndarray, int], "TrainingData | tuple[TrainingData, ...]"]


@dataclass(frozen=True)
class LearnerOptions:
    """Settings of a learning run.

    Attributes
    ----------
    episodes : int
        Controlled episodes after the initial one(s).
    initial_episodes : int
        Episodes with uniformly random actions before learning (when no initial policy
        parameters are given to :meth:`Learner.run`; with them, one episode runs that policy).
    horizon : int or None
        Planning horizon in steps (default: the plant's ``episode_steps``).
    horizon_schedule : tuple of int, or None
        Planning horizon of the 1st, 2nd, ... controlled episode; the last entry holds for
        the later ones. Overrides ``horizon`` for the search (episodes still run
        ``episode_steps``). A short horizon early on pays only for the first pass of the
        pole through the top, not for spinning it round (see ``docs/pilco_engine.md``).
    episode_steps : int or None
        Steps of each real episode (default: the plant's ``episode_steps``).
    policy : str
        ``"rbf"`` (paper eq. 8) or ``"linear"``.
    n_basis : int
        Number of RBF basis functions.
    gp : GPFitOptions
    search : SearchOptions
    warm_start_hyperparameters : bool
        Start each episode's GP fit from the previous episode's hyper-parameters (and a
        sparse fit from the previous sparse model's inducing inputs).
    max_full_points : int or None
        Largest training set fitted with the full GP (PILCO: 300); larger ones get a FITC
        sparse GP (:func:`tk_casadi.gp.fit_sparse_gp`). None: always the full GP.
    n_inducing : int
        Inducing inputs of the sparse GP, at most ``max_full_points``. 100 (PILCO: 300):
        a FITC model with 300 inducing inputs on 320 rows costs as much to search as the
        full GP and 30 times as much to fit; with 100 a return + gradient costs a third
        to a quarter (measurements in ``docs/pilco_engine.md``, issue 22).
    sparse_gp : SparseGPFitOptions
        Settings of the sparse fit; its ``gp`` field is replaced by ``gp`` above, so that
        penalties, bounds and the initial full-GP fit follow one setting.
    planning_std_scale : float
        The search plans from ``x0 ~ N(m0, planning_std_scale**2 S0)``, where the plant
        starts from ``N(m0, S0)`` (> 0; 1: the plant's own distribution, as PILCO). Above
        1 the policy is optimised over a wider set of initial states than it will meet;
        the recorded predicted returns are then those of the wider distribution.
    constraints : tuple of StateBound
        Chance constraints on the predicted states that every policy search keeps
        (:class:`tk_casadi.constraints.StateBound`; e.g.
        ``tk_casadi.constraints.bounds_from_plant(plant)`` for the limits the plant
        states). Empty (default): the search has bounds on the policy parameters only.
    constraint_risk_schedule : tuple of float, or None
        The risk of every constraint at the 1st, 2nd, ... controlled episode (each a valid
        ``StateBound.risk`` for every bound: up to 0.5 one-sided, 1 two-sided, where the
        largest makes the constraint one on the predicted mean); the last entry holds for
        the later ones. None: each bound's own ``risk``. Early models are uncertain, so a
        tight chance constraint leaves only policies that keep the predicted state's
        variance small, where the saturating reward's expected value is flat (about 1e-5
        per step for a pole hanging down): the search has nothing to climb. A looser risk
        early lets the first episodes explore (see ``docs/constraints.md``).
    """

    episodes: int = 5
    initial_episodes: int = 1
    horizon: int | None = None
    horizon_schedule: tuple[int, ...] | None = None
    episode_steps: int | None = None
    policy: str = "rbf"
    n_basis: int = 10
    gp: GPFitOptions = field(default_factory=GPFitOptions)
    search: SearchOptions = field(default_factory=SearchOptions)
    warm_start_hyperparameters: bool = True
    max_full_points: int | None = 300
    n_inducing: int = 100
    sparse_gp: SparseGPFitOptions = field(default_factory=SparseGPFitOptions)
    planning_std_scale: float = 1.0
    constraints: tuple[StateBound, ...] = ()
    constraint_risk_schedule: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        f = Fields(self)
        f.integer("episodes", minimum=0)
        f.integer("initial_episodes", minimum=1)
        f.integer("horizon", "episode_steps", minimum=1, optional=True)
        if self.horizon_schedule is not None:
            hs = self.horizon_schedule
            f.require(isinstance(hs, (tuple, list)) and len(hs) > 0,
                      f"must be a non-empty tuple of positive step counts, got {hs!r}",
                      field="horizon_schedule")
            object.__setattr__(self, "horizon_schedule", tuple(
                check_int(h, f"LearnerOptions.horizon_schedule[{i}]", minimum=1)
                for i, h in enumerate(hs)))
        f.choice("policy", ("rbf", "linear"))
        f.integer("n_basis", minimum=1)
        f.instance("gp", GPFitOptions)
        f.instance("search", SearchOptions)
        f.boolean("warm_start_hyperparameters")
        f.integer("max_full_points", minimum=1, optional=True)
        f.integer("n_inducing", minimum=1)
        f.instance("sparse_gp", SparseGPFitOptions)
        f.real("planning_std_scale", above=0.0)
        f.require(isinstance(self.constraints, (tuple, list))
                  and all(isinstance(b, StateBound) for b in self.constraints),
                  f"must be a tuple of StateBound, got {self.constraints!r}",
                  field="constraints")
        object.__setattr__(self, "constraints", tuple(self.constraints))
        if self.constraint_risk_schedule is not None:
            rs = self.constraint_risk_schedule
            f.require(isinstance(rs, (tuple, list)) and len(rs) > 0,
                      f"must be a non-empty tuple of risks, got {rs!r}",
                      field="constraint_risk_schedule")
            object.__setattr__(self, "constraint_risk_schedule", tuple(
                check_real(r, f"LearnerOptions.constraint_risk_schedule[{i}]", above=0.0,
                           maximum=1.0) for i, r in enumerate(rs)))
            for i, r in enumerate(self.constraint_risk_schedule):
                for b in self.constraints:
                    try:
                        replace(b, risk=r)
                    except OptionError as exc:
                        raise OptionError(f"LearnerOptions.constraint_risk_schedule[{i}] = "
                                          f"{r} for {b}: {exc}") from None
        f.require(self.max_full_points is None or self.n_inducing <= self.max_full_points,
                  f"= {self.n_inducing} must be <= max_full_points = {self.max_full_points} "
                  "(a sparse GP needs fewer inducing inputs than training points)",
                  field="n_inducing")

    def identity(self) -> dict:
        """The options as a dict for a result file's configuration hash.

        ``dataclasses.asdict``, except that options added after result files existed
        (:data:`LATER_OPTIONS`) are left out while at their default: a file written
        before an option existed stays valid for runs that do not use it; and, without
        constraints, the search options that act on constraints only
        (:data:`CONSTRAINT_ONLY_SEARCH_OPTIONS`).
        """
        d = dataclasses.asdict(self)
        for path, default in LATER_OPTIONS.items():
            *parents, name = path.split(".")
            node = d
            for key in parents:
                node = node[key]
            if node.get(name) == default:
                del node[name]
        if not self.constraints:
            # options that act on constraints only: a run without any is the same run
            # whatever they say (and files written before they existed stay valid)
            for name in CONSTRAINT_ONLY_SEARCH_OPTIONS:
                d["search"].pop(name, None)
        return d


#: ``LearnerOptions`` fields added after result files were first written (dotted paths
#: for fields of nested options), with the defaults under which
#: :meth:`LearnerOptions.identity` leaves them out
LATER_OPTIONS = {
    "planning_std_scale": 1.0,
    "gp.hessian": "limited-memory",
    "sparse_gp.gp.hessian": "limited-memory",
    "search.value_with_gradient": True,
    "search.precompute_policy": False,
    "search.stall_relative": 0.0,
    "search.fallback_below": 0.0,
    "search.lbfgs_init_val": 1.0,
    "search.fallback_initialization": "scalar1",
    "search.fallback_init_val": 1.0,
    "constraints": (),
    "constraint_risk_schedule": None,
}

#: ``SearchOptions`` fields that act only on a constrained search; left out of
#: :meth:`LearnerOptions.identity` when ``constraints`` is empty
CONSTRAINT_ONLY_SEARCH_OPTIONS = ("infeasible_start",)


@dataclass(frozen=True)
class EpisodeRecord:
    """One episode of interaction with the real plant.

    Attributes
    ----------
    episode : int, 0 for the first (initial) episode
    kind : str, ``"random"``, ``"given-policy"`` or ``"policy"``
    reward : float, sum of the plant's rewards ``r(x_1) + ... + r(x_T)``
    predicted_return : float, the model's expected return of the policy run (NaN if none)
    n_real : int, real transitions of this task the model of this episode was fitted on
        (rows of the training set minus ``n_prototypes``)
    n_prototypes : int, synthetic or transferred rows in that model's training set
    fit_seconds, search_seconds, interaction_seconds : float
    search_status : str, IPOPT's status ("" for episodes without a search)
    states : (T+1, D), actions : (T, F), rewards : (T,)
    search_iterations, search_evaluations : int, IPOPT iterations and objective
        evaluations of the search (0 for episodes without a search)
    search_initial_return : float, predicted return of the search's starting policy (the one
        that ran in the previous episode) on this episode's model (NaN without a search)
    search_best_start : int, ``SearchResult.best_start`` (0 warm start, then random starts)
    search_start_returns : list of float, the predicted return each solve ended with
    horizon : int, planning horizon of the search (0 without a search); ``predicted_return``
        and the predicted trajectory cover that many steps
    search_cpu_seconds : float, CPU seconds of the search's longest serial chain of solves
        (``SearchResult.cpu_time``; less sensitive to other load than ``search_seconds``)
    predicted_means, predicted_variances : (H, D) or None, the model's predicted state
        means and variances at ``t = 1..H`` for the policy run (None without a search)
    search_trace : list of arrays, the predicted return at every IPOPT iterate of each
        solve of the search (empty without a search)
    success : bool or None, whether the episode met the plant's success criterion
        (:func:`tk_casadi.plant.episode_success` on the real trajectory; False if the plant
        failed during it; None if the plant states no criterion)
    plant_log : dict, what :func:`run_episode` logged beside the rewards: ``end``, why the
        episode ended early (None if it did not), and whatever the plant's optional
        ``episode_log()`` reported (a Gymnasium plant: the environment's own rewards
        ``env_rewards`` per step and their sum ``env_return``)
    events : tuple of PlantEvent, what the plant recorded during the episode (``plant.events``
        after it: e.g. each step in which the cart reached its rail); empty for a plant that
        records none
    search_feasible : bool, ``SearchResult.feasible``: whether the policy run keeps the
        search's chance constraints on this episode's model (True without constraints)
    search_constraint_violation : float, ``SearchResult.constraint_violation`` (NaN without
        constraints)
    candidate : int, which of the training sets the hook offered the policy run was
        searched on (0 when it offered one)
    candidate_returns : tuple of float, the predicted return each candidate's search ended
        with (empty when the hook offered one). With several, ``fit_seconds``,
        ``search_seconds`` and ``search_cpu_seconds`` are those of all candidates, the
        other search fields the chosen one's.
    """

    episode: int
    kind: str
    reward: float
    predicted_return: float
    n_real: int
    n_prototypes: int
    fit_seconds: float
    search_seconds: float
    interaction_seconds: float
    search_status: str
    states: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    search_iterations: int = 0
    search_evaluations: int = 0
    search_cpu_seconds: float = 0.0
    search_initial_return: float = float("nan")
    search_best_start: int = 0
    search_start_returns: list[float] = field(default_factory=list)
    horizon: int = 0
    predicted_means: np.ndarray | None = None
    predicted_variances: np.ndarray | None = None
    search_trace: list[np.ndarray] = field(default_factory=list)
    success: bool | None = None
    plant_log: dict = field(default_factory=dict)
    events: tuple[PlantEvent, ...] = ()
    search_feasible: bool = True
    search_constraint_violation: float = float("nan")
    candidate: int = 0
    candidate_returns: tuple[float, ...] = ()

    @property
    def plant_failed(self) -> bool:
        """Whether the plant failed during the episode (:func:`run_episode`): it then
        has fewer actions than rewards, which keep one entry per planned step."""
        return len(self.actions) < len(self.rewards)


@dataclass(frozen=True)
class Imitation:
    """Result of :meth:`Learner.imitate`: a first policy cloned from an expert.

    Attributes
    ----------
    theta : (n_params,) the cloned policy's parameters (pass as ``Learner.run(theta0=...)``)
    rounds : per fitting round: ``states`` (demonstrated states so far), ``error`` (mean
        squared normalised action error), ``status`` (IPOPT), ``seconds`` and
        ``clone_rewards`` (rewards of the clone's ``clone_flights`` flights after the fit)
    expert_rewards : rewards of the expert's demonstration flights (with action noise)
    flights : episodes flown on the plant in all (expert and clone); none of them is
        training data of the learner's dynamics model
    seconds : wall time
    """

    theta: np.ndarray
    rounds: list[dict]
    expert_rewards: list[float]
    flights: int
    seconds: float

    def to_dict(self) -> dict:
        return {"rounds": self.rounds, "expert_rewards": self.expert_rewards,
                "flights": self.flights, "seconds": self.seconds}


@dataclass
class LearningLog:
    """All episodes of a run, the final policy and the final dynamics model.

    ``options`` and ``plant_params`` are the settings and the plant's parameter dataclass
    the run used (a source artefact records them).
    """

    plant_name: str
    records: list[EpisodeRecord]
    policy: Policy
    theta: np.ndarray
    model: GPModel | SparseGPModel | None
    spec: RolloutSpec
    options: LearnerOptions | None = None
    plant_params: object = None

    @property
    def rewards(self) -> np.ndarray:
        """(episodes + 1,) real reward per episode."""
        return np.array([r.reward for r in self.records])

    @property
    def success(self) -> list[bool | None]:
        """Per episode, whether it met the plant's success criterion (None: no criterion)."""
        return [r.success for r in self.records]

    def inputs_targets(self) -> tuple[np.ndarray, np.ndarray]:
        """All real transitions as model inputs and state deltas."""
        parts = [transitions(self.spec, r.states, r.actions) for r in self.records]
        return np.vstack([p[0] for p in parts]), np.vstack([p[1] for p in parts])

    def summary(self) -> list[dict]:
        """A JSON-friendly row per episode (no trajectories)."""
        keys = ("episode", "kind", "reward", "predicted_return", "search_initial_return",
                "n_real", "n_prototypes", "fit_seconds", "search_seconds",
                "interaction_seconds", "search_status", "search_iterations",
                "search_evaluations", "search_cpu_seconds", "success", "plant_log",
                "candidate", "candidate_returns")
        return [{k: getattr(r, k) for k in keys} for r in self.records]


def transitions(spec: RolloutSpec, states: np.ndarray, actions: np.ndarray):
    """Model inputs ``[z(x_t)[model_inputs], u_t]`` and targets ``x_{t+1} - x_t``.

    Parameters
    ----------
    states : (T+1, D), actions : (T, F)

    Returns
    -------
    inputs (T, d_z + F), targets (T, D)
    """
    X = np.asarray(states, float)
    U = np.asarray(actions, float).reshape(len(X) - 1, -1)
    return np.hstack([augmented_inputs(spec, X[:-1]), U]), X[1:] - X[:-1]


def run_episode(plant: Plant, rng: np.random.Generator, steps: int,
                controller: Callable[[np.ndarray], np.ndarray], log: dict | None = None):
    """Run one episode from a fresh initial state.

    An episode in which the plant fails (its state becomes NaN or infinite,
    :class:`~tk_casadi.errors.NonFiniteStateError`, or its simulator stops,
    :class:`~tk_casadi.errors.PhysicsError`: e.g. an aircraft tumbling out of its flight
    envelope, or a Gymnasium environment that ends the episode,
    :class:`~tk_casadi.errors.EpisodeEndError`) ends at the failing step, with an
    :class:`~tk_casadi.errors.EpisodeWarning`: the states and actions before it are
    returned (the failed step is not data), and the rewards of the failed and the
    remaining steps are 0, so that the reward array keeps ``steps`` entries and a crash
    scores as a crash.

    ``log``, if given, is filled with ``end`` (the failure's message, None if the episode
    ran to its end) and with what the plant's optional ``episode_log()`` method returns
    (a JSON-friendly dict, e.g. a Gymnasium environment's own rewards).

    Returns
    -------
    states (T+1, D), actions (T, F), rewards (steps,), with T = steps unless the plant
    failed at step T + 1
    """
    x = plant.reset(rng)
    X, U, R = [x], [], []
    end = None
    for t in range(steps):
        u = plant.clip_action(controller(x))
        try:
            x = plant.step(u)
        except (NonFiniteStateError, PhysicsError) as exc:
            end = f"step {t + 1} of {steps}: {exc}"
            warnings.warn(f"{plant.name}: episode ended at step {t + 1} of {steps}: {exc}. "
                          f"The {steps - t} rewards from there on count as 0; the "
                          f"{t} steps before it are kept as data", EpisodeWarning,
                          stacklevel=2)
            R.extend([0.0] * (steps - t))
            break
        X.append(x)
        U.append(u)
        R.append(plant.reward(x))
    if log is not None:
        extra = getattr(plant, "episode_log", None)
        log.update(extra() if callable(extra) else {})
        log["end"] = end
    U = np.array(U, dtype=float).reshape(len(X) - 1, plant.action_dim)
    return np.array(X), U, np.array(R, dtype=float)


def initial_input_distribution(spec: RolloutSpec, m0: np.ndarray, s0: np.ndarray):
    """Mean and covariance of the policy input ``z[model_inputs]`` at ``x0 ~ N(m0, s0)``."""
    ma, sa = augmented_moments(spec, m0, s0)
    mi = list(spec.model_inputs)
    return ma[mi], sa[np.ix_(mi, mi)]


def _events(plant: Plant) -> tuple[PlantEvent, ...]:
    """The events the plant recorded in the episode just run (none if it records none)."""
    return tuple(getattr(plant, "events", ()) or ())


def _real_only(inputs: np.ndarray, targets: np.ndarray, episode: int) -> TrainingData:
    return TrainingData(inputs=inputs, targets=targets)


class Learner:
    """PILCO on a plant: the engine under Trapper Keeper, QTL and the baselines.

    Parameters
    ----------
    plant : tk_casadi.plant.Plant (e.g. ``models.load("cartpole")``)
    options : LearnerOptions
    training_set : optional hook ``(real_inputs, real_targets, episode) -> TrainingData``,
        or a tuple of candidate ``TrainingData``: each is fitted and searched from the same
        warm start, and the policy whose search ends with the highest predicted return
        runs (a feasible one first, under constraints; ties: the earlier candidate); the
        record says which
    on_episode : optional callback receiving each :class:`EpisodeRecord` (progress display)
    """

    def __init__(self, plant: Plant, options: LearnerOptions | None = None,
                 training_set: TrainingSetFn | None = None,
                 on_episode: Callable[[EpisodeRecord], None] | None = None) -> None:
        self.plant = plant
        self.options = options or LearnerOptions()
        o = self.options
        self.spec = RolloutSpec.from_plant(plant, horizon=o.horizon)
        self.steps = o.episode_steps or plant.episode_steps
        d = len(self.spec.model_inputs)
        if o.policy == "rbf":
            self.policy: Policy = RBFPolicy.for_bounds(d, plant.action_low, plant.action_high,
                                                       n_basis=o.n_basis)
        else:
            self.policy = LinearPolicy.for_bounds(d, plant.action_low, plant.action_high)
        self.training_set = training_set or _real_only
        self.on_episode = on_episode

    def initial_theta(self, rng: np.random.Generator) -> np.ndarray:
        """Random initial policy parameters around the initial-state distribution."""
        mz, sz = initial_input_distribution(self.spec, self.plant.initial_mean,
                                            self.plant.initial_cov)
        return self.policy.initial_params(rng, mz, sz)

    def imitate(self, expert: Callable[[np.ndarray], np.ndarray], rng: np.random.Generator,
                noise: tuple[float, ...] = (0.0, 0.05, 0.1, 0.2), rounds: int = 2,
                clone_flights: int = 3, max_iter: int = 150, starts: int = 4,
                start: Callable[[np.ndarray], None] | None = None) -> Imitation:
        """Clone an expert controller into this learner's policy (DAgger).

        The expert flies one episode per entry of ``noise`` with Gaussian action noise of
        that fraction of the half action range (so the data cover states off its own
        path); the policy is fitted to the expert's actions at those states
        (:func:`~tk_casadi.policy.fit_to_demonstrations`). Each further round flies the
        clone ``clone_flights`` times, labels the states it visits with the expert's
        actions (DAgger: Ross, Gordon and Bagnell 2011) and refits from the last
        parameters. ``rounds`` fits in all.

        This is the jump start of paper section 4 when no source policy exists (an
        aircraft that learns from scratch crashes first). The flights are not added to the
        learner's data: :meth:`run` with ``theta0=result.theta`` starts from the clone
        and learns its model from its own episodes only.

        Parameters
        ----------
        expert : ``x -> u`` on the plant's state (e.g. ``Autopilot(plant).action``)
        rng : numpy Generator (initial states, action noise, the fit's start)
        noise, rounds, clone_flights, max_iter : see above
        starts : starts of the first fit (:func:`~tk_casadi.policy.fit_to_demonstrations`);
            later rounds start from the previous fit
        start : optional ``x0 -> None`` called at the start of every flight (e.g.
            ``Autopilot.start``, which records the take-off spot)
        """
        if not isinstance(rng, np.random.Generator):
            raise TypeError("imitate needs a numpy.random.Generator")
        check_int(rounds, "imitate.rounds", minimum=1)
        check_int(clone_flights, "imitate.clone_flights", minimum=1)
        noise = tuple(float(v) for v in noise)
        if not noise or any(not np.isfinite(v) or v < 0 for v in noise):
            raise DataError(f"imitate.noise must be non-negative fractions, got {noise}")
        plant, t_start = self.plant, time.perf_counter()
        half = (np.asarray(plant.action_high) - np.asarray(plant.action_low)) / 2

        def fly(controller, sigma):
            """One :func:`run_episode`: visited states, the expert's action at each
            (labelled in flight, so an expert with internal state sees its own flight)
            and the episode's reward."""
            labels: list[np.ndarray] = []

            def act(x):
                if start is not None and not labels:
                    start(x)
                label = plant.clip_action(expert(x))
                labels.append(label)
                u = label if controller is None else controller(x)
                if sigma > 0:
                    u = u + sigma * half * rng.standard_normal(half.size)
                return u

            X, _, R = run_episode(plant, rng, self.steps, act)
            # a flight that failed mid-episode labelled one state more than it kept
            return X[:-1], np.array(labels[:len(X) - 1]), float(R.sum())

        flown = [fly(None, sigma) for sigma in noise]
        states = np.concatenate([f[0] for f in flown])
        labels = np.concatenate([f[1] for f in flown])
        expert_rewards = [f[2] for f in flown]
        flights, theta, history = len(noise), None, []
        for _ in range(rounds):
            t0 = time.perf_counter()
            if history:   # DAgger: the clone's own states, labelled by the expert
                visited = [fly(self.controller(theta), 0.0) for _ in range(clone_flights)]
                flights += clone_flights
                history[-1]["clone_rewards"] = [v[2] for v in visited]
                states = np.concatenate([states] + [v[0] for v in visited])
                labels = np.concatenate([labels] + [v[1] for v in visited])
            fit = fit_to_demonstrations(self.policy, augmented_inputs(self.spec, states),
                                        labels, theta0=theta, rng=rng, max_iter=max_iter,
                                        starts=starts)
            theta = fit.theta
            history.append({"states": int(states.shape[0]), "error": fit.error,
                            "status": fit.status, "seconds": time.perf_counter() - t0})
        clone = [fly(self.controller(theta), 0.0)[2] for _ in range(clone_flights)]
        flights += clone_flights
        history[-1]["clone_rewards"] = clone
        return Imitation(theta=theta, rounds=history, expert_rewards=expert_rewards,
                         flights=flights, seconds=time.perf_counter() - t_start)

    def controller(self, theta) -> Callable[[np.ndarray], np.ndarray]:
        """The state feedback ``x -> u`` of this learner's policy with parameters
        ``theta`` (what :func:`run_episode` runs; e.g. to evaluate a learned policy from
        other initial states)."""
        def act(x):
            return self.policy.action(theta, augmented_inputs(self.spec, x)[0])
        return act

    def _fit(self, data: TrainingData, init, previous) -> GPModel | SparseGPModel:
        """The full GP up to ``max_full_points`` training points, the sparse GP above."""
        o = self.options
        if o.max_full_points is None or len(data.inputs) <= o.max_full_points:
            return fit_gp(data.inputs, data.targets, o.gp, init_log_hyp=init,
                          row_noise=data.row_noise)
        inducing = o.n_inducing
        if (o.warm_start_hyperparameters and isinstance(previous, SparseGPModel)
                and previous.n_inducing == o.n_inducing):
            inducing = np.array(previous.inducing)
        return fit_sparse_gp(data.inputs, data.targets, inducing,
                             dataclasses.replace(o.sparse_gp, gp=o.gp), init_log_hyp=init,
                             row_noise=data.row_noise)

    def _record(self, records, **kw) -> None:
        kw["success"] = episode_success(self.plant, kw["states"], self.steps)
        rec = EpisodeRecord(**kw)
        records.append(rec)
        if self.on_episode is not None:
            self.on_episode(rec)

    def run(self, rng: np.random.Generator, theta0: np.ndarray | None = None, *,
            initial_state_rng: np.random.Generator | None = None) -> LearningLog:
        """Run the whole loop.

        Parameters
        ----------
        rng : numpy Generator (random actions, policy initialisation, the searches' random
            starts; and the initial states unless ``initial_state_rng`` is given)
        theta0 : optional initial policy parameters (e.g. the source task's policy):
            the first episode runs it instead of random actions, and the search starts there.
        initial_state_rng : optional numpy Generator of the episodes' initial states
            alone (one draw of the plant's initial distribution per episode). With one of
            its own, the k-th episode starts from the k-th draw whatever else the run
            draws, so two runs given the same one (PILCO with a random first episode, a
            transfer row with the source policy) start every episode from the same state.
            None: the states come from ``rng``, as before this option existed.
        """
        if not isinstance(rng, np.random.Generator):
            raise TypeError("run needs a numpy.random.Generator")
        if initial_state_rng is None:
            initial_state_rng = rng
        elif not isinstance(initial_state_rng, np.random.Generator):
            raise TypeError("run's initial_state_rng must be a numpy.random.Generator, got "
                            f"{type(initial_state_rng).__name__}")
        starts = initial_state_rng
        o, plant = self.options, self.plant
        records: list[EpisodeRecord] = []
        if theta0 is None:
            theta = self.initial_theta(rng)
            low, high = plant.action_low, plant.action_high
            for _ in range(o.initial_episodes):
                t0, plant_log = time.perf_counter(), {}
                X, U, R = run_episode(plant, starts, self.steps,
                                      lambda x: rng.uniform(low, high), log=plant_log)
                self._record(records, episode=len(records), kind="random",
                             reward=float(R.sum()), predicted_return=float("nan"), n_real=0,
                             n_prototypes=0, fit_seconds=0.0, search_seconds=0.0,
                             interaction_seconds=time.perf_counter() - t0, search_status="",
                             states=X, actions=U, rewards=R, plant_log=plant_log,
                             events=_events(plant))
        else:
            theta = np.asarray(theta0, float).reshape(-1)
            if theta.size != self.policy.n_params:
                raise DataError(f"theta0 must have {self.policy.n_params} entries")
            t0, plant_log = time.perf_counter(), {}
            X, U, R = run_episode(plant, starts, self.steps, self.controller(theta),
                                  log=plant_log)
            self._record(records, episode=0, kind="given-policy", reward=float(R.sum()),
                         predicted_return=float("nan"), n_real=0, n_prototypes=0,
                         fit_seconds=0.0, search_seconds=0.0,
                         interaction_seconds=time.perf_counter() - t0, search_status="",
                         states=X, actions=U, rewards=R, plant_log=plant_log,
                         events=_events(plant))

        model = None
        log_hyp = None
        m0 = plant.initial_mean
        s0 = np.asarray(plant.initial_cov, dtype=float) * o.planning_std_scale**2
        for k in range(o.episodes):
            spec = self.spec
            if o.horizon_schedule is not None:
                spec = replace(self.spec, horizon=o.horizon_schedule[
                    min(k, len(o.horizon_schedule) - 1)])
            parts = [transitions(self.spec, r.states, r.actions) for r in records]
            Xr = np.vstack([p[0] for p in parts])
            Yr = np.vstack([p[1] for p in parts])
            offered = self.training_set(Xr, Yr, len(records))
            several = isinstance(offered, (tuple, list))
            candidates = tuple(offered) if several else (offered,)
            if not candidates:
                raise ValueError("training_set returned no training set")
            for data in candidates:
                if not isinstance(data, TrainingData):
                    raise TypeError("training_set must return a TrainingData or a tuple of "
                                    f"them, got {type(data).__name__}")
                if not 0 <= data.n_prototypes <= len(data.inputs):
                    raise ValueError(f"training_set returned n_prototypes = "
                                     f"{data.n_prototypes} for {len(data.inputs)} rows")
            constraints = o.constraints
            if o.constraint_risk_schedule is not None:
                risk = o.constraint_risk_schedule[min(k, len(o.constraint_risk_schedule) - 1)]
                constraints = tuple(replace(b, risk=risk) for b in constraints)
            t_fit = t_search = cpu_search = 0.0
            best = None
            returns = []
            for i, data in enumerate(candidates):
                init = data.init_log_hyp
                if init is None and o.warm_start_hyperparameters:
                    init = log_hyp
                t0 = time.perf_counter()
                fitted = self._fit(data, init, model)
                t_fit += time.perf_counter() - t0
                t0 = time.perf_counter()
                cand_search = PolicySearch(DynamicsData.from_model(fitted), self.policy,
                                           spec, o.search, constraints=constraints)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", SearchWarning)  # status recorded below
                    cand_res = cand_search.solve(theta, m0, s0, rng)
                t_search += time.perf_counter() - t0
                cpu_search += cand_res.cpu_time
                returns.append(float(cand_res.expected_return))
                # a feasible result beats an infeasible one (constraints), then the return
                score = (bool(cand_res.feasible),
                         returns[-1] if np.isfinite(returns[-1]) else -np.inf)
                if best is None or score > best[0]:
                    best = (score, i, data, fitted, cand_res, cand_search)
            _, chosen, data, model, res, search = best
            n_rows = len(data.inputs)
            log_hyp = model.log_hyp
            theta = res.theta
            _, means, variances = search.return_function(theta, m0, s0)
            t0, plant_log = time.perf_counter(), {}
            X, U, R = run_episode(plant, starts, self.steps, self.controller(theta),
                                  log=plant_log)
            self._record(records, episode=len(records), kind="policy", reward=float(R.sum()),
                         predicted_return=res.expected_return,
                         n_real=n_rows - data.n_prototypes,
                         n_prototypes=data.n_prototypes, fit_seconds=t_fit,
                         search_seconds=t_search, interaction_seconds=time.perf_counter() - t0,
                         search_status=res.status, states=X, actions=U, rewards=R,
                         search_iterations=res.iterations, search_evaluations=res.evaluations,
                         search_cpu_seconds=cpu_search, horizon=spec.horizon,
                         search_best_start=res.best_start,
                         search_initial_return=res.initial_return,
                         search_start_returns=res.start_returns,
                         predicted_means=np.array(means).T,
                         predicted_variances=np.array(variances).T, search_trace=res.trace,
                         plant_log=plant_log, events=_events(plant),
                         search_feasible=res.feasible,
                         search_constraint_violation=res.constraint_violation,
                         candidate=chosen, candidate_returns=tuple(returns) if several else ())
        return LearningLog(plant_name=plant.name, records=records, policy=self.policy,
                           theta=theta, model=model, spec=self.spec, options=o,
                           plant_params=getattr(plant, "params", None))
