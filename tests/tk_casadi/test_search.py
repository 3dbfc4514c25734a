"""Tests of :mod:`tk_casadi.search`: the policy-search NLP built once, solved many times.

Set-up (:mod:`tests.tk_casadi.rollout_cases`): the GP fitted on 40 cart-pole transitions,
an RBF policy with 4 basis functions (29 parameters), horizon 5, reward for moving the
cart to x = 0.5; the start is PILCO's initialisation (pseudo-targets 0.1 N(0, 1)), whose
predicted return is ~0.4 out of 5.

Returns reported by the search are compared with the independent NumPy rollout
(``tests.reference.numpy_rollout``) within :data:`~tests.reference.rounding.MULTIPLE`
times its rounding floor, measured here (the training points reordered, every number
moved by an ulp; :mod:`tests.reference.rounding`, as in ``test_rollout``); the shared
sweep's value and gradient against CasADi's AD within that multiple of the AD Function's
own floor (its inputs moved by an ulp). IPOPT's runs are deterministic on one machine and
build, so the improvement margins below are properties of this fixed problem, with a wide
margin (20 iterations reach ~2.1; the test asks for 1.0). Those margins were measured
without the fallback solve (:data:`FIXED`), which is tested on its own below.
"""

from __future__ import annotations

import os
import warnings

import numpy as np
import pytest

from tests.reference.numpy_rollout import np_expected_return
from tests.reference.rounding import (
    assert_all_within_floor,
    assert_within_floor,
    floor_of,
    floor_with_data,
)
from tests.tk_casadi.rollout_cases import (
    M0,
    S0,
    STATE_DIM,
    cartpole_data,
    cartpole_spec,
    rbf_policy,
    rbf_theta,
)
from tk_casadi.errors import DataError, SearchWarning
from tk_casadi.search import PolicySearch, SearchOptions, SearchResult

HORIZON = 5
MAX_ITER = 20
#: the settings under which this problem's margins were measured
FIXED = {"fallback_below": 0.0}


def options(**kwargs) -> SearchOptions:
    """SearchOptions with :data:`FIXED` unless a test sets those fields itself."""
    return SearchOptions(**{**FIXED, **kwargs})


@pytest.fixture(scope="module")
def problem():
    policy = rbf_policy(4)
    return cartpole_data(), policy, cartpole_spec(HORIZON), rbf_theta(policy, 1, target_scale=0.1)


@pytest.fixture(scope="module")
def search(problem):
    data, policy, spec, _ = problem
    return PolicySearch(data, policy, spec, options(max_iter=MAX_ITER))


def solve_quietly(search: PolicySearch, theta0, m0=M0, s0=S0, rng=None) -> SearchResult:
    """Solve; an iteration-limit SearchWarning is expected with this small budget."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SearchWarning)
        return search.solve(theta0, m0, s0, rng=rng)


@pytest.fixture(scope="module")
def first_result(search, problem):
    return solve_quietly(search, problem[3])


def reference_return(problem, theta, m0=M0, s0=S0) -> float:
    data, policy, spec, _ = problem
    return float(np_expected_return(data, policy, spec, theta, m0, s0)[0])


def assert_reference_return(value, problem, theta, m0=M0, s0=S0, what="return"):
    """``value`` is NumPy's return at ``theta`` up to the multiple of its rounding floor."""
    data, policy, spec, _ = problem

    def J(d, th, m, s):
        return float(np_expected_return(d, policy, spec, th, m, s)[0])

    floor = floor_with_data(J, data, theta, m0, s0)[0]
    assert_within_floor(value, J(data, theta, m0, s0), floor, what=what)


# ------------------------------------------------------------------- improvement
def test_search_improves_the_predicted_return(first_result, problem):
    res = first_result
    theta0 = problem[3]
    assert_reference_return(res.initial_return, problem, theta0)
    assert_reference_return(res.expected_return, problem, res.theta)
    assert res.expected_return > res.initial_return + 1.0
    assert res.expected_return <= HORIZON  # rewards are in [0, 1]
    assert res.iterations >= 1 and res.wall_time > 0 and len(res.statuses) == 1


