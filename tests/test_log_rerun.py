"""Rerun recordings of optimization runs, read back with rerun's own API
(``rerun.chunk.RrdReader``), and the drawable geometry they are made from."""

from collections import defaultdict

import numpy as np
import pyarrow as pa
import pytest
from rerun.chunk import RrdReader

from tests import builders
from vitraj.cli import main
from vitraj.log.geometry import cost_series, geometry, history_arrays, load_run, skeleton
from vitraj.log.rerun_log import IterationLog, write_recording
from vitraj.model.model import ModelBuilder

ARM_ENTITIES = {
    "/optimization/cost", "/optimization/dgz", "/optimization/step", "/optimization/backtracks",
    "/world/desired/links", "/world/desired/strings", "/world/desired/string_origins",
    "/world/optimized/links", "/world/optimized/strings", "/world/optimized/string_origins",
    "/joints/shoulder/desired", "/joints/shoulder/optimized", "/joints/elbow/desired", "/joints/elbow/optimized",
    "/inputs/string_x", "/inputs/string_length", "/strings/string/tension",
}


def hung3d():
    """A 3-D rod on a two-axis joint, hung by one string whose origin moves in x-y."""
    b = ModelBuilder("hung3d", gravity=(0, 0, -9.81))
    b.add_frame("pitch", "world", "ry", config="pitch")
    b.add_frame("roll", "pitch", "rx", config="roll")
    b.add_frame("hand", "roll", "const", xyz=(0, 0, -0.3))
    b.add_body("rod", "roll", 0.2, com=(0, 0, -0.15), inertia=(0.002, 0.002, 0.0001))
    b.add_frame("bar", "world", "const", xyz=(0, 0, 1.0))
    b.add_frame("origin_x", "bar", "tx", config="sx", kinematic=True)
    b.add_frame("origin", "origin_x", "ty", config="sy", kinematic=True)
    b.add_frame("len", "origin", "tz", config="slen", kinematic=True)
    b.add_distance_constraint("string", "hand", "origin", length_config="slen")
    return b.build()


