"""Prototypes from several sources: each selection rule against an independent
recomputation, the reduction to one source, a poor source added, the layout check, and
the ``transfer`` command with two sources."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from tk_casadi.errors import DataError
from tk_casadi.gp import GPModel
from tk_casadi.transfer.algorithms import MULTI_ROWS, MultiPrototypeSet, get_algorithm
from tk_casadi.transfer.filters import naive_filter
from tk_casadi.transfer.multi import (
    DEFAULT_RULE,
    SET_RULES,
    generate_prototypes_each,
    generate_prototypes_multi,
    loo_errors,
    proportional_shares,
)
from tk_casadi.transfer.prototypes import fit_source_model, generate_prototypes
from tk_casadi.transfer.runner import check_same_layout


def f_target(X):
    return np.column_stack([np.sin(2 * X[:, 0]), 0.5 * X[:, 0]])


def _problem(offsets=(0.0, 1.0), m=(41, 33), n=12, seed=0):
    """1-D sources on [-3, 3], source s = target + offsets[s] (+ a slope for s > 0);
    noisy target rows on [-1, 0.5]."""
    rng = np.random.default_rng(seed)
    sources = []
    for off, ms in zip(offsets, m, strict=True):
        X = np.sort(rng.uniform(-3, 3, size=(ms, 1)), axis=0)
        Y = f_target(X) + off + (0.3 * X if off else 0.0)
        sources.append((X, Y + 0.01 * rng.standard_normal(Y.shape)))
    T = rng.uniform(-1, 0.5, size=(n, 1))
    YT = f_target(T) + 0.01 * rng.standard_normal((n, 2))
    return sources, T, YT


# ------------------------------------------------------------- slow NumPy references
def _se(a, b, h):
    """SE-ARD kernel k(a, b) of PILCO's log-hyper-parameter layout, one pair at a time."""
    d = len(a)
    ell, sf = np.exp(h[:d]), np.exp(h[d])
    return sf**2 * np.exp(-0.5 * np.sum(((a - b) / ell) ** 2))


_GRAMS: dict = {}


def _slow_predict(model: GPModel, x):
    """Posterior mean and latent variance at one input, from the formulas (loops, solve;
    the Gram matrix is built once per model)."""
    X, Y, H = model.inputs, model.targets, model.log_hyp
    n, d = X.shape
    if id(model) not in _GRAMS:
        _GRAMS[id(model)] = (model, [
            np.array([[_se(X[i], X[j], H[:, a]) for j in range(n)] for i in range(n)])
            + np.exp(2 * H[d + 1, a]) * np.eye(n) for a in range(Y.shape[1])])
    grams = _GRAMS[id(model)][1]
    mean, var = [], []
    for a in range(Y.shape[1]):
        ks = np.array([_se(X[i], x, H[:, a]) for i in range(n)])
        mean.append(ks @ np.linalg.solve(grams[a], Y[:, a]))
        var.append(np.exp(2 * H[d, a]) - ks @ np.linalg.solve(grams[a], ks))
    return np.array(mean), np.array(var)


def _slow_loo(f_tau: GPModel, scale):
    """Leave-one-out by refitting the posterior without each row (hyper-parameters kept)."""
    X, R = f_tau.inputs, f_tau.targets
    res = np.empty_like(R)
    for i in range(len(X)):
        keep = np.arange(len(X)) != i
        sub = GPModel.from_data(X[keep], R[keep], f_tau.log_hyp)
        res[i] = R[i] - sub.predict(X[i:i + 1])[0][0]
    return float(np.mean(np.sqrt(np.mean(res**2, axis=0)) / scale))


# ------------------------------------------------------------------------- the rules
def test_proportional_shares_are_largest_remainders():
    assert proportional_shares(17, [30, 50]).tolist() == [6, 11]   # 6.375, 10.625
    assert proportional_shares(3, [10, 10, 10]).tolist() == [1, 1, 1]
    assert proportional_shares(2, [10, 10, 10]).tolist() == [1, 1, 0]  # ties: earlier
    assert proportional_shares(0, [5, 7]).tolist() == [0, 0]
    for k in range(0, 40):
        s = proportional_shares(k, [13, 29, 7])
        assert s.sum() == k and np.all(np.abs(s - k * np.array([13, 29, 7]) / 49) < 1)


