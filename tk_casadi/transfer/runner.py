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
from tk_casadi.plant import params_identity
from tk_casadi.results import versions
from tk_casadi.rollout import RolloutSpec
from tk_casadi.search import SearchOptions
from tk_casadi.transfer.algorithms import get_algorithm
from tk_casadi.transfer.artifact import SourceArtifact
from tk_casadi.transfer.metrics import RPT, rpt

__all__ = ["TransferRun", "check_compatible", "run_source", "run_transfer",
           "source_options", "target_options"]

#: a wall-clock budget no search reaches: runs stop on iteration counts only, so that a
#: run is reproducible from its seed (a wall-time stop depends on the machine's load)
NO_WALL_LIMIT = 1e9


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
    rpt : RPT of ``rewards``
    episodes : per-episode summaries (kind, reward, predicted return, n_real, n_prototypes,
        timings, IPOPT status)
    config : the settings of the run (plant, parameters, learner options, source, versions)
    wall_seconds : float
    theta : final policy parameters
    prototypes : per episode of a Trapper Keeper row, prototypes made and seconds taken
    log : the run's LearningLog (final GP model, policy, trajectories) when the run was
        made in this process; not part of :meth:`to_dict` (None after :meth:`from_dict`)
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

    def to_dict(self) -> dict:
        R, P, T = self.rpt
        return {"algorithm": self.algorithm, "seed": self.seed, "rewards": self.rewards,
                "R": R, "P": P, "T": T, "episodes": self.episodes, "config": self.config,
                "wall_seconds": self.wall_seconds, "theta": self.theta,
                "prototypes": self.prototypes}

    @classmethod
    def from_dict(cls, d: dict) -> TransferRun:
        return cls(algorithm=d["algorithm"], seed=int(d["seed"]),
                   rewards=[float(r) for r in d["rewards"]],
                   rpt=RPT(float(d["R"]), float(d["P"]), d["T"]), episodes=d["episodes"],
                   config=d["config"], wall_seconds=float(d["wall_seconds"]),
                   theta=list(d.get("theta", [])), prototypes=list(d.get("prototypes", [])))


def run_transfer(plant, source: SourceArtifact, algorithm: str, episodes: int, seed: int,
                 options: LearnerOptions | None = None,
                 on_episode: Callable[[EpisodeRecord], None] | None = None,
                 scale=None) -> TransferRun:
    """Run one registered algorithm on the target plant.

    Parameters
    ----------
    plant : the target plant object
    source : SourceArtifact
    algorithm : a name of :data:`~tk_casadi.transfer.algorithms.ALGORITHMS`
    episodes : controlled target episodes after the first one (which runs the source
        policy, or random actions for PILCO): ``episodes + 1`` target episodes in all
    seed : seeds the learner's generator (initial states, random actions, policy
        initialisation) and, through ``[seed, 1]``, the Lazaric filter's draws
    options : learner settings (default :func:`target_options` of the source)
    on_episode : progress callback
    scale : column scale of the naive filter (None: the inputs as given)
    """
    algo = get_algorithm(algorithm)
    opts = options if options is not None else target_options(source, episodes)
    if opts.episodes != episodes:
        opts = dataclasses.replace(opts, episodes=episodes)
    check_compatible(plant, source, horizon=opts.horizon)
    learner_rng = np.random.default_rng(seed)
    hook_rng = np.random.default_rng([seed, 1])
    hook = algo.training_set(source, hook_rng, gp_options=opts.gp, scale=scale)
    learner = Learner(plant, opts, training_set=hook, on_episode=on_episode)
    theta0 = None
    if algo.source_policy:
        if learner.policy.n_params != source.theta.size:
            raise DataError(f"the learner's policy has {learner.policy.n_params} parameters, "
                             f"the source policy {source.theta.size}")
        theta0 = source.theta
    t0 = time.perf_counter()
    log = learner.run(learner_rng, theta0=theta0)
    wall = time.perf_counter() - t0
    params = getattr(plant, "params", None)
    config = {
        "algorithm": algorithm, "seed": seed, "episodes": episodes,
        "plant": plant.name,
        "plant_params": params_identity(params),
        "options": opts.identity(),
        "source": {"plant": source.plant_name, "plant_params": source.plant_params,
                   "seed": source.seed, "m": source.m},
        "naive_scale": None if scale is None else np.asarray(scale, float).tolist(),
        "versions": versions(),
    }
    rewards = [float(r) for r in log.rewards]
    return TransferRun(algorithm=algorithm, seed=seed, rewards=rewards, rpt=rpt(rewards),
                       episodes=log.summary(), config=config, wall_seconds=wall,
                       theta=[float(v) for v in log.theta],
                       prototypes=list(getattr(hook, "history", [])), log=log)
