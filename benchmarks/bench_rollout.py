"""Benchmark the expected-return rollout and one policy optimisation on the cart-pole sizes.

Run ``python -m benchmarks.bench_rollout`` from the repository root;
``--quick`` is the CI-sized run (n = 100, two repetitions, the main variants, < 60 s),
``--full`` adds what the default run skips for time (jit with constants and the
optimisation at n = 600). One BLAS thread unless ``OMP_NUM_THREADS``/``OPENBLAS_NUM_THREADS``
say otherwise. Every time is the minimum over repetitions, in CPU time of this process
(``--wall``: wall clock), except (c), IPOPT's wall time.

Problem (issue #3): the symbolic cart-pole, D = 4 with one angle, policy input 5
``(x, x_dot, theta_dot, sin theta, cos theta)``, 6 GP inputs (5 + action), E = 4 outputs,
H = 40, an RBF policy with 10 basis functions; n = 100, 300, 600 training points. The data
are transitions of ``cartpole_symbolic`` from states spread over
``x ~ U(-1.5, 1.5)``, ``x_dot ~ N(0, 2^2)``, ``theta ~ U(-pi, 2 pi)``, ``theta_dot ~ N(0, 4^2)``
with uniformly random actions, observed with PILCO's cart-pole measurement noise (std
0.01); the hyper-parameters are fitted with :func:`tk_casadi.gp.fit_gp` once per n (its time
is printed). The policy starts from PILCO's initialisation around the initial state.

For every n and variant the benchmark measures (a) the expected return, (b) return +
gradient (``casadi.gradient`` w.r.t. theta), (c) one policy optimisation from the same theta
(IPOPT, ``max_iter = 30``; the default variant goes through
:meth:`tk_casadi.search.PolicySearch.solve`, the others through the same NLP and IPOPT
options built here), each as a ratio to the plain NumPy forward rollout of
``tests/reference/numpy_rollout.py`` measured in the same run. The return is inlined into the
objective whose gradient is taken, as ``PolicySearch`` does. Before a variant is timed its
return is checked against NumPy and its gradient against the default variant's, and the
default gradient against a Ridders-extrapolated central difference of the NumPy return,
so a benchmark cannot time something wrong.

Issue 9's target 3 is measured at the end, at n = 300 and 320 with the swing-up study's 50
RBFs: return and return + gradient of ``default``, ``pair kernel`` and ``pure MX``, the
ratios (return + gradient) / NumPy forward and (return + gradient) / return, and the
speed-up over MATLAB PILCO's ``value`` (value + gradient, 2.02 s at n = 320 under Octave on
this machine, from issue 9: not re-measured here).

Agreement with NumPy. The check is ``rel diff < MULTIPLE x floor`` (the test suite's rule,
``tests/reference/rounding.py``: 100), where ``floor`` is how much NumPy disagrees with
*itself* when the training points are permuted and every number (data, theta, m0, s0) is
moved by an ulp (the same mathematics, rounded otherwise). At n = 600 that floor is ~4e-8:
the predictive covariance ``beta^T Q beta - tr(iK Q) + alpha^2 - M^2`` cancels terms ~1e8
times larger than the result (``|beta|`` ~ 300, ``|iK|`` ~ 1e4 at signal-to-noise ~
100-300), so a fixed 1e-8 would fail on rounding alone, for NumPy against NumPy.

Variants (rows):

* ``default``: :func:`tk_casadi.rollout.build_return_function`, the per-step MX graph
  inlined H times into one MX graph, the compiled GP-moments routine of
  :mod:`tk_casadi.native.fused_moments` (one node per step, holding the data);
* ``pair kernel``: the previous default, the step's MX graph around the compiled pair
  kernel of :mod:`tk_casadi.native.pairsum` (one node per output pair), data as constants;
* ``pure MX``: ``default`` with ``use_kernel=False``;
* ``mapaccum``: the library's step Function rolled by ``Function.mapaccum`` instead of
  the Python loop of calls;
* ``SX expand``: the step as an SX Function (n = 100 only; in a forked child with a memory
  and time limit, reported as "skipped: ..." when it hits them);
* ``jit const``: the ``pair kernel`` graph (the fused routine holds its data, which
  generated C cannot), but with H call nodes of the step (the inlined graph is H times
  larger C code), kernel linked in, compiled by CasADi's ``jit``
  (compiler ``shell``, ``-O3 -march=native``); the n x n data are C constants, so the
  build grows with n^2 (n <= 300 in the default run);
* ``params``: the data (inputs, beta, iK, log_hyp, kernel weights) as Function inputs /
  NLP parameters instead of constants (the step graph is built here, as in
  ``rollout._step_graph`` but with MX data);
* ``params jit``: ``params`` compiled by ``jit`` with ``-O3 -march=native -ffast-math``
  and libmvec (the data are not in the C code, so it builds in seconds).

jit temporary files go to one temporary directory per run (``directory`` jit option and
a ``chdir`` for the run: an ``nlpsol`` compiles some functions lazily at its first solve),
never to the working directory.

Measured (``python -m benchmarks.bench_rollout``, 12 min, load average 4-5 on the 2
cores; NumPy forward 0.067 / 0.26 / 0.98 s at n = 100 / 300 / 600): return + gradient at
n = 300 is 0.21x NumPy for ``default`` (0.056 s), 0.96x for ``pair kernel``, 3.6x for
``pure MX``, 1.0-1.1x for ``params`` and the jit variants (13-44 s builds), 0.57x for
``mapaccum`` (its reverse mode re-runs each step); ``SX expand`` at n = 100 is 14x. One
optimisation at n = 300 (30 iterations) took 9.5 s with ``default`` and 33.6 s with
``pair kernel``. Target 3 at n = 300 / 320, 50 RBFs: 0.24x / 0.23x NumPy, 1.56x / 1.53x
the return, 29x faster than MATLAB PILCO.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MUJOCO_GL", "disable")

import argparse  # noqa: E402
import contextlib  # noqa: E402
import ctypes  # noqa: E402
import multiprocessing  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
import warnings  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402

import casadi as ca  # noqa: E402
import numpy as np  # noqa: E402

import models  # noqa: E402
from benchmarks.timing import CLOCK, best_time  # noqa: E402
from tests.reference.numpy_rollout import np_expected_return  # noqa: E402
from tests.reference.rounding import (  # noqa: E402
    MULTIPLE,
    noisy_data,
    permute_data,
    perturbed,
)
from tk_casadi.gp import fit_gp  # noqa: E402
from tk_casadi.moments import (  # noqa: E402
    gp_moments_graph,
    pair_weights,
    saturating_cost_moments,
)
from tk_casadi.native import pairsum  # noqa: E402
from tk_casadi.policy import RBFPolicy  # noqa: E402
from tk_casadi.rollout import (  # noqa: E402
    DynamicsData,
    RolloutSpec,
    augmented_inputs,
    augmented_moments,
    build_return_function,
    build_step_function,
)
from tk_casadi.search import PolicySearch, SearchOptions, SearchWarning  # noqa: E402

HORIZON = 40
#: variants (points permuted, numbers moved by an ulp) for NumPy's own rounding floor (two
#: permutations gave floors from < 1e-9 to 8e-9 for the same n = 300 model)
PERMUTATIONS = 6
N_BASIS = 10
MAX_ITER = 30
MEASUREMENT_STD = 0.01  # PILCO's cart-pole plant.noise
TABLE_HEADER = ("| n | variant | build s | (a) fwd s | (a)/np | (b) fwd+grad s | (b)/np "
                "| (c) opt s | (c)/np | iters | f/grad calls | rel diff |")
SX_MEMORY_LIMIT = 6 * 2**30  # bytes of address space for the SX child
SX_TIME_LIMIT = 120.0  # seconds for the SX child


# ------------------------------------------------------------------------- helpers
# CLOCK (benchmarks.timing): CPU time unless ``--wall``; ``(c)`` is always wall time
# (IPOPT's own clock).


def ridders(f, h: float, shrink: float = 2.0, levels: int = 8) -> tuple[float, float]:
    """Derivative of ``f`` at 0 by Ridders' extrapolation of central differences.

    Central differences at ``h, h/shrink, ...`` are extrapolated to step 0 in a Neville
    table; the entry with the smallest change against its neighbours is returned with
    that change as the error estimate, stopping once the table's diagonal grows by more
    than twice the best error (rounding noise taking over).
    """
    table = [[(f(h) - f(-h)) / (2 * h)]]
    best, err = table[0][0], np.inf
    for i in range(1, levels):
        h /= shrink
        row = [(f(h) - f(-h)) / (2 * h)]
        fac = shrink**2
        for j in range(1, i + 1):
            row.append((row[j - 1] * fac - table[i - 1][j - 1]) / (fac - 1))
            fac *= shrink**2
            change = max(abs(row[j] - row[j - 1]), abs(row[j] - table[i - 1][j - 1]))
            if change <= err:
                best, err = row[j], change
        table.append(row)
        if abs(row[i] - table[i - 1][i - 1]) >= 2 * err:
            break
    return best, err


def rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-300)


_JIT_DIR: list[str] = []  # the session's temporary directory for jit files


@contextlib.contextmanager
def jit_session():
    """One temporary directory for all jit files of the run, also the CWD meanwhile.

    casadi writes ``jit_tmp*.c`` and ``tmp_casadi_*`` relative to the CWD (or to the
    ``directory`` jit option), and an ``nlpsol`` compiles some functions lazily at its
    first solve, so the directory must live as long as the jitted Functions are used.
    """
    cwd = os.getcwd()
    with tempfile.TemporaryDirectory(prefix="bench_rollout_jit_") as tmp:
        os.chdir(tmp)
        _JIT_DIR.append(tmp + os.sep)
        try:
            yield
        finally:
            _JIT_DIR.pop()
            os.chdir(cwd)


def jit_options(fast_math: bool, link: list[str] | None = None) -> dict:
    flags = ["-O3", "-march=native"] + (["-ffast-math"] if fast_math else [])
    linker = list(link or [])
    if fast_math:
        ctypes.CDLL("libmvec.so.1", mode=ctypes.RTLD_GLOBAL)  # vectorised exp
        linker.append("-lmvec")
    # the files are removed with the temporary directory (casadi's own cleanup would run
    # at unload, after the directory is gone, and warn)
    return {"jit": True, "compiler": "shell", "jit_name": "bench_rollout_jit",
            "jit_cleanup": False,
            "jit_options": {"flags": flags, "linker_flags": linker, "directory": _JIT_DIR[-1],
                            "verbose": False, "cleanup": False}}


def kernel_link_flags(n: int, k: int) -> list[str]:
    """Linker flags that resolve the compiled pair kernel's symbols in jit code."""
    lib = pairsum.library_path(n, k)  # builds (or finds) the cached library
    if lib is None:
        raise RuntimeError("the compiled pair kernel is unavailable")
    return [lib, "-Wl,-rpath," + os.path.dirname(lib)]


