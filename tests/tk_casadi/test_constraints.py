"""Tests of :mod:`tk_casadi.constraints` and of the constrained policy search.

References, each independent of the library's graphs:

* the margins against ``scipy.stats.norm.ppf`` and Cantelli's closed form (and Cantelli's
  bound is attained by a two-point distribution, so it cannot be tightened);
* the per-step values and the smooth maximum against NumPy loops written from the
  formulas in the module docstring;
* the rows through the real GP rollout against the NumPy reference rollout
  (``tests.reference.numpy_rollout``) and their Jacobians against central differences;
* a two-parameter problem whose constrained optimum is the Euclidean projection onto a
  half-plane (closed form), solved by :class:`PolicySearch` from a feasible and from an
  infeasible start, and its smooth-max version against SciPy's SLSQP;
* a problem that is infeasible everywhere: the search says so.

Tolerances: the rollout's values carry rounding noise of ~1e-9 absolute (two evaluations of
the same closed forms in another order; ``test_rollout``), so central differences use
``eps = 1e-4`` and agree to ~1e-5 absolute (measured 1.4e-5 at 1e-4, 1.3e-4 at 1e-5 and
1.7e-3 at 1e-6 on this problem: below 1e-4 the noise dominates); we allow 1e-4 absolute
plus 1e-4 relative. IPOPT on the closed-form problem converges to ``tol = 1e-10``; the
optimum is compared at 1e-6.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import casadi as ca
import numpy as np
import pytest
from scipy import optimize, stats

from tests.reference.numpy_rollout import np_step
from tests.tk_casadi.rollout_cases import (
    M0,
    S0,
    cartpole_data,
    cartpole_spec,
    rbf_policy,
    rbf_theta,
)
from tk_casadi.constraints import (
    ConstrainedSweep,
    StateBound,
    bounds_from_plant,
    kappa,
    nlp_constraints,
    step_constraints,
)
from tk_casadi.errors import OptionError, SearchWarning
from tk_casadi.plant import StateLimit
from tk_casadi.policy import LinearPolicy
from tk_casadi.rollout import RolloutSpec
from tk_casadi.search import PolicySearch, SearchOptions


# ------------------------------------------------------------------------ margins
@pytest.mark.parametrize("risk", [0.001, 0.025, 0.05, 0.2, 0.5])
def test_margins_are_the_gaussian_quantile_and_cantellis_bound(risk):
    assert kappa(risk) == pytest.approx(stats.norm.ppf(1 - risk), rel=1e-12, abs=1e-12)
    assert kappa(risk, "cantelli") == pytest.approx(math.sqrt((1 - risk) / risk), rel=1e-15)
    assert kappa(risk, "cantelli") >= kappa(risk)  # distribution-free costs margin


def test_cantellis_margin_is_attained_by_a_two_point_distribution():
    """X = mu + sigma k with probability 1/(1+k^2), else mu - sigma/k: mean mu, variance
    sigma^2, and P(X - mu >= k sigma) = 1/(1+k^2) = risk exactly, so no smaller margin is
    distribution-free."""
    risk = 0.05
    k = kappa(risk, "cantelli")
    p = 1 / (1 + k * k)
    values, probs = np.array([k, -1 / k]), np.array([p, 1 - p])
    assert probs @ values == pytest.approx(0, abs=1e-15)
    assert probs @ values**2 == pytest.approx(1, rel=1e-14)
    assert probs[values >= k - 1e-12].sum() == pytest.approx(risk, rel=1e-12)


@pytest.mark.parametrize("kwargs, message", [
    ({"index": 0}, "finite lower or upper"),
    ({"index": 0, "lower": 1.0, "upper": 1.0}, "lower must be below upper"),
    ({"index": 0, "upper": 1.0, "risk": 0.0}, "risk"),
    ({"index": 0, "upper": 1.0, "risk": 0.6}, "above 0.5 on a side"),
    ({"index": 0, "lower": -1.0, "upper": 1.0, "risk": 1.1}, "risk"),
    ({"index": 0, "upper": 1.0, "kappa": "chebyshev"}, "kappa"),
    ({"index": 0, "upper": 1.0, "aggregate": "max"}, "aggregate"),
    ({"index": 0, "upper": 1.0, "smoothing": 0.0}, "smoothing"),
    ({"index": -1, "upper": 1.0}, "index"),
    ({"index": 0, "upper": float("nan")}, "upper must be a number"),
])
def test_bad_bounds_fail_with_the_field_named(kwargs, message):
    with pytest.raises(OptionError, match=message):
        StateBound(**kwargs)


def test_two_sided_bounds_split_the_risk_and_json_nulls_are_open_sides():
    two = StateBound(0, -1.0, 1.0, risk=0.05)
    assert two.sides == ((1.0, 1.0), (-1.0, -1.0))
    assert two.margin == pytest.approx(stats.norm.ppf(1 - 0.025), rel=1e-12)
    assert StateBound(0, -1.0, 1.0, risk=1.0).margin == 0.0  # the mean's constraint
    assert StateBound(0, upper=1.0, risk=0.5).margin == 0.0
    one = StateBound(0, None, 1.0, risk=0.05)
    assert one.lower == -math.inf and one.sides == ((1.0, 1.0),)
    assert one.margin == pytest.approx(stats.norm.ppf(0.95), rel=1e-12)


def test_bounds_from_plant_turn_its_limits_into_chance_constraints():
    class Railed:
        name = "railed"
        state_limits = (StateLimit(0, -0.5, 0.5, "track_limit"),)

    (b,) = bounds_from_plant(Railed(), risk=0.01, kappa="cantelli")
    assert (b.index, b.lower, b.upper, b.risk, b.kappa) == (0, -0.5, 0.5, 0.01, "cantelli")

    class Free:
        name = "free"

    with pytest.raises(OptionError, match="states no state limits"):
        bounds_from_plant(Free())


# -------------------------------------------------------------- values, NumPy reference
def np_rows(b: StateBound, means: np.ndarray, variances: np.ndarray) -> list[np.ndarray]:
    """Per side (upper first), the values at every step, from the formulas."""
    k = b.margin
    out = []
    for t_side in ("upper", "lower"):
        bound = b.upper if t_side == "upper" else b.lower
        if not np.isfinite(bound):
            continue
        row = []
        for t in range(means.shape[1]):
            m, sd = means[b.index, t], math.sqrt(variances[b.index, t])
            row.append(m + k * sd - bound if t_side == "upper" else bound - m + k * sd)
        out.append(np.array(row))
    return out


def np_smooth_max(b: StateBound, means, variances) -> float:
    sd = np.sqrt(variances[b.index])
    z = np.concatenate([r / sd for r in np_rows(b, means, variances)])
    s = b.smoothing
    return float(s * (z.max() / s + np.log(np.exp((z - z.max()) / s).sum())))


BOUNDS = [StateBound(0, -0.4, 0.6, risk=0.05), StateBound(2, upper=1.0, risk=0.1,
                                                          kappa="cantelli"),
          StateBound(1, lower=-2.0, risk=0.02, aggregate="none")]


def random_moments(seed: int, D: int = 4, H: int = 7):
    rng = np.random.default_rng(seed)
    return rng.normal(0, 0.5, (D, H)), rng.uniform(0.001, 0.3, (D, H))


@pytest.mark.parametrize("seed", range(5))
def test_step_and_nlp_rows_equal_the_numpy_formulas(seed):
    means, variances = random_moments(seed)
    got = step_constraints(BOUNDS, means, variances)
    want = np.concatenate([r for b in BOUNDS for r in np_rows(b, means, variances)])
    np.testing.assert_allclose(got, want, rtol=1e-14, atol=1e-15)
    nlp = nlp_constraints(BOUNDS, means, variances)
    want_nlp = [np_smooth_max(BOUNDS[0], means, variances),
                np_smooth_max(BOUNDS[1], means, variances),
                *np_rows(BOUNDS[2], means, variances)[0]]
    np.testing.assert_allclose(nlp, want_nlp, rtol=1e-13, atol=1e-14)


@pytest.mark.parametrize("seed", range(20))
def test_the_smooth_maximum_bounds_the_true_one(seed):
    """max z <= KS(z) <= max z + s log K (in standard deviations), so KS <= 0 keeps every
    step; a wrong sign or scale of the smoothing breaks one side."""
    means, variances = random_moments(seed, H=30)
    b = StateBound(1, -0.5, 0.5, smoothing=0.25)
    ks = float(nlp_constraints([b], means, variances)[0])
    z = step_constraints([b], means, variances) / np.tile(np.sqrt(variances[1]), 2)
    assert z.max() <= ks <= z.max() + b.smoothing * math.log(z.size) + 1e-12


def test_symbolic_rows_are_the_numeric_ones():
    means, variances = random_moments(3)
    M, V = ca.MX.sym("M", *means.shape), ca.MX.sym("V", *variances.shape)
    fn = ca.Function("c", [M, V], [step_constraints(BOUNDS, M, V),
                                   nlp_constraints(BOUNDS, M, V)])
    a, b = fn(means, variances)
    np.testing.assert_array_equal(np.array(a).ravel(), step_constraints(BOUNDS, means, variances))
    np.testing.assert_array_equal(np.array(b).ravel(), nlp_constraints(BOUNDS, means, variances))


def test_a_bound_outside_the_state_is_refused():
    means, variances = random_moments(0, D=2)
    with pytest.raises(OptionError, match="out of range"):
        step_constraints([StateBound(3, upper=1.0)], means, variances)


# ------------------------------------------------------------- through the GP rollout
@pytest.fixture(scope="module")
def gp_problem():
    policy = rbf_policy(4)
    return cartpole_data(), policy, cartpole_spec(6), rbf_theta(policy, 1, target_scale=0.1)


def np_trajectory(data, policy, spec, theta, m0, s0):
    """Means and variances (D, H) from the NumPy reference rollout."""
    m, s = np.asarray(m0, float), np.asarray(s0, float)
    means, variances = [], []
    for _ in range(spec.horizon):
        m, s = np_step(data, policy, spec, theta, m, s)
        means.append(m)
        variances.append(np.diag(s))
    return np.array(means).T, np.array(variances).T


@pytest.mark.parametrize("use_kernel", [True, False])
def test_rows_through_the_rollout_match_numpy_and_finite_differences(gp_problem, use_kernel):
    data, policy, spec, theta = gp_problem
    bounds = [StateBound(0, -0.6, 0.6), StateBound(0, -0.6, 0.6, aggregate="none")]
    search = PolicySearch(data, policy, spec, SearchOptions(use_kernel=use_kernel),
                          constraints=bounds)
    means, variances = np_trajectory(data, policy, spec, theta, M0, S0)
    # values: rollout rounding (~1e-10 relative in the GP covariance, test_rollout)
    np.testing.assert_allclose(search.constraint_values(theta, M0, S0),
                               step_constraints(bounds, means, variances),
                               rtol=1e-8, atol=1e-9)
    p = search._p(M0, S0)
    th, pp = ca.MX.sym("th", theta.size), ca.MX.sym("pp", p.size)
    rows = search._constraint_eval(th, pp)[1]
    jac = np.array(ca.Function("rows_jac", [th, pp], [ca.jacobian(rows, th)])(theta, p))
    np.testing.assert_allclose(
        np.array(search._constraint_eval(theta, p)[1]).ravel(),
        nlp_constraints(bounds, means, variances), rtol=1e-8, atol=1e-9)
    eps = 1e-4
    fd = np.empty_like(jac)
    for i in range(theta.size):
        e = np.zeros(theta.size)
        e[i] = eps
        fd[:, i] = (np.array(search._constraint_eval(theta + e, p)[1]).ravel()
                    - np.array(search._constraint_eval(theta - e, p)[1]).ravel()) / (2 * eps)
    np.testing.assert_allclose(jac, fd, rtol=1e-4, atol=1e-4)
    assert np.abs(jac).max() > 0.1  # the rows do depend on the policy


def test_constrained_sweep_gives_casadis_derivatives_and_caches_them(gp_problem):
    """Values and the Jacobian of [f; g] equal CasADi's AD of the same graph; the Jacobian
    request at the last value's point costs no evaluation; after a point whose Jacobian
    was never asked for, the next value is computed alone."""
    data, policy, spec, theta = gp_problem
    search = PolicySearch(data, policy, spec, constraints=[StateBound(0, -0.6, 0.6)])
    sweep = search._constrained_sweep
    assert isinstance(sweep, ConstrainedSweep)
    p = search._p(M0, S0)
    th, pp = ca.MX.sym("th", theta.size), ca.MX.sym("pp", p.size)
    J, G, _ = search._constraint_eval(th, pp)
    fg = ca.vertcat(-J, G)
    ad = ca.Function("ad", [th, pp], [fg, ca.jacobian(fg, th), ca.jacobian(fg, pp)])
    v_ad, jx_ad, jp_ad = (np.array(v, dtype=float) for v in ad(theta, p))
    n0 = (sweep.n_value, sweep.n_value_jacobian)
    f, g = sweep.evaluate(theta, p)
    # the sweep's Function runs the compiled routine's derivative branch, whose sums differ
    # in rounding (~1e-9 absolute in the state's units); the row is in standard deviations
    # divided by the smoothing (0.25), which scales that to ~1e-8 (measured 5.5e-9)
    np.testing.assert_allclose(np.concatenate([[f], g]), v_ad.ravel(), rtol=1e-7, atol=1e-8)
    fx, fp, gx, gp = sweep.jacobian_blocks(theta, p)
    assert (sweep.n_value, sweep.n_value_jacobian) == (n0[0], n0[1] + 1)  # one sweep
    np.testing.assert_allclose(np.vstack([fx, gx]), jx_ad, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(np.vstack([fp, gp]), jp_ad, rtol=1e-6, atol=1e-8)
    other = theta + 0.01
    sweep.evaluate(other, p)  # the last point's Jacobian was used: value with Jacobian
    assert sweep.n_value_jacobian == n0[1] + 2
    sweep.evaluate(other + 0.01, p)  # that one's was not (a rejected trial): value alone
    assert (sweep.n_value, sweep.n_value_jacobian) == (n0[0] + 1, n0[1] + 2)


# ------------------------------------------------------------- a closed-form NLP
H_TOY = 8
RISK_TOY = 0.05


def toy_search(bounds, **options) -> PolicySearch:
    """theta = (a, b); x_t ~ N(a t / H, b^2 t / H + floor) for t = 1..H; J = -(a-2)^2 -
    (b-3)^2. The unconstrained optimum (2, 3) leaves x <= 1 at every step with a margin."""
    policy = LinearPolicy.for_bounds(1, [-1.0], [1.0])
    assert policy.n_params == 2
    spec = RolloutSpec(state_dim=1, angle_indices=(), horizon=H_TOY, reward_W=np.eye(1),
                       reward_target=np.zeros(1))
    th = ca.MX.sym("theta", 2)
    m0, s0 = ca.MX.sym("m0", 1), ca.MX.sym("s0", 1, 1)
    frac = ca.DM(np.arange(1, H_TOY + 1) / H_TOY).T
    means = th[0] * frac + 0 * m0
    variances = th[1] ** 2 * frac + options.pop("variance_floor", 0.0) + 0 * s0
    J = -(th[0] - 2) ** 2 - (th[1] - 3) ** 2
    fn = ca.Function("toy", [th, m0, s0], [J, means, variances])
    opts = SearchOptions(max_iter=options.pop("max_iter", 200), tol=1e-10, **options)
    return PolicySearch(None, policy, spec, opts, constraints=bounds, return_function=fn)


def projection_optimum(u: float, k: float) -> np.ndarray:
    """max -(a-2)^2 - (b-3)^2 s.t. a + k b <= u (b > 0): the projection of (2, 3) onto the
    half-plane, which the step-H constraint a + k |b| <= u is at the solution (every
    earlier step's value is smaller for a, b > 0)."""
    c = np.array([2.0, 3.0])
    n = np.array([1.0, k])
    return c - (c @ n - u) / (n @ n) * n


@pytest.mark.parametrize("mode", ["ipopt_first", "phase_one", "both", "fallback", "relax"])
@pytest.mark.parametrize("start", [(0.0, 0.2), (0.0, 1.0)], ids=["feasible", "infeasible"])
def test_closed_form_constrained_optimum(start, mode):
    bound = StateBound(0, upper=1.0, risk=RISK_TOY, aggregate="none")
    search = toy_search([bound], infeasible_start=mode)
    theta0 = np.array(start)
    start_feasible = bool(search.constraint_values(theta0, np.zeros(1), np.eye(1)).max() <= 0)
    assert start_feasible == (start == (0.0, 0.2))
    res = search.solve(theta0, np.zeros(1), np.eye(1))
    want = projection_optimum(1.0, kappa(RISK_TOY))
    assert want[1] > 0
    np.testing.assert_allclose(res.theta, want, atol=1e-6)
    assert res.expected_return == pytest.approx(-((want - [2, 3]) ** 2).sum(), abs=1e-6)
    assert res.feasible and res.success
    assert res.constraint_violation == pytest.approx(0.0, abs=1e-6)  # active at the optimum
    # IPOPT reaches this optimum from the infeasible start on its own: the phase one runs
    # from an infeasible start unless the rule is to try IPOPT alone first (and from this
    # start the optimum is below the start's return, so "fallback" runs it too), or to
    # relax the constraints, which runs it only when neither solve ended feasible
    assert (res.phase_one_iterations > 0) == (not start_feasible
                                              and mode not in ("ipopt_first", "relax"))


def test_ipopt_first_falls_back_to_the_phase_one_when_it_finds_no_feasible_point():
    """From (3, 3) (a + 1.645 b = 7.9 against the bound 1) two IPOPT iterations do not
    reach the feasible set; the phase one then does, and the second solve starts there."""
    bound = StateBound(0, upper=1.0, risk=RISK_TOY, aggregate="none")
    start = np.array([3.0, 3.0])
    results = {}
    for mode in ("ipopt_first", "phase_one"):
        search = toy_search([bound], max_iter=2, infeasible_start=mode)
        x0 = search._p(np.zeros(1), np.eye(1))
        assert not search._feasibility(start, x0)[0]
        results[mode] = res = search.solve(start, np.zeros(1), np.eye(1))
        assert res.feasible and res.phase_one_iterations > 0
        assert search.constraint_values(res.theta, np.zeros(1), np.eye(1)).max() <= 1e-4
    first, always = results["ipopt_first"], results["phase_one"]
    # the fallback's second solve is the phase-one mode's solve; the iterations of the
    # first, infeasible solve are counted too
    np.testing.assert_array_equal(first.theta, always.theta)
    assert first.iterations == always.iterations + 2


@pytest.mark.parametrize("start", [(0.0, 1.0), (3.0, 3.0)])
def test_both_keeps_the_better_feasible_of_the_two_solves(start):
    """``"both"`` solves from the start and from the phase one's point and returns the
    better feasible result: never worse than either single mode's, with the iterations of
    the two solves."""
    bound = StateBound(0, upper=1.0, risk=RISK_TOY, aggregate="none")
    out = {}
    for mode in ("ipopt_first", "phase_one", "both"):
        search = toy_search([bound], max_iter=5, infeasible_start=mode)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SearchWarning)
            out[mode] = search.solve(np.array(start), np.zeros(1), np.eye(1))
    both = out["both"]
    assert both.feasible and both.phase_one_iterations > 0
    # from these starts the first solve of "ipopt_first" is feasible, so it is its result
    assert out["ipopt_first"].phase_one_iterations == 0
    assert both.expected_return == max(out["phase_one"].expected_return,
                                       out["ipopt_first"].expected_return)
    assert both.iterations == 5 + out["phase_one"].iterations


