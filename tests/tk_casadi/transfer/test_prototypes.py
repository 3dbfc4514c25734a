"""Prototype generation on a synthetic pair with a known difference f_target = f_source + c."""

from __future__ import annotations

import numpy as np
import pytest

from tests.reference.pilco_moments import gp_train_ref, se_ard_entry
from tk_casadi.errors import DataError
from tk_casadi.gp import GPFitOptions, fit_gp
from tk_casadi.transfer.prototypes import fit_source_model, generate_prototypes


def f_source(x):
    return np.sin(2.0 * x)


def c(x):
    return 0.5 + 0.2 * x


def f_target(x):
    return f_source(x) + c(x)


@pytest.fixture(scope="module")
def pair():
    """Source dense on [-3, 3]; target: 10 noisy rows in the small region [-1, -0.2]."""
    rng = np.random.default_rng(0)
    XS = np.linspace(-3, 3, 61)[:, None]
    YS = f_source(XS) + 0.01 * rng.standard_normal(XS.shape)
    XT = rng.uniform(-1.0, -0.2, size=(10, 1))
    YT = f_target(XT) + 0.01 * rng.standard_normal(XT.shape)
    return XS, YS, XT, YT, fit_source_model(XS, YS)


def _rmse(P):
    return float(np.sqrt(np.mean((P.targets - f_target(P.inputs)) ** 2)))


def _rmse_transfer_all(P, YS):
    return float(np.sqrt(np.mean((YS[P.source_indices] - f_target(P.inputs)) ** 2)))


def test_residual_prototypes_are_far_better_than_transferring_the_rows(pair):
    XS, YS, XT, YT, fs = pair
    P = generate_prototypes(XS, YS, XT, YT, 40, filter="naive", reading="residual",
                            f_source=fs)
    err, err_all = _rmse(P), _rmse_transfer_all(P, YS)
    # measured: prototype RMSE 0.16 against f_target, transfer-all 0.70 on the same rows
    assert err < 0.25 and err_all > 0.65 and err < 0.3 * err_all, (err, err_all)
    assert P.inputs.shape == (40, 1) and P.targets.shape == (40, 1)
    np.testing.assert_array_equal(P.inputs, XS[P.source_indices])
    # filter="all": every source row, error 0.13 against 0.61
    A = generate_prototypes(XS, YS, XT, YT, None, filter="all", reading="residual",
                            f_source=fs)
    assert A.k == 61 and _rmse(A) < 0.3 * _rmse_transfer_all(A, YS)


def test_paper_reading_reverts_to_zero_far_from_the_target_data(pair):
    """Algorithm 2 as printed: prototypes = f_source - f_tau ~= f_target's posterior mean,
    which far from the target rows is its prior mean 0 ("nothing moves")."""
    XS, YS, XT, YT, fs = pair
    P = generate_prototypes(XS, YS, XT, YT, 40, filter="naive", reading="paper", f_source=fs)
    far = np.abs(P.inputs[:, 0]) > 2.5
    assert far.sum() >= 10
    # measured: mean |prototype| 0.007 there, while |f_target| is about 0.5
    assert np.abs(P.targets[far]).mean() < 0.05
    assert np.abs(f_target(P.inputs[far])).mean() > 0.3
    # and they equal f_target's mean at the same inputs, up to the smoothing of f_tau
    mt = P.f_target.predict(P.inputs)[0]
    assert np.abs(P.targets - mt).max() < 0.05
    # so the printed reading is no better than transferring the rows here
    # (measured: RMSE 0.69 against 0.70)
    assert _rmse(P) > 0.8 * _rmse_transfer_all(P, YS)


def _np_mean(X, Y, log_hyp, Xs) -> np.ndarray:
    """GP posterior mean ``k(x, X) (K + sigma^2 I)^-1 y`` at rows ``Xs``, from the SE-ARD
    formulas with the loops of :mod:`tests.reference.pilco_moments` (no GPModel)."""
    _, _, beta = gp_train_ref(X, Y, log_hyp)
    return np.array([[sum(se_ard_entry(X[i], x, log_hyp[:, a]) * beta[i, a]
                          for i in range(len(X))) for a in range(Y.shape[1])] for x in Xs])


