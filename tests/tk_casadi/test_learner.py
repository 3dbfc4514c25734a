"""The PILCO learning loop on a real plant, at CI size."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace

import numpy as np
import pytest

import models
from tests.reference.numpy_rollout import np_expected_return
from tk_casadi.errors import EpisodeWarning, NonFiniteStateError, PhysicsError
from tk_casadi.gp import GPFitOptions
from tk_casadi.learner import (
    Learner,
    LearnerOptions,
    TrainingData,
    initial_input_distribution,
    run_episode,
    transitions,
)
from tk_casadi.plant import Plant, SaturatingReward
from tk_casadi.rollout import DynamicsData, RolloutSpec
from tk_casadi.search import SearchOptions

SMALL = dict(horizon=12, episode_steps=12, n_basis=8,
             gp=GPFitOptions(max_iter=60), search=SearchOptions(max_iter=15))


@pytest.fixture(scope="module")
def plant():
    return models.load("cartpole_symbolic")


@pytest.fixture(scope="module")
def small_run(plant):
    # IPOPT's "scalar1" L-BFGS scaling, not the default "scalar2": its longer first steps
    # are what 15 iterations at this size need. With "scalar2" (shorter steps, 1-2
    # evaluations per iteration instead of 3-4) this seed's reward rose to 0.005 after 15
    # iterations and to 0.42-0.85 after 30, depending on the BLAS threads (issue 22)
    opts = LearnerOptions(episodes=2, **dict(SMALL, search=replace(
        SMALL["search"], lbfgs_initialization="scalar1")))
    return Learner(plant, opts).run(np.random.default_rng(3))


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_every_search_raises_the_predicted_return(plant, seed):
    """What holds for every seed of a CI-sized cart-pole run: each episode's search ends
    above the model's return of its starting policy, and the record keeps both. (Whether
    such a run also raises the *real* reward depends on the seed; that the loop learns is
    tested on :class:`Integrator` below, and on the cart-pole swing-up in
    ``tests/test_studies.py``, marked slow.)"""
    opts = LearnerOptions(episodes=2, **SMALL)
    log = Learner(plant, opts).run(np.random.default_rng(seed))
    for rec in log.records[1:]:
        assert np.isfinite(rec.search_initial_return) and np.isfinite(rec.predicted_return)
        assert rec.predicted_return > rec.search_initial_return + 1e-3, (
            seed, rec.episode, rec.search_initial_return, rec.predicted_return)
    assert np.isnan(log.records[0].search_initial_return)  # the random episode


@dataclass(frozen=True)
class IntegratorParams:
    gain: float = 0.2  # position change per step at full action


class Integrator:
    """A task small enough to learn every time, written against the plant protocol only.

    ``x_{t+1} = x_t + 0.2 u_t`` with ``u`` in [-1, 1], from ``x_0 ~ N(-1, 0.1^2)``; the
    saturating reward (width 0.25) peaks at ``x = 0``, five full steps away. 15-step
    episodes.
    """

    name = "integrator"
    state_names = ("x",)
    action_names = ("u",)
    angle_indices = ()
    dt = 0.1
    episode_steps = 15
    state_dim = 1
    action_dim = 1

    def __init__(self) -> None:
        self.params = IntegratorParams()
        self.action_low, self.action_high = np.array([-1.0]), np.array([1.0])
        self.initial_mean, self.initial_cov = np.array([-1.0]), np.array([[0.1**2]])
        self.target = np.zeros(1)
        self.reward_spec = SaturatingReward(C=np.eye(1), width=0.25)
        self._x = None

    def reset(self, rng, x0=None):
        self._x = (rng.multivariate_normal(self.initial_mean, self.initial_cov) if x0 is None
                   else np.asarray(x0, float).reshape(1))
        return self._x.copy()

    def clip_action(self, u):
        return np.clip(np.asarray(u, float).reshape(1), self.action_low, self.action_high)

    def step(self, u):
        self._x = self._x + self.params.gain * self.clip_action(u)
        return self._x.copy()

    def distance(self, x) -> float:
        return float(np.abs(np.asarray(x, float) - self.target)[0])

    def reward(self, x) -> float:
        return float(np.exp(-0.5 * self.distance(x) ** 2 / self.reward_spec.width**2))


#: "arrived": the last 5 states of an episode within this distance of the target
ARRIVED = 0.1


def arrived(plant, states) -> float:
    return max(plant.distance(x) for x in states[-5:])


@pytest.mark.parametrize("seed", range(5))
def test_the_loop_learns_a_small_task_for_every_seed(seed):
    """One random episode, one GP fit, one search of a linear policy (40 IPOPT
    iterations), one controlled episode: the controlled episode arrives at the target and
    stays. Measured over seeds 0-99 (``policy="linear"``, these settings): every seed
    arrives, the worst ends 0.014 from the target (ARRIVED = 0.1), the controlled episode's
    reward beats the random one's by at least 4.3, and no random episode comes closer than
    0.25 at its end. (With 15 iterations 8 of 100 seeds fail; with the RBF policy 3 of
    100.)"""
    plant = Integrator()
    assert isinstance(plant, Plant)
    opts = LearnerOptions(episodes=1, policy="linear", gp=GPFitOptions(max_iter=50),
                          search=SearchOptions(max_iter=40, max_wall_time=1e9))
    log = Learner(plant, opts).run(np.random.default_rng(seed))
    random_episode, controlled = log.records
    assert arrived(plant, random_episode.states) > 2 * ARRIVED  # the task is not free
    assert arrived(plant, controlled.states) < ARRIVED, log.rewards
    assert controlled.reward > random_episode.reward + 2.0, log.rewards


def test_records_are_consistent(small_run, plant):
    recs = small_run.records
    assert [r.kind for r in recs] == ["random", "policy", "policy"]
    assert [r.n_real for r in recs] == [0, 12, 24]
    for r in recs:
        assert r.states.shape == (13, plant.state_dim)
        assert r.actions.shape == (12, plant.action_dim)
        assert np.all(r.actions >= plant.action_low) and np.all(r.actions <= plant.action_high)
        assert r.reward == pytest.approx(sum(plant.reward(x) for x in r.states[1:]))
        assert not r.plant_failed
    X, Y = small_run.inputs_targets()
    assert X.shape == (36, len(small_run.spec.model_inputs) + 1)
    assert np.allclose(Y, np.vstack([np.diff(r.states, axis=0) for r in recs]))
    assert small_run.model.n_points == 24
    assert len(small_run.summary()) == 3


def test_records_carry_the_search_counts_and_the_predicted_trajectory(small_run, plant):
    """The last record's predicted trajectory is the NumPy rollout of the final policy on
    the final model; counts and the objective trace agree with each other."""
    first, *controlled = small_run.records
    assert first.predicted_means is None and first.search_iterations == 0
    for rec in controlled:
        assert rec.search_iterations >= 1 and rec.search_evaluations >= rec.search_iterations
        assert len(rec.search_trace) == 1
        assert len(rec.search_trace[0]) == rec.search_iterations + 1  # iterate 0 included
        assert np.nanmax(rec.search_trace[0]) == pytest.approx(rec.predicted_return,
                                                               rel=1e-12)
        assert rec.predicted_means.shape == rec.predicted_variances.shape == (12, 4)
        assert np.all(rec.predicted_variances >= 0)
    last = controlled[-1]
    J, means = np_expected_return(DynamicsData.from_model(small_run.model), small_run.policy,
                                  small_run.spec, small_run.theta, plant.initial_mean,
                                  plant.initial_cov)
    # absolute floor relative to the largest entry, as in test_rollout (summation order)
    np.testing.assert_allclose(last.predicted_means, means, rtol=1e-8,
                               atol=1e-8 * np.max(np.abs(means)))
    assert J == pytest.approx(last.predicted_return, rel=1e-8)  # compiled vs NumPy sums
    row = small_run.summary()[-1]
    assert (row["search_iterations"], row["search_evaluations"]) == (
        last.search_iterations, last.search_evaluations)


def test_horizon_schedule_sets_each_search_horizon(plant):
    """Controlled episodes plan over the scheduled horizons (the last one repeats) while the
    real episodes keep their length; the recorded prediction is the NumPy rollout's over
    that horizon."""
    opts = LearnerOptions(episodes=3, **dict(SMALL, horizon_schedule=(5, 8),
                                             search=SearchOptions(max_iter=4)))
    log = Learner(plant, opts).run(np.random.default_rng(5))
    assert [r.horizon for r in log.records] == [0, 5, 8, 8]
    for r in log.records[1:]:
        assert r.predicted_means.shape == (r.horizon, 4) and len(r.rewards) == 12
    last = log.records[-1]
    J, means = np_expected_return(DynamicsData.from_model(log.model), log.policy,
                                  replace(log.spec, horizon=8), log.theta,
                                  plant.initial_mean, plant.initial_cov)
    # absolute floor relative to the largest entry, as in test_rollout (summation order)
    np.testing.assert_allclose(last.predicted_means, means, rtol=1e-8,
                               atol=1e-8 * np.max(np.abs(means)))
    assert J == pytest.approx(last.predicted_return, rel=1e-8)  # compiled vs NumPy sums


def test_random_starts_in_the_loop(plant):
    """With a random start per search the loop runs, and every search made two solves
    (no fallback solve: that one is tested in test_search)."""
    opts = LearnerOptions(episodes=1, **dict(SMALL, search=SearchOptions(
        max_iter=5, random_starts=1, workers=2, fallback_below=0.0)))
    log = Learner(plant, opts).run(np.random.default_rng(4))
    rec = log.records[-1]
    assert len(rec.search_trace) == 2 and np.isfinite(rec.predicted_return)


def test_policy_runs_the_logged_actions(small_run, plant):
    """Replaying the final policy reproduces its own episode (deterministic plant)."""
    rec = small_run.records[-1]
    act = Learner(plant, LearnerOptions(**SMALL)).controller(small_run.theta)
    x = plant.reset(np.random.default_rng(0), x0=rec.states[0])
    for t in range(len(rec.actions)):
        u = plant.clip_action(act(x))
        assert u == pytest.approx(rec.actions[t], abs=1e-12)
        x = plant.step(u)


def test_training_set_hook_receives_real_data_and_prototypes_are_counted(plant):
    seen = []

    def hook(inputs, targets, episode):
        seen.append((inputs.shape, targets.shape, episode))
        # add 5 synthetic rows: copies shifted slightly (stand-ins for prototypes)
        proto_x = inputs[:5] + 1e-3
        proto_y = targets[:5]
        return TrainingData(np.vstack([inputs, proto_x]), np.vstack([targets, proto_y]),
                            n_prototypes=5)

    opts = LearnerOptions(episodes=1, **SMALL)
    log = Learner(plant, opts, training_set=hook).run(np.random.default_rng(1))
    assert seen == [((12, 6), (12, 4), 1)]
    assert log.records[-1].n_prototypes == 5
    assert log.records[-1].n_real == 12
    assert log.model.n_points == 17


def test_a_hook_offering_candidates_runs_the_most_promising_one(plant):
    """A tuple of training sets: each is fitted and searched from the same start, and the
    policy run is the one whose search predicts the highest return. Checked against runs
    offered each candidate alone (same generator): their first searches end at the
    returns the record lists, and the chosen candidate's run is the same run."""

    def sets(inputs, targets):
        real = TrainingData(inputs, targets)
        # a candidate whose deltas are damped: another model, another predicted return
        damped = TrainingData(np.vstack([inputs, inputs[:6] + 1e-3]),
                              np.vstack([targets, 0.2 * targets[:6]]), n_prototypes=6)
        return real, damped

    opts = LearnerOptions(episodes=1, **SMALL)
    both = Learner(plant, opts, training_set=lambda x, y, e: sets(x, y)).run(
        np.random.default_rng(1))
    rec = both.records[-1]
    alone = [Learner(plant, opts, training_set=lambda x, y, e, i=i: sets(x, y)[i]).run(
        np.random.default_rng(1)).records[-1] for i in range(2)]
    assert len(rec.candidate_returns) == 2
    assert rec.candidate_returns[0] != rec.candidate_returns[1]
    assert rec.candidate_returns == tuple(r.predicted_return for r in alone)
    assert rec.candidate == int(np.argmax(rec.candidate_returns))
    chosen = alone[rec.candidate]
    assert rec.predicted_return == max(rec.candidate_returns) == chosen.predicted_return
    assert rec.reward == chosen.reward and rec.n_prototypes == chosen.n_prototypes
    np.testing.assert_array_equal(rec.actions, chosen.actions)
    assert (alone[0].candidate, alone[0].candidate_returns) == (0, ())
    assert both.summary()[-1]["candidate"] == rec.candidate
    with pytest.raises(ValueError, match="no training set"):
        Learner(plant, opts, training_set=lambda x, y, e: ()).run(np.random.default_rng(1))
    with pytest.raises(TypeError, match="TrainingData"):
        Learner(plant, opts, training_set=lambda x, y, e: (x, y)).run(
            np.random.default_rng(1))


