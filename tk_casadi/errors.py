"""Typed errors and warnings raised by tk_casadi."""

from __future__ import annotations

import numpy as np

__all__ = ["DataError", "JitterWarning", "NotPositiveDefiniteError", "check_finite"]


class DataError(ValueError):
    """Training or query data is malformed: wrong shape, NaN/Inf entries, too few points."""


class NotPositiveDefiniteError(np.linalg.LinAlgError):
    """A kernel matrix stayed non-positive-definite after the allowed jitter."""


class JitterWarning(RuntimeWarning):
    """Jitter was added to a kernel matrix to make its Cholesky factorisation succeed."""


def check_finite(name: str, A: np.ndarray) -> None:
    """Raise :class:`DataError` naming the rows and columns of non-finite entries of ``A``."""
    bad = ~np.isfinite(A)
    if bad.any():
        idx = np.argwhere(bad)
        rows = sorted({int(i[0]) for i in idx}) if A.ndim > 1 else sorted({int(i) for i in idx})
        cols = sorted({int(i[1]) for i in idx}) if A.ndim > 1 else []
        shown = rows[:10]
        more = f" (and {len(rows) - 10} more)" if len(rows) > 10 else ""
        where = f"rows {shown}{more}" + (f", columns {cols}" if cols else "")
        raise DataError(f"{name} has {int(bad.sum())} non-finite (NaN/Inf) entries at {where}")
