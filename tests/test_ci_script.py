"""``.ci/run`` runs the README's test command, one command per line (issue 8, item 11).

Under ``set -e`` a failure inside ``a && b`` does not stop the script, so a failing install
or test run could be followed by a passing linter that decides the exit status.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _commands() -> list[str]:
    lines = (ROOT / ".ci" / "run").read_text().splitlines()
    return [ln.strip() for ln in lines if ln.strip() and not ln.strip().startswith("#")]


def test_ci_script_stops_on_the_first_failure_and_chains_nothing():
    cmds = _commands()
    assert "set -euo pipefail" in cmds
    for c in cmds:
        assert "&&" not in c and "||" not in c and ";" not in c, c


def test_ci_script_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    pattern = (r'pip install -e "\.\[(?P<extras>[^\]]+)\]" && '
               r'(?P<test>python -m pytest[^\n`]*)')
    match = re.search(pattern, readme)
    assert match, "the README's test command is missing"
    cmds = _commands()
    assert f'pip install -e ".[{match["extras"]}]"' in cmds
    assert match["test"].strip() in cmds


def test_a_failing_command_fails_the_script(tmp_path):
    """The mechanism the script relies on: with ``set -e`` on its own line, a failing
    command ends a bash script with its status before the next line runs."""
    script = tmp_path / "run"
    script.write_text("set -euo pipefail\nfalse\necho reached\n")
    proc = subprocess.run(["bash", str(script)], capture_output=True, text=True)
    assert proc.returncode != 0 and "reached" not in proc.stdout


NUMERICAL = ["test_moments.py", "test_fused_moments.py", "test_pairsum.py", "test_rollout.py",
             "test_search.py", "test_sparse.py", "test_tiny_covariances.py", "test_gp.py"]


def test_ci_script_is_valid_bash():
    proc = subprocess.run(["bash", "-n", str(ROOT / ".ci" / "run")], capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stderr


def _generic_pass(tmp_path, machine: str) -> str:
    """Run the script's generic-build lines (from ``numerical=`` to the end of the pass)
    with ``uname`` and ``python`` replaced by stubs that report what they were asked."""
    lines = (ROOT / ".ci" / "run").read_text().splitlines()
    start = next(i for i, ln in enumerate(lines) if ln.startswith("numerical=("))
    end = next(i for i, ln in enumerate(lines) if ln.startswith("ruff check"))
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir(parents=True)
    (bin_dir / "uname").write_text(f"#!/bin/sh\necho {machine}\n")
    (bin_dir / "python").write_text('#!/bin/sh\necho "MARCH=$TK_CASADI_MARCH ARGS=$*"\n')
    for stub in bin_dir.iterdir():
        stub.chmod(0o755)
    script = tmp_path / "fragment"
    script.write_text("set -euo pipefail\n" + "\n".join(lines[start:end]) + "\n")
    proc = subprocess.run(["bash", str(script)], capture_output=True, text=True,
                          env={"PATH": f"{bin_dir}:/usr/bin:/bin"})
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_ci_script_runs_the_numerical_files_with_a_generic_build(tmp_path):
    """x86-64: -march=x86-64-v2; 64-bit ARM: armv8-a; with a CompiledCodeWarning (a target
    the compiler rejects, which would quietly build native) as an error."""
    for machine, target in (("x86_64", "x86-64-v2"), ("aarch64", "armv8-a"),
                            ("arm64", "armv8-a")):
        out = _generic_pass(tmp_path / machine, machine)
        assert out.startswith(f"MARCH={target} ARGS=-m pytest -q "), out
        assert "-W error::tk_casadi.errors.CompiledCodeWarning" in out
        for name in NUMERICAL:
            assert f"tests/tk_casadi/{name}" in out, name


def test_ci_script_skips_the_generic_pass_where_it_knows_no_target(tmp_path):
    out = _generic_pass(tmp_path, "riscv64")
    assert "skipped" in out and "MARCH=" not in out