def read_rrd(path):
    """Temporal data of a recording: {entity: {"timelines": set, "rows": int,
    column: [row values...]}} gathered over all its chunks, plus the static columns
    under key "static"."""
    out = defaultdict(lambda: {"timelines": set(), "rows": 0, "static": {}})
    for chunk in RrdReader(path).store().stream():
        rb = chunk.to_record_batch()
        ent = rb.schema.metadata.get(b"rerun:entity_path", b"").decode() if rb.schema.metadata else ""
        names = [n for n in rb.schema.names if n != "rerun.controls.RowId"]
        timelines = [n for n in names if n in ("time", "iteration", "log_time", "log_tick")]
        e = out[ent]
        if not timelines:
            for n in names:
                e["static"][n] = rb.column(n).to_pylist()
            continue
        e["timelines"].update(timelines)
        e["rows"] += rb.num_rows
        for n in names:
            col = rb.column(n)
            if pa.types.is_duration(col.type):  # time timeline: seconds
                vals = [v / 1e9 for v in col.cast(pa.int64()).to_pylist()]
            else:
                vals = col.to_pylist()
            e.setdefault(n, []).extend(vals)
    return out


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A 1 s waving-arm optimization (5 iterations) and its recording."""
    out = tmp_path_factory.mktemp("run") / "opt"
    assert main(["optimize", "--duration", "1", "--max-iter", "5", "--out", str(out), "-q"]) == 0
    info = write_recording(out / "recording.rrd", out, recording_id="vitraj-test-run")
    arrays, meta = load_run(out)
    return out, info, arrays, meta, read_rrd(out / "recording.rrd")


def test_entity_paths_and_timelines(run):
    out, info, arrays, meta, data = run
    store = RrdReader(out / "recording.rrd").store()
    schema = store.schema()
    assert set(schema.entity_paths()) == ARM_ENTITIES
    assert {c.name for c in schema.index_columns()} == {"iteration", "time"}
    for e in ARM_ENTITIES:
        expected = "iteration" if e.startswith("/optimization") else "time"
        assert data[e]["timelines"] == {expected}, e  # columnar sends: no log_tick/log_time
    # one recording, the id we gave, and the written file is complete (no .partial left)
    recs = RrdReader(out / "recording.rrd").recordings()
    assert [r.recording_id for r in recs] == ["vitraj-test-run"]
    assert not list(out.glob("*.partial"))
    assert info["samples"] == len(arrays["t"]) == 101 and info["dims"] == 2


def test_iteration_timeline_matches_history(run):
    out, info, arrays, meta, data = run
    n_it = meta["iterations"]
    assert n_it == len(arrays["history_cost"]) == 5
    cost = data["/optimization/cost"]
    it, expected = cost_series(history_arrays(arrays), meta["final_cost"])
    # cost of each iterate: the 5 recorded costs and the final cost after the last step
    assert cost["rows"] == len(expected) == n_it + 1
    assert cost["iteration"] == list(range(n_it + 1))
    assert np.allclose([v[0] for v in cost["Scalars:scalars"]], expected, rtol=1e-12)
    assert expected[-1] == pytest.approx(meta["final_cost"])
    for name in ("dgz", "step", "backtracks"):
        e = data[f"/optimization/{name}"]
        assert e["rows"] == n_it
        assert e["iteration"] == list(arrays["history_iteration"])
        assert np.allclose([v[0] for v in e["Scalars:scalars"]], arrays[f"history_{name}"], rtol=1e-12)
    assert data["/optimization/dgz"]["static"]["SeriesLines:names"] == [["Dg·ζ"]]


def test_time_timeline_geometry(run):
    out, info, arrays, meta, data = run
    t, q, qd = arrays["t"], arrays["q"], arrays["qd"]
    n = len(t)
    model = builders.string_arm()
    for who, qq in (("optimized", q), ("desired", qd)):
        g = geometry(model, qq)
        links = data[f"/world/{who}/links"]
        assert links["rows"] == n
        assert links["time"] == pytest.approx(list(t), abs=1e-9)
        strips = np.array(links["LineStrips2D:strips"])  # (n, 1 chain, 3 vertices, 2)
        assert strips.shape == (n, 1, 3, 2)
        flip = np.array([1.0, -1.0])  # 2-D entities are logged y-down, as rerun draws them
        assert np.allclose(strips[:, 0], g.links[0] * flip, atol=1e-6)
        strings = np.array(data[f"/world/{who}/strings"]["LineStrips2D:strips"])
        assert strings.shape == (n, 1, 2, 2)
        assert np.allclose(strings[:, 0], g.strings[:, 0] * flip, atol=1e-6)
        origins = np.array(data[f"/world/{who}/string_origins"]["Points2D:positions"])
        assert origins.shape == (n, 1, 2)
        # the string origin slides along y = 2 m at x = string_x
        assert np.allclose(origins[:, 0, 0], qq[:, 2], atol=1e-6)
        assert np.allclose(origins[:, 0, 1], -2.0, atol=1e-6)
    assert data["/world/optimized/links"]["static"]["LineStrips2D:labels"] == [["upper-fore"]]


def test_time_timeline_angles_and_inputs(run):
    out, info, arrays, meta, data = run
    q, qd, n = arrays["q"], arrays["qd"], len(arrays["t"])
    for i, name in enumerate(["shoulder", "elbow"]):
        for who, qq in (("optimized", q), ("desired", qd)):
            e = data[f"/joints/{name}/{who}"]
            assert e["rows"] == n
            assert np.allclose([v[0] for v in e["Scalars:scalars"]], qq[:, i], rtol=0, atol=1e-12)
    for i, name in ((2, "string_x"), (3, "string_length")):
        e = data[f"/inputs/{name}"]
        assert e["rows"] == n
        assert np.allclose([v[0] for v in e["Scalars:scalars"]], q[:, i], rtol=0, atol=1e-12)
    assert info["entities"]["inputs/string_length"] == n
    e = data["/strings/string/tension"]
    assert e["rows"] == n - 1 and e["time"] == pytest.approx(list(arrays["t"][:-1]), abs=1e-9)
    assert np.allclose([v[0] for v in e["Scalars:scalars"]], arrays["tension"][:, 0], rtol=0, atol=1e-12)


def test_iteration_log_observer(tmp_path):
    """The observer buffers what the optimizer records, and its history is what the
    recording's iteration timeline shows."""
    from vitraj.animation import load_mapping, read_animation
    from vitraj.animation.mapping import desired_trajectory
    from vitraj.model.files import load_model
    from vitraj.pipeline import models_dir, run_tracking

    model = load_model(models_dir() / "marionette_arm.toml")
    desired = desired_trajectory(read_animation(models_dir() / "waving_arm.anim.toml"),
                                 load_mapping(models_dir() / "waving_arm.map.toml"), model, 0.01, duration=0.5)
    log = IterationLog()
    with pytest.warns(Warning):
        res = run_tracking(model, desired, 0.01, max_iter=3, observers=[log]).result
    assert len(log) == res.iterations == 3
    h, ref = log.history(), res.history_arrays()
    for k in ref:
        assert np.array_equal(h[k], ref[k]), k
    sysd_q = res.trajectory.X[:, :model.nq]
    arrays = {"t": desired.t, "q": sysd_q, "qd": desired.q, "u": np.zeros((desired.N, 0))}
    info = write_recording(tmp_path / "r.rrd", arrays, model, history=log, final_cost=res.cost)
    data = read_rrd(tmp_path / "r.rrd")
    assert data["/optimization/step"]["rows"] == 3
    assert np.allclose([v[0] for v in data["/optimization/cost"]["Scalars:scalars"]],
                       list(ref["cost"]) + [res.cost])
    assert info["iterations"] == 3 and data["/world/optimized/links"]["rows"] == desired.N + 1


