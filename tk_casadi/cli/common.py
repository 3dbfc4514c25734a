"""What every ``tk-casadi`` command shares: typed ``--param`` values, output paths checked
before the work starts, a fallback when an output cannot be written after it, and the
one-line error report.

* :func:`parse_params` reads ``NAME=VALUE`` by the type the plant's parameter dataclass
  declares (``episode_steps=5`` is an int, ``pole_mass=1`` a float), and names the
  parameter in every error.
* :func:`check_writable` is called before the first episode: a run of minutes must not be
  lost because ``--out`` points into a missing or read-only folder.
* :func:`save_output` writes one output; if that fails after all (disk full, folder
  removed meanwhile) it writes the same content to a fallback file in the temporary folder
  and says where, so that nothing computed is lost.
* :data:`REPORTED_ERRORS` are the errors :func:`tk_casadi.cli.main` reports in one line
  with a non-zero exit: the library's own (:class:`~tk_casadi.errors.TkCasadiError`),
  floating-point and linear-algebra failures of a run, and operating-system errors on
  files. Everything else (a ``KeyError``, ``TypeError`` ...) is a bug and keeps its
  traceback.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import tempfile
import typing
from collections.abc import Callable, Iterable
from pathlib import Path

import numpy as np

from tk_casadi.errors import FileError, OptionError, TkCasadiError

__all__ = ["REPORTED_ERRORS", "OutputPathError", "check_plant_params", "check_writable",
           "parse_constraint", "parse_params", "save_output"]

#: errors reported as ``tk-casadi: error: ...`` (exit status 1) instead of a traceback
REPORTED_ERRORS: tuple[type[BaseException], ...] = (
    TkCasadiError, FloatingPointError, np.linalg.LinAlgError, OSError)


class OutputPathError(FileError):
    """An output file of a command cannot be written (checked before the run)."""


def _convert(name: str, kind, text: str):
    """``text`` as a value of the declared type ``kind`` (OptionError naming ``name``)."""
    origin = typing.get_origin(kind)
    try:
        if kind is bool:
            low = text.strip().lower()
            if low in ("1", "true", "yes", "on"):
                return True
            if low in ("0", "false", "no", "off"):
                return False
            raise ValueError("not a boolean")
        if kind is int:
            return int(text)  # "5" -> 5; "5.0" and "2.5" are refused
        if kind is float:
            return float(text)
        if kind is str:
            return text
        if origin in (tuple, list) or kind in (tuple, list):
            value = json.loads(text)
            if not isinstance(value, list):
                raise ValueError("expected a JSON list, e.g. [1, 2]")
            return tuple(value) if (origin or kind) is tuple else value
        return json.loads(text)
    except ValueError as exc:
        tname = getattr(kind, "__name__", str(kind))
        article = "an" if tname[:1] in "aeiou" else "a"
        raise OptionError(f"--param {name}: expected {article} {tname}, got {text!r}") from exc


def limit_blas_threads() -> int | None:
    """One BLAS thread in this process, unless the user sized the pools.

    The learner's linear algebra is many small factorisations (n <= ~1500) between
    single-threaded CasADi evaluations, so BLAS threads gain little and, with other jobs
    on the cores, cost a lot: on the 2-core development machine with two other
    single-threaded jobs running (load 2), a 4-output ``fit_gp`` at n = 300, D = 6 took
    11-16 s wall with OpenBLAS's default threads and 0.58-0.67 s with one (three
    repeats each). Uses ``threadpoolctl`` (works after NumPy is imported) and leaves the pools
    alone when any of ``OMP_NUM_THREADS``, ``OPENBLAS_NUM_THREADS`` or
    ``MKL_NUM_THREADS`` is set. Returns the limit applied (None: none).
    """
    from threadpoolctl import threadpool_limits

    from tk_casadi.study.worker import THREAD_VARS  # the one list of these variables

    if any(os.environ.get(v) for v in THREAD_VARS):
        return None
    threadpool_limits(limits=1, user_api="blas")
    for var in THREAD_VARS:   # worker processes started from here inherit it
        os.environ[var] = "1"
    return 1


def parse_params(items: Iterable[str] | None, plant: str) -> dict:
    """``["pole_mass=1.0", "episode_steps=5"]`` -> ``{"pole_mass": 1.0, "episode_steps": 5}``.

    Each value is parsed by the type the plant's parameter dataclass declares for it.

    Parameters
    ----------
    items : the ``--param`` strings (None: no overrides)
    plant : registered plant name, whose parameter dataclass gives names and types

    Raises
    ------
    OptionError
        For an item without ``=``, an unknown parameter name (the known ones listed), or
        a value that is not of the declared type; the message names the parameter.
    UnknownPlantError
        For an unknown plant.
    """
    import models

    params_type = type(models.default_params(plant))
    hints = typing.get_type_hints(params_type)
    fields = {f.name: hints.get(f.name, float) for f in dataclasses.fields(params_type)}
    overrides: dict = {}
    for item in items or []:
        key, sep, val = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise OptionError(f"--param needs NAME=VALUE, got {item!r}")
        if key not in fields:
            raise OptionError(f"--param {key}: unknown parameter of {plant}; it has "
                              f"{', '.join(sorted(fields))}")
        overrides[key] = _convert(key, fields[key], val)
    return overrides


def check_plant_params(plant: str, params: dict):
    """The parameter dataclass of ``plant`` built from ``params`` (a dict read from a
    file, e.g. a source artefact's), checked as ``models.load`` would check it.

    Raises
    ------
    OptionError
        Naming an unknown parameter (the known ones listed) or an invalid value.
    UnknownPlantError
        For an unknown plant.
    """
    import models

    params_type = type(models.default_params(plant))
    names = {f.name for f in dataclasses.fields(params_type)}
    unknown = sorted(set(params) - names)
    if unknown:
        raise OptionError(f"unknown parameter(s) {unknown} of {plant}; it has "
                          f"{', '.join(sorted(names))}")
    return params_type(**params)


def parse_risk_schedule(text: str, final: float) -> tuple[float, ...]:
    """``--risk-schedule`` text (comma-separated risks of the first controlled episodes)
    as ``LearnerOptions.constraint_risk_schedule``: those risks, then ``final``; empty
    text gives ``()``. OptionError for anything but numbers."""
    from tk_casadi.errors import OptionError

    try:
        risks = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise OptionError(f"--risk-schedule expects comma-separated numbers, got "
                          f"{text!r}") from None
    return (*risks, final) if risks else ()


def parse_constraint(text: str, state_names: tuple[str, ...], risk: float = 0.05,
                     kappa: str = "gaussian"):
    """``--constraint`` text to a :class:`~tk_casadi.constraints.StateBound`.

    The form is ``STATE:LOWER:UPPER[:RISK]``: ``STATE`` a state name (``x``, ``z``) or
    ``x<k>`` for entry ``k``; an empty ``LOWER`` or ``UPPER`` leaves that side open
    (``z:-0.02:``); ``RISK`` overrides ``risk`` for this bound.

    Raises
    ------
    OptionError
        Naming the flag and what is wrong (an unknown state, a number that is not one, a
        bound the :class:`~tk_casadi.constraints.StateBound` checks refuse).
    """
    from tk_casadi.constraints import StateBound

    parts = text.split(":")
    if len(parts) not in (3, 4):
        raise OptionError(f"--constraint needs STATE:LOWER:UPPER[:RISK], got {text!r}")
    name = parts[0].strip()
    if name in state_names:
        index = state_names.index(name)
    elif name[:1] == "x" and name[1:].isdigit() and int(name[1:]) < len(state_names):
        index = int(name[1:])
    else:
        raise OptionError(f"--constraint {text!r}: unknown state {name!r}; the plant's states "
                          f"are {', '.join(state_names)} (or x0 .. x{len(state_names) - 1})")

    def number(field: str, value: str, empty: float) -> float:
        if value.strip() == "":
            return empty
        try:
            return float(value)
        except ValueError:
            raise OptionError(f"--constraint {text!r}: {field} must be a number, got "
                              f"{value!r}") from None

    lower = number("LOWER", parts[1], -np.inf)
    upper = number("UPPER", parts[2], np.inf)
    if len(parts) == 4:
        risk = number("RISK", parts[3], risk)
    try:
        return StateBound(index, lower, upper, risk=risk, kappa=kappa)
    except OptionError as exc:
        raise OptionError(f"--constraint {text!r}: {exc}") from None


def check_writable(*paths: str | os.PathLike | None) -> None:
    """Raise :class:`OutputPathError` unless every given output path can be written.

    The parent folder is created if missing (as the writers would) and a probe file is
    created and removed in it; an existing directory at the path itself is refused. None
    entries (an output not asked for) are skipped.
    """
    for p in paths:
        if p is None:
            continue
        path = Path(p)
        if path.is_dir():
            raise OutputPathError(path, "is a folder; give a file name")
        parent = path.parent
        try:
            parent.mkdir(parents=True, exist_ok=True)
            fd, probe = tempfile.mkstemp(dir=parent, prefix=f".{path.name}.", suffix=".probe")
            os.close(fd)
            os.unlink(probe)
        except OSError as exc:
            raise OutputPathError(path, f"cannot be written ({exc.strerror or exc}); "
                                        f"nothing was run") from exc


def save_output(write: Callable[[Path], object], path: str | os.PathLike,
                what: str = "output") -> Path:
    """``write(path)``; on an ``OSError`` write to a fallback file instead and say where.

    The fallback is ``<temporary folder>/tk-casadi-<pid>-<name>``; the message goes to
    stderr and names both paths. Returns the path written. If the fallback fails too the
    second ``OSError`` propagates (and is reported by the CLI in one line).
    """
    path = Path(path)
    try:
        write(path)
        return path
    except OSError as exc:
        fallback = Path(tempfile.gettempdir()) / f"tk-casadi-{os.getpid()}-{path.name}"
        write(fallback)
        print(f"tk-casadi: could not write the {what} to {path} ({exc.strerror or exc}); "
              f"wrote it to {fallback} instead", file=sys.stderr)
        return fallback
