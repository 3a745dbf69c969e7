"""The NMPC's NLP functions as native code, built once with the system's C compiler.

IPOPT spends about half of a warm solve evaluating the constraints, their Jacobian and the
Lagrangian's Hessian. CasADi evaluates them in its virtual machine; here CasADi writes them as C
(:func:`generated_source`: the oracle and every function IPOPT's interface loads, including
derivative functions given to ``nlpsol`` as options), the C compiler builds a shared library,
and IPOPT is given the library instead of the expression graphs
(``casadi.nlpsol(name, "ipopt", "lib.so", options)``, without the derivative options:
:func:`library_options`). On the 3 J replay a solve is ~20 % faster (``testbed bench nmpc``).

**Same numbers.** The generated C performs the virtual machine's operations in the same order
on IEEE doubles; it is compiled without fast-math and with floating-point contraction off (no
fused multiply-add), so every function returns the same floats and IPOPT takes the same
iterates. ``tests/test_native.py`` checks solves bit for bit.

**The cache.** Libraries live in ``$TESTBED_CACHE_DIR`` (default ``$XDG_CACHE_HOME/testbed`` or
``~/.cache/testbed``), keyed by a hash of the NLP's serialised expression graph, CasADi's
version, the compiler and its flags, and the ``nlpsol`` options that decide which functions are
generated (CasADi's own options, such as ``calc_lam_p``, and IPOPT's Hessian approximation;
IPOPT's run-time options, such as its tolerances, do not): a changed NLP gets a new library,
never a stale one. A
library is written under a temporary name and renamed, so concurrent builds cannot leave a
partial file. Building takes about 10 s (-O1; the corridor NMPC's C is 0.9 MB since its NLP is
written stage by stage, :mod:`testbed.control.staged_nlp`; when its functions were 2-4x larger,
-O2 took 1.8x as long and was no faster).

**g from the Jacobian's evaluation.** IPOPT asks for the constraints and their Jacobian at the
same points (a one-iteration warm solve: three of each), and the generated ``nlp_jac_g``
returns both. The library's ``nlp_g`` and ``nlp_jac_g`` therefore share a one-entry memo
(:func:`memoize_constraints`): either call evaluates ``nlp_jac_g`` at a new ``(x, p)``, keeps both
outputs, and answers the other call at the same bytes from them. Both are the same SX nodes as
the separate ``nlp_g`` would compute, so the floats do not change; the 3 J replay's 300 steps
gave identical plans, with ~3 instead of ~6 evaluations a solve (IPOPT's p50 0.2-0.3 ms lower
when the caches are cold).

Everything here degrades to the virtual machine: no compiler, a failed build or a library that
does not load gives ``None`` and a reason, never an error.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import casadi as ca

from testbed.compiled import NativeMode

# -O1: -O0 gave no gain over the virtual machine, -O2 none over -O1 for 1.8x the build time.
# -ffp-contract=off: no fused multiply-add, so the results are the virtual machine's.
_FLAGS = ("-O1", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math")
# bump when what goes into a library changes (2, 3: the constraint memo; 4: the derivative
# functions given as options)
_FORMAT = "4"


def cache_dir() -> Path:
    """Where built libraries are kept (``$TESTBED_CACHE_DIR``, else the XDG cache)."""
    env = os.environ.get("TESTBED_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "testbed"


def find_compiler() -> str | None:
    """``$CC`` if set, else ``cc`` or ``gcc`` on the PATH; None when there is none."""
    names = [os.environ["CC"]] if os.environ.get("CC") else ["cc", "gcc"]
    for name in names:
        path = shutil.which(name)
        if path:
            return path
    return None


@dataclasses.dataclass(frozen=True)
class NativeNLP:
    """The outcome of :func:`native_nlp`: ``library`` is the shared library to give
    ``nlpsol`` (None: use the expression graphs), ``note`` says which and why,
    ``build_s`` the time spent compiling in this call (0 when loaded from the cache)."""

    library: Path | None
    note: str
    build_s: float = 0.0


def _compiler_id(compiler: str) -> str:
    try:
        out = subprocess.run([compiler, "--version"], capture_output=True, text=True,
                             timeout=30, check=False)
        return out.stdout.splitlines()[0] if out.stdout else compiler
    except (OSError, subprocess.SubprocessError):
        return compiler


# IPOPT options that change which functions CasADi generates (no Hessian when approximated)
_SHAPING_IPOPT_OPTIONS = frozenset({"hessian_approximation"})


def _shaping_options(solver_options: dict[str, Any]) -> str:
    """The options of ``solver_options`` that shape the generated code, canonically: every
    CasADi-level option, and the IPOPT ones in ``_SHAPING_IPOPT_OPTIONS`` (given flat as
    ``"ipopt.name"`` or nested under ``"ipopt"``)."""
    flat: dict[str, Any] = {}
    for key, value in solver_options.items():
        if key == "ipopt" and isinstance(value, dict):
            flat.update({f"ipopt.{k}": v for k, v in value.items()})
        else:
            flat[key] = value
    kept = {k: v for k, v in flat.items()
            if not k.startswith("ipopt.") or k[len("ipopt."):] in _SHAPING_IPOPT_OPTIONS}
    return json.dumps(kept, sort_keys=True, default=_option_text)


def _option_text(value: Any) -> str:
    """An option's text for the key: a Function (a derivative given as an option) by its whole
    serialised graph, anything else by its repr."""
    if isinstance(value, ca.Function):
        return hashlib.sha256(value.serialize().encode()).hexdigest()
    return repr(value)


def library_options(solver_options: dict[str, Any]) -> dict[str, Any]:
    """``solver_options`` for an ``nlpsol`` loaded from a library: without the derivative
    functions given as options (``grad_f``, ``jac_g``, ``hess_lag``), which the library
    exports itself (:func:`generated_source`) and which would otherwise be evaluated instead."""
    return {k: v for k, v in solver_options.items() if not isinstance(v, ca.Function)}


def library_key(nlp: dict[str, Any], compiler_id: str,
                solver_options: dict[str, Any] | None = None) -> str:
    """The cache key: the NLP's expression graph, CasADi's version, the compiler, its flags,
    and the options that shape the generated functions (:func:`_shaping_options`)."""
    graph = ca.Function("nlp", [nlp["x"], nlp["p"]], [nlp["f"], nlp["g"]]).serialize()
    h = hashlib.sha256()
    for part in (_FORMAT, ca.__version__, compiler_id, " ".join(_FLAGS), graph,
                 _shaping_options(solver_options or {})):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:24]


_EXPORT = "CASADI_SYMBOL_EXPORT int "
_EVAL_ARGS = ("(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, "
              "int mem){")
_WORK_ARGS = "(casadi_int *sz_arg, casadi_int* sz_res, casadi_int *sz_iw, casadi_int *sz_w) {"

_MEMO_C = """
/* testbed: nlp_g and nlp_jac_g share a one-entry memo (see testbed/control/native.py) */
#include <string.h>
#define TB_NX {nx}
#define TB_NP {np}
#define TB_NG {ng}
#define TB_NJ {nj}
#define TB_SZ_RES {sz_res}
static _Thread_local casadi_real tb_x[TB_NX], tb_p[TB_NP], tb_g[TB_NG], tb_j[TB_NJ];
static _Thread_local int tb_valid = 0;

