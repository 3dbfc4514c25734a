"""The study report's columns against values computed by hand (issue 21 item 15: the P,
T and NC columns were never checked; issue 23: L and the success mark).

No learning: the runs are hand-made curves with hand-set success flags, on the reward
scale of a 40-step cart-pole episode (at most 40; success level ``10 exp(-0.08)``, the
least reward of an episode whose last 10 states hold the tip within 0.1 m).
"""

from __future__ import annotations

import csv
import math
import os

import numpy as np
import pytest

from tests.tk_casadi.test_study import small_config
from tk_casadi.learner import LearnerOptions
from tk_casadi.study.report import best_cells, read_table_csv, summarise, write_outputs
from tk_casadi.study.runner import StudyResult
from tk_casadi.transfer.metrics import rpt
from tk_casadi.transfer.runner import TransferRun

LEVEL = 10 * math.exp(-0.08)          # 9.2312
SCALE = {"max_reward": 40.0, "success_reward": LEVEL}
F, T_ = False, True
ALGOS = ("pilco", "tk_simple", "qtl", "tk_laza")

#: (algorithm, seed): (rewards, success flags or None for a record from older code)
CURVES = {
    # converged at 3, learned from 3
    ("pilco", 0): ([0, 5, 30, 31, 30, 32], [F, F, T_, T_, T_, T_]),
    # settled at 0.1 of 40: at or below the floor (5 % of 40 = 2), NC; never learned
    ("pilco", 1): ([0, 0.1, 0.1, 0.1, 0.1, 0.1], [F] * 6),
    # settled at P = 27.1 / 3 = 9.03, below the success level: T = 3, marked
    ("pilco", 2): ([0, 2, 9.0, 8.9, 9.2, 9.0], [F] * 6),
    ("tk_simple", 0): ([3, 25, 26, 26, 26, 26], [F, T_, T_, T_, T_, T_]),
    # a lost episode (the 4th) after learning: L = 5, and T = 3 settled with a failure
    # among its last three episodes although P (25.7) is far above the success level: †
    ("tk_simple", 1): ([3, 15, 25, 26, 25, 26], [F, F, T_, F, T_, T_]),
    ("tk_simple", 2): ([3, 20, 26, 27, 27, 27], [F, T_, T_, T_, T_, T_]),
    ("tk_laza", 0): ([3, 26, 26, 26, 26, 26], [F, T_, T_, T_, T_, T_]),
    ("tk_laza", 1): ([3, 20, 25, 26, 26, 25], [F, F, T_, T_, T_, T_]),
    ("tk_laza", 2): ([3, 27, 27, 27, 28, 27], [F, T_, T_, T_, T_, T_]),
    # still climbing: NC (40 is 6.3 above P = 33.67, more than its 10 %); L = 6
    ("qtl", 0): ([0, 10, 20, 30, 31, 40], [F, F, F, T_, F, T_]),
    # seed 1 of QTL is missing; seed 2 was written before runs recorded success
    ("qtl", 2): ([0, 1, 28, 29, 30, 29], None),
}


def _run(algorithm, seed, rewards, flags) -> TransferRun:
    old = flags is None
    return TransferRun(
        algorithm=algorithm, seed=seed, rewards=[float(r) for r in rewards],
        rpt=rpt(rewards, min_performance=0.0) if old else rpt(rewards, **SCALE),
        episodes=[{} for _ in rewards], config={"success_criterion": "the tip held"},
        wall_seconds=60.0, scale=None if old else dict(SCALE), success=flags)


@pytest.fixture
def result(tmp_path):
    res = StudyResult(config=small_config(seeds=(0, 1, 2), algorithms=ALGOS), out=tmp_path)
    res.runs = {("x2", a, s): _run(a, s, *c) for (a, s), c in CURVES.items()}
    return res


