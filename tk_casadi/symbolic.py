"""Small helpers for code written once over CasADi operations.

The moment-matching and policy code is written with CasADi operations only, so the same
function builds SX or MX graphs from symbols and computes numbers (DM) from numbers. These
helpers sort out the argument types at the entry points and convert numeric results back
to NumPy.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from tk_casadi.errors import DataError
from tk_casadi.validation import check_covariance, check_finite

__all__ = [
    "SYMBOLIC",
    "BufferCallback",
    "FunctionCallback",
    "ValueGradientCallback",
    "as_covariance",
    "as_matrix",
    "TINY",
    "col_plus_row",
    "flush_tiny",
    "is_symbolic",
    "numeric_dm",
    "numpy_outputs",
    "numpy_scalars",
    "symbolic_type",
]

#: The CasADi symbolic matrix types.
SYMBOLIC = (ca.SX, ca.MX)


def is_symbolic(x) -> bool:
    """True for CasADi SX or MX expressions."""
    return isinstance(x, SYMBOLIC)


def symbolic_type(*args):
    """The CasADi symbolic type among ``args`` (SX or MX), or None if all are numbers.

    Raises
    ------
    TypeError
        If SX and MX arguments are mixed (CasADi cannot combine them in one graph).
    """
    kinds = {type(a) for a in args if isinstance(a, SYMBOLIC)}
    if len(kinds) > 1:
        raise TypeError("cannot mix SX and MX arguments in one call")
    return kinds.pop() if kinds else None


def numeric_dm(name: str, x, shape: tuple[int, ...] | None = None) -> ca.DM:
    """A finite numeric argument as a DM, reshaped to ``shape`` (a size check first).

    Raises
    ------
    DataError
        Wrong number of entries, or NaN/Inf entries (named by position).
    """
    a = np.asarray(x, dtype=float)
    if shape is not None:
        if a.size != int(np.prod(shape)):
            raise DataError(f"{name} must have shape {shape}, got {a.shape}")
        a = a.reshape(shape)
    check_finite(name, a)
    return ca.DM(a)


def as_matrix(name: str, x, shape: tuple[int, int]):
    """Symbols are reshaped to ``shape`` (column vectors stay columns); numbers become DM."""
    if isinstance(x, SYMBOLIC):
        if x.numel() != shape[0] * shape[1]:
            raise DataError(f"{name} must have {shape[0]}x{shape[1]} entries, got {x.shape}")
        return ca.reshape(x, shape[0], shape[1]) if x.shape != shape else x
    return numeric_dm(name, x, shape)


def as_covariance(name: str, x, dim: int):
    """A covariance argument: symbols reshaped to (dim, dim) and left unchecked; numbers
    checked by :func:`~tk_casadi.validation.check_covariance` (finite, symmetric, positive
    semi-definite) and returned as DM.

    Raises
    ------
    DataError
        For a numeric argument of the wrong size or that is not a covariance matrix.
    """
    if isinstance(x, SYMBOLIC):
        return as_matrix(name, x, (dim, dim))
    a = np.asarray(x, dtype=float)
    if a.size != dim * dim:
        raise DataError(f"{name} must have shape ({dim}, {dim}), got {a.shape}")
    return ca.DM(check_covariance(name, a.reshape(dim, dim), dim))


def col_plus_row(c, r):
    """``c 1^T + 1 r^T`` for column vectors ``c`` (p) and ``r`` (q): a (p, q) matrix."""
    return ca.repmat(c, 1, r.shape[0]) + ca.repmat(r.T, c.shape[0], 1)


def numpy_outputs(numeric: bool, *xs):
    """NumPy arrays for numeric calls, the expressions unchanged otherwise.

    The first output (a mean) is flattened to 1-D; the others keep their matrix shape, so
    that (1, 1) covariances and (D, 1) cross-covariance factors keep documented shapes.
    """
    if not numeric:
        return xs
    res = [np.array(ca.DM(x), dtype=float) for x in xs]
    res[0] = res[0].reshape(-1)
    return tuple(res)


def numpy_scalars(numeric: bool, *xs):
    """Python floats for numeric calls, the expressions unchanged otherwise."""
    return tuple(float(x) for x in xs) if numeric else xs


#: Entries below this magnitude are set to zero by :func:`flush_tiny` (for matrices of
#: the form ``I + PSD``, i.e. 1e-20 relative to a diagonal of at least 1).
TINY = 1e-20


def flush_tiny(x, tiny: float = TINY):
    """``x`` with the entries of magnitude below ``tiny`` set to exactly zero.

    For the ``I + PSD`` matrices that moment matching hands to ``solve`` and ``det``.
    CasADi's QR (``casadi_house``, behind MX ``solve`` and ``det`` in CasADi 3.8.2) divides
    by the squared norm of the entries below the diagonal; when that norm is nonzero but
    below ~1e-308 the reflector becomes infinite and the result NaN: ``solve`` of
    ``[[1, 1e-160], [1e-160, 1]]`` is not finite, and an 18 x 18 reward matrix with
    condition number 3e3 and entries down to 5e-82 gave ``det = inf`` (products of tiny
    entries land in that band during the factorisation). Such entries come from the sine
    of an angle with a large variance (covariances ``~exp(-var/2)``); quadcopter rollouts
    turned NaN that way. Entries below 1e-20, against a diagonal of at least 1, change
    nothing in double precision; the mask has zero derivative.

    Parameters
    ----------
    x : DM, SX or MX matrix
    tiny : float

    Returns
    -------
    matrix of the same type and shape
    """
    return x * (ca.fabs(x) >= tiny)


class BufferCallback(ca.Callback):
    """A :class:`casadi.Callback` computed in NumPy on CasADi's own memory.

    Subclasses give ``sparsity_in`` and ``sparsity_out`` (sequences of
    :class:`casadi.Sparsity`, attributes or properties, known before ``construct``) and
    ``evaluate(*inputs)``, which receives every input as a 1-D array of its nonzeros and
    returns one array per output (column-major; ``None`` for a structurally zero output).
    ``eval_buffer`` reads and writes CasADi's buffers directly (CasADi passes None for an
    all-zero input or an output nobody needs); ``eval`` serves DM calls. The buffer path
    saves the DM conversions of every call: measured on an 8-variable IPOPT problem whose
    objective costs nothing, 0.69 -> 0.42 ms per iteration with an exact Hessian, 1.07 ->
    0.80 ms with a limited-memory one (one run each, the other core busy).
    """

    sparsity_in: tuple
    sparsity_out: tuple

    def get_n_in(self):
        return len(self.sparsity_in)

    def get_n_out(self):
        return len(self.sparsity_out)

    def get_sparsity_in(self, i):
        return self.sparsity_in[i]

    def get_sparsity_out(self, i):
        return self.sparsity_out[i]

    def has_eval_buffer(self):
        return True

    def eval_buffer(self, arg, res):
        if all(r is None for r in res):
            return 0
        # copies: the buffers live only for the call
        xs = [np.zeros(sp.nnz()) if a is None else np.frombuffer(a, dtype=float).copy()
              for a, sp in zip(arg, self.sparsity_in, strict=True)]
        for r, out in zip(res, self.evaluate(*xs), strict=True):
            if r is not None and out is not None:
                np.frombuffer(r, dtype=float)[:] = np.ravel(out, order="F")
        return 0

    def eval(self, arg):
        xs = [np.array(a.nonzeros(), dtype=float) for a in arg]
        return [ca.DM(sp, 0.0) if out is None else ca.DM(sp, np.ravel(out, order="F"))
                for sp, out in zip(self.sparsity_out, self.evaluate(*xs), strict=True)]


class FunctionCallback(BufferCallback):
    """A :class:`BufferCallback` around a Python function: ``fn(*inputs) -> outputs``, and
    optionally ``jacobian(name, opts) -> casadi.Function`` for its derivatives (CasADi's
    ``get_jacobian`` hook; the returned object is kept alive here)."""

    def __init__(self, name: str, sparsity_in, sparsity_out, fn, opts=None,
                 jacobian=None) -> None:
        ca.Callback.__init__(self)
        self.sparsity_in, self.sparsity_out = tuple(sparsity_in), tuple(sparsity_out)
        self._fn, self._make_jacobian = fn, jacobian
        self.construct(name, {} if opts is None else opts)

    def evaluate(self, *xs):
        return self._fn(*xs)

    def has_jacobian(self):
        return self._make_jacobian is not None

    def get_jacobian(self, name, inames, onames, opts):
        self._jacobian = self._make_jacobian(name, opts)
        return self._jacobian


class ValueGradientCallback(BufferCallback):
    """A scalar function of ``n_vars`` variables evaluated in NumPy, whose Jacobian is its
    exact gradient (for IPOPT objectives such as the GP and FITC likelihoods).

    Subclasses set ``n_vars``, define ``value(x) -> float`` and ``gradient(x) -> (n_vars,)``
    for a 1-D ``x``, and call ``self.construct(name, opts)`` at the end of ``__init__``.
    A subclass that also defines ``hessian(x) -> (n_vars, n_vars)`` (symmetric) and sets
    ``has_hessian = True`` gets second derivatives too: the gradient's Jacobian is then
    that Hessian, so IPOPT can run with ``hessian_approximation = exact``.
    """

    n_vars: int
    has_hessian: bool = False

    @property
    def sparsity_in(self):
        return (ca.Sparsity.dense(self.n_vars, 1),)

    @property
    def sparsity_out(self):
        return (ca.Sparsity.dense(1, 1),)

    def evaluate(self, x):
        return (self.value(x),)

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        # the Jacobian of (x) -> value has inputs (x, value) and output (1, n); its own
        # Jacobian, with inputs (x, value, gradient), is the Hessian (and a structurally
        # zero block for the nominal value)
        n = self.n_vars
        dense, empty = ca.Sparsity.dense, ca.Sparsity

        def hessian(hname, hopts):
            return FunctionCallback(hname, (dense(n, 1), empty(1, 1), empty(1, n)),
                                    (dense(n, n), empty(n, 1)),
                                    lambda x, *_: (self.hessian(x), None), hopts)

        self._jacobian = FunctionCallback(
            name, (dense(n, 1), empty(1, 1)), (dense(1, n),),
            lambda x, _: (self.gradient(x),), opts,
            jacobian=hessian if self.has_hessian else None)
        return self._jacobian
