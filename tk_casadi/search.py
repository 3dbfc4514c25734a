"""Policy search: maximise the expected return as an IPOPT-solved NLP.

The NLP is built **once per dynamics model** (:class:`PolicySearch`) and solved many times
(warm starts, restarts, other initial-state distributions, which enter as NLP
parameters). Decision variables are the policy's flat parameters; the objective is minus
the expected return of :func:`tk_casadi.rollout.build_return_function`; gradients are
CasADi's reverse-mode AD; the Hessian is IPOPT's limited-memory approximation.

By default the NLP's objective is a thin Callback (``SearchOptions.value_with_gradient``)
over two CasADi Functions of that graph, the return and the return with its gradient: each
value IPOPT asks for comes with the gradient from one sweep, which IPOPT's gradient request
at an accepted point then reads. Measured on the swing-up study (seeds 0-9, quiet machine,
the same 40 searches): median search 9.7 -> 6.9 s, with bit-identical policies and rewards.

IPOPT failures (restoration failure, NaN, iteration or time limit) never raise: the best
iterate seen (recorded by an iteration callback) is kept and the status is reported.

With ``constraints`` (chance constraints on the predicted states,
:class:`tk_casadi.constraints.StateBound`) the NLP gets inequality rows ``g <= 0`` built
from the same rollout's per-step means and variances, with their Jacobians from the same
graph (one sweep for the value and the Jacobian of ``[f; g]``,
:class:`tk_casadi.constraints.ConstrainedSweep`). An infeasible start is IPOPT's to handle
(its filter line search and, when that stalls, its feasibility restoration phase). The
best iterate is then the best *feasible* one (``g <= constr_viol_tol``, IPOPT's own
tolerance, 1e-4 by default); a search that saw no feasible point returns the least
infeasible one with ``SearchResult.feasible = False`` and a :class:`SearchWarning`.
"""

from __future__ import annotations

import multiprocessing
import time
import traceback
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from tk_casadi.constraints import (
    ConstrainedSweep,
    StateBound,
    nlp_constraints,
    step_constraints,
)
from tk_casadi.errors import DataError, OptionError, SearchWarning
from tk_casadi.policy import Policy
from tk_casadi.rollout import (
    DynamicsData,
    RolloutSpec,
    augmented_moments,
    build_return_function,
)
from tk_casadi.symbolic import BufferCallback, FunctionCallback
from tk_casadi.validation import Fields, check_covariance, check_finite

__all__ = ["PolicySearch", "SearchOptions", "SearchResult"]


#: IPOPT's ``limited_memory_initialization`` choices
LBFGS_INITIALIZATIONS = ("scalar1", "scalar2", "scalar3", "scalar4", "constant")

#: the rules of ``SearchOptions.infeasible_start``
INFEASIBLE_STARTS = ("both", "phase_one", "ipopt_first", "fallback", "relax")


