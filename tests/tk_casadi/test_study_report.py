"""The study report's columns against values computed by hand (issue 21 item 15: the P,
T and NC columns were never checked; issue 23: L and the success mark).

No learning: the runs are hand-made curves with hand-set success flags, on the reward
scale of a 40-step cart-pole episode (at most 40; success level ``10 exp(-0.08)``, the
least reward of an episode whose last 10 states hold the tip within 0.1 m).
"""

from __future__ import annotations

import csv
import itertools
import math
import os

import numpy as np
import pytest

from tests.tk_casadi.test_study import small_config
from tk_casadi.errors import DataError
from tk_casadi.learner import LearnerOptions
from tk_casadi.study.report import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    EXACT_SEEDS,
    MIN_PAIRED_SEEDS,
    PairedDifference,
    best_cells,
    censored_L,
    paired_seeds,
    paired_summary,
    read_table_csv,
    summarise,
    write_outputs,
)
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


# ------------------------------------------------------------- paired against PILCO
#: (algorithm, seed): (rewards, flags); 6 episodes each, so "never" counts as L = 7
PAIRED = {
    ("pilco", 0): ([0, 5, 30, 31, 30, 32], [F, F, T_, T_, T_, T_]),      # R 128, L 3
    ("pilco", 1): ([0, 0, 0, 0, 0, 0], [F] * 6),                         # R 0, never
    ("pilco", 2): ([0, 2, 9, 9, 9, 9], [F] * 6),                         # R 38, never
    ("pilco", 3): ([0, 10, 20, 30, 30, 30], [F, F, F, T_, T_, T_]),      # R 120, L 4
    ("pilco", 4): ([0, 1, 1, 1, 1, 1], [F] * 6),                         # R 5, never
    ("pilco", 5): ([0, 20, 20, 20, 20, 20], [F, T_, T_, T_, T_, T_]),    # R 100, L 2
    ("pilco", 6): ([1] * 6, [F] * 6),                                    # no TK_laza seed 6
    ("tk_laza", 0): ([3, 26, 26, 26, 26, 26], [F, T_, T_, T_, T_, T_]),  # R 133, L 2
    ("tk_laza", 1): ([3, 20, 25, 26, 26, 25], [F, F, T_, T_, T_, T_]),   # R 125, L 3
    ("tk_laza", 2): ([3, 1, 1, 1, 1, 1], [F] * 6),                       # R 8, never
    ("tk_laza", 3): ([3, 27, 27, 27, 28, 27], [F, T_, T_, T_, T_, T_]),  # R 139, L 2
    ("tk_laza", 4): ([3, 10, 20, 30, 31, 40], [F, F, F, T_, F, T_]),     # R 134, L 6
    ("tk_laza", 5): ([3, 20, 20, 20, 20, 20], None),                     # R 103, L unknown
    ("tk_laza", 7): ([3] * 6, [F] * 6),                                  # no PILCO seed 7
    ("qtl", 0): ([1] * 6, [F] * 6),                                      # 3 seeds: too few
    ("qtl", 1): ([1] * 6, [F] * 6),
    ("qtl", 2): ([2] * 6, [F] * 5 + [T_]),
}
#: by hand: row − PILCO on seeds 0-5 (R) and 0-4 (L, never = 7)
R_DIFFS = [133 - 128, 125 - 0, 8 - 38, 139 - 120, 134 - 5, 103 - 100]
L_DIFFS = [2 - 3, 3 - 7, 7 - 7, 2 - 4, 6 - 7]


@pytest.fixture
def paired_result(tmp_path):
    res = StudyResult(config=small_config(seeds=tuple(range(8)),
                                          algorithms=("pilco", "tk_laza", "qtl")),
                      out=tmp_path)
    res.runs = {}
    for (a, s), c in PAIRED.items():
        run = _run(a, s, *c)
        if (a, s) != ("pilco", 3):     # recorded before rows shared their initial states
            run.config["initial_state_seed"] = [s, 3]
        res.runs[("x2", a, s)] = run
    return res


def _brute_sign_flip_p(d) -> float:
    """Two-sided p of the sign-flip test of a zero mean, by enumerating every flip."""
    d = np.asarray(d, dtype=float)
    obs = abs(d.sum())
    flips = np.array(list(itertools.product((1.0, -1.0), repeat=len(d))))
    return float(np.mean(np.abs(flips @ d) >= obs * (1 - 1e-12)))


