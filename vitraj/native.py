"""Compiled code on disk: the C compiler, the private cache, and safe loading.

Every shared library vitraj runs (a model's kernel levels, the Riccati runtime) is
built and loaded through this module, so one set of rules covers all of them.

The cache
---------
``$VITRAJ_CACHE`` (default ``~/.cache/vitraj``) holds *areas* (``kernels/``), each a
set of *entries*. An entry ``NAME`` is a symbolic link ``AREA/NAME -> NAME@TOKEN``
to an immutable version directory holding the built files and ``manifest.json`` (the
SHA-256 of every file, plus what the builder records).

* **Private.** Directories are created ``0700`` and files ``0600`` (``0700`` for
  libraries) whatever the umask. Before anything is read or loaded, the cache root,
  the area, the entry's link and version directory and the file itself must be owned
  by the current user and not be group- or world-writable; otherwise
  :class:`UnsafeCacheError` says which path, why, and what to do. Only the owner (or
  root) can then have written what is loaded. Directories above the cache root are
  not checked (they are the user's choice).
* **Verified.** A library is opened once (``O_NOFOLLOW``), its owner and mode are
  checked on the open descriptor, its bytes are hashed and compared with the
  manifest, and the same open file is handed to the dynamic loader (Linux:
  ``/proc/self/fd/N``), so the bytes loaded are the bytes checked. A file that does
  not match its hash (truncated, corrupt) makes the entry invalid and it is rebuilt;
  it is never loaded (a truncated library would crash the process with SIGBUS).
* **Atomic.** A new version is built in a temporary directory, renamed to
  ``NAME@TOKEN``, and published by renaming a new link over ``AREA/NAME``: a
  concurrent reader always resolves the link to a complete, valid version. Superseded
  versions stay for ``GRACE_S`` seconds (a reader may still be loading one) and are
  pruned at a later publication.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

import numpy as np

GRACE_S = 600.0  # superseded versions are kept this long after being replaced
STALE_TMP_S = 86400.0  # unfinished builds (a killed process) are removed after a day


class UnsafeCacheError(RuntimeError):
    """A cache directory or file that another user could have written (so vitraj
    refuses to load code from it). The message names the path, the reason and the
    remedy, on one line."""


class InvalidEntry(Exception):
    """A cache entry that is missing, stale or corrupt: it is rebuilt."""


# ------------------------------------------------------------------ compiler
def find_compiler():
    """Path of a working C compiler (``$CC``, ``cc``, ``gcc``, ``clang``) or None."""
    for name in [os.environ.get("CC"), "cc", "gcc", "clang"]:
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def compile_library(dest: Path, sources, output: str, *, workers: int = 1, cflags=(), ldflags=(),
                    file_cflags=None, say=None) -> Path:
    """Compile C ``sources`` (names in ``dest``) to objects in parallel and link the
    shared library ``dest/output``. ``cflags`` apply to every file, then
    ``file_cflags[name]`` to that file. ``say`` gets a line as each file is done, with
    an estimate of the time left. Raises RuntimeError with the compiler's message."""
    cc = find_compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (cc, gcc or clang; or set $CC)")
    t0 = time.perf_counter()

    def run(cmd, cwd=None):
        r = subprocess.run(cmd, capture_output=True, text=True, cwd=cwd)
        if r.returncode != 0:
            raise RuntimeError(f"C compilation failed ({' '.join(cmd)}):\n{r.stderr[-4000:]}")

    sources = list(sources)
    objs = [str(dest / (Path(s).stem + ".o")) for s in sources]
    extra = file_cflags or {}
    cmds = [[cc, "-O2", "-fPIC", "-std=c99", *cflags, *extra.get(s, ()), "-c", "-o", o, s]
            for s, o in zip(sources, objs)]
    # the longest first (the parts of a large model): the last to finish is then short
    order = sorted(range(len(cmds)), key=lambda i: -(dest / sources[i]).stat().st_size)
    cmds = [cmds[i] for i in order]
    sizes = [(dest / sources[i]).stat().st_size for i in order]
    with ThreadPoolExecutor(max_workers=max(1, workers)) as ex:
        futures = {ex.submit(run, c, dest): n for c, n in zip(cmds, sizes)}
        done_bytes = 0
        for done, f in enumerate(as_completed(futures), 1):
            f.result()
            done_bytes += futures[f]
            if say and len(cmds) > 1:
                elapsed = time.perf_counter() - t0
                # compile time goes with the source size (the estimate weighs files by it)
                left = elapsed / done_bytes * (sum(sizes) - done_bytes) if done < len(cmds) else 0.0
                say(f"  compiled {done}/{len(cmds)} files in {elapsed:.1f} s (~{left:.0f} s left)")
    run([cc, "-shared", "-o", str(dest / output), *objs, *ldflags, "-lm"])
    for o in objs:
        os.unlink(o)
    return dest / output


