"""models.gymnasium.GymnasiumPlant: Gymnasium's pendulum against its equations, the state
mapping, seeding, initial distributions, episode ends and the bad-input errors."""

from __future__ import annotations

import json
import warnings

import casadi as ca
import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import models  # noqa: E402
from models.gymnasium import GymnasiumPlant  # noqa: E402
from models.ode import ODEPlant  # noqa: E402
from models.plants.pendulum import (  # noqa: E402
    GymPendulumParams,
    pendulum_gym_step,
    pendulum_upright,
)
from tk_casadi.errors import (  # noqa: E402
    EpisodeEndError,
    EpisodeWarning,
    InitialStateWarning,
    NonFiniteStateError,
    OptionError,
    PhysicsError,
    PlantInputError,
    SpaceError,
    UnknownPlantError,
)
from tk_casadi.learner import Learner, LearnerOptions, run_episode  # noqa: E402
from tk_casadi.search import SearchOptions  # noqa: E402

F32 = np.finfo(np.float32).eps


class Toy(gym.Env):
    """A 2-D point ``x_{t+1} = x_t + a`` observed as it is, with knobs for the failure
    cases: the reset draw, the observation's shape and finiteness, when it ends."""

    metadata: dict = {}

    def __init__(self, start="gauss", obs_shape=(2,), nan_at=None, end_at=None,
                 end="terminated", obs_space=None, act_space=None, dt=0.1):
        self.observation_space = obs_space or gym.spaces.Box(-np.inf, np.inf, (2,),
                                                             np.float64)
        self.action_space = act_space or gym.spaces.Box(-1.0, 1.0, (2,), np.float64)
        self.start, self.obs_shape, self.nan_at = start, obs_shape, nan_at
        self.end_at, self.end = end_at, end
        if dt is not None:
            self.dt = dt

    def _obs(self):
        o = np.resize(self.x, self.obs_shape).astype(float)
        if self.nan_at is not None and self.t >= self.nan_at:
            o[0] = np.nan
        return o

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        r = self.np_random
        self.x = (r.normal([1.0, -2.0], [0.5, 0.2]) if self.start == "gauss"
                  else r.uniform(-1.0, 1.0, 2))
        return self._obs(), {}

    def step(self, a):
        self.x = self.x + np.asarray(a, float)
        self.t += 1
        done = self.end_at is not None and self.t >= self.end_at
        return (self._obs(), -float(self.t), done and self.end == "terminated",
                done and self.end == "truncated", {})


def toy(**kw) -> GymnasiumPlant:
    plant_kw = {k: kw.pop(k) for k in list(kw) if k in (
        "action_repeat", "episode_steps", "initial_mean", "initial_cov", "set_state", "dt_arg")}
    if "dt_arg" in plant_kw:
        plant_kw["dt"] = plant_kw.pop("dt_arg")
    plant_kw.setdefault("episode_steps", 6)
    return GymnasiumPlant(Toy(**kw), target=[0.0, 0.0], **plant_kw)


# --------------------------------------------------------------- the pendulum
def test_load_passes_make_arguments_and_attributes():
    plant = models.load("gymnasium:Pendulum-v1", g=9.81, m=1.5, l=0.8)
    base = plant.env.unwrapped
    assert (base.g, base.m, base.l) == (9.81, 1.5, 0.8)
    assert plant.dt == pytest.approx(0.1) and plant.episode_steps == 40
    np.testing.assert_array_equal(plant.action_high, [2.0])


