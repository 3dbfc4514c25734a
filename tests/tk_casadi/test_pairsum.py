"""The compiled pair kernel: same numbers and derivatives as pure MX, no side effects.

Tolerances: :data:`~tests.reference.rounding.MULTIPLE` times the rounding floor of the
reference (NumPy for the value, the pure-MX graph for the derivatives), measured by
evaluating it again with every input moved by an ulp (:mod:`tests.reference.rounding`).
"""

from __future__ import annotations

import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

from tests.reference.rounding import assert_within_floor, floor_of
from tk_casadi.native.pairsum import pair_sum, pair_sum_mx

KERNEL = pair_sum(37, 3)
pytestmark = pytest.mark.skipif(KERNEL is None, reason="no C compiler: pure-MX fallback")


@pytest.fixture(scope="module")
def case():
    rng = np.random.default_rng(4)
    n, k = 37, 3  # n not a multiple of the 8-column block: exercises the remainder path
    vals = [rng.normal(size=(n, k)) * 0.4, rng.normal(size=(n, k)) * 0.4,
            rng.normal(size=n) * 0.3, rng.normal(size=n) * 0.3, rng.normal(size=(n, n))]
    syms = [ca.MX.sym(nm, *np.shape(v)) if np.ndim(v) == 2 else ca.MX.sym(nm, len(v))
            for nm, v in zip("ABuwW", vals, strict=True)]
    return syms, vals


def test_value_matches_numpy_and_pure_mx(case):
    syms, vals = case

    def reference(A, B, u, w, W):
        return np.sum(W * np.exp(u[:, None] + w[None, :] + A @ B.T))

    f = ca.Function("f", syms, [KERNEL(*syms), pair_sum_mx(*syms)])
    fast, mx = (float(x) for x in f(*vals))
    floor = floor_of(reference, *vals)[0]
    assert_within_floor(fast, reference(*vals), floor, what="compiled")
    assert_within_floor(mx, reference(*vals), floor, what="pure MX")


def test_reverse_and_forward_derivatives_match_pure_mx(case):
    syms, vals = case
    fast, mx = KERNEL(*syms), pair_sum_mx(*syms)
    grads = ca.Function("g", syms, [ca.vertcat(*[ca.vec(ca.gradient(e, s)) for s in syms])
                                    for e in (fast, mx)])
    g_fast, g_mx = (np.array(x) for x in grads(*vals))
    floor = floor_of(lambda *v: np.array(grads(*v)[1]), *vals)[0]
    assert_within_floor(g_fast, g_mx, floor, what="gradient")
    x = ca.vertcat(*[ca.vec(s) for s in syms])
    seed = np.random.default_rng(0).normal(size=x.shape[0])
    jv = ca.Function("jv", syms, [ca.jtimes(e, x, ca.DM(seed)) for e in (fast, mx)])
    a, b = (float(v) for v in jv(*vals))
    assert_within_floor(a, b, floor_of(lambda *v: float(jv(*v)[1]), *vals)[0],
                        what="forward derivative")


def test_loading_the_kernel_keeps_subnormal_floats():
    """-ffast-math at link time would switch on flush-to-zero for the whole process."""
    code = ("import numpy as np\n"
            "from tk_casadi.native.pairsum import pair_sum\n"
            "assert pair_sum(11, 2) is not None\n"
            "tiny = np.float64(2.2250738585072014e-308)\n"
            "print(bool(tiny / 4 != 0))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "True"
