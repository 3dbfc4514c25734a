"""C code of the exported Functions: CasADi's generator, the example caller main.c, and the
checks that generated text is complete.

Part of :mod:`tk_casadi.export` (its docstring describes the format).
"""

from __future__ import annotations

import re
from collections.abc import Iterable

# ------------------------------------------------------------------------ C code
_CONDITIONAL = re.compile(r"^[ \t]*#[ \t]*(if|ifdef|ifndef|endif)\b", re.M)
_MAIN_C = """\
/* Example caller of the functions tk_casadi exported for the plant "{plant}".
 *
 * Build:  {build}
 * Run:    ./{exe}                 the policy and the learned dynamics at the
 *                                 initial mean state
 *         ./{exe} NAME < input    evaluate function NAME: read every input's entries
 *                                 (column-major, whitespace separated) from stdin and
 *                                 print every output's nonzeros, one output per line
 *
 * Each generated function has the CasADi C API: NAME(arg, res, iw, w, mem) with work
 * sizes from NAME_work and sparsity patterns from NAME_sparsity_in/out (see {header}).
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include "{header}"

typedef struct {{
  const char* name;
  int (*eval)(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w,
              int mem);
  int (*work)(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w);
  casadi_int (*n_in)(void);
  casadi_int (*n_out)(void);
  const casadi_int* (*sparsity_in)(casadi_int i);
  const casadi_int* (*sparsity_out)(casadi_int i);
}} entry;

static const entry functions[] = {{
{table}
}};
static const int n_functions = {n_functions};

/* Number of stored entries of a CasADi sparsity pattern: [nrow, ncol, colind.., row..],
 * or the compressed dense form [nrow, ncol, 1]. */
static casadi_int nnz(const casadi_int* sp) {{
  if (sp[2] == 1) return sp[0] * sp[1];
  return sp[2 + sp[1]];
}}

/* Evaluate e with inputs in[i] (dense or nonzeros) into out[i]; 0 on success. */
static int call(const entry* e, const casadi_real** in, casadi_real** out) {{
  casadi_int sz_arg, sz_res, sz_iw, sz_w, i;
  const casadi_real** arg;
  casadi_real** res;
  casadi_int* iw;
  casadi_real* w;
  int flag;
  if (e->work(&sz_arg, &sz_res, &sz_iw, &sz_w)) return 1;
  arg = malloc(sizeof(casadi_real*) * (sz_arg > 0 ? sz_arg : 1));
  res = malloc(sizeof(casadi_real*) * (sz_res > 0 ? sz_res : 1));
  iw = malloc(sizeof(casadi_int) * (sz_iw > 0 ? sz_iw : 1));
  w = malloc(sizeof(casadi_real) * (sz_w > 0 ? sz_w : 1));
  for (i = 0; i < e->n_in(); ++i) arg[i] = in[i];
  for (i = 0; i < e->n_out(); ++i) res[i] = out[i];
  flag = e->eval(arg, res, iw, w, 0);
  free(arg); free(res); free(iw); free(w);
  return flag;
}}

static const entry* find(const char* name) {{
  int k;
  for (k = 0; k < n_functions; ++k)
    if (strcmp(functions[k].name, name) == 0) return &functions[k];
  return NULL;
}}

/* Read the inputs of e from stdin, evaluate, print the outputs. */
static int evaluate(const entry* e) {{
  casadi_int i, j, n_in = e->n_in(), n_out = e->n_out();
  const casadi_real* in[16];
  casadi_real* out[16];
  int flag;
  if (n_in > 16 || n_out > 16) return 1;
  for (i = 0; i < n_in; ++i) {{
    casadi_int n = nnz(e->sparsity_in(i));
    casadi_real* v = malloc(sizeof(casadi_real) * (n > 0 ? n : 1));
    for (j = 0; j < n; ++j)
      if (scanf("%lf", &v[j]) != 1) {{ fprintf(stderr, "too few input values\\n"); return 1; }}
    in[i] = v;
  }}
  for (i = 0; i < n_out; ++i) {{
    casadi_int n = nnz(e->sparsity_out(i));
    out[i] = malloc(sizeof(casadi_real) * (n > 0 ? n : 1));
  }}
  flag = call(e, in, out);
  for (i = 0; i < n_out && !flag; ++i) {{
    casadi_int n = nnz(e->sparsity_out(i));
    for (j = 0; j < n; ++j) printf(j ? " %.17g" : "%.17g", out[i][j]);
    printf("\\n");
  }}
  for (i = 0; i < n_in; ++i) free((void*) in[i]);
  for (i = 0; i < n_out; ++i) free(out[i]);
  return flag;
}}

int main(int argc, char** argv) {{
  const casadi_real x0[{D}] = {{{x0}}};
  casadi_real u[{F}], x1[{D}], var[{D}];
  const casadi_real* in[2];
  casadi_real* out[2];
  int i;
  if (argc > 1) {{
    const entry* e = find(argv[1]);
    if (!e) {{ fprintf(stderr, "no function %s\\n", argv[1]); return 2; }}
    return evaluate(e);
  }}
  in[0] = x0; out[0] = u;
  if (call(find("{p}_policy"), in, out)) return 1;
  printf("state    ");
  for (i = 0; i < {D}; ++i) printf(" {fmt}", x0[i]);
  printf("\\naction   ");
  for (i = 0; i < {F}; ++i) printf(" {fmt}", u[i]);
  in[1] = u; out[0] = x1; out[1] = var;
  if (call(find("{p}_dynamics"), in, out)) return 1;
  printf("\\npredicted next state");
  for (i = 0; i < {D}; ++i) printf(" {fmt}", x1[i]);
  printf("\\n");
  return 0;
}}
"""


def _closed(text: str) -> bool:
    """Whether C text ends with a complete ``#endif`` line closing every conditional
    (what CasADi's generated source and header end with)."""
    depth = 0
    for m in _CONDITIONAL.finditer(text):
        depth += -1 if m.group(1) == "endif" else 1
        if depth < 0:
            return False
    lines = text.split("\n")
    return depth == 0 and text.endswith("\n") and lines[-2].strip() == "#endif"


def _c_source_problem(text: str, body: str) -> str | None:
    """What is wrong with a generated C source (None: complete).

    ``body`` is the code CasADi's generator holds in memory (``CodeGenerator.dump``); the
    file is that code between a preamble and the closing ``extern "C"`` block.
    """
    if text.count(body) != 1:
        return "does not hold the generated code in full"
    if not _closed(text):
        return "ends before its closing lines"
    return None


def _c_header_problem(text: str, names: Iterable[str]) -> str | None:
    """What is wrong with a generated C header (None: complete): every Function's entry
    points declared, and the closing lines present."""
    for name in names:
        for decl in (f"int {name}(const casadi_real** arg", f"int {name}_work(",
                     f"const casadi_int* {name}_sparsity_out(casadi_int i);"):
            if decl not in text:
                return f"lacks the declaration {decl!r}"
    if not _closed(text):
        return "ends before its closing lines"
    return None