def _difference_start(X, Y) -> np.ndarray:
    """The f_tau fit's start as documented (``difference_init``): PILCO's (input stds as
    length-scales, ddof 1, a zero std read as 1), with the signal std raised to the
    outputs' root mean square and the noise std a tenth of the signal std."""
    sx, sy = X.std(axis=0, ddof=1), Y.std(axis=0, ddof=1)
    sx, sy = np.where(sx > 0, sx, 1.0), np.where(sy > 0, sy, 1.0)
    rms = np.sqrt(np.mean(Y**2, axis=0))
    log_sig = np.maximum(np.log(sy), np.log(np.where(rms > 0, rms, 1.0)))
    return np.vstack([np.repeat(np.log(sx)[:, None], Y.shape[1], axis=1), log_sig,
                      log_sig - np.log(10.0)])


def _rounding_floor(*sets) -> float:
    """10 kappa eps |y| of the worst-conditioned ``(X, Y, log_hyp)`` set: a backward-stable
    solve's forward error is at most about ``kappa(K + sigma^2 I) eps |y|``. Measured: the
    prototypes below agree with the library to 2e-12, under a floor of ~1.6e-9; a formula
    error (a wrong sign, a GP fitted on other rows or from another start) is 1e-4 or more."""
    worst = 0.0
    for X, Y, H in sets:
        Kn, _, _ = gp_train_ref(X, Y, H)
        worst = max(worst, max(np.linalg.cond(K) for K in Kn) * float(np.abs(Y).max()))
    return 10 * np.finfo(float).eps * worst


def test_prototype_formulas_match_an_independent_recomputation(pair):
    """Algorithm 2 recomputed from scratch: the rows by brute force, f_target and f_tau
    fitted here on the data the algorithm prescribes (from the documented starts), every
    posterior mean from the NumPy formulas at those hyper-parameters. Nothing the function
    returned is reused; f_source is the model given to it."""
    XS, YS, XT, YT, fs = pair
    hs = np.array(fs.log_hyp)
    dist = np.abs(XS[:, None, 0] - XT[None, :, 0]).min(axis=1)
    idx = np.lexsort((np.arange(len(XS)), -dist))[:12]  # the 12 farthest, farthest first
    X = XS[idx]
    ht = fit_gp(XT, YT).log_hyp
    ms = _np_mean(XS, YS, hs, X)
    for reading in ("paper", "residual"):
        P = generate_prototypes(XS, YS, XT, YT, 12, filter="naive", reading=reading,
                                f_source=fs)
        np.testing.assert_array_equal(P.source_indices, idx)
        np.testing.assert_array_equal(P.inputs, X)
        if reading == "paper":  # f_tau on (X_tau, f_source(X_tau) - f_target(X_tau))
            Xd, Yd = X, ms - _np_mean(XT, YT, ht, X)
        else:  # f_tau on the target rows' residuals f_source(X_t) - Y_t
            Xd, Yd = XT, _np_mean(XS, YS, hs, XT) - YT
        htau = fit_gp(Xd, Yd, init_log_hyp=_difference_start(Xd, Yd)).log_hyp
        expect = ms - _np_mean(Xd, Yd, htau, X)
        tol = _rounding_floor((XS, YS, hs), (XT, YT, ht), (Xd, Yd, htau))
        assert tol < 1e-8
        np.testing.assert_allclose(P.targets, expect, rtol=0, atol=tol, err_msg=reading)