# ------------------------------------------------------------------------- problem
@dataclass
class Problem:
    n: int
    data: DynamicsData
    policy: RBFPolicy
    spec: RolloutSpec
    theta0: np.ndarray
    m0: np.ndarray
    s0: np.ndarray
    fit_s: float
    J_np: float = np.nan
    t_np: float = np.nan
    floor: float = np.nan
    fd_slope: float = np.nan
    direction: np.ndarray | None = None
    fd_error: float = np.nan
    g_ref: np.ndarray | None = None

    @property
    def tol(self) -> float:
        return MULTIPLE * self.floor

    @property
    def p0(self) -> np.ndarray:
        return np.concatenate([self.m0, self.s0.ravel(order="F")])


def make_problem(n: int, plant, spec: RolloutSpec, n_basis: int = N_BASIS) -> Problem:
    rng = np.random.default_rng(n)
    X = np.column_stack([rng.uniform(-1.5, 1.5, n), rng.normal(0, 2, n),
                         rng.uniform(-np.pi, 2 * np.pi, n), rng.normal(0, 4, n)])
    U = rng.uniform(plant.action_low, plant.action_high, (n, plant.action_dim))
    X_next = np.array(plant.step_function.map(n)(X.T, U.T)).T
    Y = X_next - X + MEASUREMENT_STD * rng.standard_normal(X.shape)
    Z = np.hstack([augmented_inputs(spec, X), U])
    t = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model = fit_gp(Z, Y)
    fit_s = time.perf_counter() - t
    data = DynamicsData.from_model(model)
    policy = RBFPolicy.for_bounds(len(spec.model_inputs), plant.action_low, plant.action_high,
                                  n_basis=n_basis)
    Z0 = augmented_inputs(spec, rng.multivariate_normal(plant.initial_mean, plant.initial_cov,
                                                        4000))
    theta0 = policy.initial_params(np.random.default_rng(1), Z0.mean(0), np.cov(Z0.T))
    return Problem(n, data, policy, spec, theta0, np.asarray(plant.initial_mean, float),
                   np.asarray(plant.initial_cov, float), fit_s)


