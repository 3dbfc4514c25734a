"""What the full and the sparse GP models share: E independent SE-ARD GPs whose prediction
is a kernel expansion over a set of centres.

Both models predict with ``mean_a(x) = k_a(C, x)^T beta_a`` and the latent variance
``alpha_a^2 - k_a(C, x)^T iK_a k_a(C, x)``, and match moments with
:func:`~tk_casadi.gp.moment_matching.gp_moments_graph` on the same constants: for
:class:`~tk_casadi.gp.GPModel` the centres ``C`` are the training inputs and ``beta``,
``iK`` the exact posterior's; for :class:`~tk_casadi.gp.SparseGPModel` they are the
inducing inputs and the FITC weights and ``K_mm^-1 - Q^-1``. :class:`KernelExpansionGP`
holds that shared part once (as GPflow's models share a base); each model keeps its own
construction, fit record and likelihood.
"""

from __future__ import annotations

from functools import cached_property

import casadi as ca
import numpy as np

from tk_casadi.errors import DataError
from tk_casadi.gp.kernel import se_ard
from tk_casadi.gp.moment_matching import gp_moments_graph
from tk_casadi.symbolic import as_covariance, is_symbolic, symbolic_type
from tk_casadi.validation import check_finite

__all__ = ["KernelExpansionGP", "readonly"]


def readonly(A) -> np.ndarray:
    """A read-only float copy of ``A`` (the models' arrays can never change under them)."""
    A = np.array(A, dtype=float, copy=True)
    A.setflags(write=False)
    return A


def _num(name: str, v, shape: tuple[int, ...]) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.size != int(np.prod(shape)):
        raise DataError(f"{name} must have shape {shape}, got {a.shape}")
    a = a.reshape(shape)
    check_finite(name, a)
    return a


