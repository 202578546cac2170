"""Result directories: written atomically, and nothing of the user's is ever lost."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from vitraj.log import results
from vitraj.log.results import MARKER, OutputError, check_output_dir, write_run


def _write(path, value=1.0):
    return write_run(path, {"x": np.full(3, value)}, {"value": value})


def test_result_carries_marker_listing_its_files(tmp_path):
    out = _write(tmp_path / "r")
    info = json.loads((out / MARKER).read_text())
    assert sorted(info["files"]) == ["result.json", "result.npz"]
    assert sorted(os.listdir(out)) == ["result.json", "result.npz", MARKER]


def test_previous_result_is_replaced(tmp_path):
    _write(tmp_path / "r", 1.0)
    _write(tmp_path / "r", 2.0)
    assert json.loads((tmp_path / "r" / "result.json").read_text())["value"] == 2.0
    assert np.load(tmp_path / "r" / "result.npz")["x"][0] == 2.0
    assert sorted(os.listdir(tmp_path)) == ["r"]  # no partial or old directories left


def test_user_directory_is_never_replaced(tmp_path):
    thesis = tmp_path / "thesis"
    thesis.mkdir()
    (thesis / "chapter1.tex").write_text("years of work")
    with pytest.raises(OutputError, match="chapter1.tex"):
        _write(thesis)
    assert (thesis / "chapter1.tex").read_text() == "years of work"
    assert sorted(os.listdir(tmp_path)) == ["thesis"]


def test_user_file_added_to_a_result_is_kept(tmp_path):
    out = _write(tmp_path / "r")
    (out / "notes.txt").write_text("mine")
    with pytest.raises(OutputError, match="notes.txt"):
        _write(out, 3.0)
    assert (out / "notes.txt").read_text() == "mine"
    assert json.loads((out / "result.json").read_text())["value"] == 1.0


def test_legacy_result_without_marker_is_replaced(tmp_path):
    old = tmp_path / "r"
    old.mkdir()
    (old / "result.json").write_text('{"command": "optimize", "model": "models/marionette_arm.toml"}')
    (old / "fig3_cost.png").write_bytes(b"png")
    _write(old, 5.0)
    assert json.loads((old / "result.json").read_text())["value"] == 5.0
    assert not (old / "fig3_cost.png").exists()


@pytest.mark.parametrize("text", ["{}", '{"experiment": 3}', "[1, 2]", "not json"])
def test_a_users_files_named_like_vitrajs_are_kept(tmp_path, text):
    """Without vitraj's marker, a directory is an old vitraj result only if its
    result.json says a vitraj command wrote it: a user's result.json and fig1_plot.png
    (names vitraj also writes) were replaced."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "result.json").write_text(text)
    (mine / "fig1_plot.png").write_bytes(b"my figure")
    with pytest.raises(OutputError, match="not a vitraj result"):
        _write(mine, 5.0)
    assert (mine / "result.json").read_text() == text and (mine / "fig1_plot.png").read_bytes() == b"my figure"
    assert sorted(os.listdir(mine)) == ["fig1_plot.png", "result.json"]


@pytest.mark.parametrize("where", ["", ".", "file", "parent_of_cwd"])
def test_bad_output_paths_are_refused(tmp_path, monkeypatch, where):
    (tmp_path / "work").mkdir()
    (tmp_path / "work" / "data.csv").write_text("1,2")
    monkeypatch.chdir(tmp_path / "work")
    path = {"": "", ".": ".", "file": "data.csv", "parent_of_cwd": str(tmp_path)}[where]
    with pytest.raises(OutputError):
        _write(path)
    assert (tmp_path / "work" / "data.csv").read_text() == "1,2"


def test_unwritable_parent_is_refused(tmp_path):
    if os.geteuid() == 0:
        with pytest.raises(OutputError, match="cannot create"):
            check_output_dir("/proc/vitraj-test/out")
    else:
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        with pytest.raises(OutputError, match="not writable"):
            check_output_dir(ro / "out")


