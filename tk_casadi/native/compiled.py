"""Compiling and loading the hand-written C routines, with a verified cache.

The rollout's hot loops (:mod:`tk_casadi.native.fused_moments`,
:mod:`tk_casadi.native.pairsum`) are C functions with CasADi's external-function
interface. This module compiles them with the system C compiler, caches the shared
libraries, and loads them with :func:`casadi.external`. Every way this can fail ends in
the same place: a :class:`~tk_casadi.errors.CompiledCodeWarning` saying why, and
``None``, on which callers build the pure-MX graph instead (same numbers, slower). Failures covered:

* no C compiler, or a compile or link error;
* an unwritable or unusable cache folder (e.g. ``TK_CASADI_CACHE=/proc/tk``);
* a cached library that is truncated or altered: each library is stored with its SHA-256
  in a side file and verified before it is loaded (loading a truncated library would kill
  the process with SIGBUS), and rebuilt if it does not match;
* a library that CasADi cannot load.

Libraries are built in a temporary folder inside the cache and renamed into place, so
concurrent processes never see half a file. The cache key is a hash of the source, the
flags (with the build target), the CPU and the compiler. Set ``TK_CASADI_PURE_MX=1`` to
disable compiled code.

The build target is gcc's ``-march``, ``native`` unless ``TK_CASADI_MARCH`` names another
(``x86-64-v2``, ``x86-64-v3``, ``armv8-a``, ...): the routines are compiled with
``-ffast-math``, so the vector width and FMA of the target decide their rounding, and a
generic target gives the same numbers on every CPU that runs it. A value that is not a
target name, or one the compiler rejects, warns (:class:`~tk_casadi.errors.CompiledCodeWarning`)
and builds for ``native``. :func:`build_description` says which build a process uses; result
files record it (:func:`tk_casadi.results.versions`).
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import platform
import re
import shutil
import subprocess
import tempfile
import warnings
from collections.abc import Sequence
from functools import cache
from pathlib import Path

import casadi as ca

from tk_casadi.errors import CompiledCodeWarning

__all__ = ["MARCH_VARIABLE", "build_description", "build_target", "cache_dir",
           "compile_flags", "compile_library", "cpu_model", "disabled", "load_external"]

#: The environment variable that sets the build target (gcc's ``-march``; default native).
MARCH_VARIABLE = "TK_CASADI_MARCH"
_TARGET_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}")
_X86 = ("x86_64", "amd64", "i386", "i686")

_warned: set[str] = set()


def compile_flags(target: str, safe: bool = False) -> tuple[str, ...]:
    """The compile flags for gcc target ``target`` (``-march=target``).

    ``-ffast-math`` lets gcc call glibc's vectorised ``exp``; it is used for compiling only.
    Linking a shared library with it pulls in ``crtfastmath.o`` (gcc < 13), which switches
    on flush-to-zero for the *whole process* when the library loads, so the link step never
    sees it (tested: subnormals survive loading the library). ``safe``: the fallback when
    libmvec is missing, scalar ``exp`` and no ``-ffast-math``. ``-mprefer-vector-width=512``
    (used where the target has AVX-512) exists on x86 only.
    """
    wide = ("-mprefer-vector-width=512",) if platform.machine().lower() in _X86 else ()
    if safe:
        return ("-O3", f"-march={target}", "-fopenmp-simd", "-fPIC")
    return ("-O3", f"-march={target}", *wide, "-ffast-math", "-fopenmp-simd", "-fPIC")


def _file_sha256(path: Path) -> str:
    # tk_casadi.results.file_sha256's computation; results sits above this module
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _warn(message: str) -> None:
    """Warn once per message (a failing compiler would otherwise warn for every model)."""
    if message not in _warned:
        _warned.add(message)
        warnings.warn(message + "; using the pure-MX graph instead (same numbers, slower)",
                      CompiledCodeWarning, stacklevel=4)


def disabled() -> bool:
    """True when ``TK_CASADI_PURE_MX`` is set (to anything but ``0``)."""
    return os.environ.get("TK_CASADI_PURE_MX", "") not in ("", "0")


def _warn_target(message: str) -> None:
    if message not in _warned:
        _warned.add(message)
        warnings.warn(message + "; building for native instead", CompiledCodeWarning,
                      stacklevel=4)


@cache
def _accepted(cc: str, target: str) -> str | None:
    """None if ``cc`` compiles for ``-march=target``, else the compiler's complaint."""
    try:
        proc = subprocess.run([cc, f"-march={target}", "-x", "c", "-c", "-o", os.devnull,
                               "-"], input="int tk_casadi_probe;\n", capture_output=True,
                              text=True, timeout=60)
    except (OSError, subprocess.SubprocessError) as exc:
        return str(exc)
    if proc.returncode == 0:
        return None
    lines = [ln for ln in proc.stderr.splitlines() if "error" in ln] or proc.stderr.splitlines()
    return (lines[0].strip() if lines else f"exit status {proc.returncode}")[:300]