def measure_numpy(pb: Problem) -> None:
    """NumPy forward time (min over all its runs below, on :data:`CLOCK`), the rounding
    floor and a Ridders-extrapolated central difference of the return along a random
    direction."""
    clock = CLOCK[0]
    d = pb.data
    args = (pb.policy, pb.spec)
    runs = []
    t = clock()
    J, _ = np_expected_return(d, *args, pb.theta0, pb.m0, pb.s0)
    runs.append(clock() - t)
    floor = 0.0
    for seed in range(PERMUTATIONS):
        r = np.random.default_rng(seed)
        dp = noisy_data(permute_data(d, r), r)
        t = clock()
        Jp, _ = np_expected_return(dp, *args, *perturbed((pb.theta0, pb.m0, pb.s0), r))
        runs.append(clock() - t)
        floor = max(floor, rel(Jp, J))
    v = np.random.default_rng(2).standard_normal(pb.theta0.size)
    v /= np.linalg.norm(v)

    def along(step: float) -> float:
        t = clock()
        out = np_expected_return(d, *args, pb.theta0 + step * v, pb.m0, pb.s0)[0]
        runs.append(clock() - t)
        return out

    pb.J_np, pb.floor = float(J), floor
    # No single step works for every model: a central difference at h = 1e-5 was off by
    # 2e-4 on rounding noise alone (n = 100, 50 RBFs), one extrapolated from h = 2e-3 by
    # 4e-4 on truncation (n = 300, 10 RBFs, where J bends sharply). Ridders' extrapolation
    # picks the step and estimates its own error.
    pb.direction = v
    pb.fd_slope, pb.fd_error = ridders(along, 1e-2)
    pb.t_np = min(runs)


# ------------------------------------------------------------------------ variants
@dataclass
class Built:
    """What a variant provides: ``J(theta)``, ``(J, grad)(theta)`` and an NLP factory."""

    fwd: ca.Function
    fg: ca.Function
    build_s: float
    nlp: object = None  # callable () -> (solver, p, build seconds), or None
    note: str = ""


@dataclass
class Row:
    n: int
    variant: str
    build_s: float = np.nan
    fwd_s: float = np.nan
    fg_s: float = np.nan
    opt_s: float = np.nan
    iters: int | None = None
    f_calls: int | None = None
    g_calls: int | None = None
    rel_diff: float = np.nan
    opt_J: float = np.nan
    notes: list[str] = field(default_factory=list)
    skipped: str = ""
    default: bool = False


def _fwd_fg(name: str, J, theta, extra_syms=(), opts: dict | None = None):
    ins = [theta, *extra_syms]
    fwd = ca.Function(f"{name}_fwd", ins, [J], opts or {})
    fg = ca.Function(f"{name}_fg", ins, [J, ca.gradient(J, theta)], opts or {})
    return fwd, fg


def build_library(pb: Problem, use_kernel: bool) -> Built:
    t = time.perf_counter()
    R = build_return_function(pb.data, pb.policy, pb.spec, use_kernel=use_kernel)
    theta = ca.MX.sym("theta", pb.policy.n_params)
    # inlined into the objective, as PolicySearch does: a call node of R would make the
    # gradient re-run the forward sweep inside R's reverse-mode Function
    J = R.call([theta, ca.DM(pb.m0), ca.DM(pb.s0)], True, False)[0]
    fwd, fg = _fwd_fg("lib", J, theta)
    return Built(fwd, fg, time.perf_counter() - t, nlp=lambda: nlp_from(pb, R))


def pair_kernel_step(pb: Problem) -> ca.Function:
    """The previous default step: the MX graph around the compiled pair kernel of
    :mod:`tk_casadi.native.pairsum` (one node per output pair), data as constants."""
    D = pb.spec.state_dim
    syms = {"X": ca.DM(pb.data.inputs), "beta": ca.DM(pb.data.beta),
            "H": ca.DM(pb.data.log_hyp)}
    for key, W in pair_weights(pb.data.beta, pb.data.iK, True).items():
        syms[key] = ca.DM(W)
    m, s = ca.MX.sym("m", D), ca.MX.sym("s", D, D)
    th = ca.MX.sym("theta", pb.policy.n_params)
    return ca.Function("step_pair", [m, s, th], list(step_graph_data(pb, m, s, th, syms, True)))


