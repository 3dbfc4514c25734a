"""The source artefact: what a finished source run leaves behind for transfer.

A source artefact is a directory of four files:

``manifest.json``
    Format name and version, the plant's name and physical parameters, the layout of the
    model inputs, the policy's class and settings, the learner settings of the source run,
    its seed, the versions of tk_casadi / CasADi / NumPy / SciPy / Python, the SHA-256 of
    every array file, and a SHA-256 of the manifest's own content (``manifest_sha256``,
    over the canonical JSON of every other entry).
``transitions.npz``
    ``inputs`` (m, d) model inputs ``[z(x_t)[model_inputs], u_t]``, ``targets`` (m, E)
    state deltas ``x_{t+1} - x_t``, ``episode`` (m,) the source episode of each row,
    ``episode_rewards`` (N,) the source run's reward per episode.
``gp.npz``
    ``log_hyp`` (d+2, E), the hyper-parameters of the source run's last dynamics model.
``policy.npz``
    ``theta`` (P,) the final policy parameters, ``u_max`` and ``u_offset`` (F,).

No pickle anywhere: arrays are plain ``.npy`` members read with ``allow_pickle=False``.
The ``.npz`` files are written with fixed zip timestamps and the manifest without a
creation time, so the same source run gives the same bytes (and checksums).

:func:`load_source` checks every file before using it; a missing, unreadable, altered or
ill-shaped file raises an :class:`ArtifactError` subclass whose message and ``path``
name the file.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import types
import typing
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tk_casadi.errors import (
    ArtifactChecksumError,
    ArtifactError,
    ArtifactFormatError,
    ArtifactMissingError,
    DataError,
    OptionTypeError,
)
from tk_casadi.learner import LearnerOptions, LearningLog, transitions
from tk_casadi.plant import params_identity
from tk_casadi.policy import LinearPolicy, Policy, RBFPolicy
from tk_casadi.results import (
    ManifestErrors,
    create_temporary,
    file_sha256,
    json_sha256,
    read_manifest,
    versions,
)

__all__ = [
    "ArtifactChecksumError",
    "ArtifactError",
    "ArtifactFormatError",
    "ArtifactMissingError",
    "FORMAT",
    "FORMAT_VERSION",
    "SourceArtifact",
    "learner_options_from_dict",
    "load_source",
    "save_source",
    "shipped_source",
    "source_from_log",
    "versions",
]

FORMAT = "tk_casadi.source"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
_ARRAYS = {
    "transitions.npz": ("inputs", "targets", "episode", "episode_rewards"),
    "gp.npz": ("log_hyp",),
    "policy.npz": ("theta", "u_max", "u_offset"),
}
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)


@dataclass(frozen=True, eq=False)
class SourceArtifact:
    """A source run, as transfer needs it.

    Attributes
    ----------
    inputs : (m, d) model inputs of the source transitions
    targets : (m, E) state deltas of the source transitions
    episode : (m,) int, source episode of each row (0 = first)
    episode_rewards : (N,) reward of each source episode
    log_hyp : (d+2, E) hyper-parameters of the source run's final GP model
    theta : (P,) final policy parameters
    policy_class : ``"RBFPolicy"`` or ``"LinearPolicy"``
    n_basis : int or None, RBF basis functions (None for the linear policy)
    u_max, u_offset : (F,) action half-width and centre of the policy
    plant_name : str
    plant_params : dict, the plant's physical parameters by field name
    state_dim, action_dim : int
    angle_indices : tuple of int
    model_inputs : tuple of int, indices of the augmented state in the model inputs
    learner_options : dict, the source run's :class:`LearnerOptions` as a plain dict
    seed : int or None, the seed of the source run
    versions : dict, package versions of the machine that made it
    """

    inputs: np.ndarray
    targets: np.ndarray
    episode: np.ndarray
    episode_rewards: np.ndarray
    log_hyp: np.ndarray
    theta: np.ndarray
    policy_class: str
    n_basis: int | None
    u_max: np.ndarray
    u_offset: np.ndarray
    plant_name: str
    plant_params: dict
    state_dim: int
    action_dim: int
    angle_indices: tuple[int, ...]
    model_inputs: tuple[int, ...]
    learner_options: dict = field(default_factory=dict)
    seed: int | None = None
    versions: dict = field(default_factory=dict)

    @property
    def m(self) -> int:
        """Number of source transitions."""
        return int(self.inputs.shape[0])

    @property
    def input_dim(self) -> int:
        return int(self.inputs.shape[1])

    @property
    def output_dim(self) -> int:
        return int(self.targets.shape[1])

    def policy(self) -> Policy:
        """A new policy object of the source's class and bounds (``theta`` fits it)."""
        d = len(self.model_inputs)
        if self.policy_class == "RBFPolicy":
            return RBFPolicy(d, self.u_max, n_basis=int(self.n_basis), u_offset=self.u_offset)
        if self.policy_class == "LinearPolicy":
            return LinearPolicy(d, self.u_max, u_offset=self.u_offset)
        raise DataError(f"unknown policy class {self.policy_class!r}")

    def options(self) -> LearnerOptions:
        """The source run's :class:`LearnerOptions`."""
        return learner_options_from_dict(self.learner_options)