def test_proportional_rule_against_an_independent_recomputation():
    sources, T, YT = _problem(m=(30, 50))
    P = generate_prototypes_multi(sources, T, YT, 17, rule="proportional")
    assert P.counts.tolist() == [6, 11] and P.k == 17
    start = 0
    for s, (X, _) in enumerate(sources):
        c = int(P.counts[s])
        idx = naive_filter(X, T, c)
        np.testing.assert_array_equal(P.input_index[start:start + c], idx)
        np.testing.assert_array_equal(P.inputs[start:start + c], X[idx])
        assert np.all(P.value_source[start:start + c] == s)
        for r, x in zip(range(start, start + c), X[idx], strict=True):
            ms, _ = _slow_predict(P.f_sources[s], x)
            mt, _ = _slow_predict(P.f_taus[s], x)
            np.testing.assert_allclose(P.targets[r], ms - mt, rtol=1e-7, atol=1e-9)
        start += c


def test_certainty_rule_picks_the_smallest_normalised_f_tau_variance():
    sources, T, YT = _problem(offsets=(1.0, 0.0))   # the exact source is the second
    P = generate_prototypes_multi(sources, T, YT, 30, rule="certainty")
    pool = np.vstack([X for X, _ in sources])
    np.testing.assert_array_equal(P.inputs, pool[naive_filter(pool, T, 30)])
    scale = YT.std(0)
    for r, x in enumerate(P.inputs):
        v = [float((_slow_predict(ft, x)[1] / scale**2).sum()) for ft in P.f_taus]
        assert P.value_source[r] == int(np.argmin(v))
        ms, _ = _slow_predict(P.f_sources[P.value_source[r]], x)
        mt, _ = _slow_predict(P.f_taus[P.value_source[r]], x)
        np.testing.assert_allclose(P.targets[r], ms - mt, rtol=1e-7, atol=1e-9)
    # the source that is the target exactly is the most certain at every chosen input
    assert P.counts.tolist() == [0, 30]


def test_best_fit_rule_uses_the_leave_one_out_error_and_picks_the_exact_source():
    sources, T, YT = _problem(offsets=(1.0, 0.0))
    P = generate_prototypes_multi(sources, T, YT, 25, rule="best_fit")
    scale = YT.std(0)
    for s, ft in enumerate(P.f_taus):
        assert loo_errors(ft, scale) == pytest.approx(_slow_loo(ft, scale), rel=1e-6)
        assert P.loo_error[s] == pytest.approx(_slow_loo(ft, scale), rel=1e-6)
    assert P.loo_error[1] < P.loo_error[0]
    assert P.counts.tolist() == [0, 25] and np.all(P.input_source == 1)
    idx = naive_filter(sources[1][0], T, 25)
    np.testing.assert_array_equal(P.inputs, sources[1][0][idx])
    assert DEFAULT_RULE == "best_fit" and MULTI_ROWS[0] == "tk_multi_best_fit"


@pytest.mark.parametrize("rule", SET_RULES)
@pytest.mark.parametrize("filt", ["naive", "lazaric"])
def test_with_one_source_every_rule_is_the_single_source_residual_reading(rule, filt):
    sources, T, YT = _problem(offsets=(0.5, 0.0))
    X, Y = sources[0]
    fs = fit_source_model(X, Y)
    single = generate_prototypes(X, Y, T, YT, 20, filter=filt,
                                 rng=np.random.default_rng(4), reading="residual",
                                 f_source=fs)
    multi = generate_prototypes_multi([(X, Y)], T, YT, 20, rule=rule, filter=filt,
                                      rng=np.random.default_rng(4), f_sources=[fs])
    np.testing.assert_array_equal(multi.input_index, single.source_indices)
    np.testing.assert_array_equal(multi.inputs, single.inputs)
    np.testing.assert_array_equal(multi.targets, single.targets)