@pytest.mark.parametrize("repeat", [1, 2, 3])
def test_pendulum_steps_are_gymnasiums_equations(repeat):
    """The plant's step equals the discrete map written from Gymnasium's equations
    (:func:`pendulum_gym_step`, here an ODEPlant). Gymnasium computes the torque term
    ``3 / (m l^2) τ`` in float32 (τ is a float32 scalar), so the environment's own state
    agrees to that term's float32 rounding, ``dt |3 τ / (m l^2)| eps32`` per environment
    step (a few 1e-8; the measured difference is ~1e-9; a wrong equation is off by > 1e-3).
    The plant's state is read from the float32 observation (``θ`` from ``atan2`` of float32
    ``cos``/``sin``): a few float32 ulps."""
    p = GymPendulumParams(action_repeat=repeat, m=1.3, l=0.9, g=9.81)
    plant = models.load("gymnasium:Pendulum-v1", params=p)
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    exact = ODEPlant(ca.Function("gym", [x, u], [pendulum_gym_step(x, u, p)]),
                     plant.dt, discrete=True, action_low=[-2.0], action_high=[2.0],
                     initial_mean=[np.pi, 0.0], initial_cov=0.01 * np.eye(2), target=[0, 0])
    floor = 2 * repeat * 0.05 * 3 / (p.m * p.l**2) * p.max_torque * F32
    rng = np.random.default_rng(1)
    x = plant.reset(rng)
    exact.reset(rng, x0=plant.env.unwrapped.state)
    for _ in range(30):
        # beyond the bounds too (both clip); float32 values, as the environment gets them
        a = rng.uniform(-2.5, 2.5, 1).astype(np.float32).astype(float)
        x = plant.step(a)
        x_exact = exact.step(a)
        np.testing.assert_allclose(plant.env.unwrapped.state, x_exact, rtol=0, atol=floor)
        np.testing.assert_allclose(x, x_exact, rtol=4 * F32, atol=4 * F32)
        exact.reset(rng, x0=plant.env.unwrapped.state)  # no drift from the float32 state


def test_angle_is_unwrapped_along_an_episode():
    """Spun by full torque, the pendulum passes θ = ±π many times: the plant's θ keeps
    growing (no jump of 2π), and matches the environment's unwrapped internal angle."""
    plant = models.load("gymnasium:Pendulum-v1", m=0.3)
    rng = np.random.default_rng(0)
    X = [plant.reset(rng)]
    for _ in range(40):
        X.append(plant.step(np.array([2.0])))
    X = np.array(X)
    assert X[-1, 0] - X[0, 0] > 4 * np.pi
    assert np.all(np.abs(np.diff(X[:, 0])) < 1.0)
    np.testing.assert_allclose(X[-1, 0], plant.env.unwrapped.state[0], atol=1e-5)


def test_env_reward_is_recorded_beside_the_learners():
    """Each control step's entry is Gymnasium's pendulum reward ``-(θ^2 + 0.1 θ̇^2 +
    0.001 τ^2)`` (θ wrapped; the state before each environment step) summed over the two
    repeated environment steps, computed here from the equations (a cost of the wrong
    sub-step, or of one sub-step only, is off by more than 0.1)."""
    p = GymPendulumParams(action_repeat=1)
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    sub_step = ca.Function("gym", [x, u], [pendulum_gym_step(x, u, p)])
    plant = models.load("gymnasium:Pendulum-v1", action_repeat=2)
    rng = np.random.default_rng(3)
    plant.reset(rng)
    want = []
    for _ in range(5):
        tau = float(np.float32(rng.uniform(-2, 2)))   # the environment gets float32
        s, total = plant.env.unwrapped.state.copy(), 0.0
        for _ in range(2):
            th = np.pi - np.mod(np.pi - s[0], 2 * np.pi)
            total -= th**2 + 0.1 * s[1] ** 2 + 0.001 * tau**2
            s = np.asarray(sub_step(s, tau)).ravel()
        plant.step(np.array([tau]))
        want.append(total)
    log = plant.episode_log()
    assert log["end"] is None
    # Gymnasium's float32 torque terms (see the test above) move the costs by ~1e-8
    np.testing.assert_allclose(log["env_rewards"], want, rtol=0, atol=1e-7)
    assert log["env_return"] == pytest.approx(sum(log["env_rewards"]), rel=1e-14)


