"""Symbolic export: a learned dynamics model and policy as CasADi files or C code.

A learned controller is only useful outside Python if it can leave Python. This module
writes the GP dynamics model and the policy of a run as **named** ``casadi.Function``
objects (inputs and outputs named, every name prefixed by the plant's name), either as
``.casadi`` files (``Function.save``; any CasADi program loads them) or as C code
(CasADi's code generator, with a header, an example ``main.c`` and the one-line build
command), together with a JSON manifest. For a plant ``p`` the Functions are:

``p_gp_predict``  ``(x[d]) -> (mean[D], var[D])``
    the GP at a known model input ``x = [z(state)[model_inputs], action]``: mean and
    latent variance (observation noise excluded) of the state change.
``p_gp_moments``  ``(m[d], s[d, d]) -> (M[D], S[D, D], V[d, D])``
    exact moment matching at an uncertain model input ``N(m, s)`` (PILCO ``gp0``):
    mean, covariance and ``inv(s) cov[input, change]`` of the state change.
``p_dynamics``  ``(x[D], u[F]) -> (mean[D], var[D])``
    the next state at a known state and action: ``x + mean`` of the GP (angles turned
    into their ``(sin, cos)`` pairs inside) and the latent variance.
``p_policy``  ``(x[D]) -> u[F]``
    the squashed policy action at a state (parameters embedded as constants).
``p_closed_loop_step``  ``(m[D], s[D, D]) -> (m_next[D], s_next[D, D], r_next)``
    one step of the closed-loop rollout the policy was optimised on: the state
    distribution ``N(m, s)`` through policy and GP by moment matching, and the expected
    reward at the next state.

Every Function is a pure MX graph with the data as constants: it references no compiled
routine (the rollout's ``use_kernel=False`` path), so it serialises, loads and
code-generates anywhere.

Folder layout (``export(bundle, DIR, formats)``)::

    DIR/manifest.json                  what is in the folder (below)
    DIR/casadi/<p>_<function>.casadi   format "casadi": one file per Function
    DIR/c/<p>.c, DIR/c/<p>.h           format "c": all Functions in one C file
    DIR/c/main.c                       an example caller (also a generic evaluator)

The manifest records the format and its version, each Function's inputs and outputs
(name, shape, meaning), the plant (state and action names, action bounds, time step,
angle indices, model-input names, physical parameters), the model and policy sizes, the
versions of tk_casadi, CasADi, NumPy and Python, the source run, the SHA-256 of every
file, the C build command, and a SHA-256 of its own content (``manifest_sha256``).

Loading and trust
-----------------
:func:`load` checks the manifest (format, version, its own checksum, the CasADi version,
the shapes it records) and the SHA-256 of every file **before** it deserialises
anything, and afterwards that every Function has the recorded name and signature; each
problem raises an :class:`~tk_casadi.errors.ExportError` subclass naming the file.

A ``.casadi`` file is code-like: deserialising one may load shared libraries or run
code-generation plugins it names. The checksums detect damaged, truncated or
accidentally altered files; they do **not** protect against someone who can rewrite the
folder (they can rewrite the manifest too). Load only exports you made yourself or
received from someone you trust, as you would a Python file.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import re
import secrets
import shutil
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from tk_casadi.errors import (
    DataError,
    ExportChecksumError,
    ExportError,
    ExportFormatError,
    ExportMissingError,
    ExportVersionError,
    OptionError,
)
from tk_casadi.gp import GPModel
from tk_casadi.learner import LearningLog
from tk_casadi.plant import Plant, params_identity
from tk_casadi.policy import LinearPolicy, Policy, RBFPolicy
from tk_casadi.results import (
    ManifestErrors,
    file_sha256,
    json_sha256,
    read_json,
    read_manifest,
    versions,
)
from tk_casadi.rollout import DynamicsData, RolloutSpec, build_step_function

__all__ = [
    "FORMAT",
    "FORMATS",
    "FORMAT_VERSION",
    "ExportBundle",
    "ExportedFunction",
    "LoadedExport",
    "PlantInfo",
    "build_functions",
    "check_pure",
    "export",
    "load",
    "read_run",
    "run_record",
    "verify",
]

FORMAT = "tk_casadi.export"
FORMAT_VERSION = 1
FORMATS = ("casadi", "c")
MANIFEST = "manifest.json"
#: class names of the Functions an exported graph may contain (no External, no Callback)
_PURE = ("MXFunction", "SXFunction")


def _prefix(name: str) -> str:
    """The Function-name prefix of a plant name: a C identifier CasADi accepts.

    CasADi's Function names start with a letter and have no consecutive underscores
    (``Function.check_name``); every exported name is ``<prefix>_<function>``. So each run
    of characters other than ASCII letters and digits becomes one ``_``, leading and
    trailing ``_`` are dropped, and a prefix that does not start with a letter gets
    ``p_`` in front: ``cart_pole_`` -> ``cart_pole``, ``9lives`` -> ``p_9lives``,
    ``gymnasium:Pendulum-v1`` -> ``gymnasium_Pendulum_v1``.
    """
    p = re.sub(r"[^A-Za-z0-9]+", "_", str(name)).strip("_")
    return p if re.match(r"[A-Za-z]", p) else ("p_" + p if p else "p")


def _array(d: Mapping, key: str, where: str, shape: tuple[int, ...] | None = None,
           ndim: int | None = None) -> np.ndarray:
    """``d[key]`` as a finite float array (DataError naming ``where.key`` otherwise)."""
    if key not in d:
        raise DataError(f"{where}: missing {key!r}")
    try:
        a = np.asarray(d[key], dtype=float)
    except (TypeError, ValueError) as exc:
        raise DataError(f"{where}.{key} is not a numeric array ({exc})") from None
    if (shape is not None and a.shape != shape) or (ndim is not None and a.ndim != ndim):
        want = shape if shape is not None else f"{ndim}-d"
        raise DataError(f"{where}.{key} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise DataError(f"{where}.{key} has non-finite entries")
    return a


# ------------------------------------------------------------------------- plant
@dataclass(frozen=True, eq=False)
class PlantInfo:
    """What an export records about the plant (no simulator needed to use it).

    Attributes
    ----------
    name : str, the plant's registered name (prefix of every Function name)
    state_names : tuple of D str
    action_names : tuple of F str
    action_low, action_high : (F,) action bounds
    dt : float, control period in s
    angle_indices : tuple of int, state dimensions that are angles
    initial_mean : (D,), initial_cov : (D, D), the initial-state distribution
    reward_W : (D1, D1), reward_target : (D1,), the saturating reward on the augmented
        state ``z = [x, sin x_i, cos x_i, ...]`` (``D1 = D + 2A``)
    params : dict, the plant's physical parameters by field name
    """

    name: str
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    action_low: np.ndarray
    action_high: np.ndarray
    dt: float
    angle_indices: tuple[int, ...]
    initial_mean: np.ndarray
    initial_cov: np.ndarray
    reward_W: np.ndarray
    reward_target: np.ndarray
    params: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise DataError(f"PlantInfo.name must be a non-empty string, got {self.name!r}")
        object.__setattr__(self, "state_names", tuple(str(s) for s in self.state_names))
        object.__setattr__(self, "action_names", tuple(str(s) for s in self.action_names))
        object.__setattr__(self, "angle_indices", tuple(int(i) for i in self.angle_indices))
        D, F = len(self.state_names), len(self.action_names)
        D1 = D + 2 * len(self.angle_indices)
        shapes = {"action_low": (F,), "action_high": (F,), "initial_mean": (D,),
                  "initial_cov": (D, D), "reward_W": (D1, D1), "reward_target": (D1,)}
        values = {k: getattr(self, k) for k in shapes}
        for key, shape in shapes.items():
            object.__setattr__(self, key, _array(values, key, "PlantInfo", shape=shape))
        if np.any(self.action_high <= self.action_low):
            raise DataError(f"PlantInfo: action bounds must satisfy low < high, got "
                            f"{self.action_low} and {self.action_high}")
        if not all(0 <= i < D for i in self.angle_indices):
            raise DataError(f"PlantInfo.angle_indices {self.angle_indices} out of range for "
                            f"{D} states")
        if not (isinstance(self.dt, (int, float)) and np.isfinite(self.dt) and self.dt > 0):
            raise DataError(f"PlantInfo.dt must be a positive number, got {self.dt!r}")
        object.__setattr__(self, "dt", float(self.dt))
        object.__setattr__(self, "params", dict(self.params or {}))

    @classmethod
    def from_plant(cls, plant: Plant) -> PlantInfo:
        """From a plant object (see :class:`tk_casadi.plant.Plant`)."""
        spec = RolloutSpec.from_plant(plant, horizon=1)
        params = getattr(plant, "params", None)
        if dataclasses.is_dataclass(params):
            params = params_identity(params)
        return cls(name=plant.name, state_names=plant.state_names,
                   action_names=plant.action_names, action_low=plant.action_low,
                   action_high=plant.action_high, dt=plant.dt,
                   angle_indices=plant.angle_indices, initial_mean=plant.initial_mean,
                   initial_cov=plant.initial_cov, reward_W=spec.reward_W,
                   reward_target=spec.reward_target, params=dict(params or {}))

    @property
    def state_dim(self) -> int:
        """D."""
        return len(self.state_names)

    @property
    def action_dim(self) -> int:
        """F."""
        return len(self.action_names)

    def spec(self, horizon: int = 1) -> RolloutSpec:
        """The rollout's view of this plant."""
        return RolloutSpec(state_dim=self.state_dim, angle_indices=self.angle_indices,
                           horizon=horizon, reward_W=self.reward_W,
                           reward_target=self.reward_target)

    @property
    def model_inputs(self) -> tuple[int, ...]:
        """Indices of the augmented state the policy and the GP see."""
        return self.spec().model_inputs

    @property
    def input_names(self) -> tuple[str, ...]:
        """Names of the policy inputs ``z[model_inputs]``, e.g. ``sin(theta)``."""
        names = list(self.state_names)
        for i in self.angle_indices:
            names += [f"sin({self.state_names[i]})", f"cos({self.state_names[i]})"]
        return tuple(names[i] for i in self.model_inputs)

    @property
    def model_input_names(self) -> tuple[str, ...]:
        """Names of the GP inputs ``[z[model_inputs], u]``."""
        return self.input_names + self.action_names

    def to_dict(self) -> dict:
        """JSON-friendly form (see :meth:`from_dict`)."""
        return {"name": self.name, "state_names": list(self.state_names),
                "action_names": list(self.action_names),
                "action_low": self.action_low.tolist(),
                "action_high": self.action_high.tolist(), "dt": self.dt,
                "angle_indices": list(self.angle_indices),
                "initial_mean": self.initial_mean.tolist(),
                "initial_cov": self.initial_cov.tolist(), "reward_W": self.reward_W.tolist(),
                "reward_target": self.reward_target.tolist(), "params": self.params,
                "model_inputs": list(self.model_inputs),
                "input_names": list(self.input_names)}

    @classmethod
    def from_dict(cls, d: Mapping) -> PlantInfo:
        """Inverse of :meth:`to_dict` (derived entries are recomputed, not read)."""
        if not isinstance(d, Mapping):
            raise DataError(f"plant information must be a JSON object, got {type(d).__name__}")
        keys = ("name", "state_names", "action_names", "action_low", "action_high", "dt",
                "angle_indices", "initial_mean", "initial_cov", "reward_W", "reward_target")
        missing = [k for k in keys if k not in d]
        if missing:
            raise DataError(f"plant information lacks {missing}")
        try:
            return cls(**{k: d[k] for k in keys}, params=dict(d.get("params") or {}))
        except (TypeError, ValueError) as exc:
            raise DataError(f"plant information is malformed ({exc})") from None


