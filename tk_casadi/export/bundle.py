"""The export's format and the bundle it is made from: the plant's description (PlantInfo), the
learned model and policy (ExportBundle), and a run's record as the CLI writes it
(run_record, read_run).

Part of :mod:`tk_casadi.export` (its docstring describes the format).
"""

from __future__ import annotations

import dataclasses
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from tk_casadi.errors import (
    DataError,
    OptionError,
)
from tk_casadi.gp import GPModel
from tk_casadi.learner import LearningLog
from tk_casadi.plant import Plant, params_identity
from tk_casadi.policy import LinearPolicy, Policy, RBFPolicy
from tk_casadi.results import (
    file_sha256,
    read_json,
)
from tk_casadi.rollout import RolloutSpec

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
    ``inputs`` (n, d), ``targets`` (n, D) and ``log_hyp`` (d+2, D), and ``row_noise``
    (n, D) when its rows carry their own noise variances) and ``policy`` (class,
    sizes, action bounds); the policy parameters are the file's ``theta``. JSON numbers
    round-trip exactly, so :func:`read_run` rebuilds the very same model and actions (the
    RBF length-scale bounds of the search are not recorded: they do not change actions).
    """
    if log.model is None:
        raise DataError("the run has no fitted model (no controlled episode)")
    m = log.model
    model = {"inputs": np.asarray(m.inputs).tolist(),
             "targets": np.asarray(m.targets).tolist(),
             "log_hyp": np.asarray(m.log_hyp).tolist()}
    if getattr(m, "row_noise", None) is not None:
        model["row_noise"] = np.asarray(m.row_noise).tolist()
    return {"plant_info": PlantInfo.from_plant(plant).to_dict(), "model": model,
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
    R = _array(md, "row_noise", f"{where}: model", ndim=2) if "row_noise" in md else None
    try:
        model = GPModel.from_data(X, Y, H, row_noise=R)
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


