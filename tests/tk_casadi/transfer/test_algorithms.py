"""The algorithm registry, the prototype schedule, and CI-size runs of every algorithm."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import models
from tk_casadi.transfer.algorithms import (
    ALGORITHMS,
    PAPER_ROWS,
    FilteredSourceSet,
    PrototypeSet,
    get_algorithm,
    prototype_count,
)
from tk_casadi.transfer.runner import (
    TransferRun,
    check_compatible,
    run_transfer,
    target_options,
)


def test_registry_names_the_paper_rows_and_the_variants():
    assert list(PAPER_ROWS) == ["pilco", "qtl", "transfer_all", "simple_filter",
                                "lazaric_filter", "tk_all", "tk_simple", "tk_laza"]
    assert set(PAPER_ROWS) < set(ALGORITHMS)
    assert {"tk_all_residual", "tk_simple_residual", "tk_laza_residual",
            "tk_simple_weighted", "tk_laza_weighted"} <= set(ALGORITHMS)
    for name, algo in ALGORITHMS.items():
        assert algo.name == name and algo.source_policy == (name != "pilco")
        if name.startswith("tk_multi_"):  # several sources: the residual reading only
            assert algo.multi_source and algo.reading == "residual" and algo.rule
        elif name.endswith("_weighted"):  # residual reading, prototype rows weighted
            assert algo.reading == "residual" and algo.weighted and algo.kind == "prototypes"
        elif name.startswith("tk_"):
            assert algo.reading == ("residual" if name.endswith("_residual") else "paper")
            assert not algo.weighted
    with pytest.raises(ValueError, match="registered"):
        get_algorithm("tk_best")


def test_schedule_keeps_m_rows_and_reaches_zero_prototypes_on_time():
    m, n = 240, 40  # the shipped cart-pole source: 6 episodes of 40 steps
    counts = [prototype_count(m, t * n) for t in range(1, 9)]
    assert counts == [200, 160, 120, 80, 40, 0, 0, 0]
    assert all(c + t * n == m for t, c in enumerate(counts, 1) if t * n <= m)
    assert prototype_count(285, 17) == 268  # the paper's cart-pole: m - n
    with pytest.raises(ValueError):
        prototype_count(-1, 3)


def _data(rng, n, offset=0.0):
    X = rng.uniform(-2, 2, size=(n, 2))
    return X, np.column_stack([np.sin(X[:, 0]), X[:, 1] ** 2 / 4]) + offset


@pytest.mark.parametrize("make", [
    lambda XS, YS: FilteredSourceSet(XS, YS, "naive", np.random.default_rng(0)),
    lambda XS, YS: FilteredSourceSet(XS, YS, "lazaric", np.random.default_rng(0)),
    lambda XS, YS: PrototypeSet(XS, YS, "naive", "paper", np.random.default_rng(0)),
    lambda XS, YS: PrototypeSet(XS, YS, "lazaric", "residual", np.random.default_rng(0)),
])
def test_hooks_keep_m_rows_until_the_real_rows_replace_them(make):
    rng = np.random.default_rng(1)
    XS, YS = _data(rng, 60)
    hook = make(XS, YS)
    Xr, Yr = _data(rng, 100, offset=0.1)
    for t in range(1, 6):
        n_real = 20 * t
        data = hook(Xr[:n_real], Yr[:n_real], t)
        assert len(data.inputs) == max(60, n_real)
        assert data.n_prototypes == max(60 - n_real, 0)
        np.testing.assert_array_equal(data.inputs[:n_real], Xr[:n_real])  # real rows first
        np.testing.assert_array_equal(data.targets[:n_real], Yr[:n_real])
    if isinstance(hook, PrototypeSet):
        first = hook.f_source
        hook(Xr[:20], Yr[:20], 1)
        assert hook.f_source is first  # fitted once per run
        assert [h["k"] for h in hook.history[:5]] == [40, 20, 0, 0, 0]


def test_tk_all_transforms_every_source_row():
    rng = np.random.default_rng(2)
    XS, YS = _data(rng, 30)
    hook = PrototypeSet(XS, YS, "all", "residual", np.random.default_rng(0))
    Xr, Yr = _data(rng, 50)
    data = hook(Xr, Yr, 2)
    assert len(data.inputs) == 80 and data.n_prototypes == 30
    np.testing.assert_array_equal(data.inputs[50:], XS)


@pytest.fixture(scope="module")
def target():
    return models.load("cartpole_symbolic", pole_mass=1.0)


@pytest.mark.parametrize("name", list(ALGORITHMS))
def test_every_algorithm_runs_on_the_learner_at_ci_size(name, target, tiny_source):
    run = run_transfer(target, tiny_source, name, episodes=1, seed=3)
    assert len(run.rewards) == 2
    for reward, rec in zip(run.rewards, run.log.records, strict=True):
        X, U = rec.states, rec.actions
        # the episode ran on the target plant: each state is its step from the one before
        steps = [np.asarray(target.step_function(x, u)).reshape(-1)
                 for x, u in zip(X[:-1], U, strict=True)]
        np.testing.assert_array_equal(X[1:], np.array(steps))
        # and its reward is the target's saturating reward summed over x_1 .. x_T
        assert reward == pytest.approx(sum(target.reward(x) for x in X[1:]), rel=1e-12)
    first, second = run.episodes
    assert first["kind"] == ("random" if name == "pilco" else "given-policy")
    m, n = tiny_source.m, 8
    expect_synth = {"pilco": 0, "qtl": 0, "transfer_all": m, "tk_all": m,
                    "tk_all_residual": m}.get(name, m - n)
    assert (second["n_real"], second["n_prototypes"]) == (n, expect_synth)
    # the in-memory log: the final model was fitted on exactly that training set
    assert run.log.model.n_points == n + expect_synth
    assert run.log.theta.tolist() == run.theta
    assert TransferRun.from_dict(run.to_dict()).log is None
    assert run.config["options"]["n_basis"] == tiny_source.n_basis
    assert run.config["options"]["search"]["max_iter"] == 3
    R, P, T = run.rpt
    assert R == pytest.approx(sum(run.rewards))


def test_runs_are_reproducible_and_seeds_matter(target, tiny_source):
    a = run_transfer(target, tiny_source, "tk_laza", episodes=1, seed=5)
    b = run_transfer(target, tiny_source, "tk_laza", episodes=1, seed=5)
    c = run_transfer(target, tiny_source, "tk_laza", episodes=1, seed=6)
    assert a.rewards == b.rewards and a.theta == b.theta
    assert a.rewards != c.rewards


def test_the_target_must_fit_the_source(tiny_source):
    check_compatible(models.load("cartpole_symbolic", pole_mass=2.0), tiny_source)
    with pytest.raises(ValueError, match="does not fit"):
        check_compatible(models.load("mountain_car"), tiny_source)
    opts = target_options(tiny_source, 4, max_iter=7)
    assert opts.episodes == 4 and opts.search.max_iter == 7 and opts.n_basis == 4
    assert dataclasses.replace(opts, episodes=1).gp == tiny_source.options().gp


def test_a_run_carries_its_reward_scale_success_flags_and_l(target, tiny_source):
    """R, P, T on the target's scale (8-step episodes: at most 8; the cart-pole's success
    level); L and the flags from the real episodes; both survive the record."""
    from tk_casadi.transfer.metrics import RPT, rpt

    run = run_transfer(target, tiny_source, "tk_simple", episodes=2, seed=3)
    steps = 8
    crit = target.success_criterion
    assert run.scale == {"max_reward": 8.0,
                         "success_reward": crit.least_reward(target, steps)}
    assert run.rpt == rpt(run.rewards, **run.scale)
    assert run.success == [crit.met(target, r.states) for r in run.log.records]
    assert run.L_known and run.L is None and run.success == [False] * 3  # 8 steps: no
    assert run.config["success_criterion"] == crit.description
    back = TransferRun.from_dict(run.to_dict())
    assert (back.rpt, back.scale, back.success, back.L) == (run.rpt, run.scale,
                                                            run.success, run.L)
    # L from the flags: every episode from the third on met the criterion
    flagged = dataclasses.replace(back, success=[False, True, False, True, True])
    assert flagged.L == 4 and flagged.to_dict()["L"] == 4
    # T settled at a failure: converged, but not all of the last three did the task
    level = run.scale["success_reward"]
    high = dataclasses.replace(flagged, rpt=RPT(100.0, 7.9, 3, level),   # P above 7.38
                               success=[False, False, True, True, True])
    assert not high.settled_at_failure
    assert dataclasses.replace(high, success=[False, True, True, False, True]
                               ).settled_at_failure
    assert dataclasses.replace(high, rpt=RPT(100.0, 7.0, 3, level)).settled_at_failure
    assert not dataclasses.replace(high, rpt=RPT(100.0, 7.0, None, level)).settled_at_failure


def test_a_record_from_before_the_success_flags_reads_with_l_unknown(target, tiny_source):
    run = run_transfer(target, tiny_source, "pilco", episodes=1, seed=3)
    old = run.to_dict()
    for key in ("L", "scale"):
        del old[key]
    old["episodes"] = [{k: v for k, v in e.items() if k != "success"}
                       for e in old["episodes"]]
    back = TransferRun.from_dict(old)
    assert back.success is None and back.scale is None
    assert not back.L_known and back.L is None and back.rpt.below_success is None
    assert back.rpt.T == run.rpt.T and back.rewards == run.rewards


def test_hook_fits_take_hyperparameters_from_at_most_max_full_points_rows(
        target, tiny_source, monkeypatch):
    """The GPs fitted inside a hook (f_source, f_target, f_tau) fit their hyper-parameters
    on a subset of at most the learner's max_full_points rows: at the helicopter's 1200
    rows a full fit took ten times the CPU of a 300-row one (issue 22). A max_points of the
    learner's own GP options is kept."""
    seen = []
    original = PrototypeSet.__call__

    def spy(self, inputs, targets, episode):
        seen.append(self.gp_options)
        return original(self, inputs, targets, episode)

    monkeypatch.setattr(PrototypeSet, "__call__", spy)
    opts = target_options(tiny_source, 1)
    small = dataclasses.replace(opts, max_full_points=12, n_inducing=6)
    run = run_transfer(target, tiny_source, "tk_all", episodes=1, seed=3, options=small)
    assert seen and all(g.max_points == 12 for g in seen)
    assert run.log.model.n_points == 8 + tiny_source.m  # the learner's own set is whole
    seen.clear()
    own = dataclasses.replace(small, gp=dataclasses.replace(small.gp, max_points=9))
    run_transfer(target, tiny_source, "tk_all", episodes=1, seed=3, options=own)
    assert seen and all(g.max_points == 9 for g in seen)
    seen.clear()
    run_transfer(target, tiny_source, "tk_all", episodes=1, seed=3,
                 options=dataclasses.replace(opts, max_full_points=None))
    assert seen and all(g.max_points is None for g in seen)
