"""Tolerances from a measured rounding floor.

Two evaluations of the same closed form (the library against a NumPy reference, the
compiled routines against pure MX, one build against another) differ by rounding only,
and by how much depends on the CPU, the build target (vector width, FMA) and the
conditioning of the problem: a fixed ``rtol`` tuned on one machine fails on the next.
Instead the tests measure the **rounding floor** of the reference itself, how far its
outputs move when nothing but rounding changes:

* every input is moved by one unit in the last place, up or down at random
  (:func:`ulp_noise`), which also rounds every intermediate result differently;
* where the reference sums over training points, those are put in another order
  (:func:`permute_data`).

:func:`measure_floor` takes the largest change of each output over :data:`TRIALS` such
variants (at least one ulp of the output's largest entry), and :func:`assert_within_floor`
allows :data:`MULTIPLE` times that floor. The multiple covers what a variant of the
reference does not reproduce: ``-ffast-math`` reassociation, libmvec's ``exp`` (up to 4
ulp instead of glibc's < 1), FMA contraction and the few-sample estimate of the floor
itself. A formula error moves a result by far more: a relative change of 1e-6 in one
model weight already exceeds the tolerances of every test that uses this module
(checked for each file when the tolerances were introduced; see docs/developing.md).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence

import numpy as np

#: double-precision machine epsilon (2.2e-16)
EPS = float(np.finfo(float).eps)
#: variants of the reference per floor
TRIALS = 3
#: tolerance = MULTIPLE x floor
MULTIPLE = 100.0


def ulp_noise(a, rng: np.random.Generator, ulps: int = 1) -> np.ndarray:
    """``a`` with each non-zero entry moved by ``ulps`` units in the last place, up or down
    at random (zeros stay zero). A matrix (or a stack of them) that is exactly symmetric
    stays symmetric: covariances and ``iK`` must."""
    a = np.asarray(a, dtype=float)
    sign = rng.choice([-1.0, 1.0], size=a.shape)
    if a.ndim >= 2 and a.shape[-1] == a.shape[-2] and np.array_equal(a, np.swapaxes(a, -1, -2)):
        sign = np.triu(sign) + np.swapaxes(np.triu(sign, 1), -1, -2)
    return np.where(a != 0, a + ulps * sign * np.spacing(np.abs(a)), a)


def perturbed(value, rng: np.random.Generator):
    """``value`` with every float in it moved by an ulp (:func:`ulp_noise`): float arrays
    and Python floats, inside lists, tuples and dicts too; integers, integer arrays,
    strings and other objects are returned as they are."""
    if isinstance(value, (list, tuple)):
        return type(value)(perturbed(v, rng) for v in value)
    if isinstance(value, dict):
        return {k: perturbed(v, rng) for k, v in value.items()}
    if isinstance(value, (float, np.floating)):
        return float(ulp_noise(value, rng))
    if isinstance(value, np.ndarray) and value.dtype.kind == "f":
        return ulp_noise(value, rng)
    return value


def permute_data(data, rng: np.random.Generator):
    """A :class:`~tk_casadi.rollout.DynamicsData` with its training points (rows of
    ``inputs`` and ``beta``, rows and columns of ``iK``) in a random order: the same GP,
    whose sums over points run in another order."""
    from tk_casadi.rollout import DynamicsData

    p = rng.permutation(data.inputs.shape[0])
    iK = None if data.iK is None else np.asarray(data.iK)[:, p][:, :, p]
    return DynamicsData(inputs=np.asarray(data.inputs)[p], beta=np.asarray(data.beta)[p],
                        iK=iK, log_hyp=data.log_hyp)


def noisy_data(data, rng: np.random.Generator):
    """A :class:`~tk_casadi.rollout.DynamicsData` whose numbers (inputs, beta, iK) are
    moved by an ulp (:func:`ulp_noise`)."""
    from tk_casadi.rollout import DynamicsData

    return DynamicsData(inputs=ulp_noise(data.inputs, rng), beta=ulp_noise(data.beta, rng),
                        iK=None if data.iK is None else ulp_noise(data.iK, rng),
                        log_hyp=data.log_hyp)


def _outputs(value) -> list[np.ndarray]:
    if isinstance(value, (tuple, list)):
        return [np.asarray(v, dtype=float) for v in value]
    return [np.asarray(value, dtype=float)]


def measure_floor(evaluate: Callable[[np.random.Generator | None], object],
                  trials: int = TRIALS, seed: int = 0) -> list[float]:
    """The rounding floor of each output of ``evaluate``.

    ``evaluate(None)`` computes the nominal outputs (an array or a sequence of arrays);
    ``evaluate(rng)`` the same computation on inputs perturbed with ``rng`` (by
    :func:`ulp_noise`, :func:`permute_data`, ...). Returns, per output, the largest
    absolute change over ``trials`` variants, and at least ``EPS`` times the output's
    largest entry.
    """
    nominal = _outputs(evaluate(None))
    floors = [EPS * float(np.max(np.abs(v), initial=0.0)) for v in nominal]
    for t in range(trials):
        variant = _outputs(evaluate(np.random.default_rng([seed, t])))
        for i, (v, n) in enumerate(zip(variant, nominal, strict=True)):
            floors[i] = max(floors[i], float(np.max(np.abs(v - n), initial=0.0)))
    return floors


def floor_of(fn: Callable, *args, trials: int = TRIALS, seed: int = 0, **kwargs) -> list[float]:
    """:func:`measure_floor` of ``fn(*args, **kwargs)`` with every float argument moved by
    an ulp (:func:`perturbed`) in each variant."""
    def evaluate(rng):
        if rng is None:
            return fn(*args, **kwargs)
        return fn(*perturbed(args, rng), **perturbed(kwargs, rng))

    return measure_floor(evaluate, trials, seed)


def deviation(actual, expected) -> float:
    """Largest absolute difference between two arrays of the same shape."""
    actual, expected = np.asarray(actual, float), np.asarray(expected, float)
    assert actual.shape == expected.shape, (actual.shape, expected.shape)
    return float(np.max(np.abs(actual - expected), initial=0.0))


def _log(what: str, dev: float, floor: float, scale: float) -> None:
    """Append the comparison to ``$TK_CASADI_FLOOR_LOG`` (JSON lines), if set: how the
    floors and the deviations of the builds compare (docs/developing.md)."""
    path = os.environ.get("TK_CASADI_FLOOR_LOG")
    if not path:
        return
    test = os.environ.get("PYTEST_CURRENT_TEST", "").split(" ")[0]
    with open(path, "a") as fh:
        fh.write(json.dumps({"test": test, "what": what, "deviation": dev, "floor": floor,
                             "scale": scale, "ratio": _ratio(dev, floor)}) + "\n")


def _ratio(dev: float, floor: float) -> float:
    """``dev / floor``; a floor is 0 only for outputs that are exactly 0 in every variant."""
    return dev / floor if floor > 0 else (0.0 if dev == 0 else float("inf"))


def assert_within_floor(actual, expected, floor: float, multiple: float = MULTIPLE,
                        what: str = "") -> None:
    """``max |actual - expected| <= multiple * floor``, with the ratio in the message."""
    dev = deviation(actual, expected)
    _log(what, dev, floor, float(np.max(np.abs(np.asarray(expected, float)), initial=0.0)))
    assert np.all(np.isfinite(np.asarray(actual, float))), f"{what}: non-finite {actual}"
    assert dev <= multiple * floor, (
        f"{what}: off by {dev:.3g}, {_ratio(dev, floor):.3g} x the rounding floor {floor:.3g} "
        f"(allowed {multiple:g} x)")


def assert_all_within_floor(actual: Sequence, expected: Sequence, floors: Sequence[float],
                            multiple: float = MULTIPLE, what: str = "") -> None:
    """:func:`assert_within_floor` output by output."""
    assert len(actual) == len(expected) == len(floors)
    for i, (a, e, f) in enumerate(zip(actual, expected, floors, strict=True)):
        assert_within_floor(a, e, f, multiple, f"{what}[{i}]")


def floor_with_data(fn: Callable, data, *args, trials: int = TRIALS, seed: int = 0,
                    **kwargs) -> list[float]:
    """:func:`floor_of` for ``fn(data, *args, **kwargs)`` with a GP's
    :class:`~tk_casadi.rollout.DynamicsData` first: each variant also puts the training
    points in another order (:func:`permute_data`) and moves their numbers by an ulp
    (:func:`noisy_data`)."""
    def evaluate(rng):
        if rng is None:
            return fn(data, *args, **kwargs)
        return fn(noisy_data(permute_data(data, rng), rng), *perturbed(args, rng),
                  **perturbed(kwargs, rng))

    return measure_floor(evaluate, trials, seed)


def assert_agree(library: Callable, reference: Callable, *args, what: str = "") -> None:
    """``library(*args)`` equals ``reference(*args)`` output by output, within the multiple
    of the larger of the two rounding floors: two different computations, each with its
    own rounding (both are measured with :func:`floor_of`)."""
    got, want = _outputs_list(library(*args)), _outputs_list(reference(*args))
    floors = [max(a, b) for a, b in zip(floor_of(library, *args), floor_of(reference, *args),
                                        strict=True)]
    assert_all_within_floor(got, want, floors, what=what)


def _outputs_list(value) -> list:
    return list(value) if isinstance(value, (tuple, list)) else [value]
