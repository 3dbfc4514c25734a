# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Exporting the policy and calling the generated C
#
# A controller learned from 20 s of data is only useful if it can leave Python.
# `tk_casadi.export` writes the learned GP dynamics model and the policy of a run as
# named `casadi.Function`s: `.casadi` files that any CasADi program (Python, C++, MATLAB)
# loads, and C code from CasADi's code generator with a header, an example `main.c` and
# a one-line build command. A JSON manifest records every function's inputs and outputs
# with their shapes and meanings, the state and action names and bounds, the versions,
# the source run and the SHA-256 of every file.
#
# The run used here is a PILCO swing-up of the dm-control cart-pole, written with
#
# ```bash
# tk-casadi learn --plant cartpole --episodes 4 --basis 50 --max-iter 150 --max-time 400 \
#     --seed 4 --out docs/tutorials/data/cartpole_pilco_run.json
# ```
#
# (rewards 0.2, 7.8, 5.4, 27.3, 27.9 per episode). From the shell the export is
# `tk-casadi export docs/tutorials/data/cartpole_pilco_run.json --format casadi
# --format c --out DIR`. The `--quick` size keeps the policy and refits nothing, but
# exports the GP on only its first 40 training points, so the C compiles faster.

# %%
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")
QUICK = "--quick" in sys.argv or os.environ.get("TK_CASADI_QUICK") == "1"
OUT = Path(os.environ.get("TK_CASADI_TUTORIAL_OUT") or tempfile.mkdtemp(prefix="tutorial_"))
OUT.mkdir(parents=True, exist_ok=True)


def tutorial_dir() -> Path:
    """This file's folder (also when run as a notebook from the repository or docs)."""
    if "__file__" in globals():
        return Path(__file__).resolve().parent
    for cand in (Path.cwd(), Path.cwd() / "docs" / "tutorials"):
        if (cand / "data").is_dir():
            return cand
    raise FileNotFoundError("run this tutorial from the repository or docs/tutorials")


import numpy as np  # noqa: E402

import models  # noqa: E402
from tk_casadi import export as ex  # noqa: E402
from tk_casadi.errors import ExportChecksumError  # noqa: E402
from tk_casadi.gp import GPModel  # noqa: E402

RUN = tutorial_dir() / "data" / "cartpole_pilco_run.json"

# %% [markdown]
# ## 1. Read the run
#
# `read_run` rebuilds the final GP model (training data and hyper-parameters are stored
# with exact JSON numbers) and the policy with its parameters, and remembers the file's
# SHA-256 as the source of the export.

# %%
bundle = ex.read_run(RUN)
if QUICK:
    m = bundle.model
    small = GPModel.from_data(m.inputs[:40], m.targets[:40], m.log_hyp)
    bundle = ex.ExportBundle(bundle.plant, small, bundle.policy, bundle.theta,
                             bundle.source)
print(f"plant {bundle.plant.name}: state {bundle.plant.state_names}, action "
      f"{bundle.plant.action_names} in [{bundle.plant.action_low}, {bundle.plant.action_high}]")
print(f"GP on {bundle.model.n_points} transitions, inputs {bundle.plant.model_input_names}")
print(f"{type(bundle.policy).__name__} with {bundle.policy.n_params} parameters")

# %% [markdown]
# ## 2. Export
#
# Five functions, every name prefixed by the plant: the GP at a known input
# (`gp_predict`) and at a Gaussian input (`gp_moments`, exact moment matching), one step
# of the learned dynamics in state space (`dynamics`), the policy on the raw state
# (`policy`, angles turned into `(sin, cos)` inside) and one closed-loop step of the
# rollout the policy was optimised on (`closed_loop_step`). All are pure MX graphs with
# the data as constants.

# %%
folder = OUT / "cartpole_export"
manifest_path = ex.export(bundle, folder, formats=("casadi", "c"))
manifest = json.loads(manifest_path.read_text())
for name, entry in manifest["functions"].items():
    ins = ", ".join(f"{e['name']}{e['shape']}" for e in entry["inputs"])
    outs = ", ".join(f"{e['name']}{e['shape']}" for e in entry["outputs"])
    print(f"{name}({ins}) -> ({outs})")
print()
for rel, sha in manifest["files"].items():
    print(f"{rel:42s} {(folder / rel).stat().st_size / 1e3:8.0f} kB  sha256 {sha[:12]}...")
print("\nbuild:", manifest["c"]["build"])