def build_pair_kernel(pb: Problem, jit: bool = False) -> Built:
    """The pair-kernel step inlined H times (``jit``: H call nodes, compiled by CasADi's
    jit with the kernel linked in; the inlined graph would be H times more C code)."""
    t = time.perf_counter()
    D = pb.spec.state_dim
    step = pair_kernel_step(pb)
    theta = ca.MX.sym("theta", pb.policy.n_params)
    m0, s0 = ca.MX.sym("m0", D), ca.MX.sym("s0", D, D)
    m, s, J = m0, s0, 0
    for _ in range(pb.spec.horizon):
        m, s, r = step.call([m, s, theta], not jit, False)
        J = J + r
    R = ca.Function("ret_pair", [theta, m0, s0], [J])
    th = ca.MX.sym("theta", pb.policy.n_params)
    Jx = R.call([th, ca.DM(pb.m0), ca.DM(pb.s0)], not jit, False)[0]
    if jit:
        fwd, fg = _fwd_fg("pair", Jx, th,
                          opts=jit_options(False, kernel_link_flags(*pb.data.inputs.shape)))
        return Built(fwd, fg, time.perf_counter() - t,
                     note="(c) not run: nlpsol jit would compile the n^2 constants again")
    fwd, fg = _fwd_fg("pair", Jx, th)
    return Built(fwd, fg, time.perf_counter() - t, nlp=lambda: nlp_from(pb, R))


def build_mapaccum(pb: Problem) -> Built:
    t = time.perf_counter()
    D = pb.spec.state_dim
    step = build_step_function(pb.data, pb.policy, pb.spec)
    x = ca.MX.sym("x", D + D * D + 1)
    th = ca.MX.sym("theta", pb.policy.n_params)
    m1, s1, r1 = step(x[:D], ca.reshape(x[D:D + D * D], D, D), th)
    acc = ca.Function("acc", [x, th], [ca.vertcat(m1, ca.vec(s1), x[-1] + r1)])
    roll = acc.mapaccum("roll", pb.spec.horizon)
    theta = ca.MX.sym("theta", pb.policy.n_params)
    m0 = ca.MX.sym("m0", D)
    s0 = ca.MX.sym("s0", D, D)
    traj = roll(ca.vertcat(m0, ca.vec(s0), 0), theta)  # theta broadcast over the steps
    R = ca.Function("ret_mapaccum", [theta, m0, s0], [traj[-1, -1]])
    J = R(theta, pb.m0, pb.s0)
    fwd, fg = _fwd_fg("mapaccum", J, theta)
    return Built(fwd, fg, time.perf_counter() - t, nlp=lambda: nlp_from(pb, R))


def data_symbols(pb: Problem, use_kernel: bool):
    """MX symbols for the data and their numeric values, in one list each."""
    n, dg = pb.data.inputs.shape
    E = pb.data.beta.shape[1]
    syms = {"X": ca.MX.sym("X", n, dg), "beta": ca.MX.sym("beta", n, E),
            "H": ca.MX.sym("log_hyp", dg + 2, E)}
    vals = {"X": pb.data.inputs, "beta": pb.data.beta, "H": pb.data.log_hyp}
    if use_kernel:
        W = pair_weights(pb.data.beta, pb.data.iK, True)
        for key in W:
            syms[key] = ca.MX.sym(f"W_{key[0]}{key[1]}", n, n)
            vals[key] = W[key]
    else:
        for a in range(E):
            syms["iK", a] = ca.MX.sym(f"iK_{a}", n, n)
            vals["iK", a] = pb.data.iK[a]
    return syms, vals


def step_graph_data(pb: Problem, m, s, theta, syms, use_kernel: bool):
    """``rollout._step_graph`` with the data as symbols (MX) or DM constants (for SX)."""
    spec, policy = pb.spec, pb.policy
    D, D1, F = spec.state_dim, spec.aug_dim, policy.action_dim
    E = pb.data.beta.shape[1]
    mi = list(spec.model_inputs)
    ma, sa = augmented_moments(spec, m, s)
    Mu, Su, Cu = policy.moments(theta, ma[mi], sa[mi, mi])
    czu = ca.mtimes(sa[:, mi], Cu)
    mj = ca.vertcat(ma, Mu)
    sj = ca.vertcat(ca.horzcat(sa, czu), ca.horzcat(czu.T, Su))
    gi = mi + list(range(D1, D1 + F))
    n, dg = pb.data.inputs.shape
    if use_kernel:
        # gp_moments_graph wraps each weight in ca.DM (numbers only), so it gets
        # placeholders and the kernel is called with the symbolic W_ab instead, matched
        # by the (a, b) order of its loop (a = 0..E-1, b = 0..a)
        compiled = pairsum.pair_sum(n, dg)
        order = iter([(a, b) for a in range(E) for b in range(a + 1)])

        def kernel(A, B, u, w, _placeholder):
            return compiled(A, B, u, w, syms[next(order)])

        weights = {(a, b): 0.0 for a in range(E) for b in range(a + 1)}
        iK = None
    else:
        kernel, weights = None, None
        iK = [syms["iK", a] for a in range(E)]
    Md, Sd, Vd = gp_moments_graph(syms["X"], syms["beta"], iK, syms["H"], mj[gi],
                                  sj[gi, gi], True, pair_sum=kernel, weights=weights)
    C = ca.mtimes(sj[:D, gi], Vd)
    m1 = m + Md
    s1 = s + Sd + C + C.T
    s1 = (s1 + s1.T) / 2
    ma1, sa1 = augmented_moments(spec, m1, s1)
    L, _ = saturating_cost_moments(ma1, sa1, spec.reward_target, spec.reward_W)
    return m1, s1, 1 - L


