"""The exported casadi.Functions, built from a bundle: pure MX graphs with the data as
constants, named and prefixed by the plant.

Part of :mod:`tk_casadi.export` (its docstring describes the format).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import casadi as ca

from tk_casadi.errors import (
    ExportFormatError,
)
from tk_casadi.export.bundle import _PURE, ExportBundle, _augment_expr
from tk_casadi.rollout import DynamicsData, build_step_function


# --------------------------------------------------------------------- functions
@dataclass(frozen=True)
class ExportedFunction:
    """A named Function with what its inputs and outputs mean.

    Attributes
    ----------
    function : casadi.Function (pure MX)
    description : str
    inputs, outputs : tuple of (name, meaning) pairs, in the Function's order
    """

    function: ca.Function
    description: str
    inputs: tuple[tuple[str, str], ...]
    outputs: tuple[tuple[str, str], ...]

    @property
    def name(self) -> str:
        return self.function.name()

    def signature(self) -> dict:
        """Manifest entry: description, inputs and outputs with shapes and meanings."""
        f = self.function

        def entries(pairs, size):
            return [{"name": n, "shape": list(size(i)), "meaning": m}
                    for i, (n, m) in enumerate(pairs)]

        return {"description": self.description,
                "inputs": entries(self.inputs, f.size_in),
                "outputs": entries(self.outputs, f.size_out)}


def check_pure(f: ca.Function) -> None:
    """Raise ExportFormatError if ``f`` calls anything but MX/SX Functions (e.g. the
    compiled GP-moments routine of the rollout's default ``use_kernel=True`` path)."""
    for g in f.find_functions():
        if g.class_name() not in _PURE:
            raise ExportFormatError(Path(f.name()), f"the graph references a "
                                                    f"{g.class_name()} Function ({g.name()}); "
                                                    f"exports must be pure MX "
                                                    f"(use_kernel=False)")


def _function(name: str, ins: list, outs: list, in_doc, out_doc, description: str
              ) -> ExportedFunction:
    f = ca.Function(name, ins, outs, [n for n, _ in in_doc], [n for n, _ in out_doc])
    check_pure(f)
    return ExportedFunction(f, description, tuple(in_doc), tuple(out_doc))


def build_functions(bundle: ExportBundle) -> list[ExportedFunction]:
    """The exported Functions of a bundle (see the module docstring), in manifest order."""
    info, model, policy = bundle.plant, bundle.model, bundle.policy
    p = bundle.prefix
    D, F = info.state_dim, info.action_dim
    d_in = model.input_dim
    theta = ca.DM(bundle.theta)
    states = ", ".join(info.state_names)
    gp_in = ", ".join(info.model_input_names)
    noise = "observation noise excluded (its variance is the manifest's model.noise_var)"
    fns = []

    x = ca.MX.sym("x", d_in)
    mean, var = model.predict_function.call([x], True, False)
    fns.append(_function(
        f"{p}_gp_predict", [x], [mean, var],
        [("x", f"GP input [{gp_in}]")],
        [("mean", f"mean of the state change x_next - x, [{states}]"),
         ("var", f"latent variance of the state change, {noise}")],
        "GP dynamics model at a known input (paper eqs. 1-2)"))

    m = ca.MX.sym("m", d_in)
    s = ca.MX.sym("s", d_in, d_in)
    M, S, V = model.moments_function(True).call([m, s], True, False)
    fns.append(_function(
        f"{p}_gp_moments", [m, s], [M, S, V],
        [("m", f"mean of the Gaussian GP input [{gp_in}]"),
         ("s", "covariance of the GP input (symmetric positive semi-definite)")],
        [("M", f"mean of the state change, [{states}]"),
         ("S", "covariance of the state change (model uncertainty included)"),
         ("V", "inv(s) cov[input, state change]")],
        "GP dynamics model at an uncertain input: exact moment matching (PILCO gp0)"))

    xs = ca.MX.sym("x", D)
    u = ca.MX.sym("u", F)
    mean, var = model.predict_function.call([ca.vertcat(_augment_expr(info, xs), u)],
                                            True, False)
    fns.append(_function(
        f"{p}_dynamics", [xs, u], [xs + mean, var],
        [("x", f"state [{states}]"), ("u", f"action [{', '.join(info.action_names)}]")],
        [("mean", f"mean of the next state (dt = {info.dt} s later), [{states}]"),
         ("var", f"latent variance of the next state, {noise}")],
        "one step of the learned dynamics at a known state and action"))

    xs = ca.MX.sym("x", D)
    act = policy.action_function().call([theta, _augment_expr(info, xs)], True, False)[0]
    fns.append(_function(
        f"{p}_policy", [xs], [act],
        [("x", f"state [{states}]")],
        [("u", f"action [{', '.join(info.action_names)}] in "
               f"[{info.action_low.tolist()}, {info.action_high.tolist()}]")],
        f"the learned {type(policy).__name__} (squashed into the action bounds)"))

    step = build_step_function(DynamicsData.from_model(model), policy, info.spec(),
                               use_kernel=False)
    m = ca.MX.sym("m", D)
    s = ca.MX.sym("s", D, D)
    m1, s1, r1 = step.call([m, s, theta], True, False)
    fns.append(_function(
        f"{p}_closed_loop_step", [m, s], [m1, s1, r1],
        [("m", f"mean of the state distribution [{states}]"),
         ("s", "covariance of the state distribution")],
        [("m_next", "mean of the next state under the policy (moment matching)"),
         ("s_next", "covariance of the next state"),
         ("r_next", "expected saturating reward at the next state")],
        "one closed-loop step of the rollout the policy was optimised on"))
    return fns


def _shapes(D: int, F: int, d_in: int) -> dict[str, tuple[list, list]]:
    """Input and output shapes of every exported Function, by suffix."""
    return {
        "gp_predict": ([[d_in, 1]], [[D, 1], [D, 1]]),
        "gp_moments": ([[d_in, 1], [d_in, d_in]], [[D, 1], [D, D], [d_in, D]]),
        "dynamics": ([[D, 1], [F, 1]], [[D, 1], [D, 1]]),
        "policy": ([[D, 1]], [[F, 1]]),
        "closed_loop_step": ([[D, 1], [D, D]], [[D, 1], [D, D], [1, 1]]),
    }


