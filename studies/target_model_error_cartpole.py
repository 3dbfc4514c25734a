"""How good is the target GP each row fits after one target episode? (cart-pole)

The prototype error study (``prototype_error_cartpole.py``) scores the rows a transfer
method adds; what a policy search sees is the target GP fitted on them together with the
real rows. This study fits that GP exactly as a run's first controlled episode does (the
row's own training-set hook, then the learner's GP fit, per-row noise included) and scores
it on the target plant:

* **held-out error**: normalised RMSE (per delta over its std, averaged over the four
  deltas) of the GP mean on transitions of three further target episodes run with the
  source policy plus action noise (20 % of the action range), inputs near where the next
  search plans;
* **NLPD**: mean negative log predictive density of those held-out deltas under the GP's
  predictive Gaussian (mean, latent variance + noise), per delta, averaged: low when the
  model is right *and* says how sure it is, which the moment-matched rollout relies on;
* **J error**: the model's predicted return of the source policy (moment matching from the
  initial distribution, the search's own objective) minus that policy's mean reward over
  ten target episodes;
* **noise**: the fitted noise std, over the real-rows-only model's, averaged over deltas
  (conflicting rows raise it: the GP explains them as noise).

Rows: every single-source row's hook (``tk_casadi.transfer.algorithms``) on the shipped
source (pole 0.5 kg, 240 rows) with one target episode of the source policy.

    python studies/target_model_error_cartpole.py                 # x2, seeds 0-4
    python studies/target_model_error_cartpole.py --factor 3 --seeds 0 1
"""

from __future__ import annotations

import argparse
import os
import warnings

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np  # noqa: E402

import models  # noqa: E402
from tk_casadi.errors import FitWarning  # noqa: E402
from tk_casadi.gp import fit_gp  # noqa: E402
from tk_casadi.learner import TrainingData, run_episode, transitions  # noqa: E402
from tk_casadi.rollout import (  # noqa: E402
    DynamicsData,
    RolloutSpec,
    augmented_inputs,
    build_return_function,
)
from tk_casadi.transfer import load_source  # noqa: E402
from tk_casadi.transfer.algorithms import ALGORITHMS  # noqa: E402
from tk_casadi.transfer.artifact import shipped_source  # noqa: E402
from tk_casadi.transfer.runner import _hook_gp_options, target_options  # noqa: E402

#: the rows compared (every single-source row but tk_all's paper/residual twins' "all")
ROWS = ("pilco", "transfer_all", "simple_filter", "lazaric_filter", "tk_simple",
        "tk_laza", "tk_all_residual", "tk_simple_residual", "tk_laza_residual",
        "tk_simple_weighted", "tk_laza_weighted")


def nrmse(pred: np.ndarray, truth: np.ndarray, scale: np.ndarray) -> float:
    return float(np.mean(np.sqrt(np.mean((pred - truth) ** 2, axis=0)) / scale))


def nlpd(mean: np.ndarray, var: np.ndarray, truth: np.ndarray) -> float:
    return float(np.mean(0.5 * np.log(2 * np.pi * var) + 0.5 * (truth - mean) ** 2 / var))


def episodes(plant, spec, pol, theta, rng, count: int, noise: float):
    """``count`` episodes of the policy (plus uniform-width Gaussian action noise):
    model inputs, deltas and the rewards of each episode."""
    width = np.asarray(plant.action_high) - np.asarray(plant.action_low)
    Zs, Ys, rewards = [], [], []
    for _ in range(count):
        def act(x):
            u = pol.action(theta, augmented_inputs(spec, x)[0])
            return plant.clip_action(u + noise * width * rng.standard_normal(np.shape(u)))
        X, U, R = run_episode(plant, rng, plant.episode_steps, act)
        Z, Y = transitions(spec, X, U)
        Zs.append(Z)
        Ys.append(Y)
        rewards.append(float(np.sum(R)))
    return np.vstack(Zs), np.vstack(Ys), rewards


def main(argv: list[str] | None = None) -> int:
    from tk_casadi.cli.common import limit_blas_threads

    limit_blas_threads()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--factor", type=float, default=2.0, help="target pole mass / source's")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    ap.add_argument("--rows", nargs="+", default=list(ROWS), choices=ROWS)
    args = ap.parse_args(argv)
    src = load_source(shipped_source())
    plant = models.load(src.plant_name, **dict(
        src.plant_params, pole_mass=args.factor * src.plant_params["pole_mass"]))
    spec = RolloutSpec.from_plant(plant)
    opts = target_options(src, 1)
    pol = src.policy()
    table: dict[str, list[tuple[float, float, float, float]]] = {r: [] for r in args.rows}
    for seed in args.seeds:
        rng = np.random.default_rng([seed, 7])
        Zr, Yr, _ = episodes(plant, spec, pol, src.theta, rng, 1, 0.0)
        Zh, Yh, _ = episodes(plant, spec, pol, src.theta, rng, 3, 0.2)
        _, _, true_returns = episodes(plant, spec, pol, src.theta, rng, 10, 0.0)
        J_true = float(np.mean(true_returns))
        scale = Yh.std(axis=0)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FitWarning)
            real_only = fit_gp(Zr, Yr, opts.gp)
        noise0 = np.exp(real_only.log_hyp[-1])
        for name in args.rows:
            hook = ALGORITHMS[name].training_set(src, np.random.default_rng([seed, 1]),
                                                 gp_options=_hook_gp_options(opts))
            data = TrainingData(Zr, Yr) if hook is None else hook(Zr, Yr, 1)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FitWarning)
                model = fit_gp(data.inputs, data.targets, opts.gp,
                               init_log_hyp=data.init_log_hyp, row_noise=data.row_noise)
            mean, var = model.predict(Zh, include_noise=True)
            J_fn = build_return_function(DynamicsData.from_model(model), pol, spec)
            J_pred = float(J_fn(src.theta, plant.initial_mean, plant.initial_cov)[0])
            table[name].append((nrmse(mean, Yh, scale), nlpd(mean, var, Yh), J_pred - J_true,
                                float(np.mean(np.exp(model.log_hyp[-1]) / noise0))))
        print(f"seed {seed}: source policy's true return {J_true:.2f}", flush=True)
    print(f"\ncart-pole pole {src.plant_params['pole_mass']} -> {plant.params.pole_mass} kg, "
          f"one target episode of the source policy, seeds {args.seeds}; mean ± std over "
          "seeds\n")
    print("| row | held-out error | NLPD | J error (predicted - true) | noise / real-only |")
    print("| --- | --- | --- | --- | --- |")
    for name, vals in table.items():
        a = np.array(vals)
        cells = " | ".join(f"{a[:, j].mean():+.3f} ± {a[:, j].std():.3f}" if j == 2 else
                           f"{a[:, j].mean():.3f} ± {a[:, j].std():.3f}" for j in range(4))
        print(f"| {name} | {cells} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