def test_result_respects_the_parameter_bounds(first_result, search):
    lb, ub = search.policy.bounds()
    assert np.all(first_result.theta >= lb) and np.all(first_result.theta <= ub)


def test_expected_return_method_matches_numpy(search, problem, first_result):
    """The initial distribution is an NLP parameter: another one needs no rebuild."""
    s0 = 0.2**2 * np.eye(STATE_DIM)
    m0 = np.array([0.1, 0.0, -0.1, 0.2])
    assert_reference_return(search.expected_return(first_result.theta, m0, s0), problem,
                            first_result.theta, m0, s0)


def test_warm_start_from_the_result_does_not_get_worse(search, problem, first_result):
    again = solve_quietly(search, first_result.theta)
    assert_reference_return(again.initial_return, problem, first_result.theta)
    assert again.expected_return >= first_result.expected_return


def test_other_initial_distribution_same_nlp(search, problem):
    """Solving from another initial-state distribution uses the same NLP and improves on
    the start for that distribution."""
    m0 = np.array([-0.2, 0.0, 0.0, 0.0])
    res = solve_quietly(search, problem[3], m0=m0)
    # from this start the return is small (0.07): CasADi and NumPy differ by ~1e-10
    # absolute (2e-9 relative), the rounding level of the covariance sums
    assert_reference_return(res.initial_return, problem, problem[3], m0)
    assert_reference_return(res.expected_return, problem, res.theta, m0)
    assert res.expected_return > res.initial_return


# ------------------------------------------------------------------ tiny budgets
@pytest.mark.parametrize("options", [options(max_iter=1),
                                     options(max_wall_time=1e-4)],
                         ids=["max_iter=1", "max_wall_time=1e-4"])
def test_tiny_budget_warns_and_keeps_the_best_iterate(problem, options):
    data, policy, spec, theta0 = problem
    search = PolicySearch(data, policy, spec, options)
    with pytest.warns(SearchWarning, match="status"):
        res = search.solve(theta0, M0, S0)
    assert not res.success
    assert res.status not in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert res.statuses and not any(s == "Solve_Succeeded" for s in res.statuses)
    assert res.expected_return >= res.initial_return
    # after one step the return (0.66) and NumPy's differ by ~1e-9 absolute, which
    # rounding-level changes elsewhere move; a wrong iterate would differ by orders of
    # magnitude more than the floor
    assert_reference_return(res.expected_return, problem, res.theta)


# ---------------------------------------------------------------------- restarts
def test_restarts_need_an_rng(problem):
    data, policy, spec, theta0 = problem
    search = PolicySearch(data, policy, spec, options(max_iter=3, restarts=1))
    with pytest.raises(ValueError, match="rng"):
        search.solve(theta0, M0, S0)


def test_restarts_keep_the_best_solve(problem):
    """The first solve is deterministic, so with restarts the result can only be better
    than the same first solve alone."""
    data, policy, spec, theta0 = problem
    single = solve_quietly(PolicySearch(data, policy, spec, options(max_iter=5)), theta0)
    search = PolicySearch(data, policy, spec, options(max_iter=5, restarts=2))
    res = solve_quietly(search, theta0, rng=np.random.default_rng(0))
    assert len(res.statuses) == 3
    assert res.expected_return >= single.expected_return
    assert_reference_return(res.expected_return, problem, res.theta)


# ------------------------------------------------------ random starts and workers
def test_random_starts_need_an_rng(problem):
    data, policy, spec, theta0 = problem
    search = PolicySearch(data, policy, spec, options(max_iter=3, random_starts=1))
    with pytest.raises(ValueError, match="rng"):
        search.solve(theta0, M0, S0)


