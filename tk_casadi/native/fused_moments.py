"""Compiled GP moment matching: the whole n-point part of one GP-moments step in C.

Exact moment matching of E SE-ARD GPs at ``x ~ N(m, s)``
(:func:`tk_casadi.moments.gp_moments_graph`)
splits into small D x D algebra (``B_a = iL s iL + I``, ``R_ab``, their determinants and
solves) and work over the n training points: the centred inputs ``q_i = x_i - m``, the mean
weights ``exp(-q_i^T P_a q_i / 2)``, and for every output pair the n x n sum

    S_ab = sum_ij W_ab,ij exp(c_ab + q_i^T U_ab q_i + q_j^T V_ab q_j + q_i^T C_ab q_j),
    W_ab = beta_a beta_b^T - delta_ab iK_a,

with ``P_a = iL_a B_a^-1 iL_a``, ``U_ab = L_a^-1 (Qm - L_a / 2) L_a^-1``,
``V_ab = L_b^-1 (Qm - L_b / 2) L_b^-1``, ``C_ab = 2 L_a^-1 Qm L_b^-1``,
``Qm = R_ab^-1 s / 2``, ``L_a = diag(ell_a^2)``, ``c_ab = 2 log alpha_a + 2 log alpha_b``.
:func:`fused_gp_moments` keeps the D x D algebra as MX operations and sends all n-point work
to one compiled routine, so that neither CasADi's forward nor its reverse sweep touches an
n x D matrix. (The pair sum of :mod:`tk_casadi.native.pairsum` fused only the n x n sum;
the n x D products around it, ``u``, ``w`` and their adjoints, stayed MX nodes, and with the
kernel's own adjoint re-evaluating every ``exp``, return + gradient cost 4x the return.)

The routine, ``(m, P, U, V, C, c, X, beta[, iK]) -> (Msum, Vsum, S, G)``:

* ``Msum_a = sum_i lb_ai`` and ``Vsum_a = sum_i lb_ai q_i`` with
  ``lb_ai = beta_ai exp(-q_i^T P_a q_i / 2)``; then ``M_a = c_a Msum_a`` and
  ``V_a = c_a P_a Vsum_a`` (``c_a = alpha_a^2 / sqrt(det B_a)``) in MX;
* ``S`` (E(E+1)/2): the pair sums above, pairs ordered ``(0,0), (1,0), (1,1), (2,0), ...``;
* ``G`` (3D^2 + D, E(E+1)/2): the gradient of each ``S_p`` with respect to ``U_p``,
  ``V_p``, ``C_p`` (column-major) and ``m``. It is computed only when something uses it:
  CasADi passes a null pointer for an unused output, so the return alone never pays for it.
  Reverse mode (``adj1_``) reads the gradient from this output instead of a second pass over
  the n x n pairs, so return + gradient costs one pass that yields both; the mean terms are
  O(n D^2) and are recomputed. ``fwd1_`` gives forward derivatives the same way.

Diagonal pairs with ``U == V`` and a symmetric ``C`` (as :func:`fused_gp_moments` passes
them) are summed over the upper triangle only; ``iK_a`` is read as symmetric (its upper
triangle). Second derivatives and derivatives with respect to the training data
(``X``, ``beta``, ``iK``) are not provided: the derivative routines return an error, which
CasADi raises, rather than a wrong number. The data must be numbers (they are compiled
into nothing, but the routine's derivative rules treat them as constants).

The training-set size, dimensions and the model-uncertainty switch are compile-time
constants: one library per ``(n, D, E, model_uncertainty)``, compiled once and cached by
:func:`tk_casadi.native.compiled.compile_library` (about a second). Without a C compiler,
:func:`compiled_gp_moments` returns None and callers use the pure-MX graph.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from tk_casadi.errors import DataError
from tk_casadi.gp.moment_matching import GP2_JITTER
from tk_casadi.native.compiled import load_external
from tk_casadi.symbolic import flush_tiny

__all__ = ["fused_gp_moments", "compiled_gp_moments", "pair_index"]


_SOURCE = r"""
/* tk_casadi.native.fused_moments: see the module docstring. */
#include <math.h>
#include <string.h>
#include <stdint.h>
#include <stdlib.h>
typedef long long int casadi_int;
#define N @N@
#define D @D@
#define E @E@
#define MU @MU@
#define NAME @NAME@
#define NP (E * (E + 1) / 2)
#define NG (3 * D * D + D)
#define N_IN 6 /* m, P, U, V, C, c; the data are held by the library (NAME_config) */
#define LD ((N + 7) / 8 * 8) /* leading dimension of the n-row work arrays */
#ifndef JB
#define JB 4 /* columns per block in the pair sums (8 defeats gcc 12's vectoriser) */
#endif
#define N_OUT 4
#define CAT(a, b) a##b
#define XCAT(a, b) CAT(a, b)
#define EXPORT __attribute__((visibility("default")))
#define MAX2(a, b) ((a) > (b) ? (a) : (b))
#define ZSIZE MAX2(MAX2(N * D, N * E), MAX2(D * D * MAX2(E, NP), NG * NP))

static const double ZEROS[ZSIZE];
#define IN(p) ((p) ? (p) : ZEROS)

/* 8 doubles as one GCC vector (one AVX-512 register; two or four registers on narrower
   CPUs, which gcc lowers to); the unaligned, aliasing variant is for loads and stores. */
