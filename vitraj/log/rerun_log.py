"""Rerun recordings of optimization runs: one ``.rrd`` file per run.

A recording holds two timelines:

``iteration`` (sequence)
    ``optimization/cost`` (cost of each iterate, see
    :func:`vitraj.log.geometry.cost_series`), ``optimization/dgz`` (``Dg . zeta`` of
    each iteration's descent direction), ``optimization/step`` (accepted Armijo step
    length) and ``optimization/backtracks``.
``time`` (duration, s)
    ``world/desired/{links,strings,string_origins}`` and
    ``world/optimized/{links,strings,string_origins}`` (line strips and points, 2-D
    for planar models, else 3-D; see :mod:`vitraj.log.geometry`),
    ``joints/<angle>/{desired,optimized}`` (joint angles, rad),
    ``inputs/<kinematic configuration>`` (the string inputs: string lengths and
    string-origin positions, m, at every time sample) and ``inputs/<force input>``
    (force inputs, at the N step times ``t[:-1]``) when the model has any, and
    ``strings/<constraint>/tension`` (N, :mod:`vitraj.dynamics.strings`) when the run
    has ``tension``.

Everything is logged with columnar sends (:func:`rerun.send_columns`), one send per
entity; styling is static. Rerun's 2-D views draw y downwards (rerun-io/rerun#1387),
so 2-D geometry is logged as ``(x, -y)`` by default (``flip_y``) so that a planar
model with gravity along -y hangs down in the viewer. The recording is saved to a
file only: no viewer is spawned or connected.

Typical use, from the command line wiring::

    log = IterationLog()
    run = run_tracking(..., observers=[progress, log])
    write_recording(out / "recording.rrd", arrays, model, history=log, final_cost=res.cost)
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .geometry import cost_series, geometry, history_arrays, joint_angle_indices, load_run, run_model

ITERATION = "iteration"
TIME = "time"

DESIRED_COLOR = (40, 110, 255)
DESIRED_STRING_COLOR = (120, 160, 255, 110)
OPTIMIZED_COLOR = (235, 235, 235)  # the paper's black, on rerun's dark background
STRING_COLOR = (200, 170, 90)
ORIGIN_COLOR = (255, 80, 60)


class IterationLog:
    """Optimizer observer that buffers per-iteration scalars.

    Pass an instance in ``observers=[...]`` of :func:`vitraj.optimize.pronto.optimize`
    (or ``run_tracking``); it is called as ``observer(record, problem, eta)`` after
    every iteration and keeps the record's fields. Nothing is written until
    :func:`write_recording` is given the log as ``history``.

    Attributes
    ----------
    records : list of dict
        One dict per iteration with the keys of
        :data:`vitraj.log.geometry.HISTORY_FIELDS`.
    """

    def __init__(self):
        self.records = []

    def __call__(self, record, problem=None, eta=None):
        """Buffer one iteration record.

        Parameters
        ----------
        record : IterationRecord
            Has ``iteration, cost, dgz, method, step, backtracks, time``.
        problem, eta :
            The problem and the current trajectory (unused).
        """
        # numbered across the runs it sees (a homotopy's three runs follow one another on
        # the recording's timeline instead of overlapping); one run: its own numbers
        self.records.append({"iteration": len(self.records), "cost": float(record.cost),
                             "dgz": float(record.dgz), "method": str(record.method),
                             "step": float(record.step), "backtracks": int(record.backtracks),
                             "time": float(record.time),
                             "fallbacks": "; ".join(getattr(record, "fallbacks", []) or [])})

    def __len__(self):
        return len(self.records)

    def history(self) -> dict:
        """The buffered iterations as arrays.

        Returns
        -------
        dict of ndarray
            Keys ``iteration, cost, dgz, method, step, backtracks, time, fallbacks`` (the
            ``history_<field>`` arrays of ``result.npz`` without the prefix).
        """
        r = self.records
        return {"iteration": np.array([x["iteration"] for x in r], dtype=np.int64),
                "cost": np.array([x["cost"] for x in r], dtype=float),
                "dgz": np.array([x["dgz"] for x in r], dtype=float),
                "method": np.array([x["method"] for x in r], dtype=str),
                "step": np.array([x["step"] for x in r], dtype=float),
                "backtracks": np.array([x["backtracks"] for x in r], dtype=np.int64),
                "time": np.array([x["time"] for x in r], dtype=float),
                "fallbacks": np.array([x["fallbacks"] for x in r], dtype=str)}


def _durations(t):
    """Seconds as nanosecond timedeltas, rounded (rerun truncates float seconds)."""
    return np.round(np.asarray(t, float) * 1e9).astype(np.int64).astype("timedelta64[ns]")


def _strips_column(rr, dims, strips_per_row, n):
    """LineStrips column with ``strips_per_row`` strips in each of ``n`` rows.

    ``strips_per_row`` is a list (one per strip index) of arrays (n, L, dims)."""
    arch = rr.LineStrips2D if dims == 2 else rr.LineStrips3D
    flat = [s[k] for k in range(n) for s in strips_per_row]
    return arch.columns(strips=flat).partition([len(strips_per_row)] * n)


def _points_column(rr, dims, pts):
    """Points column from an array (n, m, dims): m points per row."""
    n, m = pts.shape[:2]
    arch = rr.Points2D if dims == 2 else rr.Points3D
    return arch.columns(positions=pts.reshape(n * m, dims)).partition([m] * n)


def _log_geometry(rec, rr, prefix, geo, times, link_color, string_color, origin_color, draw_order):
    dims, n = geo.dims, geo.n
    L = rr.LineStrips2D if dims == 2 else rr.LineStrips3D
    P = rr.Points2D if dims == 2 else rr.Points3D
    radius = rr.components.Radius.ui_points
    extra = {"draw_order": draw_order} if dims == 2 else {}
    sent = {}
    if geo.links:
        rec.log(f"{prefix}/links", L.from_fields(colors=[link_color], radii=[radius(3.0)],
                                                 labels=geo.link_names, **extra), static=True)
        rec.send_columns(f"{prefix}/links", indexes=[rr.TimeColumn(TIME, duration=_durations(times))],
                         columns=_strips_column(rr, dims, geo.links, n))
        sent["links"] = len(geo.links)
    if geo.string_names:
        segs = [geo.strings[:, j] for j in range(len(geo.string_names))]
        rec.log(f"{prefix}/strings", L.from_fields(colors=[string_color], radii=[radius(1.0)], **extra),
                static=True)
        rec.send_columns(f"{prefix}/strings", indexes=[rr.TimeColumn(TIME, duration=_durations(times))],
                         columns=_strips_column(rr, dims, segs, n))
        rec.log(f"{prefix}/string_origins", P.from_fields(colors=[origin_color], radii=[radius(4.0)],
                                                          labels=geo.string_names, **extra), static=True)
        rec.send_columns(f"{prefix}/string_origins", indexes=[rr.TimeColumn(TIME, duration=_durations(times))],
                         columns=_points_column(rr, dims, geo.string_origins))
        sent["strings"] = sent["string_origins"] = len(geo.string_names)
    return sent


def _series(rec, rr, path, index, values, name, color, width=1.5):
    rec.log(path, rr.SeriesLines(names=name, colors=[color], widths=width), static=True)
    rec.send_columns(path, indexes=[index], columns=rr.Scalars.columns(scalars=np.asarray(values, float)))


def _blueprint(rrb, dims):
    space = rrb.Spatial2DView(origin="world", name="marionette") if dims == 2 else \
        rrb.Spatial3DView(origin="world", name="marionette")
    return rrb.Blueprint(rrb.Horizontal(
        space,
        rrb.Vertical(rrb.TimeSeriesView(origin="optimization", name="optimization (iteration timeline)"),
                     rrb.TimeSeriesView(origin="joints", name="joint angles"),
                     rrb.TimeSeriesView(origin="inputs", name="string inputs")),
        column_shares=[3, 2]), collapse_panels=False)


def write_recording(path, run, model=None, *, history=None, final_cost=None, meta=None, dims=None,
                    flip_y=True, blueprint=True, application_id="vitraj", recording_id=None):
    """Write one rerun recording (``.rrd``) of an optimization run.

    Parameters
    ----------
    path : str or Path
        Output file. It is written beside as ``<name>.partial`` and renamed into
        place when complete.
    run : str, Path or Mapping
        A run directory (``result.npz`` and ``result.json``) or a mapping of the
        ``result.npz`` arrays. Used: ``t``, ``q``, ``qd``, ``u`` and the
        ``history_<field>`` arrays. Without ``qd`` (e.g. a ``vitraj simulate`` run)
        the ``desired`` entities are left out.
    model : Model, str or Path, optional
        The run's model (or its file); default: ``meta["model"]``.
    history : IterationLog, Mapping or list, optional
        Per-iteration history (see :func:`vitraj.log.geometry.history_arrays`);
        default: the run's ``history_<field>`` arrays.
    final_cost : float, optional
        Cost after the last iteration, appended to ``optimization/cost``; default:
        ``meta["final_cost"]``.
    meta : dict, optional
        Run metadata (``result.json``); default: read from the run directory.
    dims : {None, 2, 3}
        Geometry dimension; None picks 2 for planar models (see
        :func:`vitraj.log.geometry.geometry`).
    flip_y : bool
        Log 2-D geometry as ``(x, -y)`` (rerun's 2-D views draw y downwards).
    blueprint : bool
        Save a default layout (spatial view, optimization, joint and input plots).
    application_id, recording_id : str
        Rerun identifiers; ``recording_id`` defaults to a fresh UUID.

    Returns
    -------
    dict
        What was logged: ``path``, ``entities`` (entity path -> number of rows),
        ``dims``, ``iterations`` and ``samples`` (N + 1).
    """
    return write_runs_recording(path, [("", run, history, final_cost, meta)], model, dims=dims, flip_y=flip_y,
                                blueprint=blueprint, application_id=application_id, recording_id=recording_id)


def write_runs_recording(path, runs, model=None, *, dims=None, flip_y=True, blueprint=True,
                         application_id="vitraj", recording_id=None, name=None):
    """Write several runs of one model into ONE rerun recording (``.rrd``).

    Parameters
    ----------
    path : str or Path
    runs : list of (prefix, run, history, final_cost, meta)
        ``run``, ``history``, ``final_cost`` and ``meta`` as in :func:`write_recording`;
        each run's entities are logged under ``prefix`` (e.g. ``"discrete_dt0.01/"``;
        ``""`` for the plain layout of :func:`write_recording`).
    model, dims, flip_y, blueprint, application_id, recording_id
        As in :func:`write_recording` (the default blueprint is used only for a single
        unprefixed run).
    name : str, optional
        Recording name.

    Returns
    -------
    dict
        ``path``, ``entities`` (entity path -> rows), ``dims``, and per prefix
        ``iterations`` and ``samples``.
    """
    import rerun as rr
    import rerun.blueprint as rrb

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    rec = rr.RecordingStream(application_id, recording_id=recording_id, make_default=False,
                             make_thread_default=False, send_properties=True)
    entities, per_run, dims_used = {}, {}, None
    single = len(runs) == 1 and runs[0][0] == ""
    try:
        for prefix, run, history, final_cost, meta in runs:
            arrays, run_meta = load_run(run)
            meta = dict(run_meta if meta is None else meta)
            mdl = run_model(meta, model)
            if dims_used is None:
                # geometry dimension of the first run fixes the blueprint
                probe = geometry(mdl, np.asarray(arrays["q"], float)[:1], dims=dims)
                dims_used = probe.dims
                rec.save(tmp, default_blueprint=_blueprint(rrb, dims_used) if (blueprint and single) else None)
                rec.send_recording_name(name or f"{meta.get('command', 'run')} {mdl.name}")
            info = _log_run(rec, rr, prefix, arrays, meta, mdl, history, final_cost, dims, flip_y)
            entities.update(info["entities"])
            per_run[prefix] = {"iterations": info["iterations"], "samples": info["samples"]}
        rec.flush()
    except BaseException:
        rec.disconnect()
        tmp.unlink(missing_ok=True)
        raise
    rec.disconnect()
    os.replace(tmp, path)
    out = {"path": path, "entities": entities, "dims": dims_used, "runs": per_run}
    if single:
        out.update(per_run[""])
    return out


def _log_run(rec, rr, prefix, arrays, meta, model, history, final_cost, dims, flip_y):
    """Log one run's entities under ``prefix`` into the open recording ``rec``."""
    hist = history_arrays(history if history is not None else arrays)
    if final_cost is None:
        final_cost = meta.get("final_cost")
    t = np.asarray(arrays["t"], float)
    q = np.asarray(arrays["q"], float)
    has_desired = "qd" in arrays  # a simulation has no desired trajectory
    qd = np.asarray(arrays["qd"] if has_desired else q, float)
    n = len(t)
    if q.shape != (n, model.nq) or qd.shape != (n, model.nq):
        raise ValueError(f"q {q.shape} and qd {qd.shape} must both be (len(t), nq) = ({n}, {model.nq})")

    both = geometry(model, np.vstack([q, qd]), dims=dims)
    if both.dims == 2 and flip_y:
        for a in [*both.links, both.strings, both.string_origins]:
            a[..., 1] *= -1.0
    g_opt, g_des = both.rows(slice(0, n)), both.rows(slice(n, 2 * n))

    entities = {}
    props = {"model": model.name, "model_file": str(meta.get("model", "")), "samples": n,
             "dt": float(np.asarray(arrays.get("dt", t[1] - t[0] if n > 1 else 0.0))),
             "iterations": int(len(hist["cost"])), "dims": both.dims}
    for k in ("converged", "message", "final_cost", "initial_cost", "method"):
        if k in meta and meta[k] is not None:
            props[k] = meta[k]
    rec.send_property("vitraj" + ("_" + prefix.strip("/") if prefix else ""), rr.AnyValues(**props))

    # ---- iteration timeline
    it, cost = cost_series(hist, final_cost)
    if it.size:
        _series(rec, rr, prefix + "optimization/cost", rr.TimeColumn(ITERATION, sequence=it), cost, "cost",
                (255, 200, 60))
        entities[prefix + "optimization/cost"] = it.size
    m = len(hist["cost"])
    if m:
        idx = rr.TimeColumn(ITERATION, sequence=np.asarray(hist["iteration"], np.int64))
        for name, label, color in (("dgz", "Dg·ζ", (120, 200, 255)), ("step", "step length", (120, 255, 140)),
                                   ("backtracks", "backtracks", (200, 200, 200))):
            if len(hist[name]) == m:
                _series(rec, rr, prefix + f"optimization/{name}", idx, hist[name], label, color)
                entities[prefix + f"optimization/{name}"] = m

    # ---- time timeline: geometry
    layers = [(prefix + "world/optimized", g_opt, (OPTIMIZED_COLOR, STRING_COLOR, ORIGIN_COLOR), 2.0)]
    if has_desired:
        layers.insert(0, (prefix + "world/desired", g_des, (DESIRED_COLOR, DESIRED_STRING_COLOR,
                                                   DESIRED_STRING_COLOR), 1.0))
    for layer, geo, colors, order in layers:
        for k in _log_geometry(rec, rr, layer, geo, t, *colors, order):
            entities[f"{layer}/{k}"] = n
    if both.dims == 3:
        up = np.asarray(model.gravity, float)
        vc = rr.ViewCoordinates.RIGHT_HAND_Z_UP if abs(up[2]) >= abs(up[1]) else \
            rr.ViewCoordinates.RIGHT_HAND_Y_UP
        rec.log(prefix + "world", vc, static=True)

    # ---- time timeline: joint angles and inputs
    tcol = rr.TimeColumn(TIME, duration=_durations(t))
    for i in joint_angle_indices(model):
        name = model.config_names[i]
        if has_desired:
            _series(rec, rr, prefix + f"joints/{name}/desired", tcol, qd[:, i], f"{name} desired", DESIRED_COLOR, 2.0)
            entities[prefix + f"joints/{name}/desired"] = n
        _series(rec, rr, prefix + f"joints/{name}/optimized", tcol, q[:, i], f"{name} optimized", OPTIMIZED_COLOR)
        entities[prefix + f"joints/{name}/optimized"] = n
    for i in model.kinematic_indices:
        name = model.config_names[int(i)]
        _series(rec, rr, prefix + f"inputs/{name}", tcol, q[:, int(i)], name, STRING_COLOR)
        entities[prefix + f"inputs/{name}"] = n
    u = np.asarray(arrays.get("u", np.zeros((n - 1, 0))), float).reshape(max(n - 1, 0), -1)
    if model.nu and u.shape[1] == model.nu:
        tu = rr.TimeColumn(TIME, duration=_durations(t[:-1]))
        for j, name in enumerate(model.input_names):
            _series(rec, rr, prefix + f"inputs/{name}", tu, u[:, j], name, (255, 140, 200))
            entities[prefix + f"inputs/{name}"] = n - 1
    if "tension" in arrays:
        T = np.asarray(arrays["tension"], float)
        tt = rr.TimeColumn(TIME, duration=_durations(t[:len(T)]))
        for j, name in enumerate(np.asarray(arrays["tension_names"]).tolist()):
            _series(rec, rr, prefix + f"strings/{name}/tension", tt, T[:, j], f"{name} tension", STRING_COLOR)
            entities[prefix + f"strings/{name}/tension"] = len(T)
    return {"entities": entities, "dims": both.dims, "iterations": len(hist["cost"]), "samples": n}

