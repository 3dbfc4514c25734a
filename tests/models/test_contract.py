"""The contract every registered plant satisfies (modelled on dm_control's suite_test.py).

Parametrised over :func:`models.registered`, so a new plant is tested as soon as it is
listed in ``models/plants/__init__.py``. Hand-derived plants (:class:`SymbolicPlant`)
additionally get symbolic == numeric and Jacobian == finite-difference checks.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import brentq

import models
from models.base import PlantInputError, SymbolicPlant, augment_angles, rk4_step
from tk_casadi.errors import PhysicsError
from tk_casadi.plant import SuccessCriterion, episode_success, success_criterion

NAMES = models.registered()
SYMBOLIC = tuple(n for n in NAMES if isinstance(models.load(n), SymbolicPlant))

# Short rollouts keep the whole module fast; a full episode is run once per plant.
N_RANDOM_STEPS = 15


def _random_actions(plant: models.Plant, rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, F) actions drawn uniformly in the plant's action box."""
    return rng.uniform(plant.action_low, plant.action_high, size=(n, plant.action_dim))


def _rollout(plant: models.Plant, seed: int, n: int) -> np.ndarray:
    """(n + 1, D) states of a rollout with random actions, all randomness from ``seed``;
    fewer when the plant fails on the way (random actions flip a quadcopter)."""
    rng = np.random.default_rng(seed)
    X = [plant.reset(rng)]
    for u in _random_actions(plant, rng, n):
        try:
            X.append(plant.step(u))
        except PhysicsError:
            break
    return np.array(X)


#: the parameter each plant's transfer tasks vary (paper section 5)
TRANSFER_PARAMETER = {"cartpole": "pole_mass", "cartpole_symbolic": "pole_mass",
                      "mountain_car": "engine_power", "quadcopter": "mass",
                      "helicopter": "mass", "gymnasium:Pendulum-v1": "m",
                      "pendulum_ode": "m"}


def test_some_plants_are_registered():
    assert {"cartpole", "cartpole_symbolic", "mountain_car"} <= set(NAMES)
    assert SYMBOLIC, "at least one hand-derived plant is expected"


