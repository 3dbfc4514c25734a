"""The compiled native routines and their build cache.

- :mod:`tk_casadi.native.compiled`: building C code with the system compiler for this CPU
  (or ``$TK_CASADI_MARCH``), the checksummed cache of built libraries, and the switch to
  pure CasADi graphs (``TK_CASADI_PURE_MX=1``);
- :mod:`tk_casadi.native.fused_moments`: one step's GP moment matching as one compiled
  node whose reverse pass also returns the gradient (what the rollout uses);
- :mod:`tk_casadi.native.pairsum`: the earlier design, only the n x n pair sum of the
  output covariance compiled (kept for benchmarks and as a second reference).

Nothing is imported here, so that importing one routine does not build the others.
"""