def test_the_smooth_maximum_version_matches_a_one_dimensional_reference():
    """The smooth-max row is active at the optimum and increasing in ``a``, so the
    reference solves KS(a, b) = 0 for ``a(b)`` (Brent) and minimises the objective over
    ``b`` alone (bounded Brent), in NumPy."""
    bound = StateBound(0, upper=1.0, risk=RISK_TOY, smoothing=0.25)
    search = toy_search([bound], variance_floor=1e-4)
    res = search.solve(np.array([0.0, 0.2]), np.zeros(1), np.eye(1))
    frac = np.arange(1, H_TOY + 1) / H_TOY

    def ks(a, b):
        means = (a * frac)[None, :]
        variances = (b**2 * frac + 1e-4)[None, :]
        return np_smooth_max(bound, means, variances)

    def a_of(b):
        return optimize.brentq(lambda a: ks(a, b), -20.0, 20.0, xtol=1e-15, rtol=1e-15)

    ref = optimize.minimize_scalar(lambda b: (a_of(b) - 2) ** 2 + (b - 3) ** 2,
                                   bounds=(0.01, 3.0), method="bounded",
                                   options={"xatol": 1e-12})
    assert ref.success
    np.testing.assert_allclose(res.theta, [a_of(ref.x), ref.x], atol=1e-5)
    # conservative: every step keeps its bound, and the optimum is below the exact one
    assert res.constraint_violation <= 0
    exact = projection_optimum(1.0, kappa(RISK_TOY))
    assert res.expected_return <= -((exact - [2, 3]) ** 2).sum() + 1e-9


