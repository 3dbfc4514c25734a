"""Result files that are never lost and never wrong.

Every result a command or a study writes to disk goes through :func:`write_result`:

* the payload is stored together with the **configuration** that produced it, a SHA-256
  **hash** of that configuration, and the **versions** of tk_casadi, CasADi and NumPy;
* it is strict JSON: NaN and infinities are written as ``null`` (Python's ``json`` would
  write bare ``NaN``, which strict parsers reject), NumPy values become plain numbers and
  lists;
* it is written to a temporary file in the same folder, flushed and ``fsync``-ed, then
  renamed over the target (atomic on POSIX), and the folder is ``fsync``-ed, so a crash
  leaves either the old file or the complete new one;
* it gets the mode of an ordinary new file, ``0666 & ~umask`` (:func:`create_temporary`;
  ``tempfile.mkstemp`` would make it ``0600``), so that a study folder shared by a group
  (umask ``002``) is readable and writable by the group and a private one (``077``) stays
  private; source artefacts are written the same way.

A resumed run reads a file back with :func:`load_result`, which reuses it only if it
parses, its configuration hash matches the current configuration, and an optional
validation function accepts it; anything else is moved aside (renamed ``*.bad-N.json``,
named in the message given to ``log``) and ``None`` is returned, so the run is redone. A
reader that must change nothing (a study's ``report_only``) passes ``move_bad=False``: the
file is then only named as not used and left in place.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import secrets
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from tk_casadi.errors import DataError

__all__ = [
    "config_hash",
    "create_temporary",
    "load_result",
    "move_aside",
    "read_json",
    "read_manifest",
    "to_jsonable",
    "versions",
    "write_json_atomic",
    "write_result",
]


def versions() -> dict[str, str]:
    """Versions of the packages that shape a result's numbers (tk_casadi, CasADi, NumPy,
    SciPy) and of Python; the machine (``platform.machine()``), the CPU model and the
    build of the compiled routines (``compiled``: ``-march=<target> (<compiler>)`` or
    ``pure MX``, see :func:`tk_casadi.native.compiled.build_description`), which decide the
    rounding."""
    import platform

    import casadi
    import scipy

    from tk_casadi import __version__
    from tk_casadi.native.compiled import build_description, cpu_model

    return {"tk_casadi": __version__, "casadi": casadi.__version__,
            "numpy": np.__version__, "scipy": scipy.__version__,
            "python": platform.python_version(), "machine": platform.machine(),
            "cpu": cpu_model(), "compiled": build_description()}


def to_jsonable(obj: Any) -> Any:
    """``obj`` with NumPy arrays/scalars as lists/numbers and NaN/inf as ``None``.

    Dataclasses are not converted here (call :func:`dataclasses.asdict` first); tuples
    become lists; mapping keys must be strings.
    """
    if isinstance(obj, Mapping):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise DataError(f"result keys must be strings, got {k!r}")
            out[k] = to_jsonable(v)
        return out
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, Path):
        return str(obj)
    raise DataError(f"cannot store a {type(obj).__name__} in a result file: {obj!r}")


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's bytes (read in 1 MiB blocks), as a hex string."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def json_sha256(obj: Any) -> str:
    """SHA-256 of ``obj``'s canonical JSON (sorted keys, no spaces), as a hex string; what
    the manifests of source artefacts and exports record of themselves."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()
                          ).hexdigest()


class ManifestErrors(NamedTuple):
    """The :class:`~tk_casadi.errors.FileError` subclasses :func:`read_manifest` raises for
    one kind of folder (a source artefact's, an export's)."""

    missing: type
    format: type
    version: type
    checksum: type


def read_manifest(path: Path, *, what: str, format: str, format_version: int,
                  sections: Mapping[str, type], errors: ManifestErrors) -> dict:
    """A folder's ``manifest.json``, checked: readable JSON object, the ``format`` and
    ``format_version`` expected, its ``manifest_sha256`` equal to the SHA-256 of the rest
    (:func:`json_sha256`), and each of ``sections`` there with its type. Returns the
    manifest without ``manifest_sha256``.

    The one reader of the source artefacts' and the exports' manifests; ``what`` names the
    folder in the missing-file message ("the source artefact", "the export").

    Raises
    ------
    errors.missing, errors.format, errors.version, errors.checksum
        Each with the path and one line saying what is wrong.
    """
    if not path.is_file():
        raise errors.missing(path, f"{what}'s manifest is missing")
    too_deep = "not a manifest: its JSON is nested too deeply to read"
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise errors.format(path, f"not a readable JSON manifest ({exc})") from None
    except RecursionError:
        raise errors.format(path, too_deep) from None
    if not isinstance(manifest, dict):
        raise errors.format(path, "the manifest is not a JSON object")
    if manifest.get("format") != format:
        raise errors.format(path, f"format is {manifest.get('format')!r}, expected {format!r}")
    if manifest.get("format_version") != format_version:
        raise errors.version(path, f"format_version {manifest.get('format_version')!r} is "
                                   f"not supported (this tk_casadi reads {format_version})")
    recorded = manifest.pop("manifest_sha256", None)
    try:
        actual = json_sha256(manifest)
    except RecursionError:
        raise errors.format(path, too_deep) from None
    if recorded != actual:
        raise errors.checksum(path, "the manifest's content does not match its "
                                    "manifest_sha256 (edited or damaged)")
    for key, kind in sections.items():
        if not isinstance(manifest.get(key), kind):
            raise errors.format(path, f"the manifest has no {key!r} section")
    return manifest