def test_learner_records_env_rewards_in_every_episode():
    plant = models.load("gymnasium:Pendulum-v1", episode_steps=6)
    opts = LearnerOptions(episodes=1, n_basis=3, horizon=4,
                          search=SearchOptions(max_iter=2, max_wall_time=60))
    log = Learner(plant, opts).run(np.random.default_rng(0))
    for rec in log.records:
        env = rec.plant_log["env_rewards"]
        assert len(env) == 6 and all(r < 0 for r in env)
        assert rec.plant_log["end"] is None
    row = log.summary()[-1]
    assert row["plant_log"]["env_return"] == pytest.approx(sum(row["plant_log"]["env_rewards"]))
    json.dumps(log.summary())   # JSON-friendly


def test_seeding_comes_from_the_learners_generator():
    """Gymnasium's own uniform start: the same generator gives the same episode, another
    seed another one (the environment is reseeded at every reset)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InitialStateWarning)
        plant = models.load("gymnasium:Pendulum-v1", start="reset")
    starts = [plant.reset(np.random.default_rng(s)) for s in (7, 7, 8)]
    np.testing.assert_array_equal(starts[0], starts[1])
    assert not np.array_equal(starts[0], starts[2])
    rng = np.random.default_rng(9)
    a, b = plant.reset(rng), plant.reset(rng)   # one generator, successive episodes differ
    assert not np.array_equal(a, b)


def test_uniform_start_is_estimated_and_warned_about():
    with pytest.warns(InitialStateWarning, match="uniform") as info:
        plant = models.load("gymnasium:Pendulum-v1", start="reset")
    assert "theta" in str(info[0].message) and "whole circle" in str(info[0].message)
    # theta_dot ~ U(-1, 1): mean 0, variance 1/3 (standard errors 0.04 and 0.013 at n = 200)
    assert abs(plant.initial_mean[1]) < 4 * 0.041
    assert abs(plant.initial_cov[1, 1] - 1 / 3) < 4 * 0.0133


def test_gaussian_start_is_estimated_without_a_warning():
    """200 draws of N((1, -2), diag(0.25, 0.04)): mean and variances within 4 standard
    errors, and no warning (the draws use seeds 0..199, so this is deterministic)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", InitialStateWarning)
        plant = toy()
    se_mean = np.array([0.5, 0.2]) / np.sqrt(200)
    assert np.all(np.abs(plant.initial_mean - [1.0, -2.0]) < 4 * se_mean)
    var = np.array([0.25, 0.04])
    assert np.all(np.abs(np.diag(plant.initial_cov) - var) < 4 * var * np.sqrt(2 / 199))
    assert plant.initial_draws == 200


def test_uniform_toy_start_warns():
    with pytest.warns(InitialStateWarning, match="s0.*s1"):
        toy(start="uniform")


def test_given_start_without_set_state_refuses_x0():
    plant = toy(initial_mean=[0.0, 0.0], initial_cov=np.eye(2))
    assert plant.initial_draws == 0
    with pytest.raises(PlantInputError, match="set_state"):
        plant.reset(np.random.default_rng(0), x0=np.zeros(2))


# ------------------------------------------------------------------ episode ends
@pytest.mark.parametrize("end", ["terminated", "truncated"])
def test_end_before_the_last_step_is_a_plant_failure(end):
    """The environment ends after its 3rd step: those 3 steps are data, the next step is
    refused with EpisodeEndError, its reward and the rest are 0, the reason is logged."""
    plant = toy(end_at=3, end=end)
    log = {}
    with pytest.warns(EpisodeWarning, match=f"{end} the episode at control step 3"):
        X, U, R = run_episode(plant, np.random.default_rng(0), 6, lambda x: np.array([0.1, 0]),
                              log=log)
    assert X.shape == (4, 2) and U.shape == (3, 2) and R.shape == (6,)
    assert np.all(R[3:] == 0) and np.all(R[:3] > 0)
    assert f"{end} the episode at control step 3" in log["end"]
    assert log["env_rewards"] == [-1.0, -2.0, -3.0]
    with pytest.raises(EpisodeEndError):
        plant.step(np.zeros(2))