def test_lazaric_filter_prototypes_are_reproducible(pair):
    XS, YS, XT, YT, fs = pair
    a = generate_prototypes(XS, YS, XT, YT, 20, filter="lazaric",
                            rng=np.random.default_rng(3), f_source=fs)
    b = generate_prototypes(XS, YS, XT, YT, 20, filter="lazaric",
                            rng=np.random.default_rng(3), f_source=fs)
    assert a.source_indices.tolist() == b.source_indices.tolist()
    np.testing.assert_array_equal(a.targets, b.targets)


def test_zero_and_one_prototype(pair):
    XS, YS, XT, YT, fs = pair
    P0 = generate_prototypes(XS, YS, XT, YT, 0, f_source=fs)
    assert P0.inputs.shape == (0, 1) and P0.targets.shape == (0, 1) and P0.f_tau is None
    P1 = generate_prototypes(XS, YS, XT, YT, 1, f_source=fs)
    assert P1.k == 1 and P1.source_indices.tolist() == [60]  # x = 3 is farthest
    np.testing.assert_array_equal(P1.f_tau.log_hyp, P1.f_target.log_hyp)


def test_a_two_dimensional_pair_with_two_outputs():
    rng = np.random.default_rng(1)
    XS = rng.uniform(-2, 2, size=(150, 2))

    def fs(X):
        return np.column_stack([np.sin(X[:, 0]), X[:, 0] * X[:, 1] / 2])

    def ft(X):
        return fs(X) + np.array([0.3, -0.2])

    XT = rng.uniform(-0.5, 0.5, size=(15, 2))
    opts = GPFitOptions(max_iter=100)
    P = generate_prototypes(XS, fs(XS), XT, ft(XT), 60, reading="residual", gp_options=opts)
    err = np.sqrt(np.mean((P.targets - ft(P.inputs)) ** 2))
    err_all = np.sqrt(np.mean((fs(P.inputs) - ft(P.inputs)) ** 2))
    # measured: 0.009 against 0.25
    assert err < 0.2 * err_all, (err, err_all)
    # the printed reading is worse than the untransformed rows here (measured 0.49)
    Q = generate_prototypes(XS, fs(XS), XT, ft(XT), 60, reading="paper", gp_options=opts)
    assert np.sqrt(np.mean((Q.targets - ft(Q.inputs)) ** 2)) > err_all


@pytest.mark.parametrize("case", ["width", "k_big", "k_neg", "nan", "empty", "one_row",
                                  "filter", "reading", "no_rng", "all_k"])
def test_bad_input_gets_a_clear_error_and_changes_nothing(pair, case):
    XS, YS, XT, YT, fs = (np.array(a) if isinstance(a, np.ndarray) else a for a in pair)
    kw = dict(k=5, filter="naive", reading="paper", rng=None)
    if case == "width":
        XT = np.hstack([XT, XT])
    elif case == "k_big":
        kw["k"] = 62
    elif case == "k_neg":
        kw["k"] = -1
    elif case == "nan":
        YT[3, 0] = np.nan
    elif case == "empty":
        XT, YT = XT[:0], YT[:0]
    elif case == "one_row":
        XT, YT = XT[:1], YT[:1]
    elif case == "filter":
        kw["filter"] = "best"
    elif case == "reading":
        kw["reading"] = "literal"
    elif case == "no_rng":
        kw["filter"] = "lazaric"
    else:
        kw.update(filter="all", k=5)
    before = [a.copy() for a in (XS, YS, XT, YT)]
    err = DataError if case in ("width", "nan", "empty", "one_row") else ValueError
    msg = {"width": "different widths", "k_big": r"outside \[0, m\]", "k_neg": "outside",
           "nan": "target_targets has 1 non-finite", "empty": "empty", "one_row": "at least 2",
           "filter": "filter must be", "reading": "reading must be", "no_rng": "rng",
           "all_k": "k must be None or m"}[case]
    with pytest.raises(err, match=msg):
        generate_prototypes(XS, YS, XT, YT, kw.pop("k"), **kw)
    for a, b in zip((XS, YS, XT, YT), before, strict=True):
        np.testing.assert_array_equal(a, b)
