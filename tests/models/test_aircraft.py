"""Physics of the quadcopter and helicopter plants (paper section 5.3).

The generic plant contract (shapes, determinism, SX/MX == numeric, Jacobians) lives in
``test_contract.py``; here: hover balance, ground effect, yaw-throttle coupling, contact,
command directions and parameter validation.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

import models
from models.autopilot import hover_trim
from models.plants._aircraft import ground_effect_gain, smooth_clip01
from tk_casadi.errors import OptionError

AIRCRAFT = ("quadcopter", "helicopter")


def _xdot(plant, x, u) -> np.ndarray:
    return np.asarray(plant.dynamics(ca.DM(x), ca.DM(u)), dtype=float).reshape(-1)


def _hover_state(z: float) -> np.ndarray:
    x = np.zeros(12)
    x[2] = z
    return x


def _cheeseman_bennett(h: float, R: float) -> float:
    return 1.0 / (1.0 - (R / (4.0 * h)) ** 2)


# --------------------------------------------------------------------------- hover
def test_quadcopter_hover_throttle_from_thrust_balance():
    """Solve 4 T_max (s(c)^2 - s(0)^2) k_GE = m g by hand; the ODE must then be at rest."""
    quad = models.load("quadcopter")
    P = quad.params
    z = 1.5
    gain = _cheeseman_bennett(z + P.rotor_height, P.rotor_radius)   # cap inactive here
    s0 = float(smooth_clip01(ca.DM(0.0), P.command_smoothing))

    def excess(c):
        s = float(smooth_clip01(ca.DM(c), P.command_smoothing))
        return 4 * P.max_rotor_thrust * (s**2 - s0**2) * gain - P.mass * P.gravity

    c = brentq(excess, 0.1, 0.9, xtol=1e-14)
    # With thrust ~ c^2 a ~1 kg F450-class craft hovers near half throttle.
    assert 0.45 < c < 0.65
    xdot = _xdot(quad, _hover_state(z), [c, 0, 0, 0])
    np.testing.assert_allclose(xdot, 0.0, atol=1e-5)


def test_helicopter_hover_trim_balances_forces_and_torque():
    heli = models.load("helicopter")
    P = heli.params
    z = 1.5
    trim = hover_trim(heli, [0.0, 0.0, z])
    np.testing.assert_allclose(_xdot(heli, trim.x, trim.u), 0.0, atol=1e-9)
    throttle, _, pitch_cmd, pedal = trim.u
    # Vertical balance: tilts are small, so throttle ~ m g / (T_max k_GE).
    gain = _cheeseman_bennett(z + P.rotor_height, P.rotor_radius)
    assert throttle == pytest.approx(P.mass * P.gravity / (P.max_thrust * gain), rel=0.01)
    # Yaw balance by hand: tail thrust * tail arm = main-rotor torque Q(T_oge).
    t_oge = P.max_thrust * throttle
    torque = P.torque_linear * t_oge + P.torque_quadratic * t_oge**2
    pedal_by_hand = (P.tail_mix * t_oge - torque / P.tail_arm) / P.pedal_thrust
    assert pedal == pytest.approx(pedal_by_hand, rel=1e-9)
    # The collective-to-tail mix does not cancel the torque at hover: pedal trim needed.
    assert abs(pedal) > 0.01
    # The tail side force is balanced by rolling into it; no pitch is needed.
    assert trim.x[3] != pytest.approx(0.0, abs=1e-3)
    assert pitch_cmd == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("name", AIRCRAFT)
def test_more_throttle_climbs_less_descends(name):
    plant = models.load(name)
    trim = hover_trim(plant, [0.0, 0.0, 5.0])
    up, down = trim.u.copy(), trim.u.copy()
    up[0] += 0.05
    down[0] -= 0.05
    assert _xdot(plant, trim.x, up)[8] > 0.3
    assert _xdot(plant, trim.x, down)[8] < -0.3


@pytest.mark.parametrize("name", AIRCRAFT)
@pytest.mark.parametrize("channel, rate_index", [(1, 9), (2, 10), (3, 11)])
def test_positive_command_gives_positive_angular_acceleration(name, channel, rate_index):
    """Roll/pitch/yaw commands accelerate p/q/r positively (the documented convention)."""
    plant = models.load(name)
    trim = hover_trim(plant, [0.0, 0.0, 5.0])
    u = trim.u.copy()
    u[channel] += 0.2
    acc = _xdot(plant, trim.x, u)[9:12]
    assert acc[rate_index - 9] > 1.0
    # A command acts mainly on its own axis.
    others = np.delete(acc, rate_index - 9)
    assert np.all(np.abs(others) < 0.5 * acc[rate_index - 9])


def test_positive_pitch_moves_forward_positive_roll_moves_right():
    """Nose down (theta > 0) accelerates towards +x; right side down (phi > 0) towards -y."""
    for name in AIRCRAFT:
        plant = models.load(name)
        trim = hover_trim(plant, [0.0, 0.0, 5.0])
        x = trim.x.copy()
        x[4] += 0.1
        assert _xdot(plant, x, trim.u)[6] > 0.5
        x = trim.x.copy()
        x[3] += 0.1
        assert _xdot(plant, x, trim.u)[7] < -0.5


# -------------------------------------------------------------------- ground effect
def test_ground_effect_gain_follows_cheeseman_bennett_away_from_the_cap():
    R = 0.3
    for h in np.linspace(0.6 * R, 5 * R, 12):
        assert float(ground_effect_gain(h, R, 0.5)) == pytest.approx(
            _cheeseman_bennett(h, R), rel=2e-3)


def test_ground_effect_gain_is_finite_smooth_and_capped_down_to_and_below_the_ground():
    R, cap = 0.3, 0.5
    h = ca.SX.sym("h")
    g = ground_effect_gain(h, R, cap)
    f = ca.Function("ge", [h], [g, ca.jacobian(g, h)])
    heights = np.linspace(-1.0, 3.0, 801)
    values = np.array([[float(v) for v in f(hh)] for hh in heights])
    assert np.all(np.isfinite(values))
    assert np.all(values[:, 0] >= 1.0) and np.all(values[:, 0] <= 1.0 / (1.0 - cap) + 1e-12)
    assert np.all(values[:, 1] <= 1e-12)          # never increases with height
    # Above two rotor radii the effect is gone to within 2 %.
    assert np.all(values[heights >= 2 * R, 0] < 1.02)


@pytest.mark.parametrize("name, min_gain", [("quadcopter", 1.05), ("helicopter", 1.2)])
def test_ground_effect_raises_thrust_near_the_ground_and_vanishes_above_two_radii(name,
                                                                                 min_gain):
    plant = models.load(name)
    P = plant.params
    u = ca.DM([0.6, 0.0, 0.0, 0.0])

    def thrust(z):
        x = ca.DM(_hover_state(z))
        if name == "quadcopter":
            return float(sum(plant.rotor_thrusts(x, u)))
        return float(plant.main_rotor(x, u)[0])

    far = thrust(20.0)
    assert thrust(0.0) / far > min_gain
    z_2R = 2 * P.rotor_radius - P.rotor_height      # rotor disc two radii above ground
    assert 1.0 < thrust(z_2R) / far < 1.02
    heights = np.linspace(0.0, 3.0, 31)
    values = [thrust(z) for z in heights]
    assert np.all(np.diff(values) < 0)


@pytest.mark.parametrize("name", AIRCRAFT)
def test_ground_effect_lifts_a_craft_trimmed_for_free_air(name):
    """At the free-air hover trim, the craft accelerates upwards near the ground."""
    plant = models.load(name)
    trim = hover_trim(plant, [0.0, 0.0, 10.0])
    low = trim.x.copy()
    low[2] = 0.05                       # 5 cm up: contact force is below 1e-12 N here
    assert _xdot(plant, low, trim.u)[8] > 0.3
    assert abs(_xdot(plant, trim.x, trim.u)[8]) < 1e-9


# ----------------------------------------------------------- yaw-throttle coupling
def _heading_after_throttle_change(name: str, delta: float, steps: int = 5) -> float:
    plant = models.load(name)
    trim = hover_trim(plant, [0.0, 0.0, 10.0])
    plant.reset(np.random.default_rng(0), trim.x)
    u = trim.u.copy()
    u[0] += delta                      # throttle only: pedal / yaw command unchanged
    for _ in range(steps):
        x = plant.step(u)
    return float(x[5])


def test_helicopter_yaws_when_throttle_changes_without_pedal():
    up = _heading_after_throttle_change("helicopter", +0.1)
    down = _heading_after_throttle_change("helicopter", -0.1)
    assert abs(up) > 0.05 and abs(down) > 0.05     # rad, after 0.5 s
    assert np.sign(up) == -np.sign(down)
    # More collective -> more main-rotor torque than the mix cancels -> nose turns
    # with the torque reaction (+z for the clockwise rotor).
    assert up > 0
    # Without the throttle change the trimmed helicopter holds its heading.
    assert abs(_heading_after_throttle_change("helicopter", 0.0)) < 1e-8


def test_quadcopter_does_not_yaw_when_throttle_changes():
    for delta in (+0.1, -0.1):
        assert abs(_heading_after_throttle_change("quadcopter", delta)) < 1e-12


# ------------------------------------------------------------------------ contact
@pytest.mark.parametrize("name", AIRCRAFT)
def test_resting_on_the_ground_with_zero_throttle_stays_put(name):
    plant = models.load(name)
    plant.reset(np.random.default_rng(0), np.zeros(12))
    X = np.array([plant.step(np.zeros(4)) for _ in range(plant.episode_steps)])
    np.testing.assert_allclose(X, 0.0, atol=1e-12)
    # From a draw of the initial distribution: settles, sinks less than a millimetre.
    rng = np.random.default_rng(1)
    x0 = plant.reset(rng)
    X = np.array([plant.step(np.zeros(4)) for _ in range(plant.episode_steps)])
    assert X[:, 2].min() > -1e-3
    assert np.abs(X[-1, :2] - x0[:2]).max() < 2e-3        # friction stops the slide
    np.testing.assert_allclose(X[-1, 3:5], 0.0, atol=1e-6)  # levelled on the gear
    np.testing.assert_allclose(X[-1, 6:], 0.0, atol=1e-6)   # at rest


@pytest.mark.parametrize("name", AIRCRAFT)
def test_dropped_craft_does_not_fall_through_the_ground(name):
    plant = models.load(name)
    x0 = _hover_state(1.0)
    plant.reset(np.random.default_rng(0), x0)
    X = np.array([plant.step(np.zeros(4)) for _ in range(30)])
    # 4.4 m/s impact on a 150 rad/s spring: ~3 cm of compression at most.
    assert X[:, 2].min() > -0.04
    assert abs(X[-1, 2]) < 1e-3 and abs(X[-1, 8]) < 1e-3


@settings(max_examples=15, deadline=None, derandomize=True, database=None)
@given(z0=st.floats(0.0, 2.0), vz0=st.floats(-3.0, 1.0), vx0=st.floats(-2.0, 2.0),
       roll0=st.floats(-0.3, 0.3), throttle=st.floats(0.0, 0.3))
def test_contact_keeps_the_quadcopter_above_ground(z0, vz0, vx0, roll0, throttle):
    plant = models.load("quadcopter")
    x0 = np.zeros(12)
    x0[2], x0[8], x0[6], x0[3] = z0, vz0, vx0, roll0
    plant.reset(np.random.default_rng(0), x0)
    X = np.array([plant.step([throttle, 0, 0, 0]) for _ in range(20)])
    assert np.all(np.isfinite(X))
    assert X[:, 2].min() > -0.06


def test_contact_is_resolved_by_the_rk4_substeps():
    """Halving the RK4 step changes a sliding landing by under a millimetre (the contact
    is stable and resolved at the default 10 substeps per 0.1 s)."""
    plant = models.load("helicopter")
    x0 = _hover_state(0.5)
    x0[6] = 1.0
    fine = models.load("helicopter")
    fine.substeps = 2 * plant.substeps
    for p in (plant, fine):
        p.reset(np.random.default_rng(0), x0)
    for _ in range(10):
        a, b = plant.step([0.1, 0.1, 0, 0]), fine.step([0.1, 0.1, 0, 0])
    np.testing.assert_allclose(a, b, atol=1e-3)


@pytest.mark.parametrize("name,pitch,rate", [("quadcopter", 0.6, 1.0), ("helicopter", 1.0, 2.0)])
def test_a_flip_stops_the_plant_before_the_euler_angle_singularity(name, pitch, rate):
    """Pitched past 84 degrees the craft has flipped; integrating on through 90 degrees,
    where the ZYX kinematics divide by cos(pitch), blew a helicopter's rates up to 1e13."""
    from tk_casadi.errors import EpisodeWarning, PhysicsError
    from tk_casadi.learner import run_episode

    plant = models.load(name)
    x0 = np.zeros(12)
    x0[2], x0[4], x0[10] = 5.0, pitch, rate  # 5 m up, pitched up and pitching on
    u = np.array([0.5, 0.0, 1.0, 0.0])  # full pitch command
    plant.reset(np.random.default_rng(0), x0=x0)
    seen = []
    with pytest.raises(PhysicsError, match="flipped"):
        for _ in range(12):
            seen.append(plant.step(u)[4])
    assert seen and all(np.cos(p) >= plant.min_cos_pitch for p in seen)
    with pytest.raises(PhysicsError, match="refusing to step"):
        plant.step(u)
    # level flight is untouched, and an episode that flips ends there
    plant.reset(np.random.default_rng(0))
    assert np.all(np.isfinite(plant.step([0.5, 0.0, 0.0, 0.0])))
    plant.initial_mean, plant.initial_cov = x0, np.eye(12) * 1e-16
    with pytest.warns(EpisodeWarning, match="flipped"):
        X, U, R = run_episode(plant, np.random.default_rng(1), 20, lambda x: u)
    assert len(X) == len(seen) + 1 and len(R) == 20 and np.all(R[len(seen):] == 0)