# %% [markdown]
# ## 3. Load it back
#
# `load` checks the manifest (format, version, its own checksum, the CasADi version,
# the recorded shapes) and every file's SHA-256 *before* it deserialises anything, then
# that each loaded function has the recorded signature. **Trust model:** a `.casadi` file
# is code-like (deserialising it can load libraries it names); the checksums catch damaged
# or accidentally changed files, not a deliberate attacker who can rewrite the manifest
# as well. Load only exports you made or got from someone you trust.

# %%
loaded = ex.load(folder)
policy_fn = loaded["policy"]
print(policy_fn)
x = np.array([0.1, 0.0, 0.3, -0.5])  # x, x_dot, theta, theta_dot
print("u =", float(policy_fn(x)))

tampered = OUT / "tampered_export"
shutil.rmtree(tampered, ignore_errors=True)
shutil.copytree(folder, tampered)
target = tampered / "casadi" / "cartpole_policy.casadi"
data = bytearray(target.read_bytes())
data[-100] ^= 1
target.write_bytes(bytes(data))
try:
    ex.load(tampered)
except ExportChecksumError as exc:
    print("refused:", exc)

# %% [markdown]
# ## 4. Build and run the C example
#
# The generated `cartpole.c` holds all five functions with CasADi's C API
# (`NAME(arg, res, iw, w, mem)`, work sizes from `NAME_work`); `main.c` is an example
# caller. Without arguments it runs the policy and the learned dynamics at the initial
# mean state; with a function name it reads that function's inputs from standard input
# and prints its outputs, which is how we compare it with Python below.

# %%
cdir = folder / manifest["c"]["build_directory"]
if shutil.which("gcc") is None:
    raise SystemExit("this tutorial needs gcc")
subprocess.run(manifest["c"]["build"], shell=True, cwd=cdir, check=True)
exe = cdir / "cartpole_example"
print(subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout)


def c_call(name: str, *args: np.ndarray) -> list[np.ndarray]:
    """Evaluate an exported function through the compiled example (column-major I/O)."""
    text = " ".join(f"{v:.17g}" for a in args for v in np.ravel(a, order="F"))
    out = subprocess.run([str(exe), name], input=text, capture_output=True, text=True,
                         check=True).stdout
    return [np.array(line.split(), dtype=float) for line in out.strip().splitlines()]


# %% [markdown]
# ## 5. C against Python
#
# On random states the compiled policy and the compiled moment matching agree with the
# loaded Python functions to 1e-10 (in practice to the last bit: it is the same
# arithmetic).

# %%
rng = np.random.default_rng(0)
worst = {"cartpole_policy": 0.0, "cartpole_gp_moments": 0.0}
for _ in range(5 if QUICK else 50):
    xs = rng.standard_normal(4) * [0.5, 1.0, 2.0, 3.0]
    (u_c,) = c_call("cartpole_policy", xs)
    worst["cartpole_policy"] = max(worst["cartpole_policy"],
                                   float(np.abs(u_c - np.array(policy_fn(xs)).ravel()).max()))
    d = bundle.model.input_dim
    m_in = np.concatenate([rng.standard_normal(d - 1) * 0.5, [rng.uniform(-1, 1)]])
    A = rng.standard_normal((d, d))
    s_in = 0.01 * A @ A.T
    got = c_call("cartpole_gp_moments", m_in, s_in)
    want = loaded["gp_moments"](m_in, s_in)
    for g, w in zip(got, want, strict=True):
        worst["cartpole_gp_moments"] = max(worst["cartpole_gp_moments"],
                                           float(np.abs(g - np.ravel(np.array(w),
                                                                     order="F")).max()))
print("largest |C - Python|:", worst)
assert max(worst.values()) <= 1e-10

# %% [markdown]
# ## 6. The C policy in the loop
#
# The compiled policy drives the dm-control cart-pole for one episode (one process call
# per step, which is slow but shows the data path); the same episode with the Python
# policy follows exactly the same trajectory.

# %%
plant = models.load(bundle.plant.name, **bundle.plant.params)


def episode(controller, seed: int) -> tuple[np.ndarray, float]:
    rng = np.random.default_rng(seed)
    x = plant.reset(rng)
    states, reward = [x], 0.0
    for _ in range(plant.episode_steps):
        x = plant.step(controller(x))
        states.append(x)
        reward += plant.reward(x)
    return np.array(states), reward


steps = plant.episode_steps
X_c, R_c = episode(lambda x: c_call("cartpole_policy", x)[0], seed=1)
X_py, R_py = episode(lambda x: np.array(policy_fn(x)).ravel(), seed=1)
print(f"reward over {steps} steps: C policy {R_c:.2f}, Python policy {R_py:.2f}; "
      f"largest state difference {np.abs(X_c - X_py).max():.1e}")
assert np.abs(X_c - X_py).max() <= 1e-8