class KernelExpansionGP:
    """Base of the GP models: sizes, prediction and moment matching from ``centres``,
    ``posterior.beta`` (C, E), ``posterior.iK`` (E, C, C) and ``log_hyp`` (D+2, E).

    A subclass is a frozen dataclass with ``inputs``, ``targets``, ``log_hyp``,
    ``posterior`` and ``fit_report`` fields, sets ``_moment_fns`` to ``{}`` on
    construction, and says what its centres are (:attr:`centres`) and how its Functions
    are named. ``_SINGLE_INPUT_BY_FUNCTION``: whether :meth:`predict` at one input goes
    through :attr:`predict_function` (the full GP, as it always has) or through the NumPy
    batch formula (the sparse GP); the two agree to rounding.
    """

    _PREDICT_NAME = "gp_predict"
    _MOMENTS_NAME = "gp_moments"
    _SINGLE_INPUT_BY_FUNCTION = True

    # ----------------------------------------------------------------- what it is
    @property
    def centres(self) -> np.ndarray:
        """(C, D) the points the prediction's kernel expansion is over."""
        raise NotImplementedError

    @property
    def n_points(self) -> int:
        """Number of training points n."""
        return int(self.inputs.shape[0])

    @property
    def input_dim(self) -> int:
        """Input dimension D."""
        return int(self.inputs.shape[1])

    @property
    def output_dim(self) -> int:
        """Number of outputs E."""
        return int(self.targets.shape[1])

    @property
    def signal_to_noise(self) -> np.ndarray:
        """(E,) signal-to-noise ratios ``alpha_a / sigma_a``."""
        D = self.input_dim
        return np.exp(self.log_hyp[D] - self.log_hyp[D + 1])

    # ----------------------------------------------------------------- prediction
    @cached_property
    def predict_function(self) -> ca.Function:
        """``casadi.Function`` ``(x[D]) -> (mean[E], var[E])`` at a deterministic input.

        ``mean = k(C, x)^T beta``, ``var = alpha^2 - k(C, x)^T iK k(C, x)`` (the latent
        variance, no observation noise), over the model's :attr:`centres`. An MX graph
        with the data as constants, built once per model; callable with numbers (DM
        results), SX or MX symbols.
        """
        D, E = self.input_dim, self.output_dim
        x = ca.MX.sym("x", D)
        C = ca.DM(self.centres)
        means, variances = [], []
        for a in range(E):
            h = self.log_hyp[:, a]
            k = se_ard(C, x.T, h)  # (C, 1)
            means.append(ca.dot(ca.DM(self.posterior.beta[:, a]), k))
            variances.append(np.exp(2.0 * h[D]) - ca.bilin(ca.DM(self.posterior.iK[a]), k, k))
        return ca.Function(self._PREDICT_NAME, [x],
                           [ca.vertcat(*means), ca.vertcat(*variances)], ["x"],
                           ["mean", "var"])

    def predict(self, x, include_noise: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Numeric prediction at one input (D,) or a batch (N, D).

        Parameters
        ----------
        x : (D,) or (N, D) array_like
        include_noise : bool
            Add the observation-noise variance ``sigma_a^2`` to the latent variance.

        Returns
        -------
        mean, var : (E,) each for one input, (N, E) each for a batch.
        """
        D, E = self.input_dim, self.output_dim
        xa = np.asarray(x, dtype=float)
        if xa.ndim not in (1, 2) or xa.shape[-1] != D:
            raise DataError(f"x must have shape ({D},) or (N, {D}), got {xa.shape}")
        check_finite("x", xa)
        noise = np.exp(2.0 * self.log_hyp[D + 1]) if include_noise else 0.0
        if xa.ndim == 1 and self._SINGLE_INPUT_BY_FUNCTION:
            mean, var = self.predict_function(xa)
            return np.array(mean).reshape(-1), np.array(var).reshape(-1) + noise
        xb = xa[None, :] if xa.ndim == 1 else xa
        mean = np.empty((xb.shape[0], E))
        var = np.empty((xb.shape[0], E))
        for a in range(E):
            Ks = se_ard(xb, self.centres, self.log_hyp[:, a])
            mean[:, a] = Ks @ self.posterior.beta[:, a]
            var[:, a] = np.exp(2.0 * self.log_hyp[D, a]) - ((Ks @ self.posterior.iK[a]) * Ks).sum(1)
        var = var + noise
        return (mean[0], var[0]) if xa.ndim == 1 else (mean, var)

    # ------------------------------------------------------------ moment matching
    def _moments_graph(self, m, s, model_uncertainty: bool = True):
        post = self.posterior
        iK = [ca.DM(post.iK[a]) for a in range(self.output_dim)] if model_uncertainty else None
        return gp_moments_graph(ca.DM(self.centres), ca.DM(post.beta), iK,
                                ca.DM(self.log_hyp), m, s, model_uncertainty)

    def _moments_function(self, model_uncertainty: bool = True) -> ca.Function:
        """``(m[D], s[D, D]) -> (M[E], S[E, E], V[D, E])``, cached per model."""
        cache = self._moment_fns
        key = bool(model_uncertainty)
        if key not in cache:
            D = self.input_dim
            m = ca.MX.sym("m", D)
            s = ca.MX.sym("s", D, D)
            M, S, V = self._moments_graph(m, s, key)
            cache[key] = ca.Function(self._MOMENTS_NAME, [m, s], [M, S, V], ["m", "s"],
                                     ["M", "S", "V"])
        return cache[key]

    def _moments(self, m, s, model_uncertainty: bool = True):
        """Predictive moments at ``x ~ N(m, s)``: NumPy arrays for numbers, CasADi
        expressions of the symbols' type otherwise (see the models' ``moments``)."""
        D = self.input_dim
        kind = symbolic_type(m, s)
        if kind is not None:
            mm = ca.reshape(m, D, 1) if is_symbolic(m) else ca.DM(_num("m", m, (D,)))
            ss = as_covariance("s", s, D)
            if kind is ca.MX:
                return tuple(self._moments_function(model_uncertainty)(mm, ss))
            return self._moments_graph(mm, ss, model_uncertainty)  # MX solve has no SX form
        M, S, V = self._moments_function(model_uncertainty)(
            _num("m", m, (D,)), np.array(as_covariance("s", s, D)))
        return np.array(M).reshape(-1), np.array(S), np.array(V)
