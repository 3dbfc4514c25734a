"""Physics checks of the continuous mountain car against Sutton & Barto's task."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

import models
from models.plants.mountain_car import GOAL_POSITION, SUCCESS_TOLERANCE, MountainCarParams

RNG_SEED = 19980101
BOTTOM = -np.pi / 6  # valley bottom of h(x) = sin(3x)


def _run(plant: models.Plant, x0: np.ndarray, policy, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """States (steps + 1, 2) and forces (steps,) of a closed-loop run of ``policy(x)``."""
    X = [plant.reset(np.random.default_rng(RNG_SEED), x0)]
    F = []
    for _ in range(steps):
        f = policy(X[-1])
        F.append(f)
        X.append(plant.step([f]))
    return np.array(X), np.array(F)


def _full_throttle(x: np.ndarray) -> float:
    return 1.0


def _bang_bang(x: np.ndarray) -> float:
    """Energy pumping: push in the direction of motion."""
    return 1.0 if x[1] >= 0 else -1.0


def _effective_potential(x, p: MountainCarParams, f: float):
    """Potential per unit mass in S&B step units under a constant force ``f``."""
    return p.gravity / p.hill_frequency * np.sin(p.hill_frequency * x) \
        - p.thrust * p.engine_power * f * x


def _sutton_barto(x0: np.ndarray, forces: np.ndarray, p: MountainCarParams) -> np.ndarray:
    """Slow reference: S&B's per-step update (no bounds), ``dt / step_time`` steps per force.

    Returns (len(forces) + 1, 2) states in the plant's units (velocity per second).
    """
    per_control = round(p.dt / p.step_time)
    x, v = x0[0], x0[1] * p.step_time  # S&B velocity is per step
    out = [(x, v / p.step_time)]
    for f in forces:
        for _ in range(per_control):
            v = v + p.thrust * p.engine_power * f - p.gravity * np.cos(p.hill_frequency * x)
            x = x + v
        out.append((x, v / p.step_time))
    return np.array(out)


def _first_reach(X: np.ndarray) -> int | None:
    hit = np.flatnonzero(X[:, 0] >= GOAL_POSITION)
    return int(hit[0]) if hit.size else None


@pytest.mark.parametrize("power", [0.5, 1.0, 1.5])
@pytest.mark.parametrize("start", [BOTTOM, -0.5])
def test_full_throttle_cannot_climb_the_hill(power, start):
    # Under a constant force the car oscillates in the effective potential; it turns
    # back where that potential regains its starting value, well below the goal.
    plant = models.load("mountain_car", engine_power=power)
    p = plant.params
    X, _ = _run(plant, np.array([start, 0.0]), _full_throttle, 2 * plant.episode_steps)
    assert _first_reach(X) is None
    V0 = _effective_potential(start, p, 1.0)
    x_turn = brentq(lambda x: _effective_potential(x, p, 1.0) - V0, start + 1e-6, GOAL_POSITION)
    assert X[:, 0].max() <= x_turn + 1e-6
    assert X[:, 0].max() == pytest.approx(x_turn, abs=5e-3)  # sampled at 0.25 s near v = 0
    # Energy (kinetic + effective potential) is conserved to RK4 accuracy.
    V = _effective_potential(X[:, 0], p, 1.0)
    E = 0.5 * (X[:, 1] * p.step_time) ** 2 + V
    assert np.ptp(E) < 1e-5 * np.ptp(V)  # measured ~1.5e-6 of the energy exchanged


def test_bang_bang_energy_pumping_reaches_the_goal_with_power_1():
    plant = models.load("mountain_car")
    X, _ = _run(plant, np.array([BOTTOM, 0.0]), _bang_bang, plant.episode_steps)
    k = _first_reach(X)
    assert k is not None and k <= plant.episode_steps
    assert X[:k, 0].min() < -1.0  # it first had to swing far up the left hill


def test_full_throttle_reaches_the_goal_with_power_3():
    plant = models.load("mountain_car", engine_power=3.0)
    p = plant.params
    # 3 * 0.001 > 0.0025: the engine beats gravity everywhere, no swinging needed.
    assert p.thrust * p.engine_power > p.gravity
    X, _ = _run(plant, np.array([BOTTOM, 0.0]), _full_throttle, plant.episode_steps)
    k = _first_reach(X)
    assert k is not None and k <= 10
    assert np.all(np.diff(X[: k + 1, 0]) > 0)  # monotonically up the hill


@pytest.mark.parametrize("power, policy", [(1.0, _bang_bang), (3.0, _full_throttle),
                                           (1.0, _full_throttle)])
def test_agrees_with_sutton_barto_discrete_update(power, policy):
    """The RK4 ODE tracks S&B's per-step update until the goal is reached.

    S&B's update is a first-order (symplectic Euler) step of the same ODE with a 1-step
    time unit; it moves ``x`` with the *new* velocity, about half a step ahead of the
    smooth solution. The residual is that O(step_time) phase error: measured 0.029 in
    position (the pumping swing spans 1.8) and 0.0012 units/s in velocity over the 130 S&B
    steps to the goal; the position tolerance is the distance one S&B step covers at the
    peak speed (~0.06).
    """
    plant = models.load("mountain_car", engine_power=power)
    x0 = np.array([-0.5, 0.0])
    X, F = _run(plant, x0, policy, plant.episode_steps)
    k = _first_reach(X)
    horizon = plant.episode_steps if k is None else k
    ref = _sutton_barto(x0, F[:horizon], plant.params)
    pos_err = np.abs(X[: horizon + 1, 0] - ref[:, 0]).max()
    vel_err = np.abs(X[: horizon + 1, 1] - ref[:, 1]).max()
    one_step_travel = np.abs(ref[:, 1]).max() * plant.params.step_time
    assert pos_err < one_step_travel, (pos_err, one_step_travel)
    assert vel_err < 0.01, vel_err  # S&B's speed limit 0.07 per step is 1.4 per second
    # Both reach the goal (or not) at the same control step.
    assert _first_reach(ref) == k


def test_reward_measures_position_only():
    plant = models.load("mountain_car")
    w = plant.params.reward_width
    assert plant.reward(np.array([1.0, 0.7])) == pytest.approx(1.0)
    assert plant.reward(np.array([1.0 - w, 0.0])) == pytest.approx(np.exp(-0.5))
    assert plant.distance(np.array([-0.5, 0.0])) == pytest.approx(1.5)


@pytest.mark.parametrize("power, holds", [(1.0, False), (3.0, True)])
def test_holding_at_the_paper_target_needs_power_above_2_47(power, holds):
    # x = 1 lies beyond the right hill top (pi/6): staying there needs
    # f = gravity cos(3) / (thrust * power) = -2.47 / power.
    plant = models.load("mountain_car", engine_power=power)
    p = plant.params
    f_hold = p.gravity * np.cos(p.hill_frequency * 1.0) / (p.thrust * p.engine_power)
    assert f_hold == pytest.approx(-2.4750 / power, rel=1e-4)
    X, _ = _run(plant, np.array([1.0, 0.0]), lambda x: f_hold, 4)
    if holds:
        np.testing.assert_allclose(X[:, 0], 1.0, atol=1e-12)
    else:
        # f is clipped to -1: the car rolls on down into the next valley.
        assert X[-1, 0] > 1.05


def test_success_is_staying_past_the_flag_on_the_right_hill_for_the_last_second():
    """The task's success criterion (issue 23's L): within 0.5 of the target x = 1, i.e.
    past S&B's flag and short of the next valley, in the last 4 states (1 s)."""
    plant = models.load("mountain_car")
    crit = plant.success_criterion
    assert crit.hold_states(plant.dt) == 4 and crit.tolerance == SUCCESS_TOLERANCE
    assert GOAL_POSITION == plant.params.target_position - SUCCESS_TOLERANCE

    def episode(last):
        return np.array([[-0.5, 0.0]] * 37 + [[x, 0.0] for x in last])

    assert crit.met(plant, episode([0.51, 0.6, 1.0, 1.49]))
    assert not crit.met(plant, episode([0.6, 0.6, 0.6, 0.49]))      # rolled back
    assert not crit.met(plant, episode([1.2, 1.4, 1.55, 1.7]))      # over, into the valley
    assert not crit.met(plant, episode([0.3, 0.4, 0.45, 0.49]))     # short of the flag
    # the least reward of a successful episode: 4 states at distance 0.5 of width 0.25
    assert crit.least_reward(plant, 40) == pytest.approx(4 * np.exp(-2.0), rel=1e-12)