def test_record_counts_the_rows_the_model_was_fitted_on(plant):
    """A hook that keeps only some real rows: the record counts those, not all gathered."""

    def hook(inputs, targets, episode):
        return TrainingData(np.vstack([inputs[:7], inputs[:3] + 1e-3]),
                            np.vstack([targets[:7], targets[:3]]), n_prototypes=3)

    log = Learner(plant, LearnerOptions(episodes=1, **SMALL), training_set=hook).run(
        np.random.default_rng(1))
    assert (log.records[-1].n_real, log.records[-1].n_prototypes) == (7, 3)
    assert log.model.n_points == 10
    assert log.options.episodes == 1 and log.plant_params == plant.params

    def bad(inputs, targets, episode):
        return TrainingData(inputs, targets, n_prototypes=len(inputs) + 1)

    with pytest.raises(ValueError, match="n_prototypes"):
        Learner(plant, LearnerOptions(episodes=1, **SMALL), training_set=bad).run(
            np.random.default_rng(1))


def test_given_initial_policy_runs_first(plant):
    learner = Learner(plant, LearnerOptions(episodes=0, **SMALL))
    theta = learner.initial_theta(np.random.default_rng(5))
    log = learner.run(np.random.default_rng(2), theta0=theta)
    assert [r.kind for r in log.records] == ["given-policy"]
    with pytest.raises(ValueError, match="theta0 must have"):
        learner.run(np.random.default_rng(2), theta0=theta[:-1])