#: the C header shared by the hand-written runtimes (BLAS, threads)
RUNTIME_HEADER = Path(__file__).with_name("native_runtime.h")
#: compiler and linker flags of a runtime that includes it (sources and header side by side)
RUNTIME_FLAGS = {"cflags": ("-O2", "-I."), "ldflags": ("-lpthread", "-ldl")}


def runtime_library(source: Path, prefix: str, output: str, cflags=()):
    """A hand-written C runtime that includes :data:`RUNTIME_HEADER`: compiled once into
    the private kernel cache as the entry ``<prefix>-<hash>`` (hash of the source, the
    header and the compiler flags), then loaded through :func:`cached` (owner, mode and hash checked on every
    load). ``cflags``: extra flags for the source. Returns the ``ctypes.CDLL``, or None
    without a C compiler."""
    if find_compiler() is None:
        return None
    sources = {source.name: source.read_bytes(), RUNTIME_HEADER.name: RUNTIME_HEADER.read_bytes()}
    h = hashlib.sha256()
    for name, data in sorted(sources.items()):
        h.update(name.encode() + b"\0" + data)
    # the flags too: a build with other flags is another library
    h.update(repr((tuple(cflags), RUNTIME_FLAGS["cflags"], RUNTIME_FLAGS["ldflags"])).encode())
    digest = h.hexdigest()

    def build(dest):
        for name, data in sources.items():
            (dest / name).write_bytes(data)
        compile_library(dest, [source.name], output, file_cflags={source.name: tuple(cflags)}, **RUNTIME_FLAGS)
        return {"source_sha256": digest}

    def load(path, info):
        return load_library(path / output, info["files"].get(output, ""))

    return cached("kernels", f"{prefix}-{digest[:16]}", build, load,
                  accept=lambda info: info.get("source_sha256", "")[:16] == digest[:16])[0]


def threads() -> int:
    """Worker threads of the compiled runtimes: ``$VITRAJ_THREADS``, else the CPUs this
    process may run on."""
    env = os.environ.get("VITRAJ_THREADS")
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            raise ValueError(f"VITRAJ_THREADS must be a positive integer, got {env!r}") from None
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


#: work (in statements of generated code, summed over the steps of a call) below which a
#: runtime call stays on one thread: on a busy machine the slower of two threads can lose
#: a scheduler time slice (milliseconds), more than a small call takes
PARALLEL_MIN_WORK = 2_000_000


