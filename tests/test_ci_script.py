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