def test_run_episode_and_transitions(plant):
    spec = RolloutSpec.from_plant(plant, horizon=5)
    X, U, R = run_episode(plant, np.random.default_rng(0), 5, lambda x: np.array([0.3]))
    Z, Y = transitions(spec, X, U)
    assert Z.shape == (5, 6) and Y.shape == (5, 4)
    assert np.allclose(Z[:, 3], np.sin(X[:-1, 2])) and np.allclose(Z[:, 4], np.cos(X[:-1, 2]))
    assert np.allclose(Z[:, -1], 0.3)


class _FailsAt:
    """The real plant, with a simulator failure injected at one step of every episode."""

    def __init__(self, plant, step: int, error):
        self._plant, self._fail, self._error, self._t = plant, step, error, 0

    def __getattr__(self, name):
        return getattr(self._plant, name)

    def reset(self, rng, x0=None):
        self._t = 0
        return self._plant.reset(rng, x0)

    def step(self, u):
        self._t += 1
        if self._t == self._fail:
            raise self._error(f"{self._plant.name}: injected failure")
        return self._plant.step(u)


@pytest.mark.parametrize("error", [NonFiniteStateError, PhysicsError])
def test_a_failing_plant_ends_the_episode_and_keeps_what_came_before(plant, error):
    steps = 8
    failing = _FailsAt(plant, 4, error)
    with pytest.warns(EpisodeWarning, match=r"ended at step 4 of 8.*5 rewards"):
        X, U, R = run_episode(failing, np.random.default_rng(0), steps,
                              lambda x: np.array([0.3]))
    X0, U0, R0 = run_episode(plant, np.random.default_rng(0), steps, lambda x: np.array([0.3]))
    assert X.shape == (4, 4) and U.shape == (3, 1) and R.shape == (steps,)
    np.testing.assert_array_equal(X, X0[:4])
    np.testing.assert_array_equal(R[:3], R0[:3])
    assert np.all(R[3:] == 0.0)
    spec = RolloutSpec.from_plant(plant, horizon=5)
    Z, Y = transitions(spec, X, U)
    assert Z.shape == (3, 6) and Y.shape == (3, 4)
    with pytest.warns(EpisodeWarning, match="ended at step 1 of 8"):
        X, U, R = run_episode(_FailsAt(plant, 1, error), np.random.default_rng(0), steps,
                              lambda x: np.array([0.3]))
    assert X.shape == (1, 4) and U.shape == (0, 1) and np.all(R == 0.0)


