"""Write ``cartpole_tk_run.json``: the Trapper Keeper run the MPC tutorial plans with.

The shipped cart-pole source artefact (pole 0.5 kg) transferred to the pole twice as heavy
(1.0 kg) with ``tk_simple_residual`` (naive filter, residual reading), the settings of
``tk-casadi demo``: 1 + 4 target episodes, 60 IPOPT iterations per policy search, seed 1,
one BLAS thread. The file is a result file of :func:`tk_casadi.results.write_result`
(its configuration, the configuration's SHA-256 and the versions) and holds the sections
``tk-casadi learn --out`` writes for export (``plant_info``, ``model``, ``policy``,
``theta``), so :func:`tk_casadi.export.read_run` reads it, and ``payload_sha256``, the
SHA-256 of everything else but the configuration (canonical JSON, as
:func:`tk_casadi.results.config_hash`); the MPC tutorial checks both before it uses the
model.

    python docs/tutorials/data/make_cartpole_tk_run.py            # a few minutes, one core

The configuration records the SHA-256 of the shipped source's manifest, so a file made
from another source is refused by the tutorial.
"""

from __future__ import annotations

import hashlib
import os

# one BLAS thread before NumPy loads: the thread count changes the rounding, hence the run
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
os.environ.setdefault("MUJOCO_GL", "disable")

from pathlib import Path  # noqa: E402

import models  # noqa: E402
from tk_casadi.cli.transfer import progress_printer  # noqa: E402
from tk_casadi.export import run_record  # noqa: E402
from tk_casadi.results import config_hash, write_result  # noqa: E402
from tk_casadi.transfer import load_source, run_transfer, shipped_source  # noqa: E402
from tk_casadi.transfer.runner import target_options  # noqa: E402

OUT = Path(__file__).resolve().parent / "cartpole_tk_run.json"
ALGORITHM = "tk_simple_residual"
FACTOR = 2.0        # target pole mass / source pole mass
EPISODES = 4        # controlled target episodes after the first (source-policy) one
MAX_ITER = 60       # IPOPT iterations per policy search
SEED = 1


def source_manifest_sha256(directory: Path) -> str:
    """SHA-256 of a source artefact's manifest file (it holds the data files' checksums)."""
    return hashlib.sha256((Path(directory) / "manifest.json").read_bytes()).hexdigest()


def main() -> int:
    src_dir = shipped_source()
    source = load_source(src_dir)
    params = dict(source.plant_params,
                  pole_mass=FACTOR * float(source.plant_params["pole_mass"]))
    plant = models.load(source.plant_name, **params)
    config = {"algorithm": ALGORITHM, "episodes": EPISODES, "max_iter": MAX_ITER,
              "seed": SEED, "factor": FACTOR, "plant": source.plant_name,
              "plant_params": params, "source": "shipped:cartpole_source",
              "source_manifest_sha256": source_manifest_sha256(src_dir),
              "blas_threads": os.environ["OMP_NUM_THREADS"]}
    run = run_transfer(plant, source, ALGORITHM, EPISODES, SEED,
                       options=target_options(source, EPISODES, max_iter=MAX_ITER),
                       on_episode=progress_printer(ALGORITHM))
    summary = run.to_dict()
    payload = {"plant": plant.name, "seed": SEED, "run_config": summary.pop("config"),
               "theta": summary["theta"], "run": summary, **run_record(run.log, plant)}
    payload["payload_sha256"] = config_hash(payload)  # any later edit of the data shows
    write_result(OUT, payload, config)
    R, P, T = run.rpt
    print(f"wrote {OUT}: rewards {', '.join(f'{r:.1f}' for r in run.rewards)}; R {R:.1f}, "
          f"P {P:.1f}, T {'NC' if T is None else T}; {run.wall_seconds:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