def test_three_d_model(tmp_path):
    model = hung3d()
    n = 7
    t = np.linspace(0, 0.6, n)
    q = np.zeros((n, model.nq))
    q[:, 0] = np.linspace(0, 0.5, n)  # pitch
    q[:, 1] = 0.2                     # roll
    q[:, 2:4] = [0.1, -0.05]          # string origin
    q[:, 4] = 1.2
    info = write_recording(tmp_path / "r3.rrd", {"t": t, "q": q, "qd": q * 0.5}, model, history={})
    assert info["dims"] == 3
    data = read_rrd(tmp_path / "r3.rrd")
    g = geometry(model, q)
    strips = np.array(data["/world/optimized/links"]["LineStrips3D:strips"])
    assert strips.shape == (n, 1, 2, 3)
    assert np.allclose(strips[:, 0], g.links[0], atol=1e-6)  # 3-D: no flip
    origins = np.array(data["/world/optimized/string_origins"]["Points3D:positions"])
    assert np.allclose(origins[:, 0], [0.1, -0.05, 1.0], atol=1e-6)
    assert data["/joints/pitch/desired"]["rows"] == n and data["/inputs/slen"]["rows"] == n
    assert "/optimization/cost" not in data  # no iterations logged
    assert "ViewCoordinates:xyz" in data["/world"]["static"]


def test_recording_from_run_dir_needs_no_viewer(run, tmp_path, monkeypatch):
    """write_recording only saves to a file: spawning or connecting a viewer fails loudly."""
    import rerun as rr

    def boom(*a, **k):
        raise AssertionError("a viewer was requested")

    for name in ("spawn", "connect_grpc", "serve_grpc", "serve_web"):
        if hasattr(rr.RecordingStream, name):
            monkeypatch.setattr(rr.RecordingStream, name, boom)
        if hasattr(rr, name):
            monkeypatch.setattr(rr, name, boom)
    out = run[0]
    info = write_recording(tmp_path / "again.rrd", out, builders.string_arm(), blueprint=False)
    assert (tmp_path / "again.rrd").stat().st_size > 1000
    assert info["entities"]["optimization/cost"] == run[2]["history_cost"].size + 1


# ------------------------------------------------------------------ geometry