def test_the_learner_goes_on_after_an_episode_that_failed(plant):
    failing = _FailsAt(plant, 9, PhysicsError)  # every episode fails at step 9 of 12
    with pytest.warns(EpisodeWarning):
        log = Learner(failing, LearnerOptions(episodes=1, **SMALL)).run(
            np.random.default_rng(3))
    assert [len(r.actions) for r in log.records] == [8, 8]
    assert all(r.plant_failed for r in log.records)
    assert all(len(r.rewards) == 12 and np.all(r.rewards[8:] == 0) for r in log.records)
    assert np.isfinite(log.records[-1].predicted_return)
    # why each episode ended is in its record (the plant has no episode_log of its own)
    assert all(r.plant_log == {"end": f"step 9 of 12: {plant.name}: injected failure"}
               for r in log.records)
    assert log.summary()[-1]["plant_log"]["end"].startswith("step 9 of 12")


def test_episode_log_is_filled_only_when_asked(plant):
    log = {"kept": 1}
    run_episode(plant, np.random.default_rng(0), 3, lambda x: np.array([0.3]), log=log)
    assert log == {"kept": 1, "end": None}


def test_each_record_says_whether_the_real_episode_met_the_success_criterion(small_run,
                                                                              plant):
    crit = plant.success_criterion
    for rec in small_run.records:
        assert rec.success is crit.met(plant, rec.states)
    assert small_run.success == [r.success for r in small_run.records]
    assert [row["success"] for row in small_run.summary()] == small_run.success