@dataclass(frozen=True)
class SearchOptions:
    """Settings of one policy optimisation.

    Attributes
    ----------
    max_iter : int
        IPOPT iteration limit per solve.
    max_wall_time : float
        Wall-clock budget in seconds per solve (IPOPT's ``max_wall_time``).
    tol : float
        IPOPT's convergence tolerance. Small by default so that a search spends its
        iteration budget, as PILCO's fixed number of line searches does: with 1e-5 the
        cart-pole searches stopped after 5-9 s on "acceptable" points.
    restarts : int
        Extra solves from the best point perturbed by ``restart_scale``; the best is kept.
    restart_scale : float
        Relative size of the restart perturbation.
    hessian : str
        ``"limited-memory"`` (default) or ``"exact"`` (needs ``use_kernel=False``).
    verbose : bool
        Print IPOPT's iteration log.
    use_kernel : bool
        Use the compiled pair-sum routine for the GP covariance
        (see :mod:`tk_casadi.native.pairsum`).
    random_starts : int
        Extra solves from fresh random policy parameters (the policy's own initialisation
        around the initial-state distribution, drawn from the ``rng`` given to
        :meth:`PolicySearch.solve`), beside the solve from the warm start. The solve with
        the best predicted return wins (ties: the earlier start, the warm start first).
    workers : int
        Processes over which the independent solves (warm start and random starts) are
        spread. Needs the ``fork`` start method (Linux); where it is missing the solves
        run one after the other. The result is the same either way: every start is drawn
        before any solve and each solve is deterministic.
    stall_iterations : int
        Stop a solve once its best predicted return has improved by less than
        ``stall_tolerance`` (or ``stall_relative`` of itself, the larger) over the last
        ``stall_iterations`` IPOPT iterations
        (0: never; the solve runs to ``max_iter``). Such a solve reports status
        ``"Stalled"``, which counts as success. Default 25, as in the swing-up study.
    stall_tolerance : float
        Improvement of the predicted return (in reward units) that counts as progress.
    stall_relative : float
        The same as a fraction of the best predicted return so far: progress over the
        window is an improvement of more than ``max(stall_tolerance, stall_relative *
        |best return|)`` (0: the absolute tolerance alone). Default 5e-3: a search at a
        return of 25 stops once it gains less than 0.125 in 25 iterations, about the
        model's own error on the return of the policy it then runs. On the cart-pole x2
        runs it cut the searches' iterations by 35-40 % and a run's CPU by a quarter to a
        third, with the learning as good or better at 10 seeds (``docs/pilco_engine.md``).
    random_start_margin : float
        A solve from a random start replaces the warm start's result only when its
        predicted return is higher by more than this fraction of the warm start's (0: any
        improvement). A random start ends far from the policies the data came from, where
        the model is least tested.
    min_improvement : float
        Keep the starting policy ``theta0`` unless the best solve's predicted return beats
        the start's by more than this fraction of ``|J(theta0)|`` (0: any improvement).
        The start is the policy that just ran on the plant, where the model has data; a
        small predicted gain elsewhere is within the model's error off its data.
    lbfgs_initialization : str
        IPOPT's ``limited_memory_initialization``: the scaling ``sigma I`` of the
        limited-memory Hessian between updates. ``"scalar1"`` (IPOPT's default,
        ``sigma = s'y / s's``) or ``"scalar2"`` (``sigma = y'y / s'y``, the usual L-BFGS
        choice: larger, so shorter first trial steps and fewer line-search backtracks), or
        ``"scalar3"``, ``"scalar4"``, ``"constant"``. Default ``"scalar2"``: with
        ``"scalar1"`` the cart-pole searches took 5-7 objective evaluations per iteration
        (the line search backtracking), with ``"scalar2"`` 1.1-1.5 (issue 22).
    lbfgs_init_val : float
        IPOPT's ``limited_memory_init_val``: the multiple ``sigma`` of the identity that
        stands for the Hessian in a solve's first iteration, before any update, so that
        the first trial step is ``-gradient / sigma`` (on IPOPT's scaled problem).
        Default 1 (IPOPT's). On the cart-pole that first step was 25 long where the
        accepted steps are 1e-3 to 2e-2, and the line search halved it 11 times (12-17
        of a search's evaluations); 1e3 cuts that to 3-8 and a run's evaluations per
        iteration to 1.3-1.5, but with ``"scalar2"`` the short steps can stay short:
        on a linear-policy task the search then crept (steps of 0.01 for 40
        iterations, return 7.9 where 1 reaches 11.9 in 20) and 3 of 100 seeds failed
        to learn, against 0 (``docs/pilco_engine.md``). So it stays 1.
    fallback_below : float
        A second solve from the warm start with ``fallback_initialization``'s L-BFGS
        scaling when the search's best predicted return is below this fraction of the
        horizon ``H`` (the saturating reward is at most 1 a step, so ``H`` bounds the
        return); the better of the two is kept (0: never). Default 0.25: on the cart-pole
        x2 runs, ``"scalar2"``'s short first steps left some PILCO searches in a basin of
        predicted returns 2-4 of 40 (a policy that swings the pole part way), which
        ``"scalar1"``'s longer steps leave (``docs/pilco_engine.md``). Only for the GP
        rollout's return: a search on a ``return_function`` of the caller's, whose scale
        is its own, makes no fallback solve.
    fallback_initialization : str
        The L-BFGS scaling of that second solve (``lbfgs_initialization``'s choices);
        default ``"scalar1"``. When it is ``lbfgs_initialization`` itself (and
        ``fallback_init_val`` is ``lbfgs_init_val``) there is no fallback solve: it would
        repeat the first.
    fallback_init_val : float
        ``lbfgs_init_val`` of that second solve; default 1 (IPOPT's): a first step as long
        as the gradient (with ``lbfgs_init_val = 1e3`` in both solves a cart-pole PILCO
        run stayed at a predicted return of 0.0 through all eight searches: on a flat
        return the short first step does not leave).
    watchdog : bool
        Keep IPOPT's watchdog line-search procedure (``watchdog_shortened_iter_trigger``
        10). Off by default: on the cart-pole it made the iterates jump away from the best
        point every ~13 iterations and sometimes not come back.
    ipopt_options : dict
        Further IPOPT options (names without the ``ipopt.`` prefix); they override the
        settings above.
    value_with_gradient : bool
        Compute the gradient in the same sweep as every objective value IPOPT asks for
        and keep it for IPOPT's gradient request at that point (``_SharedSweep``),
        instead of letting CasADi run the forward pass a second time inside the
        gradient. It saves one forward pass per accepted point and wastes a reverse pass
        at the first rejected trial point of a line search. The values equal the plain
        return's up to rounding (from the compiled routine's derivative branch: about
        1e-9 relative on the swing-up, up to 8e-8 in the cart-pole transfer runs, where
        the variance sums cancel more); on the swing-up study IPOPT took the same path either way
        (bit-identical policies and rewards on seeds 0-9). Ignored with
        ``hessian="exact"``, which needs CasADi's own derivatives.
    precompute_policy : bool
        Compute the policy's theta-only part (the RBF network's N x N solve) once per
        return instead of in each of the H steps
        (:func:`~tk_casadi.rollout.build_return_function`): about 10 ms less per return +
        gradient with 50 RBFs and H = 40 (0.0285 -> 0.0178 s at n = 40). The return is
        bit-identical, the gradient equal to rounding, but that moves IPOPT's path (a
        cart-pole run ended with other rewards), so it is off until a 10-seed check
        shows that learning is not worse (issue 22).
    infeasible_start : str
        What a constrained search does from a start that breaks its constraints.
        ``"both"`` (default): IPOPT solves from that start (its filter line search and
        feasibility restoration) and again from the point of a phase one (minimise the
        largest constraint row, without the return), and the better feasible result is
        kept: two solves whenever the start is infeasible. ``"phase_one"``: the phase
        one, then one solve. ``"ipopt_first"``: one solve from the start, and the phase
        one with a second solve only when it saw no feasible point. ``"fallback"``: as
        ``"ipopt_first"``, and the second solve also when the first ended below the
        start's predicted return. ``"relax"``: IPOPT solves from the start with the
        constraints and again without them (the return alone), and the better of the two
        results that keeps the constraints is kept; the phase one and a third solve only
        when neither does. On the 1.0 m cart-pole track each single rule drove some
        swing-up policies to standing still, where the saturating reward has no gradient;
        an unconstrained solve from such a start ended at a policy that kept the
        constraint with a far higher return (docs/constraints.md). Without constraints it
        has no effect.
    """

    max_iter: int = 60
    max_wall_time: float = 60.0
    tol: float = 1e-8
    restarts: int = 0
    restart_scale: float = 0.1
    hessian: str = "limited-memory"
    verbose: bool = False
    use_kernel: bool = True
    random_starts: int = 0
    workers: int = 1
    stall_iterations: int = 25
    stall_tolerance: float = 1e-2
    stall_relative: float = 5e-3
    random_start_margin: float = 0.0
    min_improvement: float = 0.0
    lbfgs_initialization: str = "scalar2"
    lbfgs_init_val: float = 1.0
    fallback_below: float = 0.25
    fallback_initialization: str = "scalar1"
    fallback_init_val: float = 1.0
    watchdog: bool = False
    ipopt_options: dict = field(default_factory=dict, hash=False)
    value_with_gradient: bool = True
    precompute_policy: bool = False
    infeasible_start: str = "both"

    def __post_init__(self) -> None:
        f = Fields(self)
        f.integer("max_iter", "workers", minimum=1)
        f.integer("restarts", "random_starts", "stall_iterations", minimum=0)
        f.real("max_wall_time", "tol", "restart_scale", "stall_tolerance", above=0)
        f.real("random_start_margin", "min_improvement", "stall_relative", minimum=0)
        f.choice("hessian", ("limited-memory", "exact"))
        f.choice("infeasible_start", INFEASIBLE_STARTS)
        for name in ("lbfgs_initialization", "fallback_initialization"):
            f.choice(name, LBFGS_INITIALIZATIONS)
        f.real("fallback_below", minimum=0)
        f.real("lbfgs_init_val", "fallback_init_val", above=0)
        f.boolean("verbose", "use_kernel", "watchdog", "value_with_gradient",
                  "precompute_policy")
        f.instance("ipopt_options", dict)
        f.require(all(isinstance(k, str) for k in self.ipopt_options),
                  f"must have string keys, got {self.ipopt_options!r}", field="ipopt_options")
        # the compiled pair sum has first derivatives only: IPOPT's Hessian of the
        # Lagrangian cannot be built through it
        f.require(not (self.hessian == "exact" and self.use_kernel),
                  "='exact' needs use_kernel=False (the compiled pair-sum routine has no "
                  "second derivatives)", field="hessian")


