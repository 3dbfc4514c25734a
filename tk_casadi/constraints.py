"""Chance constraints on the predicted state: what the policy-search NLP keeps besides its
objective.

The rollout propagates a Gaussian ``x_t ~ N(m_t, S_t)`` through policy and GP model
(:mod:`tk_casadi.rollout`), so the mean and variance of every state entry at every step of
the horizon are already nodes of the search's graph. A :class:`StateBound` asks that
``lower <= x_t,i <= upper`` hold with probability at least ``1 - risk`` at every predicted
step ``t = 1..H``, written through the predicted moments as

    upper side:  m_t,i + kappa sqrt(S_t,ii) - upper <= 0
    lower side:  lower - m_t,i + kappa sqrt(S_t,ii) <= 0

with ``kappa`` the margin of one side for its share of the risk (a two-sided bound gives
each side ``risk / 2``, Boole's inequality): the Gaussian quantile
``Phi^-1(1 - r)`` (exact if ``x_t,i`` were Gaussian with these moments) or Cantelli's
``sqrt((1 - r) / r)`` (holds for any distribution with these mean and variance).

These per-step values are the rows the NLP could pass to IPOPT. Each row's Jacobian costs
a reverse sweep through the steps before it (measured on the swing-up at H = 40: the
Jacobian of 80 rows cost 8.7 times the return's gradient), so by default
(``aggregate = "smooth-max"``) one bound enters the NLP as a single row: the smooth maximum
(Kreisselmeier-Steinhauser) of its rows in units of the predicted standard deviation,
``z_k = g_k / sqrt(S_t,ii)`` (``(m - upper) / sd + kappa`` on the upper side),

    KS(z) = s log sum_k exp(z_k / s),   max_k z_k <= KS(z) <= max_k z_k + s log K,

which is never below the true maximum: ``KS <= 0`` implies every step's constraint. It is
conservative by at most ``s log K`` standard deviations of margin (``s = smoothing``; with
the default 0.25 and K = 80 rows at most 1.1, typically a few tenths, since only steps
near the maximum count). Measured in standard deviations the rows of a state that rests
far from its bound with a tiny variance (an aircraft on the ground) are very negative and
drop out of the sum, where in the state's units they would all sit near the maximum.
``aggregate = "none"`` passes every row. See ``docs/constraints.md`` for what the Gaussian
approximation can and cannot promise.

:class:`ConstrainedSweep` is the NLP's ``(theta, p) -> (f, g)`` for IPOPT: each value comes
with the Jacobian of ``[f; g]`` from one sweep of the same graph, kept for IPOPT's gradient
and Jacobian requests at that point.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from statistics import NormalDist

import casadi as ca
import numpy as np

from tk_casadi.errors import DataError, OptionError
from tk_casadi.plant import StateLimit
from tk_casadi.symbolic import BufferCallback, FunctionCallback
from tk_casadi.validation import Fields

__all__ = [
    "KAPPAS",
    "ConstrainedSweep",
    "StateBound",
    "bounds_from_plant",
    "kappa",
    "nlp_constraints",
    "step_constraints",
]

#: the margins :func:`kappa` offers
KAPPAS = ("gaussian", "cantelli")

#: variances are floored here before the square root (a zero variance has an infinite
#: derivative of its standard deviation; the rollout's are >= the GP noise variance)
_VARIANCE_FLOOR = 1e-300


def kappa(risk: float, kind: str = "gaussian") -> float:
    """The margin in standard deviations that keeps a one-sided bound with probability
    ``>= 1 - risk``.

    Parameters
    ----------
    risk : float in (0, 0.5], the allowed probability of crossing the bound
    kind : ``"gaussian"``: ``Phi^-1(1 - risk)``, exact for a Gaussian; ``"cantelli"``:
        ``sqrt((1 - risk) / risk)``, from Cantelli's inequality
        ``P(X - mu >= k sigma) <= 1 / (1 + k^2)``, which holds for every distribution with
        mean ``mu`` and variance ``sigma^2``

    Examples
    --------
    >>> round(kappa(0.05), 4), round(kappa(0.05, "cantelli"), 4)
    (1.6449, 4.3589)
    """
    if kind not in KAPPAS:
        raise OptionError(f"kappa must be one of {list(KAPPAS)}, got {kind!r}")
    r = float(risk)
    if not 0.0 < r <= 0.5:
        raise OptionError(f"risk must be in (0, 0.5], got {risk!r}")
    if kind == "gaussian":
        return NormalDist().inv_cdf(1.0 - r)
    return math.sqrt((1.0 - r) / r)


@dataclass(frozen=True)
class StateBound:
    """``lower <= x_t[index] <= upper`` with probability ``>= 1 - risk`` at every predicted
    step ``t = 1..H`` (a chance constraint on the rollout's Gaussian).

    Attributes
    ----------
    index : int
        The state entry (0-based, on the raw state, not the trig-augmented one).
    lower, upper : float
        The bounds in the state's units; ``-inf`` / ``inf`` (or None, as JSON stores them)
        for a one-sided bound (at least one finite, ``lower < upper``).
    risk : float
        Allowed probability of leaving ``[lower, upper]`` at one step: in (0, 0.5] for a
        one-sided bound, (0, 1] for a two-sided one, which splits it evenly between its
        sides (Boole's inequality), so each side's margin is ``kappa(risk / 2)``. The
        largest risk of each kind gives a margin of zero: a constraint on the mean.
    kappa : str
        ``"gaussian"`` (default) or ``"cantelli"`` (see :func:`kappa`). The Gaussian
        quantile is the default because the predicted state *is* a Gaussian: moment
        matching replaces the state distribution by a Gaussian at every step, and the
        return the policy is optimised for is computed under that Gaussian too. Cantelli's
        margin (4.36 standard deviations against 1.64 at a one-sided risk of 0.05)
        guards against a non-Gaussian distribution with the same mean and variance, but not
        against the approximation's real weakness, wrong moments, and it costs 2.7 times the
        margin out of the track.
    aggregate : str
        ``"smooth-max"`` (default): the bound enters the NLP as one row, the
        Kreisselmeier-Steinhauser smooth maximum of its per-step values in standard
        deviations, an upper bound of their maximum (so conservative). ``"none"``: one row
        per side and step in the state's units (exact, but each row's Jacobian costs a
        reverse sweep).
    smoothing : float
        The smooth maximum's width ``s`` in predicted standard deviations (> 0): it exceeds
        the largest row by at most ``s log K`` for ``K`` rows, by less when few steps are
        near the maximum. Smaller is less conservative but harder for IPOPT: on a test
        problem 0.01 (in metres) left IPOPT's restoration phase stuck at infeasible points
        where 0.05 did not.
    """

    index: int
    lower: float = -np.inf
    upper: float = np.inf
    risk: float = 0.05
    kappa: str = "gaussian"
    aggregate: str = "smooth-max"
    smoothing: float = 0.25

    def __post_init__(self) -> None:
        f = Fields(self)
        # JSON writes infinities as null (tk_casadi.results): read them back as open sides
        if self.lower is None:
            object.__setattr__(self, "lower", -math.inf)
        if self.upper is None:
            object.__setattr__(self, "upper", math.inf)
        f.integer("index", minimum=0)
        f.real("lower", "upper", finite=False)
        f.require(not (math.isnan(self.lower) or math.isnan(self.upper)),
                  f"bounds must not be NaN, got [{self.lower}, {self.upper}]")
        f.require(math.isfinite(self.lower) or math.isfinite(self.upper),
                  f"needs a finite lower or upper bound, got [{self.lower}, {self.upper}]")
        f.require(self.lower < self.upper,
                  f"lower must be below upper, got [{self.lower}, {self.upper}]")
        f.real("risk", above=0.0, maximum=1.0)
        f.choice("kappa", KAPPAS)
        f.choice("aggregate", ("smooth-max", "none"))
        f.real("smoothing", above=0.0)
        f.require(self.risk / len(self.sides) <= 0.5,
                  f"= {self.risk} is above 0.5 on a side (a one-sided bound allows at most "
                  f"0.5, a two-sided one 1)", field="risk")

    @classmethod
    def from_limit(cls, limit: StateLimit, risk: float = 0.05, kappa: str = "gaussian",
                   **kwargs) -> StateBound:
        """The chance constraint of a plant's :class:`~tk_casadi.plant.StateLimit`."""
        return cls(limit.index, limit.lower, limit.upper, risk=risk, kappa=kappa, **kwargs)

    @property
    def sides(self) -> tuple[tuple[float, float], ...]:
        """``(sign, bound)`` of each finite side: ``(1, upper)``, then ``(-1, lower)``."""
        out = []
        if math.isfinite(self.upper):
            out.append((1.0, self.upper))
        if math.isfinite(self.lower):
            out.append((-1.0, self.lower))
        return tuple(out)

    @property
    def margin(self) -> float:
        """``kappa`` of each side, for its share ``risk / len(sides)`` of the risk."""
        return kappa(self.risk / len(self.sides), self.kappa)

    def check_state_dim(self, state_dim: int) -> None:
        """Raise :class:`~tk_casadi.errors.OptionError` unless ``index < state_dim``."""
        if self.index >= state_dim:
            raise OptionError(f"StateBound.index = {self.index} is out of range for a state of "
                              f"dimension {state_dim}")


def _as_bounds(bounds: Iterable[StateBound]) -> tuple[StateBound, ...]:
    out = tuple(bounds)
    for b in out:
        if not isinstance(b, StateBound):
            raise OptionError(f"constraints must be StateBound objects, got {type(b).__name__}")
    return out


def _bound_rows(bound: StateBound, means, variances):
    """The per-step values of one bound as a list of (1, H) rows, one per side."""
    m = means[bound.index, :]
    sd = ca.sqrt(ca.fmax(variances[bound.index, :], _VARIANCE_FLOOR))
    k = bound.margin
    return [sign * (m - b) + k * sd for sign, b in bound.sides]


def _matrix(name: str, x):
    if isinstance(x, (ca.SX, ca.MX, ca.DM)):
        return x
    a = np.asarray(x, dtype=float)
    if a.ndim != 2:
        raise DataError(f"{name} must be a (D, H) matrix, got shape {a.shape}")
    return ca.DM(a)


def step_constraints(bounds: Sequence[StateBound], means, variances):
    """Every bound's value at every step: ``> 0`` where the chance constraint fails.

    Parameters
    ----------
    bounds : sequence of StateBound
    means, variances : (D, H) predicted means and variances of the state at ``t = 1..H``
        (the ``means`` and ``variances`` outputs of
        :func:`tk_casadi.rollout.build_return_function`); CasADi expressions or numbers

    Returns
    -------
    (K, 1) column, in the state's units: for each bound, its upper side's values at
    ``t = 1..H``, then its lower side's. An expression for symbolic inputs, a NumPy vector
    (K,) for numbers.
    """
    bounds = _as_bounds(bounds)
    numeric = not isinstance(means, (ca.SX, ca.MX)) and not isinstance(variances, (ca.SX, ca.MX))
    means, variances = _matrix("means", means), _matrix("variances", variances)
    if means.shape != variances.shape:
        raise DataError(f"means {means.shape} and variances {variances.shape} differ in shape")
    for b in bounds:
        b.check_state_dim(means.shape[0])
    rows = [r for b in bounds for r in _bound_rows(b, means, variances)]
    g = ca.vertcat(*[ca.vec(r.T) for r in rows]) if rows else ca.DM.zeros(0, 1)
    return np.array(g, dtype=float).reshape(-1) if numeric else g


def nlp_constraints(bounds: Sequence[StateBound], means, variances):
    """The rows the NLP passes to IPOPT (``g <= 0``): per bound, its per-step values in the
    state's units (``aggregate = "none"``) or their smooth maximum in standard deviations
    (``"smooth-max"``, one row).

    Parameters and shapes as :func:`step_constraints`; returns a (G, 1) column.
    """
    bounds = _as_bounds(bounds)
    numeric = not isinstance(means, (ca.SX, ca.MX)) and not isinstance(variances, (ca.SX, ca.MX))
    means, variances = _matrix("means", means), _matrix("variances", variances)
    out = []
    for b in bounds:
        b.check_state_dim(means.shape[0])
        g = ca.vertcat(*[ca.vec(r.T) for r in _bound_rows(b, means, variances)])
        if b.aggregate == "smooth-max":
            sd = ca.sqrt(ca.fmax(variances[b.index, :], _VARIANCE_FLOOR))
            sd = ca.vertcat(*[ca.vec(sd.T) for _ in b.sides])
            out.append(b.smoothing * ca.logsumexp(g / sd / b.smoothing))
        else:
            out.append(g)
    g = ca.vertcat(*out) if out else ca.DM.zeros(0, 1)
    return np.array(g, dtype=float).reshape(-1) if numeric else g


def bounds_from_plant(plant, risk: float = 0.05, kappa: str = "gaussian",
                      **kwargs) -> tuple[StateBound, ...]:
    """The chance constraints of the limits a plant states (its ``state_limits``).

    Raises
    ------
    OptionError
        If the plant states no limits.
    """
    limits = tuple(getattr(plant, "state_limits", ()) or ())
    if not limits:
        raise OptionError(f"{getattr(plant, 'name', 'the plant')} states no state limits "
                          "(state_limits is empty); give the constraints explicitly")
    return tuple(StateBound.from_limit(lim, risk, kappa, **kwargs) for lim in limits)


def _key(*xs) -> bytes:
    return b"".join(np.ascontiguousarray(x).tobytes() for x in xs)


class ConstrainedSweep(BufferCallback):
    """``(theta, p) -> (f, g)`` for IPOPT, from a Function that also returns the Jacobian of
    ``[f; g]`` with respect to ``[theta; p]`` in the same sweep; the Jacobian is kept for
    IPOPT's gradient and Jacobian requests at that point.

    IPOPT asks for ``f`` and ``g`` at a trial point and, once it is accepted, for
    ``grad f`` and ``jac g`` there. Here the values come with the derivatives (one forward
    and ``1 + G`` adjoint sweeps of the same graph), except after a point whose derivatives
    were never asked for (a rejected trial point: the line search is backtracking), where
    the next values are computed alone (one forward sweep).

    Parameters
    ----------
    value : ``(theta, p) -> (f, g)``
    value_jacobian : ``(theta, p) -> (f, g, d[f; g]/d[theta; p])``, the last (1 + G, n_x + n_p)
    """

    def __init__(self, value: ca.Function, value_jacobian: ca.Function) -> None:
        ca.Callback.__init__(self)
        self._value, self._value_jac = value, value_jacobian
        self.n_x, self.n_p = value.size1_in(0), value.size1_in(1)
        self.n_g = value.size1_out(1)
        self.sparsity_in = (ca.Sparsity.dense(self.n_x, 1), ca.Sparsity.dense(self.n_p, 1))
        self.sparsity_out = (ca.Sparsity.dense(1, 1), ca.Sparsity.dense(self.n_g, 1))
        self._key: bytes | None = None
        self._f, self._g = np.nan, np.full(self.n_g, np.nan)
        self._jac: np.ndarray | None = None
        self._jac_used = True
        self.n_value = 0  # value-only evaluations
        self.n_value_jacobian = 0  # value + Jacobian evaluations
        self.construct("constrained_sweep", {})

    def _evaluate(self, x: np.ndarray, p: np.ndarray, need_jac: bool) -> None:
        key = _key(x, p)
        if key == self._key and (self._jac is not None or not need_jac):
            return
        if need_jac or self._jac_used:
            self.n_value_jacobian += 1
            f, g, jac = self._value_jac(x, p)
            self._jac = np.array(jac, dtype=float).reshape(1 + self.n_g, self.n_x + self.n_p)
        else:
            self.n_value += 1
            f, g = self._value(x, p)
            self._jac = None
        self._key, self._f = key, float(f)
        self._g = np.array(g, dtype=float).reshape(-1)
        self._jac_used = need_jac

    def evaluate(self, x, p):
        self._evaluate(x, p, need_jac=False)
        return self._f, self._g

    def jacobian_blocks(self, x: np.ndarray, p: np.ndarray):
        """``(df/dtheta, df/dp, dg/dtheta, dg/dp)`` at ``(x, p)``."""
        self._evaluate(x, p, need_jac=True)
        self._jac_used = True
        J, nx = self._jac, self.n_x
        return J[:1, :nx], J[:1, nx:], J[1:, :nx], J[1:, nx:]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        # inputs (theta, p, nominal f, nominal g); outputs, output by output and input by
        # input: df/dtheta (1, n_x), df/dp (1, n_p), dg/dtheta (G, n_x), dg/dp (G, n_p)
        dense = ca.Sparsity.dense
        nx, npar, ng = self.n_x, self.n_p, self.n_g
        self._jacobian = FunctionCallback(
            name, self.sparsity_in + (ca.Sparsity(1, 1), ca.Sparsity(ng, 1)),
            (dense(1, nx), dense(1, npar), dense(ng, nx), dense(ng, npar)),
            lambda x, p, *_: self.jacobian_blocks(x, p), opts)
        return self._jacobian
