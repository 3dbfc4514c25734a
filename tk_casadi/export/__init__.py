"""Symbolic export: a learned dynamics model and policy as CasADi files or C code.

A learned controller is only useful outside Python if it can leave Python. This module
writes the GP dynamics model and the policy of a run as **named** ``casadi.Function``
objects (inputs and outputs named, every name prefixed by the plant's name), either as
``.casadi`` files (``Function.save``; any CasADi program loads them) or as C code
(CasADi's code generator, with a header, an example ``main.c`` and the one-line build
command), together with a JSON manifest. For a plant ``p`` the Functions are:

``p_gp_predict``  ``(x[d]) -> (mean[D], var[D])``
    the GP at a known model input ``x = [z(state)[model_inputs], action]``: mean and
    latent variance (observation noise excluded) of the state change.
``p_gp_moments``  ``(m[d], s[d, d]) -> (M[D], S[D, D], V[d, D])``
    exact moment matching at an uncertain model input ``N(m, s)`` (PILCO ``gp0``):
    mean, covariance and ``inv(s) cov[input, change]`` of the state change.
``p_dynamics``  ``(x[D], u[F]) -> (mean[D], var[D])``
    the next state at a known state and action: ``x + mean`` of the GP (angles turned
    into their ``(sin, cos)`` pairs inside) and the latent variance.
``p_policy``  ``(x[D]) -> u[F]``
    the squashed policy action at a state (parameters embedded as constants).
``p_closed_loop_step``  ``(m[D], s[D, D]) -> (m_next[D], s_next[D, D], r_next)``
    one step of the closed-loop rollout the policy was optimised on: the state
    distribution ``N(m, s)`` through policy and GP by moment matching, and the expected
    reward at the next state.

Every Function is a pure MX graph with the data as constants: it references no compiled
routine (the rollout's ``use_kernel=False`` path), so it serialises, loads and
code-generates anywhere.

Folder layout (``export(bundle, DIR, formats)``)::

    DIR/manifest.json                  what is in the folder (below)
    DIR/casadi/<p>_<function>.casadi   format "casadi": one file per Function
    DIR/c/<p>.c, DIR/c/<p>.h           format "c": all Functions in one C file
    DIR/c/main.c                       an example caller (also a generic evaluator)

The manifest records the format and its version, each Function's inputs and outputs
(name, shape, meaning), the plant (state and action names, action bounds, time step,
angle indices, model-input names, physical parameters), the model and policy sizes, the
versions of tk_casadi, CasADi, NumPy and Python, the source run, the SHA-256 of every
file, the C build command, and a SHA-256 of its own content (``manifest_sha256``).

Loading and trust
-----------------
:func:`load` checks the manifest (format, version, its own checksum, the CasADi version,
the shapes it records) and the SHA-256 of every file **before** it deserialises
anything, and afterwards that every Function has the recorded name and signature; each
problem raises an :class:`~tk_casadi.errors.ExportError` subclass naming the file.

A ``.casadi`` file is code-like: deserialising one may load shared libraries or run
code-generation plugins it names. The checksums detect damaged, truncated or
accidentally altered files; they do **not** protect against someone who can rewrite the
folder (they can rewrite the manifest too). Load only exports you made yourself or
received from someone you trust, as you would a Python file.
"""


from tk_casadi.export.bundle import (
    FORMAT,
    FORMAT_VERSION,
    FORMATS,
    MANIFEST,  # noqa: F401
    ExportBundle,
    PlantInfo,
    read_run,
    run_record,
)
from tk_casadi.export.c_code import _c_header_problem, _c_source_problem  # noqa: F401 (tests)
from tk_casadi.export.functions import ExportedFunction, build_functions, check_pure
from tk_casadi.export.loading import LoadedExport, load, verify
from tk_casadi.export.writing import export

__all__ = [
    "FORMAT",
    "FORMATS",
    "FORMAT_VERSION",
    "ExportBundle",
    "ExportedFunction",
    "LoadedExport",
    "PlantInfo",
    "build_functions",
    "check_pure",
    "export",
    "load",
    "read_run",
    "run_record",
    "verify",
]