class _WithCriterion:
    """The real plant with another success criterion (or none)."""

    def __init__(self, plant, criterion):
        self._plant, self.success_criterion = plant, criterion

    def __getattr__(self, name):
        return getattr(self._plant, name)


@pytest.mark.parametrize("tolerance,expected", [(1e3, True), (1e-9, False)])
def test_success_is_recorded_from_the_plants_criterion(plant, tolerance, expected):
    from tk_casadi.plant import SuccessCriterion

    opts = LearnerOptions(episodes=0, initial_episodes=2, **SMALL)
    log = Learner(_WithCriterion(plant, SuccessCriterion(tolerance)), opts).run(
        np.random.default_rng(0))
    assert log.success == [expected, expected]
    # an episode the plant ended early is no success, whatever the tolerance
    failing = _FailsAt(_WithCriterion(plant, SuccessCriterion(1e3)), 5, PhysicsError)
    with pytest.warns(EpisodeWarning):
        log = Learner(failing, opts).run(np.random.default_rng(0))
    assert log.success == [False, False]
    # a plant that states no criterion records none
    log = Learner(_WithCriterion(plant, None), opts).run(np.random.default_rng(0))
    assert log.success == [None, None]
    with pytest.raises(TypeError, match="success_criterion must be a SuccessCriterion"):
        Learner(_WithCriterion(plant, 0.1), opts).run(np.random.default_rng(0))


def test_initial_input_distribution_matches_sampling(plant):
    spec = RolloutSpec.from_plant(plant)
    m, s = initial_input_distribution(spec, plant.initial_mean, plant.initial_cov)
    xs = np.random.default_rng(0).multivariate_normal(plant.initial_mean, plant.initial_cov,
                                                      200_000)
    from tk_casadi.rollout import augmented_inputs

    zs = augmented_inputs(spec, xs)
    se = zs.std(0) / np.sqrt(len(zs))
    assert np.all(np.abs(zs.mean(0) - m) < 5 * se + 1e-12)
    assert np.allclose(np.cov(zs.T), s, atol=5e-4)


@pytest.mark.parametrize("field,value", [("episodes", -1), ("initial_episodes", 0),
                                         ("horizon", 0), ("episode_steps", -3),
                                         ("policy", "mlp"), ("n_basis", 0),
                                         ("horizon_schedule", ()),
                                         ("horizon_schedule", (10, 0)),
                                         ("horizon_schedule", (10.5,)),
                                         ("horizon_schedule", 10),
                                         ("planning_std_scale", 0.0),
                                         ("planning_std_scale", float("nan"))])