def learner_options_from_dict(d: dict) -> LearnerOptions:
    """Rebuild :class:`LearnerOptions` from ``dataclasses.asdict`` output (JSON).

    Nested options (``gp``, ``sparse_gp``, ``search``) are rebuilt by their declared
    dataclass types and JSON lists become tuples where a tuple is declared; a field the
    file lacks (an artefact written before the field existed) takes its default.
    """
    return _dataclass_from_dict(LearnerOptions, d)


def _dataclass_from_dict(cls, d: dict):
    if not isinstance(d, dict):
        raise ArtifactFormatError("manifest.json", f"{cls.__name__} must be stored as an "
                                                   f"object, got {type(d).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ArtifactFormatError("manifest.json", f"unknown {cls.__name__} fields "
                                                   f"{unknown}")
    kwargs = {}
    for name, value in d.items():
        kind = hints.get(name)
        options = typing.get_args(kind) if typing.get_origin(kind) in (
            typing.Union, types.UnionType) else (kind,)
        nested = next((k for k in options if dataclasses.is_dataclass(k)), None)
        if nested is not None and isinstance(value, dict):
            value = _dataclass_from_dict(nested, value)
        elif isinstance(value, list) and any(
                k is tuple or typing.get_origin(k) is tuple for k in options):
            # tuple[SomeDataclass, ...] (e.g. LearnerOptions.constraints): rebuild each
            items = [a for k in options if typing.get_origin(k) is tuple
                     for a in typing.get_args(k) if dataclasses.is_dataclass(a)]
            value = tuple(_dataclass_from_dict(items[0], v) if items and isinstance(v, dict)
                          else v for v in value)
        kwargs[name] = value
    return cls(**kwargs)


def _policy_fields(policy: Policy) -> tuple[str, int | None]:
    if isinstance(policy, RBFPolicy):
        return "RBFPolicy", int(policy.n_basis)
    if isinstance(policy, LinearPolicy):
        return "LinearPolicy", None
    raise OptionTypeError(f"cannot store a policy of class {type(policy).__name__}")


def source_from_log(log: LearningLog, seed: int | None = None) -> SourceArtifact:
    """Collect a finished :class:`~tk_casadi.learner.LearningLog` into a source artefact.

    Parameters
    ----------
    log : LearningLog with a fitted model (at least one controlled episode)
    seed : the seed the run was started from (recorded, not used)
    """
    if log.model is None:
        raise DataError("the log has no fitted model: the source run needs at least one "
                         "controlled episode")
    parts = [transitions(log.spec, r.states, r.actions) for r in log.records]
    inputs = np.vstack([p[0] for p in parts])
    targets = np.vstack([p[1] for p in parts])
    episode = np.concatenate([np.full(len(p[0]), i, dtype=np.int64)
                              for i, p in enumerate(parts)])
    policy_class, n_basis = _policy_fields(log.policy)
    params = log.plant_params
    if dataclasses.is_dataclass(params):
        params = params_identity(params)
    opts = {} if log.options is None else log.options.identity()
    return SourceArtifact(
        inputs=inputs, targets=targets, episode=episode, episode_rewards=log.rewards,
        log_hyp=np.array(log.model.log_hyp), theta=np.array(log.theta, float),
        policy_class=policy_class, n_basis=n_basis, u_max=np.array(log.policy.u_max),
        u_offset=np.array(log.policy.u_offset), plant_name=log.plant_name,
        plant_params=dict(params or {}), state_dim=log.spec.state_dim,
        action_dim=log.policy.action_dim, angle_indices=tuple(log.spec.angle_indices),
        model_inputs=tuple(log.spec.model_inputs), learner_options=opts, seed=seed,
        versions=versions())