def _slow_percentile_interval(d, seed=BOOTSTRAP_SEED, resamples=BOOTSTRAP_RESAMPLES):
    """The percentile bootstrap by a loop: resample the seeds with replacement (the same
    draws as the generator gives SciPy: one (resamples, n) integer array), mean of each."""
    d = np.asarray(d, dtype=float)
    idx = np.random.default_rng(seed).integers(0, len(d), (resamples, len(d)))
    means = np.empty(resamples)
    for b in range(resamples):
        means[b] = sum(d[i] for i in idx[b]) / len(d)
    return tuple(np.quantile(means, [0.025, 0.975]))


def test_censored_L_counts_never_one_past_the_budget():
    assert censored_L(_run("pilco", 1, *PAIRED[("pilco", 1)])) == 7
    assert censored_L(_run("pilco", 3, *PAIRED[("pilco", 3)])) == 4
    assert censored_L(_run("tk_laza", 5, *PAIRED[("tk_laza", 5)])) is None


def test_paired_differences_are_the_hand_computed_ones(paired_result):
    pairs = paired_seeds(paired_result)
    laza = [p for p in pairs if p.algorithm == "tk_laza"]
    assert [p.seed for p in laza] == [0, 1, 2, 3, 4, 5]        # seeds 6, 7: one run only
    assert [p.R_diff for p in laza] == R_DIFFS
    assert [p.L_diff for p in laza] == [*L_DIFFS, None]
    assert [p.common_starts for p in laza] == [T_, T_, T_, F, T_, T_]
    s = paired_summary(paired_result, pairs)
    z = s[("x2", "tk_laza")]
    assert (z["seeds"], z["common_starts"], z["L_unknown"]) == (6, 5, 1)
    assert z["learned"] == (2, 2, 0, 1)       # both: 0, 3; TK only: 1, 4; neither: 2
    assert z["R"].mean == pytest.approx(251 / 6, rel=1e-15)
    assert z["L"].mean == pytest.approx(-8 / 5, rel=1e-15)
    assert (z["R"].p, z["L"].p) == (pytest.approx(_brute_sign_flip_p(R_DIFFS), abs=1e-12),
                                    pytest.approx(_brute_sign_flip_p(L_DIFFS), abs=1e-12))
    # L: only the two all-same-sign flips (times the free sign of the 0) reach |sum| 8
    assert z["L"].p == pytest.approx(4 / 32, abs=1e-12)
    assert (z["R"].low, z["R"].high) == pytest.approx(_slow_percentile_interval(R_DIFFS),
                                                      rel=1e-12)
    assert (z["L"].low, z["L"].high) == pytest.approx(_slow_percentile_interval(L_DIFFS),
                                                      rel=1e-12)
    # L's interval lies below 0 but 5 seeds cannot give p < 0.05: not established
    assert z["L"].high < 0 and not z["L"].established
    assert z["L"].verdict() == "not established (interval excludes 0, but p ≥ 0.05)"
    q = s[("x2", "qtl")]
    assert q["R"].mean is None and q["R"].diffs == (6 - 128, 6 - 0, 12 - 38)
    assert q["R"].text() == "too few seeds (3 paired, 5 needed)"


@pytest.mark.parametrize("n", [1, 2, 5, 8, 11])
def test_sign_flip_p_is_the_brute_force_enumeration(n):
    rng = np.random.default_rng(n)
    for d in (rng.normal(0.3, 1, n), rng.integers(-3, 4, n).astype(float)):
        got = PairedDifference.of("R", d, np.zeros(n))
        if n < MIN_PAIRED_SEEDS:
            assert got.p is None and got.low is None
        else:
            assert got.exact and got.p == pytest.approx(_brute_sign_flip_p(d), abs=1e-12)


def test_sign_flip_p_is_sampled_beyond_the_exact_limit_and_close():
    n = EXACT_SEEDS + 1
    d = np.random.default_rng(5).normal(0.4, 1, n)
    got = PairedDifference.of("R", d + 10, np.full(n, 10.0))
    exact = _brute_sign_flip_p(d)
    se = math.sqrt(exact * (1 - exact) / 2 ** EXACT_SEEDS)
    assert not got.exact and abs(got.p - exact) < 5 * se + 2 ** -EXACT_SEEDS
    assert "(sampled)" in got.text()


