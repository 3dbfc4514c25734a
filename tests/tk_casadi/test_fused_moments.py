"""The compiled GP-moments routine of :mod:`tk_casadi.native.fused_moments`.

References: the routine's outputs against a plain NumPy loop over the pairs (written from
the formulas in the module docstring, not from the C code); its reverse and forward
derivatives against central differences of that reference; the whole moment matching
(:func:`fused_gp_moments`) and its derivatives against the pure-MX graph
(:func:`tk_casadi.moments.gp_moments_graph`). Sizes include n below, at and off a multiple
of the 8-row padding and the 4-column blocks, and D, E from 1 up to the cart-pole's 6 and 4.

Tolerances: the routine sums in another order than NumPy (with ``-ffast-math`` and the
vector width of its build target), so values are compared within
:data:`~tests.reference.rounding.MULTIPLE` times the rounding floor of the reference,
measured by re-evaluating it with every input moved by an ulp
(:mod:`tests.reference.rounding`); the routine against pure MX, and its forward against
its reverse derivatives, within that multiple of the pure-MX (or reverse) Function's own
floor. Central differences with h = 1e-6 carry ~1e-10 of truncation and rounding error
relative to the largest gradient entry (1e-7 asserted).
"""

from __future__ import annotations

import gc
import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from tests.reference.rounding import assert_all_within_floor, assert_within_floor, floor_of
from tk_casadi.errors import DataError
from tk_casadi.gp import posterior
from tk_casadi.moments import gp_moments_graph
from tk_casadi.native.fused_moments import compiled_gp_moments, fused_gp_moments, pair_index

# the last two: wider than 16 inputs (the helicopter has 19), rows not a multiple of 8
SIZES = [(5, 1, 1), (8, 2, 2), (37, 3, 3), (41, 6, 4), (29, 19, 2), (67, 17, 3)]


def _routine_available() -> bool:
    rng = np.random.default_rng(0)
    return compiled_gp_moments(rng.normal(size=(3, 1)), rng.normal(size=(3, 1)),
                             np.eye(3)[None]) is not None


pytestmark = pytest.mark.skipif(not _routine_available(),
                                reason="no C compiler: the pure-MX graph is used instead")


def _sym(M):
    return (M + M.T) / 2


def make_case(n: int, D: int, E: int, seed: int, symmetric_diagonal: bool = True):
    """Random data and small matrices; diagonal pairs symmetric (as fused_gp_moments passes
    them) unless ``symmetric_diagonal`` is False (then the full-sum path runs)."""
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, D))
    beta = rng.normal(size=(n, E))
    iK = np.array([_sym(rng.normal(size=(n, n))) * 0.1 for _ in range(E)])
    m = 0.3 * rng.normal(size=D)
    P = [_sym(0.2 * rng.normal(size=(D, D))) + 0.5 * np.eye(D) for _ in range(E)]
    U, V, C, c = [], [], [], []
    for a in range(E):
        for b in range(a + 1):
            Ua = -0.3 * np.eye(D) + 0.05 * rng.normal(size=(D, D))
            if a == b and symmetric_diagonal:
                U.append(Ua)
                V.append(Ua)
                C.append(_sym(0.2 * rng.normal(size=(D, D))))
            else:
                U.append(Ua)
                V.append(-0.3 * np.eye(D) + 0.05 * rng.normal(size=(D, D)))
                C.append(0.2 * rng.normal(size=(D, D)))
            c.append(0.3 * rng.normal())
    return X, beta, iK, [m, P, U, V, C, np.array(c)]


def reference(X, beta, iK, m, P, U, V, C, c, model_uncertainty=True):
    """NumPy loops: ``Msum``, ``Vsum``, ``S`` of the module docstring."""
    n, D = X.shape
    E = beta.shape[1]
    q = X - m
    Msum, Vsum, S = np.zeros(E), np.zeros((D, E)), np.zeros(len(c))
    for a in range(E):
        lb = beta[:, a] * np.exp(-0.5 * np.einsum("ik,kl,il->i", q, P[a], q))
        Msum[a] = lb.sum()
        Vsum[:, a] = q.T @ lb
    for a in range(E):
        for b in range(a + 1):
            p = pair_index(a, b)
            t = (c[p] + np.einsum("ik,kl,il->i", q, U[p], q)[:, None]
                 + np.einsum("ik,kl,il->i", q, V[p], q)[None, :] + q @ C[p] @ q.T)
            W = np.outer(beta[:, a], beta[:, b])
            if a == b and model_uncertainty:
                W = W - iK[a]
            S[p] = np.sum(W * np.exp(t))
    return Msum, Vsum, S