# ------------------------------------------------------------------------------ write
def _write_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    """An ``.npz`` np.load reads, with fixed timestamps (same arrays -> same bytes)."""
    fd, tmp = create_temporary(path.parent, prefix=path.name, suffix=".tmp")
    os.close(fd)
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED) as zf:
            for name in sorted(arrays):
                buf = io.BytesIO()
                np.lib.format.write_array(buf, np.ascontiguousarray(arrays[name]),
                                          allow_pickle=False)
                info = zipfile.ZipInfo(name + ".npy", date_time=_ZIP_TIME)
                info.external_attr = 0o644 << 16
                zf.writestr(info, buf.getvalue())
        os.replace(tmp, path)  # 0666 & ~umask, as result files (tk_casadi.results)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _write_text(path: Path, text: str) -> None:
    fd, tmp = create_temporary(path.parent, prefix=path.name, suffix=".tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


def save_source(log: LearningLog | SourceArtifact, directory, seed: int | None = None) -> Path:
    """Write a source artefact into ``directory`` (created if needed; files replaced).

    Parameters
    ----------
    log : LearningLog of the source run, or an already collected SourceArtifact
    directory : path of the artefact directory
    seed : the source run's seed, recorded in the manifest (ignored for a SourceArtifact)

    Returns
    -------
    Path of the manifest.
    """
    art = log if isinstance(log, SourceArtifact) else source_from_log(log, seed=seed)
    _check_shapes(art, Path(directory))
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    arrays = {
        "transitions.npz": {"inputs": art.inputs, "targets": art.targets,
                            "episode": np.asarray(art.episode, np.int64),
                            "episode_rewards": np.asarray(art.episode_rewards, float)},
        "gp.npz": {"log_hyp": art.log_hyp},
        "policy.npz": {"theta": art.theta, "u_max": art.u_max, "u_offset": art.u_offset},
    }
    files = {}
    for name, content in arrays.items():
        _write_npz(out / name, {k: np.asarray(v) for k, v in content.items()})
        files[name] = file_sha256(out / name)
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "plant": {"name": art.plant_name, "params": art.plant_params,
                  "state_dim": art.state_dim, "action_dim": art.action_dim,
                  "angle_indices": list(art.angle_indices),
                  "model_inputs": list(art.model_inputs)},
        "policy": {"class": art.policy_class, "n_basis": art.n_basis,
                   "n_params": int(art.theta.size)},
        "transitions": {"m": art.m, "input_dim": art.input_dim,
                        "output_dim": art.output_dim,
                        "episodes": int(np.asarray(art.episode_rewards).size)},
        "learner_options": art.learner_options,
        "seed": art.seed,
        "versions": art.versions,
        "files": files,
    }
    manifest["manifest_sha256"] = json_sha256(manifest)
    _write_text(out / MANIFEST, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return out / MANIFEST


# ------------------------------------------------------------------------------- read
def _read_manifest(path: Path) -> dict:
    return read_manifest(path, what="the source artefact", format=FORMAT,
                         format_version=FORMAT_VERSION,
                         sections={"plant": dict, "policy": dict, "transitions": dict,
                                   "files": dict},
                         errors=ManifestErrors(ArtifactMissingError, ArtifactFormatError,
                                               ArtifactFormatError, ArtifactChecksumError))


def _read_npz(path: Path, expected_sha: str | None, keys: tuple[str, ...]) -> dict:
    if not path.is_file():
        raise ArtifactMissingError(path, "file of the source artefact is missing")
    if expected_sha is None:
        raise ArtifactFormatError(path, "the manifest records no checksum for this file")
    if file_sha256(path) != expected_sha:
        raise ArtifactChecksumError(path, "SHA-256 differs from the manifest's "
                                          "(altered or replaced file)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            missing = [k for k in keys if k not in npz.files]
            if missing:
                raise ArtifactFormatError(path, f"arrays {missing} are missing")
            arrays = {k: np.array(npz[k]) for k in keys}
    except ArtifactError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise ArtifactFormatError(path, f"not a readable .npz without pickled objects "
                                        f"({exc})") from None
    for k, a in arrays.items():  # save_source writes integers and floats only
        if a.dtype.kind not in "iuf":
            raise ArtifactFormatError(path, f"array {k} must hold real numbers, got dtype "
                                            f"{a.dtype}")
    return arrays


def _check_shapes(art: SourceArtifact, where: Path) -> None:
    """Raise ArtifactFormatError (naming the file) unless the arrays fit together."""
    m, d = np.shape(art.inputs) if np.ndim(art.inputs) == 2 else (None, None)
    t = where / "transitions.npz"
    if m is None or m < 2:
        raise ArtifactFormatError(t, f"inputs must be an (m, d) matrix with m >= 2, got "
                                     f"shape {np.shape(art.inputs)}")
    if np.ndim(art.targets) != 2 or np.shape(art.targets)[0] != m:
        raise ArtifactFormatError(t, f"targets must be ({m}, E), got {np.shape(art.targets)}")
    if np.shape(art.episode) != (m,):
        raise ArtifactFormatError(t, f"episode must be ({m},), got {np.shape(art.episode)}")
    for name in ("inputs", "targets", "episode_rewards"):
        if not np.all(np.isfinite(getattr(art, name))):
            raise ArtifactFormatError(t, f"{name} has non-finite entries")
    E = np.shape(art.targets)[1]
    if np.shape(art.log_hyp) != (d + 2, E) or not np.all(np.isfinite(art.log_hyp)):
        raise ArtifactFormatError(where / "gp.npz", f"log_hyp must be finite of shape "
                                                    f"{(d + 2, E)}, got "
                                                    f"{np.shape(art.log_hyp)}")
    if len(art.model_inputs) + art.action_dim != d:
        raise ArtifactFormatError(where / MANIFEST, f"model_inputs {art.model_inputs} and "
                                                    f"{art.action_dim} actions do not give "
                                                    f"the {d} input columns")
    p = where / "policy.npz"
    try:
        policy = art.policy()
    except (ValueError, TypeError) as exc:
        raise ArtifactFormatError(p, f"policy settings do not build a policy ({exc})") from None
    if np.shape(art.theta) != (policy.n_params,) or not np.all(np.isfinite(art.theta)):
        raise ArtifactFormatError(p, f"theta must be finite with {policy.n_params} entries "
                                     f"for a {art.policy_class}, got {np.shape(art.theta)}")


def load_source(directory) -> SourceArtifact:
    """Read and check a source artefact written by :func:`save_source`.

    Raises
    ------
    ArtifactMissingError, ArtifactChecksumError, ArtifactFormatError
        naming the file that is missing, altered or malformed.
    """
    where = Path(directory)
    manifest = _read_manifest(where / MANIFEST)
    files = manifest["files"]
    data = {name: _read_npz(where / name, files.get(name), keys)
            for name, keys in _ARRAYS.items()}
    plant, pol = manifest["plant"], manifest["policy"]
    tr, gp, po = data["transitions.npz"], data["gp.npz"], data["policy.npz"]
    try:
        art = SourceArtifact(
            inputs=tr["inputs"].astype(float), targets=tr["targets"].astype(float),
            episode=tr["episode"].astype(np.int64), episode_rewards=tr["episode_rewards"],
            log_hyp=gp["log_hyp"].astype(float), theta=po["theta"].astype(float),
            policy_class=str(pol["class"]), n_basis=pol.get("n_basis"),
            u_max=po["u_max"].astype(float), u_offset=po["u_offset"].astype(float),
            plant_name=str(plant["name"]), plant_params=dict(plant.get("params", {})),
            state_dim=int(plant["state_dim"]), action_dim=int(plant["action_dim"]),
            angle_indices=tuple(int(i) for i in plant["angle_indices"]),
            model_inputs=tuple(int(i) for i in plant["model_inputs"]),
            learner_options=dict(manifest.get("learner_options") or {}),
            seed=manifest.get("seed"), versions=dict(manifest.get("versions") or {}))
    except (KeyError, TypeError, ValueError) as exc:
        raise ArtifactFormatError(where / MANIFEST, f"incomplete plant or policy section "
                                                    f"({exc!r})") from None
    _check_shapes(art, where)
    return art


def shipped_source(name: str = "cartpole_source") -> Path:
    """Directory of a source artefact shipped with the package (``tk_casadi/data/<name>``).

    The cart-pole one (pole 0.5 kg) is what ``tk-casadi demo`` transfers from; how it was
    made is in ``docs/transfer.md``.
    """
    from importlib import resources

    path = Path(str(resources.files("tk_casadi").joinpath("data", name)))
    if not (path / "manifest.json").is_file():
        raise ArtifactMissingError(path / "manifest.json",
                                   f"no shipped source artefact named {name!r}")
    return path
