"""The bundled scenario: the waving arm optimized within a stand, then played on it.

* the lag-compensated tracking check (vitraj.playback.tracking) against the drive
  model of the simulated firmware, stepped deterministically with host jitter: its
  worst error stays a small fraction of the tolerance, where the old same-instant
  comparison came within a quarter of aborting (issue 12, item 4);
* ``vitraj play RESULT --simulate`` with no ``--stand``: the stand the result names
  (issue 12, item 5), on the line-protocol stand and on the Dynamixel bus;
* a stand built for another model refuses the result.
"""

import json
import math
import re

import numpy as np
import pytest

from vitraj.cli import main as vitraj_main
from vitraj.playback import protocol as P
from vitraj.playback.cli import play_main
from vitraj.playback.preflight import build_plan, prepare_sequence
from vitraj.playback.result import load_result
from vitraj.playback.simstand import Firmware
from vitraj.playback.stand import load_stand
from vitraj.playback.tracking import LagModel

from .test_playback_sim import ROOT

pytestmark = pytest.mark.realtime  # timing-sensitive: real-time loops on a pty (run alone or serially on a loaded machine)

ARM_STAND = ROOT / "models" / "stand_marionette_arm.toml"
DXL_STAND = ROOT / "models" / "stand_dynamixel_arm.toml"


@pytest.fixture(scope="module")
def waving(tmp_path_factory):
    """The default job optimized within the bundled stand (about 2 s of optimizer time)."""
    out = tmp_path_factory.mktemp("waving") / "result"
    assert vitraj_main(["optimize", "--stand", "models/stand_marionette_arm.toml", "--out",
                        str(out), "--no-figures", "--quiet"]) == 0
    return out


def _replay_on_firmware(plan, stand, y0, rng, jitter):
    """Step the simulated firmware's drive model through a plan; return measured, expected,
    commanded-at-the-same-tick, all (ticks, axes)."""
    fw = Firmware(stand)
    fw.p, fw.r = y0.copy(), y0.copy()
    fw.state = P.STATE_ENABLED
    dt = 1.0 / stand.simulator.physics_rate
    h = plan.h
    # host lateness: mostly under 2 ms, now and then up to 8 ms; transit 0.2 ms
    late = rng.uniform(0, 2e-3, plan.n_ticks) * jitter
    spikes = rng.random(plan.n_ticks) < 0.02 * jitter
    late[spikes] = rng.uniform(2e-3, 8e-3, spikes.sum())
    sent = np.arange(plan.n_ticks) * h + late
    lag = LagModel(y0, stand.drive_time_constant, plan.n_ticks)
    t, meas, expect = 0.0, [], []
    for j in range(plan.n_ticks):
        while t + dt <= sent[j] + 2e-4:
            fw.last_valid = t
            fw.step(dt, t)
            t += dt
        meas.append(fw.p.copy())  # the feedback answering S_j: before j acts
        expect.append(lag.sent(j, sent[j], plan.x[j]))
        fw.r = plan.x[j]
    return np.array(meas), np.array(expect)


def test_tracking_margin_of_the_bundled_scenario(waving):
    stand = load_stand(ARM_STAND)
    result = load_result(waving)
    seq = prepare_sequence(result, stand)
    y0 = np.array([0.5, 2.53])  # the simulator's power-on position (stand file)
    plan = build_plan(seq, stand, y0)
    tol = stand.tracking_tolerance
    rng = np.random.default_rng(12)
    worst_lag, worst_same = 0.0, 0.0
    for run in range(12):
        meas, expect = _replay_on_firmware(plan, stand, y0, rng, jitter=1.0 if run else 0.0)
        worst_lag = max(worst_lag, float(np.max(np.abs(meas - expect) / tol)))
        worst_same = max(worst_same, float(np.max(np.abs(meas - plan.x) / tol)))
    # the check the player makes leaves the drives' lag out: a small residual ...
    assert worst_lag < 0.25
    # ... where comparing with the set-point of the same tick measured the lag itself
    # and left little margin (0.77 of the tolerance without jitter; runs on a busy
    # machine aborted about 1 in 4)
    assert worst_same > 0.75


