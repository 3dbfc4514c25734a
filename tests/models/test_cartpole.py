"""Physics checks of the cart-pole plants (symbolic ODE and dm-control MuJoCo model)."""

from __future__ import annotations

import re

import numpy as np
import pytest

import models
from models.plants.cartpole import CartPoleMujoco, CartPoleParams, cartpole_energy
from tk_casadi.errors import OptionError
from tk_casadi.plant import StateLimit

RNG_SEED = 20160501


def _trajectory(plant: models.Plant, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """(len(U) + 1, 4) states from ``x0`` under the open-loop actions ``U`` (T, 1)."""
    X = [plant.reset(np.random.default_rng(RNG_SEED), x0)]
    X.extend(plant.step(u) for u in U)
    return np.array(X)


def _free_swing(x0: np.ndarray, substeps: int, steps: int = 20) -> np.ndarray:
    """Unforced, frictionless symbolic cart-pole: (steps + 1, 4) states over steps * 0.1 s."""
    plant = models.load("cartpole_symbolic", friction=0.0, substeps=substeps)
    return _trajectory(plant, x0, np.zeros((steps, 1)))


def _order(h: np.ndarray, err: np.ndarray) -> float:
    """Least-squares slope of log(err) against log(h)."""
    return float(np.polyfit(np.log(h), np.log(err), 1)[0])


# ----------------------------------------------------------------- conventions
def test_distance_is_the_geometric_tip_distance():
    plant = models.load("cartpole_symbolic")
    l = plant.params.pole_length
    rng = np.random.default_rng(RNG_SEED)
    for _ in range(20):
        x = rng.normal(scale=[1.0, 1.0, 3.0, 3.0])
        tip = np.array([x[0] + l * np.sin(x[2]), -l * np.cos(x[2])])
        target_tip = np.array([0.0, l])
        assert plant.distance(x) == pytest.approx(np.linalg.norm(tip - target_tip), abs=1e-12)
        # The paper's closed form of d^2 (section 5.1) is the same quantity.
        d2_paper = x[0] ** 2 + 2 * x[0] * l * np.sin(x[2]) + 2 * l**2 + 2 * l**2 * np.cos(x[2])
        assert plant.distance(x) ** 2 == pytest.approx(d2_paper, abs=1e-12)
    hanging = np.zeros(4)
    assert plant.distance(hanging) == pytest.approx(2 * l)
    assert plant.reward(hanging) == pytest.approx(np.exp(-0.5 * (2 * l / 0.25) ** 2))


@pytest.mark.parametrize("name", ["cartpole_symbolic", "cartpole"])
def test_hanging_and_upright_are_equilibria(name):
    plant = models.load(name)
    for theta in (0.0, np.pi):
        x0 = np.array([0.3, 0.0, theta, 0.0])
        X = _trajectory(plant, x0, np.zeros((5, 1)))
        np.testing.assert_allclose(X, np.tile(x0, (6, 1)), atol=1e-12)


@pytest.mark.parametrize("name", ["cartpole_symbolic", "cartpole"])
def test_positive_force_accelerates_cart_right_and_swings_pole_back(name):
    plant = models.load(name)
    x1 = _trajectory(plant, np.zeros(4), np.ones((1, 1)))[1]
    assert x1[0] > 0 and x1[1] > 0  # cart pushed towards +x
    assert x1[2] < 0 and x1[3] < 0  # hanging pole lags behind: tip swings towards -x


def test_friction_dissipates_energy():
    plant = models.load("cartpole_symbolic")
    X = _trajectory(plant, np.array([0.0, 1.0, 1.0, 0.0]), np.zeros((20, 1)))
    E = cartpole_energy(X, plant.params)
    assert np.all(np.diff(E) < 0)


# -------------------------------------------------- energy and RK4 convergence
def test_frictionless_unforced_cartpole_conserves_energy():
    # A large swing (pole beyond horizontal, cart moving) at the default 10 RK4 steps
    # per 0.1 s: RK4 is not symplectic, so energy drifts by O(h^4), here < 1e-5 relative.
    x0 = np.array([0.0, 0.5, 2.0, 1.0])
    X = _free_swing(x0, substeps=10, steps=40)
    E = cartpole_energy(X, models.default_params("cartpole_symbolic"))
    scale = np.abs(E).max()
    assert np.abs(E - E[0]).max() < 1e-5 * scale
    assert np.ptp(X[:, 2]) > 1.0  # the pole really swings


def test_rk4_state_error_converges_at_fourth_order():
    # Error at t = 2 s against a 512-substep reference; h = 0.1 / substeps.
    x0 = np.array([0.0, 0.0, 1.0, 0.0])
    reference = _free_swing(x0, substeps=512)[-1]
    substeps = np.array([8, 16, 32, 64])
    err = np.array([np.abs(_free_swing(x0, s)[-1] - reference).max() for s in substeps])
    slope = _order(0.1 / substeps, err)
    assert slope == pytest.approx(4.0, abs=0.2), (slope, err)


def test_rk4_energy_error_converges_at_fourth_order():
    # The energy error's h^4 coefficient is small, so the observed slope approaches 4 from
    # above (local slopes ~4.4 -> 4.2 here); fit over the finer step sizes.
    x0 = np.array([0.0, 0.0, 1.0, 0.0])
    p = models.default_params("cartpole_symbolic")
    E0 = cartpole_energy(x0, p)
    substeps = np.array([16, 32, 64, 128])
    err = np.array([abs(cartpole_energy(_free_swing(x0, s)[-1], p) - E0) for s in substeps])
    slope = _order(0.1 / substeps, err)
    assert slope == pytest.approx(4.0, abs=0.4), (slope, err)
    assert np.all(np.diff(err) < 0)


# ---------------------------------------------- dm-control vs hand-derived ODE
def test_mjcf_edits_reach_the_mujoco_model():
    p = CartPoleParams(pole_mass=1.5, pole_length=0.8, cart_mass=0.7, friction=0.2,
                       max_force=12.0)
    plant = CartPoleMujoco(p)
    model = plant.physics.named.model
    assert model.body_mass["pole_1"] == pytest.approx(1.5)
    assert model.body_mass["cart"] == pytest.approx(0.7)
    np.testing.assert_allclose(model.body_ipos["pole_1"], [0, 0, 0.4])
    np.testing.assert_allclose(model.body_inertia["pole_1"][:2], 1.5 * 0.8**2 / 12)
    assert model.dof_damping["slider"] == pytest.approx(0.2)
    assert model.dof_damping["hinge_1"] == 0.0
    assert not model.jnt_limited["slider"]
    assert model.actuator_gear["slide"][0] == pytest.approx(12.0)
    assert plant.physics.model.opt.timestep == pytest.approx(0.01)
    np.testing.assert_allclose(plant.physics.model.opt.gravity, [0, 0, -9.82])


def test_state_mapping_round_trips_through_mujoco():
    plant = models.load("cartpole")
    x = np.array([0.4, -0.3, 2.5, 1.7])
    plant.reset(np.random.default_rng(RNG_SEED), x)
    np.testing.assert_allclose(plant.state, x, atol=1e-15)
    # Hanging down (theta = 0) is MuJoCo's hinge angle pi; the tip is below the pivot.
    plant.reset(np.random.default_rng(RNG_SEED), np.zeros(4))
    physics = plant.physics
    assert physics.named.data.qpos["hinge_1"] == pytest.approx(np.pi)
    com = physics.named.data.xipos["pole_1"]
    pivot = physics.named.data.xpos["cart"]
    assert com[2] - pivot[2] == pytest.approx(-plant.params.pole_length / 2)


@pytest.mark.parametrize("overrides", [
    {},
    {"pole_mass": 2.0},
    {"pole_mass": 0.25, "pole_length": 1.0, "friction": 0.0},
])
def test_dm_control_and_symbolic_cartpole_agree(overrides):
    """1 s of open-loop simulation (a 1 Hz sinusoidal force) from near hanging.

    Both plants integrate the same rigid-body equations with classical RK4 at the same
    0.01 s step (MuJoCo's suite timestep; 10 substeps of the symbolic plant), MuJoCo's
    slider is contact-free and unlimited, its hinge undamped, the pole a uniform rod.
    The residual is therefore floating-point round-off (measured ~5e-15 on a swing of
    ~8 rad/s); the tolerance 1e-9 leaves room for round-off growth but would catch any
    modelling difference (measured: the suite's 2e-6 hinge damping alone gives 1.2e-4,
    gravity 9.81 instead of 9.82 gives 2e-2, the suite's capsule inertia with a 0.5 kg
    mass gives 1.0).
    """
    sym = models.load("cartpole_symbolic", **overrides)
    mjc = models.load("cartpole", **overrides)
    t = np.arange(10) * sym.dt
    U = 0.8 * np.sin(2 * np.pi * t)[:, None]
    x0 = np.array([0.0, 0.0, 0.1, 0.0])
    X_sym, X_mjc = _trajectory(sym, x0, U), _trajectory(mjc, x0, U)
    assert np.ptp(X_sym[:, 2]) > 0.5  # the pole swings substantially
    np.testing.assert_allclose(X_mjc, X_sym, rtol=0, atol=1e-9)


def test_dm_control_cartpole_differs_when_parameters_differ():
    # The agreement above is not vacuous: a 2x heavier pole in MuJoCo changes the
    # trajectory far beyond the tolerance.
    t = np.arange(10) * 0.1
    U = 0.8 * np.sin(2 * np.pi * t)[:, None]
    x0 = np.array([0.0, 0.0, 0.1, 0.0])
    X_sym = _trajectory(models.load("cartpole_symbolic"), x0, U)
    X_mjc = _trajectory(models.load("cartpole", pole_mass=1.0), x0, U)
    assert np.abs(X_mjc - X_sym).max() > 1e-2


def test_physics_error_is_raised_and_the_plant_refuses_to_step_until_reset():
    """dm-control resets its simulator (to the upright pole, reward 1) after a physics
    error: the plant must raise, name the state and action, and refuse to step again, so
    that the reset state is never recorded as a transition."""
    from tk_casadi.errors import PhysicsError

    plant = models.load("cartpole")
    rng = np.random.default_rng(0)
    plant.reset(rng, x0=[0.0, 0.0, 0.0, 1e3])
    with pytest.raises(PhysicsError, match=r"state \[.*1000.*\] with action \[0\.\]"):
        plant.step([0.0])
    with pytest.raises(PhysicsError, match="refusing to step"):
        plant.step([0.0])
    x0 = plant.reset(rng)
    x1 = plant.step([0.0])
    assert np.all(np.isfinite(x1)) and not np.allclose(x1, [0.0, 0.0, np.pi, 0.0])
    assert abs(x1[2] - x0[2]) < 0.5  # it moved from where it was put, not to the goal


def test_non_finite_state_also_stops_the_plant():
    from tk_casadi.errors import NonFiniteStateError, PhysicsError

    plant = models.load("cartpole_symbolic")
    plant.reset(np.random.default_rng(0), x0=[0.0, 1e300, 0.0, 1e300])
    with pytest.raises(NonFiniteStateError):
        for _ in range(5):
            plant.step([1.0])
    with pytest.raises(PhysicsError, match="refusing to step"):
        plant.step([0.0])


@pytest.mark.parametrize("name", ["cartpole", "cartpole_symbolic"])
@pytest.mark.parametrize("field, value, message", [
    ("initial_std", 1e300, "initial_std is too large"),
    ("initial_std", 1e155, "initial_std is too large"),
    ("pole_length", 1e300, "pole_mass * pole_length**2"),
    ("pole_length", 1e155, "pole_mass * pole_length**2"),
])
def test_parameters_whose_derived_quantities_overflow_are_refused(name, field, value,
                                                                  message):
    """``initial_std**2`` and the pole's inertia ``m l^2 / 12`` raised OverflowError."""
    with pytest.raises(OptionError, match=re.escape(message)):
        models.load(name, **{field: value})


@pytest.mark.parametrize("field, value", [("cart_mass", 1e-300), ("pole_length", 1e-300)])
def test_parameters_mujoco_refuses_are_an_option_error(field, value):
    """MuJoCo's own refusal (masses below its minimum, a zero-length pole geometry)."""
    with pytest.raises(OptionError, match=rf"cartpole: MuJoCo refuses.*{field}"):
        models.load("cartpole", **{field: value})


# ------------------------------------------------------------------ the rail (track_limit)
def test_track_limit_puts_the_rail_into_the_mujoco_model():
    plant = models.load("cartpole", track_limit=0.5)
    model = plant.physics.named.model
    assert model.jnt_limited["slider"]
    np.testing.assert_allclose(model.jnt_range["slider"], [-0.5, 0.5])
    np.testing.assert_allclose(model.jnt_solref["slider"], [0.08, 1.0])  # the suite's
    assert plant.state_limits == (StateLimit(0, -0.5, 0.5, "track_limit"),)
    assert models.load("cartpole").state_limits == ()


def test_hitting_the_rail_is_an_event_and_the_rail_stops_the_cart():
    """Full force to the right: the free cart passes x = 0.5 within 0.3 s and keeps going;
    on the rail it is stopped near 0.5 (the soft limit lets it overshoot by a few cm), and
    every step in which it is beyond the end is one event."""
    free, railed = models.load("cartpole"), models.load("cartpole", track_limit=0.5)
    rng = np.random.default_rng(0)
    xs_free, xs = [], []
    free.reset(rng, x0=np.zeros(4))
    railed.reset(rng, x0=np.zeros(4))
    for _ in range(15):
        xs_free.append(free.step(np.array([1.0]))[0])
        xs.append(railed.step(np.array([1.0]))[0])
    assert max(xs_free) > 1.0
    assert 0.5 < max(xs) < 0.6 and xs[-1] < 0.52
    steps = [e.step for e in railed.events]
    assert steps and all(e.kind == "track_limit" for e in railed.events)
    assert steps == sorted(set(steps))  # one event per step at most
    # the first event is the first step whose sub-steps went past the end
    first = next(i for i, x in enumerate(xs) if x > 0.5) + 1
    assert steps[0] <= first
    assert "beyond the track limit 0.5 m" in railed.events[0].detail
    railed.reset(rng, x0=np.zeros(4))
    assert railed.events == []


def test_the_rail_changes_nothing_until_the_cart_reaches_it():
    free, railed = models.load("cartpole"), models.load("cartpole", track_limit=0.5)
    rng = np.random.default_rng(1)
    x0 = np.array([0.0, 0.0, 0.3, 0.0])
    free.reset(rng, x0=x0)
    railed.reset(rng, x0=x0)
    for u in np.linspace(-0.3, 0.3, 10):
        np.testing.assert_array_equal(free.step(np.array([u])), railed.step(np.array([u])))
    assert railed.events == []


def test_the_symbolic_cartpole_refuses_a_rail_and_bad_limits_are_refused():
    from tk_casadi.errors import OptionError

    with pytest.raises(OptionError, match="only the MuJoCo plant"):
        models.load("cartpole_symbolic", track_limit=0.5)
    with pytest.raises(OptionError, match="track_limit"):
        CartPoleParams(track_limit=-1.0)


def test_params_identity_leaves_out_the_rail_at_its_default():
    """Result files written before track_limit existed keep their configuration hashes."""
    import dataclasses

    from tk_casadi.plant import params_identity

    d = params_identity(CartPoleParams())
    assert "track_limit" not in d and len(d) == len(dataclasses.fields(CartPoleParams)) - 1
    assert models.load("cartpole", **d).params == CartPoleParams()
    railed = params_identity(CartPoleParams(track_limit=0.5))
    assert railed["track_limit"] == 0.5
    assert models.load("cartpole", **railed).params.track_limit == 0.5