/* a null input is all zeros (CasADi's convention); -0.0 is not taken for 0.0 */
static int tb_same(const casadi_real* a, const casadi_real* kept, casadi_int n) {{
  casadi_int i;
  if (a) return memcmp(a, kept, n * sizeof(casadi_real)) == 0;
  for (i = 0; i < n; ++i) if (kept[i] != 0 || 1.0 / kept[i] < 0) return 0;
  return 1;
}}

static void tb_keep(casadi_real* kept, const casadi_real* a, casadi_int n) {{
  if (a) memcpy(kept, a, n * sizeof(casadi_real));
  else memset(kept, 0, n * sizeof(casadi_real));
}}

static int tb_eval(const casadi_real** arg, casadi_int* iw, casadi_real* w, int mem) {{
  casadi_real* r[TB_SZ_RES] = {{0}};
  int flag;
  if (tb_valid && tb_same(arg[0], tb_x, TB_NX) && tb_same(arg[1], tb_p, TB_NP)) return 0;
  tb_valid = 0;
  r[0] = tb_g;
  r[1] = tb_j;
  flag = tb_jac_g_raw(arg, r, iw, w, mem);
  if (flag) return flag;
  tb_keep(tb_x, arg[0], TB_NX);
  tb_keep(tb_p, arg[1], TB_NP);
  tb_valid = 1;
  return 0;
}}