def _augment_expr(info: PlantInfo, x):
    """``z[model_inputs]`` of a state expression ``x`` (D, 1): angles as (sin, cos)."""
    parts = [x]
    for i in info.angle_indices:
        parts += [ca.sin(x[i]), ca.cos(x[i])]
    z = ca.vertcat(*parts)
    return z[list(info.model_inputs)]


# ------------------------------------------------------------------------ bundle
def _policy_record(policy: Policy) -> dict:
    if isinstance(policy, RBFPolicy):
        cls, n_basis = "RBFPolicy", int(policy.n_basis)
    elif isinstance(policy, LinearPolicy):
        cls, n_basis = "LinearPolicy", None
    else:
        raise OptionError(f"cannot export a policy of class {type(policy).__name__}")
    return {"class": cls, "n_basis": n_basis, "input_dim": int(policy.input_dim),
            "n_params": int(policy.n_params), "u_max": policy.u_max.tolist(),
            "u_offset": policy.u_offset.tolist()}


def _policy_from_record(d: Mapping, where: str) -> Policy:
    if not isinstance(d, Mapping):
        raise DataError(f"{where}: the policy section must be a JSON object")
    cls = d.get("class")
    u_max = _array(d, "u_max", where, ndim=1)
    u_off = _array(d, "u_offset", where, shape=u_max.shape)
    try:
        input_dim = int(d["input_dim"])
        if cls == "RBFPolicy":
            return RBFPolicy(input_dim, u_max, n_basis=int(d["n_basis"]), u_offset=u_off)
        if cls == "LinearPolicy":
            return LinearPolicy(input_dim, u_max, u_offset=u_off)
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{where}: the policy section is malformed ({exc!r})") from None
    raise DataError(f"{where}: unknown policy class {cls!r}")


