"""Is the learning as good with the search defaults of issue 22 as with the old ones?

The two halves, both at the cart-pole study's ×2 target (pole 1.0 kg, the shipped 0.5 kg
source, 1 + 8 target episodes), for each algorithm and seed:

* **new**: a study folder made with today's defaults,
  ``tk-casadi study cartpole --targets x2 --algorithms pilco tk_simple_residual --seeds 10
  --out NEW``;
* **old**: one ``benchmarks.bench_run`` result per run with the settings before issue 22
  (``scalar1`` L-BFGS scaling, no stall stop, FITC with 300 inducing inputs, hook fits on
  every row), ``python -m benchmarks.bench_run --settings before --algorithms A --seeds S
  --json OLD/A_seedS.json``. ``bench_run`` runs exactly what the study runs
  (``run_transfer`` with the study's generators), so a seed's first episode (random actions
  or the source policy, which no search touches) must be the same in both halves: the
  script checks it, so that the pairing is real.

It prints each run's R (the sum of the target episodes' rewards, as the study's R), each
half's mean R with a 95 % percentile-bootstrap interval over seeds, and the paired
difference new − old (bootstrap interval and exact sign-flip test, as the study report's
paired statistics). The issue's criterion: the new mean R lies within the old settings'
interval or above it.

    python studies/search_settings_check.py --new results/cartpole_x2_new --old results/old_settings

``--old`` may also be a study folder (one with a ``study.json``), to pair two settings
that both ran as studies, e.g. a candidate default against today's:

    python studies/search_settings_check.py --new results/cartpole_x2_rel \
        --old results/cartpole_x2_new
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from tk_casadi.results import config_hash, read_json
from tk_casadi.study.report import (
    ALPHA,
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    MIN_PAIRED_SEEDS,
    PairedDifference,
)


def mean_interval(values) -> tuple[float, float, float]:
    """Mean and 95 % percentile-bootstrap interval over seeds."""
    from scipy import stats

    x = np.asarray(values, dtype=float)
    if len(x) < 2:
        return float(x.mean()), float("nan"), float("nan")
    ci = stats.bootstrap((x,), np.mean, method="percentile", confidence_level=1 - ALPHA,
                         n_resamples=BOOTSTRAP_RESAMPLES,
                         rng=np.random.default_rng(BOOTSTRAP_SEED)).confidence_interval
    return float(x.mean()), float(ci.low), float(ci.high)


def new_runs(folder: Path, target: str) -> dict:
    """``{(algorithm, seed): rewards}`` from a study folder's validated run files."""
    runs = {}
    for path in sorted((folder / "runs" / target).glob("*_seed*.json")):
        rec = read_json(path)
        if rec.get("config_hash") != config_hash(rec.get("config", {})):
            raise SystemExit(f"{path}: its configuration does not match its hash")
        runs[(rec["algorithm"], int(rec["seed"]))] = [float(r) for r in rec["rewards"]]
    return runs


def old_runs(folder: Path, settings: str = "before") -> dict:
    """``{(algorithm, seed): rewards}`` from ``bench_run --json`` files (finished ones),
    all made with ``bench_run --settings SETTINGS``."""
    runs = {}
    for path in sorted(folder.glob("*_seed*.json")):
        data = json.loads(path.read_text())
        if data.get("settings") != settings:
            raise SystemExit(f"{path}: made with settings {data.get('settings')!r}, "
                             f"not {settings!r}")
        for run in data["runs"]:
            runs[(run["algorithm"], int(run["seed"]))] = [float(r) for r in run["rewards"]]
    return runs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--new", required=True, type=Path, help="study folder (new defaults)")
    ap.add_argument("--old", required=True, type=Path,
                    help="folder of bench_run --json files, or a study folder")
    ap.add_argument("--target", default="x2")
    ap.add_argument("--old-settings", default="before",
                    help="the bench_run --settings the --old files were made with")
    args = ap.parse_args(argv)
    for p in (args.new, args.old):
        if not p.is_dir():
            ap.error(f"{p}: no such folder")
    new = new_runs(args.new, args.target)
    old = (new_runs(args.old, args.target) if (args.old / "study.json").is_file()
           else old_runs(args.old, args.old_settings))
    status = 0
    for algo in sorted({a for a, _ in new} | {a for a, _ in old}):
        seeds = sorted(s for a, s in new if a == algo and (a, s) in old)
        print(f"\n## {algo}: {len(seeds)} paired seed(s) "
              f"(new {sum(a == algo for a, _ in new)}, old {sum(a == algo for a, _ in old)})")
        if not seeds:
            continue
        print("| seed | R old | R new | new − old | first episode equal |")
        print("| --- | --- | --- | --- | --- |")
        R_old, R_new = [], []
        for s in seeds:
            o, n = old[(algo, s)], new[(algo, s)]
            same = o[0] == n[0]
            if not same:
                status = 1
            R_old.append(sum(o))
            R_new.append(sum(n))
            print(f"| {s} | {R_old[-1]:.1f} | {R_new[-1]:.1f} | {R_new[-1] - R_old[-1]:+.1f} | "
                  f"{'yes' if same else 'NO: not the same run'} |")
        for label, R in (("old", R_old), ("new", R_new)):
            m, lo, hi = mean_interval(R)
            print(f"mean R {label}: {m:.1f} [95 % CI {lo:.1f}, {hi:.1f}]")
        _, lo_old, _ = mean_interval(R_old)
        print(f"paired new − old: {PairedDifference.of('R', R_new, R_old).text()}")
        if len(seeds) < MIN_PAIRED_SEEDS:
            print(f"no verdict: {len(seeds)} paired seed(s), {MIN_PAIRED_SEEDS} needed")
        else:
            verdict = "within or above" if np.mean(R_new) >= lo_old else "BELOW"
            print(f"the new mean R is {verdict} the old settings' interval")
    if status:
        print("FAILED: a seed's first episode differs between the halves: not paired")
    return status


if __name__ == "__main__":
    sys.exit(main())
