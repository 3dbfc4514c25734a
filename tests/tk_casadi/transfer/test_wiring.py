"""What every transfer row hands the learner, and the mutants these checks must notice.

For each row of :data:`~tk_casadi.transfer.algorithms.ALGORITHMS` the learner's GP fit is
intercepted (``tk_casadi.learner.fit_gp``): the training inputs and targets and the
starting hyper-parameters of each episode's fit are compared with a recomputation made in
this file from the row's definition (the table of ``tk_casadi.transfer.algorithms``,
restated below as :data:`ROWS`), the real transitions the episodes recorded, and the
source artefact. The recomputation uses the building blocks, never the row's hook: the
filters, :func:`generate_prototypes` and :func:`fit_gp`, whose own numbers are checked in
``test_filters.py`` and ``test_prototypes.py``; the naive filter's ranking is recomputed by
brute force.

Set-up: the tiny cart-pole source (m = 16 rows), a heavier-pole target, 4-step target
episodes and two controlled episodes, so that the rows replace ``m - n_real`` = 12, then
8 source rows, and the second fit shows the hyper-parameter start of a later episode
(the warm start, or the source's for QTL). The same computation run twice gives the same
bits, so the comparisons are exact.

``test_the_wiring_checks_notice_mutants`` applies one mutant per row (issue 21, item 12:
prototypes swapped for the raw source targets, QTL without the source's hyper-parameters,
and one more per row) and expects :func:`check_row` to fail.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest

import models
import tk_casadi.learner as learner_module
from tk_casadi.gp import fit_gp
from tk_casadi.learner import TrainingData
from tk_casadi.plant import augment_angles
from tk_casadi.transfer import algorithms
from tk_casadi.transfer.algorithms import ALGORITHMS
from tk_casadi.transfer.filters import lazaric_filter
from tk_casadi.transfer.prototypes import generate_prototypes
from tk_casadi.transfer.runner import run_transfer, target_options

EPISODES = 2
EPISODE_STEPS = 4
SEED = 3

#: every row as the module table of tk_casadi.transfer.algorithms defines it:
#: (what is added to the real rows, filter, reading, first episode runs the source policy)
ROWS = {
    "pilco": ("nothing", None, None, False),
    "qtl": ("nothing", None, None, True),
    "transfer_all": ("source rows", None, None, True),
    "simple_filter": ("filtered rows", "naive", None, True),
    "lazaric_filter": ("filtered rows", "lazaric", None, True),
    "tk_all": ("prototypes", "all", "paper", True),
    "tk_simple": ("prototypes", "naive", "paper", True),
    "tk_laza": ("prototypes", "lazaric", "paper", True),
    "tk_all_residual": ("prototypes", "all", "residual", True),
    "tk_simple_residual": ("prototypes", "naive", "residual", True),
    "tk_laza_residual": ("prototypes", "lazaric", "residual", True),
    "tk_simple_weighted": ("weighted prototypes", "naive", "residual", True),
    "tk_laza_weighted": ("weighted prototypes", "lazaric", "residual", True),
}


class _Enough(Exception):
    """Raised by the spy after the last fit of interest (the rest of the run is not needed)."""


@dataclass
class Fit:
    """One call of the learner's GP fit."""

    inputs: np.ndarray
    targets: np.ndarray
    init_log_hyp: np.ndarray | None
    fitted_log_hyp: np.ndarray
    row_noise: np.ndarray | None


@pytest.fixture(scope="module")
def target():
    return models.load("cartpole_symbolic", pole_mass=1.0)


def naive_scale(source) -> np.ndarray:
    """The naive filter's column scale in these runs: the source inputs' std (so that
    dropping it changes which rows are farthest; checked below)."""
    return source.inputs.std(axis=0)


def observe(monkeypatch, plant, source, name: str, seed: int = SEED):
    """Run ``name`` until its last fit of interest; the fits and the episode records."""
    fits: list[Fit] = []
    records = []
    real_fit = learner_module.fit_gp

    def spy(inputs, targets, options=None, init_log_hyp=None, row_noise=None):
        model = real_fit(inputs, targets, options, init_log_hyp=init_log_hyp,
                         row_noise=row_noise)
        fits.append(Fit(np.array(inputs), np.array(targets),
                        None if init_log_hyp is None else np.array(init_log_hyp),
                        np.array(model.log_hyp),
                        None if row_noise is None else np.array(row_noise)))
        if len(fits) == EPISODES:
            raise _Enough
        return model

    monkeypatch.setattr(learner_module, "fit_gp", spy)
    opts = dataclasses.replace(target_options(source, EPISODES), episode_steps=EPISODE_STEPS)
    with pytest.raises(_Enough):
        run_transfer(plant, source, name, EPISODES, seed, options=opts,
                     on_episode=records.append, scale=naive_scale(source))
    monkeypatch.setattr(learner_module, "fit_gp", real_fit)
    return fits, records, opts


