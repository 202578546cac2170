"""The compiled-code cache is private, verified and atomically replaced (vitraj.native).

Each test runs what loads libraries in a fresh Python process, so that a library
loaded (mapped) by the test process is never truncated under it, and the LQ runtime's
per-process handle starts empty.
"""

import json
import os
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from vitraj import native

pytestmark = pytest.mark.slow  # several seconds (processes racing on a cache)

ROOT = Path(__file__).resolve().parents[1]
NOBODY = 65534

LOAD_PENDULUM = """
from tests import builders
import numpy as np
k = builders.pendulum(mass=1.3, length=0.7, g=9.8).kernels("c")
lv = k.level(2)
M = k.lag2(np.array([0.3]), np.array([0.4]))["Ldqdq"][0, 0]
assert abs(M - 1.3 * 0.7 ** 2) < 1e-14, M
print("cached" if lv.cached else "built", lv.path)
"""

RUN_RICCATI = """
import numpy as np
from vitraj.control import fast, solve_lq
rng = np.random.default_rng(0)
N, nx, nu = 20, 4, 2
A = np.eye(nx) + 0.1 * rng.normal(size=(N, nx, nx)); B = rng.normal(size=(N, nx, nu))
Q = np.tile(np.eye(nx), (N, 1, 1)); R = np.tile(np.eye(nu), (N, 1, 1))
a, b, rN = rng.normal(size=(N, nx)), rng.normal(size=(N, nu)), rng.normal(size=nx)
out = fast.riccati(A, B, Q, R, np.eye(nx), a=a, b=b, r_N=rN)
ref = solve_lq(A, B, Q, R, a, b, np.eye(nx), rN)
assert np.allclose(out["dU"], ref.dU, rtol=1e-9, atol=1e-10)
assert fast._library() is not None
print("ok")
"""


def _run(code, cache, umask=None, check=True):
    env = dict(os.environ, VITRAJ_CACHE=str(cache), VITRAJ_BACKEND="c")
    pre = f"import os; os.umask(0o{umask:03o})\n" if umask is not None else ""
    r = subprocess.run([sys.executable, "-c", pre + textwrap.dedent(code)], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)
    if check and r.returncode != 0:
        raise AssertionError(f"subprocess failed ({r.returncode}):\n{r.stdout}\n{r.stderr}")
    return r


def _entries(cache):
    """The entries (links) of the kernel area, without their version directories."""
    return sorted(p for p in (cache / "kernels").iterdir() if not p.name.startswith(".") and "@" not in p.name)


needs_root = pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0,
                                reason="changing a file's owner needs root")
needs_cc = pytest.mark.skipif(native.find_compiler() is None, reason="needs a C compiler")


@needs_cc
def test_cache_is_created_private_under_a_permissive_umask(tmp_path):
    cache = tmp_path / "cache"
    _run(LOAD_PENDULUM, cache, umask=0o002)
    _run(RUN_RICCATI, cache, umask=0o002)
    seen_so = 0
    for dirpath, dirnames, filenames in os.walk(cache):
        for d in [dirpath] + [os.path.join(dirpath, n) for n in dirnames]:
            if not os.path.islink(d):
                assert stat.S_IMODE(os.stat(d).st_mode) == 0o700, d
        for f in filenames:
            p = os.path.join(dirpath, f)
            if os.path.islink(p):
                continue
            mode = stat.S_IMODE(os.lstat(p).st_mode)
            assert mode & 0o077 == 0, (p, oct(mode))
            seen_so += f.endswith(".so")
    assert seen_so == 2  # the pendulum's level 2 and the LQ runtime


@needs_cc
@pytest.mark.parametrize("where", ["root", "kernels"])
def test_group_writable_cache_directory_is_refused(tmp_path, where):
    cache = tmp_path / "cache"
    _run(LOAD_PENDULUM, cache)
    target = cache if where == "root" else cache / "kernels"
    os.chmod(target, 0o775)
    for code in (LOAD_PENDULUM, RUN_RICCATI):
        r = _run(code, cache, check=False)
        assert r.returncode != 0
        last = r.stderr.strip().splitlines()[-1]
        assert last.startswith("vitraj.native.UnsafeCacheError: refusing to use the vitraj cache directory")
        assert f"{target}:" in last and "writable by its group (mode 0775)" in last
        assert f"chmod -R go-w {target}" in last
    os.chmod(target, 0o700)  # the remedy the message gives works
    assert _run(LOAD_PENDULUM, cache).stdout.startswith("cached")