def test_arm_geometry_is_forward_kinematics():
    model = builders.string_arm()
    sk = skeleton(model)
    assert sk.chain_names == ["upper-fore"] and sk.string_names == ["string"]
    assert [v.frame for v in sk.chains[0]] == ["shoulder", "elbow_pos", "hand"]
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, (5, 4))
    q[:, 3] += 2.5
    g = geometry(model, q)
    assert g.dims == 2
    a, b = q[:, 0], q[:, 0] + q[:, 1]
    elbow = np.stack([0.25 * np.sin(a), -0.25 * np.cos(a)], 1)
    hand = elbow + np.stack([0.2577 * np.sin(b), -0.2577 * np.cos(b)], 1)
    assert np.allclose(g.links[0][:, 0], 0.0)
    assert np.allclose(g.links[0][:, 1], elbow) and np.allclose(g.links[0][:, 2], hand)
    assert np.allclose(g.strings[:, 0, 0], hand)
    assert np.allclose(g.string_origins[:, 0], np.stack([q[:, 2], np.full(5, 2.0)], 1))


def test_geometry_of_branched_and_prismatic_models():
    # four-bar-like closed chain in 3-D: two chains, no strings
    g = geometry(builders.closed_chain_3d(), np.zeros((2, 4)))
    assert g.dims == 3 and g.link_names == ["l1-l2", "l3"] and g.strings.shape == (2, 0, 2, 3)
    # a configuration-driven translation (prismatic joint) is a gap between chains; a
    # body with nothing below it gets a stub to twice its centre of mass
    sk = skeleton(builders.spatial_chain())
    assert sk.chain_names == ["cart-link1", "link2-tipmass"]
    assert [v.frame for v in sk.chains[1]] == ["slide", "tip"]
    assert sk.chains[0][-1].frame == "pitch" and np.allclose(sk.chains[0][-1].xyz, [0.1, -0.4, 0.2])
    # a point mass at the end of a rod: the rod is drawn
    g = geometry(builders.pendulum(), np.array([[np.pi / 2]]))
    assert g.link_names == ["bob"] and np.allclose(g.links[0][0], [[0, 0], [1, 0]])
    with pytest.raises(ValueError):
        geometry(builders.pendulum(), np.zeros((3, 2)))


def test_without_desired_trajectory(run, tmp_path):
    """A simulation result (no ``qd``) gives the optimized/simulated layers only."""
    arrays = {k: v for k, v in run[2].items() if k != "qd"}
    info = write_recording(tmp_path / "sim.rrd", arrays, builders.string_arm())
    data = read_rrd(tmp_path / "sim.rrd")
    assert not [e for e in data if "desired" in e]
    assert data["/joints/elbow/optimized"]["rows"] == len(arrays["t"])
    assert "world/optimized/links" in info["entities"]


def test_several_runs_share_one_recording(tmp_path):
    """The comparison experiment logs every run into one recording, one prefix per run."""
    from vitraj.log.rerun_log import write_runs_recording
    from vitraj.model.files import load_model
    from vitraj.pipeline import models_dir

    model = load_model(models_dir() / "marionette_arm.toml")
    t = np.linspace(0, 0.5, 11)
    q = np.tile([0.3, 0.2, 0.5, 2.5], (11, 1)) + 0.01 * t[:, None]
    hist = {"iteration": np.arange(2), "cost": np.array([2.0, 1.0]), "dgz": np.array([-1.0, -0.1]),
            "method": np.array(["steepest", "newton"]), "step": np.ones(2), "backtracks": np.zeros(2, int),
            "time": np.ones(2)}
    runs = [(p, {"t": t, "q": q + k, "qd": q}, hist, 0.5, {"command": "compare"})
            for k, p in enumerate(["continuous/", "discrete_dt0.01/"])]
    info = write_runs_recording(tmp_path / "both.rrd", runs, model)
    data = read_rrd(tmp_path / "both.rrd")
    for p in ("continuous/", "discrete_dt0.01/"):
        assert data[f"/{p}optimization/cost"]["rows"] == 3
        assert data[f"/{p}world/optimized/links"]["rows"] == 11
    assert set(info["runs"]) == {"continuous/", "discrete_dt0.01/"}