def _roll(step: ca.Function, pb: Problem, theta, m, s, extra=()):
    J = 0
    for _ in range(pb.spec.horizon):
        m, s, r = step(m, s, theta, *extra)
        J = J + r
    return J


def build_params(pb: Problem, jit: bool = False) -> Built:
    t = time.perf_counter()
    D = pb.spec.state_dim
    syms, vals = data_symbols(pb, True)
    keys = list(syms)
    m = ca.MX.sym("m", D)
    s = ca.MX.sym("s", D, D)
    th = ca.MX.sym("theta", pb.policy.n_params)
    m1, s1, r1 = step_graph_data(pb, m, s, th, syms, True)
    step = ca.Function("step_params", [m, s, th, *[syms[k] for k in keys]], [m1, s1, r1])
    theta = ca.MX.sym("theta", pb.policy.n_params)
    m0 = ca.MX.sym("m0", D)
    s0 = ca.MX.sym("s0", D, D)
    dsyms = [ca.MX.sym(f"d{i}", *syms[k].shape) for i, k in enumerate(keys)]
    J = _roll(step, pb, theta, m0, s0, dsyms)
    ins = [m0, s0, *dsyms]
    numeric = [pb.m0, pb.s0, *[vals[k] for k in keys]]
    if jit:
        fwd, fg = _fwd_fg("params_jit", J, theta, ins,
                          jit_options(True, kernel_link_flags(*pb.data.inputs.shape)))
    else:
        fwd, fg = _fwd_fg("params", J, theta, ins)
    built_s = time.perf_counter() - t
    # bind the numbers: calls pass them every time, as an NLP parameter vector would
    fwd_b = _bind(fwd, numeric)
    fg_b = _bind(fg, numeric)

    def nlp():
        t1 = time.perf_counter()
        P = ca.MX.sym("p", sum(int(np.size(v)) for v in numeric))
        parts, k = [], 0
        for sym, v in zip(ins, numeric, strict=True):
            sz = int(np.size(v))
            parts.append(ca.reshape(P[k:k + sz], *sym.shape))
            k += sz
        x = ca.MX.sym("x", pb.policy.n_params)
        Jx = fwd(x, *parts)
        opts = search_ipopt_options()
        if jit:
            opts.update(jit_options(True, kernel_link_flags(*pb.data.inputs.shape)))
        solver = ca.nlpsol("ps_params", "ipopt", {"x": x, "p": P, "f": -Jx}, opts)
        p = np.concatenate([np.ravel(v, order="F") for v in numeric])
        return solver, p, time.perf_counter() - t1

    return Built(fwd_b, fg_b, built_s, nlp=nlp)


class _bind:
    """A Function with its trailing inputs fixed to numbers (called like the others)."""

    def __init__(self, f: ca.Function, numeric):
        self.f = f
        self.numeric = [ca.DM(np.asarray(v, float)) for v in numeric]

    def __call__(self, theta):
        return self.f(theta, *self.numeric)


def build_sx(pb: Problem) -> Built:
    """Step as an SX Function: expand the library's pure-MX step, or (MX ``solve`` is not
    expandable) build the same step graph on SX symbols with the data as constants."""
    t = time.perf_counter()
    D = pb.spec.state_dim
    note = "expand() of the library step"
    try:
        step = build_step_function(pb.data, pb.policy, pb.spec, use_kernel=False).expand()
    except RuntimeError as exc:
        note = f"expand() failed ({str(exc).splitlines()[-1][:60]}); step built on SX"
        syms = {"X": ca.DM(pb.data.inputs), "beta": ca.DM(pb.data.beta),
                "H": ca.DM(pb.data.log_hyp)}
        for a in range(pb.data.beta.shape[1]):
            syms["iK", a] = ca.DM(pb.data.iK[a])
        m = ca.SX.sym("m", D)
        s = ca.SX.sym("s", D, D)
        th = ca.SX.sym("theta", pb.policy.n_params)
        step = ca.Function("step_sx", [m, s, th],
                           list(step_graph_data(pb, m, s, th, syms, False)))
    theta = ca.MX.sym("theta", pb.policy.n_params)
    J = _roll(step, pb, theta, ca.DM(pb.m0), ca.DM(pb.s0))
    fwd, fg = _fwd_fg("sx", J, theta)
    return Built(fwd, fg, time.perf_counter() - t, note=note)


def search_ipopt_options() -> dict:
    """IPOPT options of ``PolicySearch`` (tk_casadi/search.py) for ``max_iter = 30``."""
    return {"ipopt.max_iter": MAX_ITER, "ipopt.max_wall_time": 1e4, "ipopt.tol": 1e-5,
            "ipopt.acceptable_tol": 1e-4, "ipopt.hessian_approximation": "limited-memory",
            "ipopt.limited_memory_max_history": 20, "ipopt.max_soc": 0,
            "ipopt.mu_strategy": "adaptive", "ipopt.print_level": 0, "ipopt.sb": "yes",
            "print_time": False, "error_on_fail": False}


def nlp_from(pb: Problem, R: ca.Function):
    """The PolicySearch NLP around a return Function ``(theta, m0, s0) -> J``."""
    t = time.perf_counter()
    D = pb.spec.state_dim
    x = ca.MX.sym("x", pb.policy.n_params)
    p = ca.MX.sym("p", D + D * D)
    J = R(x, p[:D], ca.reshape(p[D:], D, D))
    J = J[0] if isinstance(J, (list, tuple)) else J
    solver = ca.nlpsol("ps", "ipopt", {"x": x, "p": p, "f": -J}, search_ipopt_options())
    return solver, pb.p0, time.perf_counter() - t