def config_hash(config: Mapping) -> str:
    """SHA-256 of the configuration's canonical JSON (sorted keys, strict numbers)."""
    return json_sha256(to_jsonable(config))  # to_jsonable leaves no NaN or inf


def create_temporary(dir: str | os.PathLike, prefix: str = "",
                     suffix: str = ".tmp") -> tuple[int, str]:
    """A new, uniquely named file ``<dir>/<prefix><random><suffix>``, opened for writing.

    Like :func:`tempfile.mkstemp` (same arguments and return value: the file descriptor
    and the path), except for the mode: the file is created with ``0666``, which the
    kernel reduces by the process's umask, as for any file ``open()`` creates. mkstemp's
    ``0600`` would make every result in a shared study folder private to its writer.
    """
    for _ in range(100):
        name = os.path.join(dir, f"{prefix}{secrets.token_hex(6)}{suffix}")
        try:
            return os.open(name, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666), name
        except FileExistsError:
            continue
    raise FileExistsError(f"no free temporary name {prefix}*{suffix} in {dir}")


def write_json_atomic(path: str | os.PathLike, payload: Any) -> Path:
    """Write ``payload`` as strict JSON to ``path`` atomically (temporary file, fsync,
    rename, fsync of the folder), with the mode of an ordinary new file (``0666 &
    ~umask``). Creates the folder. Returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(to_jsonable(payload), indent=2, allow_nan=False)
    fd, tmp = create_temporary(path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.write("\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:
        dir_fd = os.open(path.parent, os.O_RDONLY)
    except OSError:  # e.g. a platform without directory file descriptors
        return path
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def read_json(path: str | os.PathLike) -> Any:
    """Parse a JSON file strictly (``NaN``/``Infinity`` literals are refused).

    Raises
    ------
    DataError
        Naming the file, for an unreadable, empty, truncated or non-strict file.
    """
    path = Path(path)

    def _reject(token: str):
        raise ValueError(f"non-standard JSON number {token}")

    try:
        return json.loads(path.read_text(), parse_constant=_reject)
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise DataError(f"{path}: not a valid JSON result file ({exc})") from exc
    except RecursionError:
        raise DataError(f"{path}: not a valid JSON result file (nested too deeply to "
                        f"read)") from None


def write_result(path: str | os.PathLike, payload: Mapping, config: Mapping) -> Path:
    """Write a result with its configuration, configuration hash and versions.

    Parameters
    ----------
    path : target file
    payload : the result (JSON-able after :func:`to_jsonable`); the keys ``config``,
        ``config_hash`` and ``versions`` are reserved
    config : everything that determines the result (settings, seed, plant parameters)

    Returns
    -------
    Path
    """
    reserved = {"config", "config_hash", "versions"} & set(payload)
    if reserved:
        raise DataError(f"result payload may not use the reserved keys {sorted(reserved)}")
    record = {"config": to_jsonable(config), "config_hash": config_hash(config),
              "versions": versions(), **payload}
    return write_json_atomic(path, record)


def move_aside(path: str | os.PathLike) -> Path:
    """Rename ``path`` to the first free ``<stem>.bad-<k><suffix>`` and return the new path."""
    path = Path(path)
    k = 1
    while True:
        target = path.with_name(f"{path.stem}.bad-{k}{path.suffix}")
        if not target.exists():
            os.replace(path, target)
            return target
        k += 1


def load_result(path: str | os.PathLike, config: Mapping,
                validate: Callable[[dict], None] | None = None,
                log: Callable[[str], None] = print, move_bad: bool = True) -> dict | None:
    """The stored result at ``path`` if it is complete and made by ``config``, else None.

    A missing file gives None silently. A file that does not parse, lacks its
    configuration hash, was made by another configuration, or that ``validate`` rejects
    (by raising any exception) is moved aside with :func:`move_aside`, ``log`` is told
    where it went and why, and None is returned so that the caller redoes the run.

    Parameters
    ----------
    path : the result file
    config : the configuration the caller would run now
    validate : optional check of the record (raise to reject it)
    log : where to report a rejected file (default ``print``)
    move_bad : False for a reader that must change nothing: a rejected file is left in
        place (and ``log`` says so)
    """
    path = Path(path)
    if not path.exists():
        return None
    want = config_hash(config)
    try:
        record = read_json(path)
        if not isinstance(record, dict) or "config_hash" not in record:
            raise DataError("no configuration hash")
        if record["config_hash"] != want:
            raise DataError(f"made by another configuration (hash {record['config_hash'][:12]}"
                            f" != {want[:12]})")
        if config_hash(record.get("config", {})) != want:
            raise DataError("its stored configuration does not match its hash")
        if validate is not None:
            validate(record)
    except Exception as exc:  # any reason not to trust the file: redo the run
        if not move_bad:
            log(f"{path}: not used ({exc}); left in place")
            return None
        moved = move_aside(path)
        log(f"{path}: not reused ({exc}); moved aside to {moved.name}")
        return None
    return record
