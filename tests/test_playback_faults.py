"""Fault injection on the simulated stand over a pty.  Each fault must end
with the stand stopped (or disabled) and the recording intact up to the fault."""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from vitraj.playback import protocol as P
from vitraj.playback.recording import read_recording, recording_to_npz
from vitraj.playback.simstand import SimulatedStand
from vitraj.playback.stand import load_stand
from vitraj.playback.synthetic import write_synthetic_result

from .test_playback_sim import (
    BENCH,
    ROOT,
    TOLERANT_MISSES,
    assert_recording_intact,
    assert_stand_at_rest,
    received_kinds,
    received_setpoints,
    run_on_sim,
)

pytestmark = pytest.mark.realtime  # timing-sensitive: real-time loops on a pty (run alone or serially on a loaded machine)

WATCHDOG = load_stand(BENCH).watchdog_timeout


def test_stand_stops_answering(tmp_path):
    stand, r, oc, ev, summary = run_on_sim(tmp_path, faults=["silent@60"])
    assert oc.status == "aborted" and oc.exit_code == 4
    assert "stand not answering" in oc.reason
    # detected after feedback_timeout (0.15 s = 15 ticks at 100 Hz), not much later
    assert 60 + 10 <= oc.ticks_sent <= 60 + 30
    # the stand still listens: it got stop then disable, but cannot acknowledge
    assert received_kinds(ev)[-4:] == ["X", "X", "D", "D"]   # each retried once
    assert not oc.safe and oc.shutdown == ["X: not acknowledged", "D: not acknowledged"]
    assert_stand_at_rest(summary, ev)
    rec = assert_recording_intact(oc, ev)
    # feedback was recorded up to the moment the stand fell silent, and not after
    assert max(f["tick"] for f in rec["fb"]) == 59
    assert rec["end"]["status"] == "aborted"


def test_stand_returns_garbage(tmp_path):
    stand, r, oc, ev, summary = run_on_sim(tmp_path, faults=["garbage@60"])
    assert oc.status == "aborted"
    assert "consecutive bad frames" in oc.reason
    assert 60 <= oc.ticks_sent <= 60 + 15  # 5 bad frames, about one per tick
    assert received_kinds(ev)[-2:] == ["X", "D"] or received_kinds(ev)[-4:] == ["X", "X", "D", "D"]
    assert_stand_at_rest(summary, ev)
    rec = assert_recording_intact(oc, ev)
    assert max(f["tick"] for f in rec["fb"]) == 59  # nothing corrupt was recorded as feedback
    # the host's link counters saw the corruption
    assert rec["end"]["reason"] == oc.reason


def test_port_disappears_mid_run(tmp_path):
    # the simulated firmware keeps running after its pty is closed
    stand, r, oc, ev, summary = run_on_sim(tmp_path, faults=["vanish@60"], after=WATCHDOG + 0.2)
    assert oc.status == "aborted"
    assert oc.reason.startswith("port: ")
    assert not oc.safe and "port failed" in oc.shutdown[0]
    assert 60 <= oc.ticks_sent <= 63
    # nothing reached the stand after the unplug; its watchdog stopped the motors
    assert max(received_setpoints(ev)) == 59
    trip = [e for e in ev if e["ev"] == "state" and e["to"] == "S"]
    assert len(trip) == 1 and trip[0]["why"] == "watchdog"
    last_rx = max(e["t"] for e in ev if e["ev"] == "rx")
    # (the rx event is logged a few microseconds after the firmware notes its arrival)
    assert WATCHDOG - 0.002 <= trip[0]["t"] - last_rx <= WATCHDOG + 0.05
    assert summary["flags"] & P.FLAG_WATCHDOG
    assert_stand_at_rest(summary, ev, states=("S",))
    assert_recording_intact(oc, ev, allow_unreceived_after=59)


def _host(tmp_path, port, result, out):
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    cmd = [sys.executable, "-m", "vitraj.playback", str(result), "--stand", str(BENCH),
           "--port", port, "--out", str(out), "--quiet", "--no-rerun", "--no-plot",
           "--max-misses", str(TOLERANT_MISSES)]
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stderr=subprocess.PIPE, text=True)