# ------------------------------------------------------------------------ measuring
def check_and_time(pb: Problem, row: Row, built: Built, repeat: int) -> None:
    J = float(built.fwd(pb.theta0))
    Jg, g = built.fg(pb.theta0)
    g = np.array(g).ravel()
    row.rel_diff = max(rel(J, pb.J_np), rel(float(Jg), pb.J_np))
    assert row.rel_diff < pb.tol, (
        f"n={pb.n} {row.variant}: return {J!r} vs NumPy {pb.J_np!r} "
        f"(rel {row.rel_diff:.1e} >= tol {pb.tol:.1e})")
    if pb.g_ref is None:  # the default variant: its gradient against NumPy differences
        slope = float(g @ pb.direction)
        scale = max(abs(pb.fd_slope), 1e-3 * np.abs(g).max())
        err = abs(slope - pb.fd_slope) / scale
        tol = 1e-5 + 10 * pb.fd_error / scale  # Ridders' own error estimate

        assert err < tol, (f"n={pb.n}: gradient . v {slope} vs NumPy central difference "
                           f"{pb.fd_slope} (rel {err:.1e} >= {tol:.1e})")
        pb.g_ref = g
    else:
        err = np.abs(g - pb.g_ref).max() / np.abs(pb.g_ref).max()
        assert err < max(1e-6, 100 * pb.tol), (
            f"n={pb.n} {row.variant}: gradient differs from default by {err:.1e}")
    row.fwd_s = best_time(lambda: built.fwd(pb.theta0), repeat)
    row.fg_s = best_time(lambda: built.fg(pb.theta0), repeat)


def optimise_default(pb: Problem, row: Row) -> None:
    t = time.perf_counter()
    ps = PolicySearch(pb.data, pb.policy, pb.spec,
                      SearchOptions(max_iter=MAX_ITER, max_wall_time=1e4))
    row.notes.append(f"PolicySearch built in {time.perf_counter() - t:.2f} s")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SearchWarning)
        res = ps.solve(pb.theta0, pb.m0, pb.s0)
    st = ps.solver.stats()
    row.opt_s, row.iters = res.wall_time, res.iterations
    row.f_calls, row.g_calls = int(st["n_call_nlp_f"]), int(st["n_call_nlp_grad_f"])
    row.opt_J = res.expected_return
    row.notes.append(f"(c) J {res.initial_return:.4g} -> {res.expected_return:.4g}, "
                     f"{res.status}; +1 objective call in solve() for the start")


def optimise_nlp(pb: Problem, row: Row, built: Built) -> None:
    solver, p, nlp_s = built.nlp()
    row.notes.append(f"NLP built in {nlp_s:.2f} s")
    lbx, ubx = pb.policy.bounds()
    t = time.perf_counter()
    sol = solver(x0=np.clip(pb.theta0, lbx, ubx), p=p, lbx=lbx, ubx=ubx)
    row.opt_s = time.perf_counter() - t
    st = solver.stats()
    row.iters = int(st.get("iter_count", 0))
    row.f_calls, row.g_calls = int(st["n_call_nlp_f"]), int(st["n_call_nlp_grad_f"])
    row.opt_J = -float(sol["f"])
    row.notes.append(f"(c) J -> {row.opt_J:.4g}, {st.get('return_status')}")


def run_variant(pb: Problem, name: str, builder, repeat: int, optimise: bool,
                default: bool = False) -> Row:
    row = Row(pb.n, name, default=default)
    try:
        built = builder()
    except Exception as exc:  # noqa: BLE001 - a failing variant is reported, not fatal
        row.skipped = f"build failed: {type(exc).__name__}: {str(exc).splitlines()[-1][:80]}"
        return row
    row.build_s = built.build_s
    if built.note:
        row.notes.append(built.note)
    check_and_time(pb, row, built, repeat)
    if optimise:
        if default:
            optimise_default(pb, row)
        elif built.nlp is not None:
            optimise_nlp(pb, row, built)
    return row


def _sx_child(conn, pb: Problem, repeat: int) -> None:
    try:
        resource.setrlimit(resource.RLIMIT_AS, (SX_MEMORY_LIMIT, SX_MEMORY_LIMIT))
        row = run_variant(pb, "SX expand", lambda: build_sx(pb), repeat, False)
        conn.send(row)
    except MemoryError:
        conn.send(f"out of memory (limit {SX_MEMORY_LIMIT / 2**30:.0f} GB)")
    except BaseException as exc:  # noqa: BLE001
        conn.send(f"{type(exc).__name__}: {str(exc)[:200]}\n{traceback.format_exc()[-400:]}")
    finally:
        conn.close()


def run_sx_guarded(pb: Problem, repeat: int) -> Row:
    """The SX variant in a forked child with a memory and a time limit."""
    ctx = multiprocessing.get_context("fork")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_sx_child, args=(child, pb, repeat), daemon=True)
    t = time.perf_counter()
    proc.start()
    child.close()
    got = None
    if parent.poll(SX_TIME_LIMIT):
        try:
            got = parent.recv()
        except EOFError:
            got = None
    proc.join(timeout=5)
    if proc.is_alive():
        proc.kill()
        proc.join()
    if isinstance(got, Row):
        return got
    row = Row(pb.n, "SX expand")
    if got is None:
        elapsed = time.perf_counter() - t
        row.skipped = (f"skipped: over the {SX_TIME_LIMIT:.0f} s limit" if elapsed
                       >= SX_TIME_LIMIT else f"skipped: child died (exit {proc.exitcode}, "
                       f"memory limit {SX_MEMORY_LIMIT / 2**30:.0f} GB?)")
    else:
        row.skipped = f"skipped: {got.splitlines()[0]}"
    return row


# ---------------------------------------------------------------------------- report
def fmt(x: float, digits: int = 3) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{digits}g}"