def test_summary_cells_are_the_hand_computed_values(result):
    stats = summarise(result)
    p = stats[("x2", "pilco")]
    Ps = [31.0, 0.1, 27.1 / 3]
    assert (p["P"].mean, p["P"].std) == (pytest.approx(np.mean(Ps)), pytest.approx(np.std(Ps)))
    assert (p["T"].mean, p["T"].std, p["T"].n, p["T"].nc, p["T"].marked) == (3.0, 0.0, 2, 1, 1)
    assert (p["L"].learned, p["L"].known, p["L"].unknown, p["L"].median) == (1, 3, 0, 3.0)
    assert p["L"].interval == pytest.approx((0.061492, 0.792340), abs=1e-6)
    t = stats[("x2", "tk_simple")]
    assert t["P"].mean == pytest.approx(np.mean([26.0, 77 / 3, 27.0]))
    assert (t["T"].mean, t["T"].nc, t["T"].marked) == (pytest.approx(8 / 3), 0, 1)
    assert t["T"].std == pytest.approx(np.std([2, 3, 3]))
    assert (t["L"].learned, t["L"].known, t["L"].median) == (3, 3, 2.0)
    assert t["L"].interval == pytest.approx((0.438503, 1.0), abs=1e-6)
    q = stats[("x2", "qtl")]
    assert q["seeds"] == 2 and q["R"].mean == pytest.approx(np.mean([131.0, 117.0]))
    assert (q["T"].mean, q["T"].n, q["T"].nc) == (3.0, 1, 1)   # the old record's T = 3
    assert (q["L"].learned, q["L"].known, q["L"].unknown, q["L"].median) == (1, 1, 1, 6.0)
    z = stats[("x2", "tk_laza")]
    assert (z["T"].mean, z["T"].nc, z["T"].marked) == (pytest.approx(7 / 3), 0, 0)
    assert (z["L"].learned, z["L"].median) == (3, 2.0)
    # bold: T only where every seed converged, none at a failure (TK_laza's 2.33, not
    # TK_simple's 2.67 with its †, nor PILCO's 3 with NC); L: the most seeds learned
    best = best_cells(stats, ["x2"], list(ALGOS))
    assert {b for b in best if b[2] == "T"} == {("x2", "tk_laza", "T")}
    assert {b for b in best if b[2] == "L"} == {("x2", a, "L") for a in ("tk_simple", "qtl",
                                                                        "tk_laza")}
    assert ("x2", "qtl", "P") in best and ("x2", "pilco", "R") not in best


def test_table_files_hold_the_hand_computed_columns(result, tmp_path):
    files = write_outputs(result, LearnerOptions())
    rows = {r["algorithm"]: r for r in read_table_csv(files["table_csv"])}
    p = rows["pilco"]
    assert p["x2_P_mean"] == pytest.approx(np.mean([31.0, 0.1, 27.1 / 3]), rel=1e-12)
    assert (p["x2_T_mean"], p["x2_T_std"], p["x2_T_nc"], p["x2_T_marked"]) == (
        3.0, 0.0, 1, 1)
    assert rows["tk_simple"]["x2_T_marked"] == 1 and rows["tk_laza"]["x2_T_marked"] == 0
    assert (p["x2_learned"], p["x2_L_known"], p["x2_L_median"], p["x2_seeds"]) == (1, 3, 3, 3)
    assert p["x2_learned_low"] == pytest.approx(0.061492, abs=1e-6)
    q = rows["qtl"]
    assert (q["x2_T_nc"], q["x2_learned"], q["x2_L_known"], q["x2_seeds"]) == (1, 1, 1, 2)
    md = (tmp_path / "table.md").read_text().splitlines()
    assert md[0] == "| Algorithm | 2x R | 2x P | 2x T | 2x L |"
    cells = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
             for line in md[2:]}
    assert cells["PILCO"][2] == "3.0 ± 0.0 (1 NC, 1 †)"
    assert cells["PILCO"][3] == "1/3 (0.06-0.79), median 3"
    assert cells["TK_simple"][2] == "2.7 ± 0.5 (1 †)"
    assert cells["TK_laza"][2] == "**2.3 ± 0.5**"
    assert cells["TK_simple"][3] == "**3/3 (0.44-1.00), median 2**"
    assert cells["QTL"][2] == "3 (1 NC)"
    assert cells["QTL"][3] == "**1/1 (0.21-1.00), median 6 (1 ?)**"
    with open(tmp_path / "runs.csv", newline="") as fh:
        runs = {(r["algorithm"], int(r["seed"])): r for r in csv.DictReader(fh)}
    assert (runs[("pilco", 1)]["T"], runs[("pilco", 1)]["L"]) == ("", "")
    assert (runs[("pilco", 2)]["T"], runs[("pilco", 2)]["P_below_success"],
            runs[("pilco", 2)]["T_marked"]) == ("3", "1", "1")
    assert (runs[("tk_simple", 1)]["L"], runs[("tk_simple", 1)]["P_below_success"],
            runs[("tk_simple", 1)]["T_marked"]) == ("5", "0", "1")
    assert runs[("tk_simple", 1)]["success"] == "0 0 1 0 1 1"
    assert (runs[("qtl", 2)]["L"], runs[("qtl", 2)]["success"]) == ("?", "?")
    report = (tmp_path / "report.md").read_text()
    assert "2x: success when the tip held" in report and "success level 9.23" in report


@pytest.mark.parametrize("umask", [0o022, 0o002, 0o077])
def test_report_files_get_the_mode_of_ordinary_files(result, tmp_path, umask):
    """The tables and the report honour the umask like the result files (0666 & ~umask):
    a group-shared study folder gets group-writable reports, a private one private ones."""
    old = os.umask(umask)
    try:
        files = write_outputs(result, LearnerOptions())
    finally:
        os.umask(old)
    want = 0o666 & ~umask
    assert {"table_md", "table_csv", "runs_csv", "report"} <= set(files)
    assert {n: oct(p.stat().st_mode & 0o777) for n, p in files.items()} == {
        n: oct(want) for n in files}
    assert not [p.name for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