def build_target() -> str:
    """The target the routines are compiled for: ``$TK_CASADI_MARCH`` if the compiler
    accepts it as ``-march``, else ``native`` (after a warning saying why)."""
    value = os.environ.get(MARCH_VARIABLE, "").strip()
    if value in ("", "native"):
        return "native"
    if not _TARGET_NAME.fullmatch(value):
        _warn_target(f"{MARCH_VARIABLE}={value!r} is not a CPU target name (letters, digits "
                     f"and '.', '_', '+', '-', as gcc's -march takes)")
        return "native"
    cc = _compiler()
    if cc is None:
        return value  # nothing is compiled: compile_library warns about the compiler
    complaint = _accepted(cc, value)
    if complaint is not None:
        _warn_target(f"{MARCH_VARIABLE}={value}: {cc} rejects -march={value} ({complaint})")
        return "native"
    return value


def build_description() -> str:
    """Which build of the compiled routines this process uses: ``"pure MX"`` when
    ``TK_CASADI_PURE_MX`` is set, else ``"-march=<target>"`` (:func:`build_target`) and
    the compiler; ``"pure MX (no C compiler)"`` without one."""
    if disabled():
        return "pure MX"
    cc = _compiler()
    if cc is None:
        return "pure MX (no C compiler)"
    return f"-march={build_target()} ({Path(cc).name})"


def cache_dir() -> Path:
    """Where compiled libraries are kept.

    ``$TK_CASADI_CACHE/kernels``, by default ``~/.cache/tk_casadi/kernels``.
    """
    root = os.environ.get("TK_CASADI_CACHE") or os.path.join(Path.home(), ".cache", "tk_casadi")
    return Path(root) / "kernels"


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``; else ``platform.processor()``), or ``""``."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def _cpu_tag() -> str:
    tag = platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith(("model name", "flags")):
                    tag += line
                if line.startswith("flags"):
                    break
    except OSError:
        pass
    return tag


def _compiler() -> str | None:
    for cc in (os.environ.get("CC"), "gcc", "cc"):
        if cc and shutil.which(cc):
            return cc
    return None


@cache
def _load_mvec() -> None:
    # ``exp`` vectorised by gcc calls glibc's libmvec; make its symbols global first.
    try:
        ctypes.CDLL("libmvec.so.1", mode=ctypes.RTLD_GLOBAL)
    except OSError:
        pass


def _verified(lib: Path) -> bool:
    """The cached library exists and matches the checksum stored beside it."""
    side = lib.with_suffix(".sha256.json")
    try:
        info = json.loads(side.read_text())
        return (lib.stat().st_size == info["size"]) and _file_sha256(lib) == info["sha256"]
    except (OSError, ValueError, KeyError, TypeError):
        return False