def progress(r: Row, pb: Problem) -> str:
    if r.skipped:
        return ""
    out = (f"build {fmt(r.build_s)} s, fwd {fmt(r.fwd_s)} s ({fmt(r.fwd_s / pb.t_np, 2)}x), "
           f"fwd+grad {fmt(r.fg_s)} s ({fmt(r.fg_s / pb.t_np, 2)}x)")
    if np.isfinite(r.opt_s):
        out += f", opt {fmt(r.opt_s)} s, {r.iters} it, {r.f_calls}/{r.g_calls} calls"
    return out + "; "


def print_table(rows: list[Row], problems: dict[int, Problem]) -> None:
    print(TABLE_HEADER)
    print("|" + "---|" * (TABLE_HEADER.count("|") - 1))
    for r in rows:
        t_np = problems[r.n].t_np
        name = r.variant + (" (default)" if r.default else "")
        if r.skipped:
            print(f"| {r.n} | {name} | {r.skipped} |" + " |" * 10)
            continue
        calls = "-" if r.f_calls is None else f"{r.f_calls}/{r.g_calls}"
        print(f"| {r.n} | {name} | {fmt(r.build_s)} | {fmt(r.fwd_s)} | "
              f"{fmt(r.fwd_s / t_np, 2)} | {fmt(r.fg_s)} | {fmt(r.fg_s / t_np, 2)} | "
              f"{fmt(r.opt_s)} | {fmt(r.opt_s / t_np, 3)} | "
              f"{'-' if r.iters is None else r.iters} | {calls} | {r.rel_diff:.1e} |")


#: MATLAB PILCO's ``value`` (value + gradient of the expected return) at n = 320, the same
#: cart-pole model and 50 RBFs, measured under Octave on this machine (issue 9; Octave is not
#: installed in the benchmark environment, so this is not re-measured here).
MATLAB_VALUE_GRAD_S = 2.02
TARGET_BASIS = 50  # the swing-up study's policy (studies/cartpole_swingup.py --basis)


def run_target3(plant, spec: RolloutSpec, sizes: list[int], repeat: int) -> list[tuple]:
    """Issue 9, target 3: return and return + gradient of the default variant (inlined
    into the objective, as PolicySearch does) at the study's policy size, against the
    NumPy forward rollout and the previous default (pair kernel) in the same run."""
    out = []
    for n in sizes:
        pb = make_problem(n, plant, spec, TARGET_BASIS)
        measure_numpy(pb)
        rows = {}
        for name, builder in (("default", lambda pb=pb: build_library(pb, True)),
                              ("pair kernel", lambda pb=pb: build_pair_kernel(pb)),
                              ("pure MX", lambda pb=pb: build_library(pb, False))):
            row = Row(n, name)
            built = builder()
            row.build_s = built.build_s
            check_and_time(pb, row, built, repeat)  # checked against NumPy first
            rows[name] = row
        d, p = rows["default"], rows["pair kernel"]
        print(f"  target 3, n = {n}, {TARGET_BASIS} RBFs: NumPy forward {pb.t_np:.4f} s; "
              f"default return {d.fwd_s:.4f} s, return+grad {d.fg_s:.4f} s "
              f"({d.fg_s / pb.t_np:.3f}x NumPy, {d.fg_s / d.fwd_s:.2f}x return); pair kernel "
              f"{p.fwd_s:.4f} / {p.fg_s:.4f} s ({p.fg_s / pb.t_np:.3f}x, "
              f"{p.fg_s / p.fwd_s:.2f}x); pure MX {rows['pure MX'].fg_s:.4f} s", flush=True)
        out.append((n, pb, rows))
    return out


def print_target3(results: list[tuple]) -> None:
    print(f"\n## Target 3 (issue 9): H = {HORIZON}, {TARGET_BASIS} RBFs, return inlined into "
          "the objective as PolicySearch does\n")
    print("| n | variant | NumPy fwd s | return s | return+grad s | (return+grad)/NumPy "
          "| (return+grad)/return | build s |")
    print("|---|---|---|---|---|---|---|---|")
    for n, pb, rows in results:
        for name, r in rows.items():
            print(f"| {n} | {name} | {pb.t_np:.4f} | {r.fwd_s:.4f} | {r.fg_s:.4f} | "
                  f"{r.fg_s / pb.t_np:.3f} | {r.fg_s / r.fwd_s:.2f} | {r.build_s:.2f} |")
    for n, pb, rows in results:
        d = rows["default"]
        a, b = d.fg_s / pb.t_np, d.fg_s / d.fwd_s
        print(f"- n = {n}: (return+grad)/NumPy forward {a:.3f} (target <= 0.5: "
              f"{'met' if a <= 0.5 else 'NOT met'}); (return+grad)/return {b:.2f} "
              f"(target <= 2: {'met' if b <= 2 else 'NOT met'})")
        if n == 320:
            speed = MATLAB_VALUE_GRAD_S / d.fg_s
            print(f"- n = 320: MATLAB PILCO value + gradient {MATLAB_VALUE_GRAD_S} s (issue 9, "
                  f"Octave, not re-measured) / ours {d.fg_s:.4f} s = {speed:.1f}x "
                  f"(target >= 10x: {'met' if speed >= 10 else 'NOT met'})")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="CI size: n=100, 2 repetitions, main variants (< 60 s)")
    parser.add_argument("--full", action="store_true",
                        help="also jit with constants at n=600 and the optimisation at n=600")
    parser.add_argument("--sizes", type=int, nargs="+", default=None)
    parser.add_argument("--repeat", type=int, default=None)
    parser.add_argument("--basis", type=int, default=N_BASIS,
                        help=f"RBFs of the policy in the variant table (default {N_BASIS})")
    parser.add_argument("--target-sizes", type=int, nargs="*", default=None,
                        help="n for issue 9's target 3 (default 300 320; --quick: 100)")
    parser.add_argument("--wall", action="store_true",
                        help="time with the wall clock instead of CPU time")
    args = parser.parse_args(argv)
    if args.wall:
        CLOCK[0] = time.perf_counter
    with jit_session():
        return run(args, sys.argv[1:] if argv is None else argv)