def routine_args(small):
    m, P, U, V, C, c = small
    return [m, np.hstack(P), np.hstack(U), np.hstack(V), np.hstack(C), c]


def unpack(small, x):
    """A flat vector (m, P, U, V, C, c in column-major order) back to the small matrices."""
    m, P, U, V, C, c = small
    D = m.size
    out, k = [], 0
    for block in (m, P, U, V, C, c):
        if isinstance(block, list):
            mats = []
            for _ in block:
                mats.append(x[k:k + D * D].reshape(D, D, order="F"))
                k += D * D
            out.append(mats)
        else:
            out.append(x[k:k + block.size].reshape(block.shape))
            k += block.size
    return out


def flat(small):
    return np.concatenate([np.ravel(a, order="F") for a in routine_args(small)])


@pytest.mark.parametrize("model_uncertainty", [True, False])
@pytest.mark.parametrize("symmetric_diagonal", [True, False])
@pytest.mark.parametrize("n,D,E", SIZES)
def test_values_match_numpy_loops(n, D, E, symmetric_diagonal, model_uncertainty):
    X, beta, iK, small = make_case(n, D, E, n + D, symmetric_diagonal)
    f = compiled_gp_moments(X, beta, iK, model_uncertainty)
    ref = reference(X, beta, iK, *small, model_uncertainty=model_uncertainty)
    # a numeric call computes every output, the gradient G too; inside a graph that does
    # not use G the routine takes its value-only path: check both
    syms = [ca.MX.sym(f"x{i}", *(a.shape if a.ndim == 2 else (a.size, 1)))
            for i, a in enumerate(routine_args(small))]
    value_only = ca.Function("v", syms, f(*syms)[:3])
    floors = floor_of(reference, X, beta, iK, *small, model_uncertainty=model_uncertainty)
    for outs in (f(*routine_args(small))[:3], value_only(*routine_args(small))):
        got = [np.array(g).reshape(w.shape) for g, w in zip(outs, ref, strict=True)]
        assert_all_within_floor(got, ref, floors, what="Msum, Vsum, S")


@pytest.mark.parametrize("symmetric_diagonal", [True, False])
@pytest.mark.parametrize("n,D,E", [(8, 2, 2), (37, 3, 3)])
def test_reverse_and_forward_derivatives_match_central_differences(n, D, E,
                                                                   symmetric_diagonal):
    X, beta, iK, small = make_case(n, D, E, 7 * n, symmetric_diagonal)
    f = compiled_gp_moments(X, beta, iK)
    rng = np.random.default_rng(1)
    ref0 = reference(X, beta, iK, *small)
    weights = [rng.normal(size=r.shape) for r in ref0]

    def L_ref(x):
        return sum(float(np.sum(w * r)) for w, r in
                   zip(weights, reference(X, beta, iK, *unpack(small, x)), strict=True))

    syms = [ca.MX.sym(f"x{i}", *(a.shape if a.ndim == 2 else (a.size, 1)))
            for i, a in enumerate(routine_args(small))]
    outs = f(*syms)
    L = sum(ca.dot(ca.DM(w), o) for w, o in zip(weights, outs[:3], strict=True))
    x = ca.vertcat(*[ca.vec(s) for s in syms])
    direction = rng.normal(size=x.shape[0])
    F = ca.Function("F", syms, [L, ca.gradient(L, x), ca.jtimes(L, x, ca.DM(direction))])
    Lv, grad, jv = F(*routine_args(small))
    x0 = flat(small)
    h = 1e-6
    fd = np.array([(L_ref(x0 + h * e) - L_ref(x0 - h * e)) / (2 * h) for e in np.eye(x0.size)])
    grad = np.array(grad).ravel()
    assert_within_floor(float(Lv), L_ref(x0), floor_of(L_ref, x0)[0], what="L")
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-7 * np.abs(fd).max())

    def reverse_along(*args):  # the reverse-mode directional derivative
        return float(np.array(F(*args)[1]).ravel() @ direction)

    assert_within_floor(float(jv), float(grad @ direction),
                        floor_of(reverse_along, *routine_args(small))[0],
                        what="forward vs reverse derivative")