@dataclass(frozen=True, eq=False)
class ExportBundle:
    """What an export is made of: plant, GP dynamics model, policy and its parameters.

    Attributes
    ----------
    plant : PlantInfo
    model : GPModel on ``[z[model_inputs], u] -> x_next - x`` (input dim ``d``, D outputs)
    policy : Policy on ``z[model_inputs]`` with F actions
    theta : (n_params,) the policy's parameters
    source : dict, where it came from (recorded in the manifest), e.g.
        ``{"kind": "run", "path": ..., "sha256": ...}``
    """

    plant: PlantInfo
    model: GPModel
    policy: Policy
    theta: np.ndarray
    source: dict = field(default_factory=lambda: {"kind": "python"})

    def __post_init__(self) -> None:
        info = self.plant
        if not isinstance(info, PlantInfo):
            raise DataError("ExportBundle.plant must be a PlantInfo")
        if not isinstance(self.model, GPModel):
            raise DataError("ExportBundle.model must be a tk_casadi.gp.GPModel")
        if not isinstance(self.policy, Policy):
            raise DataError("ExportBundle.policy must be a tk_casadi.policy.Policy")
        d = len(info.model_inputs)
        D, F = info.state_dim, info.action_dim
        if self.model.input_dim != d + F or self.model.output_dim != D:
            raise DataError(f"the GP model maps {self.model.input_dim} inputs to "
                            f"{self.model.output_dim} outputs; the plant needs {d + F} "
                            f"inputs ({', '.join(info.model_input_names)}) and {D} outputs")
        if self.policy.input_dim != d or self.policy.action_dim != F:
            raise DataError(f"the policy maps {self.policy.input_dim} inputs to "
                            f"{self.policy.action_dim} actions; the plant needs {d} and {F}")
        theta = np.asarray(self.theta, dtype=float).reshape(-1)
        if theta.size != self.policy.n_params or not np.all(np.isfinite(theta)):
            raise DataError(f"theta must be finite with {self.policy.n_params} entries, got "
                            f"{theta.size}")
        object.__setattr__(self, "theta", theta)
        object.__setattr__(self, "source", dict(self.source or {}))

    @property
    def prefix(self) -> str:
        """The prefix of every Function name (the plant's name as a C identifier)."""
        return _prefix(self.plant.name)

    @classmethod
    def from_log(cls, log: LearningLog, plant: Plant, source: dict | None = None
                 ) -> ExportBundle:
        """From a finished :class:`~tk_casadi.learner.LearningLog`: its last model and
        final policy (the model the final policy was optimised on)."""
        if log.model is None:
            raise DataError("the run has no fitted model (no controlled episode)")
        return cls(plant=PlantInfo.from_plant(plant), model=log.model, policy=log.policy,
                   theta=log.theta, source=source or {"kind": "python"})

    @classmethod
    def from_source_artifact(cls, artifact: Any, plant: PlantInfo | Plant,
                             path: str | os.PathLike | None = None) -> ExportBundle:
        """From a source artefact of :mod:`tk_casadi.transfer` (``load_source``).

        The model is the GP on all the artefact's transitions with its recorded
        hyper-parameters (the model transfer starts from); the policy is the artefact's.

        Parameters
        ----------
        artifact : object with ``inputs``, ``targets``, ``log_hyp``, ``theta``,
            ``model_inputs``, ``plant_name`` and a ``policy()`` method (a
            ``tk_casadi.transfer.SourceArtifact``)
        plant : PlantInfo or plant object of the artefact's plant (names, bounds)
        path : the artefact's folder, recorded as the source
        """
        info = plant if isinstance(plant, PlantInfo) else PlantInfo.from_plant(plant)
        if tuple(artifact.model_inputs) != info.model_inputs:
            raise DataError(f"the artefact's model inputs {tuple(artifact.model_inputs)} are "
                            f"not the plant's {info.model_inputs}")
        if artifact.plant_name != info.name:
            raise DataError(f"the artefact is of plant {artifact.plant_name!r}, not "
                            f"{info.name!r}")
        model = GPModel.from_data(artifact.inputs, artifact.targets, artifact.log_hyp)
        source: dict = {"kind": "source-artefact"}
        if path is not None:
            p = Path(path)
            source["path"] = str(p.resolve())
            if (p / MANIFEST).is_file():
                source["manifest_file_sha256"] = file_sha256(p / MANIFEST)
        return cls(plant=info, model=model, policy=artifact.policy(), theta=artifact.theta,
                   source=source)