def test_an_infeasible_problem_is_reported_and_the_least_violating_point_returned():
    """|x| <= 0.5 with x's variance >= 1: no theta is feasible (margin 1.96 sd > 0.5)."""
    bound = StateBound(0, -0.5, 0.5, risk=RISK_TOY, aggregate="none")
    search = toy_search([bound], variance_floor=1.0, max_iter=50)
    with pytest.warns(SearchWarning, match="no policy that keeps the chance constraints"):
        res = search.solve(np.array([1.0, 1.0]), np.zeros(1), np.eye(1))
    assert not res.feasible and not res.success
    k = kappa(RISK_TOY / 2)
    assert res.constraint_violation > k - 0.5 - 1e-6   # the least possible violation
    # and it is the least violating point seen: close to theta = (0, 0)
    assert res.constraint_violation < k * math.sqrt(1.0 + 1.0) - 0.5


def test_an_infeasible_last_iterate_is_never_returned():
    """From a feasible start near the bound, IPOPT's one iteration lands outside it; the
    search returns the best feasible point it saw (the start)."""
    bound = StateBound(0, upper=1.0, risk=RISK_TOY, aggregate="none")
    search = toy_search([bound], max_iter=1)
    theta0 = np.array([0.5, 0.3])  # a + 1.645 b = 0.993: inside, by 6.5 mm
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SearchWarning)
        res = search.solve(theta0, np.zeros(1), np.eye(1))
    rec = search._recorder
    assert rec.least_violating_x is not None  # an infeasible iterate was seen ...
    assert res.feasible and res.constraint_violation <= 1e-4  # ... and not returned
    assert search.constraint_values(res.theta, np.zeros(1), np.eye(1)).max() <= 1e-4
    np.testing.assert_array_equal(res.theta, theta0)