@pytest.fixture(scope="module")
def multistart(problem):
    """Warm start + 3 random starts, 6 iterations each, serial and over 2 processes."""
    data, policy, spec, theta0 = problem
    out = {}
    for workers in (1, 2):
        search = PolicySearch(data, policy, spec,
                              options(max_iter=6, random_starts=3, workers=workers))
        out[workers] = solve_quietly(search, theta0, rng=np.random.default_rng(7))
    return out


def test_parallel_starts_give_the_serial_result(multistart):
    serial, parallel = multistart[1], multistart[2]
    np.testing.assert_array_equal(parallel.theta, serial.theta)
    assert parallel.expected_return == serial.expected_return
    assert parallel.statuses == serial.statuses and len(serial.statuses) == 4
    assert (parallel.iterations, parallel.evaluations) == (serial.iterations,
                                                           serial.evaluations)
    for a, b in zip(parallel.trace, serial.trace, strict=True):
        np.testing.assert_array_equal(a, b)


def test_multistart_keeps_the_best_of_the_single_solves(problem, multistart):
    """Each start solved alone (the random ones re-drawn from the same seed): the
    multi-start result is the best of them, and its return is the NumPy rollout's."""
    data, policy, spec, theta0 = problem
    single = PolicySearch(data, policy, spec, options(max_iter=6))
    rng = np.random.default_rng(7)
    starts = [theta0] + [single.random_start(rng, M0, S0) for _ in range(3)]
    returns = [solve_quietly(single, x0).expected_return for x0 in starts]
    assert len(set(returns)) > 1  # the starts lead to different points
    res = multistart[2]
    assert res.expected_return == max(returns)
    assert_reference_return(res.expected_return, problem, res.theta)


def test_random_start_margin_keeps_the_warm_start_result(problem, multistart):
    """The same four solves; with a margin no random start can clear, the warm start's
    result is kept; with none, the best solve wins and is the one reported."""
    data, policy, spec, theta0 = problem
    free = multistart[1]
    assert free.best_start > 0  # on this problem a random start beats the warm start
    assert free.expected_return == max(free.start_returns)
    assert free.start_returns[free.best_start] == free.expected_return
    opts = options(max_iter=6, random_starts=3, random_start_margin=1e6)
    held = solve_quietly(PolicySearch(data, policy, spec, opts), theta0,
                         rng=np.random.default_rng(7))
    assert held.start_returns == free.start_returns  # same solves, other choice
    assert held.best_start == 0 and held.expected_return == held.start_returns[0]


def test_min_improvement_keeps_the_start_unless_the_gain_is_large(problem, first_result):
    """From the first result (a point the warm start cannot improve much in 20 more
    iterations) a 50 % gain is out of reach, so the start is kept; from PILCO's
    initialisation the gain is ~5x, so the solve's point is taken."""
    data, policy, spec, theta0 = problem
    search = PolicySearch(data, policy, spec, options(max_iter=MAX_ITER,
                                                            min_improvement=0.5))
    kept = solve_quietly(search, first_result.theta)
    assert kept.best_start == -1 and kept.success
    np.testing.assert_array_equal(kept.theta, first_result.theta)
    assert kept.expected_return == kept.initial_return
    assert max(kept.start_returns) > kept.initial_return  # the solve did improve a bit
    taken = solve_quietly(search, theta0)
    assert taken.best_start == 0
    assert taken.expected_return > 1.5 * taken.initial_return


class _FailingInChild(PolicySearch):
    def _solve_once(self, theta0, p):
        if os.getpid() != PARENT_PID:
            raise FloatingPointError("boom in the worker")
        return super()._solve_once(theta0, p)


PARENT_PID = os.getpid()


def test_a_failing_worker_raises_with_its_traceback(problem):
    data, policy, spec, theta0 = problem
    search = _FailingInChild(data, policy, spec,
                             options(max_iter=2, random_starts=1, workers=2))
    with pytest.raises(RuntimeError, match="boom in the worker"):
        solve_quietly(search, theta0, rng=np.random.default_rng(0))


