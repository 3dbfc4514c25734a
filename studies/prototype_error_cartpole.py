"""How close are the prototypes to the target task's true dynamics? (cart-pole, one episode)

The shipped source (pole 0.5 kg, 240 transitions) and one target episode run with the
source policy on the heavier pole. For every source input the *true* target delta is
simulated (one step of the target plant from the source row's state and action), so the
error of each way of filling the training set can be measured directly:

* the source rows as they are (what transfer-all and the filters alone add),
* prototypes of Algorithm 2 in the paper's reading and in the residual reading, with the
  naive filter, Lazaric's filter and all rows.

Errors are RMSE per state delta divided by that delta's std over the true target deltas,
averaged over the four deltas (1 = as bad as predicting the mean). Far rows are the half of
the chosen rows farthest from the target episode.

A second table asks whether the prototypes' own variances (``Prototypes.variances``, what
the ``tk_*_weighted`` rows give the target GP as per-row noise) say which prototypes are
wrong: per state delta, the share of residual-reading prototypes whose error is within two
predicted standard deviations (95 % if the variances were exact and the errors Gaussian),
and the Spearman rank correlation between predicted std and absolute error.

    python studies/prototype_error_cartpole.py            # pole 1.0 kg, seeds 0-4
    python studies/prototype_error_cartpole.py --factor 3 --seeds 0
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402
import scipy.stats  # noqa: E402

import models  # noqa: E402
from tk_casadi.learner import run_episode, transitions  # noqa: E402
from tk_casadi.rollout import RolloutSpec, augmented_inputs  # noqa: E402
from tk_casadi.transfer import fit_source_model, generate_prototypes, load_source  # noqa: E402
from tk_casadi.transfer.algorithms import prototype_count  # noqa: E402
from tk_casadi.transfer.artifact import shipped_source  # noqa: E402
from tk_casadi.transfer.filters import naive_filter  # noqa: E402


def true_deltas(plant, spec, inputs: np.ndarray) -> np.ndarray:
    """One step of ``plant`` from each row's state and action (the angle from sin, cos)."""
    keep = [i for i in range(plant.state_dim) if i not in spec.angle_indices]
    out = np.empty((len(inputs), plant.state_dim))
    rng = np.random.default_rng(0)
    for r, row in enumerate(inputs):
        x = np.empty(plant.state_dim)
        x[keep] = row[:len(keep)]
        for a, i in enumerate(spec.angle_indices):
            s, c = row[len(keep) + 2 * a], row[len(keep) + 2 * a + 1]
            x[i] = np.arctan2(s, c)
        plant.reset(rng, x0=x)
        out[r] = plant.step(row[-plant.action_dim:]) - x
    return out


def score(pred: np.ndarray, truth: np.ndarray, scale: np.ndarray) -> float:
    return float(np.mean(np.sqrt(np.mean((pred - truth) ** 2, axis=0)) / scale))


def main(argv: list[str] | None = None) -> int:
    from tk_casadi.cli.common import limit_blas_threads

    limit_blas_threads()   # one BLAS thread unless OMP/OPENBLAS/MKL_NUM_THREADS say otherwise
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--factor", type=float, default=2.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    args = ap.parse_args(argv)
    src = load_source(shipped_source())
    plant = models.load(src.plant_name, **dict(
        src.plant_params, pole_mass=args.factor * src.plant_params["pole_mass"]))
    spec = RolloutSpec.from_plant(plant)
    pol = src.policy()
    truth_all = true_deltas(plant, spec, src.inputs)
    scale = truth_all.std(0)
    fs = fit_source_model(src.inputs, src.targets, init_log_hyp=src.log_hyp)
    k = prototype_count(src.m, plant.episode_steps)
    rows: dict[str, list[tuple[float, float]]] = {}
    calib: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for seed in args.seeds:
        rng = np.random.default_rng(seed)
        X, U, R = run_episode(plant, rng, plant.episode_steps,
                              lambda x: pol.action(src.theta, augmented_inputs(spec, x)[0]))
        Z, Y = transitions(spec, X, U)
        order = naive_filter(src.inputs, Z, src.m)  # far to near
        far_set = set(order[: src.m // 2].tolist())
        for filt in ("naive", "lazaric", "all"):
            for reading in ("paper", "residual"):
                P = generate_prototypes(src.inputs, src.targets, Z, Y,
                                        None if filt == "all" else k, filter=filt,
                                        rng=np.random.default_rng([seed, 1]), reading=reading,
                                        f_source=fs)
                idx = P.source_indices
                far = np.array([i in far_set for i in idx])
                t = truth_all[idx]
                if reading == "residual":
                    err = np.abs(P.targets - t)
                    sd = np.sqrt(P.variances)
                    within = (err <= 2.0 * sd).mean(axis=0)
                    rho = np.array([scipy.stats.spearmanr(sd[:, a], err[:, a]).statistic
                                    for a in range(err.shape[1])])
                    calib.setdefault(f"{filt} filter", []).append((within, rho))
                for name, pred in ((f"prototypes {reading}, {filt} filter", P.targets),
                                   (f"source rows as they are, {filt} filter",
                                    src.targets[idx])):
                    if reading == "residual" and name.startswith("source"):
                        continue
                    rows.setdefault(name, []).append(
                        (score(pred, t, scale), score(pred[far], t[far], scale)))
    print(f"cart-pole pole {src.plant_params['pole_mass']} -> "
          f"{plant.params.pole_mass} kg, k = {k} (all: {src.m}), seeds {args.seeds}; "
          "normalised RMSE against the true target deltas (mean ± std over seeds)\n")
    print("| training rows | all chosen rows | far half |")
    print("| --- | --- | --- |")
    for name, vals in rows.items():
        a = np.array(vals)
        print(f"| {name} | {a[:, 0].mean():.3f} ± {a[:, 0].std():.3f} | "
              f"{a[:, 1].mean():.3f} ± {a[:, 1].std():.3f} |")
    names = [f"d{name}" for name in plant.state_names]
    print("\nresidual-reading prototypes: share with |error| <= 2 predicted std; Spearman "
          "correlation of predicted std with |error| (mean over seeds)\n")
    print("| filter | " + " | ".join(names) + " |")
    print("| --- | " + " | ".join("---" for _ in names) + " |")
    for filt, vals in calib.items():
        w = np.mean([v[0] for v in vals], axis=0)
        r = np.mean([v[1] for v in vals], axis=0)
        cells = " | ".join(f"{wi:.2f}, rho {ri:+.2f}" for wi, ri in zip(w, r, strict=True))
        print(f"| {filt} | {cells} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