@pytest.mark.parametrize("name", NAMES)
class TestEveryPlant:
    def test_shapes_and_bounds(self, name):
        plant = models.load(name)
        D, F = plant.state_dim, plant.action_dim
        assert D == len(plant.state_names) >= 1 and F == len(plant.action_names) >= 1
        assert plant.action_low.shape == plant.action_high.shape == (F,)
        assert np.all(plant.action_low < plant.action_high)
        assert plant.initial_mean.shape == plant.target.shape == (D,)
        assert plant.initial_cov.shape == (D, D)
        np.testing.assert_array_equal(plant.initial_cov, plant.initial_cov.T)
        assert np.linalg.eigvalsh(plant.initial_cov).min() >= 0
        assert plant.dt > 0 and isinstance(plant.episode_steps, int) and plant.episode_steps > 0
        assert all(0 <= i < D for i in plant.angle_indices)
        assert len(set(plant.angle_indices)) == len(plant.angle_indices)
        A = len(plant.angle_indices)
        assert plant.reward_spec.C.shape[1] == D + 2 * A
        assert plant.reward_spec.W.shape == (D + 2 * A, D + 2 * A)
        assert dataclasses.is_dataclass(plant.params)
        assert plant.params == models.default_params(name)

    def test_state_before_reset_raises(self, name):
        plant = models.load(name)
        with pytest.raises(RuntimeError):
            _ = plant.state
        with pytest.raises(RuntimeError):
            plant.step(plant.action_low)

    def test_reset_needs_a_generator(self, name):
        plant = models.load(name)
        with pytest.raises(TypeError):
            plant.reset(0)

    def test_episode_outputs_are_finite_and_rewards_in_unit_interval(self, name):
        plant = models.load(name)
        X = _rollout(plant, seed=1, n=plant.episode_steps)
        assert X.shape == (plant.episode_steps + 1, plant.state_dim)
        assert np.all(np.isfinite(X))
        r = np.array([plant.reward(x) for x in X])
        assert np.all((r >= 0) & (r <= 1))
        np.testing.assert_array_equal(plant.state, X[-1])

    def test_reward_is_one_at_target_and_decreases_away(self, name):
        plant = models.load(name)
        assert plant.distance(plant.target) == pytest.approx(0.0, abs=1e-12)
        assert plant.reward(plant.target) == pytest.approx(1.0, abs=1e-12)
        # Moving along the direction the reward measures lowers it.
        z_dir = plant.reward_spec.C[0]
        i = int(np.argmax(np.abs(z_dir[: plant.state_dim])))
        away = plant.target.copy()
        away[i] += plant.reward_spec.width
        assert plant.reward(away) < 1.0

    def test_reward_matches_saturating_formula(self, name):
        plant = models.load(name)
        x = _rollout(plant, seed=2, n=5)[-1]
        z = augment_angles(x, plant.angle_indices)
        zt = augment_angles(plant.target, plant.angle_indices)
        expected = np.exp(-0.5 * (z - zt) @ plant.reward_spec.W @ (z - zt))
        assert plant.reward(x) == pytest.approx(expected, rel=1e-12, abs=1e-300)

    def test_states_a_success_criterion_on_the_reward_distance(self, name):
        """Every plant states when an episode did the task (issue 23's L): the reward's
        distance below a tolerance in every state of the last second, and the least
        reward such an episode earns, checked against the plant's own reward."""
        plant = models.load(name)
        crit = success_criterion(plant)
        assert isinstance(crit, SuccessCriterion) and crit.description
        h = crit.hold_states(plant.dt)
        assert h == round(1.0 / plant.dt) and h <= plant.episode_steps

        def at(d):  # a state at distance d from the target, moving the first entry
            # (linear in d for a position; a chord for an angle, solved for)
            def moved(s):
                x = np.array(plant.target, dtype=float)
                x[0] += s
                return x

            s = brentq(lambda s: plant.distance(moved(s)) - d, 0.0, 3.0 * d, xtol=1e-15)
            return moved(s)

        tol = crit.tolerance
        assert plant.distance(at(0.5 * tol)) == pytest.approx(0.5 * tol, rel=1e-12)
        steps = plant.episode_steps
        far = np.asarray(plant.initial_mean, dtype=float)   # where every task starts
        assert plant.distance(far) > 2 * tol
        states = np.array([far] * (steps + 1 - h) + [at(0.99 * tol)] * h)
        assert crit.met(plant, states) and episode_success(plant, states, steps)
        late = states.copy()
        late[-1] = at(1.01 * tol)
        assert not crit.met(plant, late)
        early = states.copy()
        early[-h - 1] = at(1.01 * tol)                 # before the last second: not tested
        assert crit.met(plant, early)
        assert episode_success(plant, states[:-1], steps) is False   # stopped early
        # the success level: the rewards of the tested states at the tolerance itself
        edge = sum(plant.reward(at(tol)) for _ in range(h))
        assert crit.least_reward(plant, steps) == pytest.approx(edge, rel=1e-12)
        assert sum(plant.reward(x) for x in states[1:]) > crit.least_reward(plant, steps)
        assert crit.least_reward(plant, h - 1) == pytest.approx(edge * (h - 1) / h)

    def test_seeded_determinism(self, name):
        X1 = _rollout(models.load(name), seed=3, n=N_RANDOM_STEPS)
        X2 = _rollout(models.load(name), seed=3, n=N_RANDOM_STEPS)
        np.testing.assert_array_equal(X1, X2)
        # The same plant object reset again reproduces the trajectory too.
        plant = models.load(name)
        _rollout(plant, seed=4, n=3)
        np.testing.assert_array_equal(_rollout(plant, seed=3, n=N_RANDOM_STEPS), X1)
        # A different seed gives a different trajectory (the seed is actually used).
        assert not np.array_equal(_rollout(plant, seed=5, n=N_RANDOM_STEPS), X1)

    def test_out_of_range_actions_are_clipped(self, name):
        plant = models.load(name)
        rng = np.random.default_rng(6)
        x0 = plant.sample_initial_state(rng)
        span = plant.action_high - plant.action_low
        for bound, beyond in ((plant.action_high, plant.action_high + 3 * span),
                              (plant.action_low, plant.action_low - 3 * span)):
            plant.reset(rng, x0)
            x_bound = plant.step(bound)
            plant.reset(rng, x0)
            x_beyond = plant.step(beyond)
            np.testing.assert_array_equal(x_beyond, x_bound)
        np.testing.assert_array_equal(plant.clip_action(plant.action_high + span),
                                      plant.action_high)

    @pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
    def test_non_finite_action_raises(self, name, bad):
        plant = models.load(name)
        x0 = plant.reset(np.random.default_rng(7))
        u = plant.action_low.copy()
        u[-1] = bad
        with pytest.raises(PlantInputError, match=plant.action_names[-1]):
            plant.step(u)
        np.testing.assert_array_equal(plant.state, x0)  # the failed step changed nothing

    def test_wrong_shapes_raise(self, name):
        plant = models.load(name)
        rng = np.random.default_rng(8)
        with pytest.raises(PlantInputError):
            plant.reset(rng, np.zeros(plant.state_dim + 1))
        with pytest.raises(PlantInputError):
            plant.reset(rng, np.full(plant.state_dim, np.nan))
        plant.reset(rng)
        with pytest.raises(PlantInputError):
            plant.step(np.zeros(plant.action_dim + 1))

    def test_unknown_parameter_is_a_type_error_naming_valid_fields(self, name):
        fields = [f.name for f in dataclasses.fields(models.default_params(name))]
        with pytest.raises(TypeError, match="not_a_parameter") as info:
            models.load(name, not_a_parameter=1.0)
        for field in fields:
            assert field in str(info.value)

    def test_parameter_override_reaches_the_dynamics(self, name):
        """The physical parameter a transfer study varies changes the simulated motion
        (not only the stored dataclass): same state, same action, another next state."""
        field = TRANSFER_PARAMETER[name]
        value = getattr(models.default_params(name), field) * 2.0
        changed = models.load(name, **{field: value})
        assert getattr(changed.params, field) == value
        base = models.load(name)
        rng = np.random.default_rng(3)
        x0 = base.sample_initial_state(rng)
        u = (base.action_low + 3 * base.action_high) / 4
        steps = []
        for plant in (base, changed):
            plant.reset(np.random.default_rng(0), x0)
            for _ in range(3):
                x = plant.step(u)
            steps.append(x)
        assert np.max(np.abs(steps[0] - steps[1])) > 1e-6, (field, steps)