def _wait_for_cmd_lines(path, n, proc, timeout=20.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and path.read_text().count('"type":"cmd"') >= n:
            return
        assert proc.poll() is None, proc.stderr.read()
        time.sleep(0.01)
    raise AssertionError("host did not start playing")


@pytest.mark.parametrize("sig, reason", [(signal.SIGINT, "by SIGINT (Ctrl-C)"),
                                         (signal.SIGTERM, "by SIGTERM")], ids=["SIGINT", "SIGTERM"])
def test_sigint_stops_and_disables(tmp_path, sig, reason):
    result = write_synthetic_result(tmp_path / "result.npz", duration=4.0)
    out = tmp_path / "out"
    with SimulatedStand(BENCH, tmp_path / "sim.jsonl") as sim:
        host = _host(tmp_path, sim.port, result, out)
        _wait_for_cmd_lines(out / "recording.jsonl", 80, host)
        sent_before = (out / "recording.jsonl").read_text().count('"type":"cmd"')
        host.send_signal(sig)  # a real SIGINT, as from Ctrl-C, or SIGTERM
        rc = host.wait(10)
        err = host.stderr.read()
        time.sleep(0.15)
    ev, summary = sim.events(), sim.summary()
    assert rc == 130, err
    # it said "interrupted: interrupted ()"
    assert err == f"interrupted: {reason}; stand safe (acknowledged): X: acknowledged; D: acknowledged\n"
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "interrupted" and s["safe"] is True and s["reason"] == reason
    assert s["shutdown"] == ["X: acknowledged", "D: acknowledged"]
    kinds = received_kinds(ev)
    assert kinds[-2:] == ["X", "D"]
    states = [(e["frm"], e["to"], e["why"]) for e in ev if e["ev"] == "state"]
    assert states == [("D", "E", "enable"), ("E", "S", "stop"), ("S", "D", "disable")]
    assert_stand_at_rest(summary, ev)
    rec = read_recording(out / "recording.jsonl")
    ticks = [c["tick"] for c in rec["cmd"]]
    # it stops within 0.3 s of the signal (counted from the set-points recorded when it
    # was sent: a loaded machine may delay the test itself)
    assert ticks == list(range(len(ticks))) and sent_before <= len(ticks) <= sent_before + 30
    rx = received_setpoints(ev)
    assert sorted(rx) == ticks and all(rx[c["tick"]] == c["c"] for c in rec["cmd"])
    assert rec["end"]["status"] == "interrupted"
    z = np.load(out / "recording.npz")
    assert z["cmd_tick"].tolist() == ticks


def test_watchdog_stops_motors_when_host_dies(tmp_path):
    result = write_synthetic_result(tmp_path / "result.npz", duration=1.5)
    out = tmp_path / "out"
    with SimulatedStand(BENCH, tmp_path / "sim.jsonl") as sim:
        host = _host(tmp_path, sim.port, result, out)
        _wait_for_cmd_lines(out / "recording.jsonl", 80, host)
        host.kill()  # SIGKILL: no shutdown code runs in the host
        host.wait(5)
        t_kill = time.monotonic()
        time.sleep(WATCHDOG + 0.25)
    ev, summary = sim.events(), sim.summary()
    trip = [e for e in ev if e["ev"] == "state" and e["to"] == "S"]
    assert len(trip) == 1 and trip[0]["why"] == "watchdog"
    last_rx = max(e["t"] for e in ev if e["ev"] == "rx")
    assert last_rx <= t_kill
    # (the rx event is logged a few microseconds after the firmware notes its arrival)
    assert WATCHDOG - 0.002 <= trip[0]["t"] - last_rx <= WATCHDOG + 0.05
    # the motors were moving just before the trip and not at all after it
    m = [e for e in ev if e["ev"] == "m"]
    before = [e["pos"] for e in m if last_rx - 0.2 < e["t"] < last_rx]
    after = [e["pos"] for e in m if e["t"] > trip[0]["t"]]
    assert np.max(np.abs(np.diff(before, axis=0))) > 1e-4
    assert len(after) >= 5 and all(p == after[0] for p in after)
    assert summary["state"] == "S" and summary["flags"] & P.FLAG_WATCHDOG
    assert max(abs(v) for v in summary["vel"]) == 0.0
    # the host's flushed recording survived the SIGKILL: every set-point the
    # stand received is recorded identically (at most the one in flight is not)
    rec = read_recording(out / "recording.jsonl")
    ticks = [c["tick"] for c in rec["cmd"]]
    assert ticks == list(range(len(ticks))) and len(ticks) >= 80
    rx = received_setpoints(ev)
    assert set(ticks) <= set(rx) and set(rx) - set(ticks) <= {len(ticks)}
    assert all(rx[c["tick"]] == c["c"] for c in rec["cmd"])
    assert rec["end"] is None
    z = np.load(recording_to_npz(out / "recording.jsonl", tmp_path / "crashed.npz"))
    assert str(z["status"]) == "incomplete" and len(z["cmd_tick"]) == len(ticks)


def test_host_too_slow_aborts_on_consecutive_deadline_misses(tmp_path):
    def slow_estimator(m):  # takes 2.5 command periods each optimizer step
        time.sleep(0.025)
        return m.x_nominal

    stand, r, oc, ev, summary = run_on_sim(tmp_path, result_kw={"gains": 0.1}, closed_loop=True,
                                           estimator=slow_estimator, max_misses=5)
    assert oc.status == "aborted"
    assert oc.reason.startswith("real-time: 5 consecutive deadline misses")
    k = stand.max_consecutive_misses
    assert oc.stats.max_consecutive_misses == k and oc.stats.misses >= k
    play_start = oc.plan.play_start
    # the misses start with the first optimizer step, k ticks later the loop aborts
    assert oc.ticks_sent == play_start + k
    assert received_kinds(ev)[-2:] == ["X", "D"] and oc.safe
    assert_stand_at_rest(summary, ev)
    assert_recording_intact(oc, ev)


def test_tick_outside_the_sent_range_fails_the_check(tmp_path):
    # a stand that reports a tick it was never sent used to bypass the tracking check
    stand, r, oc, ev, summary = run_on_sim(tmp_path, faults=["badtick@60"])
    assert oc.status == "aborted"
    assert "outside the range sent so far (0.." in oc.reason
    assert 60 <= oc.ticks_sent <= 63
    assert received_kinds(ev)[-2:] == ["X", "D"] and oc.safe
    assert_stand_at_rest(summary, ev)
    rec = assert_recording_intact(oc, ev)
    bad = [f for f in rec["fb"] if f["tick"] >= 1000]
    assert len(bad) == 1 and "e" not in bad[0]  # recorded as received, without an expectation


def test_stand_that_adds_a_sensor_value_mid_run(tmp_path):
    stand, r, oc, ev, summary = run_on_sim(tmp_path, faults=["extra_sensor@60"])
    assert oc.status == "aborted"
    assert "stand reported 3 sensor values at tick" in oc.reason
    assert "expected 2 (theta1, theta2) as at the handshake" in oc.reason
    assert received_kinds(ev)[-2:] == ["X", "D"] and oc.safe
    assert_stand_at_rest(summary, ev)
    # the odd row is in the recording as it came; the npz keeps the header's width and
    # says how many rows did not fit it
    rec = assert_recording_intact(oc, ev)
    assert len(rec["fb"][-1]["s"]) == 3
    z = np.load(oc.recording_npz)
    assert z["fb_sensors"].shape == (len(rec["fb"]), 2)
    assert json.loads(str(z["ragged"])) == {"s": 1}
    assert oc.recording_errors == []


def test_summary_survives_a_stand_that_adds_a_sensor_value(tmp_path, monkeypatch, capsys):
    # through the CLI: the run aborts, and summary.json is written all the same
    from vitraj.playback import cli
    from vitraj.playback.simstand import SimulatedStand

    class Faulty(SimulatedStand):
        def __init__(self, *a, **kw):
            super().__init__(*a, faults=["extra_sensor@40"],
                             **{k: v for k, v in kw.items() if k != "faults"})

    monkeypatch.setattr(cli, "_simulator", lambda stand, path, out: Faulty(path, out / "simstand.jsonl"))
    result = write_synthetic_result(tmp_path / "result.npz")
    out = tmp_path / "run"
    rc = cli.play_main([str(result), "--stand", str(BENCH), "--simulate", "--out", str(out),
                        "--max-misses", str(TOLERANT_MISSES)])
    err = capsys.readouterr().err
    assert rc == 4 and err.count("\n") == 1 and "sensor values" in err
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "aborted" and "sensor values" in s["reason"] and s["safe"]
    assert (out / "playback.png").exists() and (out / "recording.npz").exists()