# ----------------------------------------------------------------- stall stop
def test_stall_stop_ends_where_the_trace_says(problem):
    """The stalled solve follows the full solve's path and stops at the first iterate at
    which the best return gained less than the tolerance over the last k iterations."""
    data, policy, spec, theta0 = problem
    full = solve_quietly(PolicySearch(data, policy, spec, options(max_iter=20)), theta0)
    best = np.maximum.accumulate(full.trace[0])
    k, tol = 3, 0.05
    stop = next(i for i in range(k, len(best)) if best[i] - best[i - k] < tol)
    assert stop < 20  # the criterion fires inside the budget on this problem
    opts = options(max_iter=20, stall_iterations=k, stall_tolerance=tol,
                         stall_relative=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SearchWarning)  # a stall is a normal end
        res = PolicySearch(data, policy, spec, opts).solve(theta0, M0, S0)
    assert res.status == "Stalled" and res.success
    np.testing.assert_array_equal(res.trace[0], full.trace[0][:stop + 1])
    assert res.expected_return == best[stop]


def test_relative_stall_stop_ends_where_the_trace_says(problem):
    """With ``stall_relative`` the progress needed over the window is that fraction of the
    best return so far (when larger than the absolute tolerance): the solve stops at the
    first iterate where the trace's gain falls below it, and not before."""
    data, policy, spec, theta0 = problem
    full = solve_quietly(PolicySearch(data, policy, spec, options(max_iter=20)), theta0)
    best = np.maximum.accumulate(full.trace[0])
    k, tol = 3, 1e-12
    gains = np.array([best[i] - best[i - k] for i in range(k, len(best))])
    ratios = gains / np.abs(best[k:])
    assert gains.min() > tol  # the absolute tolerance alone would not stop this solve
    rel = float(np.median(ratios))
    stop = next(i for i in range(k, len(best))
                if best[i] - best[i - k] < max(tol, rel * abs(best[i])))
    assert k <= stop < 20
    opts = options(max_iter=20, stall_iterations=k, stall_tolerance=tol,
                         stall_relative=rel)
    with warnings.catch_warnings():
        warnings.simplefilter("error", SearchWarning)
        res = PolicySearch(data, policy, spec, opts).solve(theta0, M0, S0)
    assert res.status == "Stalled" and res.success
    np.testing.assert_array_equal(res.trace[0], full.trace[0][:stop + 1])
    assert res.expected_return == best[stop]


# ----------------------------------------------------------------- fallback solve
@pytest.mark.parametrize("below", [0.0, 0.25, 1.0])
def test_fallback_solve_is_the_better_of_two_scalings_when_low(problem, below):
    """A search whose result is below ``fallback_below`` of the horizon solves again from
    the warm start with the other L-BFGS scaling and keeps the better result: the same as
    two separate searches, one per scaling, and no second solve when the result is high
    enough. (On this problem 20 iterations reach ~2.1 of H = 5; 0.25 of 5 is 1.25.)"""
    data, policy, spec, theta0 = problem
    alone = {init: solve_quietly(PolicySearch(data, policy, spec, options(
        max_iter=MAX_ITER, lbfgs_initialization=init, fallback_below=0.0)), theta0)
        for init in ("scalar2", "scalar1")}
    first, second = alone["scalar2"], alone["scalar1"]
    assert first.expected_return != second.expected_return  # two different paths
    res = solve_quietly(PolicySearch(data, policy, spec, options(
        max_iter=MAX_ITER, fallback_below=below)), theta0)
    if first.expected_return >= below * HORIZON:  # high enough: one solve
        assert below < 1.0
        assert res.statuses == first.statuses and res.iterations == first.iterations
        assert res.expected_return == first.expected_return
        return
    assert below == 1.0
    assert res.statuses == [first.statuses[0], f"{second.statuses[0]} (fallback scalar1)"]
    assert res.iterations == first.iterations + second.iterations
    assert res.evaluations == first.evaluations + second.evaluations
    np.testing.assert_array_equal(res.trace[1], second.trace[0])
    best = max(first, second, key=lambda r: r.expected_return)
    assert res.expected_return == best.expected_return
    assert res.best_start == (0 if best is first else 1)
    np.testing.assert_array_equal(res.theta, best.theta)