typedef double v8 __attribute__((vector_size(64)));
typedef double v8u __attribute__((vector_size(64), aligned(8), __may_alias__));
static inline v8 vload(const double* p) { return *(const v8u*)p; }
static inline void vstore(double* p, v8 v) { *(v8u*)p = v; }
static inline v8 vzero(void) { v8 z = {0, 0, 0, 0, 0, 0, 0, 0}; return z; }
static inline double vsum(v8 v) {
  return ((v[0] + v[1]) + (v[2] + v[3])) + ((v[4] + v[5]) + (v[6] + v[7]));
}

static const casadi_int sp_m[3] = {D, 1, 1}, sp_P[3] = {D, D * E, 1},
                        sp_Q[3] = {D, D * NP, 1}, sp_c[3] = {NP, 1, 1},
                        sp_M[3] = {E, 1, 1},
                        sp_V[3] = {D, E, 1}, sp_S[3] = {NP, 1, 1}, sp_G[3] = {NG, NP, 1};

static const casadi_int* sp_in(casadi_int i) {
  switch (i) {
    case 0: return sp_m; case 1: return sp_P; case 2: case 3: case 4: return sp_Q;
    case 5: return sp_c; default: return 0;
  }
}
static const casadi_int* sp_out(casadi_int i) {
  switch (i) {
    case 0: return sp_M; case 1: return sp_V; case 2: return sp_S; case 3: return sp_G;
    default: return 0;
  }
}

/* ------------------------------------------------------------ training data */
/* X (N x D), beta (N x E) and, with MU, iK (N x N E), column-major, copied from the
   addresses given as config arguments when CasADi creates the external (from a private
   copy of this library per data set, so that these globals belong to one model). Freed
   when the last external of this library (NAME, fwd1_NAME, adj1_NAME) is destroyed. */
static double *g_X = 0, *g_beta = 0, *g_iK = 0;
static int g_refs = 0;

static void free_data(void) {
  free(g_X);
  free(g_beta);
  free(g_iK);
  g_X = g_beta = g_iK = 0;
}
static double* copy_from(const char* addr, size_t count) {
  char* end = 0;
  const unsigned long long a = strtoull(addr, &end, 10);
  if (!a || !end || *end) return 0;
  double* out = (double*)malloc(sizeof(double) * count);
  if (out) memcpy(out, (const void*)(uintptr_t)a, sizeof(double) * count);
  return out;
}
/* argv: [library path, address of X, of beta, of iK (with MU)] */
EXPORT int XCAT(NAME, _config)(int argc, const char** argv) {
  if (g_X || argc != 3 + MU) return 1;  /* one data set per library copy */
  g_X = copy_from(argv[1], (size_t)N * D);
  g_beta = copy_from(argv[2], (size_t)N * E);
  if (MU) g_iK = copy_from(argv[3], (size_t)N * N * E);
  if (!g_X || !g_beta || (MU && !g_iK)) {
    free_data();
    return 1;
  }
  return 0;
}
#define REFCOUNT(F)                                                        \
  EXPORT void XCAT(F, _incref)(void) { ++g_refs; }                          \
  EXPORT void XCAT(F, _decref)(void) { if (--g_refs == 0) free_data(); }
REFCOUNT(NAME)
REFCOUNT(XCAT(fwd1_, NAME))
REFCOUNT(XCAT(adj1_, NAME))
#define HAVE_DATA (g_X && g_beta && (!MU || g_iK))

static int any_nonzero(const double* x, casadi_int n) {
  if (!x) return 0;
  for (casadi_int i = 0; i < n; ++i) if (x[i] != 0.0) return 1;
  return 0;
}

/* q = X - 1 m^T (N x D, column-major) */
static void centre(const double* X, const double* m, double* q) {
  for (int k = 0; k < D; ++k) {
    for (casadi_int i = 0; i < N; ++i) q[k * LD + i] = X[k * N + i] - m[k];
    for (casadi_int i = N; i < LD; ++i) q[k * LD + i] = 0.0;
  }
}

/* out_i = q_i^T M q_i (+ add), 8 rows at a time, over the upper triangle of M + M^T */
static void quad_rows(const double* q, const double* M, double add, double* out) {
  double Ms[D * D];
  for (int k = 0; k < D; ++k) {
    Ms[k + k * D] = M[k + k * D];
    for (int l = k + 1; l < D; ++l) Ms[l + k * D] = M[k + l * D] + M[l + k * D];
  }
  for (casadi_int i0 = 0; i0 < LD; i0 += 8) {
    v8 acc = vzero() + add;
    for (int k = 0; k < D; ++k) {
      const v8 qk = vload(q + k * LD + i0);
      const double* Mk = Ms + k * D;
      v8 t = Mk[k] * qk;
      for (int l = k + 1; l < D; ++l) t += Mk[l] * vload(q + l * LD + i0);
      acc += t * qk;
    }
    vstore(out + i0, acc);
  }
}

/* A = q M (N x D), 8 rows and 4 columns at a time */
static void times_small(const double* q, const double* M, double* A) {
  for (casadi_int i0 = 0; i0 < LD; i0 += 8) {
    int l = 0;
    for (; l + 4 <= D; l += 4) {
      const double *M0 = M + l * D, *M1 = M0 + D, *M2 = M1 + D, *M3 = M2 + D;
      v8 a0 = vzero(), a1 = vzero(), a2 = vzero(), a3 = vzero();
      for (int k = 0; k < D; ++k) {
        const v8 qk = vload(q + k * LD + i0);
        a0 += M0[k] * qk;
        a1 += M1[k] * qk;
        a2 += M2[k] * qk;
        a3 += M3[k] * qk;
      }
      vstore(A + l * LD + i0, a0);
      vstore(A + (l + 1) * LD + i0, a1);
      vstore(A + (l + 2) * LD + i0, a2);
      vstore(A + (l + 3) * LD + i0, a3);
    }
    for (; l < D; ++l) {
      const double* Ml = M + l * D;
      v8 a = vzero();
      for (int k = 0; k < D; ++k) a += Ml[k] * vload(q + k * LD + i0);
      vstore(A + l * LD + i0, a);
    }
  }
}