@dataclass
class SearchResult:
    """Outcome of :meth:`PolicySearch.solve`.

    Attributes
    ----------
    theta : (P,) best policy parameters found
    expected_return : float, predicted return at ``theta``
    initial_return : float, predicted return at the starting point
    status : str, IPOPT's return status of the solve that produced ``theta``
    success : bool, whether that solve reported success
    iterations : int, total IPOPT iterations over all solves
    wall_time : float, seconds
    statuses : list of str, the status of every solve (first, then restarts)
    evaluations : int, objective evaluations over all solves (IPOPT's ``nlp_f`` calls,
        line-search trial points included)
    gradient_evaluations : int, objective-gradient evaluations over all solves
    trace : list of (iterations,) arrays, the predicted return at every IPOPT iterate of
        each solve (the objective trace)
    cpu_time : float, CPU seconds of the solves on the longest chain of work that ran one
        after the other (the busiest worker's solves plus the restarts); with one worker
        the CPU time of all solves. Unlike ``wall_time`` it hardly depends on other load.
    best_start : int, which solve produced ``theta``: 0 the warm start, 1 .. random_starts
        the random starts, then the restarts, then the fallback solve
        (``SearchOptions.fallback_below``); -1 if ``theta`` is the starting point (no
        solve beat it, or not by ``min_improvement``)
    start_returns : list of float, the predicted return each solve ended with
    feasible : bool, whether ``theta`` meets the search's chance constraints (True without
        constraints); False only when no iterate of any solve, nor the start, met them
    constraint_violation : float, the largest per-step constraint value at ``theta``
        (:func:`tk_casadi.constraints.step_constraints`, in the state's units; <= 0 when
        every step keeps its bound, up to IPOPT's ``constr_viol_tol``); NaN without
        constraints
    phase_one_iterations : int, IPOPT iterations spent over all solves in the phase one
        that first makes an infeasible start feasible (:meth:`PolicySearch.solve`); they
        are not in ``iterations``
    """

    theta: np.ndarray
    expected_return: float
    initial_return: float
    status: str
    success: bool
    iterations: int
    wall_time: float
    statuses: list[str] = field(default_factory=list)
    evaluations: int = 0
    gradient_evaluations: int = 0
    trace: list[np.ndarray] = field(default_factory=list)
    cpu_time: float = 0.0
    best_start: int = 0
    start_returns: list[float] = field(default_factory=list)
    feasible: bool = True
    constraint_violation: float = float("nan")
    phase_one_iterations: int = 0


@dataclass
class _Solve:
    """One IPOPT solve: best iterate, its predicted return and the solver's counters."""

    theta: np.ndarray
    value: float
    status: str
    success: bool
    iterations: int
    evaluations: int
    gradient_evaluations: int
    trace: np.ndarray
    cpu_time: float
    feasible: bool = True
    violation: float = float("nan")  # largest NLP constraint row at theta
    phase_one_iterations: int = 0


class _IterationCallback(ca.Callback):
    """What IPOPT's iteration callbacks share: the inputs are ``nlpsol``'s outputs at the
    iterate (``nx`` variables, ``ng`` constraint rows, ``np_`` parameters), the output a
    flag, nonzero to stop the solve."""

    nx: int
    ng: int
    np_: int

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        n = ca.nlpsol_out(i)
        size = {"f": 1, "x": self.nx, "lam_x": self.nx, "g": self.ng, "lam_g": self.ng,
                "lam_p": self.np_}[n]
        return ca.Sparsity.dense(size, 1)


class _BestIterate(_IterationCallback):
    """IPOPT iteration callback that remembers the iterate with the lowest objective."""

    def __init__(self, nx: int, ng: int, np_: int, stall_iterations: int = 0,
                 stall_tolerance: float = 0.0, stall_relative: float = 0.0) -> None:
        ca.Callback.__init__(self)
        self.nx, self.ng, self.np_ = nx, ng, np_
        self.stall_iterations, self.stall_tolerance = stall_iterations, stall_tolerance
        self.stall_relative = stall_relative
        self.reset()
        self.construct("best_iterate", {})

    def reset(self) -> None:
        self.best_f = np.inf
        self.best_x: np.ndarray | None = None
        self.trace: list[float] = []
        self.best_so_far: list[float] = []  # lowest objective up to each iterate
        self.stalled = False

    def eval(self, arg):
        f = float(arg[1])
        self.trace.append(f)
        if np.isfinite(f) and f < self.best_f:
            self.best_f = f
            self.best_x = np.array(arg[0]).reshape(-1)
        self.best_so_far.append(self.best_f)
        k = self.stall_iterations
        if k and len(self.best_so_far) > k and (
                self.best_so_far[-k - 1] - self.best_f
                < max(self.stall_tolerance, self.stall_relative * abs(self.best_f))):
            self.stalled = True
            return [1]  # IPOPT stops with User_Requested_Stop
        return [0]


class _PhaseOneStop(_IterationCallback):
    """Iteration callback of the phase one: remembers the least violating iterate and stops
    IPOPT once the largest constraint row is ``margin`` inside its bound."""

    def __init__(self, nx: int, np_: int, margin: float) -> None:
        ca.Callback.__init__(self)
        self.nx, self.ng, self.np_, self.margin = nx, 0, np_, margin
        self.reset()
        self.construct("phase_one_stop", {})

    def reset(self) -> None:
        self.best_f = np.inf
        self.best_x: np.ndarray | None = None

    def eval(self, arg):
        f = float(arg[1])
        if np.isfinite(f) and f < self.best_f:
            self.best_f, self.best_x = f, np.array(arg[0]).reshape(-1)
        return [1 if self.best_f <= -self.margin else 0]


