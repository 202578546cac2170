"""Print :class:`~vitraj.symbolic.derive.Program` objects as C or numpy source.

Both backends compute the same straight-line program. Before printing, common
subexpressions inside each run of consecutive intermediates are eliminated with
``sympy.cse`` (the derivation already shares the tree's structure, so cse only finds
what is left, e.g. repeated products in dot products).

C: ``void NAME(const double *q, [const double *dq,] double *out)`` zeroes ``out`` and
fills it; ``void NAME_batch(long n, ...)`` loops over ``n`` points stored row-major.

numpy: ``def NAME(q, [dq]) -> out`` where ``q`` has shape ``(N, nq)`` and ``out``
``(N, size)``: one point or many time steps in one call.
"""

from __future__ import annotations

import sympy as sp
from sympy.printing.c import C99CodePrinter
from sympy.printing.numpy import NumPyPrinter

CSE_CHUNK = 400  # intermediates per cse call: bounded cost on large programs


class _CPrinter(C99CodePrinter):
    def _print_Pow(self, expr):
        b, e = expr.as_base_exp()
        if e.is_Integer and 1 < int(e) <= 4:
            s = self.parenthesize(b, 100)
            return "(" + "*".join([s] * int(e)) + ")"
        if e == -1:
            return f"(1.0/{self.parenthesize(b, 100)})"
        if e == sp.Rational(1, 2):
            return f"sqrt({self._print(b)})"
        return super()._print_Pow(expr)


def _with_cse(stmts):
    """Yield statements with cse applied to runs of ``let`` statements."""
    run = []
    counter = [0]

    def flush():
        if not run:
            return []
        syms = [s for s, _ in run]
        exprs = [e for _, e in run]
        gen = sp.numbered_symbols(f"c{counter[0]}_", real=True)
        counter[0] += 1
        repl, red = sp.cse(exprs, symbols=gen, optimizations=None, order="none")
        # A hoisted subexpression may use intermediates defined inside this run, so
        # each one is emitted just before its first use (after what it depends on).
        pending = dict(repl)
        out = []

        def need(expr):
            for s in sorted(expr.free_symbols, key=str):
                if s in pending:
                    e = pending.pop(s)
                    need(e)
                    out.append(("let", s, e))

        for s, e in zip(syms, red):
            need(e)
            out.append(("let", s, e))
        run.clear()
        return out

    for st in stmts:
        if st[0] == "let":
            run.append((st[1], st[2]))
            if len(run) >= CSE_CHUNK:
                yield from flush()
        else:
            yield from flush()
            yield st
    yield from flush()


def to_c(prog, use_cse=True) -> str:
    p = _CPrinter()
    args = ", ".join(f"const double *restrict {n}" for n, _ in prog.inputs)
    lines = [f"void {prog.name}({args}, double *restrict out)", "{"]
    lines.append(f"    for (int i = 0; i < {prog.size}; ++i) out[i] = 0.0;")
    for name, size in prog.inputs:
        for i in range(size):
            lines.append(f"    const double {name}_{i} = {name}[{i}];")
    lines.append("    (void)0;")
    stmts = _with_cse(prog.stmts) if use_cse else prog.stmts
    for st in stmts:
        if st[0] == "let":
            lines.append(f"    const double {st[1]} = {p.doprint(st[2])};")
        else:
            lines.append(f"    out[{st[1]}] += {p.doprint(st[2])};")
    lines.append("}")
    ptr = ", ".join(f"const double *{n}" for n, _ in prog.inputs)
    calls = ", ".join(f"{n} + k * {s}" for n, s in prog.inputs)
    lines += [f"void {prog.name}_batch(long n, {ptr}, double *out)", "{",
              f"    for (long k = 0; k < n; ++k) {prog.name}({calls}, out + k * {prog.size});", "}", ""]
    return "\n".join(lines)


def to_numpy(prog, use_cse=True) -> str:
    p = NumPyPrinter({"fully_qualified_modules": True})
    args = ", ".join(n for n, _ in prog.inputs)
    first = prog.inputs[0][0]
    lines = [f"def {prog.name}({args}):",
             f"    out = numpy.zeros(({first}.shape[0], {prog.size}))"]
    for name, size in prog.inputs:
        for i in range(size):
            lines.append(f"    {name}_{i} = {name}[:, {i}]")
    stmts = _with_cse(prog.stmts) if use_cse else prog.stmts
    for st in stmts:
        if st[0] == "let":
            lines.append(f"    {st[1]} = {p.doprint(st[2])}")
        else:
            lines.append(f"    out[:, {st[1]}] += {p.doprint(st[2])}")
    lines.append("    return out")
    lines.append("")
    return "\n".join(lines)
