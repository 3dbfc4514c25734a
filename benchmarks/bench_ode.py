"""Integrators of :class:`models.ode.ODEPlant`: RK4 against ``casadi.integrator``.

One control period (``dt = 0.1`` s) of the damped oscillator ``x'' = -4 x - 0.3 x' + u``
from three states, each integrator's largest error against the matrix exponential of the
augmented linear system, and the best CPU time of one numeric ``plant.step`` (the path the
learner takes: a Python call of the step Function). Every error is checked against a
loose bound (RK4: about 30 times its expected error ``~ (h ||A||)^4``; the
error-controlled integrators: 10 times their tolerance), and the run exits non-zero if
one fails.

    python -m benchmarks.bench_ode            # 2000 timed steps per integrator
    python -m benchmarks.bench_ode --quick    # 200
"""

from __future__ import annotations

import argparse
import sys

import casadi as ca
import numpy as np
import scipy.linalg

from benchmarks.timing import best_time
from models.ode import ODEPlant

A = np.array([[0.0, 1.0], [-4.0, -0.3]])
B = np.array([[0.0], [1.0]])
DT = 0.1
POINTS = [(np.array([1.0, -0.5]), np.array([0.7])), (np.array([-0.3, 2.0]), np.array([-1.0])),
          (np.array([0.0, 0.0]), np.array([0.4]))]

#: (label, integrator, substeps, casadi integrator options, error bound)
VARIANTS = [
    ("rk4, 1 substep", "rk4", 1, None, 1e-4),
    ("rk4, 2 substeps", "rk4", 2, None, 1e-5),
    ("rk4, 5 substeps", "rk4", 5, None, 1e-7),
    ("rk4, 10 substeps (default)", "rk4", 10, None, 1e-8),
    ("cvodes, default tolerances", "cvodes", 1, {}, 1e-5),
    ("cvodes, tolerances 1e-12", "cvodes", 1, {"abstol": 1e-12, "reltol": 1e-12}, 1e-10),
    ("collocation, 5 elements", "collocation", 1, {"number_of_finite_elements": 5}, 1e-8),
]


def plant(integrator: str, substeps: int, options: dict | None) -> ODEPlant:
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("osc", [x, u], [ca.mtimes(A, x) + ca.mtimes(B, u)])
    p = ODEPlant(f, DT, action_low=[-1.0], action_high=[1.0], initial_mean=np.zeros(2),
                 initial_cov=np.eye(2), target=np.zeros(2), substeps=substeps,
                 integrator=integrator)
    if options:   # the plant's integrator with other tolerances
        xs, us = ca.MX.sym("x", 2), ca.MX.sym("u", 1)
        p.__dict__["_integrator_fn"] = ca.integrator(
            "osc_integrator", integrator, {"x": xs, "u": us, "ode": f(xs, us)}, 0.0, DT,
            options)
    return p


def exact(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2:] = A, B
    return (scipy.linalg.expm(M * DT) @ np.concatenate([x, u]))[:2]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    steps = 200 if args.quick else 2000
    print(f"ODEPlant integrators, dt = {DT} s, {steps} timed steps (best of 3, CPU time)\n")
    print("| integrator | max error vs expm | bound | us per step | SX step |")
    print("| --- | --- | --- | --- | --- |")
    failed = False
    for label, integrator, substeps, options, bound in VARIANTS:
        p = plant(integrator, substeps, options)
        err = 0.0
        for x, u in POINTS:
            p.reset(np.random.default_rng(0), x0=x)
            err = max(err, float(np.abs(p.step(u) - exact(x, u)).max()))
        ok = err <= bound
        failed |= not ok
        x0, u0 = POINTS[0]

        def run(p=p, x0=x0, u0=u0):
            p.reset(np.random.default_rng(0), x0=x0)
            for _ in range(steps):
                p.step(u0)

        t = best_time(run, 3) / steps
        print(f"| {label} | {err:.1e}{'' if ok else ' FAILED'} | {bound:.0e} | "
              f"{t * 1e6:.0f} | {'yes' if p.step_function.is_a('SXFunction') else 'no'} |")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
