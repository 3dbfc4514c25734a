"""The reference LQR autopilot flies both aircraft through the paper's 5.3 task."""

from __future__ import annotations

import numpy as np
import pytest

import models
from models.autopilot import (
    Autopilot,
    AutopilotSettings,
    fly,
    hover_trim,
    linearise,
    reference_reward,
)

AIRCRAFT = ("quadcopter", "helicopter")


@pytest.fixture(scope="module", params=AIRCRAFT)
def pilot(request) -> Autopilot:
    return Autopilot(models.load(request.param))


def test_trim_is_an_equilibrium_of_the_discrete_map(pilot):
    plant = pilot.plant
    x_next = np.asarray(plant.step_function(pilot.trim.x, pilot.trim.u)).reshape(-1)
    np.testing.assert_allclose(x_next, pilot.trim.x, atol=1e-10)
    np.testing.assert_allclose(pilot.trim.x[:3], plant.target[:3])


def test_linearisation_matches_finite_differences(pilot):
    plant, x, u = pilot.plant, pilot.trim.x, pilot.trim.u
    eps = 1e-6

    def step(xx, uu):
        return np.asarray(plant.step_function(xx, uu)).reshape(-1)

    fd_A = np.column_stack([(step(x + eps * e, u) - step(x - eps * e, u)) / (2 * eps)
                            for e in np.eye(12)])
    fd_B = np.column_stack([(step(x, u + eps * e) - step(x, u - eps * e)) / (2 * eps)
                            for e in np.eye(4)])
    np.testing.assert_allclose(pilot.A, fd_A, atol=1e-6)
    np.testing.assert_allclose(pilot.B, fd_B, atol=1e-6)


def test_lqr_closed_loop_is_stable(pilot):
    # Recomputed from A, B, K rather than trusting control.dlqr's eigenvalue output.
    eig = np.linalg.eigvals(pilot.A - pilot.B @ pilot.K)
    assert np.abs(eig).max() < 0.95
    np.testing.assert_allclose(np.sort(np.abs(eig)),
                               np.sort(np.abs(pilot.closed_loop_eigenvalues)), atol=1e-8)
    # The open loop is not stable (position and yaw are integrators at least).
    assert np.abs(np.linalg.eigvals(pilot.A)).max() >= 1.0 - 1e-9


def test_recovers_from_a_perturbed_hover(pilot):
    plant = pilot.plant
    x0 = pilot.trim.x.copy()
    x0[:3] += [0.3, -0.3, -0.2]
    x0[3:6] += [0.2, -0.15, 0.3]
    x0[6:9] += [0.5, 0.5, -0.3]
    x0[9:12] += [1.0, -1.0, 0.5]
    plant.reset(np.random.default_rng(0), x0)
    pilot.start(x0)
    x = x0
    for _ in range(50):
        x = plant.step(pilot.action(x))
    assert np.linalg.norm(x[:3] - plant.target[:3]) < 0.02
    assert abs(x[5]) < 0.02 and np.abs(x[6:]).max() < 0.02


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_flies_the_task_to_the_target(pilot, seed):
    plant = pilot.plant
    X, U, r = fly(plant, np.random.default_rng(seed), autopilot=pilot)
    T = plant.episode_steps
    assert X.shape == (T + 1, 12) and U.shape == (T, 4) and r.shape == (T,)
    err = np.linalg.norm(X[:, :3] - plant.target[:3], axis=1)
    assert err[0] > 2.0                       # starts on the ground at the origin
    assert err[-1] < 0.1                      # ... and ends at the target
    assert np.all(err[-10:] < 0.1)            # holding it for the last second
    assert plant.success_criterion.met(plant, X)   # the task's success criterion (L)
    assert err[30] < 0.01                     # within 0.01 m 3 s after take-off
    assert X[:, 2].min() > -1e-3              # never through the ground
    assert np.all(U >= plant.action_low) and np.all(U <= plant.action_high)
    np.testing.assert_allclose(r, [plant.reward(x) for x in X[1:]])
    # Ground phase: no horizontal motion to speak of until the craft is off the ground.
    low = X[:, 2] < pilot.settings.takeoff_height
    assert np.abs(X[low, :2]).max() < 0.05


def test_fly_steps_argument_and_determinism():
    plant = models.load("quadcopter")
    X, U, r = fly(plant, np.random.default_rng(3), steps=7)
    assert X.shape == (8, 12) and U.shape == (7, 4) and r.shape == (7,)
    X2, _, _ = fly(plant, np.random.default_rng(3), steps=7)
    np.testing.assert_array_equal(X, X2)


def test_reference_reward_of_both_aircraft():
    for name in AIRCRAFT:
        rewards = reference_reward(name, seeds=[0, 1])
        assert rewards.shape == (2,)
        steps = models.load(name).episode_steps
        # Measured ~35-36 of 50 (docs/aircraft_models.md); the first ~1.5 s are spent
        # more than 0.5 m from the target, where eq. (10) with w = 0.25 m gives ~0.
        assert np.all((rewards > 30) & (rewards < steps))
        np.testing.assert_array_equal(rewards, reference_reward(name, seeds=[0, 1]))


def test_autopilot_handles_a_changed_plant():
    """The design (trim + LQR) redone on a heavier helicopter flies it too (transfer
    studies vary parameters)."""
    plant = models.load("helicopter", mass=0.9)
    X, _, _ = fly(plant, np.random.default_rng(0))
    assert np.linalg.norm(X[-1, :3] - plant.target[:3]) < 0.1
    assert hover_trim(plant, plant.target[:3]).u[0] > hover_trim(
        models.load("helicopter"), plant.target[:3]).u[0]


def test_linearise_shapes():
    plant = models.load("quadcopter")
    A, B = linearise(plant, np.zeros(12), np.zeros(4))
    assert A.shape == (12, 12) and B.shape == (12, 4)


@pytest.mark.parametrize("field", ["position_weight", "max_horizontal_error"])
@pytest.mark.parametrize("value", [0.0, -1.0, float("nan")])
def test_invalid_settings_fail_early(field, value):
    with pytest.raises(ValueError, match=field):
        AutopilotSettings(**{field: value})
