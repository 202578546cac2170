"""`vitraj play` command line (play_main), end to end on the simulated stand."""

import json
import os
import re
import subprocess
import sys

import numpy as np
import pytest

from vitraj.playback.cli import play_main
from vitraj.playback.synthetic import write_synthetic_result

from .test_playback_sim import BENCH, ROOT

pytestmark = pytest.mark.realtime  # timing-sensitive: real-time loops on a pty (run alone or serially on a loaded machine)


def test_simulated_run_writes_all_outputs(tmp_path, capsys):
    res = write_synthetic_result(tmp_path / "result.npz", duration=1.0, dt=0.02,
                                 shapes={"x1": (0.0, 0.05, 1), "x2": (0.0, -0.05, 1)})
    out = tmp_path / "run"
    rc = play_main([str(res), "--stand", str(BENCH), "--simulate", "--out", str(out),
                    "--max-misses", "50"])
    text = capsys.readouterr().out
    assert rc == 0, text
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "completed" and s["safe"] and s["simulated"]
    z = np.load(out / "recording.npz")
    M = s["ticks_sent"]
    assert z["cmd_x"].shape == (M, 4) and str(z["status"]) == "completed"
    assert re.search(r"timing at 100 Hz: \d+ ticks, lateness mean", text)
    assert (out / "playback.png").stat().st_size > 20_000
    assert (out / "simstand.jsonl").stat().st_size > 0
    # rerun: one columnar row per commanded tick on the playback_time timeline
    from rerun.chunk import RrdReader
    summary = RrdReader(out / "playback.rrd").store().summary()
    for d in ("x1", "L1", "x2", "L2"):
        assert re.search(rf"/playback/commanded/{d} rows={M} static=False timelines=\['playback_time'\]",
                         summary), summary
        n_fb = int(re.search(rf"/playback/measured/{d} rows=(\d+)", summary).group(1))
        assert n_fb == len(z["fb_t"])
    assert re.search(r"/playback/optimized/x1 rows=51 ", summary)


@pytest.mark.parametrize("port", [["--port", "/dev/does-not-exist"], []], ids=["with --port", "alone"])
def test_dry_run_never_opens_the_port(tmp_path, capsys, port):
    res = write_synthetic_result(tmp_path / "result.npz", duration=1.0, dt=0.02,
                                 shapes={"x1": (0.0, 0.05, 1), "x2": (0.0, -0.05, 1)})
    out = tmp_path / "dry"
    rc = play_main([str(res), "--stand", str(BENCH), *port, "--dry-run",
                    "--out", str(out), "--no-rerun", "--no-plot", "--max-misses", "50"])
    text = capsys.readouterr().out
    assert rc == 0
    assert ("dry run: /dev/does-not-exist is not opened" if port
            else "dry run: rehearsing on the simulated stand") in text
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "completed" and s["port"].startswith("/dev/pts/")
    assert not (out / "playback.rrd").exists() and not (out / "playback.png").exists()


def test_exit_codes_for_bad_input_and_refusal(tmp_path, capsys):
    bad = tmp_path / "bad.npz"
    np.savez(bad, t=np.arange(3.0), dt=1.0)
    assert play_main([str(bad), "--stand", str(BENCH), "--simulate", "--out", str(tmp_path / "a")]) == 2
    assert f"{bad}: q: missing required key" in capsys.readouterr().err

    fast = write_synthetic_result(tmp_path / "fast.npz", shapes={"x1": (-0.17, 0.35, 1)})
    rc = play_main([str(fast), "--stand", str(BENCH), "--simulate", "--out", str(tmp_path / "b"),
                    "--no-rerun", "--no-plot", "--quiet"])
    assert rc == 3
    assert "axis carriage_1 (x1) velocity" in capsys.readouterr().err
    assert json.loads((tmp_path / "b" / "summary.json").read_text())["ticks_sent"] == 0

    plain = write_synthetic_result(tmp_path / "plain.npz")
    rc = play_main([str(plain), "--stand", str(BENCH), "--simulate", "--closed-loop",
                    "--out", str(tmp_path / "c"), "--quiet"])
    assert rc == 3
    assert "--closed-loop needs X, U, K" in capsys.readouterr().err


def test_port_and_simulate_are_exclusive_and_required(capsys):
    assert play_main(["r.npz", "--stand", "s.toml"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "one of the arguments --port --simulate --dry-run is required" in err
    assert play_main(["r.npz", "--stand", "s.toml", "--port", "/dev/x", "--simulate"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not allowed with argument" in err


def test_a_port_that_cannot_be_opened_acknowledged_nothing(tmp_path, capsys):
    res = write_synthetic_result(tmp_path / "result.npz", duration=1.0, dt=0.02,
                                 shapes={"x1": (0.0, 0.05, 1), "x2": (0.0, -0.05, 1)})
    out = tmp_path / "run"
    rc = play_main([str(res), "--stand", str(BENCH), "--port", str(tmp_path / "ttyNONE"),
                    "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 4
    assert err.count("\n") == 1 and err.startswith(f"aborted: port: cannot open {tmp_path / 'ttyNONE'}")
    # it said "stand safe (acknowledged): port never opened"
    assert err.endswith("; port never opened, nothing was sent\n") and "acknowledged" not in err
    s = json.loads((out / "summary.json").read_text())
    assert s["port_opened"] is False and s["ticks_sent"] == 0
    assert s["shutdown"] == ["port never opened, nothing was sent"]


def test_module_entry_point_help():
    p = subprocess.run([sys.executable, "-m", "vitraj.playback", "--help"], cwd=ROOT,
                       capture_output=True, text=True, timeout=30)
    assert p.returncode == 0
    for opt in ("--stand", "--port", "--simulate", "--closed-loop", "--dry-run", "--out", "--quiet"):
        assert opt in p.stdout


def test_a_closed_stdout_does_not_stop_the_playback(tmp_path):
    """`vitraj play ... | head`: once the reader has gone, the progress lines are dropped
    and the playback goes on to its end (it failed with 'internal error: BrokenPipeError'
    on the third line, before the stand was even opened)."""
    res = write_synthetic_result(tmp_path / "result.npz", duration=1.0, dt=0.02,
                                 shapes={"x1": (0.0, 0.05, 1), "x2": (0.0, -0.05, 1)})
    out = tmp_path / "run"
    read, write = os.pipe()
    os.close(read)
    try:
        proc = subprocess.run([sys.executable, "-m", "vitraj.cli", "play", str(res), "--stand", str(BENCH),
                               "--simulate", "--out", str(out), "--no-rerun", "--no-plot", "--max-misses", "50"],
                              stdout=write, stderr=subprocess.PIPE, text=True, cwd=ROOT, timeout=120)
    finally:
        os.close(write)
    assert proc.returncode == 0, proc.stderr
    assert "BrokenPipe" not in proc.stderr and "Traceback" not in proc.stderr, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["safe"]