def run_record(log: LearningLog, plant: Plant) -> dict:
    """The sections ``tk-casadi learn --out`` adds to its result file for export.

    ``plant_info`` (:meth:`PlantInfo.to_dict`), ``model`` (the final GP's training
    ``inputs`` (n, d), ``targets`` (n, D) and ``log_hyp`` (d+2, D)) and ``policy`` (class,
    sizes, action bounds); the policy parameters are the file's ``theta``. JSON numbers
    round-trip exactly, so :func:`read_run` rebuilds the very same model and actions (the
    RBF length-scale bounds of the search are not recorded: they do not change actions).
    """
    if log.model is None:
        raise DataError("the run has no fitted model (no controlled episode)")
    m = log.model
    return {"plant_info": PlantInfo.from_plant(plant).to_dict(),
            "model": {"inputs": np.asarray(m.inputs).tolist(),
                      "targets": np.asarray(m.targets).tolist(),
                      "log_hyp": np.asarray(m.log_hyp).tolist()},
            "policy": _policy_record(log.policy)}


def read_run(path: str | os.PathLike) -> ExportBundle:
    """The bundle of a ``tk-casadi learn --out`` result file.

    Raises
    ------
    DataError
        naming the file, when it is unreadable or lacks the sections :func:`run_record`
        writes (files of older versions of ``learn``).
    """
    p = Path(path)
    rec = read_json(p)
    if not isinstance(rec, dict):
        raise DataError(f"{p}: not a result object")
    missing = [k for k in ("plant_info", "model", "policy", "theta") if k not in rec]
    if missing:
        raise DataError(f"{p}: lacks {missing}; write the run with `tk-casadi learn --out` "
                        f"of this version")
    where = str(p)
    try:
        info = PlantInfo.from_dict(rec["plant_info"])
    except DataError as exc:
        raise DataError(f"{p}: {exc}") from None
    md = rec["model"]
    if not isinstance(md, Mapping):
        raise DataError(f"{p}: the model section must be a JSON object")
    X = _array(md, "inputs", f"{where}: model", ndim=2)
    Y = _array(md, "targets", f"{where}: model", ndim=2)
    H = _array(md, "log_hyp", f"{where}: model", ndim=2)
    try:
        model = GPModel.from_data(X, Y, H)
    except DataError as exc:
        raise DataError(f"{p}: model: {exc}") from None
    policy = _policy_from_record(rec["policy"], f"{where}: policy")
    theta = _array(rec, "theta", where, ndim=1)
    source = {"kind": "run", "path": str(p.resolve()), "sha256": file_sha256(p)}
    if "seed" in rec:
        source["seed"] = rec["seed"]
    try:
        return ExportBundle(plant=info, model=model, policy=policy, theta=theta,
                            source=source)
    except DataError as exc:
        raise DataError(f"{p}: {exc}") from None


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