@pytest.mark.parametrize("filt", ["naive", "lazaric"])
def test_each_sources_set_is_that_sources_single_residual_reading(filt):
    """The optimistic rule's candidates: set s is the single-source residual row's
    prototypes on source s (its filter's rows of s, valued by f_source_s - f_tau_s), with
    the filter's draws made in source order from one generator."""
    sources, T, YT = _problem(offsets=(0.5, 0.0, 1.5), m=(41, 33, 37))
    fss = [fit_source_model(X, Y) for X, Y in sources]
    sets = generate_prototypes_each(sources, T, YT, 20, filter=filt,
                                    rng=np.random.default_rng(4), f_sources=fss)
    rng = np.random.default_rng(4)
    assert len(sets) == 3
    for s, ((X, Y), fs, P) in enumerate(zip(sources, fss, sets, strict=True)):
        single = generate_prototypes(X, Y, T, YT, 20, filter=filt, rng=rng,
                                     reading="residual", f_source=fs)
        np.testing.assert_array_equal(P.inputs, single.inputs)
        np.testing.assert_array_equal(P.targets, single.targets)
        assert P.rule == "optimistic" and P.counts.tolist() == [20 * (i == s) for i in range(3)]
        assert (P.input_source == s).all() and (P.value_source == s).all()
    best = generate_prototypes_multi(sources, T, YT, 20, rule="best_fit", filter="naive",
                                     f_sources=fss)
    np.testing.assert_array_equal(sets[0].loo_error, best.loo_error)
    with pytest.raises(ValueError, match="generate_prototypes_each"):
        generate_prototypes_multi(sources, T, YT, 5, rule="optimistic")
    with pytest.raises(ValueError, match="k"):
        generate_prototypes_each(sources, T, YT, 34)  # the smallest source has 33 rows


@pytest.mark.parametrize("rule", ["certainty", "best_fit"])
def test_a_poor_source_added_does_not_dominate(rule):
    """Target = source 0 + a small offset; source 1 near; source 2 far off (offset 3).
    Adding source 2 gives it no prototypes under the best-fit rule, few under the
    certainty rule, and leaves the prototypes' error against the target as it was, to
    within the target rows' noise std (0.01, the floor of what any prototype can match;
    the inputs differ, since source 2's rows join the pool the filter picks from)."""
    sources, T, YT = _problem(offsets=(0.0, 0.2, 3.0), m=(40, 40, 40), n=15, seed=3)
    k = 35

    def rmse(P):
        return float(np.sqrt(np.mean((P.targets - f_target(P.inputs)) ** 2)))

    without = generate_prototypes_multi(sources[:2], T, YT, k, rule=rule)
    with_poor = generate_prototypes_multi(sources, T, YT, k, rule=rule)
    assert with_poor.counts[2] <= (0 if rule == "best_fit" else 0.1 * k)
    assert rmse(with_poor) <= rmse(without) + 0.01
    # proportional gives it its third, and its error shows it (what the rules avoid)
    prop = generate_prototypes_multi(sources, T, YT, k, rule="proportional")
    assert prop.counts.tolist() == [12, 12, 11] and rmse(prop) > 2 * rmse(with_poor)


def test_bad_input_is_refused_in_one_line():
    sources, T, YT = _problem()
    with pytest.raises(ValueError, match="rule must be one of"):
        generate_prototypes_multi(sources, T, YT, 5, rule="vote")
    with pytest.raises(ValueError, match="filter must be one of"):
        generate_prototypes_multi(sources, T, YT, 5, filter="all")
    with pytest.raises(ValueError, match="k"):
        generate_prototypes_multi(sources, T, YT, 34)  # the smaller source has 33 rows
    with pytest.raises(ValueError, match="rng"):
        generate_prototypes_multi(sources, T, YT, 5, filter="lazaric")
    wide = (np.hstack([sources[1][0], sources[1][0]]), sources[1][1])
    with pytest.raises(DataError, match=r"sources\[1\]: source and target inputs have "
                                        r"different widths"):
        generate_prototypes_multi([sources[0], wide], T, YT, 5)
    with pytest.raises(DataError, match="non-empty sequence"):
        generate_prototypes_multi([], T, YT, 5)
    with pytest.raises(DataError, match="at least 2"):
        generate_prototypes_multi(sources, T[:1], YT[:1], 5)