/* out (D x D) = sum_i v_i q_i q_i^T */
static void weighted_outer(const double* q, const double* v, double* out) {
  for (int l = 0; l < D; ++l)
    for (int k = 0; k <= l; ++k) {
      const double *qk = q + k * LD, *ql = q + l * LD;
      double acc = 0.0;
#pragma omp simd reduction(+:acc)
      for (casadi_int i = 0; i < N; ++i) acc += v[i] * qk[i] * ql[i];
      out[k + l * D] = acc;
      out[l + k * D] = acc;
    }
}

/* out (D) = sum_i v_i q_i */
static void weighted_sum(const double* q, const double* v, double* out) {
  for (int k = 0; k < D; ++k) {
    const double* qk = q + k * LD;
    double acc = 0.0;
#pragma omp simd reduction(+:acc)
    for (casadi_int i = 0; i < N; ++i) acc += v[i] * qk[i];
    out[k] = acc;
  }
}

/* ------------------------------------------------------------------ pair sums */
/* One pair: sum_j sum_{i < iend(j)} W_ij exp(al_i + be_j + A_i . q_j), W_ij = wa_i wb_j - K_ij
   (K null: no K term), iend(j) = N, or j when upper (the strict upper triangle; then
   dg_j = W_jj exp(t_jj) is returned too). With grad, also gu_i = sum_j g_ij,
   gw_j = sum_i g_ij and Gq_i = sum_j g_ij q_j over the same index set, g_ij the summands.
   Columns are taken JB at a time and rows 8 at a time, as GCC vectors (v8): (1) the
   exponents of the block into T (each 8-row slice of A loaded once for the JB columns),
   (2) exp over T in a loop without other live registers (the vector exp is a call that
   clobbers them), (3) weights and accumulations, the JB columns' weights kept in registers
   while each column of Gq is updated. Work arrays have LD = N rounded up to 8 rows, the
   padding rows of q, A and al being 0, so that (1) and (2) need no remainder loops; (3)
   takes its last rows (fewer than 8) one at a time. The loops are written on vectors rather
   than left to gcc's vectoriser: with D > 16 gcc 12 did not unroll the k loops and
   vectorised each length-D dot product instead (horizontal sums, 2x slower). */