def real_rows(plant, source, records) -> tuple[np.ndarray, np.ndarray]:
    """Model inputs ``[z(x_t)[model_inputs], u_t]`` and deltas of the recorded episodes."""
    ins, outs = [], []
    for rec in records:
        X, U = np.asarray(rec.states), np.asarray(rec.actions)
        Z = augment_angles(X[:-1], plant.angle_indices)[:, list(source.model_inputs)]
        ins.append(np.hstack([Z, U]))
        outs.append(X[1:] - X[:-1])
    return np.vstack(ins), np.vstack(outs)


def farthest_rows(S, T, k, scale) -> np.ndarray:
    """The naive filter by brute force: the k source rows farthest from every target row
    (descending distance, ties to the lower index)."""
    d = np.sqrt((((S[:, None, :] - T[None, :, :]) / scale) ** 2).sum(-1)).min(axis=1)
    return np.lexsort((np.arange(len(S)), -d))[:k]


def expected_extra(name, source, Xr, Yr, state: dict):
    """The rows ``name`` adds to the real rows ``(Xr, Yr)`` and their own noise variances
    (None: an ordinary fit) (``state`` carries the Lazaric generator and ``f_source`` from
    one episode to the next, as a run does)."""
    kind, filt, reading, _ = ROWS[name]
    S, YS, m = source.inputs, source.targets, source.m
    none = np.zeros((0, S.shape[1])), np.zeros((0, YS.shape[1])), None
    if kind == "nothing":
        return none
    if kind == "source rows":
        return S, YS, None
    k = m if filt == "all" else max(m - len(Xr), 0)
    if k == 0:
        return none
    if kind == "filtered rows":
        idx = (farthest_rows(S, Xr, k, naive_scale(source)) if filt == "naive"
               else lazaric_filter(S, YS, Xr, Yr, k, state["rng"]))
        return S[idx], YS[idx], None
    if "f_source" not in state:  # fitted once per run, from the source's hyper-parameters
        state["f_source"] = fit_gp(S, YS, state["gp"], init_log_hyp=source.log_hyp)
    P = generate_prototypes(S, YS, Xr, Yr, None if filt == "all" else k, filter=filt,
                            rng=state["rng"], gp_options=state["gp"], reading=reading,
                            f_source=state["f_source"], scale=naive_scale(source))
    if kind == "weighted prototypes":  # the prototypes' own variances, 0 for real rows
        return P.inputs, P.targets, np.vstack([np.zeros_like(Yr), P.variances])
    return P.inputs, P.targets, None


def check_row(monkeypatch, plant, source, name: str, seed: int = SEED) -> None:
    """Every fit of row ``name`` got the training set and the start its definition gives."""
    fits, records, opts = observe(monkeypatch, plant, source, name, seed)
    kind, _, _, source_policy = ROWS[name]
    assert len(fits) == EPISODES and len(records) == EPISODES
    first = records[0]
    if source_policy:  # the first target episode runs the source policy
        assert first.kind == "given-policy"
        policy = source.policy()
        Z = augment_angles(first.states[:-1], plant.angle_indices)[:, list(source.model_inputs)]
        actions = [plant.clip_action(policy.action(source.theta, z)) for z in Z]
        np.testing.assert_array_equal(first.actions, np.array(actions))
    else:
        assert first.kind == "random"
    state = {"rng": np.random.default_rng([seed, 1]), "gp": opts.gp}
    synthetic = []
    for t, fit in enumerate(fits):
        Xr, Yr = real_rows(plant, source, records[:t + 1])
        assert len(Xr) == (t + 1) * EPISODE_STEPS
        Xe, Ye, Re = expected_extra(name, source, Xr, Yr, state)
        np.testing.assert_array_equal(fit.inputs, np.vstack([Xr, Xe]), err_msg=f"fit {t + 1}")
        np.testing.assert_array_equal(fit.targets, np.vstack([Yr, Ye]),
                                      err_msg=f"fit {t + 1}")
        if Re is None:
            assert fit.row_noise is None, f"{name}: fit {t + 1} got row noise"
        else:
            assert fit.row_noise is not None, f"{name}: fit {t + 1} got no row noise"
            np.testing.assert_array_equal(fit.row_noise, Re, err_msg=f"fit {t + 1}")
        synthetic.append(len(Xe))
        if name == "qtl":  # every fit starts from the source model's hyper-parameters
            np.testing.assert_array_equal(fit.init_log_hyp, source.log_hyp)
        elif t == 0:  # PILCO's initialisation
            assert fit.init_log_hyp is None, f"{name}: the first fit got a start"
        else:  # the warm start: the previous episode's model
            np.testing.assert_array_equal(fit.init_log_hyp, fits[t - 1].fitted_log_hyp)
    # the record of the first controlled episode counts the rows its model had
    assert (records[1].n_real, records[1].n_prototypes) == (EPISODE_STEPS, synthetic[0])