def test_lbfgs_init_val_sets_the_first_step(problem):
    """``lbfgs_init_val`` is IPOPT's ``limited_memory_init_val``: the same path as that
    option given directly, and another path than IPOPT's default 1 (the first trial step
    is ``-gradient / lbfgs_init_val``, so the line search starts elsewhere)."""
    data, policy, spec, theta0 = problem

    def run(**kw):
        return solve_quietly(PolicySearch(data, policy, spec, options(
            max_iter=MAX_ITER, fallback_below=0.0, **kw)), theta0)

    named = run(lbfgs_init_val=50.0)
    direct = run(lbfgs_init_val=1.0, ipopt_options={"limited_memory_init_val": 50.0})
    np.testing.assert_array_equal(named.trace[0], direct.trace[0])
    assert named.evaluations == direct.evaluations
    assert not np.array_equal(named.trace[0], run(lbfgs_init_val=1.0).trace[0])


def test_fallback_solve_takes_its_own_first_step(problem):
    """The fallback solve runs with ``fallback_init_val`` as its first-step scaling, not
    the first solve's ``lbfgs_init_val``: its trace is that of a search made with the
    fallback's settings alone."""
    data, policy, spec, theta0 = problem
    alone = solve_quietly(PolicySearch(data, policy, spec, options(
        max_iter=MAX_ITER, lbfgs_initialization="scalar1", lbfgs_init_val=1.0)), theta0)
    res = solve_quietly(PolicySearch(data, policy, spec, options(
        max_iter=MAX_ITER, lbfgs_init_val=1e3, fallback_below=1.0,
        fallback_init_val=1.0)), theta0)
    assert len(res.statuses) == 2
    np.testing.assert_array_equal(res.trace[1], alone.trace[0])


def test_no_fallback_solve_with_the_searchs_own_scaling(problem):
    """A fallback with the scaling the search already used would repeat its solve: none."""
    data, policy, spec, theta0 = problem
    res = solve_quietly(PolicySearch(data, policy, spec, options(
        max_iter=MAX_ITER, lbfgs_initialization="scalar1", fallback_below=1.0)), theta0)
    assert len(res.statuses) == 1 and "fallback" not in res.statuses[0]