def test_end_inside_a_repeated_action_is_not_data():
    """With action_repeat 2 the environment ends at its 3rd step, inside control step 2:
    that step covers half a period, so only control step 1 is data."""
    plant = toy(end_at=3, action_repeat=2, dt_arg=None)
    log = {}
    with pytest.warns(EpisodeWarning, match="before the control period was complete"):
        X, U, R = run_episode(plant, np.random.default_rng(0), 4, lambda x: np.zeros(2),
                              log=log)
    assert X.shape == (2, 2) and U.shape == (1, 2) and np.all(R[1:] == 0)
    assert log["env_rewards"] == [-3.0, -3.0]
    assert plant.dt == pytest.approx(0.2)


def test_time_limit_truncation_ends_the_episode():
    plant = GymnasiumPlant(gym.make("Pendulum-v1", max_episode_steps=10), target=[1, 0, 0],
                           episode_steps=8, action_repeat=2, initial_mean=np.zeros(3),
                           initial_cov=np.eye(3))
    log = {}
    with pytest.warns(EpisodeWarning, match="truncated"):
        X, _, R = run_episode(plant, np.random.default_rng(0), 8, lambda x: np.zeros(1), log=log)
    assert len(X) == 6 and np.all(R[5:] == 0) and "truncated" in log["end"]


def test_non_finite_observation_ends_the_episode_naming_the_space():
    plant = toy(nan_at=2)
    with pytest.warns(EpisodeWarning, match="non-finite observation.*Box"):
        X, _, R = run_episode(plant, np.random.default_rng(0), 6, lambda x: np.zeros(2))
    assert len(X) == 2 and np.all(R[1:] == 0)
    with pytest.raises(PhysicsError, match="refusing to step after a failure"):
        plant.step(np.zeros(2))
    with pytest.raises(NonFiniteStateError, match="observation space Box"):
        toy(nan_at=0)


# --------------------------------------------------------------------- bad inputs
@pytest.mark.parametrize("make, match", [
    (lambda: GymnasiumPlant("CartPole-v1", target=np.zeros(4)), r"action space Discrete\(2\)"),
    (lambda: GymnasiumPlant(Toy(obs_space=gym.spaces.Discrete(5)), target=[0]),
     r"observation space Discrete\(5\)"),
    (lambda: GymnasiumPlant(Toy(obs_space=gym.spaces.Box(0, 255, (16, 16, 3), np.uint8)),
                            target=[0]), r"observation space Box\(0, 255, \(16, 16, 3\), uint8\)"
                                         r" is an image"),
    (lambda: GymnasiumPlant(Toy(act_space=gym.spaces.Box(-np.inf, np.inf, (2,))),
                            target=[0, 0]), "action space Box.*unbounded"),
    (lambda: toy(obs_shape=(3,)), r"observation of shape \(3,\) does not fit the observation "
                                  r"space Box"),
])
def test_spaces_that_do_not_fit_give_one_line_errors_naming_the_space(make, match):
    with pytest.raises(SpaceError, match=match) as info:
        make()
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("make, error, match", [
    (lambda: toy(dt=None), OptionError, "does not state its time step"),
    (lambda: toy(dt_arg=0.2), OptionError, "environment steps 0.1"),
    (lambda: GymnasiumPlant("NoSuchEnv-v0", target=[0]), OptionError, "NoSuchEnv"),
    (lambda: GymnasiumPlant("Pendulum-v1", target=[0, 0, 0], attributes={"mass": 2.0}),
     OptionError, "no attribute 'mass'"),
    (lambda: GymnasiumPlant("Pendulum-v1", target=[0, 0]), OptionError, "target must have 3"),
    (lambda: toy(initial_mean=[0, 0]), OptionError, "together"),
    (lambda: models.load("gymnasium:MountainCarContinuous-v0"), UnknownPlantError,
     "GymnasiumPlant"),
])
def test_bad_arguments_give_one_line_errors(make, error, match):
    with pytest.raises(error, match=match) as info:
        make()
    assert "\n" not in str(info.value)