@pytest.mark.parametrize("power", [0.5, 1.0, 1.5, 3.0])
def test_every_studied_power_can_hold_the_car_past_the_flag(power):
    """At x = 0.55 (past the flag, beside the hill top pi/6) the force that holds the car
    is within the engine's range for every power the studies use, so every target task
    can meet the success criterion; the plant, started there at rest, stays put."""
    plant = models.load("mountain_car", engine_power=power)
    p = plant.params
    f_hold = p.gravity * np.cos(p.hill_frequency * 0.55) / (p.thrust * p.engine_power)
    assert abs(f_hold) <= 1.0
    X, _ = _run(plant, np.array([0.55, 0.0]), lambda x: f_hold, plant.episode_steps)
    # an unstable equilibrium: a rounding error of 1e-16 grows at most by
    # exp(sqrt(3 |sin 1.65|) * 10 s) ~ 3e7 over the episode, so 1e-6 bounds it
    np.testing.assert_allclose(X[:, 0], 0.55, atol=1e-6)
    assert plant.success_criterion.met(plant, X)


@pytest.mark.parametrize("field", ["initial_std_position", "initial_std_velocity"])
def test_an_initial_spread_whose_square_overflows_is_refused(field):
    from tk_casadi.errors import OptionError

    with pytest.raises(OptionError, match=f"{field} is too large"):
        models.load("mountain_car", **{field: 1e300})