# ------------------------------------------------------------------ bad input
@pytest.mark.parametrize("name", AIRCRAFT)
def test_nan_action_raises_plant_input_error(name):
    plant = models.load(name)
    plant.reset(np.random.default_rng(0))
    with pytest.raises(models.PlantInputError, match="throttle"):
        plant.step([np.nan, 0.0, 0.0, 0.0])


@pytest.mark.parametrize("name", AIRCRAFT)
def test_unknown_parameter_raises_type_error(name):
    with pytest.raises(TypeError, match="rotor_radius"):
        models.load(name, rotor_radius_typo=0.2)


@pytest.mark.parametrize("name", AIRCRAFT)
@pytest.mark.parametrize("field, value, error", [
    ("mass", -1.0, ValueError), ("rotor_radius", 0.0, ValueError),
    ("ground_effect_cap", 1.0, ValueError), ("gravity", float("nan"), ValueError),
    ("mass", "heavy", TypeError), ("episode_steps", 2.5, ValueError),
])
def test_invalid_parameter_values_fail_early(name, field, value, error):
    with pytest.raises(error, match=field):
        models.load(name, **{field: value})


_DISSIPATIVE = {
    "quadcopter": ("contact_damping_ratio", "ground_friction", "levelling_damping_ratio",
                   "linear_drag", "angular_drag"),
    "helicopter": ("contact_damping_ratio", "ground_friction", "levelling_damping_ratio",
                   "linear_drag", "roll_pitch_damping", "yaw_damping"),
}


