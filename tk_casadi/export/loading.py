"""Reading an export folder: the manifest and every file's checksum before anything is
deserialised, then each Function's name and signature.

Part of :mod:`tk_casadi.export` (its docstring describes the format).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

from tk_casadi.errors import (
    DataError,
    ExportChecksumError,
    ExportFormatError,
    ExportMissingError,
    ExportVersionError,
)
from tk_casadi.export.bundle import FORMAT, FORMAT_VERSION, MANIFEST, PlantInfo
from tk_casadi.export.functions import _shapes
from tk_casadi.results import (
    ManifestErrors,
    file_sha256,
    read_manifest,
)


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
