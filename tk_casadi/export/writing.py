"""Writing an export folder: every file written, read back and checked before the manifest, the
folder built beside its target and moved into place.

Part of :mod:`tk_casadi.export` (its docstring describes the format).
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
from collections.abc import Iterable
from pathlib import Path

import casadi as ca
import numpy as np

from tk_casadi.errors import (
    ExportError,
    OptionError,
)
from tk_casadi.export.bundle import (
    FORMAT,
    FORMAT_VERSION,
    FORMATS,
    MANIFEST,
    ExportBundle,
    _policy_record,
)
from tk_casadi.export.c_code import _MAIN_C, _c_header_problem, _c_source_problem
from tk_casadi.export.functions import ExportedFunction, build_functions
from tk_casadi.export.loading import verify
from tk_casadi.results import (
    file_sha256,
    json_sha256,
    versions,
)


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


