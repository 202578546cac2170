"""Console observers print what the optimizer recorded."""

import io

from vitraj.log.console import ProgressLine, TablePrinter
from vitraj.optimize.pronto import IterationRecord


def test_table_printer_rows():
    out = io.StringIO()
    p = TablePrinter(out)
    p(IterationRecord(0, 123.5, -4.0, "steepest", 0.49, 2, 0.0031, []))
    p(IterationRecord(1, 100.25, -1e-3, "quasi-newton", 1.0, 0, 0.002, ["newton: Gamma_3 not positive definite"]))
    lines = out.getvalue().splitlines()
    assert lines[0].split()[:3] == ["iter", "method", "cost"]
    assert lines[1].split()[:6] == ["0", "steepest", "123.5", "-4.000e+00", "0.49", "2"]
    assert "fallback: newton: Gamma_3" in lines[2]


def test_progress_line_counts():
    out = io.StringIO()
    p = ProgressLine(10, out)
    p(IterationRecord(3, 5.0, -0.5, "newton", 1.0, 0, 0.001, []))
    assert "iteration 4/10" in out.getvalue() and "cost 5" in out.getvalue()