def test_bootstrap_known_cases():
    # every difference equal: the interval degenerates to that value, p = 2 / 2**n
    same = PairedDifference.of("R", np.full(10, 7.5), np.full(10, 5.0))
    assert (same.mean, same.low, same.high) == (2.5, 2.5, 2.5)
    assert same.p == pytest.approx(2 / 2 ** 10) and same.established
    assert same.text() == ("+2.5 [95 % CI +2.5, +2.5], 10 seeds, p = 0.002: higher: "
                           "established (interval excludes 0, p < 0.05)")
    zero = PairedDifference.of("L", np.full(6, 3), np.full(6, 3))
    assert (zero.low, zero.high, zero.p) == (0.0, 0.0, 1.0)
    assert zero.verdict() == "not established (interval includes 0)"
    # mirrored differences: the same draws give the mirrored interval and the same p
    d = np.array([4.0, -1.0, 6.5, 2.0, 0.5, 3.0, -2.5])
    up, down = (PairedDifference.of("L", v, np.zeros(7)) for v in (d, -d))
    assert (down.low, down.high) == pytest.approx((-up.high, -up.low), rel=1e-12)
    assert down.p == up.p and down.mean == -up.mean
    # a symmetric sample: mean 0, every flip pattern has its mirror, p = 1
    sym = PairedDifference.of("R", np.array([-3.0, -1, 1, 3, -2, 2]), np.zeros(6))
    assert sym.mean == 0 and sym.p == pytest.approx(1.0) and sym.low < 0 < sym.high
    # later (L up) is "later", lower R is "lower"
    late = PairedDifference.of("L", np.arange(10) + 2.0, np.zeros(10))
    assert late.verdict().startswith("later: established")
    low = PairedDifference.of("R", np.zeros(10), np.arange(10) + 2.0)
    assert low.verdict().startswith("lower: established")
    with pytest.raises(DataError, match="paired R"):
        PairedDifference.of("R", [1.0, 2.0], [1.0])


def test_paired_files_and_report(paired_result, tmp_path):
    files = write_outputs(paired_result, LearnerOptions())
    with open(files["paired_csv"], newline="") as fh:
        rows = {(r["algorithm"], int(r["seed"])): r for r in csv.DictReader(fh)}
    assert [float(rows[("tk_laza", s)]["R_diff"]) for s in range(6)] == R_DIFFS
    assert [rows[("tk_laza", s)]["L_diff"] for s in range(6)] == [
        *map(str, L_DIFFS), ""]
    r1 = rows[("tk_laza", 1)]
    assert (r1["L"], r1["L_pilco"], r1["L_censored"], r1["L_pilco_censored"]) == (
        "3", "", "3", "7")
    assert (rows[("tk_laza", 5)]["L"], rows[("tk_laza", 3)]["common_initial_states"]) == (
        "?", "0")
    assert ("tk_laza", 7) not in rows and ("qtl", 2) in rows
    with open(files["paired_summary_csv"], newline="") as fh:
        summ = {(r["algorithm"], r["measure"]): r for r in csv.DictReader(fh)}
    lz = summ[("tk_laza", "L")]
    assert (lz["seeds"], float(lz["mean_diff"]), lz["established"], lz["learned_both"],
            lz["learned_row_only"], lz["L_unknown"]) == ("5", -1.6, "0", "2", "2", "1")
    assert float(lz["p"]) == pytest.approx(0.125)
    assert (summ[("qtl", "R")]["mean_diff"], summ[("qtl", "R")]["exact"],
            summ[("qtl", "R")]["seeds"]) == ("", "", "3")
    report = (tmp_path / "report.md").read_text()
    assert "## Paired against PILCO from scratch" in report
    assert "never = episodes + 1" in report
    # TK_laza 5 of 6 (PILCO's seed 3 predates common starts), QTL 3 of 3
    assert "8 of 9 pairs started from the seed's common initial states" in report
    line = next(x for x in report.splitlines() if x.startswith("| TK_laza | 6 |"))
    R = PairedDifference.of("R", R_DIFFS, np.zeros(6))
    assert f"+41.8 [95 % CI {R.low:+.1f}, {R.high:+.1f}], 6 seeds, p = {R.p:.3f}" in line
    assert "-1.60 [95 % CI" in line and "(L not known on 1 seed, left out)" in line
    assert line.endswith("| 2 / 2 / 0 / 1 |")
    assert "| QTL | 3 | too few seeds (3 paired, 5 needed) |" in report
    assert "R 125.0 (+125.0), L 3 (-4)" in report and "R 0.0, L never" in report