class _BestFeasibleIterate(_BestIterate):
    """:class:`_BestIterate` over the feasible iterates only (largest constraint row
    ``<= tol``); it also remembers the least infeasible iterate, for a solve that never
    becomes feasible. The stall rule counts only feasible progress."""

    def __init__(self, nx: int, ng: int, np_: int, stall_iterations: int = 0,
                 stall_tolerance: float = 0.0, tol: float = 1e-4,
                 stall_relative: float = 0.0) -> None:
        self.tol = tol
        super().__init__(nx, ng, np_, stall_iterations, stall_tolerance, stall_relative)

    def reset(self) -> None:
        super().reset()
        self.least_violation = np.inf
        self.least_violating_x: np.ndarray | None = None
        self.least_violating_f = np.nan
        self.best_violation = np.nan  # largest constraint row at best_x

    def eval(self, arg):
        g = np.array(arg[2], dtype=float).reshape(-1)
        violation = float(g.max()) if g.size else -np.inf
        f = float(arg[1])
        if np.isfinite(violation) and violation <= self.tol or g.size == 0:
            before = self.best_f
            stop = super().eval(arg)
            if self.best_f < before:
                self.best_violation = violation
            return stop
        if np.isfinite(f) and violation < self.least_violation:
            self.least_violation = violation
            self.least_violating_x = np.array(arg[0]).reshape(-1)
            self.least_violating_f = f
        # an infeasible iterate is never the best one, nor progress for the stall rule
        stop = super().eval([arg[0], ca.DM(np.inf)] + list(arg[2:]))
        self.trace[-1] = f
        return stop


#: phase one (an infeasible start): stop once the largest constraint row is this far inside
#: its bound (rows of smooth-max bounds are in standard deviations, others in state units)
PHASE_ONE_MARGIN = 0.1
#: width of the smooth maximum over several NLP rows that the phase one minimises
PHASE_ONE_SMOOTHING = 0.05
#: the phase one's budget: at most this many IPOPT iterations and seconds of wall time
#: (and no more than the search's own). On the 1.0 m swing-up track most phase ones took
#: 1-90 iterations and 0.3-12 s, but one ran more than 12 minutes in IPOPT's backtracking
#: line search (the search's own limit was 3000 s); from there the other solve of
#: ``infeasible_start="both"`` still runs.
PHASE_ONE_MAX_ITER = 100
PHASE_ONE_MAX_WALL_TIME = 60.0


def _combine(solves: list[_Solve], phase_one: int) -> _Solve:
    """The best of several solves of one start (run one after another): the feasible one
    with the highest return, else the least violating; with the counts of all of them and
    the accumulated CPU time of the last (``cpu_time`` runs from the first one's start)."""
    feasible = [r for r in solves if r.feasible]
    if feasible:
        chosen = max(feasible, key=lambda r: r.value if np.isfinite(r.value) else -np.inf)
    else:  # the least violating; on a tie the later solve
        chosen = solves[-1]
        for r in reversed(solves[:-1]):
            if r.violation < chosen.violation:
                chosen = r
    chosen.iterations = sum(r.iterations for r in solves)
    chosen.evaluations = sum(r.evaluations for r in solves)
    chosen.gradient_evaluations = sum(r.gradient_evaluations for r in solves)
    chosen.cpu_time, chosen.phase_one_iterations = solves[-1].cpu_time, phase_one
    return chosen


def _key(*xs) -> bytes:
    return b"".join(np.ascontiguousarray(x).tobytes() for x in xs)