def test_constraints_must_be_state_bounds_inside_the_state(gp_problem):
    data, policy, spec, _ = gp_problem
    with pytest.raises(OptionError, match="StateBound"):
        PolicySearch(data, policy, spec, constraints=[(0, -1, 1)])
    with pytest.raises(OptionError, match="out of range"):
        PolicySearch(data, policy, spec, constraints=[StateBound(7, upper=1.0)])


def test_without_constraints_the_result_says_feasible(gp_problem):
    data, policy, spec, theta = gp_problem
    search = PolicySearch(data, policy, spec, SearchOptions(max_iter=2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SearchWarning)
        res = search.solve(theta, M0, S0)
    assert res.feasible and math.isnan(res.constraint_violation)
    assert res.phase_one_iterations == 0 and search.constraint_values(theta, M0, S0).size == 0


def test_fallback_solves_again_only_when_ipopt_lost_the_starts_return():
    """``"fallback"``: from (10, 10) (return -113, infeasible) IPOPT alone reaches the
    constrained optimum (-9.5), above the start's return, so there is one solve; from
    (0, 1) (return -8, infeasible) the optimum is below the start's return, so the phase
    one and a second solve run, as under ``"both"``."""
    bound = StateBound(0, upper=1.0, risk=RISK_TOY, aggregate="none")

    def solve(start, mode):
        search = toy_search([bound], max_iter=10, infeasible_start=mode)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", SearchWarning)
            return search.solve(np.array(start), np.zeros(1), np.eye(1))

    far = solve((10.0, 10.0), "fallback")
    assert far.feasible and far.phase_one_iterations == 0
    assert far.expected_return > -113
    near, both = solve((0.0, 1.0), "fallback"), solve((0.0, 1.0), "both")
    assert near.phase_one_iterations > 0
    np.testing.assert_array_equal(near.theta, both.theta)
    assert near.iterations == both.iterations


def test_relax_keeps_the_unconstrained_optimum_when_it_keeps_the_constraints():
    """Bound 10: the unconstrained optimum (2, 3) keeps it (a + 1.645 b = 6.9), the start
    (20, 3) does not. ``"relax"`` returns (2, 3), with the iterations of both solves and
    no phase one; from a feasible start it is one ordinary solve."""
    bound = StateBound(0, upper=10.0, risk=RISK_TOY, aggregate="none")
    search = toy_search([bound], infeasible_start="relax")
    res = search.solve(np.array([20.0, 3.0]), np.zeros(1), np.eye(1))
    np.testing.assert_allclose(res.theta, [2.0, 3.0], atol=1e-6)
    assert res.feasible and res.success and res.phase_one_iterations == 0
    alone = toy_search([bound], infeasible_start="relax")
    first = alone._ipopt(np.array([20.0, 3.0]), alone._p(np.zeros(1), np.eye(1)), 0.0)
    relaxed = alone._relaxed(np.array([20.0, 3.0]), alone._p(np.zeros(1), np.eye(1)), 0.0)
    assert relaxed.feasible and "relaxed" in relaxed.status
    assert res.iterations == first.iterations + relaxed.iterations
    # from a feasible start the rule does nothing: the same single solve as "both"
    res2 = toy_search([bound], infeasible_start="relax").solve(np.array([0.0, 0.2]),
                                                               np.zeros(1), np.eye(1))
    ref = toy_search([bound], infeasible_start="both").solve(np.array([0.0, 0.2]),
                                                             np.zeros(1), np.eye(1))
    np.testing.assert_array_equal(res2.theta, ref.theta)
    assert res2.iterations == ref.iterations and "relaxed" not in res2.status


def test_relax_prefers_a_feasible_unconstrained_result_over_a_poorer_constrained_one(
        monkeypatch):
    """The defect ``"relax"`` answers: the constrained solve from an infeasible start ends
    feasible but poor (as on the 1.0 m track: a still cart), while the unconstrained solve
    from the same start ends at a better point that keeps the constraints. Simulated by a
    constrained solve stopped after one iteration; the relaxed one is kept, and a relaxed
    result that breaks the constraints never is."""
    bound = StateBound(0, upper=10.0, risk=RISK_TOY, aggregate="none")
    search = toy_search([bound], infeasible_start="relax")
    p = search._p(np.zeros(1), np.eye(1))
    real_ipopt = search._ipopt

    def poor(x0, pp, cpu0, phase_one=0):
        r = real_ipopt(x0, pp, cpu0, phase_one)
        return dataclasses.replace(r, theta=np.array([0.0, 0.0]), value=-13.0, feasible=True)

    monkeypatch.setattr(search, "_ipopt", poor)
    res = search.solve(np.array([20.0, 3.0]), np.zeros(1), np.eye(1))
    np.testing.assert_allclose(res.theta, [2.0, 3.0], atol=1e-6)
    real_relaxed = search._relaxed

    def breaking(x0, pp, cpu0):
        r = real_relaxed(x0, pp, cpu0)
        return dataclasses.replace(r, value=100.0, feasible=False, violation=1.0)

    monkeypatch.setattr(search, "_relaxed", breaking)
    res = search.solve(np.array([20.0, 3.0]), np.zeros(1), np.eye(1))
    np.testing.assert_array_equal(res.theta, [0.0, 0.0])
    assert res.feasible and search._feasibility(res.theta, p)[0]


def test_relax_runs_the_phase_one_and_a_third_solve_when_neither_is_feasible():
    """|x| <= 0.5 with variance >= 1 has no feasible point: the constrained solve, the
    relaxed one and the solve after the phase one all end infeasible; the least violating
    of the three is returned, with the iterations of all three."""
    bound = StateBound(0, -0.5, 0.5, risk=RISK_TOY, aggregate="none")
    search = toy_search([bound], variance_floor=1.0, max_iter=20, infeasible_start="relax")
    with pytest.warns(SearchWarning, match="no policy that keeps the chance constraints"):
        res = search.solve(np.array([1.0, 1.0]), np.zeros(1), np.eye(1))
    assert not res.feasible and res.phase_one_iterations > 0
    one = toy_search([bound], variance_floor=1.0, max_iter=20, infeasible_start="relax")
    p = one._p(np.zeros(1), np.eye(1))
    first = one._ipopt(np.array([1.0, 1.0]), p, 0.0)
    relaxed = one._relaxed(np.array([1.0, 1.0]), p, 0.0)
    assert not first.feasible and not relaxed.feasible
    assert res.iterations > first.iterations + relaxed.iterations  # and the third solve
    assert res.constraint_violation <= min(first.violation, relaxed.violation) + 1e-9


def test_the_phase_one_keeps_its_own_iteration_budget(monkeypatch):
    """The phase one stops at ``PHASE_ONE_MAX_ITER`` iterations even when the search may
    take more (an infeasible problem: the phase one never reaches its margin)."""
    import tk_casadi.search as search_module

    bound = StateBound(0, -0.5, 0.5, risk=RISK_TOY, aggregate="none")
    unlimited = toy_search([bound], variance_floor=1.0, max_iter=300,
                           infeasible_start="phase_one")
    with pytest.warns(SearchWarning):
        free = unlimited.solve(np.array([1.0, 1.0]), np.zeros(1), np.eye(1))
    assert free.phase_one_iterations > 3
    monkeypatch.setattr(search_module, "PHASE_ONE_MAX_ITER", 3)
    capped = toy_search([bound], variance_floor=1.0, max_iter=300,
                        infeasible_start="phase_one")
    with pytest.warns(SearchWarning):
        res = capped.solve(np.array([1.0, 1.0]), np.zeros(1), np.eye(1))
    assert res.phase_one_iterations == 3 and not res.feasible
