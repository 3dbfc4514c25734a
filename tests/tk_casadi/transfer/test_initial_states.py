"""Common initial states: every row of a seed starts its target episodes from the same states.

A paired comparison of two rows on one seed compares them on the same starts only if the
initial states come from a generator of their own: PILCO's random first episode and
initial policy, and every row's searches, draw from the learner's generator.
"""

from __future__ import annotations

import numpy as np
import pytest

import models
from tk_casadi.learner import Learner, LearnerOptions
from tk_casadi.search import SearchOptions
from tk_casadi.transfer.runner import INITIAL_STATE_STREAM, run_transfer, target_options


@pytest.fixture(scope="module")
def target():
    return models.load("cartpole_symbolic", pole_mass=1.0)


def _starts(run) -> np.ndarray:
    return np.array([rec.states[0] for rec in run.log.records])


def _draws(plant, seed, n) -> np.ndarray:
    """The reference: ``n`` draws of the plant's initial distribution from the initial-state
    generator of ``seed``, made here with NumPy alone."""
    rng = np.random.default_rng([seed, INITIAL_STATE_STREAM])
    return np.array([rng.multivariate_normal(plant.initial_mean, plant.initial_cov)
                     for _ in range(n)])


@pytest.mark.parametrize("seed", [0, 7])
def test_rows_of_one_seed_start_every_target_episode_from_the_same_state(target, tiny_source,
                                                                         seed):
    opts = target_options(tiny_source, 2)
    pilco = run_transfer(target, tiny_source, "pilco", 2, seed, options=opts)
    tk = run_transfer(target, tiny_source, "tk_simple", 2, seed, options=opts)
    assert [r.kind for r in pilco.log.records] == ["random", "policy", "policy"]
    assert [r.kind for r in tk.log.records] == ["given-policy", "policy", "policy"]
    # episode by episode, bit for bit, and the draws of the seed's own generator
    np.testing.assert_array_equal(_starts(pilco), _starts(tk))
    np.testing.assert_array_equal(_starts(pilco), _draws(target, seed, 3))
    # the rows still differ (their first episodes and models do), and seeds differ
    assert pilco.rewards != tk.rewards
    assert pilco.config["initial_state_seed"] == [seed, INITIAL_STATE_STREAM]


def test_learner_run_takes_an_initial_state_generator_and_keeps_its_old_default(target):
    opts = LearnerOptions(episodes=1, n_basis=3, horizon=5, episode_steps=5,
                          search=SearchOptions(max_iter=2, max_wall_time=1e9))
    learner = Learner(target, opts)
    own = learner.run(np.random.default_rng(1), initial_state_rng=np.random.default_rng([1, 9]))
    ref = np.random.default_rng([1, 9])
    want = [ref.multivariate_normal(target.initial_mean, target.initial_cov) for _ in range(2)]
    np.testing.assert_array_equal([r.states[0] for r in own.records], want)
    # without initial_state_rng the starts come from the learner's generator, as before: the
    # first random episode starts after the initial policy's draws of that generator
    old = Learner(target, opts).run(np.random.default_rng(1))
    rng = np.random.default_rng(1)
    Learner(target, opts).initial_theta(rng)
    np.testing.assert_array_equal(
        old.records[0].states[0],
        rng.multivariate_normal(target.initial_mean, target.initial_cov))
    with pytest.raises(TypeError, match="initial_state_rng"):
        learner.run(np.random.default_rng(1), initial_state_rng=3)
