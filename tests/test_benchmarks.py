"""The benchmark scripts run end to end and print their tables.

Benchmarks are run as modules (``python -m benchmarks.bench_rollout``), with the
repository root on the import path. ``bench_rollout --quick`` runs from an empty working
directory, so that the "no files left behind" rule is exercised too; ``bench_gp`` has no
quick mode, so it runs at n = 100. Both check their own numbers against NumPy internally
and exit non-zero if they disagree.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _run(args: list[str], cwd: Path, timeout: float) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
               MKL_NUM_THREADS="1", MUJOCO_GL="disable",
               PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    return subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_bench_rollout_quick(tmp_path):
    proc = _run(["-m", "benchmarks.bench_rollout", "--quick"], tmp_path, 80)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert "| n | variant | build s | (a) fwd s | (a)/np | (b) fwd+grad s |" in out
    assert "| 100 | default (default) |" in out
    assert "build failed" not in out, out
    assert "## Target 3 (issue 9)" in out and "| 100 | pair kernel |" in out
    assert list(tmp_path.iterdir()) == [], "the benchmark left files in its working directory"


def test_bench_gp_small(tmp_path):
    proc = _run(["-m", "benchmarks.bench_gp", "--n", "100"], ROOT, 60)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "GP benchmark: n = 100" in proc.stdout
    assert "time [ms]" in proc.stdout and "ratio" in proc.stdout
    assert proc.stdout.count(") ok") == 8 and "FAILED" not in proc.stdout
    assert "fit_gp, hessian='exact'" in proc.stdout and "IPOPT per iteration" in proc.stdout


def test_bench_search_quick(tmp_path):
    proc = _run(["-m", "benchmarks.bench_search", "--quick", "--compare-gradient"], tmp_path,
                120)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert "with the old settings: rewards" in out
    for name in ("old", "no-watchdog", "scalar2-100", "scalar2-150"):
        assert f" {name} " in out
    assert out.count("value with gradient: CPU") == 4 and "same policy: " in out


def test_bench_constraints_quick(tmp_path):
    proc = _run(["-m", "benchmarks.bench_constraints", "--quick"], tmp_path, 300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert "rail at 0.5 m: rewards" in out and "per evaluation, CPU s" in out
    assert out.count("unconstrained return") == 2 and out.count("constrained return") == 4


def test_bench_sparse_quick(tmp_path):
    proc = _run(["-m", "benchmarks.bench_sparse", "--quick"], tmp_path, 120)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert "| model | n | M | fit s | err/std |" in out
    assert "| FITC 15 | 150 | 15 |" in out and "| full 150 | 150 |" in out
    assert "vs NumPy" in out and "FAILED" not in out
    assert list(tmp_path.iterdir()) == [], "the benchmark left files in its working directory"


def test_bench_ode_quick(tmp_path):
    proc = _run(["-m", "benchmarks.bench_ode", "--quick"], tmp_path, 120)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert "| rk4, 10 substeps (default) |" in out and "| cvodes, default tolerances |" in out
    assert "FAILED" not in out
    assert list(tmp_path.iterdir()) == [], "the benchmark left files in its working directory"


def test_bench_run_quick(tmp_path):
    """Whole runs at CI size: every part timed, counts and rewards printed, the helicopter
    run's stand-in source built, nothing left in the working directory."""
    proc = _run(["-m", "benchmarks.bench_run", "--quick", "--helicopter"], tmp_path, 300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert "pinned to core" in out or "not pinned" in out
    for label in ("cart-pole x2 pilco", "cart-pole x2 tk_simple_residual", "cart-pole x2 tk_all",
                  "quadcopter -> helicopter tk_simple"):
        assert f"### {label} seed 0" in out, label
        assert f"| {label} | 0 |" in out, label
    assert out.count("| ep | rows (real+proto) | reward |") == 4
    assert out.count("\nrewards: ") == 4 and out.count("IPOPT: ") == 4
    assert "search CPU / own evaluations" in out and "r+g cost s" in out
    assert "helicopter source: stand-in, m = 20 rows" in out and "FAILED" not in out
    assert list(tmp_path.iterdir()) == [], "the benchmark left files in its working directory"


def test_bench_run_settings_revert_exactly_their_levers():
    """--settings: 'before' reverts every lever of issue 22, 'scalar1', 'no-stall',
    'absolute-stall' and 'no-fallback' one each, 'init-val-1e3' sets the first-step
    scaling, 'default' changes nothing; nothing else of the options changes."""
    import dataclasses
    import importlib

    from tk_casadi.learner import LearnerOptions

    bench = importlib.import_module("benchmarks.bench_run")
    base = LearnerOptions()
    assert bench.apply_settings(base, "default") == base
    one = bench.apply_settings(base, "scalar1")
    assert one == dataclasses.replace(base, search=dataclasses.replace(
        base.search, lbfgs_initialization="scalar1"))
    assert bench.apply_settings(base, "no-stall").search == dataclasses.replace(
        base.search, stall_iterations=0)
    assert bench.apply_settings(base, "absolute-stall").search == dataclasses.replace(
        base.search, stall_relative=0.0) != base.search
    assert bench.apply_settings(base, "init-val-1e3").search == dataclasses.replace(
        base.search, lbfgs_init_val=1e3) != base.search
    assert bench.apply_settings(base, "no-fallback").search == dataclasses.replace(
        base.search, fallback_below=0.0) != base.search
    before = bench.apply_settings(base, "before")
    s = before.search
    assert (s.lbfgs_initialization, s.stall_iterations, s.stall_relative, s.lbfgs_init_val,
            s.fallback_below, before.max_full_points, before.n_inducing) == (
        "scalar1", 0, 0.0, 1.0, 0.0, 300, 300)
    assert dataclasses.replace(before, search=base.search, max_full_points=base.max_full_points,
                               n_inducing=base.n_inducing) == base


def test_bench_small_task_quick(tmp_path):
    """The small-task benchmark runs its seeds under each setting and prints one row each."""
    proc = _run(["-m", "benchmarks.bench_small_task", "--quick", "--settings", "default",
                 "no-fallback"], tmp_path, 300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert "| settings | seeds | failed |" in out
    assert "| default | 3 | " in out and "| no-fallback | 3 | " in out
    assert list(tmp_path.iterdir()) == [], "the benchmark left files in its working directory"