# ------------------------------------------------------------------------ C code
_MAIN_C = """\
/* Example caller of the functions tk_casadi exported for the plant "{plant}".
 *
 * Build:  {build}
 * Run:    ./{exe}                 the policy and the learned dynamics at the
 *                                 initial mean state
 *         ./{exe} NAME < input    evaluate function NAME: read every input's entries
 *                                 (column-major, whitespace separated) from stdin and
 *                                 print every output's nonzeros, one output per line
 *
 * Each generated function has the CasADi C API: NAME(arg, res, iw, w, mem) with work
 * sizes from NAME_work and sparsity patterns from NAME_sparsity_in/out (see {header}).
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "{header}"

typedef struct {{
  const char* name;
  int (*eval)(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w,
              int mem);
  int (*work)(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w);
  casadi_int (*n_in)(void);
  casadi_int (*n_out)(void);
  const casadi_int* (*sparsity_in)(casadi_int i);
  const casadi_int* (*sparsity_out)(casadi_int i);
}} entry;

static const entry functions[] = {{
{table}
}};
static const int n_functions = {n_functions};

/* Number of stored entries of a CasADi sparsity pattern: [nrow, ncol, colind.., row..],
 * or the compressed dense form [nrow, ncol, 1]. */
static casadi_int nnz(const casadi_int* sp) {{
  if (sp[2] == 1) return sp[0] * sp[1];
  return sp[2 + sp[1]];
}}

/* Evaluate e with inputs in[i] (dense or nonzeros) into out[i]; 0 on success. */
static int call(const entry* e, const casadi_real** in, casadi_real** out) {{
  casadi_int sz_arg, sz_res, sz_iw, sz_w, i;
  const casadi_real** arg;
  casadi_real** res;
  casadi_int* iw;
  casadi_real* w;
  int flag;
  if (e->work(&sz_arg, &sz_res, &sz_iw, &sz_w)) return 1;
  arg = malloc(sizeof(casadi_real*) * (sz_arg > 0 ? sz_arg : 1));
  res = malloc(sizeof(casadi_real*) * (sz_res > 0 ? sz_res : 1));
  iw = malloc(sizeof(casadi_int) * (sz_iw > 0 ? sz_iw : 1));
  w = malloc(sizeof(casadi_real) * (sz_w > 0 ? sz_w : 1));
  for (i = 0; i < e->n_in(); ++i) arg[i] = in[i];
  for (i = 0; i < e->n_out(); ++i) res[i] = out[i];
  flag = e->eval(arg, res, iw, w, 0);
  free(arg); free(res); free(iw); free(w);
  return flag;
}}

static const entry* find(const char* name) {{
  int k;
  for (k = 0; k < n_functions; ++k)
    if (strcmp(functions[k].name, name) == 0) return &functions[k];
  return NULL;
}}

/* Read the inputs of e from stdin, evaluate, print the outputs. */
static int evaluate(const entry* e) {{
  casadi_int i, j, n_in = e->n_in(), n_out = e->n_out();
  const casadi_real* in[16];
  casadi_real* out[16];
  int flag;
  if (n_in > 16 || n_out > 16) return 1;
  for (i = 0; i < n_in; ++i) {{
    casadi_int n = nnz(e->sparsity_in(i));
    casadi_real* v = malloc(sizeof(casadi_real) * (n > 0 ? n : 1));
    for (j = 0; j < n; ++j)
      if (scanf("%lf", &v[j]) != 1) {{ fprintf(stderr, "too few input values\\n"); return 1; }}
    in[i] = v;
  }}
  for (i = 0; i < n_out; ++i) {{
    casadi_int n = nnz(e->sparsity_out(i));
    out[i] = malloc(sizeof(casadi_real) * (n > 0 ? n : 1));
  }}
  flag = call(e, in, out);
  for (i = 0; i < n_out && !flag; ++i) {{
    casadi_int n = nnz(e->sparsity_out(i));
    for (j = 0; j < n; ++j) printf(j ? " %.17g" : "%.17g", out[i][j]);
    printf("\\n");
  }}
  for (i = 0; i < n_in; ++i) free((void*) in[i]);
  for (i = 0; i < n_out; ++i) free(out[i]);
  return flag;
}}

int main(int argc, char** argv) {{
  const casadi_real x0[{D}] = {{{x0}}};
  casadi_real u[{F}], x1[{D}], var[{D}];
  const casadi_real* in[2];
  casadi_real* out[2];
  int i;
  if (argc > 1) {{
    const entry* e = find(argv[1]);
    if (!e) {{ fprintf(stderr, "no function %s\\n", argv[1]); return 2; }}
    return evaluate(e);
  }}
  in[0] = x0; out[0] = u;
  if (call(find("{p}_policy"), in, out)) return 1;
  printf("state    ");
  for (i = 0; i < {D}; ++i) printf(" {fmt}", x0[i]);
  printf("\\naction   ");
  for (i = 0; i < {F}; ++i) printf(" {fmt}", u[i]);
  in[1] = u; out[0] = x1; out[1] = var;
  if (call(find("{p}_dynamics"), in, out)) return 1;
  printf("\\npredicted next state");
  for (i = 0; i < {D}; ++i) printf(" {fmt}", x1[i]);
  printf("\\n");
  return 0;
}}
"""