@needs_cc
def test_cli_reports_an_unsafe_cache_on_one_line(tmp_path):
    cache = tmp_path / "cache"
    cache.mkdir(mode=0o700)
    os.chmod(cache, 0o777)
    env = dict(os.environ, VITRAJ_CACHE=str(cache))
    r = subprocess.run([sys.executable, "-m", "vitraj.cli", "simulate", "models/pendulum.toml",
                        "--duration", "0.1", "--out", str(tmp_path / "out"), "-q"], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "writable by group and others (mode 0777)" in lines[0], r.stderr


@needs_cc
@needs_root
def test_library_owned_by_another_user_is_never_loaded(tmp_path):
    """A planted library whose manifest hash was fixed by the planter: refused because
    of its owner, and its constructor never runs."""
    cache = tmp_path / "cache"
    _run(RUN_RICCATI, cache)
    (entry,) = [p for p in _entries(cache) if p.name.startswith("lq-")]
    version = entry.resolve()
    marker = tmp_path / "planted-code-ran"
    evil = tmp_path / "evil.c"
    evil.write_text(f'#include <stdio.h>\n__attribute__((constructor)) static void run(void)'
                    f'{{ FILE *f = fopen("{marker}", "w"); if (f) fclose(f); }}\n'
                    "long vt_riccati(void) { return -1; }\nvoid vt_adjoint(void) {}\n")
    so = version / "lq.so"
    subprocess.run([native.find_compiler(), "-shared", "-fPIC", "-o", str(so), str(evil)], check=True)
    man = version / "manifest.json"
    info = json.loads(man.read_text())
    info["files"]["lq.so"] = native._sha(so)
    man.write_text(json.dumps(info))
    os.chown(so, NOBODY, NOBODY)
    r = _run(RUN_RICCATI, cache, check=False)
    assert r.returncode != 0 and not marker.exists()
    last = r.stderr.strip().splitlines()[-1]
    assert f"refusing to use the vitraj cache file {so}: it is owned by uid {NOBODY}, not by you (uid 0)" in last
    # an entry directory of another user is refused as well
    os.chown(so, 0, 0)
    os.chown(version, NOBODY, NOBODY)
    r = _run(RUN_RICCATI, cache, check=False)
    assert r.returncode != 0 and not marker.exists()
    assert f"cache directory {version}: it is owned by uid {NOBODY}" in r.stderr


@needs_cc
@pytest.mark.parametrize("damage", ["truncate", "flip"])
def test_corrupt_lq_runtime_is_rebuilt_not_loaded(tmp_path, damage):
    cache = tmp_path / "cache"
    _run(RUN_RICCATI, cache)
    (entry,) = [p for p in _entries(cache) if p.name.startswith("lq-")]
    so = entry.resolve() / "lq.so"
    data = so.read_bytes()
    so.write_bytes(data[:len(data) // 3] if damage == "truncate" else data[:2000] + bytes([data[2000] ^ 0xFF]) + data[2001:])
    r = _run(RUN_RICCATI, cache, check=False)
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr  # no SIGBUS: rebuilt
    assert entry.resolve() != so.parent  # a new version was published
    assert (entry.resolve() / "lq.so").read_bytes() != so.read_bytes()


@needs_cc
def test_entry_of_the_older_plain_directory_layout_is_replaced(tmp_path):
    cache = tmp_path / "cache"
    _run(LOAD_PENDULUM, cache)
    (entry,) = _entries(cache)
    version = entry.resolve()
    os.unlink(entry)
    os.rename(version, entry)  # as older vitraj wrote it: the entry is the directory
    assert _run(LOAD_PENDULUM, cache).stdout.startswith("cached")
    info = json.loads((entry / "manifest.json").read_text())
    info["generator"] = "0"
    (entry / "manifest.json").write_text(json.dumps(info))
    assert _run(LOAD_PENDULUM, cache).stdout.startswith("built")
    assert entry.is_symlink() and entry.resolve().is_dir()


@needs_cc
def test_concurrent_regeneration_never_fails_a_reader(tmp_path):
    """One process republishes the entry over and over while two others load it in a
    loop: every load finds a complete, valid entry (never a gap, never a rebuild)."""
    cache = tmp_path / "cache"
    _run(LOAD_PENDULUM, cache)
    stop = tmp_path / "stop"
    writer = f"""
        import time
        from pathlib import Path
        from tests import builders
        from vitraj.symbolic.kernels import _Level
        model = builders.pendulum(mass=1.3, length=0.7, g=9.8)
        for i in range(6):
            lv = _Level(model, 2, "c", rebuild=True)
            assert not lv.cached
        Path({str(stop)!r}).touch()
        print("republished 6")
    """
    reader = f"""
        import numpy as np
        from pathlib import Path
        from tests import builders
        from vitraj.symbolic.kernels import get_kernels
        model = builders.pendulum(mass=1.3, length=0.7, g=9.8)
        n, paths = 0, set()
        while not Path({str(stop)!r}).exists():
            lv = get_kernels(model, "c").level(2)
            assert lv.cached, "a reader had to rebuild: the entry was missing or invalid"
            M = lv.lib and get_kernels(model, "c").lag2(np.array([0.3]), np.array([0.4]))["Ldqdq"][0, 0]
            assert abs(M - 1.3 * 0.7 ** 2) < 1e-14, M
            paths.add(lv.path)
            n += 1
        print(n, len(paths))
    """
    env = dict(os.environ, VITRAJ_CACHE=str(cache))
    procs = [subprocess.Popen([sys.executable, "-c", textwrap.dedent(code)], cwd=ROOT, env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for code in (reader, reader, writer)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_out, err) in zip(procs, outs):
        assert p.returncode == 0, err
    loads = [tuple(map(int, out.split())) for out, _ in outs[:2]]
    assert all(n > 20 for n, _ in loads), loads
    assert max(v for _, v in loads) >= 2, loads  # readers did see the entry change under them
    assert outs[2][0].strip() == "republished 6"


def test_private_dir_refuses_a_directory_of_another_user(tmp_path, monkeypatch):
    if os.geteuid() != 0:
        pytest.skip("changing a file's owner needs root")
    cache = tmp_path / "cache"
    monkeypatch.setenv("VITRAJ_CACHE", str(cache))
    native.private_dir("kernels")
    os.chown(cache / "kernels", NOBODY, NOBODY)
    with pytest.raises(native.UnsafeCacheError, match=f"owned by uid {NOBODY}, not by you"):
        native.private_dir("kernels")


def test_superseded_versions_are_pruned_after_their_grace_period(tmp_path, monkeypatch):
    monkeypatch.setenv("VITRAJ_CACHE", str(tmp_path / "cache"))

    def build(dest):
        (dest / "data.txt").write_text("x")
        return {}

    def load(path, info):
        return native.read_verified(path / "data.txt", info["files"]["data.txt"])

    _, first, _, cached = native.cached("area", "e", build, load)
    assert not cached
    _, second, _, _ = native.cached("area", "e", build, load, rebuild=True)
    assert first.exists()  # within its grace period: a reader may still be using it
    old = time.time() - native.GRACE_S - 10
    os.utime(first, (old, old))
    _, third, _, _ = native.cached("area", "e", build, load, rebuild=True)
    assert not first.exists() and second.exists() and third.exists()
    assert native.cached("area", "e", build, load)[1] == third


@needs_cc
def test_a_runtime_built_with_other_flags_is_another_entry(tmp_path, monkeypatch):
    """The cache key of a hand-written runtime covers its compiler flags: the same source
    built with another -D flag is a new library, not the first one loaded again."""
    monkeypatch.setenv("VITRAJ_CACHE", str(tmp_path / "cache"))
    src = tmp_path / "answer.c"
    src.write_text('#define _GNU_SOURCE\n#include "native_runtime.h"\nint answer(void) { return ANSWER; }\n')
    one = native.runtime_library(src, "answer", "answer.so", cflags=("-DANSWER=1",))
    two = native.runtime_library(src, "answer", "answer.so", cflags=("-DANSWER=2",))
    assert one.answer() == 1 and two.answer() == 2
    assert native.runtime_library(src, "answer", "answer.so", cflags=("-DANSWER=1",)).answer() == 1