def _build(cc: str, name: str, source: str, lib: Path, target: str) -> str | None:
    """Compile into a temporary folder beside ``lib`` and rename into place; an error text
    on failure, None on success."""
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        c_file = Path(tmp) / f"{name}.c"
        o_file = Path(tmp) / f"{name}.o"
        c_file.write_text(source)
        tmp_lib = Path(tmp) / lib.name
        link = [cc, "-shared", str(o_file), "-o", str(tmp_lib)]
        err = ""
        for flags, libs in ((compile_flags(target), ["-lmvec", "-lm"]),
                            (compile_flags(target, safe=True), ["-lm"])):
            proc = subprocess.run([cc, *flags, "-c", str(c_file), "-o", str(o_file)],
                                  capture_output=True, text=True)
            if proc.returncode == 0:
                proc = subprocess.run(link + libs, capture_output=True, text=True)
            if proc.returncode == 0:
                break
            err = proc.stderr  # e.g. no libmvec: retry with scalar exp
        else:
            return f"the C compiler failed: {err.strip()[:500]}"
        side_tmp = Path(tmp) / "side.json"
        side_tmp.write_text(json.dumps({"sha256": _file_sha256(tmp_lib),
                                        "size": tmp_lib.stat().st_size}))
        os.replace(tmp_lib, lib)  # atomic: concurrent builders never see half a file
        os.replace(side_tmp, lib.with_suffix(".sha256.json"))
    return None


def compile_library(name: str, source: str) -> str | None:
    """Compile C ``source`` into a cached, verified shared library; its path, or None.

    Compiled with :func:`compile_flags` for :func:`build_target` (falling back to the safe
    flags if libmvec is missing) and linked without ``-ffast-math``. A cached library is
    used only if it matches its stored SHA-256; otherwise it is rebuilt. Every failure warns with
    :class:`~tk_casadi.errors.CompiledCodeWarning` and returns None.
    """
    cc = _compiler()
    if cc is None:
        _warn(f"no C compiler found (gcc, cc or $CC) to build {name}")
        return None
    target = build_target()
    recipe = (" ".join(compile_flags(target)) + "|" + " ".join(compile_flags(target, True))
              + "|separate-link")
    key = hashlib.sha256((source + recipe + _cpu_tag() + cc).encode()).hexdigest()[:16]
    out_dir = cache_dir()
    lib = out_dir / f"{name}_{key}.so"
    if _verified(lib):
        return str(lib)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        err = _build(cc, name, source, lib, target)
    except OSError as exc:
        _warn(f"cannot build {name} in the cache folder {out_dir} ({exc}); set "
              f"TK_CASADI_CACHE to a writable folder")
        return None
    if err is not None:
        _warn(f"could not compile {name}: {err}")
        return None
    if not _verified(lib):  # e.g. a concurrent builder replaced it mid-check: rebuild once
        _warn(f"the freshly built library {lib} failed its checksum")
        return None
    return str(lib)


def load_external(name: str, source: str,
                  config_args: Sequence[str] | None = None) -> ca.Function | None:
    """:func:`casadi.external` ``name`` from C ``source`` compiled by :func:`compile_library`.

    With ``config_args`` the library is loaded from a private copy, so that its static
    state (set by its ``<name>_config`` function, which CasADi calls with these strings
    when it creates the Function) belongs to this Function alone; the copy is deleted once
    loaded. None (after a warning) when compiled code is unavailable, and without a warning
    when ``TK_CASADI_PURE_MX`` is set; callers then build the pure-MX graph.
    """
    if disabled():
        return None
    _load_mvec()
    lib = compile_library(name, source)
    if lib is None:
        return None
    try:
        if config_args is None:
            return ca.external(name, lib)
        fd, private = tempfile.mkstemp(prefix=f"{name}_", suffix=".so", dir=Path(lib).parent)
        os.close(fd)
        try:
            shutil.copyfile(lib, private)
            return ca.external(name, private,
                               {"config_args": [str(a) for a in config_args]})
        finally:
            os.remove(private)  # the loaded library stays mapped
    except (OSError, RuntimeError) as exc:
        _warn(f"could not load the compiled library {lib} ({exc})")
        return None