def test_table_marks_only_established_paired_differences(tmp_path):
    """TK_laza beats PILCO on every one of 6 seeds (R +127 each, L 2 against never = 7):
    both established (degenerate interval, p = 2 / 2**6); QTL's R is 6 below PILCO's on
    every seed (lower), its L ties (never both): not marked."""
    res = StudyResult(config=small_config(seeds=tuple(range(6)),
                                          algorithms=("pilco", "tk_laza", "qtl")),
                      out=tmp_path)
    curves = {"pilco": ([1] * 6, [F] * 6), "qtl": ([0] * 6, [F] * 6),
              "tk_laza": ([3, 26, 26, 26, 26, 26], [F, T_, T_, T_, T_, T_])}
    res.runs = {("x2", a, s): _run(a, s, *c) for a, c in curves.items() for s in range(6)}
    paired = paired_summary(res)
    z, q = paired[("x2", "tk_laza")], paired[("x2", "qtl")]
    assert (z["R"].low, z["R"].high, z["R"].p) == (127.0, 127.0, pytest.approx(1 / 32))
    assert (z["L"].mean, z["L"].established, q["R"].mean, q["R"].established) == (
        -5.0, True, -6.0, True)
    assert not q["L"].established and q["L"].text().endswith("(interval includes 0)")
    write_outputs(res, LearnerOptions())
    md = (tmp_path / "table.md").read_text().splitlines()
    cells = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
             for line in md[2:]}
    assert cells["TK_laza"][0] == "**133.00 ± 0.00** (> PILCO)"
    assert cells["TK_laza"][3] == "**6/6 (0.61-1.00), median 2** (earlier)"
    assert cells["QTL"][0] == "0.00 ± 0.00 (< PILCO)"
    assert cells["QTL"][3] == "0/6 (0.00-0.39)" and cells["PILCO"][0] == "6.00 ± 0.00"
    assert "(> PILCO), (< PILCO) after R" in (tmp_path / "report.md").read_text()


# ------------------------------------------------------------- several sources against one
def _multi_result(tmp_path, R_by_row):
    """The multi-source study's configuration with hand-set totals: each run's rewards are
    ``[R]`` plus zeros, so its R (the sum) is the given number."""
    from tk_casadi.study.catalog import multi_source

    cfg = multi_source(quick=True).select(seeds=range(7), targets=["pole1.5"])
    res = StudyResult(config=cfg, out=tmp_path)
    res.runs = {("pole1.5", a, s): _run(a, s, [r, 0, 0], [F, F, F])
                for a, Rs in R_by_row.items() for s, r in enumerate(Rs) if r is not None}
    return res