def test_bad_options_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"LearnerOptions.{field}"):
        LearnerOptions(**{field: value})


def test_planning_std_scale_widens_only_the_searched_distribution(plant, monkeypatch):
    import tk_casadi.learner as learner_mod

    seen = []
    real = learner_mod.PolicySearch.solve

    def spy(self, theta, m0, s0, rng):
        seen.append(np.array(s0, dtype=float))
        return real(self, theta, m0, s0, rng)

    monkeypatch.setattr(learner_mod.PolicySearch, "solve", spy)
    small = {**SMALL, "search": replace(SMALL["search"], max_iter=2)}
    log = Learner(plant, LearnerOptions(episodes=1, planning_std_scale=2.0, **small)).run(
        np.random.default_rng(0))
    np.testing.assert_allclose(seen[0], 4.0 * plant.initial_cov)
    np.testing.assert_array_equal(plant.initial_cov, models.load("cartpole_symbolic").initial_cov)
    assert len(log.records) == 2


def test_options_identity_leaves_out_later_options_at_their_default():
    from dataclasses import asdict

    from tk_casadi.learner import LATER_OPTIONS

    base = LearnerOptions()
    full = asdict(base)
    assert set(k for k in LATER_OPTIONS if "." not in k) <= set(full)
    expected = {k: v for k, v in full.items() if k not in LATER_OPTIONS}
    expected["gp"] = {k: v for k, v in full["gp"].items() if k != "hessian"}
    expected["sparse_gp"]["gp"] = dict(expected["gp"])
    # a later search option is left out at the value old files had, not at its default
    # (the relative stall rule's default, 5e-3, is not the 0 of the files before it)
    expected["search"] = {k: v for k, v in full["search"].items()
                          if LATER_OPTIONS.get(f"search.{k}", object()) != v
                          and k != "infeasible_start"}
    assert "stall_relative" in expected["search"] and "precompute_policy" not in expected["search"]
    assert base.identity() == expected
    wide = LearnerOptions(planning_std_scale=1.5)
    assert wide.identity()["planning_std_scale"] == 1.5
    assert wide.identity() != base.identity()
    # a nested later option (GPFitOptions.hessian) enters only when it is not the default
    exact = LearnerOptions(gp=GPFitOptions(hessian="exact"))
    assert exact.identity()["gp"]["hessian"] == "exact"
    assert "hessian" not in exact.identity()["sparse_gp"]["gp"]
    assert exact.identity() != base.identity()
    # the original dict is not modified through identity()
    assert asdict(base)["gp"]["hessian"] == "limited-memory"


def test_options_that_act_on_constraints_only_enter_the_identity_with_constraints():
    """``SearchOptions.infeasible_start`` changes nothing without constraints, so it is
    left out then (files of unconstrained runs stay valid); with constraints it is in,
    so a constrained file made before it existed is not taken for one made with it."""
    from tk_casadi.constraints import StateBound

    plain = LearnerOptions()
    other = LearnerOptions(search=SearchOptions(infeasible_start="phase_one"))
    assert "infeasible_start" not in plain.identity()["search"]
    assert plain.identity() == other.identity()
    bound = (StateBound(0, -1.0, 1.0),)
    constrained = LearnerOptions(constraints=bound)
    assert constrained.identity()["search"]["infeasible_start"] == "both"
    assert (LearnerOptions(constraints=bound,
                           search=SearchOptions(infeasible_start="phase_one")).identity()
            != constrained.identity())


def test_run_needs_a_generator(plant):
    with pytest.raises(TypeError, match="Generator"):
        Learner(plant, LearnerOptions(**SMALL)).run(0)