def test_shared_sweep_gives_casadis_derivatives_and_caches_them(problem, search):
    """The NLP objective's value and gradient equal CasADi's AD of the return (and central
    differences); a gradient request at the last value's point costs no evaluation, and
    after a point whose gradient was never asked for the next value is computed alone."""
    import casadi as ca

    data, policy, spec, theta0 = problem
    sweep = search._sweep
    assert sweep is not None
    p = search._p(M0, S0)
    th, pp = ca.MX.sym("th", theta0.size), ca.MX.sym("pp", p.size)
    J = search._objective(th, pp)
    ad = ca.Function("ad", [th, pp], [-J, ca.gradient(-J, th), ca.gradient(-J, pp)])
    f_ad, gx_ad, gp_ad = (np.array(v, dtype=float).ravel() for v in ad(theta0, p))


    def ad_outputs(x, q):
        return [np.array(v, dtype=float).ravel() for v in ad(x, q)]

    floors = floor_of(ad_outputs, theta0, p)  # rounding only: AD's own floor
    nv, nvg = sweep.n_value, sweep.n_value_grad
    assert_within_floor(sweep.value(theta0, p), f_ad[0], floors[0], what="value")
    gx, gp = sweep.gradients(theta0, p)
    assert (sweep.n_value, sweep.n_value_grad) == (nv, nvg + 1)  # one sweep for both
    assert_all_within_floor([gx, gp], [gx_ad, gp_ad], floors[1:], what="gradients")
    # central differences of the plain return, with a tolerance from what was measured:
    # the truncation error, estimated by the change of the difference quotient when the
    # step is doubled, and 10x the return's own rounding noise at the two points (its
    # floor, 2-5e-10 on an AVX-512 EPYC, native and x86-64-v2 builds) over the step: about
    # 1e-5, where the quotients missed by 1-6e-7 there (a fixed 1e-3 relative tolerance at
    # a step of 1e-4 failed on that CPU's x86-64-v2 build: noise / step was 6e-6)
    def minus_objective(x):
        return -float(search._objective(x, p))

    def quotient(i, h):
        e = np.zeros(theta0.size)
        e[i] = h
        return (minus_objective(theta0 + e) - minus_objective(theta0 - e)) / (2 * h), e

    eps = 3e-4
    for i in (0, theta0.size // 2, theta0.size - 1):
        fd, e = quotient(i, eps)
        truncation = abs(quotient(i, 2 * eps)[0] - fd)
        noise = max(floor_of(minus_objective, theta0 + e)[0],
                    floor_of(minus_objective, theta0 - e)[0])
        tol = truncation + 10 * noise / eps
        assert abs(fd - gx[i]) <= tol, (i, fd, gx[i], truncation, noise)
        assert tol < 0.01 * np.max(np.abs(gx))  # still a check: 1 % of the largest entry
    # through CasADi, as IPOPT calls it: the Jacobian Callback reads the same cache
    f_cb = ca.Function("cb", [th, pp], [sweep(th, pp), ca.gradient(sweep(th, pp), th)])
    x1 = theta0 + 0.01
    v1, g1 = f_cb(x1, p)
    assert_within_floor(np.array(g1).ravel(), ad_outputs(x1, p)[1],
                        floor_of(ad_outputs, x1, p)[1], what="gradient through CasADi")
    # a value whose gradient is never asked for (a rejected trial point) ...
    sweep.value(x1 + 0.02, p)
    before = (sweep.n_value, sweep.n_value_grad)
    sweep.value(x1 + 0.01, p)  # ... makes the next value a value-only evaluation
    assert (sweep.n_value, sweep.n_value_grad) == (before[0] + 1, before[1])
    sweep.gradients(x1 + 0.01, p)  # whose gradient then needs a sweep of its own
    assert sweep.n_value_grad == before[1] + 1


def test_shared_sweep_solves_as_casadis_own_gradient(problem, search, first_result):
    """The same solve without the shared sweep (CasADi's gradient Function) follows the
    same path: the two evaluate the same closed forms and differ by rounding only.

    IPOPT amplifies rounding along the way: from a start moved by an ulp the returns of
    the iterates drift from ~1e-10 (first iterates) to ~1e-6 (iteration 19) and ~2e-3
    (iteration 20), and the end point by up to 0.4 in theta. So the floor is measured
    per iterate, as the spread of the shared-sweep solve over starts moved by an ulp, and
    the plain solve's returns must stay within the multiple of it, iterate by iterate
    (the end point's theta is not compared: its floor allows anything)."""
    data, policy, spec, theta0 = problem
    plain = PolicySearch(data, policy, spec,
                         options(max_iter=MAX_ITER, value_with_gradient=False))
    assert plain._sweep is None
    res = solve_quietly(plain, theta0)
    assert res.iterations == first_result.iterations

    def returns_of_the_iterates(theta_start):
        return list(solve_quietly(search, theta_start).trace[0])

    floors = floor_of(returns_of_the_iterates, theta0)
    assert len(res.trace[0]) == len(floors) > 10
    assert_all_within_floor(list(res.trace[0]), list(first_result.trace[0]), floors,
                            what="returns of the iterates")
    assert res.expected_return == max(res.trace[0])


def test_ipopt_options_override(problem):
    data, policy, spec, theta0 = problem
    opts = options(max_iter=20, ipopt_options={"max_iter": 2})
    res = solve_quietly(PolicySearch(data, policy, spec, opts), theta0)
    assert res.iterations == 2 and res.status == "Maximum_Iterations_Exceeded"


# ---------------------------------------------------------------- bad arguments
@pytest.mark.parametrize(("kwargs", "field"), [
    ({"max_iter": 0}, "max_iter"),
    ({"max_iter": -5}, "max_iter"),
    ({"max_wall_time": -1.0}, "max_wall_time"),
    ({"max_wall_time": 0.0}, "max_wall_time"),
    ({"max_wall_time": float("nan")}, "max_wall_time"),
    ({"tol": 0.0}, "tol"),
    ({"restarts": -1}, "restarts"),
    ({"restart_scale": 0.0}, "restart_scale"),
    ({"hessian": "bfgs"}, "hessian"),
    ({"hessian": "exact"}, "hessian"),  # the compiled kernel has no second derivatives
    ({"max_iter": 2.5}, "max_iter"),
    ({"random_starts": -1}, "random_starts"),
    ({"workers": 0}, "workers"),
    ({"workers": True}, "workers"),
    ({"stall_iterations": -1}, "stall_iterations"),
    ({"stall_tolerance": 0.0}, "stall_tolerance"),
    ({"stall_relative": -1e-3}, "stall_relative"),
    ({"stall_relative": float("nan")}, "stall_relative"),
    ({"ipopt_options": [("max_iter", 3)]}, "ipopt_options"),
    ({"lbfgs_initialization": "scalar9"}, "lbfgs_initialization"),
    ({"random_start_margin": -0.1}, "random_start_margin"),
    ({"min_improvement": -1.0}, "min_improvement"),
    ({"precompute_policy": 1}, "precompute_policy"),
    ({"lbfgs_init_val": 0.0}, "lbfgs_init_val"),
    ({"lbfgs_init_val": float("nan")}, "lbfgs_init_val"),
    ({"fallback_below": -0.1}, "fallback_below"),
    ({"fallback_below": float("inf")}, "fallback_below"),
    ({"fallback_initialization": "scalar9"}, "fallback_initialization"),
    ({"fallback_init_val": -1.0}, "fallback_init_val"),
])
def test_bad_option_is_rejected_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=f"SearchOptions.{field}"):
        SearchOptions(**kwargs)