static double pair_sum(const double* q, const double* A, const double* al, const double* be,
                       const double* wa, const double* wb, const double* K, int upper,
                       int grad, double* T, double* gu, double* gw, double* Gq, double* dg) {
  double total = 0.0;
  if (grad) {
    memset(gu, 0, sizeof(double) * LD);
    memset(Gq, 0, sizeof(double) * LD * D);
  }
  for (casadi_int j0 = 0; j0 < N; j0 += JB) {
    const int nb = (N - j0 < JB) ? (int)(N - j0) : JB;
    /* rows whose exponents are needed: all, or up to the end of this diagonal block */
    const casadi_int ilen = upper ? ((j0 + JB + 7) / 8 * 8 < LD ? (j0 + JB + 7) / 8 * 8 : LD)
                                  : LD;
    double qb[JB][D], bb[JB], wbb[JB], kmask[JB];
    const double* Kb[JB];
    for (int jj = 0; jj < JB; ++jj) {  /* columns past N repeat column j0 with weight 0 */
      const casadi_int j = j0 + (jj < nb ? jj : 0);
      for (int k = 0; k < D; ++k) qb[jj][k] = q[k * LD + j];
      bb[jj] = be[j];
      wbb[jj] = jj < nb ? wb[j] : 0.0;
      kmask[jj] = jj < nb ? 1.0 : 0.0;
      Kb[jj] = K ? K + j * N : 0;
    }
    /* (1) exponents, 8 rows at a time: one load of A per k for the JB columns */
    for (casadi_int i0 = 0; i0 < ilen; i0 += 8) {
      const v8 a0 = vload(al + i0);
      v8 t[JB];
      _Pragma("GCC unroll 8") for (int jj = 0; jj < JB; ++jj) t[jj] = a0 + bb[jj];
      for (int k = 0; k < D; ++k) {
        const v8 ak = vload(A + k * LD + i0);
        _Pragma("GCC unroll 8") for (int jj = 0; jj < JB; ++jj) t[jj] += ak * qb[jj][k];
      }
      _Pragma("GCC unroll 8") for (int jj = 0; jj < JB; ++jj) vstore(T + jj * LD + i0, t[jj]);
    }
    /* (2) exp */
    for (int jj = 0; jj < nb; ++jj) {
      double* Tj = T + jj * LD;
#pragma omp simd
      for (casadi_int i = 0; i < ilen; ++i) Tj[i] = exp(Tj[i]);
    }
    /* (3) weights and sums */
    if (!grad) {
      for (int jj = 0; jj < nb; ++jj) {
        const casadi_int j = j0 + jj;
        const casadi_int iend = upper ? j : N;
        const double* Tj = T + jj * LD;
        double acc = 0.0;
        if (K) {
          const double* Kj = Kb[jj];
          const double wbj = wbb[jj];
#pragma omp simd reduction(+:acc)
          for (casadi_int i = 0; i < iend; ++i) acc += (wa[i] * wbj - Kj[i]) * Tj[i];
        } else {
#pragma omp simd reduction(+:acc)
          for (casadi_int i = 0; i < iend; ++i) acc += wa[i] * Tj[i];
          acc *= wbb[jj];
        }
        total += acc;
        if (upper) dg[j] = (wa[j] * wbb[jj] - (K ? Kb[jj][j] : 0.0)) * Tj[j];
      }
      continue;
    }
    double gwb[JB];
    const casadi_int irect = upper ? j0 : N;  /* rows common to all columns of the block */
    const casadi_int ivec = irect / 8 * 8;    /* of which in whole 8-row vectors */
    {
      v8 gwv[JB];
      _Pragma("GCC unroll 8") for (int jj = 0; jj < JB; ++jj) gwv[jj] = vzero();
      for (casadi_int i0 = 0; i0 < ivec; i0 += 8) {
        const v8 wai = vload(wa + i0);
        v8 g[JB], gsum = vzero();
        _Pragma("GCC unroll 8")
        for (int jj = 0; jj < JB; ++jj) {
          v8 w = wai * wbb[jj];
          if (K) w -= kmask[jj] * vload(Kb[jj] + i0);
          g[jj] = w * vload(T + jj * LD + i0);
          gsum += g[jj];
          gwv[jj] += g[jj];
        }
        vstore(gu + i0, vload(gu + i0) + gsum);
        for (int k = 0; k < D; ++k) {
          v8 acc = vload(Gq + k * LD + i0);
          _Pragma("GCC unroll 8") for (int jj = 0; jj < JB; ++jj) acc += g[jj] * qb[jj][k];
          vstore(Gq + k * LD + i0, acc);
        }
      }
      _Pragma("GCC unroll 8") for (int jj = 0; jj < JB; ++jj) gwb[jj] = vsum(gwv[jj]);
    }
    for (casadi_int i = ivec; i < irect; ++i) {  /* the remaining rows, one at a time */
      double gui = 0.0;
      for (int jj = 0; jj < JB; ++jj) {
        const double g = (wa[i] * wbb[jj] - (K ? kmask[jj] * Kb[jj][i] : 0.0)) * T[jj * LD + i];
        gui += g;
        gwb[jj] += g;
        for (int k = 0; k < D; ++k) Gq[k * LD + i] += g * qb[jj][k];
      }
      gu[i] += gui;
    }
    if (upper) {  /* the triangle inside the diagonal block, and the diagonal */
      for (int jj = 0; jj < nb; ++jj) {
        const casadi_int j = j0 + jj;
        const double* Tj = T + jj * LD;
        for (casadi_int i = j0; i < j; ++i) {
          const double g = (wa[i] * wbb[jj] - (K ? Kb[jj][i] : 0.0)) * Tj[i];
          gu[i] += g;
          gwb[jj] += g;
          for (int k = 0; k < D; ++k) Gq[k * LD + i] += g * qb[jj][k];
        }
        dg[j] = (wa[j] * wbb[jj] - (K ? Kb[jj][j] : 0.0)) * Tj[j];
      }
    }
    for (int jj = 0; jj < nb; ++jj) {
      gw[j0 + jj] = gwb[jj];
      total += gwb[jj];
    }
  }
  return total;
}

static int is_symmetric_pair(const double* U, const double* V, const double* C) {
  for (int k = 0; k < D * D; ++k) if (U[k] != V[k]) return 0;
  for (int k = 0; k < D; ++k)
    for (int l = 0; l < k; ++l) if (C[k + l * D] != C[l + k * D]) return 0;
  return 1;
}

/* y = (M + M^T) x, accumulated with factor f */
static void symmv_add(const double* M, const double* x, double f, double* y) {
  for (int k = 0; k < D; ++k) {
    double acc = 0.0;
    for (int l = 0; l < D; ++l) acc += (M[k + l * D] + M[l + k * D]) * x[l];
    y[k] += f * acc;
  }
}
/* y += f M x   (trans: M^T x) */
static void mv_add(const double* M, const double* x, double f, int trans, double* y) {
  for (int k = 0; k < D; ++k) {
    double acc = 0.0;
    for (int l = 0; l < D; ++l) acc += (trans ? M[l + k * D] : M[k + l * D]) * x[l];
    y[k] += f * acc;
  }
}

/* work: q, A (N D each), al, be, gu, gw, dg (N each), Gq (N D), r (N) */
#define WORK_FWD ((3 * D + 6 + JB) * LD)

static void mean_part(const double* q, const double* P, const double* beta, double* r,
                      double* Msum, double* Vsum) {
  for (int a = 0; a < E; ++a) {
    quad_rows(q, P + a * D * D, 0.0, r);
    const double* ba = beta + a * N;
    double acc = 0.0;
#pragma omp simd reduction(+:acc)
    for (casadi_int i = 0; i < N; ++i) {
      r[i] = ba[i] * exp(-0.5 * r[i]);
      acc += r[i];
    }
    if (Msum) Msum[a] = acc;
    if (Vsum) weighted_sum(q, r, Vsum + a * D);
  }
}