@pytest.mark.parametrize("model_uncertainty", [True, False])
@pytest.mark.parametrize("n,D,E", SIZES)
def test_fused_moments_equal_pure_mx_with_derivatives(n, D, E, model_uncertainty):
    rng = np.random.default_rng(3 * n + E)
    X = rng.normal(size=(n, D))
    Y = np.sin(X @ rng.normal(size=(D, E))) + 0.1 * rng.normal(size=(n, E))
    H = np.vstack([np.log(0.7 + rng.random((D, E))), np.log(0.5 + rng.random((1, E))),
                   np.log(0.1) * np.ones((1, E))])
    post = posterior(X, Y, H)
    m, s = ca.MX.sym("m", D), ca.MX.sym("s", D, D)
    ms = ca.vertcat(m, ca.vec(s))
    weights = [rng.normal(size=shape) for shape in ((E, 1), (E, E), (D, E))]
    direction = ca.DM(rng.normal(size=ms.shape[0]))

    def derived(outs):
        L = sum(ca.dot(ca.DM(w), o) for w, o in zip(weights, outs, strict=True))
        return [*outs, ca.gradient(L, ms), ca.jtimes(L, ms, direction)]

    def pure_outputs(X, beta, iK, H, m0, s0):
        pure = gp_moments_graph(ca.DM(X), ca.DM(beta), [ca.DM(k) for k in iK], ca.DM(H),
                                m, s, model_uncertainty)
        return [np.array(v) for v in ca.Function("F", [m, s], derived(pure))(m0, s0)]

    F_fused = ca.Function("F", [m, s], derived(
        fused_gp_moments(X, post.beta, post.iK, H, m, s, model_uncertainty)))
    A = rng.normal(size=(D, D))
    m0, s0 = 0.3 * rng.normal(size=D), 0.1 * A @ A.T + 0.01 * np.eye(D)
    args = (X, post.beta, post.iK, H, m0, s0)
    # the pure-MX graph's floor: its data and its inputs moved by an ulp
    assert_all_within_floor([np.array(v) for v in F_fused(m0, s0)], pure_outputs(*args),
                            floor_of(pure_outputs, *args),
                            what="M, S, V, gradient, directional derivative")


def test_second_derivatives_and_bad_data_raise():
    X, beta, iK, small = make_case(9, 2, 2, 0)
    f = compiled_gp_moments(X, beta, iK)
    m = ca.MX.sym("m", 2)
    _, _, S, G = f(m, *routine_args(small)[1:])
    # not provided: an error, never a wrong number
    with pytest.raises(RuntimeError, match="Derivatives cannot be calculated"):
        ca.Function("H", [m], [ca.hessian(ca.sum1(S), m)[0]])
    dG = ca.Function("dG", [m], [ca.gradient(ca.sum1(ca.sum2(G)), m)])
    with pytest.raises(RuntimeError, match="Evaluation failed"):
        dG(small[0])
    with pytest.raises(DataError):
        compiled_gp_moments(X, beta, None)  # model uncertainty needs iK
    with pytest.raises(DataError):
        compiled_gp_moments(X, beta[:-1], iK)
    bad = X.copy()
    bad[3, 1] = np.nan
    with pytest.raises(DataError):
        compiled_gp_moments(bad, beta, iK)
    with pytest.raises(TypeError):
        compiled_gp_moments(ca.MX.sym("X", 9, 2), beta, iK)


def test_routine_owns_a_copy_of_its_data():
    X, beta, iK, small = make_case(21, 3, 2, 5)
    f1 = compiled_gp_moments(X, beta, iK)
    f2 = compiled_gp_moments(X + 1.0, -beta, 2 * iK)  # same sizes: a second, separate copy
    ref1 = reference(X, beta, iK, *small)
    ref2 = reference(X + 1.0, -beta, 2 * iK, *small)
    floors1 = floor_of(reference, X, beta, iK, *small)
    floors2 = floor_of(reference, X + 1.0, -beta, 2 * iK, *small)
    X[:] = 0.0  # neither the arrays' contents nor their lifetime matter any more
    del X, beta, iK
    gc.collect()
    for f, ref, floors in ((f1, ref1, floors1), (f2, ref2, floors2)):
        got = [np.array(o).reshape(r.shape) for o, r in
               zip(f(*routine_args(small))[:3], ref, strict=True)]
        assert_all_within_floor(got, ref, floors, what="Msum, Vsum, S")


def test_loading_the_routine_keeps_subnormal_floats():
    """Compiled with -ffast-math, linked without it (which would set flush-to-zero)."""
    code = ("import numpy as np\n"
            "from tk_casadi.native.fused_moments import compiled_gp_moments\n"
            "X = np.ones((4, 2)); b = np.ones((4, 1))\n"
            "assert compiled_gp_moments(X, b, np.eye(4)[None]) is not None\n"
            "tiny = np.float64(2.2250738585072014e-308)\n"
            "print(bool(tiny / 4 != 0))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "True"