def workers_for(steps, statements_per_step) -> int:
    """Worker threads for a runtime call over ``steps`` steps of about
    ``statements_per_step`` generated statements each (see :data:`PARALLEL_MIN_WORK`)."""
    work = steps * statements_per_step
    if PARALLEL_MIN_WORK <= 0:
        return threads()
    if work < PARALLEL_MIN_WORK:
        return 1
    return min(threads(), max(1, int(2 * work // PARALLEL_MIN_WORK)))


def setup_runtime(lib):
    """Give a loaded runtime (one that includes ``native_runtime.h``) scipy's BLAS."""
    lib.vt_set_blas.restype = None
    lib.vt_set_blas.argtypes = [ctypes.c_void_p] * 3
    lib.vt_set_blas(*blas_pointers("dgemm", "dsyrk", "dtrsm"))


def empty_arrays(*shapes):
    """Uninitialized float arrays of the given shapes, as views of one allocation.

    The compiled runtimes fill several large arrays per call; allocated together, the C
    allocator hands the same memory back on the next call instead of returning it to
    the system between calls (which costs a page fault per 4 KiB touched)."""
    sizes = [int(np.prod(s)) for s in shapes]
    block = np.empty(sum(sizes))
    out, off = [], 0
    for shape, n in zip(shapes, sizes):
        out.append(block[off:off + n].reshape(shape))
        off += n
    return out


def blas_pointers(*names):
    """Addresses of BLAS routines (``"dgemm"``, ``"dsyrk"``, ...: Fortran calling
    convention, 32-bit integers) exported by scipy's ``cython_blas``, for compiled
    runtimes to call the optimized BLAS that scipy ships without linking to it."""
    from scipy.linalg import cython_blas

    get = ctypes.pythonapi.PyCapsule_GetPointer
    get.restype, get.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
    name_of = ctypes.pythonapi.PyCapsule_GetName
    name_of.restype, name_of.argtypes = ctypes.c_char_p, [ctypes.py_object]
    out = []
    for n in names:
        cap = cython_blas.__pyx_capi__[n]
        out.append(ctypes.c_void_p(get(cap, name_of(cap))))
    return out


# ------------------------------------------------------------------ privacy
def cache_root() -> Path:
    """``$VITRAJ_CACHE``, or ``~/.cache/vitraj`` (not created here)."""
    env = os.environ.get("VITRAJ_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "vitraj"


def _uid():
    return os.getuid() if hasattr(os, "getuid") else None


def _check_stat(path, st, kind):
    """Raise :class:`UnsafeCacheError` unless ``st`` (of ``path``) is ours and not
    writable by group or others."""
    uid = _uid()
    if uid is None:  # no POSIX ownership (Windows): nothing to check
        return
    if st.st_uid != uid:
        raise UnsafeCacheError(
            f"refusing to use the vitraj cache {kind} {path}: it is owned by uid {st.st_uid}, not by you "
            f"(uid {uid}), so another user could have put code there; remove it (vitraj rebuilds it) "
            f"or set VITRAJ_CACHE to a directory of your own")
    if st.st_mode & (stat.S_IWGRP | stat.S_IWOTH) and not stat.S_ISLNK(st.st_mode):  # a link's mode means nothing
        raise UnsafeCacheError(
            f"refusing to use the vitraj cache {kind} {path}: it is writable by "
            f"{'group and others' if st.st_mode & stat.S_IWGRP and st.st_mode & stat.S_IWOTH else 'its group' if st.st_mode & stat.S_IWGRP else 'others'} "
            f"(mode {stat.S_IMODE(st.st_mode):04o}), so another user could have put code there; "
            f"run `chmod -R go-w {path}` (or remove it) or set VITRAJ_CACHE to a private directory")


def check_private(path: Path, kind: str = "directory"):
    """Check that ``path`` (followed if a link) is owned by the current user and not
    group- or world-writable; raise :class:`UnsafeCacheError` otherwise."""
    _check_stat(path, os.stat(path), kind)


def private_dir(*parts) -> Path:
    """The cache directory ``cache_root()/parts...``, created ``0700`` where missing
    (whatever the umask), with the root and every level below it checked by
    :func:`check_private`."""
    root = cache_root()
    path = root
    for level in (None, *parts):
        if level is not None:
            path = path / level
        try:
            os.makedirs(path, mode=0o700)  # makedirs: parents of the root too
            os.chmod(path, 0o700)  # mkdir's mode is masked by the umask; 0700 needs no widening
        except FileExistsError:
            pass
        check_private(path, "directory")
    return path


def _open_checked(path: Path):
    """Open ``path`` for reading without following a link; check the open file.
    Returns the descriptor."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise InvalidEntry(f"{path}: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise InvalidEntry(f"{path}: not a regular file")
        _check_stat(path, st, "file")
    except BaseException:
        os.close(fd)
        raise
    return fd


def _read_fd(fd) -> bytes:
    chunks: list[bytes] = []
    while True:
        b = os.read(fd, 1 << 22)
        if not b:
            return b"".join(chunks)
        chunks.append(b)


def read_verified(path: Path, sha256: str | None = None) -> bytes:
    """The bytes of cache file ``path`` after the ownership checks, and, when
    ``sha256`` is given, only if they match it (else :class:`InvalidEntry`)."""
    fd = _open_checked(path)
    try:
        data = _read_fd(fd)
    finally:
        os.close(fd)
    if sha256 is not None and hashlib.sha256(data).hexdigest() != sha256:
        raise InvalidEntry(f"{path}: contents do not match the manifest")
    return data


_LOADED: dict = {}  # (st_dev, st_ino) -> (open descriptor, library): see load_library


def load_library(path: Path, sha256: str) -> ctypes.CDLL:
    """Load the shared library ``path`` of a cache entry with ctypes: only if it is
    ours, private, and its bytes match ``sha256`` (checked on the descriptor that is
    then loaded). Raises :class:`UnsafeCacheError` or :class:`InvalidEntry`."""
    fd = _open_checked(path)
    keep = False
    try:
        st = os.fstat(fd)
        data = _read_fd(fd)
        if hashlib.sha256(data).hexdigest() != sha256:
            raise InvalidEntry(f"{path}: contents do not match the manifest")
        key = (st.st_dev, st.st_ino)
        if key in _LOADED:  # this very file is loaded already (its descriptor is open)
            return _LOADED[key][1]
        proc = f"/proc/self/fd/{fd}"
        if sys.platform.startswith("linux") and os.path.exists(proc):
            # Load the very file that was checked. The loader knows a library by its
            # name, so the descriptor stays open: its number, and so the name, is
            # never reused for another library in this process.
            lib = ctypes.CDLL(proc)
            keep = True
        else:
            lib = ctypes.CDLL(str(path))  # without /proc: by its (checked, private) path
        _LOADED[key] = (fd if keep else None, lib)
        return lib
    except OSError as exc:
        raise InvalidEntry(f"{path}: cannot be loaded ({exc})") from None
    finally:
        if not keep:
            os.close(fd)


# ------------------------------------------------------------------ entries
def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _resolve(link: Path) -> Path:
    """The version directory an entry link points to (checked), or InvalidEntry."""
    try:
        st = os.lstat(link)
    except FileNotFoundError:
        raise InvalidEntry(f"{link}: no entry") from None
    if stat.S_ISLNK(st.st_mode):
        _check_stat(link, st, "link")
        target = os.readlink(link)
        if os.sep in target or target in (".", ".."):
            raise InvalidEntry(f"{link}: points outside the cache area")
        path = link.parent / target
    else:
        path = link  # a plain directory (older layout)
    try:
        check_private(path, "directory")
    except FileNotFoundError:
        raise InvalidEntry(f"{link}: dangling link") from None
    return path


def _manifest(path: Path) -> dict:
    try:
        info = json.loads(read_verified(path / "manifest.json"))
    except ValueError:
        raise InvalidEntry(f"{path}: unreadable manifest") from None
    if not isinstance(info, dict) or not isinstance(info.get("files"), dict):
        raise InvalidEntry(f"{path}: manifest without files")
    return info


def _publish(area: Path, name: str, tmp: Path) -> Path:
    """Rename the finished build ``tmp`` to a version directory and point the entry's
    link at it atomically. Returns the version directory."""
    token = tmp.name.rsplit(".tmp", 1)[-1]
    version = area / f"{name}@{token}"
    os.replace(tmp, version)
    link = area / name
    try:
        previous = os.readlink(link)
    except OSError:
        previous = None
    new_link = area / f".{name}.link{token}"
    os.symlink(version.name, new_link)
    try:
        os.replace(new_link, link)
    except (IsADirectoryError, OSError):
        if not link.is_dir() or link.is_symlink():
            os.unlink(new_link)
            raise
        # an entry of the older, plain-directory layout: set it aside once
        aside = area / f".{name}.old{token}"
        os.replace(link, aside)
        os.replace(new_link, link)
        shutil.rmtree(aside, ignore_errors=True)
    if previous and os.sep not in previous:
        try:  # start the superseded version's grace period now
            os.utime(area / previous)
        except OSError:
            pass
    _prune(area)
    return version


def _prune(area: Path):
    """Remove superseded versions after their grace period, and builds abandoned by
    killed processes."""
    now = time.time()
    try:
        names = os.listdir(area)
    except OSError:
        return
    current = set()
    for n in names:
        p = area / n
        if "@" not in n and not n.startswith(".") and p.is_symlink():
            try:
                current.add(os.readlink(p))
            except OSError:
                pass
    for n in names:
        p = area / n
        try:
            age = now - os.lstat(p).st_mtime
        except OSError:
            continue
        if ("@" in n and n not in current and age > GRACE_S) or (n.startswith(".") and ".tmp" in n
                                                                  and age > STALE_TMP_S):
            shutil.rmtree(p, ignore_errors=True)
        elif n.startswith(".") and ".link" in n and age > STALE_TMP_S:
            try:
                os.unlink(p)
            except OSError:
                pass


def _seal(tmp: Path, info: dict) -> dict:
    """Record the hash of every file in ``tmp``, make them private, write the manifest."""
    files = {}
    for p in sorted(tmp.iterdir()):
        if p.is_file() and p.name != "manifest.json":
            os.chmod(p, 0o700 if p.suffix == ".so" else 0o600)
            files[p.name] = _sha(p)
    info = dict(info, files=files)
    man = tmp / "manifest.json"
    fd = os.open(man, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        json.dump(info, f, indent=1)
    return info


def cached(area: str, name: str, build, load, accept=None, rebuild: bool = False):
    """Load the cache entry ``area/name``, building it when missing or invalid.

    Parameters
    ----------
    area, name : str
        The entry is ``cache_root()/area/name`` (a link to its current version).
    build : callable(dest: Path) -> dict
        Writes the entry's files into the empty private directory ``dest`` and returns
        what the manifest records besides the files' hashes (added here).
    load : callable(path: Path, info: dict) -> object
        Loads the entry from its version directory ``path`` with manifest ``info``,
        reading files with :func:`read_verified` / :func:`load_library`; raises
        :class:`InvalidEntry` when something does not match.
    accept : callable(info) -> bool, optional
        False for a stale manifest (other generator version, other model).
    rebuild : bool
        Build a new version even when the current one is valid.

    Returns
    -------
    (obj, path, info, was_cached)
        What ``load`` returned, the version directory, the manifest, and whether it
        came from the cache.

    Raises :class:`UnsafeCacheError` when a path is not private (see module docstring).
    """
    adir = private_dir(area)
    link = adir / name
    if not rebuild:
        try:
            path = _resolve(link)
            info = _manifest(path)
            if accept is not None and not accept(info):
                raise InvalidEntry(f"{path}: stale")
            return load(path, info), path, info, True
        except InvalidEntry:
            pass
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.tmp", dir=adir))  # 0700
    try:
        info = _seal(tmp, build(tmp))
        path = _publish(adir, name, tmp)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return load(path, info), path, info, False
