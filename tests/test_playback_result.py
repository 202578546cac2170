"""Defensive loading of result.npz."""

import numpy as np
import pytest

from vitraj.playback.result import ResultFileError, load_result
from vitraj.playback.synthetic import CONFIG, KINEMATIC, synthetic_q, write_synthetic_result


def arrays(**over):
    t, q = synthetic_q(1.0, 0.01)
    a = dict(t=t, dt=np.float64(0.01), q=q, config_names=np.array(CONFIG),
             kinematic_names=np.array(KINEMATIC))
    a.update(over)
    return a


def write(tmp_path, drop=(), **over):
    a = arrays(**over)
    for k in drop:
        a.pop(k)
    p = tmp_path / "result.npz"
    np.savez(p, **a)
    return p


def test_synthetic_result_roundtrip(tmp_path):
    p = write_synthetic_result(tmp_path / "r.npz", duration=1.0, dt=0.01, gains=0.2)
    r = load_result(p)
    assert r.q.shape == (101, 6)
    assert r.kinematic_names == KINEMATIC
    assert r.inputs().shape == (100, 4)
    np.testing.assert_array_equal(r.inputs(), r.q[1:, :4])  # rho_k = q^K_{k+1}
    assert r.has_gains and r.K.shape == (100, 4, 6)
    assert r.kinematic(["L2", "x1"])[5, 0] == r.q[5, 3]


@pytest.mark.parametrize("drop, over, key, reason", [
    (("q",), {}, "q", "missing required key"),
    (("kinematic_names",), {}, "kinematic_names", "missing required key"),
    ((), {"t": np.arange(50) * 0.01}, "t", "expected shape (101,)"),
    ((), {"dt": np.array([0.01, 0.02])}, "dt", "scalar"),
    ((), {"dt": np.float64(0.02)}, "t", "spacing differs"),
    ((), {"config_names": np.array(CONFIG[:5])}, "config_names", "expected 6 names"),
    ((), {"kinematic_names": np.array(["x1", "Lz"])}, "kinematic_names", "'Lz' is not in"),
    ((), {"q": np.ones((101,))}, "q", "expected shape (N+1, nq)"),
    ((), {"q": np.array([["a"] * 6] * 101)}, "q", "expected numbers"),
])
def test_bad_files_name_file_key_reason(tmp_path, drop, over, key, reason):
    p = write(tmp_path, drop, **over)
    with pytest.raises(ResultFileError) as e:
        load_result(p)
    msg = str(e.value)
    assert msg.startswith(f"{p}: {key}: "), msg
    assert reason in msg


def test_non_finite_value_reports_index(tmp_path):
    t, q = synthetic_q(1.0, 0.01)
    q[37, 2] = np.nan
    p = write(tmp_path, q=q)
    with pytest.raises(ResultFileError, match=r"q: 1 non-finite value\(s\), first at index \(37, 2\)"):
        load_result(p)


def test_partial_closed_loop_keys_are_refused(tmp_path):
    t, q = synthetic_q(1.0, 0.01)
    p = write(tmp_path, K=np.zeros((100, 4, 6)))
    with pytest.raises(ResultFileError, match=r": X: missing \(closed-loop keys must come together"):
        load_result(p)


def test_gains_with_wrong_shape(tmp_path):
    t, q = synthetic_q(1.0, 0.01)
    p = write(tmp_path, X=q, U=q[1:, :4], K=np.zeros((100, 4, 5)), state_names=np.array(CONFIG),
              input_names=np.array(KINEMATIC))
    with pytest.raises(ResultFileError, match=r": K: expected shape \(100, 4, 6\), got \(100, 4, 5\)"):
        load_result(p)


def test_unreadable_file(tmp_path):
    p = tmp_path / "result.npz"
    p.write_bytes(b"not a zip")
    with pytest.raises(ResultFileError, match=": not a readable .npz"):
        load_result(p)
    with pytest.raises(ResultFileError, match=": not found"):
        load_result(tmp_path / "missing.npz")


def test_inputs_must_be_the_next_kinematic_configuration(tmp_path):
    t, q = synthetic_q(1.0, 0.01)
    U = q[1:, :4].copy()
    U[10, 1] += 1e-3
    p = write(tmp_path, X=q, U=U, K=np.zeros((100, 4, 6)), state_names=np.array(CONFIG),
              input_names=np.array(KINEMATIC))
    with pytest.raises(ResultFileError, match=r": U: differs from q\^K_\(k\+1\) by up to 0.001 m"):
        load_result(p)


def test_a_result_directory_means_its_result_npz(tmp_path):
    t, q = synthetic_q(1.0, 0.01)
    p = write(tmp_path, q=q)
    assert p.parent == tmp_path and p.name == "result.npz"
    np.testing.assert_array_equal(load_result(tmp_path).t, load_result(p).t)
    with pytest.raises(ResultFileError, match=r"empty[/\\]result.npz: not found"):
        (tmp_path / "empty").mkdir()
        load_result(tmp_path / "empty")