static int pairs_part(const double* q, const double* U, const double* V, const double* C,
                      const double* c, const double* beta, const double* iK, double* w,
                      double* S, double* G) {
  double *A = w + LD * D, *al = A + LD * D, *be = al + LD, *gu = be + LD, *gw = gu + LD,
         *dg = gw + LD, *Gq = dg + LD, *T = Gq + LD * D;
  int p = 0;
  for (int a = 0; a < E; ++a)
    for (int b = 0; b <= a; ++b, ++p) {
      const double *Up = U + p * D * D, *Vp = V + p * D * D, *Cp = C + p * D * D;
      const int sym = (a == b) && is_symmetric_pair(Up, Vp, Cp);
      const double* K = (MU && a == b && iK) ? iK + a * N * N : 0;
      quad_rows(q, Up, 0.0, al);
      if (sym) memcpy(be, al, sizeof(double) * LD);
      else quad_rows(q, Vp, 0.0, be);
      for (casadi_int j = 0; j < N; ++j) be[j] += c[p];
      times_small(q, Cp, A);
      const double *wa = beta + a * N, *wb = beta + b * N;
      if (!G) {
        double s = pair_sum(q, A, al, be, wa, wb, K, sym, 0, T, gu, gw, Gq, dg);
        if (sym) {
          double sd = 0.0;
          for (casadi_int j = 0; j < N; ++j) sd += dg[j];
          s = 2.0 * s + sd;
        }
        if (S) S[p] = s;
        continue;
      }
      pair_sum(q, A, al, be, wa, wb, K, sym, 1, T, gu, gw, Gq, dg);
      double* Gp = G + p * NG;
      double *dU = Gp, *dV = Gp + D * D, *dC = Gp + 2 * D * D, *dm = Gp + 3 * D * D;
      double s = 0.0, su[D], sw[D];
      if (sym) {
        /* T = strict upper part: G = T + T^T + diag(dg); row sums r = gu + gw + dg */
        double sd = 0.0;
        for (casadi_int j = 0; j < N; ++j) {
          s += gw[j];
          sd += dg[j];
          gu[j] += gw[j] + dg[j];
        }
        s = 2.0 * s + sd;
        weighted_outer(q, gu, dU);
        memcpy(dV, dU, sizeof(double) * D * D);
        double Mq[D * D];
        for (int l = 0; l < D; ++l)
          for (int k = 0; k < D; ++k) {
            const double *qk = q + k * LD, *Gl = Gq + l * LD;
            double acc = 0.0;
#pragma omp simd reduction(+:acc)
            for (casadi_int i = 0; i < N; ++i) acc += qk[i] * Gl[i];
            Mq[k + l * D] = acc;
          }
        weighted_outer(q, dg, dC);
        for (int l = 0; l < D; ++l)
          for (int k = 0; k < D; ++k) dC[k + l * D] += Mq[k + l * D] + Mq[l + k * D];
        weighted_sum(q, gu, su);
        memcpy(sw, su, sizeof(su));
      } else {
        for (casadi_int j = 0; j < N; ++j) s += gw[j];
        weighted_outer(q, gu, dU);
        weighted_outer(q, gw, dV);
        for (int l = 0; l < D; ++l)
          for (int k = 0; k < D; ++k) {
            const double *qk = q + k * LD, *Gl = Gq + l * LD;
            double acc = 0.0;
#pragma omp simd reduction(+:acc)
            for (casadi_int i = 0; i < N; ++i) acc += qk[i] * Gl[i];
            dC[k + l * D] = acc;
          }
        weighted_sum(q, gu, su);
        weighted_sum(q, gw, sw);
      }
      /* dS/dm = -[(U + U^T) su + C^T su + (V + V^T) sw + C sw] */
      for (int k = 0; k < D; ++k) dm[k] = 0.0;
      symmv_add(Up, su, -1.0, dm);
      mv_add(Cp, su, -1.0, 1, dm);
      symmv_add(Vp, sw, -1.0, dm);
      mv_add(Cp, sw, -1.0, 0, dm);
      if (S) S[p] = s;
    }
  return 0;
}

/* ---------------------------------------------------------------- forward */
EXPORT int NAME(const double** arg, double** res, casadi_int* iw, double* w, int mem) {
  if (!HAVE_DATA) return 1;
  const double *m = IN(arg[0]), *P = IN(arg[1]), *U = IN(arg[2]), *V = IN(arg[3]),
               *C = IN(arg[4]), *c = IN(arg[5]), *X = g_X, *beta = g_beta, *iK = g_iK;
  double* q = w;
  centre(X, m, q);
  if (res[0] || res[1]) mean_part(q, P, beta, w + WORK_FWD - LD, res[0], res[1]);
  if (res[2] || res[3]) pairs_part(q, U, V, C, c, beta, iK, w, res[2], res[3]);
  return 0;
}
EXPORT casadi_int XCAT(NAME, _n_in)(void) { return N_IN; }
EXPORT casadi_int XCAT(NAME, _n_out)(void) { return N_OUT; }
EXPORT const casadi_int* XCAT(NAME, _sparsity_in)(casadi_int i) { return sp_in(i); }
EXPORT const casadi_int* XCAT(NAME, _sparsity_out)(casadi_int i) { return sp_out(i); }
EXPORT int XCAT(NAME, _work)(casadi_int* a, casadi_int* r, casadi_int* iw, casadi_int* w) {
  if (a) *a = N_IN; if (r) *r = N_OUT; if (iw) *iw = 0; if (w) *w = WORK_FWD; return 0;
}

