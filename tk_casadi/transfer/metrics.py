"""The paper's three measures of a learning curve (eqs. 4-6), R, P and T, and L.

With ``r_1 .. r_N`` the rewards of the target episodes (the first target episode is 1):

* ``R = sum_t r_t`` (eq. 6), accumulated reward;
* ``P = (r_{N-2} + r_{N-1} + r_N) / 3`` (eq. 4), performance at the end;
* ``T = min {t : r_t >= 0.95 P}`` (eq. 5), convergence time, 1-based;
* ``L``, the first target episode from which every later episode meets the task's
  success criterion (:class:`tk_casadi.plant.SuccessCriterion`; None: never learned),
  :func:`learned_episode`.

**Not converged ("NC", ``T = None``)**, in this order:

1. fewer than three episodes (P is then the mean of what there is);
2. ``P <= floor``: the curve settled at a level that learned nothing (below);
3. the curve has not settled: one of the last three rewards lies outside
   ``[(1 - band) P, (1 + band) P]`` (default ``band = 0.1``).

**The floor** is tied to the task's reward scale, which the caller must give
(:func:`task_scale` of the target plant and the episode length): 5 % of the maximum
episode reward (:data:`FLOOR_FRACTION`; the saturating reward earns at most 1 per step,
so ``max_reward`` is the number of steps), lowered to the task's success level when that is
lower, so that the floor never calls a curve NC whose episodes may all have met the
criterion. ``min_performance`` sets the floor directly instead. The old rule, ``P <= 0``,
never fired: the saturating reward is always positive, and a curve of ``1e-7`` per
episode got ``T = 1``.

**The success level** (``success_reward``) is the least reward of an episode that meets
the task's success criterion (:meth:`~tk_casadi.plant.SuccessCriterion.least_reward`): a
P below it means that at least one of the last three episodes failed the task, so T is
then the time the curve took to settle at a failure. T keeps eq. 5 and is marked
(:attr:`RPT.below_success`; a transfer run with its episodes' success flags marks every T
whose last three episodes did not all meet the criterion,
:attr:`~tk_casadi.transfer.runner.TransferRun.settled_at_failure`); L says whether and when
the task was learned.

Eq. 4 takes P as the value *at convergence*; that only means something when the last three
episodes agree, which is what rule 3 asks (a curve still rising, or one that dropped at the
end, has no converged value). T is then eq. 5 exactly: the first episode that reaches
95 % of P, even if a later one dips below it. ``band = 0.1`` lets a learned cart-pole
policy's reward vary by its episode-to-episode scatter (a few percent from the random
initial state) while a curve that still climbs by more than 10 % per episode at the end is
NC.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tk_casadi.errors import DataError, OptionError
from tk_casadi.plant import success_criterion
from tk_casadi.validation import check_int, check_real

__all__ = ["FLOOR_FRACTION", "RPT", "learned_episode", "rpt", "task_scale",
           "wilson_interval"]

#: fraction of the maximum episode reward at or below which a settled curve learned
#: nothing (see the module docstring)
FLOOR_FRACTION = 0.05

#: the per-step maximum of the saturating reward (paper eq. 10)
MAX_STEP_REWARD = 1.0


@dataclass(frozen=True)
class RPT:
    """R, P and T of one learning curve (``T`` None when not converged).

    ``success_reward`` is the task's success level the curve was measured against (None:
    not given); iterating yields ``(R, P, T)`` only.
    """

    R: float
    P: float
    T: int | None
    success_reward: float | None = None

    def __iter__(self):
        return iter((self.R, self.P, self.T))

    @property
    def converged(self) -> bool:
        return self.T is not None

    @property
    def below_success(self) -> bool | None:
        """Whether P is below the task's success level (None: no level given)."""
        return None if self.success_reward is None else self.P < self.success_reward


def task_scale(plant, steps: int) -> dict:
    """The reward scale of a plant's task for :func:`rpt`: ``{"max_reward": steps x 1,
    "success_reward": least reward of a successful episode, or None}``.

    Parameters
    ----------
    plant : a :class:`tk_casadi.plant.Plant` (its optional ``success_criterion`` is used)
    steps : int, steps per episode (the episode length the run used)
    """
    steps = check_int(steps, "task_scale.steps", minimum=1)
    crit = success_criterion(plant)
    return {"max_reward": steps * MAX_STEP_REWARD,
            "success_reward": None if crit is None else crit.least_reward(plant, steps)}


