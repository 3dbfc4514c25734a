"""R, P, T (paper eqs. 4-6) on hand-made curves, including every not-converged rule."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tk_casadi.errors import DataError, OptionError, OptionTypeError
from tk_casadi.transfer.metrics import rpt


@pytest.mark.parametrize("curve,R,P,T", [
    ([0, 5, 30, 31, 30, 32], 128.0, 31.0, 3),          # converged at episode 3
    ([31, 30, 32], 93.0, 31.0, 1),                     # converged from the start: T = 1
    ([10, 30, 5, 31, 30, 31], 137.0, 30 + 2 / 3, 2),   # a dip after T is not NC (eq. 5)
    ([0, 9, 10, 11], 30.0, 10.0, 3),                   # exactly on the 10 % band: settled
    ([0, 5, 10, 20, 30], 65.0, 20.0, None),            # still climbing: not settled
    ([30, 31, 30, 5], 96.0, 22.0, None),               # lost it at the end
    ([0, 8.9, 10, 11.1], 30.0, 10.0, None),            # just outside the band
    ([30, 31], 61.0, 30.5, None),                      # fewer than three episodes
    ([0, 0, 0, 0], 0.0, 0.0, None),                    # P = 0
    ([-1, -1, -1], -3.0, -1.0, None),                  # P < 0
])
def test_rpt_on_hand_made_curves(curve, R, P, T):
    got = rpt(curve, min_performance=0.0)     # the band rules, on no task's scale
    assert got.R == pytest.approx(R) and got.P == pytest.approx(P)
    assert got.T == T and got.converged == (T is not None)
    assert tuple(got)[2] == T


def test_rpt_options_and_bad_input():
    assert rpt([4, 5, 5, 5], min_performance=6).T is None
    assert rpt([4, 5, 5, 5], min_performance=4).T == 2
    assert rpt([0, 9, 10, 11], band=0.05, max_reward=40.0).T is None
    for bad in ([], [1.0, float("nan"), 2.0]):
        with pytest.raises(ValueError):
            rpt(bad, max_reward=40.0)
    with pytest.raises(ValueError, match="band"):
        rpt([1, 2, 3], band=1.5, max_reward=40.0)


# ----------------------------------------------------- issue 21: items 1 and 11 (rpt)
def test_a_curve_that_learned_nothing_is_not_converged():
    """Item 1: the saturating reward is positive, so ``P <= 0`` never fired and this
    curve of a run that learned nothing got T = 1. The floor is now tied to the task's
    reward scale (here a 40-step episode: at most 40)."""
    curve = [1.4e-7, 8e-8, 8e-8, 8.2e-8, 8.1e-8, 8.5e-8]
    got = rpt(curve, max_reward=40.0)
    assert got.T is None and got.P == pytest.approx((8.2e-8 + 8.1e-8 + 8.5e-8) / 3)
    # without a scale there is nothing to judge P by: refused, not "converged"
    with pytest.raises(OptionError, match="reward scale"):
        rpt(curve)


def test_the_floor_is_a_fraction_of_the_maximum_lowered_to_the_success_level():
    # 5 % of 40 = 2: a settled curve at P 1.9 learned nothing, one at 2.1 converged
    assert rpt([0.0, 1.9, 1.9, 1.9], max_reward=40.0).T is None
    assert rpt([0.0, 2.1, 2.1, 2.1], max_reward=40.0).T == 2
    # a task whose successful episodes may earn less than that (the mountain car's
    # least successful episode earns 4 exp(-2) = 0.54): the floor drops to that level,
    # so the floor never calls a possible success NC
    low = 4 * math.exp(-2.0)
    assert rpt([0.0, 0.6, 0.6, 0.6], max_reward=40.0, success_reward=low).T == 2
    assert rpt([0.0, 0.5, 0.5, 0.5], max_reward=40.0, success_reward=low).T is None
    # an explicit min_performance is the floor as given
    assert rpt([0.0, 1.0, 1.0, 1.0], min_performance=0.5).T == 2
    assert rpt([0.0, 1.0, 1.0, 1.0], min_performance=1.0).T is None


def test_t_is_marked_where_p_is_below_the_success_level():
    """Issue 23: T keeps eq. 5, and says when its P is below the least reward of an
    episode that meets the task's success criterion (a plateau of failure)."""
    plateau = rpt([0.0, 8.9, 9.0, 9.2], max_reward=40.0, success_reward=9.23)
    assert plateau.T == 2 and plateau.below_success is True
    learned = rpt([0.0, 25.0, 26.0, 26.0], max_reward=40.0, success_reward=9.23)
    assert learned.T == 2 and learned.below_success is False
    assert rpt([0.0, 25.0, 26.0, 26.0], max_reward=40.0).below_success is None


def test_rpt_needs_one_learning_curve():
    """Item 11: a seeds x episodes array was flattened into one curve."""
    runs = np.array([[0.0, 20.0, 30.0, 30.0], [0.0, 10.0, 31.0, 31.0]])
    with pytest.raises(DataError, match=r"one learning curve.*shape \(2, 4\)"):
        rpt(runs, max_reward=40.0)
    with pytest.raises(DataError, match="one learning curve"):
        rpt(5.0, max_reward=40.0)


def test_rpt_refuses_rewards_whose_sum_overflows():
    """Item 11: ``[1e308] * 3`` raised IndexError."""
    with pytest.raises(DataError, match="overflow"):
        rpt([1e308] * 3, min_performance=0.0)


def test_rpt_refuses_rewards_above_the_maximum_episode_reward():
    with pytest.raises(DataError, match="above the maximum episode reward 10"):
        rpt([5.0, 10.5, 10.0], max_reward=10.0)
    # rounding of a sum of at most 1 per step stays within the bound
    assert rpt([10.0 + 1e-15, 10.0, 10.0], max_reward=10.0).T == 1


@pytest.mark.parametrize("kw,err,match", [
    (dict(band="0.1"), OptionTypeError, "band must be a finite number"),
    (dict(band=float("nan")), OptionError, "band"),
    (dict(min_performance=float("nan")), OptionError, "min_performance"),
    (dict(min_performance="0"), OptionTypeError, "min_performance"),
    (dict(max_reward=0.0), OptionError, "max_reward"),
    (dict(max_reward=float("inf")), OptionError, "max_reward"),
    (dict(max_reward=40.0, success_reward=float("nan")), OptionError, "success_reward"),
    (dict(max_reward=40.0, success_reward=-1.0), OptionError, "success_reward"),
])
def test_rpt_options_are_checked_with_one_line_errors(kw, err, match):
    """Item 11: ``band="0.1"`` raised a raw TypeError and ``min_performance=nan``
    switched the floor off."""
    kw = {"max_reward": 40.0, **kw} if "min_performance" not in kw else kw
    with pytest.raises(err, match=match) as info:
        rpt([0.0, 30.0, 30.0, 30.0], **kw)
    assert "\n" not in str(info.value)