/* ------------------------------------------------------------------ adjoint */
/* inputs: N_IN nominal inputs, N_OUT nominal outputs, N_OUT seeds; outputs: N_IN */
EXPORT int XCAT(adj1_, NAME)(const double** arg, double** res, casadi_int* iw, double* w,
                             int mem) {
  if (!HAVE_DATA) return 1;
  const double *m = IN(arg[0]), *P = IN(arg[1]), *X = g_X, *beta = g_beta;
  const double *S = arg[N_IN + 2], *G = arg[N_IN + 3];
  const double *sM = arg[N_IN + N_OUT], *sV = arg[N_IN + N_OUT + 1],
               *sS = arg[N_IN + N_OUT + 2], *sG = arg[N_IN + N_OUT + 3];
  if (any_nonzero(sG, NG * NP)) return 1; /* second derivatives: not provided */
  double *rm = res[0], *rP = res[1], *rU = res[2], *rV = res[3], *rC = res[4], *rc = res[5];
  double dm_loc[D];
  double* dm = rm ? rm : dm_loc;
  for (int k = 0; k < D; ++k) dm[k] = 0.0;
  /* pairs: from the gradient computed with the forward value */
  const int need_pairs = any_nonzero(sS, NP);
  if (need_pairs && (!G || !S)) return 1;
  for (int p = 0; p < NP; ++p) {
    const double sp = sS ? sS[p] : 0.0;
    const double* Gp = need_pairs ? G + p * NG : ZEROS;
    for (int k = 0; k < D * D; ++k) {
      if (rU) rU[p * D * D + k] = sp * Gp[k];
      if (rV) rV[p * D * D + k] = sp * Gp[D * D + k];
      if (rC) rC[p * D * D + k] = sp * Gp[2 * D * D + k];
    }
    for (int k = 0; k < D; ++k) dm[k] += sp * Gp[3 * D * D + k];
    if (rc) rc[p] = need_pairs ? sp * S[p] : 0.0;
  }
  /* means: recomputed (O(N D^2) per output) */
  if (rP) memset(rP, 0, sizeof(double) * D * D * E);
  if (any_nonzero(sM, E) || any_nonzero(sV, D * E)) {
    double *q = w, *r = w + LD * D, *h = r + LD;
    centre(X, m, q);
    for (int a = 0; a < E; ++a) {
      const double* Pa = P + a * D * D;
      const double sMa = sM ? sM[a] : 0.0;
      const double* sVa = sV ? sV + a * D : ZEROS;
      quad_rows(q, Pa, 0.0, r);
      const double* ba = beta + a * N;
      double slb = 0.0;
      for (casadi_int i = 0; i < N; ++i) {
        const double lb = ba[i] * exp(-0.5 * r[i]);
        double hi = sMa;
        for (int k = 0; k < D; ++k) hi += sVa[k] * q[k * LD + i];
        h[i] = -0.5 * lb * hi; /* dL/dr_i */
        slb += lb;
      }
      if (rP) weighted_outer(q, h, rP + a * D * D);
      double sh[D];
      weighted_sum(q, h, sh);
      symmv_add(Pa, sh, -1.0, dm);
      for (int k = 0; k < D; ++k) dm[k] -= sVa[k] * slb;
    }
  }
  return 0;
}
EXPORT casadi_int XCAT(XCAT(adj1_, NAME), _n_in)(void) { return N_IN + 2 * N_OUT; }
EXPORT casadi_int XCAT(XCAT(adj1_, NAME), _n_out)(void) { return N_IN; }
EXPORT const casadi_int* XCAT(XCAT(adj1_, NAME), _sparsity_in)(casadi_int i) {
  if (i < N_IN) return sp_in(i);
  if (i < N_IN + N_OUT) return sp_out(i - N_IN);
  return sp_out(i - N_IN - N_OUT);
}
EXPORT const casadi_int* XCAT(XCAT(adj1_, NAME), _sparsity_out)(casadi_int i) {
  return sp_in(i);
}
EXPORT int XCAT(XCAT(adj1_, NAME), _work)(casadi_int* a, casadi_int* r, casadi_int* iw,
                                          casadi_int* w) {
  if (a) *a = N_IN + 2 * N_OUT; if (r) *r = N_IN; if (iw) *iw = 0; if (w) *w = LD * D + 2 * LD;
  return 0;
}