def _probe_points(plant: SymbolicPlant, seed: int, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` (x, u) pairs spread around the initial distribution and the target."""
    rng = np.random.default_rng(seed)
    pts = []
    for k in range(n):
        centre = plant.initial_mean if k % 2 == 0 else plant.target
        x = centre + rng.normal(scale=0.5, size=plant.state_dim)
        u = rng.uniform(plant.action_low, plant.action_high)
        pts.append((x, u))
    return pts


def _numeric_step(plant: SymbolicPlant, x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """RK4 written out in NumPy, calling ``dynamics`` on plain numbers (DM), no symbols."""
    def f(xx):
        return np.asarray(plant.dynamics(ca.DM(xx), ca.DM(u)), dtype=float).reshape(-1)

    h = plant.dt / plant.substeps
    for _ in range(plant.substeps):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


@pytest.mark.parametrize("name", SYMBOLIC)
class TestSymbolicPlant:
    def test_sx_mx_and_numeric_dynamics_agree(self, name):
        plant = models.load(name)
        xs, us = ca.MX.sym("x", plant.state_dim), ca.MX.sym("u", plant.action_dim)
        dyn_mx = ca.Function("dyn_mx", [xs, us], [plant.dynamics(xs, us)])
        step_mx = ca.Function("step_mx", [xs, us], [plant._discrete(xs, us)])
        for x, u in _probe_points(plant, seed=10, n=6):
            numeric = np.asarray(plant.dynamics(ca.DM(x), ca.DM(u)), dtype=float).reshape(-1)
            sx = np.asarray(plant.dynamics_function(x, u)).reshape(-1)
            mx = np.asarray(dyn_mx(x, u)).reshape(-1)
            assert np.all(np.isfinite(numeric))
            np.testing.assert_allclose(sx, numeric, rtol=1e-13, atol=1e-13)
            np.testing.assert_allclose(mx, numeric, rtol=1e-13, atol=1e-13)

            step_num = _numeric_step(plant, x, u)
            step_sx = np.asarray(plant.step_function(x, u)).reshape(-1)
            step_mxv = np.asarray(step_mx(x, u)).reshape(-1)
            np.testing.assert_allclose(step_sx, step_num, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(step_mxv, step_num, rtol=1e-12, atol=1e-12)

    def test_step_uses_step_function(self, name):
        plant = models.load(name)
        rng = np.random.default_rng(11)
        x0 = plant.reset(rng)
        u = _random_actions(plant, rng, 1)[0]
        x1 = plant.step(u)
        np.testing.assert_allclose(x1, _numeric_step(plant, x0, u), rtol=1e-12, atol=1e-12)
        # rk4_step from models.base gives the same discrete map.
        direct = rk4_step(plant.dynamics_function, ca.DM(x0), ca.DM(u),
                          plant.dt / plant.substeps, plant.substeps)
        np.testing.assert_allclose(x1, np.asarray(direct).reshape(-1), rtol=1e-12, atol=1e-12)

    def test_jacobian_matches_central_differences(self, name):
        plant = models.load(name)
        D, F = plant.state_dim, plant.action_dim
        xs, us = ca.SX.sym("x", D), ca.SX.sym("u", F)
        x_next = plant.step_function(xs, us)
        jac = ca.Function("step_jacobians", [xs, us],
                          [ca.jacobian(x_next, xs), ca.jacobian(x_next, us)])
        step = plant.step_function
        eps = 1e-6
        for x, u in _probe_points(plant, seed=12, n=4):
            Jx, Ju = (np.asarray(J) for J in jac(x, u))
            fd_x = np.column_stack([
                (np.asarray(step(x + eps * e, u)) - np.asarray(step(x - eps * e, u))).ravel()
                / (2 * eps) for e in np.eye(D)])
            fd_u = np.column_stack([
                (np.asarray(step(x, u + eps * e)) - np.asarray(step(x, u - eps * e))).ravel()
                / (2 * eps) for e in np.eye(F)])
            scale = max(1.0, np.abs(Jx).max(), np.abs(Ju).max())
            np.testing.assert_allclose(Jx, fd_x, rtol=1e-6, atol=1e-6 * scale)
            np.testing.assert_allclose(Ju, fd_u, rtol=1e-6, atol=1e-6 * scale)
            assert np.abs(Jx - np.eye(D)).max() > 0  # the map is not the identity