# ------------------------------------------------------------ writing, checked
def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # a platform without directory file descriptors
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_checked(path: Path, data: bytes, shown: Path) -> None:
    """Write ``data`` to the new file ``path``, flushed to disk, then read it back.

    ``shown`` is the file's path in the target folder, named in the error: an
    :class:`ExportError` if the write fails (disk full, file-size limit) or the file
    does not read back as written.
    """
    try:
        with open(path, "xb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        back = path.read_bytes()
    except OSError as exc:
        raise ExportError(shown, f"could not be written ({exc.strerror or exc}); nothing "
                                 f"was exported") from exc
    if back != data:
        raise ExportError(shown, f"reads back {len(back)} bytes that differ from the "
                                 f"{len(data)} written; nothing was exported")


def _casadi_bytes(f: ca.Function) -> bytes:
    """What ``f.save(file)`` writes (CasADi's file serialiser is this string serialiser
    writing to a file), so that the bytes can be written and checked here."""
    ss = ca.StringSerializer()
    ss.pack(f)
    return ss.encode().encode("ascii")


def _write_casadi(f: ExportedFunction, path: Path, shown: Path) -> None:
    """``f`` as a ``.casadi`` file, checked by reading it back and by loading it: the
    loaded Function must serialise to the same bytes."""
    data = _casadi_bytes(f.function)
    _write_checked(path, data, shown)
    try:
        loaded = ca.Function.load(str(path))
        same = not loaded.is_null() and _casadi_bytes(loaded) == data
    except RuntimeError:
        same = False
    if not same:
        raise ExportError(shown, "CasADi does not load it back as the Function written; "
                                 "nothing was exported")


_CONDITIONAL = re.compile(r"^[ \t]*#[ \t]*(if|ifdef|ifndef|endif)\b", re.M)


def _closed(text: str) -> bool:
    """Whether C text ends with a complete ``#endif`` line closing every conditional
    (what CasADi's generated source and header end with)."""
    depth = 0
    for m in _CONDITIONAL.finditer(text):
        depth += -1 if m.group(1) == "endif" else 1
        if depth < 0:
            return False
    lines = text.split("\n")
    return depth == 0 and text.endswith("\n") and lines[-2].strip() == "#endif"


def _c_source_problem(text: str, body: str) -> str | None:
    """What is wrong with a generated C source (None: complete).

    ``body`` is the code CasADi's generator holds in memory (``CodeGenerator.dump``); the
    file is that code between a preamble and the closing ``extern "C"`` block.
    """
    if text.count(body) != 1:
        return "does not hold the generated code in full"
    if not _closed(text):
        return "ends before its closing lines"
    return None


def _c_header_problem(text: str, names: Iterable[str]) -> str | None:
    """What is wrong with a generated C header (None: complete): every Function's entry
    points declared, and the closing lines present."""
    for name in names:
        for decl in (f"int {name}(const casadi_real** arg", f"int {name}_work(",
                     f"const casadi_int* {name}_sparsity_out(casadi_int i);"):
            if decl not in text:
                return f"lacks the declaration {decl!r}"
    if not _closed(text):
        return "ends before its closing lines"
    return None


def _write_c(fns: list[ExportedFunction], bundle: ExportBundle, cdir: Path,
             shown: Path) -> dict:
    """The C source, header and example of the Functions in ``cdir`` (new), checked.

    CasADi's code generator writes the source and header itself and reports no write
    error, so both are read back and checked for completeness against the code it holds
    in memory (:func:`_c_source_problem`, :func:`_c_header_problem`).
    """
    p = bundle.prefix
    cdir.mkdir()
    cg = ca.CodeGenerator(f"{p}.c", {"with_header": True})
    for f in fns:
        cg.add(f.function)
    body = cg.dump()
    cg.generate(str(cdir) + os.sep)
    for name, check in ((f"{p}.c", lambda t: _c_source_problem(t, body)),
                        (f"{p}.h", lambda t: _c_header_problem(t, [f.name for f in fns]))):
        try:
            problem = check((cdir / name).read_text())
        except (OSError, UnicodeDecodeError) as exc:
            problem = f"cannot be read back ({exc})"
        if problem:
            raise ExportError(shown / name, f"was written in part: it {problem} (disk full "
                                            f"or file-size limit?); nothing was exported")
    exe = f"{p}_example"
    build = f"gcc -O2 -o {exe} main.c {p}.c -lm"
    table = ",\n".join(
        f'  {{"{f.name}", {f.name}, {f.name}_work, {f.name}_n_in, {f.name}_n_out, '
        f"{f.name}_sparsity_in, {f.name}_sparsity_out}}" for f in fns)
    x0 = ", ".join(repr(float(v)) for v in bundle.plant.initial_mean)
    main = _MAIN_C.format(plant=bundle.plant.name, build=build, exe=exe, header=f"{p}.h",
                          table=table, n_functions=len(fns), D=bundle.plant.state_dim,
                          F=bundle.plant.action_dim, x0=x0, p=p, fmt="%.6g")
    _write_checked(cdir / "main.c", main.encode(), shown / "main.c")
    return {"source": f"c/{p}.c", "header": f"c/{p}.h", "example": "c/main.c",
            "build": build, "build_directory": "c",
            "api": "CasADi C API: NAME(arg, res, iw, w, mem), NAME_work, NAME_sparsity_in/out"}


# ------------------------------------------------------------------------ export
def _is_export(folder: Path) -> bool:
    """Whether ``folder`` holds a manifest of this format (any version)."""
    try:
        return json.loads((folder / MANIFEST).read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError, RecursionError):
        return False


#: what an export consists of in its folder; the rest of the folder is left alone
_ENTRIES = (MANIFEST, "casadi", "c")


def _target(directory: str | os.PathLike) -> Path:
    """The folder an export goes to (symbolic links resolved), checked before anything
    is written: new, empty or an earlier export whose subfolders are real folders."""
    out = Path(os.path.realpath(directory))
    if out.exists() and not out.is_dir():
        raise OptionError(f"{directory} is not a folder: give the export folder")
    if out.is_dir() and any(out.iterdir()):
        if not _is_export(out):
            raise OptionError(f"{directory} is not empty and holds no tk_casadi export: "
                              f"choose a new or empty folder (an earlier export there is "
                              f"replaced)")
        for sub in FORMATS:
            if (out / sub).is_symlink():
                raise OptionError(f"{out / sub} is a symbolic link: an export's subfolders "
                                  f"are replaced as a whole and the link's target is not "
                                  f"the export's to delete; remove the link first")
            if (out / sub).exists() and not (out / sub).is_dir():
                raise OptionError(f"{out / sub} is not a folder: the earlier export was "
                                  f"altered; remove it first")
    return out


def _new_sibling(target: Path, kind: str) -> Path:
    """A new, empty folder ``.<name>.<kind>-<random>`` beside ``target``."""
    while True:
        path = target.parent / f".{target.name}.{kind}-{secrets.token_hex(4)}"
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue


def _move_into_place(stage: Path, target: Path) -> None:
    """Put the complete export in ``stage`` at ``target`` by renames.

    A new target is the stage renamed. Otherwise the earlier export's entries move to a
    folder beside the target (the manifest first, so the folder stops being an export),
    the new ones move in (the manifest last) and the earlier ones are deleted; a failed
    rename puts everything back.
    """
    if not target.exists():
        os.rename(stage, target)
        _fsync_dir(target.parent)
        return
    old = _new_sibling(target, "old")
    moved_old, moved_new = [], []
    try:
        for name in _ENTRIES:
            if os.path.lexists(target / name):
                os.rename(target / name, old / name)
                moved_old.append(name)
        for name in reversed(_ENTRIES):
            if os.path.lexists(stage / name):
                os.rename(stage / name, target / name)
                moved_new.append(name)
    except OSError as exc:
        kept = []
        for name in reversed(moved_new):
            with contextlib.suppress(OSError):  # then the earlier entry stays aside too
                os.rename(target / name, stage / name)
        for name in reversed(moved_old):
            try:
                os.rename(old / name, target / name)
            except OSError:
                kept.append(name)
        if kept:
            raise ExportError(target, f"could not move the new export into place ({exc}), "
                                      f"nor put back the earlier export's "
                                      f"{', '.join(kept)}: they are in {old}") from exc
        old.rmdir()
        raise ExportError(target, f"could not move the new export into place ({exc}); the "
                                  f"earlier export is unchanged") from exc
    _fsync_dir(target)
    shutil.rmtree(old)


def export(bundle: ExportBundle, directory: str | os.PathLike,
           formats: Iterable[str] = ("casadi",)) -> Path:
    """Write the bundle's Functions into ``directory`` as ``.casadi`` files and/or C.

    The folder must be new, empty or an earlier export, whose manifest and ``casadi/``
    and ``c/`` subfolders are replaced (other files in it are kept; a subfolder that is a
    symbolic link is refused before anything is written); any other non-empty folder is
    refused. A symbolic link as ``directory`` is followed.

    The export is built in a new folder beside the target: every file is read back after
    writing (``.casadi`` files are also loaded back; C files are checked to be complete,
    since CasADi's code generator reports no write error), the manifest is written last
    and :func:`verify` passes, and only then is the export renamed into place. A failure
    (disk full, a file-size limit) raises :class:`ExportError` naming the file and leaves
    the target as it was. A process killed during the final renames leaves the target
    without a manifest (refused by :func:`load`) and the earlier export in a folder
    ``.<name>.old-*`` beside it.

    Parameters
    ----------
    bundle : ExportBundle
    directory : target folder
    formats : any of ``"casadi"`` (``Function.save`` files) and ``"c"`` (C code)

    Returns
    -------
    Path of the manifest.
    """
    formats = tuple(dict.fromkeys(formats))
    bad = [f for f in formats if f not in FORMATS]
    if bad or not formats:
        raise OptionError(f"formats must be a non-empty selection of {FORMATS}, got "
                          f"{formats!r}")
    target = _target(directory)
    fns = build_functions(bundle)
    target.parent.mkdir(parents=True, exist_ok=True)
    stage = _new_sibling(target, "export")
    try:
        _write_export(bundle, fns, formats, stage, target)
        _move_into_place(stage, target)
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)
    return Path(directory) / MANIFEST