def test_rows_are_all_specified():
    # every single-source row; the multi-source rows (several sources) are checked in
    # test_multi.py against their own recomputation
    assert set(ROWS) == {n for n, a in ALGORITHMS.items() if not a.multi_source}
    for name, (_, filt, reading, source_policy) in ROWS.items():
        a = ALGORITHMS[name]
        assert (a.filter, a.reading, a.source_policy) == (filt, reading, source_policy)
        assert a.weighted == (ROWS[name][0] == "weighted prototypes")


@pytest.mark.parametrize("name", list(ROWS))
def test_each_row_hands_the_learner_its_training_set_and_start(name, monkeypatch, target,
                                                               tiny_source):
    check_row(monkeypatch, target, tiny_source, name)


# ------------------------------------------------------------------------------- mutants
def _raw_source_targets(monkeypatch):
    """PrototypeSet hands over the source rows' own targets instead of the prototypes."""
    real = algorithms.generate_prototypes

    def raw(S, YS, *args, **kw):
        P = real(S, YS, *args, **kw)
        return dataclasses.replace(P, targets=np.asarray(YS)[P.source_indices])

    monkeypatch.setattr(algorithms, "generate_prototypes", raw)


def _qtl_without_start(monkeypatch):
    """QTLSet drops init_log_hyp."""
    monkeypatch.setattr(algorithms.QTLSet, "__call__",
                        lambda self, inputs, targets, episode: TrainingData(inputs, targets))


def _pilco_with_source_start(monkeypatch):
    """PILCO's fits start from the source's hyper-parameters (QTL's hook on PILCO's row)."""
    real = algorithms.Algorithm.training_set

    def hook(self, source, rng, gp_options=None, scale=None):
        if self.kind == "pilco":
            return algorithms.QTLSet(algorithms.as_sources(source)[0].log_hyp)
        return real(self, source, rng, gp_options, scale)

    monkeypatch.setattr(algorithms.Algorithm, "training_set", hook)


def _transfer_all_drops_a_row(monkeypatch):
    """Transfer-all loses the last source row."""
    monkeypatch.setattr(algorithms.SourceRowsSet, "__call__",
                        lambda self, i, t, e: algorithms._stack(i, t, self.X[:-1], self.Y[:-1]))


def _naive_without_scale(monkeypatch):
    """The simple filter's hook ignores the column scale."""
    real = algorithms.naive_filter
    monkeypatch.setattr(algorithms, "naive_filter", lambda S, T, k, scale=None: real(S, T, k))


def _row(name: str, **changes):
    def mutate(monkeypatch):
        monkeypatch.setitem(algorithms.ALGORITHMS, name,
                            dataclasses.replace(ALGORITHMS[name], **changes))
    mutate.__doc__ = f"{name} registered with {changes}"
    return mutate


def _source_model_from_scratch(monkeypatch):
    """PrototypeSet fits f_source from PILCO's initialisation, not the source's
    hyper-parameters."""
    real = algorithms.PrototypeSet.__init__

    def init(self, *args, **kw):
        real(self, *args, **kw)
        self.source_log_hyp = None

    monkeypatch.setattr(algorithms.PrototypeSet, "__init__", init)


def _flat_prototype_weights(monkeypatch):
    """The weighted hook gives every prototype the same (mean) variance, not its own."""
    real = algorithms.PrototypeSet.__call__

    def call(self, inputs, targets, episode):
        data = real(self, inputs, targets, episode)
        if data.row_noise is None:
            return data
        R = data.row_noise.copy()
        R[len(inputs):] = R[len(inputs):].mean(axis=0)
        return dataclasses.replace(data, row_noise=R)

    monkeypatch.setattr(algorithms.PrototypeSet, "__call__", call)


def _schedule_never_shrinks(monkeypatch):
    """The hooks keep m synthetic rows whatever the real rows (no ``m - n_real``)."""
    monkeypatch.setattr(algorithms, "prototype_count", lambda m, n_real: m)


MUTANTS = {
    "pilco": _pilco_with_source_start,
    "qtl": _qtl_without_start,
    "transfer_all": _transfer_all_drops_a_row,
    "simple_filter": _naive_without_scale,
    "lazaric_filter": _row("lazaric_filter", filter="naive"),
    "tk_all": _row("tk_all", reading="residual"),
    "tk_simple": _raw_source_targets,
    "tk_laza": _source_model_from_scratch,
    "tk_all_residual": _raw_source_targets,
    "tk_simple_residual": _row("tk_simple_residual", reading="paper"),
    "tk_laza_residual": _schedule_never_shrinks,
    "tk_simple_weighted": _row("tk_simple_weighted", weighted=False),
    "tk_laza_weighted": _flat_prototype_weights,
}


def test_every_row_has_a_mutant():
    assert set(MUTANTS) == set(ROWS)


@pytest.mark.parametrize("name", list(MUTANTS))
def test_the_wiring_checks_notice_mutants(name, monkeypatch, target, tiny_source):
    MUTANTS[name](monkeypatch)
    with pytest.raises(AssertionError):
        check_row(monkeypatch, target, tiny_source, name)
