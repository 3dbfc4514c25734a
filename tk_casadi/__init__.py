"""tk_casadi: Trapper Keeper transfer learning on PILCO-style GP models built as CasADi graphs."""

__version__ = "0.1.0"