def _write_export(bundle: ExportBundle, fns: list[ExportedFunction],
                  formats: tuple[str, ...], stage: Path, target: Path) -> None:
    """The whole export in the empty folder ``stage``, checked; files named as in
    ``target``."""
    entries = {f.name: f.signature() for f in fns}
    if "casadi" in formats:
        (stage / "casadi").mkdir()
        for f in fns:
            rel = f"casadi/{f.name}.casadi"
            _write_casadi(f, stage / rel, target / rel)
            entries[f.name]["file"] = rel
    c_section = _write_c(fns, bundle, stage / "c", target / "c") if "c" in formats else None
    files = {}
    for path in sorted(q for q in stage.rglob("*") if q.is_file()):
        files[path.relative_to(stage).as_posix()] = file_sha256(path)
    info, model = bundle.plant, bundle.model
    D = model.input_dim
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "formats": list(formats),
        "prefix": bundle.prefix,
        "functions": entries,
        "plant": info.to_dict(),
        "model": {"n_points": model.n_points, "input_dim": model.input_dim,
                  "output_dim": model.output_dim,
                  "input_names": list(info.model_input_names),
                  "output_names": list(info.state_names),
                  "noise_var": np.exp(2 * model.log_hyp[D + 1]).tolist(),
                  "targets": "state change x_next - x"},
        "policy": _policy_record(bundle.policy),
        "c": c_section,
        "versions": versions(),
        "source": bundle.source,
        "files": files,
    }
    manifest["manifest_sha256"] = json_sha256(manifest)
    text = json.dumps(manifest, indent=2, sort_keys=True) + "\n"
    _write_checked(stage / MANIFEST, text.encode(), target / MANIFEST)
    os.chmod(stage / MANIFEST, 0o644)
    _fsync_dir(stage)
    try:
        verify(stage)
    except ExportError as exc:
        raise ExportError(target / Path(exc.path).relative_to(stage),
                          f"{exc.message}; nothing was exported") from None


# -------------------------------------------------------------------------- load
def _casadi_series(v: str) -> tuple[str, ...]:
    return tuple(str(v).split(".")[:2])


def _read_manifest(path: Path) -> dict:
    return read_manifest(path, what="the export", format=FORMAT, format_version=FORMAT_VERSION,
                         sections={"functions": dict, "plant": dict, "model": dict,
                                   "files": dict, "versions": dict, "formats": list},
                         errors=ManifestErrors(ExportMissingError, ExportFormatError,
                                               ExportVersionError, ExportChecksumError))


def _check_signatures(manifest: dict, path: Path) -> PlantInfo:
    """The recorded shapes agree with the recorded plant and model sizes."""
    try:
        info = PlantInfo.from_dict(manifest["plant"])
    except DataError as exc:
        raise ExportFormatError(path, f"plant section: {exc}") from None
    D, F = info.state_dim, info.action_dim
    d_in = len(info.model_inputs) + F
    model = manifest["model"]
    if model.get("input_dim") != d_in or model.get("output_dim") != D:
        raise ExportFormatError(path, f"model section says {model.get('input_dim')} inputs "
                                      f"and {model.get('output_dim')} outputs; the plant "
                                      f"needs {d_in} and {D}")
    prefix = manifest.get("prefix")
    expected = {f"{prefix}_{k}": v for k, v in _shapes(D, F, d_in).items()}
    if set(manifest["functions"]) != set(expected):
        raise ExportFormatError(path, f"functions {sorted(manifest['functions'])} are not "
                                      f"the expected {sorted(expected)}")
    for name, (ins, outs) in expected.items():
        entry = manifest["functions"][name]
        try:
            got_in = [e["shape"] for e in entry["inputs"]]
            got_out = [e["shape"] for e in entry["outputs"]]
            named = all(isinstance(e["name"], str)
                        for e in entry["inputs"] + entry["outputs"])
        except (KeyError, TypeError):
            named = False
        if not named:
            raise ExportFormatError(path, f"function {name}: malformed signature (inputs "
                                          f"and outputs need a name and a shape)")
        if "file" in entry and not isinstance(entry["file"], str):
            raise ExportFormatError(path, f"function {name}: 'file' must be a path string, "
                                          f"got {entry['file']!r}")
        if got_in != ins or got_out != outs:
            raise ExportFormatError(path, f"function {name}: shapes {got_in} -> {got_out} "
                                          f"do not fit the plant ({ins} -> {outs})")
    return info