def rpt(rewards, band: float = 0.1, min_performance: float | None = None, *,
        max_reward: float | None = None, success_reward: float | None = None) -> RPT:
    """R, P and T of a learning curve (paper eqs. 4-6; NC rules in the module docstring).

    Parameters
    ----------
    rewards : (N,) reward of each target episode, the first target episode first
    band : float in (0, 1), relative half-width of the band the last three rewards must
        lie in around P
    min_performance : float, P must exceed it; None (the default): the floor follows from
        ``max_reward`` and ``success_reward``. The default was 0, which never fires on
        the saturating reward; a floor needs the task's scale, so the caller states it.
    max_reward : the maximum episode reward (steps x 1 for the saturating reward);
        rewards above it are refused (a wrong scale)
    success_reward : the task's success level (the least reward of an episode that meets
        its success criterion); marks T (:attr:`RPT.below_success`) and caps the floor

    Returns
    -------
    RPT, iterable as ``(R, P, T)``; ``T`` is 1-based or None ("NC").

    Raises
    ------
    OptionError
        Without any of ``min_performance``, ``max_reward`` and ``success_reward``; for
        options of the wrong kind (:class:`~tk_casadi.errors.OptionTypeError`) or out of
        range.
    DataError
        For anything but one finite curve of at least one reward, or one whose sum
        overflows, or rewards above ``max_reward``.

    Examples
    --------
    >>> tuple(rpt([1.0, 10.0, 30.0, 31.0, 30.0, 32.0], max_reward=40))
    (134.0, 31.0, 3)
    >>> rpt([1.0, 10.0, 20.0, 31.0], max_reward=40).T is None     # still climbing
    True
    >>> rpt([0.0, 1.5, 1.5, 1.5], max_reward=40).T is None        # settled at nothing
    True
    """
    band = check_real(band, "rpt band", above=0.0, below=1.0)
    floor = _floor(min_performance, max_reward, success_reward)
    r = np.asarray(rewards, dtype=float)
    if r.ndim != 1:
        raise DataError(f"rpt needs one learning curve (rewards of shape (N,)), got shape "
                        f"{r.shape}; call it once per seed")
    if r.size == 0:
        raise DataError("rpt needs at least one episode reward")
    if not np.all(np.isfinite(r)):
        raise DataError(f"rewards must be finite, got {r.tolist()}")
    if max_reward is not None:
        # a sum of ``max_reward`` steps of at most 1 each, rounded: at most
        # max_reward * (1 + max_reward * eps) (one rounding error per addition)
        limit = float(max_reward) * (1 + float(max_reward) * np.finfo(float).eps)
        over = np.flatnonzero(r > limit)
        if over.size:
            raise DataError(f"rewards {r[over].tolist()} (episodes {(over + 1).tolist()}) "
                            f"are above the maximum episode reward {float(max_reward):g}: "
                            "the reward scale does not belong to these rewards")
    with np.errstate(over="ignore"):
        R = float(r.sum())
        last = r[-3:]
        P = float(last.mean())
    if not (math.isfinite(R) and math.isfinite(P)):
        raise DataError(f"the rewards' sum overflows (largest {float(np.abs(r).max()):g})")
    out = RPT(R, P, None, None if success_reward is None else float(success_reward))
    if r.size < 3 or P <= floor:
        return out
    if np.any(np.abs(last - P) > band * P):
        return out
    T = int(np.flatnonzero(r >= 0.95 * P)[0]) + 1
    return RPT(R, P, T, out.success_reward)


def _floor(min_performance, max_reward, success_reward) -> float:
    """The NC floor of :func:`rpt` from its options (checked here)."""
    if max_reward is not None:
        max_reward = check_real(max_reward, "rpt max_reward", above=0.0)
    if success_reward is not None:
        success_reward = check_real(success_reward, "rpt success_reward", minimum=0.0)
    if min_performance is not None:
        return check_real(min_performance, "rpt min_performance")
    levels = [v for v in (None if max_reward is None else FLOOR_FRACTION * max_reward,
                          success_reward) if v is not None]
    if not levels:
        raise OptionError("rpt needs the task's reward scale to tell a curve that learned "
                          "nothing: pass max_reward= (steps x 1) and success_reward= "
                          "(task_scale(plant, steps)), or min_performance=")
    return min(levels)


def learned_episode(success: Sequence[bool | None] | None) -> int | None:
    """L: the first episode (1-based) from which every later episode met the task's
    success criterion; None if the last one did not (never learned).

    Parameters
    ----------
    success : per-episode flags, the first target episode first

    Raises
    ------
    DataError
        For an empty or missing list or one with unknown (None) entries: L is then not
        known, which the caller must say rather than read as "never".
    """
    if success is None or len(success) == 0 or any(s is None for s in success):
        raise DataError(f"L needs a success flag per episode, got {success!r}")
    flags = [bool(s) for s in success]
    if not flags[-1]:
        return None
    k = len(flags)
    while k > 0 and flags[k - 1]:
        k -= 1
    return k + 1


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % for the default ``z``).

    Parameters
    ----------
    successes, trials : int, ``0 <= successes <= trials``, ``trials >= 1``
    z : float, standard-normal quantile

    Returns
    -------
    (low, high)
    """
    if trials < 1 or not 0 <= successes <= trials:
        raise DataError(f"need 0 <= successes <= trials and trials >= 1, got "
                         f"{successes} of {trials}")
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)  # exact, not rounded
    return low, high
