"""Writing optimization and simulation results, atomically.

A run's output directory is written into a temporary sibling directory and renamed
into place only when complete, so an interrupted run never leaves a half-written
result that looks complete. An existing output directory is replaced only then.

``result.npz`` keys: ``t``, ``dt``, ``q`` (N+1, nq), ``p`` (N+1, nd), ``v`` (N+1, nk),
``u`` (N, nu), ``rho`` (N, nk), ``X``, ``U``, ``K`` (final projection gains, with
``U = mu + K (alpha - X)``), ``lam``, ``Xd``, ``Ud``, ``qd`` (desired configurations),
``config_names``, ``kinematic_names``, ``state_names``, ``input_names``, the string
tensions ``tension`` (N, n_strings) [N] with ``tension_names``
(:mod:`vitraj.dynamics.strings`) and the per-iteration history as ``history_<field>``.
``result.json`` holds the run's settings and outcome, including ``strings``: per string
its smallest and largest tension and how long it pushes.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np


def write_run(out_dir, arrays: dict, meta: dict, extra_files=None):
    """Write ``result.npz`` and ``result.json`` (plus ``extra_files``: name -> callable(path))
    into ``out_dir`` atomically. Returns the output path."""
    out = Path(out_dir)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        np.savez(tmp / "result.npz", **arrays)
        (tmp / "result.json").write_text(json.dumps(meta, indent=2, default=_json_default))
        for name, writer in (extra_files or {}).items():
            writer(tmp / name)
        if out.exists():
            old = out.with_name(f".{out.name}.old-{os.getpid()}")
            os.replace(out, old)
            os.replace(tmp, out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o)}")