# ------------------------------------------------------------- hook, runner, command
def test_the_multi_hook_keeps_the_smallest_sources_m_rows_and_records_its_choice():
    sources, T, YT = _problem(m=(30, 50))
    hook = MultiPrototypeSet(sources, "lazaric", "best_fit", np.random.default_rng(0))
    for t, n_real in enumerate((6, 12, 30, 40), 1):
        data = hook(np.vstack([T] * 4)[:n_real], np.vstack([YT] * 4)[:n_real] +
                    1e-3 * np.arange(n_real)[:, None], t)
        assert data.n_prototypes == max(30 - n_real, 0)
    first = hook.f_sources
    assert [h["k"] for h in hook.history] == [24, 18, 0, 0]
    assert sum(hook.history[0]["counts"]) == 24 and len(hook.history[0]["loo_error"]) == 2
    hook(T, YT, 5)
    assert hook.f_sources is first   # fitted once per run
    assert get_algorithm("tk_multi_certainty").multi_source
    # the optimistic rule offers one candidate per source while prototypes are due
    opt = MultiPrototypeSet(sources, "naive", "optimistic", np.random.default_rng(0))
    cands = opt(T, YT, 1)
    assert len(cands) == 2 and [c.n_prototypes for c in cands] == [18, 18]
    np.testing.assert_array_equal(cands[0].inputs[:12], T)
    assert opt.history[0]["candidates"] == 2 and len(opt.history[0]["loo_error"]) == 2
    full = np.vstack([T] * 3)
    assert not isinstance(opt(full, np.vstack([YT] * 3), 2), tuple)  # no prototype due
    with pytest.raises(ValueError, match="takes one source"):
        get_algorithm("tk_laza_residual").training_set([object(), object()],
                                                       np.random.default_rng(0))


def test_sources_of_another_layout_are_named_in_one_line(tiny_source):
    other = dataclasses.replace(tiny_source, model_inputs=(0, 1, 3), state_dim=3)
    check_same_layout([tiny_source, tiny_source], names=["a", "b"])
    with pytest.raises(DataError) as err:
        check_same_layout([tiny_source, tiny_source, other], names=["src/a", "src/b", "src/c"])
    text = str(err.value)
    assert "\n" not in text and "src/a and src/c" in text
    assert "state dimension 4 vs 3" in text and "model inputs" in text
    bounds = dataclasses.replace(tiny_source, u_max=2 * tiny_source.u_max)
    with pytest.raises(DataError, match="source 0 and source 1 .*action bounds"):
        check_same_layout([tiny_source, bounds])


TINY = ["--plant", "cartpole_symbolic", "--episodes", "1", "--basis", "4", "--max-iter", "3",
        "--horizon", "8", "--episode-steps", "8"]


def test_transfer_command_with_two_sources(tmp_path, capsys):
    from tk_casadi.cli import main

    for name, mass in (("light", "0.25"), ("heavy", "1.0")):
        assert main(["source", *TINY, "--seed", "2", "--param", f"pole_mass={mass}",
                     "--out", str(tmp_path / name)]) == 0
    src = ["--source", str(tmp_path / "light"), "--source", str(tmp_path / "heavy")]
    rc = main(["transfer", *src, "--plant", "cartpole_symbolic", "--param", "pole_mass=1.5",
               "--episodes", "1", "--out", str(tmp_path / "run.json")])
    assert rc == 0
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["algorithm"] == "tk_multi_best_fit" and len(run["rewards"]) == 2
    assert [s["plant_params"]["pole_mass"] for s in run["config"]["sources"]] == [0.25, 1.0]
    assert run["episodes"][1]["n_prototypes"] == 8   # m = 16 rows, 8 real
    assert sum(run["prototypes"][0]["counts"]) == 8
    assert "tk_multi_best_fit: R" in capsys.readouterr().out
    # a single-source row with two sources, and two sources of different layouts
    assert main(["transfer", *src, "--plant", "cartpole_symbolic", "--algorithm",
                 "tk_simple", "--episodes", "1"]) == 2
    assert "takes one --source" in capsys.readouterr().err
    assert main(["source", "--plant", "mountain_car", "--episodes", "1", "--basis", "4",
                 "--max-iter", "3", "--horizon", "8", "--episode-steps", "8",
                 "--out", str(tmp_path / "car")]) == 0
    capsys.readouterr()
    assert main(["transfer", *src[:2], "--source", str(tmp_path / "car"), "--plant",
                 "cartpole_symbolic", "--episodes", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert f"{tmp_path / 'light'} and {tmp_path / 'car'}" in err and "state dimension" in err