@pytest.mark.parametrize("name, field", [(n, f) for n, fs in _DISSIPATIVE.items()
                                         for f in fs])
def test_negative_damping_friction_and_drag_are_refused(name, field):
    """Negative damping, friction or drag would feed energy in (the cart-pole refuses a
    negative friction the same way); zero, a loss-free craft, is allowed."""
    with pytest.raises(OptionError, match=rf"{field} must be a finite number >= 0"):
        models.load(name, **{field: -0.1})
    assert getattr(models.load(name, **{field: 0.0}).params, field) == 0.0


def test_parameters_reach_the_dynamics():
    """A heavier craft at the default hover throttle sinks: mass is not hard-coded."""
    quad = models.load("quadcopter")
    heavy = models.load("quadcopter", mass=1.5)
    trim = hover_trim(quad, [0.0, 0.0, 5.0])
    assert _xdot(heavy, trim.x, trim.u)[8] == pytest.approx(
        quad.params.gravity * (1 / 1.5 - 1), rel=1e-9)


@pytest.mark.parametrize("name", AIRCRAFT)
def test_the_ground_is_a_state_limit_reached_by_a_crash_not_by_resting(name):
    """Resting on the gear (z = 0, the contact spring compressed 0.44 mm) is inside
    ``z >= -0.01 m``; falling from 2 m with the rotor off (6.3 m/s at touchdown) compresses
    the spring by 1.6-2.4 cm within a step, whose end state is back near z = 0: one
    "ground" event, found at the RK4 sub-steps; a fall from 0.25 m (2.2 m/s) is none."""
    plant = models.load(name)
    (limit,) = plant.state_limits
    assert (limit.index, limit.lower, limit.upper, limit.name) == (2, -0.01, np.inf, "ground")
    rng = np.random.default_rng(0)
    plant.reset(rng, x0=_hover_state(0.0))
    for _ in range(10):
        plant.step(np.zeros(4))
    assert plant.events == []
    plant.reset(rng, x0=_hover_state(2.0))
    zs = [plant.step(np.zeros(4))[2] for _ in range(12)]
    assert min(zs) > -0.01  # the control-step states never show the impact
    assert [e.kind for e in plant.events] == ["ground"]
    assert "below the ground limit" in plant.events[0].detail
    plant.reset(rng, x0=_hover_state(0.25))  # 2.2 m/s: a firm landing, no event
    for _ in range(8):
        plant.step(np.zeros(4))
    assert plant.events == []


@pytest.mark.parametrize("name", AIRCRAFT)
def test_the_sub_step_integration_is_the_step_function_bit_for_bit(name):
    plant = models.load(name)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = _hover_state(rng.uniform(-0.01, 2.0)) + 0.05 * rng.standard_normal(12)
        u = rng.uniform(plant.action_low, plant.action_high)
        x_next, zs = plant.substep_function(x, u)
        np.testing.assert_array_equal(np.asarray(x_next).ravel(),
                                      np.asarray(plant.step_function(x, u)).ravel())
        assert np.asarray(zs).size == plant.substeps
        assert np.asarray(zs).ravel()[-1] == np.asarray(x_next).ravel()[2]
