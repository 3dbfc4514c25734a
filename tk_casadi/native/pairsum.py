"""A compiled pair-sum routine for the O(n^2) part of exact moment matching.

(Not to be confused with the covariance function, :mod:`tk_casadi.gp.kernel`: "kernel"
here would mean a compute kernel, so the module is called the pair sum.)

The predictive covariance of a GP at an uncertain input needs, for every pair of outputs,

    s = sum_ij W_ij exp(u_i + w_j + (A B^T)_ij)

over n training points (``A``, ``B``: n x K with K = D + small; ``W``: n x n data-only
weights such as ``beta_a beta_b^T - iK_a``). Built from MX operations this costs a GEMM in
CasADi's generic sparse loop (about 12x slower than BLAS here), an n x n ``exp`` and a
reduction, each with n x n temporaries, and three times that again in reverse mode.

This module writes the same computation as one C function with no n x n temporaries,
compiled with ``-O3 -march=native -ffast-math`` so that ``exp`` vectorises through glibc's
libmvec, together with its forward derivative (``fwd1_``) and adjoint (``adj1_``), and loads
it with :func:`casadi.external`. CasADi then differentiates through it like any other node.
It is hand-written because no library offers this fused reduction; it is checked against
the pure-MX formula and finite differences in the tests.

The rollout's default is now :mod:`tk_casadi.native.fused_moments`, which compiles the whole
n-point part of a GP-moments step; this pair sum remains for the benchmark's
previous-default variants and as a building block of
:func:`tk_casadi.gp.moment_matching.gp_moments_graph`.

Compiling, caching and loading are :mod:`tk_casadi.native.compiled`'s: if anything fails there,
:func:`pair_sum` returns None (after a :class:`~tk_casadi.errors.CompiledCodeWarning`) and
callers fall back to the pure-MX graph.
"""

from __future__ import annotations

from functools import cache

import casadi as ca

from tk_casadi.native.compiled import compile_library, disabled, load_external

__all__ = ["library_path", "pair_sum", "pair_sum_mx"]

