"""The compiled-code cache: every failure warns and falls back to pure MX, never crashes.

Each case runs in a fresh process (the loaders are cached per process, and a library
that loaded once stays mapped), with its own ``TK_CASADI_CACHE``.
"""

from __future__ import annotations

import os
import platform
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

_SCRIPT = """
import warnings, numpy as np
from tests.tk_casadi.rollout_cases import cartpole_data, cartpole_spec, rbf_policy, rbf_theta
from tk_casadi.rollout import build_return_function
data = cartpole_data(); policy = rbf_policy(4); theta = rbf_theta(policy, 1)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    J = float(build_return_function(data, policy, cartpole_spec(5))(theta, np.zeros(4),
                                                                    0.01 * np.eye(4))[0])
    R_mx = build_return_function(data, policy, cartpole_spec(5), use_kernel=False)
    J_mx = float(R_mx(theta, np.zeros(4), 0.01 * np.eye(4))[0])
print("WARN", [str(w.message) for w in caught if "CompiledCode" in type(w.message).__name__])
from tests.reference.rounding import MULTIPLE, floor_of
floor = floor_of(lambda *a: float(R_mx(*a)[0]), theta, np.zeros(4), 0.01 * np.eye(4))[0]
print("SAME", abs(J - J_mx) <= MULTIPLE * floor)
from tk_casadi.results import versions
print("BUILD", versions()["compiled"])
"""


def _run(env_extra: dict) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL="disable", PYTHONPATH=str(ROOT), **env_extra)
    return subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True,
                          env=env, timeout=300, cwd=ROOT)


def _libraries(cache: Path) -> list[Path]:
    return sorted((cache / "kernels").glob("*.so"))


def test_an_unwritable_cache_falls_back_to_pure_mx_with_a_warning():
    proc = _run({"TK_CASADI_CACHE": "/proc/tk"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "cannot build" in proc.stdout and "TK_CASADI_CACHE" in proc.stdout
    assert "SAME True" in proc.stdout


def test_no_compiler_warns_instead_of_silently_falling_back(tmp_path):
    proc = _run({"TK_CASADI_CACHE": str(tmp_path), "CC": "", "PATH": str(tmp_path)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "no C compiler found" in proc.stdout and "SAME True" in proc.stdout


def test_a_truncated_cached_library_is_rebuilt_not_loaded(tmp_path):
    """Loading a truncated shared library kills the process with SIGBUS: the checksum
    stored beside each library is checked first, and a bad file is rebuilt."""
    first = _run({"TK_CASADI_CACHE": str(tmp_path)})
    assert first.returncode == 0 and "SAME True" in first.stdout, first.stderr[-2000:]
    libs = _libraries(tmp_path)
    assert libs, "nothing was compiled"
    for lib in libs:
        data = lib.read_bytes()
        lib.write_bytes(data[: len(data) // 3])
    again = _run({"TK_CASADI_CACHE": str(tmp_path)})
    assert again.returncode == 0, again.stderr[-2000:]  # no SIGBUS (returncode -7)
    assert "WARN []" in again.stdout and "SAME True" in again.stdout
    assert all(lib.stat().st_size > 0 for lib in _libraries(tmp_path))


def test_cache_holds_only_finished_libraries_and_their_checksums(tmp_path):
    proc = _run({"TK_CASADI_CACHE": str(tmp_path)})
    assert proc.returncode == 0, proc.stderr[-2000:]
    files = sorted(p.name for p in (tmp_path / "kernels").iterdir())
    assert files and all(f.endswith((".so", ".sha256.json")) for f in files), files
    assert len([f for f in files if f.endswith(".so")]) == len(
        [f for f in files if f.endswith(".sha256.json")])


@pytest.mark.parametrize("value", ["1", "yes"])
def test_pure_mx_switch_disables_compiled_code_without_a_warning(tmp_path, value):
    proc = _run({"TK_CASADI_CACHE": str(tmp_path), "TK_CASADI_PURE_MX": value})
    assert proc.returncode == 0 and "WARN []" in proc.stdout and "SAME True" in proc.stdout
    assert _libraries(tmp_path) == []


X86 = platform.machine().lower() in ("x86_64", "amd64")


@pytest.fixture(scope="module")
def native_cache(tmp_path_factory):
    """A cache holding the native build, made once for the target tests."""
    cache = tmp_path_factory.mktemp("native_cache")
    proc = _run({"TK_CASADI_CACHE": str(cache)})
    assert proc.returncode == 0 and "WARN []" in proc.stdout, proc.stderr[-2000:]
    assert "BUILD -march=native" in proc.stdout and _libraries(cache)
    return cache


@pytest.mark.skipif(not X86, reason="x86-64 build targets")
@pytest.mark.parametrize("target", ["x86-64-v2", "x86-64-v3"])
def test_a_generic_target_is_built_apart_and_recorded_in_results(native_cache, tmp_path,
                                                                  target):
    """TK_CASADI_MARCH sets gcc's -march: its libraries have their own cache key (beside
    the native ones), and result files say which build made them."""
    shutil.copytree(native_cache, tmp_path, dirs_exist_ok=True)
    native_libs = set(_libraries(tmp_path))
    generic = _run({"TK_CASADI_CACHE": str(tmp_path), "TK_CASADI_MARCH": target})
    assert generic.returncode == 0, generic.stderr[-2000:]
    assert "WARN []" in generic.stdout and "SAME True" in generic.stdout
    assert f"BUILD -march={target} " in generic.stdout
    generic_libs = set(_libraries(tmp_path)) - native_libs
    assert len(generic_libs) == len(native_libs) > 0


@pytest.mark.parametrize(("value", "why"), [("x86-64-v9", "rejects -march=x86-64-v9"),
                                            ("native -O0", "is not a CPU target name"),
                                            ("../x", "is not a CPU target name")])
def test_a_bad_target_warns_and_builds_for_native(native_cache, tmp_path, value, why):
    shutil.copytree(native_cache, tmp_path, dirs_exist_ok=True)
    native_libs = _libraries(tmp_path)
    proc = _run({"TK_CASADI_CACHE": str(tmp_path), "TK_CASADI_MARCH": value})
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert why in proc.stdout and "building for native instead" in proc.stdout
    assert "BUILD -march=native" in proc.stdout and "SAME True" in proc.stdout
    assert _libraries(tmp_path) == native_libs  # the native ones were reused


def test_result_files_record_the_pure_mx_build(tmp_path):
    proc = _run({"TK_CASADI_CACHE": str(tmp_path), "TK_CASADI_PURE_MX": "1",
                 "TK_CASADI_MARCH": "x86-64-v2"})
    assert proc.returncode == 0 and "BUILD pure MX" in proc.stdout, proc.stderr[-2000:]