def run(args: argparse.Namespace, argv: list[str]) -> int:
    sizes = args.sizes or ([100] if args.quick else [100, 300, 600])
    target_sizes = args.target_sizes if args.target_sizes is not None else (
        [100] if args.quick else [300, 320])
    repeat = args.repeat or (2 if args.quick else 5)
    opt_sizes = set(sizes) if args.full else {n for n in sizes if n <= 300}
    t_start = time.perf_counter()

    plant = models.load("cartpole_symbolic")
    spec = RolloutSpec.from_plant(plant, horizon=HORIZON)
    print(f"Rollout benchmark: cart-pole, D = {spec.state_dim}, policy input "
          f"{len(spec.model_inputs)}, GP inputs {len(spec.model_inputs) + 1}, E = 4, "
          f"H = {HORIZON}, {args.basis} RBFs; BLAS threads "
          f"{os.environ.get('OPENBLAS_NUM_THREADS')}, casadi {ca.__version__}, "
          f"min of {repeat} runs, {'wall' if args.wall else 'CPU'} time; load average "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    rows: list[Row] = []
    problems: dict[int, Problem] = {}
    for n in sizes:
        pb = make_problem(n, plant, spec, args.basis)
        measure_numpy(pb)
        problems[n] = pb
        print(f"\nn = {n}: fit_gp {pb.fit_s:.2f} s; NumPy forward {pb.t_np:.4f} s; "
              f"J = {pb.J_np:.6g}; NumPy-vs-NumPy rounding floor {pb.floor:.1e} "
              f"(tolerance {pb.tol:.1e})", flush=True)
        opt = n in opt_sizes
        more = opt and not args.quick  # (c) of the other variants: not in CI
        variants = [
            ("default", lambda pb=pb: build_library(pb, True), opt, True),
            ("pair kernel", lambda pb=pb: build_pair_kernel(pb), more, False),
            ("pure MX", lambda pb=pb: build_library(pb, False), more and n <= 100, False),
            ("mapaccum", lambda pb=pb: build_mapaccum(pb), more and n <= 100, False),
            ("params", lambda pb=pb: build_params(pb), more, False),
        ]
        if not args.quick and (n <= 300 or args.full):
            # the generated C grows with n (MX repmat/vertcat become n copy statements and
            # 'jit const' embeds the n^2 data): builds of 15-35 s at n <= 300, 112 s for
            # 'params jit' at n = 600 in a trial run, hence only with --full there
            variants.append(("jit const", lambda pb=pb: build_pair_kernel(pb, jit=True),
                             False, False))
            variants.append(("params jit", lambda pb=pb: build_params(pb, jit=True),
                             more and n == 300, False))
        skipped = [] if args.quick or n <= 300 or args.full else [
            Row(n, name, skipped="skipped: C build > 100 s at this n (use --full)")
            for name in ("jit const", "params jit")]
        for name, builder, do_opt, is_default in variants:
            t = time.perf_counter()
            row = run_variant(pb, name, builder, repeat, do_opt, is_default)
            rows.append(row)
            print(f"  {name:12s} {time.perf_counter() - t:6.1f} s  {progress(row, pb)}"
                  + (row.skipped or "; ".join(row.notes)), flush=True)
        rows.extend(skipped)
        if n == 100:
            t = time.perf_counter()
            row = run_sx_guarded(pb, repeat) if not args.quick else Row(
                n, "SX expand", skipped="skipped: --quick")
            rows.append(row)
            print(f"  {'SX expand':12s} {time.perf_counter() - t:6.1f} s  {progress(row, pb)}"
                  + (row.skipped or "; ".join(row.notes)), flush=True)

    target = run_target3(plant, spec, target_sizes, repeat) if target_sizes else []

    cmd = "python -m benchmarks.bench_rollout " + " ".join(argv)
    print(f"\n## Rollout benchmark ({cmd.strip()}), {time.perf_counter() - t_start:.0f} s "
          "in all\n")
    for n, pb in problems.items():
        print(f"- n = {n}: NumPy forward {pb.t_np:.4f} s (fit_gp {pb.fit_s:.2f} s)")
    print()
    print_table(rows, problems)
    print("\nratios: ours / NumPy forward at the same n; (c) is one IPOPT solve, "
          f"max_iter = {MAX_ITER}; f/grad calls: IPOPT's objective / gradient evaluations")

    print("\nTargets of issue 3 (this table's policy):")
    by = {(r.n, r.variant): r for r in rows if not r.skipped}
    if 300 in problems:
        t_np = problems[300].t_np
        cand = [r for r in rows if r.n == 300 and not r.skipped]
        best = min(cand, key=lambda r: r.fg_s)
        d = by.get((300, "default"))
        print(f"- return + gradient at n = 300 <= 1.0x NumPy forward: default "
              f"{d.fg_s / t_np:.2f}x -> {'met' if d.fg_s <= t_np else 'NOT met'}; best "
              f"variant '{best.variant}' {best.fg_s / t_np:.2f}x -> "
              f"{'met' if best.fg_s <= t_np else 'NOT met'}")
        opt_rows = [r for r in cand if np.isfinite(r.opt_s)]
        if opt_rows:
            bo = min(opt_rows, key=lambda r: r.opt_s)
            print(f"- one optimisation at n = 300 < 15 s: default {d.opt_s:.1f} s -> "
                  f"{'met' if d.opt_s < 15 else 'NOT met'}; best variant '{bo.variant}' "
                  f"{bo.opt_s:.1f} s -> {'met' if bo.opt_s < 15 else 'NOT met'}")
    else:
        print("- (n = 300 not run: targets not evaluated)")
    if target:
        print_target3(target)
    print(f"\nload average at the end: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