_SOURCE = r"""
#include <math.h>
#include <string.h>
typedef long long int casadi_int;
#define N @N@
#define K @K@
#define NAME @NAME@
#define CAT(a, b) a##b
#define XCAT(a, b) CAT(a, b)
#define EXPORT __attribute__((visibility("default")))

static const casadi_int s_nk[3] = {N, K, 1};
static const casadi_int s_n1[3] = {N, 1, 1};
static const casadi_int s_nn[3] = {N, N, 1};
static const casadi_int s_11[3] = {1, 1, 1};
static const double ZEROS[(N * N > N * K) ? N * N : N * K];

#define IN(p) ((p) ? (p) : ZEROS)

static const casadi_int* sp_in5(casadi_int i) {
  switch (i) { case 0: case 1: return s_nk; case 2: case 3: return s_n1;
               case 4: return s_nn; default: return 0; }
}

/* ---------------------------------------------------------------- forward */
EXPORT int NAME(const double** arg, double** res, casadi_int* iw, double* w, int mem) {
  const double *A = IN(arg[0]), *B = IN(arg[1]), *u = IN(arg[2]), *v = IN(arg[3]),
               *W = IN(arg[4]);
  double total = 0.0;
  for (casadi_int j = 0; j < N; ++j) {
    double bj[K];
    for (int k = 0; k < K; ++k) bj[k] = B[j + k * N];
    const double c = v[j];
    const double* Wj = W + j * N;
    double acc = 0.0;
#pragma omp simd reduction(+:acc)
    for (casadi_int i = 0; i < N; ++i) {
      double t = u[i] + c;
      for (int k = 0; k < K; ++k) t += A[i + k * N] * bj[k];
      acc += Wj[i] * exp(t);
    }
    total += acc;
  }
  if (res[0]) res[0][0] = total;
  return 0;
}
EXPORT casadi_int XCAT(NAME, _n_in)(void) { return 5; }
EXPORT casadi_int XCAT(NAME, _n_out)(void) { return 1; }
EXPORT const casadi_int* XCAT(NAME, _sparsity_in)(casadi_int i) { return sp_in5(i); }
EXPORT const casadi_int* XCAT(NAME, _sparsity_out)(casadi_int i) { return i == 0 ? s_11 : 0; }
EXPORT int XCAT(NAME, _work)(casadi_int* a, casadi_int* r, casadi_int* iw, casadi_int* w) {
  if (a) *a = 5; if (r) *r = 1; if (iw) *iw = 0; if (w) *w = 0; return 0;
}

/* ------------------------------------------------------- forward derivative */
EXPORT int XCAT(fwd1_, NAME)(const double** arg, double** res, casadi_int* iw, double* w,
                             int mem) {
  const double *A = IN(arg[0]), *B = IN(arg[1]), *u = IN(arg[2]), *v = IN(arg[3]),
               *W = IN(arg[4]);
  const double *dA = IN(arg[6]), *dB = IN(arg[7]), *du = IN(arg[8]), *dv = IN(arg[9]),
               *dW = IN(arg[10]);
  double total = 0.0;
  for (casadi_int j = 0; j < N; ++j) {
    double bj[K], dbj[K];
    for (int k = 0; k < K; ++k) { bj[k] = B[j + k * N]; dbj[k] = dB[j + k * N]; }
    const double c = v[j], dc = dv[j];
    const double *Wj = W + j * N, *dWj = dW + j * N;
    double acc = 0.0;
#pragma omp simd reduction(+:acc)
    for (casadi_int i = 0; i < N; ++i) {
      double t = u[i] + c, dt = du[i] + dc;
      for (int k = 0; k < K; ++k) {
        t += A[i + k * N] * bj[k];
        dt += dA[i + k * N] * bj[k] + A[i + k * N] * dbj[k];
      }
      const double e = exp(t);
      acc += e * (Wj[i] * dt + dWj[i]);
    }
    total += acc;
  }
  if (res[0]) res[0][0] = total;
  return 0;
}
EXPORT casadi_int XCAT(XCAT(fwd1_, NAME), _n_in)(void) { return 11; }
EXPORT casadi_int XCAT(XCAT(fwd1_, NAME), _n_out)(void) { return 1; }
EXPORT const casadi_int* XCAT(XCAT(fwd1_, NAME), _sparsity_in)(casadi_int i) {
  if (i == 5) return s_11;
  return sp_in5(i < 5 ? i : i - 6);
}
EXPORT const casadi_int* XCAT(XCAT(fwd1_, NAME), _sparsity_out)(casadi_int i) {
  return i == 0 ? s_11 : 0;
}
EXPORT int XCAT(XCAT(fwd1_, NAME), _work)(casadi_int* a, casadi_int* r, casadi_int* iw,
                                          casadi_int* w) {
  if (a) *a = 11; if (r) *r = 1; if (iw) *iw = 0; if (w) *w = 0; return 0;
}

/* ------------------------------------------------------------------ adjoint */
/* Columns j are processed in blocks of JB so that the n x K adjoint of A is swept once
   per block rather than once per column (the loop is memory-bound otherwise). */
#define JB 8
EXPORT int XCAT(adj1_, NAME)(const double** arg, double** res, casadi_int* iw, double* w,
                             int mem) {
  const double *A = IN(arg[0]), *B = IN(arg[1]), *u = IN(arg[2]), *v = IN(arg[3]),
               *W = IN(arg[4]);
  const double seed = arg[6] ? arg[6][0] : 0.0;
  /* work: g (JB N), then scratch for unrequested rA (N K) and ru (N) */
  double* g = w;
  double* rA = res[0] ? res[0] : w + JB * N;
  double* ru = res[2] ? res[2] : w + JB * N + N * K;
  double* rB = res[1];
  double* rv = res[3];
  double* rW = res[4];
  memset(rA, 0, sizeof(double) * N * K);
  memset(ru, 0, sizeof(double) * N);
  for (casadi_int j0 = 0; j0 < N; j0 += JB) {
    const int nb = (N - j0 < JB) ? (int)(N - j0) : JB;
    double bj[JB][K];
    for (int jj = 0; jj < nb; ++jj) {
      const casadi_int j = j0 + jj;
      for (int k = 0; k < K; ++k) bj[jj][k] = B[j + k * N];
      const double c = v[j];
      const double* Wj = W + j * N;
      double* gj = g + jj * N;
#pragma omp simd
      for (casadi_int i = 0; i < N; ++i) {
        double t = u[i] + c;
        for (int k = 0; k < K; ++k) t += A[i + k * N] * bj[jj][k];
        gj[i] = exp(t);
      }
      if (rW) {
        double* rWj = rW + j * N;
#pragma omp simd
        for (casadi_int i = 0; i < N; ++i) rWj[i] = seed * gj[i];
      }
      double gv = 0.0;
#pragma omp simd reduction(+:gv)
      for (casadi_int i = 0; i < N; ++i) {
        gj[i] *= seed * Wj[i];
        ru[i] += gj[i];
        gv += gj[i];
      }
      if (rv) rv[j] = gv;
    }
    for (int k = 0; k < K; ++k) {
      const double* Ak = A + k * N;
      double* rAk = rA + k * N;
      double acc[JB] = {0};
      if (nb == JB) {  /* one sweep over rA for the whole block */
        double bk[JB];
        for (int jj = 0; jj < JB; ++jj) bk[jj] = bj[jj][k];
#pragma omp simd reduction(+:acc[:JB])
        for (casadi_int i = 0; i < N; ++i) {
          double t = 0.0;
          for (int jj = 0; jj < JB; ++jj) {
            const double gi = g[jj * N + i];
            t += gi * bk[jj];
            acc[jj] += gi * Ak[i];
          }
          rAk[i] += t;
        }
      } else {
        for (int jj = 0; jj < nb; ++jj) {
          const double* gj = g + jj * N;
          const double bk = bj[jj][k];
          double a = 0.0;
#pragma omp simd reduction(+:a)
          for (casadi_int i = 0; i < N; ++i) {
            rAk[i] += gj[i] * bk;
            a += gj[i] * Ak[i];
          }
          acc[jj] = a;
        }
      }
      if (rB) for (int jj = 0; jj < nb; ++jj) rB[j0 + jj + k * N] = acc[jj];
    }
  }
  return 0;
}
EXPORT casadi_int XCAT(XCAT(adj1_, NAME), _n_in)(void) { return 7; }
EXPORT casadi_int XCAT(XCAT(adj1_, NAME), _n_out)(void) { return 5; }
EXPORT const casadi_int* XCAT(XCAT(adj1_, NAME), _sparsity_in)(casadi_int i) {
  if (i == 5 || i == 6) return s_11;
  return sp_in5(i);
}
EXPORT const casadi_int* XCAT(XCAT(adj1_, NAME), _sparsity_out)(casadi_int i) {
  return sp_in5(i);
}
EXPORT int XCAT(XCAT(adj1_, NAME), _work)(casadi_int* a, casadi_int* r, casadi_int* iw,
                                          casadi_int* w) {
  if (a) *a = 7; if (r) *r = 5; if (iw) *iw = 0; if (w) *w = JB * N + N * K + N; return 0;
}
"""