/* ------------------------------------------------------- forward derivative */
/* inputs: N_IN nominal inputs, N_OUT nominal outputs, N_IN seeds; outputs: N_OUT */
EXPORT int XCAT(fwd1_, NAME)(const double** arg, double** res, casadi_int* iw, double* w,
                             int mem) {
  if (!HAVE_DATA) return 1;
  const double *m = IN(arg[0]), *P = IN(arg[1]), *X = g_X, *beta = g_beta;
  const double *Msum = arg[N_IN], *S = arg[N_IN + 2], *G = arg[N_IN + 3];
  const double* const* sd = arg + N_IN + N_OUT;
  const double *dm = sd[0], *dP = sd[1], *dU = sd[2], *dV = sd[3], *dC = sd[4], *dc = sd[5];
  if (res[3]) return 1; /* derivative of the gradient output: second order, not provided */
  if (res[2]) {
    const int need = any_nonzero(dm, D) || any_nonzero(dU, D * D * NP) ||
                     any_nonzero(dV, D * D * NP) || any_nonzero(dC, D * D * NP) ||
                     any_nonzero(dc, NP);
    if (need && (!G || !S)) return 1;
    for (int p = 0; p < NP; ++p) {
      double v = 0.0;
      if (need) {
        const double* Gp = G + p * NG;
        for (int k = 0; k < D * D; ++k)
          v += Gp[k] * IN(dU)[p * D * D + k] + Gp[D * D + k] * IN(dV)[p * D * D + k] +
               Gp[2 * D * D + k] * IN(dC)[p * D * D + k];
        for (int k = 0; k < D; ++k) v += Gp[3 * D * D + k] * IN(dm)[k];
        v += S[p] * IN(dc)[p];
      }
      res[2][p] = v;
    }
  }
  if (res[0] || res[1]) {
    double *q = w, *r = w + LD * D, *dr = r + LD;
    centre(X, m, q);
    const double* dmv = IN(dm);
    for (int a = 0; a < E; ++a) {
      const double *Pa = P + a * D * D, *dPa = IN(dP) + a * D * D;
      quad_rows(q, Pa, 0.0, r);
      quad_rows(q, dPa, 0.0, dr);
      /* dr_i += ((P + P^T) q_i) . (-dm) */
      double Sd[D];
      for (int l = 0; l < D; ++l) Sd[l] = 0.0;
      symmv_add(Pa, dmv, -1.0, Sd);  /* (P + P^T) is symmetric: q_i . (P+P^T)(-dm) */
      for (int k = 0; k < D; ++k) {
        const double* qk = q + k * LD;
        for (casadi_int i = 0; i < N; ++i) dr[i] += Sd[k] * qk[i];
      }
      const double* ba = beta + a * N;
      double dM = 0.0, Mloc = 0.0;
      for (casadi_int i = 0; i < N; ++i) {
        const double lb = ba[i] * exp(-0.5 * r[i]);
        dr[i] = -0.5 * lb * dr[i]; /* d lb_i */
        dM += dr[i];
        Mloc += lb;
      }
      if (res[0]) res[0][a] = dM;
      if (res[1]) {
        weighted_sum(q, dr, res[1] + a * D);
        const double Ma = Msum ? Msum[a] : Mloc;
        for (int k = 0; k < D; ++k) res[1][a * D + k] -= Ma * dmv[k];
      }
    }
  }
  return 0;
}
EXPORT casadi_int XCAT(XCAT(fwd1_, NAME), _n_in)(void) { return 2 * N_IN + N_OUT; }
EXPORT casadi_int XCAT(XCAT(fwd1_, NAME), _n_out)(void) { return N_OUT; }
EXPORT const casadi_int* XCAT(XCAT(fwd1_, NAME), _sparsity_in)(casadi_int i) {
  if (i < N_IN) return sp_in(i);
  if (i < N_IN + N_OUT) return sp_out(i - N_IN);
  return sp_in(i - N_IN - N_OUT);
}
EXPORT const casadi_int* XCAT(XCAT(fwd1_, NAME), _sparsity_out)(casadi_int i) {
  return sp_out(i);
}
EXPORT int XCAT(XCAT(fwd1_, NAME), _work)(casadi_int* a, casadi_int* r, casadi_int* iw,
                                          casadi_int* w) {
  if (a) *a = 2 * N_IN + N_OUT; if (r) *r = N_OUT; if (iw) *iw = 0; if (w) *w = LD * D + 2 * LD;
  return 0;
}
"""


def pair_index(a: int, b: int) -> int:
    """Position of the output pair ``(a, b)``, ``b <= a``, in the routine's pair vectors."""
    return a * (a + 1) // 2 + b


def compiled_gp_moments(X, beta, iK=None, model_uncertainty: bool = True) -> ca.Function | None:
    """The compiled routine for the training data ``X`` (n, D), ``beta`` (n, E), ``iK``.

    ``(m[D], P[D, D E], U[D, D NP], V[D, D NP], C[D, D NP], c[NP])
    -> (Msum[E], Vsum[D, E], S[NP], G[3 D^2 + D, NP])`` with ``NP = E (E + 1) / 2`` (see
    the module docstring). The data are copied into the routine, which owns them: the
    Function stays valid whatever happens to the arrays. Data are not Function inputs
    because CasADi 3.8 scans every input nonzero of a call node whenever one of its inputs
    is structurally zero (as the seeds of unused outputs are in reverse mode): with the
    n x n ``iK`` as an input, building the policy-search NLP took 9-11 s instead of 1.5 s.

    Parameters
    ----------
    X : (n, D), beta : (n, E) numbers
    iK : (E, n, n) numbers, symmetric; required with ``model_uncertainty``
    model_uncertainty : bool, subtract ``iK_a`` in the diagonal pairs (PILCO ``gp0``)

    Returns
    -------
    casadi.Function, or None if ``TK_CASADI_PURE_MX`` is set or nothing compiles.
    """
    Xf = np.asfortranarray(_numeric("X", X))
    bf = np.asfortranarray(_numeric("beta", beta))
    if Xf.ndim != 2 or bf.ndim != 2 or Xf.shape[0] != bf.shape[0] or min(Xf.shape) < 1 \
            or bf.shape[1] < 1:
        raise DataError(f"compiled_gp_moments needs X (n, D) and beta (n, E), got {Xf.shape} "
                        f"and {bf.shape}")
    (n, D), E = Xf.shape, bf.shape[1]
    mu = int(bool(model_uncertainty))
    arrays = [Xf, bf]
    if mu:
        if iK is None:
            raise DataError("compiled_gp_moments needs iK with model_uncertainty")
        iKn = _numeric("iK", iK)
        if iKn.size != E * n * n:
            raise DataError(f"iK must hold E = {E} matrices of {n} x {n}, got {iKn.shape}")
        # (n, n E) column-major: the E blocks side by side
        arrays.append(np.asfortranarray(np.concatenate(list(iKn.reshape(E, n, n)), axis=1)))
    for name, A in zip(("X", "beta", "iK"), arrays, strict=False):
        if not np.all(np.isfinite(A)):
            raise DataError(f"compiled_gp_moments: {name} has non-finite entries")
    name = f"tk_gpmoments_{n}_{D}_{E}_{mu}"
    src = (_SOURCE.replace("@N@", str(n)).replace("@D@", str(D)).replace("@E@", str(E))
           .replace("@MU@", str(mu)).replace("@NAME@", name))
    # the routine copies the arrays from these addresses while CasADi creates it, below
    return load_external(name, src, [str(A.ctypes.data) for A in arrays])


