"""models.ode.ODEPlant: closed forms, a hand-derived plant rewritten as an ODE, bad inputs."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

import models
from models.ode import ODEPlant
from models.plants.cartpole import cartpole_ode
from models.plants.mountain_car import mountain_car_ode
from tk_casadi.errors import DataError, OptionError, OptionTypeError
from tk_casadi.plant import SaturatingReward

#: a damped two-mass chain (stiff enough that RK4's truncation error is visible)
A = np.array([[0.0, 1.0, 0.0, 0.0],
              [-20.0, -0.5, 10.0, 0.0],
              [0.0, 0.0, 0.0, 1.0],
              [10.0, 0.0, -10.0, -0.2]])
B = np.array([[0.0], [1.0], [0.0], [0.5]])


def linear_plant(dt=0.1, substeps=10, integrator="rk4", mx=False) -> ODEPlant:
    sym = ca.MX if mx else ca.SX
    x, u = sym.sym("x", 4), sym.sym("u", 1)
    f = ca.Function("lin", [x, u], [ca.mtimes(A, x) + ca.mtimes(B, u)])
    return ODEPlant(f, dt, action_low=[-1.0], action_high=[1.0], initial_mean=np.zeros(4),
                    initial_cov=0.01 * np.eye(4), target=np.zeros(4), substeps=substeps,
                    integrator=integrator)


def augmented(dt: float) -> np.ndarray:
    """``[[A, B], [0, 0]] dt``: the constant action as a fifth state."""
    M = np.zeros((5, 5))
    M[:4, :4], M[:4, 4:] = A, B
    return M * dt


def taylor4(M: np.ndarray) -> np.ndarray:
    """``I + M + M^2/2 + M^3/6 + M^4/24``: what one RK4 step is on a linear system."""
    out, term = np.eye(len(M)), np.eye(len(M))
    for k in range(1, 5):
        term = term @ M / k
        out = out + term
    return out


POINTS = [(np.array([0.3, -0.2, 0.1, 0.5]), np.array([0.7])),
          (np.array([-1.0, 0.0, 0.4, -0.3]), np.array([-0.2])),
          (np.zeros(4), np.array([1.0]))]


@pytest.mark.parametrize("x, u", POINTS)
def test_rk4_is_the_fourth_order_taylor_polynomial_of_the_matrix_exponential(x, u):
    """On a linear system RK4 is exactly ``T4(h M)^n``: equal to rounding (the floor: a
    few ulps of the 5x5 products, ~1e-15 relative); and within the Taylor remainder bound
    of ``expm(dt M)`` (which is loose: the measured errors are 1e-9 to 1e-7 of ~5e-4)."""
    dt, n = 0.1, 10
    plant = linear_plant(dt, n)
    plant.reset(np.random.default_rng(0), x0=x)
    got = plant.step(u)
    z = np.concatenate([x, u])
    poly = np.linalg.matrix_power(taylor4(augmented(dt / n)), n) @ z
    np.testing.assert_allclose(got, poly[:4], rtol=0, atol=1e-14 * max(1.0, np.abs(z).max()))
    exact = scipy.linalg.expm(augmented(dt)) @ z
    # E^n - T^n = sum_k E^(n-1-k) (E - T) T^k, ||E - T|| <= ||hM||^5 / 120 e^||hM||
    h = np.linalg.norm(augmented(dt / n), 2)
    growth = max(np.linalg.norm(scipy.linalg.expm(augmented(dt / n)), 2),
                 np.linalg.norm(taylor4(augmented(dt / n)), 2))
    bound = n * growth ** (n - 1) * h**5 / 120 * math.exp(h) * np.linalg.norm(z)
    err = np.linalg.norm(got - exact[:4])
    assert 0 < err <= bound, (err, bound)
    # one substep is visibly worse: the test tells the two apart
    coarse = linear_plant(dt, 1)
    coarse.reset(np.random.default_rng(0), x0=x)
    assert np.linalg.norm(coarse.step(u) - exact[:4]) > 100 * err


def test_cvodes_integrator_meets_its_tolerance_against_the_matrix_exponential():
    """CVODES with CasADi's defaults (reltol 1e-6, abstol 1e-8): the error over one period
    stays below 10 reltol ||z|| (an error-controlled integrator overshoots its local
    tolerance by small factors, not by orders of magnitude)."""
    plant = linear_plant(integrator="cvodes")
    assert plant.substeps == 1 and plant.step_function.is_a("MXFunction")
    for x, u in POINTS:
        plant.reset(np.random.default_rng(0), x0=x)
        got = plant.step(u)
        z = np.concatenate([x, u])
        exact = scipy.linalg.expm(augmented(0.1)) @ z
        assert np.linalg.norm(got - exact[:4]) < 1e-5 * max(1.0, np.linalg.norm(z))


def test_mx_function_is_expanded_and_gives_the_same_numbers():
    sx, mx = linear_plant(), linear_plant(mx=True)
    assert mx.step_function.is_a("SXFunction")
    for x, u in POINTS:
        np.testing.assert_array_equal(np.asarray(sx.step_function(x, u)),
                                      np.asarray(mx.step_function(x, u)))


def _as_ode(plant, **kw) -> ODEPlant:
    """A registered hand-derived plant rebuilt from its dynamics as an ODEPlant."""
    x, u = ca.SX.sym("x", plant.state_dim), ca.SX.sym("u", plant.action_dim)
    f = ca.Function("f", [x, u], [kw.pop("ode")(x, u, plant.params)])
    return ODEPlant(f, plant.dt, action_low=plant.action_low, action_high=plant.action_high,
                    initial_mean=plant.initial_mean, initial_cov=plant.initial_cov,
                    target=plant.target, reward=plant.reward_spec,
                    angle_indices=plant.angle_indices, state_names=plant.state_names,
                    action_names=plant.action_names, episode_steps=plant.episode_steps,
                    substeps=plant.substeps, name=plant.name, params=plant.params)


@pytest.mark.parametrize("name, ode", [("cartpole_symbolic", cartpole_ode),
                                       ("mountain_car", mountain_car_ode)])
def test_a_hand_derived_plant_written_as_an_ode_plant_is_the_same_plant(name, ode):
    """Same metadata, same rewards, the same seeded episode to the last bit, the same
    Jacobians: the ODE route loses nothing of a hand-derived plant."""
    hand = models.load(name, episode_steps=15)
    mine = _as_ode(hand, ode=ode)
    for attr in ("state_names", "action_names", "angle_indices", "dt", "episode_steps",
                 "substeps"):
        assert getattr(mine, attr) == getattr(hand, attr)
    for attr in ("action_low", "action_high", "initial_mean", "initial_cov", "target"):
        np.testing.assert_array_equal(getattr(mine, attr), getattr(hand, attr))
    runs = []
    for plant in (hand, mine):
        rng = np.random.default_rng(5)
        X = [plant.reset(rng)]
        for _ in range(plant.episode_steps):
            X.append(plant.step(rng.uniform(plant.action_low, plant.action_high)))
        runs.append(np.array(X))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert [hand.reward(x) for x in runs[0]] == [mine.reward(x) for x in runs[1]]
    xs, us = ca.SX.sym("x", hand.state_dim), ca.SX.sym("u", hand.action_dim)
    for plant in (hand, mine):
        plant._jac = ca.Function("J", [xs, us], [ca.jacobian(plant.step_function(xs, us), xs)])
    for x in runs[0][::5]:
        u = (hand.action_low + hand.action_high) / 3
        np.testing.assert_array_equal(np.asarray(hand._jac(x, u)), np.asarray(mine._jac(x, u)))


def test_the_symbolic_form_is_kept_for_mpc_and_export():
    """The step is an SX Function: it generates C and embeds in an Opti (MPC) problem,
    whose minimum-effort answer from rest at the origin is no action at all."""
    plant = linear_plant()
    assert plant.step_function.is_a("SXFunction")
    gen = ca.CodeGenerator("ode_step.c")
    gen.add(plant.step_function)
    assert "ode_step" in gen.dump()   # C source of the step
    opti = ca.Opti()
    X, U = opti.variable(4, 6), opti.variable(1, 5)
    opti.subject_to(X[:, 0] == np.zeros(4))
    for k in range(5):
        opti.subject_to(X[:, k + 1] == plant.step_function(X[:, k], U[:, k]))
    opti.subject_to(X[0, 5] == 0.01)   # move the first mass by 1 cm in 0.5 s
    opti.subject_to(opti.bounded(-1, U, 1))
    opti.minimize(ca.sumsqr(U))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes"})
    sol = opti.solve()
    u = sol.value(U)
    plant.reset(np.random.default_rng(0), x0=np.zeros(4))
    for k in range(5):
        x = plant.step(np.array([u[k]]))
    assert x[0] == pytest.approx(0.01, abs=1e-9)   # the plan holds on the plant


def test_discrete_map():
    x, u = ca.SX.sym("x", 1), ca.SX.sym("u", 1)
    f = ca.Function("half", [x, u], [0.5 * x + u])
    plant = ODEPlant(f, 0.2, discrete=True, action_low=[-1.0], action_high=[1.0],
                     initial_mean=[1.0], initial_cov=[[0.0]], target=[0.0])
    plant.reset(np.random.default_rng(0))
    assert plant.step(np.array([0.25]))[0] == 0.75
    assert plant.substeps == 1 and plant.params.discrete
    with pytest.raises(OptionError, match="discrete map"):
        plant.dynamics(x, u)


def _kw(**over):
    kw = dict(action_low=[-1.0], action_high=[1.0], initial_mean=np.zeros(2),
              initial_cov=np.eye(2), target=np.zeros(2))
    kw.update(over)
    return kw


_X = ca.SX.sym("x", 2)


def _f(out=None):
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    return ca.Function("f", [x, u], [ca.vertcat(x[1], u[0]) if out is None else out(x, u)])


@pytest.mark.parametrize("f, kw, error, match", [
    (lambda x: x, {}, OptionTypeError, "casadi.Function"),
    (ca.Function("g", [_X], [2 * _X]), {}, OptionError, "1 inputs"),
    (_f(lambda x, u: x[0]), {}, OptionError, r"\(1, 1\)"),
    (_f(), {"action_low": [1.0], "action_high": [-1.0]}, OptionError, "below"),
    (_f(), {"initial_cov": np.eye(3)}, OptionError, "initial_cov"),
    (_f(), {"initial_cov": np.array([[1.0, 2.0], [2.0, 1.0]])}, DataError, "semi-definite"),
    (_f(), {"target": [0.0, np.nan]}, DataError, "target"),
    (_f(), {"angle_indices": (2,)}, OptionError, "angle_indices"),
    (_f(), {"reward": SaturatingReward(np.eye(3), 1.0)}, OptionError, "columns"),
    (_f(lambda x, u: ca.vertcat(1 / (x[0] - x[0]), u)), {}, OptionError, "not finite"),
    (_f(), {"integrator": "euler"}, OptionError, "integrator"),
])
def test_bad_inputs_give_one_line_errors(f, kw, error, match):
    with pytest.raises(error, match=match) as info:
        ODEPlant(f, 0.1, **_kw(**kw))
    assert "\n" not in str(info.value)
