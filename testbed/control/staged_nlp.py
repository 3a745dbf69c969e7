"""An NLP written stage by stage: each kind of stage is one small function, called in a loop.

An optimal-control NLP repeats the same expressions at every stage of its horizon. Written as
one expression graph, its generated C is straight-line code the size of the whole horizon: the
corridor NMPC's Hessian was 600 KB of machine code, its Jacobian 370 KB. On this shared virtual
machine, whose caches go to the neighbours between control steps, fetching that code again
cost more than running it: the Hessian's calls of a solve took 0.08 ms back to back and
0.22-0.26 ms with 20 ms between the solves. Here every kind of stage is one SX function of its
own local variables (its state and control, its predecessor's, the first state: the stages'
variables overlap), called once per stage (a serial ``map``: a loop in the generated C), and
the whole NLP is an MX graph that gathers the stages' variables, calls them and assembles
their outputs. The corridor NMPC's library went from 2.0 to 0.66 MB (8 s to build instead of
20 s); its Hessian's calls of a solve take 0.04-0.05 ms back to back, 0.08 ms with 20 ms
between the solves.

IPOPT's derivative functions are assembled the same way from each stage's own derivatives
(:func:`staged_nlp`): the Jacobian's and the Hessian's nonzeros are sums of the stages' local
nonzeros at the same (row, column), made by one small SX function each. A stage's spline
control points are read by index from the parameters (:class:`StageBlock` ``lookups``): its
derivatives are taken with them as constants (they are piecewise constant in the variables),
and the reads put in afterwards, as
:func:`testbed.control.corridor.reference_nlp._lookup_derivatives` does for a whole graph.

Rows that add up a term of every stage (the corridor NMPC's expected risk) are ``sums``: each
stage gives its term, the assembly adds them in stage order, and ``finish`` turns the sums
into those rows (affine in the sums).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import casadi as ca
import numpy as np


@dataclasses.dataclass(frozen=True)
class StageBlock:
    """The instances of one kind of stage, and where they sit in the NLP.

    The expressions are SX in the symbols ``z`` (local variables), ``c`` (per-instance
    constants), ``q`` (per-instance parameters), ``p`` (all parameters, shared) and ``d`` (the
    shared derived values, :func:`staged_nlp`'s ``derived``). ``lookups`` pairs each
    placeholder symbol in them with the read it stands for (an expression in the symbols);
    derivatives treat the placeholders as constants.

    ``var_index`` (n, len(z)): the NLP variable of each local variable, per instance;
    ``param_index`` (n, len(q)): the parameter of each per-instance parameter; ``consts``
    (n, len(c)): the constants. Instance i's ``rows`` are the NLP's next rows after the
    previous instance's (blocks in order), and its ``sums`` are added to the sums in order.
    """

    name: str
    z: Any
    c: Any
    q: Any
    f: Any  # scalar: this stage's cost term
    rows: Any  # column: its constraint rows
    sums: Any  # column: its terms of the summed rows (may be 0 x 1)
    lookups: tuple[tuple[Any, Any], ...]
    var_index: np.ndarray
    param_index: np.ndarray
    consts: np.ndarray

    @property
    def instances(self) -> int:
        return int(self.var_index.shape[0])

    def __post_init__(self) -> None:
        n = self.var_index.shape[0]
        for name, arr, width in (("var_index", self.var_index, self.z.numel()),
                                 ("param_index", self.param_index, self.q.numel()),
                                 ("consts", self.consts, self.c.numel())):
            if arr.shape != (n, width):
                raise ValueError(f"{self.name}: {name} has shape {arr.shape}, not {(n, width)}")
        # the Hessian's assembly keeps one of each symmetric pair by the global order: two
        # local variables of one instance must not be the same NLP variable
        for i, row in enumerate(self.var_index):
            if len(set(row.tolist())) != row.size:
                raise ValueError(f"{self.name}: instance {i} repeats a variable: {row.tolist()}")


def _nonzeros(expr: Any) -> Any:
    """The structural nonzeros of an SX matrix as one column (column-major)."""
    return ca.vertcat(*[expr.nz[i] for i in range(expr.nnz())]) if expr.nnz() else ca.SX(0, 1)


def _pattern(expr: Any) -> tuple[np.ndarray, np.ndarray]:
    """(row, column) of each structural nonzero of ``expr``, in nonzero order."""
    rows, cols = expr.sparsity().get_triplet()
    return np.asarray(rows, int), np.asarray(cols, int)


def _gather(vector: Any, index: np.ndarray) -> Any:
    """``vector[index[i, j]]`` as a (columns of index) x (rows of index) MX matrix: instance
    j's values in column j."""
    if index.size == 0:
        return ca.MX(index.shape[1], index.shape[0])
    flat = vector[index.reshape(-1).tolist()]  # row-major: instance by instance
    return ca.reshape(flat, index.shape[1], index.shape[0])


def staged_nlp(
    n_w: int,
    n_p: int,
    p: Any,
    blocks: list[StageBlock],
    derived: tuple[Any, Any],
    finish: Any,
) -> tuple[dict[str, Any], dict[str, ca.Function]]:
    """The NLP ``{x, p, f, g}`` (MX) and IPOPT's derivative functions of stages ``blocks``.

    Args:
        n_w, n_p: sizes of the NLP's variables and parameters.
        p: the SX symbol of all parameters that the blocks' expressions use.
        blocks: every kind of stage with its instances; their rows make the NLP's rows in
            order, followed by the rows of ``finish``.
        derived: ``(d, expr)``: the SX symbol ``d`` the blocks use for values computed once
            from the parameters, and its expression in ``p`` (may contain reads).
        finish: ``(S, rows)``: the SX symbol ``S`` of the sums and the SX column of the
            NLP's last rows in ``S`` and ``p``, affine in ``S``.

    Returns:
        ``nlp``, and ``{"grad_f", "jac_g", "hess_lag"}`` as ``nlpsol`` takes them (named as it
        names its own: ``nlp_grad_f``, ``nlp_jac_g``, ``nlp_hess_l``).
    """
    d_sym, d_expr = derived
    s_sym, finish_rows = finish
    n_sums = s_sym.numel()
    slope = ca.jacobian(finish_rows, s_sym)  # finish is affine: slope in p only
    if ca.depends_on(slope, s_sym):
        raise ValueError("finish must be affine in the sums")
    w = ca.MX.sym("x", n_w)
    pm = ca.MX.sym("p", n_p)
    derived_fn = ca.Function("stage_derived", [p], [d_expr])
    dm = derived_fn(pm)
    sigma = ca.MX.sym("lam_f")
    n_rows = sum(b.rows.numel() * b.instances for b in blocks) + finish_rows.numel()
    lam = ca.MX.sym("lam_g", n_rows)
    tail = list(range(n_rows - finish_rows.numel(), n_rows))
    # the sums' multipliers: the finish rows' multipliers through the (affine) slope
    lam_tail_sym = ca.SX.sym("lam_tail", finish_rows.numel())
    lam_s_fn = ca.Function("stage_sum_duals", [p, lam_tail_sym],
                           [ca.mtimes(ca.densify(slope).T, lam_tail_sym)])
    lam_s = lam_s_fn(pm, lam[tail])

    f_parts: list[Any] = []
    f_grad_parts: list[Any] = []  # the same values, from the gradient's calls
    g_jac_parts: list[Any] = []  # the same rows, from the Jacobian's calls
    s_jac_parts: list[Any] = []
    g_parts: list[Any] = []
    s_parts: list[Any] = []  # per block: (n_sums x instances)
    grad_parts: list[Any] = []
    jac_row_parts: list[Any] = []
    jac_sum_parts: list[Any] = []
    hess_parts: list[Any] = []
    grad_map: list[tuple[int, int]] = []  # per local nonzero: (global variable, 0)
    jac_rows_map: list[tuple[int, int]] = []  # (global row, global column)
    jac_sums_map: list[tuple[int, int]] = []  # (sum, global column)
    hess_map: list[tuple[int, int] | None] = []  # (global row, column) in triu, or None
    row0 = 0
    for b in blocks:
        held = ca.vertcat(*[ph for ph, _ in b.lookups]) if b.lookups else ca.SX(0, 1)
        read = ca.vertcat(*[rd for _, rd in b.lookups]) if b.lookups else ca.SX(0, 1)
        sig = ca.SX.sym("sigma")
        lam_r = ca.SX.sym("lam_r", b.rows.numel())
        lam_sl = ca.SX.sym("lam_s", n_sums)
        grad = ca.gradient(b.f, b.z)
        jac_r = ca.jacobian(b.rows, b.z)
        jac_s = ca.jacobian(b.sums, b.z) if n_sums else ca.SX(0, b.z.numel())
        lagrangian = sig * b.f + ca.dot(lam_r, b.rows)
        if n_sums:
            lagrangian += ca.dot(lam_sl, b.sums)
        hess = ca.hessian(lagrangian, b.z)[0]
        exprs = [b.f, b.rows, b.sums, _nonzeros(grad), _nonzeros(jac_r), _nonzeros(jac_s),
                 _nonzeros(hess)]
        if b.lookups:
            exprs = ca.substitute(exprs, [held], [read])
        f_e, r_e, s_e, grad_e, jr_e, js_e, h_e = exprs
        h_e = ca.cse(h_e)
        n = b.instances
        rows_here = b.rows.numel()
        values = {  # each input's MX value, and whether it is shared by the instances
            "z": (_gather(w, b.var_index), False),
            "c": (ca.DM(b.consts.T) if b.consts.size else ca.DM(0, n), False),
            "q": (_gather(pm, b.param_index), False),
            "p": (pm, True), "d": (dm, True), "sigma": (sigma, True),
            "lam_r": (ca.reshape(lam[row0 : row0 + rows_here * n], rows_here, n)
                      if rows_here else ca.MX(0, n), False),
            "lam_s": (lam_s, True),
        }
        symbols = {"z": b.z, "c": b.c, "q": b.q, "p": p, "d": d_sym, "sigma": sig,
                   "lam_r": lam_r, "lam_s": lam_sl}

        def call(kind: str, outputs: list[Any], out_names: list[str], b: StageBlock = b,
                 n: int = n, values: dict = values, symbols: dict = symbols) -> list[Any]:
            """The instances' outputs (one column each) of a function of the inputs the
            outputs depend on (CasADi does not prune an unused input across a call)."""
            used = [k for k, sym in symbols.items()
                    if sym.numel() and any(ca.depends_on(o, sym) for o in outputs)]
            fn = ca.Function(f"{b.name}_{kind}", [symbols[k] for k in used], outputs, used,
                             out_names)
            if n > 1:  # a loop; the shared inputs are not copied per instance
                fn = fn.map(f"{b.name}_{kind}_map", "serial", n,
                            [i for i, k in enumerate(used) if values[k][1]], [])
            out = fn(*[values[k][0] for k in used])
            return list(out) if isinstance(out, (list, tuple)) else [out]

        # the cost apart from the rows: IPOPT asks for the cost alone in its line search
        (f_i,) = call("f", [f_e], ["f"])
        r_i, s_i = call("g", [r_e, s_e], ["rows", "sums"])
        fg_i, gr_i = call("grad", [f_e, grad_e], ["f", "grad"])
        rj_i, sj_i, jr_i, js_i = call("jac", [r_e, s_e, jr_e, js_e],
                                      ["rows", "sums", "jac_rows", "jac_sums"])
        (h_i,) = call("hess", [h_e], ["hess"])
        f_grad_parts.append(ca.vec(fg_i))
        g_jac_parts.append(ca.vec(rj_i))
        s_jac_parts.append(sj_i)
        f_parts.append(ca.vec(f_i))
        g_parts.append(ca.vec(r_i))
        s_parts.append(s_i)
        grad_parts.append(ca.vec(gr_i))
        jac_row_parts.append(ca.vec(jr_i))
        jac_sum_parts.append(ca.vec(js_i))
        hess_parts.append(ca.vec(h_i))
        # where every local nonzero goes, instance by instance
        g_r, _ = _pattern(grad)
        jr_r, jr_c = _pattern(jac_r)
        js_r, js_c = _pattern(jac_s)
        h_r, h_c = _pattern(hess)
        for i in range(n):
            vi = b.var_index[i]
            grad_map += [(int(vi[r]), 0) for r in g_r]
            jac_rows_map += [(row0 + rows_here * i + int(r), int(vi[c])) for r, c in
                             zip(jr_r, jr_c, strict=True)]
            jac_sums_map += [(int(r), int(vi[c])) for r, c in zip(js_r, js_c, strict=True)]
            for r, c in zip(h_r, h_c, strict=True):
                row, col = int(vi[r]), int(vi[c])
                # the local Hessian is full and symmetric: (r, c) and (c, r) both appear;
                # keep one of each pair, in the upper triangle of the global one
                hess_map.append((row, col) if row <= col else None)
        row0 += rows_here * n

    def assemble(name: str, n_loc: int, targets: list[tuple[int, int] | None],
                 shape: tuple[int, int]) -> ca.Function:
        """An SX function: the local nonzeros -> the global matrix, entries summed in order."""
        loc = ca.SX.sym("loc", n_loc)
        acc: dict[tuple[int, int], Any] = {}
        for k, t in enumerate(targets):
            if t is not None:
                acc[t] = acc[t] + loc[k] if t in acc else loc[k]
        keys = sorted(acc, key=lambda rc: (rc[1], rc[0]))  # column-major
        sp = ca.Sparsity.triplet(shape[0], shape[1], [r for r, _ in keys],
                                 [c for _, c in keys])
        return ca.Function(name, [loc], [ca.SX(sp, ca.vertcat(*[acc[k] for k in keys]))])

    n_f = sum(b.instances for b in blocks)
    f_sum = assemble("stage_sum_f", n_f, [(0, 0)] * n_f, (1, 1))
    # the sums, each added up in stage order, block by block, instance by instance
    # (ca.vec(s.T) lists sum j of every instance before sum j + 1)
    s_targets: list[tuple[int, int] | None] = []
    for b in blocks:
        s_targets += [(j, 0) for j in range(n_sums) for _ in range(b.instances)]
    s_sum = assemble("stage_sum_s", len(s_targets), s_targets, (n_sums, 1))
    finish_fn = ca.Function("stage_finish", [s_sym, p], [finish_rows])

    def constraints(rows: list[Any], sums: list[Any]) -> Any:
        S = ca.densify(s_sum(ca.vertcat(*[ca.vec(s.T) for s in sums])))
        return ca.vertcat(*rows, finish_fn(S, pm))

    f_all = f_sum(ca.vertcat(*f_parts))
    g_all = constraints(g_parts, s_parts)
    grad_fn = assemble("stage_grad_f", len(grad_map), grad_map, (n_w, 1))
    grad_all = grad_fn(ca.vertcat(*grad_parts))
    # the Jacobian: the stages' own rows, and the finish rows through the sums (slope . dS/dw)
    dS_fn = assemble("stage_jac_sums", len(jac_sums_map), jac_sums_map, (n_sums, n_w))
    dS = dS_fn(ca.vertcat(*jac_sum_parts))
    slope_fn = ca.Function("stage_finish_slope", [p], [ca.densify(slope)])
    jr_fn = assemble("stage_jac_rows", len(jac_rows_map), jac_rows_map,
                        (n_rows - len(tail), n_w))
    jac_all = ca.vertcat(jr_fn(ca.vertcat(*jac_row_parts)), ca.mtimes(slope_fn(pm), dS))
    h_fn = assemble("stage_hess", len(hess_map), hess_map, (n_w, n_w))
    hess_all = h_fn(ca.vertcat(*hess_parts))

    nlp = {"x": w, "p": pm, "f": f_all, "g": g_all}
    xp, names = [w, pm], ["x", "p"]
    # each derivative function's values from its own calls (the same floats as f and g)
    derivatives = {
        "grad_f": ca.Function("nlp_grad_f", xp, [f_sum(ca.vertcat(*f_grad_parts)), grad_all],
                              names, ["f", "grad_f_x"]),
        "jac_g": ca.Function("nlp_jac_g", xp, [constraints(g_jac_parts, s_jac_parts), jac_all],
                             names, ["g", "jac_g_x"]),
        "hess_lag": ca.Function("nlp_hess_l", [w, pm, sigma, lam], [hess_all],
                                [*names, "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]),
    }
    return nlp, derivatives