class _SharedSweep(BufferCallback):
    """``(theta, p) -> f`` for IPOPT, evaluated by a Function that also returns ``df/dtheta``
    and ``df/dp`` in the same sweep; the gradient is kept for the Jacobian request at the
    same point.

    IPOPT asks for the value at a trial point and, once the point is accepted, for the
    gradient there. CasADi's own gradient Function re-runs the forward pass (its reverse
    sweep needs the intermediate values). Here the value comes with the gradient, except
    after a point whose gradient was never asked for (a rejected trial point, so the line
    search is backtracking): then the next value is computed alone.
    """

    def __init__(self, value: ca.Function, value_grad: ca.Function) -> None:
        """``value``: ``(theta, p) -> f``; ``value_grad``: ``(theta, p) -> (f, df/d[theta; p])``."""
        ca.Callback.__init__(self)
        self._value, self._value_grad = value, value_grad
        self.n_x, self.n_p = value.size1_in(0), value.size1_in(1)
        self.sparsity_in = (ca.Sparsity.dense(self.n_x, 1), ca.Sparsity.dense(self.n_p, 1))
        self.sparsity_out = (ca.Sparsity.dense(1, 1),)
        self._key: bytes | None = None
        self._f = np.nan
        self._grads: tuple[np.ndarray, np.ndarray] | None = None
        self._grad_used = True
        self.n_value = 0  # value-only evaluations
        self.n_value_grad = 0  # value + gradient evaluations
        self.construct("shared_sweep", {})

    def _evaluate(self, x: np.ndarray, p: np.ndarray, need_grad: bool) -> None:
        key = _key(x, p)
        if key == self._key and (self._grads is not None or not need_grad):
            return
        if need_grad or self._grad_used:
            self.n_value_grad += 1
            f, g = self._value_grad(x, p)
            g = np.array(g, dtype=float).reshape(-1)
            self._grads = (g[:self.n_x], g[self.n_x:])
        else:
            self.n_value += 1
            f = self._value(x, p)
            self._grads = None
        self._key, self._f = key, float(f)
        self._grad_used = need_grad

    def value(self, x: np.ndarray, p: np.ndarray) -> float:
        self._evaluate(x, p, need_grad=False)
        return self._f

    def gradients(self, x: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self._evaluate(x, p, need_grad=True)
        self._grad_used = True
        return self._grads

    def evaluate(self, x, p):
        return (self.value(x, p),)

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        # inputs (theta, p, nominal f), outputs df/dtheta (1, n_x) and df/dp (1, n_p)
        self._jacobian = FunctionCallback(
            name, self.sparsity_in + (ca.Sparsity(1, 1),),
            (ca.Sparsity.dense(1, self.n_x), ca.Sparsity.dense(1, self.n_p)),
            lambda x, p, _: self.gradients(x, p), opts)
        return self._jacobian


class PolicySearch:
    """The policy-search NLP for one dynamics model, built once and solved many times.

    Parameters
    ----------
    data : DynamicsData, the fitted GP dynamics model
    policy : Policy
    spec : RolloutSpec
    options : SearchOptions
    constraints : sequence of StateBound, chance constraints on the predicted states at
        every step of the horizon (none by default: the NLP has bounds on ``theta`` only)
    return_function : optional ``(theta, m0, s0) -> (J, means (D, H), variances (D, H))``
        to search on instead of the GP rollout built from ``data`` (which may then be
        None), e.g. a closed-form test problem
    """

    def __init__(self, data: DynamicsData | None, policy: Policy, spec: RolloutSpec,
                 options: SearchOptions | None = None,
                 constraints: Sequence[StateBound] = (),
                 return_function: ca.Function | None = None) -> None:
        self.options = options or SearchOptions()
        self.policy = policy
        self.spec = spec
        D = spec.state_dim
        self.constraints = tuple(constraints)
        for b in self.constraints:
            if not isinstance(b, StateBound):
                raise OptionError(f"constraints must be StateBound objects, got "
                                  f"{type(b).__name__}")
            b.check_state_dim(D)
        # the GP rollout's return is a sum of H saturating rewards in [0, 1]; a caller's
        # return function has a scale of its own (fallback_below needs the former)
        self._saturating_return = return_function is None
        if return_function is not None:
            self.return_function = return_function
        else:
            self.return_function = build_return_function(
                data, policy, spec, use_kernel=self.options.use_kernel,
                precompute_policy=self.options.precompute_policy)
        theta = ca.MX.sym("theta", policy.n_params)
        p = ca.MX.sym("p", D + D * D)  # initial mean and covariance
        # inlined, so that IPOPT's gradient evaluation reuses the forward sweep of f
        rollout = self.return_function.call([theta, p[:D], ca.reshape(p[D:], D, D)], True,
                                            False)
        J = rollout[0]
        self._objective = ca.Function("objective", [theta, p], [J])
        o = self.options
        if (o.value_with_gradient and o.hessian == "limited-memory"
                and not self.constraints):
            # the gradient with respect to [theta; p] in one reverse sweep
            g = ca.gradient(-J, ca.vertcat(theta, p))
            self._sweep: _SharedSweep | None = _SharedSweep(
                ca.Function("minus_objective", [theta, p], [-J]),
                ca.Function("minus_objective_grad", [theta, p], [-J, g]))
            f_nlp = self._sweep(theta, p)
        else:
            self._sweep = None
            f_nlp = -J
        self._recorder = _BestIterate(policy.n_params, 0, D + D * D, o.stall_iterations,
                                      o.stall_tolerance, o.stall_relative)
        nlp = {"x": theta, "p": p, "f": f_nlp}
        self._g_bounds: dict = {}
        if self.constraints:
            nlp["f"], nlp["g"] = self._constrained_nlp(theta, p, J, rollout)
            ng = nlp["g"].size1()
            self._g_bounds = {"lbg": np.full(ng, -np.inf), "ubg": np.zeros(ng)}
            self.feasibility_tol = float(o.ipopt_options.get("constr_viol_tol", 1e-4))
            self._recorder = _BestFeasibleIterate(policy.n_params, ng, D + D * D,
                                                  o.stall_iterations, o.stall_tolerance,
                                                  self.feasibility_tol, o.stall_relative)
        opts = {
            "ipopt.max_iter": o.max_iter,
            "ipopt.max_wall_time": float(o.max_wall_time),
            "ipopt.tol": o.tol,
            "ipopt.acceptable_tol": 10 * o.tol,
            "ipopt.hessian_approximation": o.hessian,
            # measured on the cart-pole rollout: a longer L-BFGS memory and no
            # second-order corrections halve the line-search objective calls
            "ipopt.limited_memory_max_history": 20,
            "ipopt.max_soc": 0,
            "ipopt.limited_memory_initialization": o.lbfgs_initialization,
            "ipopt.limited_memory_init_val": float(o.lbfgs_init_val),
            # The only bounds are wide ones on log length-scales, far from the optimum. A
            # large barrier parameter (the adaptive strategy raised it to ~50 against
            # returns of ~6) let the log-barrier outweigh the return, and IPOPT threw a
            # good warm start away. A small monotone mu keeps the barrier negligible.
            "ipopt.mu_strategy": "monotone",
            "ipopt.mu_init": 1e-4,
            "ipopt.print_level": 5 if o.verbose else 0,
            "ipopt.sb": "yes",
            "print_time": bool(o.verbose),
            "error_on_fail": False,
            # NaN trial points (e.g. an exploding variance) are rejected by IPOPT's line
            # search; CasADi need not print a warning for each of them
            "show_eval_warnings": False,
            "iteration_callback": self._recorder,
        }
        if not o.watchdog:
            # IPOPT's watchdog accepts up to 3 trial steps without sufficient decrease after
            # 10 shortened ones; on the cart-pole those steps left the best point every ~13
            # iterations (returns 7.1 -> 1e-4) and sometimes never came back
            opts["ipopt.watchdog_shortened_iter_trigger"] = 0
        opts.update({f"ipopt.{k}": v for k, v in o.ipopt_options.items()})
        self.solver = ca.nlpsol("policy_search", "ipopt", nlp, opts)
        self.lbx, self.ubx = policy.bounds()
        self._ipopt_opts = opts
        self._nlp = nlp
        self._phase_one_solver = None
        self._fallback_solver = None

    def _constrained_nlp(self, theta, p, J, rollout):
        """The NLP's objective and constraint rows (``g <= 0``) from the rollout's per-step
        means and variances; with the shared sweep, both from one callback whose Jacobian
        of ``[f; g]`` comes from the same evaluation."""
        o = self.options
        G = nlp_constraints(self.constraints, rollout[1], rollout[2])
        steps = step_constraints(self.constraints, rollout[1], rollout[2])
        # (J, NLP rows, per-step values) at one point: for the start and the result
        self._constraint_eval = ca.Function("constraint_values", [theta, p], [J, G, steps])
        # infeasible_start="relax": the same return without the constraints, built on use
        self._relaxed_parts = (theta, p, J)
        self._relaxed_solver = None
        # phase one: the smooth maximum of the NLP rows, minimised without constraints
        self._phase_one_nlp = {"x": theta, "p": p,
                               "f": G if G.size1() == 1 else
                               PHASE_ONE_SMOOTHING * ca.logsumexp(G / PHASE_ONE_SMOOTHING)}
        self._constrained_sweep: ConstrainedSweep | None = None
        if o.value_with_gradient and o.hessian == "limited-memory":
            fg = ca.vertcat(-J, G)
            self._constrained_sweep = ConstrainedSweep(
                ca.Function("minus_objective_g", [theta, p], [-J, G]),
                ca.Function("minus_objective_g_jac", [theta, p],
                            [-J, G, ca.jacobian(fg, ca.vertcat(theta, p))]))
            return self._constrained_sweep(theta, p)
        return -J, G

    def constraint_values(self, theta: np.ndarray, m0: np.ndarray,
                          s0: np.ndarray) -> np.ndarray:
        """Every chance constraint's value at every step (K,) for ``theta`` from
        ``x0 ~ N(m0, s0)``, in the state's units (> 0 where a step breaks its bound; layout
        of :func:`tk_casadi.constraints.step_constraints`). Empty without constraints."""
        if not self.constraints:
            return np.zeros(0)
        out = self._constraint_eval(self._theta("theta", theta), self._p(m0, s0))
        return np.array(out[2], dtype=float).reshape(-1)

    def _phase_one(self, x0: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, int]:
        """Phase one: minimise the largest constraint row (a smooth maximum of the rows)
        from an infeasible ``x0`` without constraints, until it is ``PHASE_ONE_MARGIN``
        inside its bound or IPOPT stops (``max_iter``, convergence to a least-violation
        point). Returns the least violating iterate and the iterations spent."""
        if self._phase_one_solver is None:
            n = self.policy.n_params
            self._phase_one_stop = _PhaseOneStop(n, self.spec.state_dim * (
                1 + self.spec.state_dim), PHASE_ONE_MARGIN)
            opts = dict(self._ipopt_opts, iteration_callback=self._phase_one_stop)
            opts["ipopt.max_iter"] = min(int(opts["ipopt.max_iter"]), PHASE_ONE_MAX_ITER)
            opts["ipopt.max_wall_time"] = min(float(opts["ipopt.max_wall_time"]),
                                              PHASE_ONE_MAX_WALL_TIME)
            self._phase_one_solver = ca.nlpsol("policy_search_phase_one", "ipopt",
                                               self._phase_one_nlp, opts)
        self._phase_one_stop.reset()
        sol = self._phase_one_solver(x0=x0, p=p, lbx=self.lbx, ubx=self.ubx)
        iters = int(self._phase_one_solver.stats().get("iter_count", 0))
        x = self._phase_one_stop.best_x
        if x is None:
            x = np.array(sol["x"]).reshape(-1)
        return x, iters

    def _relaxed(self, x0: np.ndarray, p: np.ndarray, cpu0: float) -> _Solve:
        """IPOPT on the return alone (the constraints dropped) from ``x0``, with the
        search's settings and stall rule; the result's ``feasible`` and ``violation`` say
        whether its best iterate happens to keep the constraints."""
        o = self.options
        if self._relaxed_solver is None:
            theta, pp, J = self._relaxed_parts
            f = -J
            if o.value_with_gradient and o.hessian == "limited-memory":
                g = ca.gradient(-J, ca.vertcat(theta, pp))
                self._relaxed_sweep = _SharedSweep(
                    ca.Function("minus_objective", [theta, pp], [-J]),
                    ca.Function("minus_objective_grad", [theta, pp], [-J, g]))
                f = self._relaxed_sweep(theta, pp)
            self._relaxed_recorder = _BestIterate(self.policy.n_params, 0,
                                                  self.spec.state_dim * (
                                                      1 + self.spec.state_dim),
                                                  o.stall_iterations, o.stall_tolerance,
                                                  o.stall_relative)
            opts = dict(self._ipopt_opts, iteration_callback=self._relaxed_recorder)
            self._relaxed_solver = ca.nlpsol("policy_search_relaxed", "ipopt",
                                             {"x": theta, "p": pp, "f": f}, opts)
        rec = self._relaxed_recorder
        rec.reset()
        solver = self._relaxed_solver
        sol = solver(x0=x0, p=p, lbx=self.lbx, ubx=self.ubx)
        stats = solver.stats()
        x, f = np.array(sol["x"]).reshape(-1), float(sol["f"])
        if rec.best_x is not None and not (np.isfinite(f) and f <= rec.best_f):
            x, f = rec.best_x, rec.best_f
        feasible, violation = self._feasibility(x, p)
        status = stats.get("return_status", "unknown")
        success = bool(stats.get("success"))
        if rec.stalled and status == "User_Requested_Stop":
            status, success = "Stalled", True
        return _Solve(theta=x, value=-f, status=f"{status} (constraints relaxed)",
                      success=success and feasible,
                      iterations=int(stats.get("iter_count", 0)),
                      evaluations=int(stats.get("n_call_nlp_f", 0)),
                      gradient_evaluations=int(stats.get("n_call_nlp_grad_f", 0)),
                      trace=-np.array(rec.trace), cpu_time=time.process_time() - cpu0,
                      feasible=feasible, violation=violation)

    def _feasibility(self, theta: np.ndarray, p: np.ndarray) -> tuple[bool, float]:
        """(feasible, largest NLP row) at ``theta``; (True, NaN) without constraints."""
        if not self.constraints:
            return True, float("nan")
        g = np.array(self._constraint_eval(theta, p)[1], dtype=float).reshape(-1)
        v = float(g.max())
        return bool(np.isfinite(v) and v <= self.feasibility_tol), v

    def expected_return(self, theta: np.ndarray, m0: np.ndarray, s0: np.ndarray) -> float:
        """Predicted return of ``theta`` (P,) from ``x0 ~ N(m0, s0)``.

        Raises
        ------
        DataError
            ``theta`` of the wrong size or not finite; ``m0`` not finite; ``s0`` not a
            symmetric positive semi-definite (D, D) matrix.
        """
        return float(self._objective(self._theta("theta", theta), self._p(m0, s0)))

    def _theta(self, name: str, theta) -> np.ndarray:
        th = np.asarray(theta, float).reshape(-1)
        if th.size != self.policy.n_params:
            raise DataError(f"{name} must have {self.policy.n_params} entries, got {th.size}")
        check_finite(name, th)
        return th

    def _p(self, m0, s0) -> np.ndarray:
        D = self.spec.state_dim
        m0 = np.asarray(m0, float).reshape(-1)
        if m0.shape != (D,):
            raise DataError(f"m0 must have shape ({D},), got {np.shape(m0)}")
        check_finite("m0", m0)
        s0 = check_covariance("s0", s0, D)
        return np.concatenate([m0, s0.ravel(order="F")])

    def _solve_once(self, theta0: np.ndarray, p: np.ndarray) -> _Solve:
        cpu0 = time.process_time()
        x0 = np.clip(theta0, self.lbx, self.ubx)
        if not self.constraints or self._feasibility(x0, p)[0]:
            return self._ipopt(x0, p, cpu0)
        mode = self.options.infeasible_start
        if mode == "phase_one":
            x1, phase_one = self._phase_one(x0, p)
            return self._ipopt(x1, p, cpu0, phase_one)
        # IPOPT from the infeasible start (its filter line search and restoration phase
        # stay near the start's return) ...
        first = self._ipopt(x0, p, cpu0)
        if mode == "relax":
            return self._relax(first, x0, p, cpu0)
        if first.feasible and mode == "ipopt_first":
            return first
        if mode == "fallback" and first.feasible:
            start_value = float(self._objective(x0, p))
            if not np.isfinite(start_value) or first.value >= start_value:
                return first
        # ... and from the phase one's point: when that solve saw no feasible iterate
        # ("ipopt_first"), or ended below the (infeasible) start's return ("fallback"), or
        # always ("both"): the better feasible result of the two
        x1, phase_one = self._phase_one(x0, p)
        second = self._ipopt(x1, p, cpu0, phase_one)
        return _combine([first, second], phase_one)

    def _relax(self, first: _Solve, x0: np.ndarray, p: np.ndarray, cpu0: float) -> _Solve:
        """``infeasible_start="relax"`` after the constrained solve ``first`` from ``x0``:
        the unconstrained solve from ``x0`` too, and the phase one with a third solve only
        when neither ended feasible."""
        solves = [first, self._relaxed(x0, p, cpu0)]
        phase_one = 0
        if not any(r.feasible for r in solves):
            x1, phase_one = self._phase_one(x0, p)
            solves.append(self._ipopt(x1, p, cpu0, phase_one))
        return _combine(solves, phase_one)

    def _ipopt(self, x0: np.ndarray, p: np.ndarray, cpu0: float, phase_one: int = 0) -> _Solve:
        """One IPOPT solve of the search's NLP from ``x0``; ``cpu0`` is the process time at
        which the solve's accounting began."""
        self._recorder.reset()
        sol = self.solver(x0=x0, p=p, lbx=self.lbx, ubx=self.ubx, **self._g_bounds)
        stats = self.solver.stats()
        x = np.array(sol["x"]).reshape(-1)
        f = float(sol["f"])
        if self._recorder.best_x is not None and not (np.isfinite(f)
                                                      and f <= self._recorder.best_f):
            x, f = self._recorder.best_x, self._recorder.best_f
        feasible, violation = True, float("nan")
        if self.constraints:
            x, f, feasible, violation = self._feasible_choice(sol)
        status = stats.get("return_status", "unknown")
        success = bool(stats.get("success"))
        if self._recorder.stalled and status == "User_Requested_Stop":
            status, success = "Stalled", True
        return _Solve(theta=x, value=-f, status=status, success=success and feasible,
                      iterations=int(stats.get("iter_count", 0)),
                      evaluations=int(stats.get("n_call_nlp_f", 0)),
                      gradient_evaluations=int(stats.get("n_call_nlp_grad_f", 0)),
                      trace=-np.array(self._recorder.trace),
                      cpu_time=time.process_time() - cpu0, feasible=feasible,
                      violation=violation, phase_one_iterations=phase_one)

    def _feasible_choice(self, sol) -> tuple[np.ndarray, float, bool, float]:
        """The solve's result under constraints: the best feasible point among IPOPT's
        final one and the recorded iterates, else the least infeasible of them.

        Returns (theta, objective, feasible, largest NLP row)."""
        rec = self._recorder
        x = np.array(sol["x"]).reshape(-1)
        f = float(sol["f"])
        g = np.array(sol["g"], dtype=float).reshape(-1)
        v = float(g.max()) if g.size else -np.inf
        final_ok = bool(np.isfinite(f) and np.isfinite(v) and v <= self.feasibility_tol)
        if final_ok and (rec.best_x is None or f <= rec.best_f):
            return x, f, True, v
        if rec.best_x is not None:
            return rec.best_x, rec.best_f, True, rec.best_violation
        if rec.least_violating_x is not None and not (np.isfinite(f) and np.isfinite(v)
                                                      and v < rec.least_violation):
            return rec.least_violating_x, rec.least_violating_f, False, rec.least_violation
        return x, f, False, v

    def _fallback_due(self, best_J: float, best_feasible: bool) -> bool:
        """Whether the search's result so far is low enough for the fallback solve
        (``SearchOptions.fallback_below``; an infeasible result counts as low)."""
        o = self.options
        same = (o.fallback_initialization == o.lbfgs_initialization
                and o.fallback_init_val == o.lbfgs_init_val)
        if o.fallback_below <= 0 or same or not self._saturating_return:
            return False
        return (not best_feasible or not np.isfinite(best_J)
                or best_J < o.fallback_below * self.spec.horizon)

    def _fallback_solve(self, theta0: np.ndarray, p: np.ndarray) -> _Solve:
        """The warm start's solve again, with ``fallback_initialization``'s L-BFGS
        scaling and ``fallback_init_val``'s first step (the NLP, stall rule and
        constraint handling of the first)."""
        o = self.options
        if self._fallback_solver is None:
            opts = dict(self._ipopt_opts)
            opts["ipopt.limited_memory_initialization"] = o.fallback_initialization
            opts["ipopt.limited_memory_init_val"] = float(o.fallback_init_val)
            self._fallback_solver = ca.nlpsol("policy_search_fallback", "ipopt", self._nlp,
                                              opts)
        first, self.solver = self.solver, self._fallback_solver
        try:
            r = self._solve_once(theta0, p)
        finally:
            self.solver = first
        r.status = f"{r.status} (fallback {o.fallback_initialization})"
        return r

    def random_start(self, rng: np.random.Generator, m0: np.ndarray,
                     s0: np.ndarray) -> np.ndarray:
        """Fresh random policy parameters around the initial-state distribution ``N(m0, s0)``
        (the policy's own initialisation on the distribution of its input)."""
        ma, sa = augmented_moments(self.spec, m0, s0)
        mi = list(self.spec.model_inputs)
        return self.policy.initial_params(rng, ma[mi], sa[np.ix_(mi, mi)])

    def _run_starts(self, starts: list[np.ndarray], p: np.ndarray) -> list[_Solve]:
        """Solve from every start; over ``options.workers`` forked processes if possible."""
        workers = min(self.options.workers, len(starts))
        if workers <= 1 or "fork" not in multiprocessing.get_all_start_methods():
            return [self._solve_once(x0, p) for x0 in starts]
        ctx = multiprocessing.get_context("fork")
        chunks = [list(range(len(starts)))[w::workers] for w in range(workers)]
        children = []
        for chunk in chunks[1:]:
            recv, send = ctx.Pipe(duplex=False)
            # forked: the child uses this process's NLP as it is, nothing is pickled but
            # the results
            proc = ctx.Process(target=_solve_in_child,
                               args=(self, [starts[i] for i in chunk], p, send), daemon=True)
            proc.start()
            send.close()
            children.append((proc, recv))
        results = {i: self._solve_once(starts[i], p) for i in chunks[0]}
        for chunk, (proc, recv) in zip(chunks[1:], children, strict=True):
            try:
                payload = recv.recv()
            except EOFError:
                payload = f"worker process ended without a result (exit code {proc.exitcode})"
            finally:
                recv.close()
                proc.join()
            if isinstance(payload, str):
                raise RuntimeError(f"policy-search worker failed: {payload}")
            results.update(zip(chunk, payload, strict=True))
        return [results[i] for i in range(len(starts))]

    def solve(self, theta0: np.ndarray, m0: np.ndarray, s0: np.ndarray,
              rng: np.random.Generator | None = None) -> SearchResult:
        """Maximise the expected return from ``theta0`` (warm start).

        The warm start and ``options.random_starts`` fresh random starts are solved
        independently (over ``options.workers`` processes); then ``options.restarts``
        solves from the best point so far, perturbed; then, if the best predicted return
        is below ``options.fallback_below`` of the horizon, one more solve from the warm
        start with ``options.fallback_initialization`` and ``fallback_init_val``. The best
        predicted return is kept;
        with constraints, the best among the feasible points (the start included): a feasible
        point always beats an infeasible one, and of two infeasible ones the less violating
        wins.

        Parameters
        ----------
        theta0 : (P,) starting parameters
        m0 : (D,), s0 : (D, D) initial-state distribution
        rng : random generator for random starts and restarts (required when
            ``options.random_starts > 0`` or ``options.restarts > 0``)
        """
        theta0 = self._theta("theta0", theta0)
        o = self.options
        if (o.restarts > 0 or o.random_starts > 0) and rng is None:  # before any solve
            raise OptionError(f"SearchOptions.restarts = {o.restarts}, random_starts = "
                              f"{o.random_starts}: these need an rng (numpy.random.Generator)")
        t0 = time.perf_counter()
        p = self._p(m0, s0)
        J0 = self.expected_return(theta0, m0, s0)
        best_x, best_J = theta0, J0 if np.isfinite(J0) else -np.inf
        best_status, best_success = "initial point", False
        feasible0, violation0 = self._feasibility(theta0, p)
        best_feasible, best_violation = feasible0, violation0
        starts = [theta0] + [self.random_start(rng, m0, s0) for _ in range(o.random_starts)]
        solves = self._run_starts(starts, p)

        best_index = -1

        def better(r: _Solve, margin: float) -> bool:
            if not self.constraints or (r.feasible and best_feasible):
                return bool(np.isfinite(r.value) and r.value > best_J + margin)
            if r.feasible != best_feasible:
                return r.feasible
            return bool(r.violation < best_violation)  # both infeasible

        def keep(i: int, r: _Solve, margin: float = 0.0) -> None:
            nonlocal best_x, best_J, best_status, best_success, best_index
            nonlocal best_feasible, best_violation
            if better(r, margin):
                best_x, best_J, best_status, best_success = r.theta, r.value, r.status, r.success
                best_index = i
                best_feasible, best_violation = r.feasible, r.violation

        keep(0, solves[0])
        # a random start lands far from the policies the data were gathered with; it has to
        # beat the warm start's result clearly to replace it
        margin = o.random_start_margin * abs(best_J) if np.isfinite(best_J) else 0.0
        for i in range(1, len(starts)):
            keep(i, solves[i], margin if best_index <= 0 else 0.0)
        for _ in range(o.restarts):  # each from the best point so far
            noise = rng.standard_normal(best_x.size)
            solves.append(self._solve_once(
                best_x + o.restart_scale * (np.abs(best_x) + 1) * noise, p))
            keep(len(solves) - 1, solves[-1])
        if self._fallback_due(best_J, best_feasible):
            solves.append(self._fallback_solve(theta0, p))
            keep(len(solves) - 1, solves[-1])
        if (o.min_improvement > 0 and best_index >= 0 and np.isfinite(J0) and feasible0
                and best_J <= J0 + o.min_improvement * abs(J0)):
            best_x, best_J, best_index = theta0, J0, -1
            best_status, best_success = "kept the start (gain below min_improvement)", True
        statuses = [r.status for r in solves]
        workers = max(1, min(o.workers, len(starts)))
        cpu = max(sum(r.cpu_time for r in solves[w:len(starts):workers]) for w in range(workers))
        cpu += sum(r.cpu_time for r in solves[len(starts):])
        violation = float("nan")
        if self.constraints:
            violation = float(self.constraint_values(best_x, m0, s0).max())
            if not best_feasible:
                best_success = False
                warnings.warn(f"policy search found no policy that keeps the chance "
                              f"constraints (start included); returned the least violating "
                              f"one, whose worst step exceeds its bound by {violation:.4g} "
                              f"(SearchResult.feasible is False)", SearchWarning, stacklevel=2)
        if not best_success:
            warnings.warn(f"policy search ended with IPOPT status {statuses}; kept the best "
                          f"iterate (expected return {best_J:.4g}, start {J0:.4g})",
                          SearchWarning, stacklevel=2)
        return SearchResult(theta=best_x, expected_return=float(best_J),
                            initial_return=float(J0), status=best_status,
                            success=best_success, iterations=sum(r.iterations for r in solves),
                            wall_time=time.perf_counter() - t0, statuses=statuses,
                            evaluations=sum(r.evaluations for r in solves),
                            gradient_evaluations=sum(r.gradient_evaluations for r in solves),
                            trace=[r.trace for r in solves], cpu_time=cpu,
                            best_start=best_index, start_returns=[r.value for r in solves],
                            feasible=best_feasible, constraint_violation=violation,
                            phase_one_iterations=sum(r.phase_one_iterations for r in solves))


def _solve_in_child(search: PolicySearch, starts: list[np.ndarray], p: np.ndarray,
                    conn) -> None:
    """Body of a forked worker: solve from ``starts`` and send the results (or the error)."""
    try:
        conn.send([search._solve_once(x0, p) for x0 in starts])
    except BaseException:  # noqa: BLE001 - reported to the parent, which raises
        conn.send(traceback.format_exc())
    finally:
        conn.close()