def test_exact_hessian_without_the_kernel_is_accepted():
    assert options(hessian="exact", use_kernel=False).hessian == "exact"


@pytest.mark.parametrize("what", ["theta0", "m0", "s0"])
def test_bad_solve_arguments_are_rejected(search, problem, what):
    theta0 = problem[3]
    args = {"theta0": theta0, "m0": M0, "s0": S0}
    args[what] = {"theta0": theta0[:-1], "m0": M0[:-1], "s0": S0[:-1]}[what]
    with pytest.raises(DataError, match=what):
        search.solve(args["theta0"], args["m0"], args["s0"])


@pytest.mark.parametrize("what, bad, match", [
    ("theta0", "nan", "theta0 has 1 non-finite"),
    ("m0", "nan", "m0 has 1 non-finite"),
    ("s0", -1.0, "s0 is not positive semi-definite"),
    ("s0", "asym", "s0 is not symmetric"),
])
def test_non_finite_or_invalid_starts_are_rejected(search, problem, what, bad, match):
    """A NaN start used to give a NaN policy with a finite return; a negative or
    asymmetric initial covariance gave meaningless returns."""
    args = {"theta0": problem[3].copy(), "m0": M0.copy(), "s0": S0.copy()}
    if bad == "nan":
        args[what][0] = np.nan
    elif bad == "asym":
        args[what][0, 1] += 0.1
    else:
        args[what] = bad * np.eye(len(M0))
    with pytest.raises(DataError, match=match):
        search.solve(args["theta0"], args["m0"], args["s0"])
    with pytest.raises(DataError, match=match.replace("theta0", "theta")):
        search.expected_return(args["theta0"], args["m0"], args["s0"])