def test_lag_model_closed_forms():
    # a step held from t_0: y_j = r + (y0 - r) exp(-(t_j - t_0)/tau), any send times
    tau, y0, r = 0.015, np.array([0.0, 1.0]), np.array([1.0, -1.0])
    t = np.cumsum([0.0, 0.011, 0.009, 0.013, 0.0105, 0.02])
    lag = LagModel(y0, tau, len(t))
    got = np.array([lag.sent(j, tj, r) for j, tj in enumerate(t)])
    want = r + (y0 - r) * np.exp(-(t - t[0]) / tau)[:, None]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
    # a ramp r(t) = v t sampled and held every h: in steady state the drive trails the
    # sample it is moving to by v h e^(-h/tau) / (1 - e^(-h/tau)) (the discrete response)
    h, v, n = 0.01, 2.0, 400
    lag = LagModel([0.0], tau, n)
    y = np.array([lag.sent(j, j * h, [v * j * h])[0] for j in range(n)])
    a = math.exp(-h / tau)
    assert v * (n - 2) * h - y[-1] == pytest.approx(v * h * a / (1 - a), rel=1e-9)
    # tau = 0: a drive that settles within the period is at the previous set-point
    lag = LagModel([0.0], 0.0, 3)
    assert [lag.sent(j, j * h, [float(j + 1)])[0] for j in range(3)] == [0.0, 1.0, 2.0]
    with pytest.raises(ValueError):
        lag.sent(5, 0.05, [0.0])


def _first_seconds(src, dst, seconds):
    """A copy of a result cut to its first ``seconds`` (result.json kept): a shorter run."""
    import shutil

    from vitraj.playback.result import save_result

    r = load_result(src)
    n = int(round(seconds / r.dt)) + 1
    dst.mkdir()
    save_result(dst / "result.npz", r.t[:n], r.q[:n], r.config_names, r.kinematic_names,
                X=r.X[:n], U=r.U[:n - 1], K=r.K[:n - 1], state_names=r.state_names,
                input_names=[f"rho_{k}" for k in r.input_names])
    shutil.copy(src / "result.json", dst / "result.json")
    return dst


def test_play_without_stand_uses_the_one_the_result_names(waving, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # result.json says "models/stand_marionette_arm.toml"
    res = _first_seconds(waving, tmp_path / "first3s", 3.0)
    out = tmp_path / "play"
    rc = play_main([str(res), "--simulate", "--out", str(out), "--no-rerun", "--no-plot",
                    "--max-misses", "50"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert (f"stand: {ARM_STAND.resolve()} (named by the result's result.json; stand 'marionette-arm' "
            "as result.json records (constraints.stand))") in text
    assert "model 'marionette_arm' matches the stand" in text
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "completed" and s["safe"] and Path_eq(s["stand"], ARM_STAND)
    # (the simulator is an ordinary process: on a loaded machine it applies set-points
    # late, which the residual sees; the deterministic margin is checked above)
    assert s["tracking_margin"] < 0.8
    z = np.load(out / "recording.npz")
    assert len(z["cmd_tick"]) == s["ticks_sent"] > 300  # 3 s of wave plus ramps at 100 Hz
    assert np.isfinite(z["fb_expected"]).all()


def Path_eq(a, b) -> bool:
    from pathlib import Path

    return Path(a).resolve() == Path(b).resolve()


def test_waving_on_the_simulated_dynamixel_bus(tmp_path, capsys):
    res = tmp_path / "dxl_result"
    assert vitraj_main(["optimize", "--stand", str(DXL_STAND), "--duration", "4", "--max-iter",
                        "200", "--out", str(res), "--no-figures", "--quiet"]) == 0
    out = tmp_path / "play"
    rc = play_main([str(res), "--simulate", "--out", str(out), "--no-rerun", "--no-plot",
                    "--max-misses", "50"])
    text = capsys.readouterr().out
    assert rc == 0, text
    assert re.search(r"simulated stand on /\S+/ttyDXL0", text)
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "completed" and s["transport"] == "dynamixel" and s["safe"]
    assert [sv["torque"] for sv in s["simulator_exit"]["servos"]] == [0, 0]
    assert s["tracking_margin"] < 0.8


def test_a_stand_for_another_model_refuses_the_result(waving, tmp_path, capsys):
    other = tmp_path / "stand_other.toml"
    other.write_text(ARM_STAND.read_text().replace('model = "marionette_arm"',
                                                   'model = "marionette3d"'))
    rc = play_main([str(waving), "--stand", str(other), "--simulate", "--out",
                    str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert "optimized for model 'marionette_arm'" in err
    assert f"stand {other} is built for model 'marionette3d'" in err
    assert not (tmp_path / "x").exists()  # refused before anything was created