def _numeric(name: str, x) -> np.ndarray:
    if isinstance(x, (ca.SX, ca.MX)):
        raise TypeError(f"fused_gp_moments needs numeric {name}, got a {type(x).__name__} "
                        "symbol (use tk_casadi.moments.gp_moments_graph for symbolic data)")
    return np.asarray(ca.DM(x) if isinstance(x, ca.DM) else x, dtype=float)


def fused_gp_moments(X, beta, iK, log_hyp, m, s, model_uncertainty: bool = True,
                     kernel=None):
    """Moment matching of E SE-ARD GPs at ``x ~ N(m, s)`` through the compiled routine.

    The same mathematics and arguments as :func:`tk_casadi.moments.gp_moments_graph`
    (which is the pure-MX reference), for numeric training data and symbolic ``m``, ``s``.

    Parameters
    ----------
    X : (n, D) training inputs (numbers)
    beta : (n, E) posterior weights (numbers)
    iK : (E, n, n) or a sequence of E (n, n) inverse kernel matrices (numbers, symmetric);
        read only with ``model_uncertainty``
    log_hyp : (D+2, E) log-hyper-parameters (numbers)
    m : (D, 1) MX, s : (D, D) MX
    model_uncertainty : bool, PILCO ``gp0`` (True) or ``gp2`` (False)
    kernel : the routine from :func:`compiled_gp_moments`, optional (looked up when omitted)

    Returns
    -------
    M : (E, 1), S : (E, E), V : (D, E) MX expressions, or None when the routine is
    unavailable (no compiler, or ``TK_CASADI_PURE_MX``).
    """
    Xn, bn, H = _numeric("X", X), _numeric("beta", beta), _numeric("log_hyp", log_hyp)
    n, D = Xn.shape
    E = bn.shape[1]
    if kernel is None:
        kernel = compiled_gp_moments(Xn, bn, iK, model_uncertainty)
        if kernel is None:
            return None
    eye = ca.DM.eye(D)
    ell2inv = np.exp(-2.0 * H[:D, :])  # (D, E): 1 / ell^2
    iell = np.exp(-H[:D, :])
    c_mean, P_list = [], []
    for a in range(E):
        scale = ca.DM(np.outer(iell[:, a], iell[:, a]))
        B = flush_tiny(s * scale + eye)  # iL s iL + I; tiny entries: see flush_tiny
        P_list.append(ca.inv(B) * scale)  # iL B^-1 iL
        c_mean.append(np.exp(2.0 * H[D, a]) / ca.sqrt(ca.det(B)))
    U_list, V_list, C_list, tR, c_pair = [], [], [], [], []
    for a in range(E):
        for b in range(a + 1):
            la, lb = ell2inv[:, a], ell2inv[:, b]
            R = flush_tiny(s * ca.DM(np.tile(la + lb, (D, 1))) + eye)  # s diag(la+lb) + I
            tR.append(1.0 / ca.sqrt(ca.det(R)))
            Qm = ca.solve(R, s) / 2
            U = Qm * ca.DM(np.outer(la, la)) - ca.DM(np.diag(la / 2))
            if a == b:
                Cab = Qm * ca.DM(2 * np.outer(la, la))
                V, Cab = U, (Cab + Cab.T) / 2  # exact symmetry: the triangle path
            else:
                V = Qm * ca.DM(np.outer(lb, lb)) - ca.DM(np.diag(lb / 2))
                Cab = Qm * ca.DM(2 * np.outer(la, lb))
            U_list.append(U)
            V_list.append(V)
            C_list.append(Cab)
            c_pair.append(2.0 * (H[D, a] + H[D, b]))
    Msum, Vsum, Sraw, _ = kernel(m, ca.horzcat(*P_list), ca.horzcat(*U_list),
                                 ca.horzcat(*V_list), ca.horzcat(*C_list), ca.DM(c_pair))
    M = ca.vertcat(*[c_mean[a] * Msum[a] for a in range(E)])
    V = ca.horzcat(*[c_mean[a] * ca.mtimes(P_list[a], Vsum[:, a]) for a in range(E)])
    S = [[None] * E for _ in range(E)]
    for a in range(E):
        for b in range(a + 1):
            p = pair_index(a, b)
            sab = tR[p] * Sraw[p]
            if a == b:
                sab = sab + (np.exp(2.0 * H[D, a]) if model_uncertainty else GP2_JITTER)
            S[a][b] = S[b][a] = sab
    S = ca.vertcat(*[ca.horzcat(*row) for row in S]) - ca.mtimes(M, M.T)
    return M, S, V