def test_state_function_of_wrong_size_is_an_error_naming_the_space():
    plant = GymnasiumPlant(Toy(), target=[0.0], observation_to_state=lambda o: o[:1],
                           episode_steps=3)
    plant._to_state = lambda o: o   # now two entries for a one-entry state
    with pytest.raises(SpaceError, match="2 entries.*has 1"):
        plant.reset(np.random.default_rng(0))


def test_upright_criterion():
    X = np.zeros((41, 2))
    X[:, 0] = np.pi
    assert not pendulum_upright(X, 0.1)
    X[30:, 0] = 2 * np.pi + 0.29   # the last second (10 steps) within 0.3 rad
    assert pendulum_upright(X, 0.1)
    X[31, 0] = 2 * np.pi + 0.31
    assert not pendulum_upright(X, 0.1)


# ------------------------------------------------------------------ command line
def test_cli_learns_on_a_gymnasium_plant_and_logs_the_env_reward(tmp_path, capsys):
    from tk_casadi.cli import main

    out = tmp_path / "run.json"
    assert main(["learn", "--plant", "gymnasium:Pendulum-v1", "--param", "g=9.81",
                 "--param", "episode_steps=5", "--episodes", "1", "--basis", "3",
                 "--horizon", "4", "--max-iter", "2", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert printed.count("env reward") == 2
    rec = json.loads(out.read_text())
    assert rec["overrides"] == {"g": 9.81, "episode_steps": 5}
    for ep in rec["episodes"]:
        assert len(ep["plant_log"]["env_rewards"]) == 5 and ep["plant_log"]["end"] is None
    assert main(["plants"]) == 0
    assert "gymnasium:Pendulum-v1: state ('theta', 'theta_dot')" in capsys.readouterr().out


def test_cli_reports_an_unregistered_environment_in_one_line(capsys):
    from tk_casadi.cli import main

    assert main(["learn", "--plant", "gymnasium:MountainCarContinuous-v0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "GymnasiumPlant" in err


def test_mountain_car_continuous_with_what_a_user_supplies():
    """The other environment tried (developer guide): it has no dt and a uniform start,
    and ends its episodes at the goal unless goal_velocity is out of reach."""
    with pytest.raises(OptionError, match="give dt"):
        GymnasiumPlant("MountainCarContinuous-v0", target=[0.45, 0.0])
    with pytest.warns(InitialStateWarning, match="uniform"):
        plant = GymnasiumPlant("MountainCarContinuous-v0", dt=1.0, action_repeat=5,
                               episode_steps=40, target=[0.45, 0.0], reward_weights=[1, 0],
                               reward_width=0.3, make_kwargs={"goal_velocity": np.inf})
    assert plant.dt == 5.0 and plant.initial_cov[1, 1] == 0.0   # the start is at rest
    # bang-bang on the velocity's sign pumps the car up the hill: it stays running
    log = {}
    X, _, R = run_episode(plant, np.random.default_rng(0), 40,
                          lambda x: np.array([1.0 if x[1] >= 0 else -1.0]), log=log)
    assert len(X) == 41 and log["end"] is None and X[:, 0].max() >= 0.45
    ending = GymnasiumPlant("MountainCarContinuous-v0", dt=1.0, action_repeat=5,
                            episode_steps=40, target=[0.45, 0.0], reward_weights=[1, 0],
                            initial_mean=[-0.5, 0.0], initial_cov=np.diag([0.003, 0.0]))
    with pytest.warns(EpisodeWarning, match="terminated"):
        X, _, R = run_episode(ending, np.random.default_rng(0), 40,
                              lambda x: np.array([1.0 if x[1] >= 0 else -1.0]))
    assert len(X) < 41 and R[-1] == 0.0