def _source(n: int, k: int) -> tuple[str, str]:
    name = f"tk_pairsum_{n}_{k}"
    return name, _SOURCE.replace("@N@", str(n)).replace("@K@", str(k)).replace("@NAME@", name)


def library_path(n: int, k: int) -> str | None:
    """Path of the compiled pair-sum library for sizes ``(n, k)`` (built if needed), or None.

    For code that links against the routine itself (e.g. CasADi ``jit`` in the benchmarks).
    """
    if disabled():
        return None
    return compile_library(*_source(int(n), int(k)))


@cache
def pair_sum(n: int, k: int) -> ca.Function | None:
    """The compiled pair sum ``(A[n,k], B[n,k], u[n], w[n], W[n,n]) -> s`` or None.

    ``s = sum_ij W_ij exp(u_i + w_j + (A B^T)_ij)``. None when compiled code is unavailable
    (see :mod:`tk_casadi.native.compiled`; ``TK_CASADI_PURE_MX=1`` disables it).
    """
    return load_external(*_source(int(n), int(k)))


def pair_sum_mx(A, B, u, w, W):
    """The same reduction from plain CasADi operations (reference and fallback)."""
    n = A.shape[0]
    ones = ca.DM.ones(n, 1)
    logQ = ca.mtimes(ca.horzcat(A, u, ones), ca.horzcat(B, ones, w).T)
    return ca.dot(W, ca.exp(logQ))