def test_multi_source_rows_against_the_single_sources_are_the_hand_computed_ones(tmp_path):
    from tk_casadi.study.report import multi_source_comparisons

    single = {"tk_laza_residual_0.25kg": [10, 12, 8, 9, 11, 10, 9],
              "tk_laza_residual_0.5kg": [20, 18, 22, 20, 21, 19, 20],
              "tk_laza_residual_1.0kg": [30, 35, 25, 31, 29, 30, 28]}
    multi = [32, 33, 27, 30, 34, 31, 29]
    fewer = [31, 30, 26, 30, 30, None, 29]  # seed 5 missing: paired on the other six
    rows = {"pilco": [5] * 7, **single, "tk_multi_best_fit": multi,
            "tk_multi_best_fit_without_0.25kg": fewer,
            # a row with a single-source run missing on seed 2 drops that seed everywhere
            "tk_multi_certainty": [40] * 7}
    res = _multi_result(tmp_path, rows)
    del res.runs[("pole1.5", "tk_laza_residual_0.5kg", 2)]
    c = multi_source_comparisons(res)
    z = c[("pole1.5", "tk_multi_best_fit")]
    keep = [0, 1, 3, 4, 5, 6]   # 6 seeds: the sign-flip test can reach p < 0.05
    assert z["seeds"] == keep
    assert z["best_single"] == "tk_laza_residual_1.0kg"
    np.testing.assert_allclose(z["vs_best_single"].diffs,
                               [multi[s] - single["tk_laza_residual_1.0kg"][s] for s in keep])
    avg = [np.mean([v[s] for v in single.values()]) for s in keep]
    np.testing.assert_allclose(z["vs_average_single"].diffs,
                               [multi[s] - a for s, a in zip(keep, avg, strict=True)])
    assert z["vs_average_single"].established and z["vs_average_single"].mean > 0
    # the rule on a subset of its sources: paired on the seeds both rows have
    (name, d), = z["vs_fewer_sources"].items()
    assert name == "tk_multi_best_fit_without_0.25kg"
    assert d.diffs == tuple(float(multi[s] - fewer[s]) for s in (0, 1, 2, 3, 4, 6))
    # another rule is not "the same rule with fewer sources"
    assert c[("pole1.5", "tk_multi_certainty")]["vs_fewer_sources"] == {}
    assert ("pole1.5", "tk_multi_best_fit_without_0.25kg") in c
    write_outputs(res, LearnerOptions())
    text = (tmp_path / "multi_source.csv").read_text().splitlines()
    assert text[0].startswith("target,row,against,seeds,mean_diff")
    assert any(line.startswith("pole1.5,tk_multi_best_fit,best single source in hindsight "
                               "(tk_laza_residual_1.0kg),6,") for line in text)
    report = (tmp_path / "report.md").read_text()
    assert "## Several sources against one" in report
    # rows are headed by their Row labels (the names stay in the CSV files)
    assert "| TK multi (best fit), 3 sources | 6 | TK_laza (residual) from 1.0 kg: +" in report
    assert "| TK_laza (residual) from 0.25 kg |" in (tmp_path / "table.md").read_text()


def test_the_report_says_where_each_multi_source_rows_prototypes_came_from(tmp_path):
    """Prototypes per source from the hook's records (rules that make one set), episodes
    per source's candidate from the episode records (the optimistic rule), summed over
    the compared seeds; order of the row's sources (1.0, 0.5, 0.25 kg)."""
    import dataclasses

    from tk_casadi.study.report import multi_source_comparisons, sources_used

    single = {f"tk_laza_residual_{k}kg": [10] * 7 for k in ("0.25", "0.5", "1.0")}
    res = _multi_result(tmp_path, {**single, "tk_multi_best_fit": [12] * 7,
                                   "tk_multi_optimistic": [11] * 7})
    for s in range(7):
        key = ("pole1.5", "tk_multi_best_fit", s)
        res.runs[key] = dataclasses.replace(res.runs[key], prototypes=[
            {"episode": 1, "k": 20, "counts": [20, 0, 0]},
            {"episode": 2, "k": 10, "counts": [0, 10 if s < 3 else 0, 0 if s < 3 else 10]},
            {"episode": 3, "k": 0, "seconds": 0.0}])
        key = ("pole1.5", "tk_multi_optimistic", s)
        res.runs[key] = dataclasses.replace(res.runs[key], episodes=[
            {}, {"candidate": s % 3, "candidate_returns": [1.0, 2.0, 3.0]},
            {"candidate": 0, "candidate_returns": []}])
    seeds = list(range(7))
    assert sources_used(res, "pole1.5", "tk_multi_best_fit", seeds) == (
        "prototypes pole1.0 140, pole0.5 30, pole0.25 40")
    assert sources_used(res, "pole1.5", "tk_multi_optimistic", seeds) == (
        "episodes run on each source's candidate pole1.0 3, pole0.5 2, pole0.25 2")
    assert sources_used(res, "pole1.5", "tk_multi_optimistic", [1]) == (
        "episodes run on each source's candidate pole1.0 0, pole0.5 1, pole0.25 0")
    assert multi_source_comparisons(res)[("pole1.5", "tk_multi_optimistic")]["seeds"] == seeds
    write_outputs(res, LearnerOptions())
    report = (tmp_path / "report.md").read_text()
    assert ("TK multi (optimistic), 3 sources: episodes run on each source's candidate "
            "pole1.0 3, pole0.5 2, pole0.25 2") in report


def test_a_study_without_multi_source_rows_writes_no_multi_source_file(result, tmp_path):
    from tk_casadi.study.report import multi_source_comparisons

    assert multi_source_comparisons(result) == {}
    write_outputs(result, LearnerOptions())
    assert not (tmp_path / "multi_source.csv").exists()
    assert "Several sources" not in (tmp_path / "report.md").read_text()