def test_imitate_clones_the_quadcopter_autopilot_into_a_linear_policy():
    """DAgger on the LQR autopilot: the linear clone flies as well as the autopilot."""
    import models
    from models.autopilot import Autopilot, reference_reward

    plant = models.load("quadcopter", episode_steps=30)
    learner = Learner(plant, LearnerOptions(policy="linear"))
    pilot = Autopilot(plant)
    im = learner.imitate(pilot.action, np.random.default_rng(0), rounds=2,
                         clone_flights=2, start=pilot.start)
    assert [r["states"] for r in im.rounds] == [4 * 30, 4 * 30 + 2 * 30]
    assert im.flights == 4 + 2 + 2 and len(im.expert_rewards) == 4
    assert im.rounds[-1]["error"] < 0.02
    reference = reference_reward("quadcopter", seeds=range(2), episode_steps=30).mean()
    assert min(im.rounds[-1]["clone_rewards"]) > 0.95 * reference
    assert set(im.to_dict()) == {"rounds", "expert_rewards", "flights", "seconds"}
    from tk_casadi.errors import DataError

    with pytest.raises(DataError, match="noise"):
        learner.imitate(pilot.action, np.random.default_rng(0), noise=(-0.1,))


def test_constraints_reach_every_search_and_the_plants_events_every_record(monkeypatch):
    """LearnerOptions.constraints are passed to each PolicySearch; each record carries the
    search's feasibility and the events the plant recorded in that episode."""
    import tk_casadi.learner as learner_module
    from tk_casadi.constraints import StateBound
    from tk_casadi.errors import OptionError
    from tk_casadi.plant import PlantEvent

    with pytest.raises(OptionError, match="tuple of StateBound"):
        LearnerOptions(constraints=((0, -1.0, 1.0),))
    bound = StateBound(0, -2.0, 2.0)
    seen = []
    real = learner_module.PolicySearch

    def spy(*args, **kwargs):
        seen.append(kwargs.get("constraints"))
        return real(*args, **kwargs)

    monkeypatch.setattr(learner_module, "PolicySearch", spy)

    class Eventful(type(models.load("cartpole_symbolic"))):
        def _advance(self, x, u):
            x_next = super()._advance(x, u)
            if self._steps % 5 == 4:  # the 5th, 10th, ... step of each episode
                self._limit_reached(0, "a test event")
            return x_next

    plant = Eventful()
    plant.state_limits = (models.load("cartpole", track_limit=9.0).state_limits[0],)
    opts = LearnerOptions(episodes=1, constraints=[bound], **SMALL)
    assert opts.constraints == (bound,) and opts.identity()["constraints"]
    log = Learner(plant, opts).run(np.random.default_rng(0))
    assert seen == [(bound,)]
    for rec in log.records:
        assert [e.step for e in rec.events] == [5, 10]
        assert all(isinstance(e, PlantEvent) and e.kind == "track_limit" for e in rec.events)
    assert isinstance(log.records[-1].search_feasible, bool)
    assert np.isfinite(log.records[-1].search_constraint_violation)
    assert np.isnan(log.records[0].search_constraint_violation)


def test_the_risk_schedule_sets_each_searchs_risk(monkeypatch, plant):
    import tk_casadi.learner as learner_module
    from tk_casadi.constraints import StateBound
    from tk_casadi.errors import OptionError

    for bad in ((), (0.0,), (1.2,), ("a",)):
        with pytest.raises(OptionError, match="constraint_risk_schedule"):
            LearnerOptions(constraint_risk_schedule=bad)
    with pytest.raises(OptionError, match=r"constraint_risk_schedule\[1\] = 0.7 .*on a side"):
        LearnerOptions(constraints=(StateBound(1, upper=9.0),),
                       constraint_risk_schedule=(0.5, 0.7))
    seen = []
    real = learner_module.PolicySearch

    def spy(*args, **kwargs):
        seen.append([b.risk for b in kwargs["constraints"]])
        return real(*args, **kwargs)

    monkeypatch.setattr(learner_module, "PolicySearch", spy)
    bounds = (StateBound(0, -3.0, 3.0, risk=0.05), StateBound(1, upper=9.0, risk=0.01))
    opts = LearnerOptions(episodes=3, constraints=bounds, constraint_risk_schedule=(0.5, 0.2),
                          **dict(SMALL, search=SearchOptions(max_iter=2)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        Learner(plant, opts).run(np.random.default_rng(1))
    assert seen == [[0.5, 0.5], [0.2, 0.2], [0.2, 0.2]]  # the last entry holds
    assert opts.identity()["constraint_risk_schedule"] == (0.5, 0.2)
    assert "constraint_risk_schedule" not in LearnerOptions().identity()