CASADI_SYMBOL_EXPORT int nlp_jac_g(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                                   casadi_real* w, int mem) {{
  int flag = tb_eval(arg, iw, w, mem);
  if (flag) return flag;
  if (res[0]) memcpy(res[0], tb_g, TB_NG * sizeof(casadi_real));
  if (res[1]) memcpy(res[1], tb_j, TB_NJ * sizeof(casadi_real));
  return 0;
}}

/* g alone: the Jacobian's call without its second output */
CASADI_SYMBOL_EXPORT int nlp_g(const casadi_real** arg, casadi_real** res, casadi_int* iw,
                               casadi_real* w, int mem) {{
  casadi_real* g_only[2];
  g_only[0] = res[0];
  g_only[1] = 0;
  return nlp_jac_g(arg, g_only, iw, w, mem);
}}

/* nlp_g now runs nlp_jac_g: the larger of the two work sizes */
static void tb_max(casadi_int* a, casadi_int b) {{ if (a && b > *a) *a = b; }}

#define TB_WORK(name, g_raw, jac_raw) \\
CASADI_SYMBOL_EXPORT int name(casadi_int *sz_arg, casadi_int* sz_res, casadi_int *sz_iw, \\
                              casadi_int *sz_w) {{ \\
  casadi_int a = 0, r = 0, i = 0, w = 0; \\
  jac_raw(&a, &r, &i, &w); \\
  g_raw(sz_arg, sz_res, sz_iw, sz_w); \\
  tb_max(sz_arg, a); tb_max(sz_res, r); tb_max(sz_iw, i); tb_max(sz_w, w); \\
  return 0; \\
}}
TB_WORK(nlp_g_work, tb_g_work_raw, nlp_jac_g_work)
TB_WORK(nlp_g_work_bytes, tb_g_work_bytes_raw, nlp_jac_g_work_bytes)
"""


# what IPOPT's interface loads from a library besides the oracle (``nlp``): the functions
# ``nlpsol`` creates, or was given as options (``grad_f``, ``jac_g``, ``hess_lag``)
_LIBRARY_FUNCTIONS = ("nlp_f", "nlp_g", "nlp_grad", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l")


def generated_source(solver: ca.Function, path: Path) -> str:
    """The C of ``solver``'s oracle and of the functions its IPOPT interface loads from a
    library, written to ``path`` (no header); returns the text. Each is exported under its own
    name, so derivative functions given as options must be named as ``nlpsol`` names its own
    (``nlp_jac_g``...). ``generate_dependencies`` would leave them out."""
    gen = ca.CodeGenerator(path.name, {"with_header": False})
    gen.add(solver.oracle())
    for name in _LIBRARY_FUNCTIONS:
        if solver.has_function(name):  # no Hessian when IPOPT approximates it
            gen.add(solver.get_function(name))
    gen.generate(f"{path.parent}{os.sep}")
    return path.read_text()


def memoize_constraints(source: str, jac_g: ca.Function) -> str | None:
    """``source`` (CasADi's C for an ``nlpsol``) with ``nlp_g`` and ``nlp_jac_g`` answering
    from one shared evaluation of ``nlp_jac_g`` per ``(x, p)`` (module docstring); ``jac_g``
    is the solver's ``nlp_jac_g`` Function (its sizes). None when the source does not have
    the expected shape (another CasADi version): the caller then builds it unchanged."""
    renames = {
        _EXPORT + "nlp_g" + _EVAL_ARGS: "static int tb_g_raw" + _EVAL_ARGS,
        _EXPORT + "nlp_jac_g" + _EVAL_ARGS: "static int tb_jac_g_raw" + _EVAL_ARGS,
        _EXPORT + "nlp_g_work" + _WORK_ARGS: "static int tb_g_work_raw" + _WORK_ARGS,
        _EXPORT + "nlp_g_work_bytes" + _WORK_ARGS: "static int tb_g_work_bytes_raw"
        + _WORK_ARGS,
    }
    if any(source.count(old) != 1 for old in renames):
        return None
    if jac_g.n_in() != 2 or jac_g.n_out() != 2:
        return None
    for old, new in renames.items():
        source = source.replace(old, new)
    sizes = {"nx": jac_g.nnz_in(0), "np": jac_g.nnz_in(1), "ng": jac_g.nnz_out(0),
             "nj": jac_g.nnz_out(1), "sz_res": max(jac_g.sz_res(), 2)}
    return source + _MEMO_C.format(**{k: max(int(v), 1) for k, v in sizes.items()})


def native_nlp(
    nlp: dict[str, Any],
    solver_options: dict[str, Any],
    mode: NativeMode,
    *,
    name: str = "nmpc",
    on_build: Callable[[str], None] | None = None,
) -> NativeNLP:
    """The shared library of ``nlp``'s IPOPT functions, from the cache or built now.

    Args:
        nlp: ``{x, p, f, g}`` of SX or MX expressions (what ``nlpsol`` is given).
        solver_options: the ``nlpsol`` options the functions are generated with.
        mode: ``"off"`` (never), ``"cached"`` (use a library built before, never compile),
            ``"build"`` (compile when missing; about 10 s).
        name: the library's file-name prefix.
        on_build: called with a one-line message before compiling (a progress note).
    """
    if mode == "off":
        return NativeNLP(None, "expression graphs (native functions off)")
    compiler = find_compiler()
    if compiler is None:
        return NativeNLP(None, "expression graphs (no C compiler: set CC or install gcc)")
    key = library_key(nlp, _compiler_id(compiler), solver_options)
    folder = cache_dir()
    lib = folder / f"{name}-{key}.so"
    if lib.is_file():
        return NativeNLP(lib, f"native functions ({lib})")
    if mode != "build":
        return NativeNLP(None, "expression graphs (no native library built yet: "
                               "`testbed compile` builds it)")
    if on_build is not None:
        on_build(f"compiling the NMPC's functions with {compiler} (once, about 10 s) "
                 f"into {folder}")
    t0 = time.perf_counter()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix="testbed-native-", dir=folder) as tmp:
            src = Path(tmp) / f"{name}.c"
            vm = ca.nlpsol(f"{name}_source", "ipopt", nlp, solver_options)
            generated_source(vm, src)
            memo = memoize_constraints(src.read_text(), vm.get_function("nlp_jac_g"))
            if memo is not None:
                src.write_text(memo)
            out = Path(tmp) / f"{name}.so"
            run = subprocess.run([compiler, *_FLAGS, str(src), "-o", str(out)],
                                 capture_output=True, text=True, check=False)
            if run.returncode != 0:
                first = (run.stderr.strip().splitlines() or ["?"])[0]
                return NativeNLP(None, f"expression graphs (the C build failed: {first})",
                                 time.perf_counter() - t0)
            os.replace(out, lib)  # atomic: a reader sees no library or a whole one
    except (OSError, RuntimeError) as exc:
        return NativeNLP(None, f"expression graphs (could not build the native functions: "
                               f"{exc})", time.perf_counter() - t0)
    return NativeNLP(lib, f"native functions ({lib}, built)", time.perf_counter() - t0)
