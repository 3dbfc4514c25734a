"""Run a source task, and run any registered algorithm on a target task.

The plant is always an argument (a :class:`models.base.Plant`-like object); this module
never chooses one by name.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from tk_casadi.errors import DataError
from tk_casadi.gp import GPFitOptions
from tk_casadi.learner import EpisodeRecord, Learner, LearnerOptions, LearningLog
from tk_casadi.plant import params_identity, success_criterion
from tk_casadi.results import versions
from tk_casadi.rollout import RolloutSpec
from tk_casadi.search import SearchOptions
from tk_casadi.transfer.algorithms import as_sources, get_algorithm
from tk_casadi.transfer.artifact import SourceArtifact
from tk_casadi.transfer.metrics import RPT, learned_episode, rpt, task_scale

__all__ = ["INITIAL_STATE_STREAM", "TransferRun", "check_compatible", "check_same_layout",
           "run_source", "run_transfer", "source_options", "target_options"]

#: a wall-clock budget no search reaches: runs stop on iteration counts only, so that a
#: run is reproducible from its seed (a wall-time stop depends on the machine's load)
NO_WALL_LIMIT = 1e9
#: a target run's initial states come from ``np.random.default_rng([seed,
#: INITIAL_STATE_STREAM])``, a generator of their own, common to every algorithm: the
#: rows of one seed start every target episode from the same state, so a paired
#: difference between two rows compares them on the same starts ([seed, 1] is the
#: filters' generator, [seed, 2] the source's imitation)
INITIAL_STATE_STREAM = 3


def source_options(episodes: int = 6, random_episodes: int = 1, n_basis: int = 50,
                   max_iter: int = 100, horizon: int | None = None,
                   episode_steps: int | None = None, policy: str = "rbf",
                   n_inducing: int | None = None) -> LearnerOptions:
    """Learner settings of a reproducible source run (iteration budgets only).

    ``policy`` is ``"rbf"`` or ``"linear"``; ``n_inducing`` the sparse GP's inducing
    inputs above 300 training rows (None: :class:`LearnerOptions`' default).
    """
    extra = {} if n_inducing is None else {"n_inducing": n_inducing}
    return LearnerOptions(episodes=episodes, initial_episodes=random_episodes,
                          n_basis=n_basis, horizon=horizon, episode_steps=episode_steps,
                          policy=policy, gp=GPFitOptions(),
                          search=SearchOptions(max_iter=max_iter, max_wall_time=NO_WALL_LIMIT),
                          **extra)


def run_source(plant, options: LearnerOptions, seed: int,
               on_episode: Callable[[EpisodeRecord], None] | None = None,
               expert: Callable[[np.ndarray], np.ndarray] | None = None,
               expert_start: Callable[[np.ndarray], None] | None = None) -> LearningLog:
    """PILCO on the source plant, seeded (a source artefact's run).

    From scratch (a random episode first), or, with ``expert``, from a clone of it
    (:meth:`Learner.imitate` with its defaults and the generator ``[seed, 2]``): the
    jump start the paper gives its aircraft, whose first episode flies the clone.
    """
    learner = Learner(plant, options, on_episode=on_episode)
    theta0 = None
    if expert is not None:
        theta0 = learner.imitate(expert, np.random.default_rng([seed, 2]),
                                 start=expert_start).theta
    return learner.run(np.random.default_rng(seed), theta0=theta0)


def check_compatible(plant, source: SourceArtifact, horizon: int | None = None) -> None:
    """DataError unless the target plant has the source's state, action and input layout."""
    spec = RolloutSpec.from_plant(plant, horizon=horizon)
    problems = []
    if plant.state_dim != source.state_dim:
        problems.append(f"state dimension {plant.state_dim} vs {source.state_dim}")
    if plant.action_dim != source.action_dim:
        problems.append(f"action dimension {plant.action_dim} vs {source.action_dim}")
    if tuple(plant.angle_indices) != tuple(source.angle_indices):
        problems.append(f"angle indices {tuple(plant.angle_indices)} vs "
                        f"{tuple(source.angle_indices)}")
    if tuple(spec.model_inputs) != tuple(source.model_inputs):
        problems.append(f"model inputs {spec.model_inputs} vs {source.model_inputs}")
    centre = (np.asarray(plant.action_high) + np.asarray(plant.action_low)) / 2
    half = (np.asarray(plant.action_high) - np.asarray(plant.action_low)) / 2
    if not (np.allclose(half, source.u_max) and np.allclose(centre, source.u_offset)):
        problems.append("action bounds differ from the source policy's")
    if problems:
        raise DataError(f"target plant {plant.name!r} does not fit the source artefact of "
                         f"{source.plant_name!r}: " + "; ".join(problems))


def _layout(source: SourceArtifact) -> dict:
    return {"state dimension": source.state_dim, "action dimension": source.action_dim,
            "angle indices": tuple(source.angle_indices),
            "model inputs": tuple(source.model_inputs),
            "input columns": source.input_dim, "output columns": source.output_dim,
            "action bounds": (tuple(np.round(np.asarray(source.u_max, float), 12)),
                              tuple(np.round(np.asarray(source.u_offset, float), 12))),
            "policy": (source.policy_class, source.n_basis, int(source.theta.size))}


def check_same_layout(sources, names=None) -> None:
    """DataError, in one line naming the two artefacts, unless every source has the
    first's state, action and input layout, action bounds and policy class (what several
    sources in one run must share). ``names``: how to call each source (its directory);
    default ``source 0``, ``source 1``, ..."""
    sources = as_sources(sources)
    names = list(names) if names is not None else [f"source {i}" for i in range(len(sources))]
    if len(names) != len(sources):
        raise DataError(f"{len(names)} names for {len(sources)} sources")
    first = _layout(sources[0])
    for name, src in zip(names[1:], sources[1:], strict=True):
        other = _layout(src)
        diff = [f"{key} {first[key]} vs {other[key]}" for key in first
                if first[key] != other[key]]
        if diff:
            raise DataError(f"source artefacts {names[0]} and {name} do not have the same "
                            f"layout: " + "; ".join(diff))


def target_options(source: SourceArtifact, episodes: int,
                   max_iter: int | None = None) -> LearnerOptions:
    """The source run's learner settings with ``episodes`` controlled target episodes.

    Policy class, basis size, horizon, GP and search settings are the source's, so every
    algorithm on the target gets the same budgets; ``max_iter`` overrides the IPOPT
    iterations per policy search (the wall-clock budget stays unlimited).
    """
    opts = source.options()
    search = opts.search
    if max_iter is not None:
        search = dataclasses.replace(search, max_iter=max_iter)
    search = dataclasses.replace(search, max_wall_time=max(search.max_wall_time, NO_WALL_LIMIT))
    policy = "rbf" if source.policy_class == "RBFPolicy" else "linear"
    return dataclasses.replace(opts, episodes=episodes, policy=policy,
                               n_basis=source.n_basis or opts.n_basis, search=search)


@dataclass
class TransferRun:
    """One algorithm on one target task and seed.

    Attributes
    ----------
    algorithm : str, seed : int
    rewards : list of float, reward of every target episode (first target episode first)
    rpt : RPT of ``rewards`` on the target task's reward scale (``scale``)
    episodes : per-episode summaries (kind, reward, predicted return, n_real, n_prototypes,
        timings, IPOPT status, ``success``: whether the episode met the target plant's
        success criterion)
    config : the settings of the run (plant, parameters, learner options, source, versions)
    wall_seconds : float
    theta : final policy parameters
    prototypes : per episode of a Trapper Keeper row, prototypes made and seconds taken
    log : the run's LearningLog (final GP model, policy, trajectories) when the run was
        made in this process; not part of :meth:`to_dict` (None after :meth:`from_dict`)
    scale : ``{"max_reward", "success_reward"}`` the run's R, P, T were measured on
        (:func:`~tk_casadi.transfer.metrics.task_scale`); None in a run written before
        the scale was recorded
    success : per target episode, whether it met the success criterion (None entries:
        the plant states none); None as a whole when the run was written before episodes
        recorded it, so that :attr:`L` is unknown (:attr:`L_known`)
    """

    algorithm: str
    seed: int
    rewards: list[float]
    rpt: RPT
    episodes: list[dict]
    config: dict
    wall_seconds: float
    theta: list[float] = field(default_factory=list)
    prototypes: list[dict] = field(default_factory=list)
    log: LearningLog | None = field(default=None, repr=False, compare=False)
    scale: dict | None = None
    success: list[bool | None] | None = None

    @property
    def L_known(self) -> bool:
        """Whether L can be told: every episode recorded its success."""
        return self.success is not None and all(s is not None for s in self.success)

    @property
    def settled_at_failure(self) -> bool:
        """Whether T converged (eq. 5) to a failure: not all of the last three episodes
        met the success criterion, or, where the flags are not known, P is below the
        success level (which implies it). Tables mark such a T with a dagger."""
        if self.rpt.T is None:
            return False
        if self.rpt.below_success:
            return True
        return self.L_known and not all(self.success[-3:])

    @property
    def L(self) -> int | None:
        """The first target episode from which every later one met the task's success
        criterion (None: never learned, or not known: see :attr:`L_known`)."""
        return learned_episode(self.success) if self.L_known else None

    def to_dict(self) -> dict:
        R, P, T = self.rpt
        return {"algorithm": self.algorithm, "seed": self.seed, "rewards": self.rewards,
                "R": R, "P": P, "T": T, "L": self.L, "scale": self.scale,
                "episodes": self.episodes, "config": self.config,
                "wall_seconds": self.wall_seconds, "theta": self.theta,
                "prototypes": self.prototypes}

    @classmethod
    def from_dict(cls, d: dict) -> TransferRun:
        """A run from :meth:`to_dict`'s record. A record written before runs recorded
        their reward scale and per-episode success reads with ``scale`` and ``success``
        None: its R, P and T are those stored (measured under the old NC rule) and its L
        is unknown."""
        episodes = d["episodes"]
        success = None
        if isinstance(episodes, list) and episodes and all(
                isinstance(e, dict) and "success" in e for e in episodes):
            success = [None if e["success"] is None else bool(e["success"]) for e in episodes]
        scale = d.get("scale")
        level = scale.get("success_reward") if isinstance(scale, dict) else None
        return cls(algorithm=d["algorithm"], seed=int(d["seed"]),
                   rewards=[float(r) for r in d["rewards"]],
                   rpt=RPT(float(d["R"]), float(d["P"]), d["T"],
                           None if level is None else float(level)),
                   episodes=episodes,
                   config=d["config"], wall_seconds=float(d["wall_seconds"]),
                   theta=list(d.get("theta", [])), prototypes=list(d.get("prototypes", [])),
                   scale=scale if isinstance(scale, dict) else None, success=success)


def _hook_gp_options(opts: LearnerOptions) -> GPFitOptions:
    """The settings of the GP fits inside a transfer algorithm's hook (Trapper Keeper's
    ``f_source``, ``f_target`` and ``f_tau``): the learner's, with the hyper-parameters
    fitted on a random subset of at most ``max_full_points`` rows (the posterior still
    uses every row), the size above which the learner's own dynamics GP is sparse.

    On the helicopter's sets a full fit on 1200 rows took 48.8 s of CPU and one on a
    300-row subset 4.5 s, with a held-out error of 0.0166 against 0.0155 of the output
    std (0.0309 against 0.0307 on 600 rows); a run has two such fits per episode (issue
    22). A ``max_points`` set in ``opts.gp`` is kept.
    """
    if opts.gp.max_points is not None or opts.max_full_points is None:
        return opts.gp
    return dataclasses.replace(opts.gp, max_points=opts.max_full_points)


def run_transfer(plant, source: SourceArtifact, algorithm: str, episodes: int, seed: int,
                 options: LearnerOptions | None = None,
                 on_episode: Callable[[EpisodeRecord], None] | None = None,
                 scale=None) -> TransferRun:
    """Run one registered algorithm on the target plant.

    Parameters
    ----------
    plant : the target plant object
    source : SourceArtifact, or a sequence of them for a multi-source row
        (:data:`~tk_casadi.transfer.algorithms.MULTI_ROWS`; they must share one layout,
        :func:`check_same_layout`; the first one's policy runs the first target episode
        and its settings are the default ``options``)
    algorithm : a name of :data:`~tk_casadi.transfer.algorithms.ALGORITHMS`
    episodes : controlled target episodes after the first one (which runs the source
        policy, or random actions for PILCO): ``episodes + 1`` target episodes in all
    seed : seeds the learner's generator (random actions, policy initialisation, the
        searches' starts), through ``[seed, 1]`` the Lazaric filter's draws and through
        ``[seed, INITIAL_STATE_STREAM]`` the initial states, the same for every algorithm
    options : learner settings (default :func:`target_options` of the source)
    on_episode : progress callback
    scale : column scale of the naive filter (None: the inputs as given)
    """
    algo = get_algorithm(algorithm)
    sources = as_sources(source)
    if not sources:
        raise DataError("run_transfer needs at least one source artefact")
    if len(sources) > 1 and not algo.multi_source:
        raise DataError(f"algorithm {algorithm!r} takes one source, got {len(sources)}")
    check_same_layout(sources)
    source = sources[0]   # the first source's policy and settings run the target
    opts = options if options is not None else target_options(source, episodes)
    if opts.episodes != episodes:
        opts = dataclasses.replace(opts, episodes=episodes)
    check_compatible(plant, source, horizon=opts.horizon)
    learner_rng = np.random.default_rng(seed)
    hook_rng = np.random.default_rng([seed, 1])
    hook = algo.training_set(sources, hook_rng, gp_options=_hook_gp_options(opts),
                             scale=scale)
    learner = Learner(plant, opts, training_set=hook, on_episode=on_episode)
    theta0 = None
    if algo.source_policy:
        if learner.policy.n_params != source.theta.size:
            raise DataError(f"the learner's policy has {learner.policy.n_params} parameters, "
                             f"the source policy {source.theta.size}")
        theta0 = source.theta
    t0 = time.perf_counter()
    log = learner.run(learner_rng, theta0=theta0, initial_state_rng=np.random.default_rng(
        [seed, INITIAL_STATE_STREAM]))
    wall = time.perf_counter() - t0
    params = getattr(plant, "params", None)
    config = {
        "algorithm": algorithm, "seed": seed, "episodes": episodes,
        "plant": plant.name,
        "plant_params": params_identity(params),
        "options": opts.identity(),
        "source": {"plant": source.plant_name, "plant_params": source.plant_params,
                   "seed": source.seed, "m": source.m},
        **({"sources": [{"plant": s.plant_name, "plant_params": s.plant_params,
                         "seed": s.seed, "m": s.m} for s in sources]}
           if algo.multi_source else {}),
        "naive_scale": None if scale is None else np.asarray(scale, float).tolist(),
        "initial_state_seed": [seed, INITIAL_STATE_STREAM],
        "success_criterion": getattr(success_criterion(plant), "description", None),
        "versions": versions(),
    }
    rewards = [float(r) for r in log.rewards]
    reward_scale = task_scale(plant, learner.steps)
    return TransferRun(algorithm=algorithm, seed=seed, rewards=rewards,
                       rpt=rpt(rewards, **reward_scale),
                       episodes=log.summary(), config=config, wall_seconds=wall,
                       theta=[float(v) for v in log.theta],
                       prototypes=list(getattr(hook, "history", [])), log=log,
                       scale=reward_scale, success=log.success)