def verify(directory: str | os.PathLike) -> dict:
    """Check an export folder without loading any Function; return its manifest.

    Checks the manifest (format, version, its own checksum, sections, the shapes it
    records against the plant and model sizes) and the SHA-256 of every file it lists.
    Works for C-only exports too.

    Raises
    ------
    ExportMissingError, ExportChecksumError, ExportFormatError, ExportVersionError
        naming the offending file.
    """
    where = Path(directory)
    mpath = where / MANIFEST
    manifest = _read_manifest(mpath)
    _check_signatures(manifest, mpath)
    root = where.resolve()
    for rel, sha in sorted(manifest["files"].items()):
        if not (isinstance(sha, str) and re.fullmatch(r"[0-9a-f]{64}", sha)):
            raise ExportFormatError(mpath, f"the checksum of {rel!r} is not a SHA-256 hex "
                                           f"string: {sha!r}")
        path = where / rel
        try:
            inside = path.resolve().is_relative_to(root)
        except (OSError, ValueError):
            inside = False
        if not inside or Path(rel).is_absolute():
            raise ExportFormatError(mpath, f"file {rel!r} lies outside the export folder")
        if not path.is_file():
            raise ExportMissingError(path, "file listed in the manifest is missing")
        if file_sha256(path) != sha:
            raise ExportChecksumError(path, "SHA-256 differs from the manifest's (altered, "
                                            "replaced or damaged file)")
    for name, entry in manifest["functions"].items():
        rel = entry.get("file")
        if rel is not None and rel not in manifest["files"]:
            raise ExportFormatError(mpath, f"function {name}: file {rel!r} has no checksum")
    return manifest


@dataclass(frozen=True, eq=False)
class LoadedExport:
    """A verified export folder with its Functions loaded.

    Attributes
    ----------
    directory : Path
    manifest : dict, the parsed manifest
    plant : PlantInfo
    functions : dict of name -> casadi.Function (e.g. ``"cartpole_policy"``)
    """

    directory: Path
    manifest: dict
    plant: PlantInfo
    functions: dict[str, ca.Function]

    def __getitem__(self, name: str) -> ca.Function:
        """The Function ``name``, with or without the plant prefix (``"policy"``)."""
        if name in self.functions:
            return self.functions[name]
        full = f"{self.manifest['prefix']}_{name}"
        if full in self.functions:
            return self.functions[full]
        raise KeyError(f"no exported function {name!r}; have {sorted(self.functions)}")


def load(directory: str | os.PathLike) -> LoadedExport:
    """Verify an export folder, then load its ``.casadi`` Functions.

    Before deserialising anything (a ``.casadi`` file is code-like, see the module
    docstring): :func:`verify` and a CasADi version check (the running CasADi must be of
    the same major.minor series as the one that wrote the files). After loading: each
    Function's name, input and output names and shapes must equal the manifest's.

    Raises
    ------
    ExportMissingError, ExportChecksumError, ExportFormatError, ExportVersionError
        naming the offending file.
    """
    where = Path(directory)
    mpath = where / MANIFEST
    manifest = verify(where)
    if "casadi" not in manifest["formats"]:
        raise ExportFormatError(mpath, f"this export holds only {manifest['formats']}; "
                                       f"export with format 'casadi' to load it in Python")
    written = manifest["versions"].get("casadi")
    if _casadi_series(written) != _casadi_series(ca.__version__):
        raise ExportVersionError(mpath, f"written by CasADi {written}, running "
                                        f"{ca.__version__}: serialised Functions are only "
                                        f"read by the same major.minor series")
    info = PlantInfo.from_dict(manifest["plant"])
    functions = {}
    for name, entry in manifest["functions"].items():
        if "file" not in entry:
            raise ExportFormatError(mpath, f"function {name}: no 'file' though the export's "
                                           f"formats include 'casadi'")
        path = where / entry["file"]
        try:
            f = ca.Function.load(str(path))
        except RuntimeError as exc:
            raise ExportFormatError(path, f"CasADi cannot load it ({exc})") from None
        names_in = [e["name"] for e in entry["inputs"]]
        names_out = [e["name"] for e in entry["outputs"]]
        shapes_in = [list(f.size_in(i)) for i in range(f.n_in())]
        shapes_out = [list(f.size_out(i)) for i in range(f.n_out())]
        if (f.name() != name or f.name_in() != names_in or f.name_out() != names_out
                or shapes_in != [e["shape"] for e in entry["inputs"]]
                or shapes_out != [e["shape"] for e in entry["outputs"]]):
            raise ExportFormatError(path, f"Function {f.name()}{tuple(f.name_in())} -> "
                                          f"{tuple(f.name_out())} with shapes {shapes_in} -> "
                                          f"{shapes_out} is not the manifest's {name}")
        functions[name] = f
    return LoadedExport(directory=where, manifest=manifest, plant=info, functions=functions)