def test_non_finite_meta_is_written_as_null(tmp_path):
    out = write_run(tmp_path / "r", {}, {"cost": float("nan"), "xs": [1.0, float("inf")]})
    text = (out / "result.json").read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert json.loads(text) == {"cost": None, "xs": [1.0, None]}


def test_failed_writer_leaves_old_result_and_no_partial(tmp_path):
    _write(tmp_path / "r", 1.0)

    def broken(path):
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        write_run(tmp_path / "r", {"x": np.zeros(3)}, {"value": 9.0}, extra_files={"fig.png": broken})
    assert json.loads((tmp_path / "r" / "result.json").read_text())["value"] == 1.0
    assert sorted(os.listdir(tmp_path)) == ["r"]


def test_exchange_is_atomic_swap(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    a.mkdir(), b.mkdir()
    (a / "1").touch(), (b / "2").touch()
    if not results._exchange(a, b):
        pytest.skip("renameat2(RENAME_EXCHANGE) not available here")
    assert os.listdir(a) == ["2"] and os.listdir(b) == ["1"]


def test_killed_run_leaves_old_result_and_next_run_cleans_up(tmp_path):
    """A run killed (SIGKILL) while writing leaves the old result intact; the next run
    removes the dead run's partial directory."""
    _write(tmp_path / "r", 1.0)
    script = textwrap.dedent(f"""
        import os, signal, numpy as np
        from vitraj.log.results import write_run
        def die(path):
            os.kill(os.getpid(), signal.SIGKILL)
        write_run({str(tmp_path / 'r')!r}, {{"x": np.zeros(3)}}, {{"value": 7.0}}, extra_files={{"f": die}})
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True)
    assert proc.returncode == -9
    assert json.loads((tmp_path / "r" / "result.json").read_text())["value"] == 1.0
    leftovers = [e for e in os.listdir(tmp_path) if e != "r"]
    assert len(leftovers) == 1 and leftovers[0].startswith(".r.partial-")
    _write(tmp_path / "r", 2.0)
    assert sorted(os.listdir(tmp_path)) == ["r"]


def test_a_damaged_result_is_named_when_loaded(tmp_path):
    """A truncated, emptied or corrupted result.npz and a result.json that is cut off, not
    UTF-8 or not an object give ResultReadError naming the file (they were BadZipFile,
    EOFError, JSONDecodeError without the file, or an AttributeError later)."""
    from vitraj.log.results import ResultReadError, load_result

    out = _write(tmp_path / "r")
    good = (out / "result.npz").read_bytes()
    mid = len(good) // 3  # inside the stored array: its CRC no longer matches
    for damage in (good[: len(good) // 2], b"", good[:mid] + bytes([good[mid] ^ 0xFF]) + good[mid + 1:]):
        (out / "result.npz").write_bytes(damage)
        with pytest.raises(ResultReadError, match="result.npz: cannot read the result's arrays"):
            load_result(out)
    (out / "result.npz").write_bytes(good)
    for text, message in (('{"value": 1', "result.json: cannot read it"), ("[1, 2]", "expected a JSON object")):
        (out / "result.json").write_text(text)
        with pytest.raises(ResultReadError, match=message):
            load_result(out)
    (out / "result.json").write_bytes(b'{"name": "caf\xe9"}')
    with pytest.raises(ResultReadError, match="result.json: cannot read it"):
        load_result(out)



@pytest.mark.parametrize("key,value", [("converged", "no"), ("final_cost", "cheap"), ("iterations", 2.5),
                                       ("dt", True), ("model", 5)])
def test_an_edited_result_field_is_named(tmp_path, key, value):
    """A result.json field Result reads, edited to another type, is named when loaded
    ("converged": "no" used to read as converged, "final_cost": "cheap" as the cost)."""
    from vitraj.log.results import ResultReadError, load_result

    out = write_run(tmp_path / "r", {"x": np.zeros(3)}, {"command": "optimize", key: value})
    with pytest.raises(ResultReadError, match=f"result.json: {key}: expected"):
        load_result(out)
