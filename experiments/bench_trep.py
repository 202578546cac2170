"""Benchmark: vitraj against trep (Murphey lab) on the same models, inputs and problems.

Prints a table and writes experiments/results/bench_trep.json:

* agreement of the midpoint VI: the shipped ``models/pendulum.toml``,
  ``models/double_pendulum.toml`` and ``models/marionette_arm.toml`` (plus
  ``cart_pole.toml``) are built in trep from the same TOML file (frames, bodies with
  their centre-of-mass offset and principal inertias, viscous damping, force inputs,
  distance constraints with kinematic length; gravity (0, -9.8, 0) passed explicitly,
  since trep's default is (0, 0, -9.8)) and simulated from the same ``(q0, p0)`` with
  the same force and kinematic inputs (dt = 0.01, ``--steps`` steps) by trep's
  ``MidpointVI`` and vitraj's. Reported: max |dq|, |dp|, |dlambda| over the whole
  trajectory, and the one-step discrepancy (trep's step from each of vitraj's states
  against vitraj's next state);
* agreement of the discrete linearization: ``A_k = df/dX``, ``B_k = df/dU`` from trep's
  ``discopt.DSystem`` (``fdx``/``fdu``) and vitraj's ``DiscreteSystem.linearize`` at
  every step of vitraj's trajectory (max absolute and relative differences; the values
  at three steps are kept in the JSON);
* speed: simulation steps/s (trep: ``MidpointVI.step`` in a Python loop, as trep is
  used; vitraj: ``MidpointVI.simulate``), linearization time per step (trep:
  ``DSystem.linearize_trajectory``; vitraj: ``DiscreteSystem.linearize``), and the
  discrete optimization of the problems of bench_opt.py (pendulum swing-up and
  cart-pendulum, trep's published examples, and the 8 s marionette arm; ``--opt-cases``)
  by ``trep.discopt.DOptimizer`` and by vitraj's ``DiscreteProblem.solve`` with the same
  cost (½ convention in both), the same initial trajectory, the same method schedule,
  the same projection weights (each case twice, ``--proj``: the cost's, vitraj's
  default, and identity, trep's default; set on trep's ``Qproj``/``Rproj``), the same
  Armijo parameters (alpha 1e-4, beta 0.7) and the same stop test
  ``|Dg.zeta| < --opt-tol`` (vitraj: ``atol``, ``rtol = 0``; trep:
  ``descent_tolerance``). Reported: iterations, final costs, max |dX| between the two
  optima, the first iteration where the runs part, and the speedup trep time / vitraj
  time (whole run and per iteration), best of ``--repeat`` runs of each, measured in
  this one run.

Both use the same Newton tolerance (``--tol``, default 1e-12; vitraj: infinity norm of
the step residual, trep: 2-norm of the DEL residual and ``|h|`` per constraint). trep
runs single-threaded (``--trep-threads``) with one BLAS thread.

Running
-------
vitraj runs in this interpreter; trep runs in a separate one (``--trep-python``,
default ``$TREP_PYTHON`` or ``/tmp/trepvenv/bin/python``) started as a subprocess on
this same file (``--worker``, which imports only numpy and trep); arrays go both ways
through ``.npz`` files. If that interpreter cannot import trep, the script says so and
exits with status 2.

    VITRAJ_CACHE=/tmp/trepcache python experiments/bench_trep.py

Installing trep (done with Python 3.11.7, gcc 12.2, numpy 2.4.6, scipy 1.17.1)
-------------------------------------------------------------------------------
PyPI has trep 1.0.2 (and 1.0.1, 1.0.0.post0, 0.93.1, 0.92.1) only as a Python 2 sdist,
so ``pip install trep`` fails at ``setup.py``: ``print "Note: Sphinx must be
installed ..."`` -> ``SyntaxError: Missing parentheses in call to 'print'``. This
script's ``--port-trep SRC`` ports the unpacked sdist to Python 3 in place (run it with
a Python that still has ``lib2to3``, 3.11 or 3.12)::

    python3 -m venv /tmp/trepvenv
    /tmp/trepvenv/bin/pip install numpy==2.4.6 scipy==1.17.1 setuptools wheel
    mkdir -p /tmp/trep_work/tmp && cd /tmp/trep_work
    # pip fails on setup.py but, with --no-clean, leaves the unpacked sdist behind
    TMPDIR=/tmp/trep_work/tmp /tmp/trepvenv/bin/pip download trep==1.0.2 --no-deps \
        --no-binary :all: --no-clean -d . ; cp -r tmp/pip-download-*/trep_* trep-1.0.2
    python3 /path/to/experiments/bench_trep.py --port-trep /tmp/trep_work/trep-1.0.2
    /tmp/trepvenv/bin/pip install --no-build-isolation /tmp/trep_work/trep-1.0.2

(it builds in about 15 s; ``-e`` works too). The edits, all in :func:`port_trep`:

* C extension (``trep/_trep``): ``PyObject_HEAD_INIT(NULL) 0, /*ob_size*/`` ->
  ``PyVarObject_HEAD_INIT(NULL, 0)`` in the 25 type objects; ``obj->ob_type->`` ->
  ``Py_TYPE(obj)->``; ``PyInt_FromLong`` -> ``PyLong_FromLong``;
  ``PyString_FromString`` -> ``PyUnicode_FromString``; ``PyExc_StandardError`` ->
  ``PyExc_Exception``; ``init_trep``/``Py_InitModule3`` -> ``PyInit__trep`` with a
  ``PyModuleDef`` (returning the module, NULL on errors); the C API is exported as a
  ``PyCapsule`` instead of a ``PyCObject`` (``c_api.h``). trep already uses numpy's
  1.7 API, which builds unchanged against numpy 2.4.
* Python: ``python -m lib2to3 -w -n trep setup.py``; ``inspect.getargspec`` ->
  ``getfullargspec`` and ``spec.keywords`` -> ``spec.varkw`` (``frame.py``,
  ``util.py``); ``np.int`` -> ``np.intc`` for the LU pivot index arrays that the C
  code reads as ``int*`` (``system.py``, ``midpointvi.py``); ``np.float``/``np.object``
  -> ``float``/``object`` (``forces/damping.py``, ``system.py``).
* ``setup.py``: ``StandardError`` -> ``Exception``, ``execfile`` -> ``exec``, version
  taken from ``trep/__version__.py`` (no git), Sphinx and the optional OpenGL
  ``_polyobject`` extension skipped, package ``trep.ros`` (needs rospy) dropped.

The visualisation (``trep.visual``, PyQt/OpenGL) was not ported; nothing here uses it.

Conventions checked (trep source): same discrete Lagrangian ``dt L((q1+q2)/2,
(q2-q1)/dt)``, forcing ``f- = dt F(qm, (q2-q1)/dt, u1)`` (so damping ``-c (q2 - q1)``),
``f+ = 0``, momentum ``p2 = D2 L_d`` over the dynamic configurations, constraint force
``-Dh(q1)^T lambda`` in the DEL with ``h(q2) = 0``, and string constraints in squared
form ``|p_a - p_b|^2 - L^2`` (so the multipliers are comparable too); state
``X = (q, p, v)``, input ``U = (u, rho)``. trep orders configurations dynamic first,
then kinematic; the worker permutes everything to vitraj's order by name.

Translating a model: trep's gravity defaults to (0, 0, -9.8), so the file's gravity is
always passed; trep puts a frame's mass and principal inertias at the frame origin, so
each body becomes a constant child frame at its centre of mass; trep's ``Distance``
with a named length creates that kinematic configuration itself, so vitraj's frame
that only declares the string length is left out; damping goes to
``trep.forces.Damping`` (``F = -c dq``, the same convention), inputs to
``ConfigForce``.

Differences seen (not conventions): trep's DEL stop test has no round-off floor, so
``--tol 1e-13`` already fails to converge on these models (``ConvergenceError``);
trep's Newton descent has no positive-definiteness safeguard (vitraj scales the
dynamics' curvature when the model is indefinite), so runs of the two optimizers
coincide step for step until the first indefinite Newton model and then differ.
"""

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
MODELS = HERE.parent / "models"
DEFAULT_TREP_PYTHON = os.environ.get("TREP_PYTHON", "/tmp/trepvenv/bin/python")


# =====================================================================================
# porting trep 1.0.2 to Python 3 (--port-trep): the edits of the docstring, exactly
# =====================================================================================

def _edit(path, pairs):
    s = path.read_text()
    for a, b in pairs:
        if a not in s:
            raise SystemExit(f"bench_trep --port-trep: {path}: expected text not found: {a[:70]!r}")
        s = s.replace(a, b)
    path.write_text(s)


def port_trep(src):
    """Apply the Python 3 / numpy 2 port to an unpacked trep 1.0.2 sdist at ``src``."""
    import re

    src = Path(src)
    if not (src / "trep" / "_trep" / "_trep.c").exists():
        raise SystemExit(f"bench_trep --port-trep: {src} is not an unpacked trep sdist")
    for p in sorted((src / "trep" / "_trep").rglob("*.[ch]")):
        s = o = p.read_text()
        s = re.sub(r"PyObject_HEAD_INIT\(NULL\)\s*\n\s*0,\s*/\*\s*ob_size\s*\*/", "PyVarObject_HEAD_INIT(NULL, 0)", s)
        s = re.sub(r"([A-Za-z_][\w]*(?:\([^()]*\))?)->ob_type->", r"Py_TYPE(\1)->", s)
        s = s.replace("PyInt_FromLong", "PyLong_FromLong").replace("PyString_FromString", "PyUnicode_FromString")
        s = s.replace("PyExc_StandardError", "PyExc_Exception")
        if s != o:
            p.write_text(s)
    _edit(src / "trep/_trep/_trep.c", [
        ("#ifndef PyMODINIT_FUNC\t/* declarations for DLL import/export */\n#define PyMODINIT_FUNC void\n#endif\n"
         "PyMODINIT_FUNC init_trep(void) \n{",
         "static struct PyModuleDef trep_moduledef = {\n    PyModuleDef_HEAD_INIT, \"_trep\",\n"
         "    \"Example module that creates an extension type.\", -1, CTrepMethods\n};\n\n"
         "PyMODINIT_FUNC PyInit__trep(void)\n{"),
        ("            return;\n    }    \n           \n    // Initialize module\n"
         "    m = Py_InitModule3(\"_trep\", CTrepMethods,\n"
         "                       \"Example module that creates an extension type.\");\n\n"
         "    if (m == NULL)\n      return;\n",
         "            return NULL;\n    }    \n           \n    // Initialize module\n"
         "    m = PyModule_Create(&trep_moduledef);\n\n    if (m == NULL)\n      return NULL;\n"),
        ("        PyModule_AddObject(m, \"_C_API\", api);\n\n}",
         "        PyModule_AddObject(m, \"_C_API\", api);\n    return m;\n}"),
    ])
    _edit(src / "trep/_trep/c_api.h", [
        ("#if 1   // 2.6 compatibility for Todd", "#if 0   // 2.6 compatibility for Todd (py3 port: use PyCapsule)"),
        ("    //return PyCapsule_New((void *)&trep_API_def, \"trep._C_API\", NULL);\n"
         "    return PyCObject_FromVoidPtr((void *)&trep_API_def, NULL);",
         "    return PyCapsule_New((void *)&trep_API_def, \"trep._C_API\", NULL);"),
    ])
    _edit(src / "setup.py", [
        ("class GitDescribeError(StandardError): pass", "class GitDescribeError(Exception): pass"),
        ("    execfile('trep/__version__.py', glob)", "    exec(open('trep/__version__.py').read(), glob)"),
        ('print "Note: Sphinx must be installed to build documentation"',
         'print("Note: Sphinx must be installed to build documentation")'),
        ("update_version_file()\n", "# py3 port: version taken from trep/__version__.py (no git)\n"),
        ("version = get_approx_version()[1:],", "version = get_version_from_file().lstrip('v'),"),
        ("from sphinx.setup_command import BuildDoc", "raise ImportError"),
        ("elif has_header(['GL', 'gl.h']):", "elif False:  # py3 port: skip optional OpenGL _polyobject"),
        ("                 'trep.ros'\n", ""),
    ])
    subprocess.run([sys.executable, "-W", "ignore", "-m", "lib2to3", "-w", "-n", "trep", "setup.py"], cwd=src,
                   check=True, capture_output=True)
    for f in ("trep/frame.py", "trep/util.py"):
        _edit(src / f, [("spec = inspect.getargspec(func)", "spec = inspect.getfullargspec(func)"),
                        ("if spec.keywords != None:", "if spec.varkw != None:")])
    _edit(src / "trep/system.py", [("np.zeros((self.nQd,), np.int, 'C')", "np.zeros((self.nQd,), np.intc, 'C')"),
                                   ("np.zeros((self.nc, ), np.int, 'C')", "np.zeros((self.nc, ), np.intc, 'C')"),
                                   ("dtype=np.object)", "dtype=object)")])
    _edit(src / "trep/midpointvi.py", [("np.int, 'C')", "np.intc, 'C')")])
    _edit(src / "trep/forces/damping.py", [("dtype=np.float,", "dtype=float,")])
    print(f"ported {src} to Python 3; now: <trep python> -m pip install --no-build-isolation {src}")


# =====================================================================================
# trep side: runs under the trep interpreter (numpy + trep only, no vitraj)
# =====================================================================================

def _trep_system(path, trep, tol):
    """Build a trep System from a vitraj TOML model file (the subset the shipped
    models use). Returns the system."""
    import tomllib

    spec = tomllib.loads(Path(path).read_text())
    unknown = set(spec) - {"model", "frame", "body", "damping", "input", "constraint"}
    if unknown:
        raise NotImplementedError(f"{path}: tables {sorted(unknown)} not translated to trep")
    frames = spec["frame"]
    cons = spec.get("constraint", [])
    length_cfgs = {c["length_config"] for c in cons if "length_config" in c}
    children, extras, referenced = {}, {}, set()
    for f in frames:
        children.setdefault(f["parent"], []).append(f)
    for b in spec.get("body", []):
        inertia = np.asarray(b.get("inertia", [0.0, 0.0, 0.0]), float)
        if inertia.ndim == 2:
            if np.abs(inertia - np.diag(np.diag(inertia))).max() > 0:
                raise NotImplementedError(f"body {b['name']}: trep takes principal inertias only")
            inertia = np.diag(inertia)
        # trep puts a frame's mass at its origin: a constant child frame at the COM
        extras.setdefault(b["frame"], []).append(trep.const_txyz(
            [float(x) for x in b.get("com", [0.0, 0.0, 0.0])], name=f"{b['name']}@com",
            mass=[float(b["mass"])] + [float(x) for x in inertia]))
    point_names = {}

    def point(p):
        if isinstance(p, str):
            frame, xyz = p, [0.0, 0.0, 0.0]
        else:
            frame, xyz = p["frame"], [float(x) for x in p.get("xyz", [0.0, 0.0, 0.0])]
        referenced.add(frame)
        if not any(xyz):
            return "World" if frame == "world" else frame
        key = (frame, tuple(xyz))
        if key not in point_names:
            point_names[key] = f"{frame}@{len(point_names)}"
            extras.setdefault(frame, []).append(trep.const_txyz(xyz, name=point_names[key]))
        return point_names[key]

    con_points = []
    for c in cons:
        if c.get("type") != "distance":
            raise NotImplementedError(f"constraint {c['name']}: type {c.get('type')!r} not translated")
        con_points.append((point(c["a"]), point(c["b"])))

    def frame_def(f):
        kind = f["type"]
        if kind == "const":
            R = np.asarray(f.get("R", np.eye(3)), float)
            if "rpy" in f and any(f["rpy"]) or np.abs(R - np.eye(3)).max() > 0:
                raise NotImplementedError(f"frame {f['name']}: rotated const frames not translated")
            return trep.const_txyz([float(x) for x in f.get("xyz", [0.0, 0.0, 0.0])], name=f["name"])
        param = f["config"] if "config" in f else float(f.get("value", 0.0))
        return getattr(trep, kind)(param, name=f["name"], kinematic=bool(f.get("kinematic", False)))

    def tree(parent):
        out = []
        for f in children.get(parent, []):
            if (f.get("config") in length_cfgs and f["name"] not in children and f["name"] not in extras
                    and f["name"] not in referenced):
                continue  # a frame that only declares a string length: trep's Distance makes that config
            out.append(frame_def(f))
            sub = tree(f["name"]) + extras.get(f["name"], [])
            if sub:
                out.append(sub)
        return out

    system = trep.System()
    system.import_frames(tree("world") + extras.get("world", []))
    trep.potentials.Gravity(system, tuple(float(g) for g in spec["model"]["gravity"]))
    coeffs = {}
    for d in spec.get("damping", []):
        coeffs[d["config"]] = coeffs.get(d["config"], 0.0) + float(d["coefficient"])
    if coeffs:
        trep.forces.Damping(system, 0.0, coeffs)
    for u in spec.get("input", []):
        trep.forces.ConfigForce(system, u["config"], u["name"])
    for c, (a, b) in zip(cons, con_points):
        length = c["length_config"] if "length_config" in c else float(c["length"])
        con = trep.constraints.Distance(system, a, b, length, name=c["name"])
        con.tolerance = tol
    return system


class _Layout:
    """Permutations between trep's state/input layout and vitraj's (by name)."""

    def __init__(self, system, names):
        t_cfg = [q.name for q in system.configs]
        t_dyn = [q.name for q in system.dyn_configs]
        t_kin = [q.name for q in system.kin_configs]
        t_in = [u.name for u in system.inputs]
        t_con = [c.name for c in system.constraints]
        tX = t_cfg + ["p:" + n for n in t_dyn] + ["v:" + n for n in t_kin]
        tU = t_in + ["rho:" + n for n in t_kin]
        vX = names["config"] + ["p:" + n for n in names["dynamic"]] + ["v:" + n for n in names["kinematic"]]
        vU = names["input"] + ["rho:" + n for n in names["kinematic"]]
        for a, b, what in ((tX, vX, "states"), (tU, vU, "inputs"), (t_con, names["constraint"], "constraints")):
            if sorted(a) != sorted(b):
                raise RuntimeError(f"trep and vitraj {what} differ: {a} vs {b}")
        self.px = np.array([tX.index(n) for n in vX], dtype=int)  # X_vitraj = X_trep[px]
        self.pu = np.array([tU.index(n) for n in vU], dtype=int)
        self.pc = np.array([t_con.index(n) for n in names["constraint"]], dtype=int)
        self.nQ, self.nd, self.nk, self.nu = len(t_cfg), len(t_dyn), len(t_kin), len(t_in)
        self.t_cfg = t_cfg

    def x_to_trep(self, Xv):
        Xv = np.asarray(Xv, float)
        Xt = np.empty_like(Xv)
        Xt[..., self.px] = Xv
        return Xt

    def u_to_trep(self, Uv):
        Uv = np.asarray(Uv, float)
        Ut = np.empty_like(Uv)
        Ut[..., self.pu] = Uv
        return Ut

    def w_to_trep(self, W, p):  # a quadratic weight: W_trep[p][:, p] = W_vitraj
        W = np.asarray(W, float)
        Wt = np.empty_like(W)
        Wt[np.ix_(p, p)] = W
        return Wt


def _best(fn, repeat):
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best


def _worker_simulate(trep, job, arr, out, key):
    system = _trep_system(job["model"], trep, job["tol"])
    lay = _Layout(system, job["names"])
    mvi = trep.MidpointVI(system, tolerance=job["tol"], num_threads=job["threads"])
    dt = job["dt"]
    X0 = lay.x_to_trep(arr[key + "X0"])
    U = lay.u_to_trep(arr[key + "U"])
    N, nQ, nd, nk, nu = len(U), lay.nQ, lay.nd, lay.nk, lay.nu
    q0, p0 = X0[:nQ].copy(), X0[nQ:nQ + nd].copy()
    u, rho = U[:, :nu].copy(), U[:, nu:].copy()

    def run():
        Q = np.empty((N + 1, nQ))
        P = np.empty((N + 1, nd))
        L = np.empty((N, len(system.constraints)))
        Q[0], P[0] = q0, p0
        mvi.initialize_from_state(0.0, q0, p0)
        for k in range(N):
            try:
                mvi.step((k + 1) * dt, u[k], rho[k])
            except trep.ConvergenceError as exc:
                raise RuntimeError(f"{job['model']}: trep MidpointVI step {k} failed at tolerance "
                                   f"{job['tol']:g}: {exc}") from None
            Q[k + 1], P[k + 1], L[k] = mvi.q2, mvi.p2, mvi.lambda1
        return Q, P, L

    (Q, P, L), wall = _best(run, job["repeat"])
    V = np.zeros((N + 1, nk))
    V[0] = X0[nQ + nd:]
    V[1:] = np.diff(Q[:, nd:], axis=0) / dt
    Xt = np.concatenate([Q, P, V], axis=1)
    out[key + "X"] = Xt[:, lay.px]
    out[key + "lam"] = L[:, lay.pc]
    out[key + "wall"] = wall

    # linearization and one-step predictions along vitraj's trajectory
    import trep.discopt as discopt
    dsys = discopt.DSystem(mvi, np.arange(N + 1) * dt)
    Xv = lay.x_to_trep(arr[key + "Xv"])
    Uv = lay.u_to_trep(arr[key + "Uv"])
    A = np.empty((N, len(X0), len(X0)))
    B = np.empty((N, len(X0), U.shape[1]))
    F = np.empty((N, len(X0)))
    for k in range(N):
        dsys.set(Xv[k], Uv[k], k, xk_hint=Xv[k + 1])
        F[k], A[k], B[k] = dsys.f(), dsys.fdx(), dsys.fdu()
    out[key + "F"] = F[:, lay.px]
    out[key + "A"] = A[:, lay.px][:, :, lay.px]
    out[key + "B"] = B[:, lay.px][:, :, lay.pu]
    _, lwall = _best(lambda: dsys.linearize_trajectory(Xv, Uv), max(1, job["repeat"] // 2))
    out[key + "lin_wall"] = lwall


def _worker_optimize(trep, job, arr, out, key):
    import trep.discopt as discopt

    system = _trep_system(job["model"], trep, job["tol"])
    lay = _Layout(system, job["names"])
    mvi = trep.MidpointVI(system, tolerance=job["tol"], num_threads=job["threads"])
    N, dt = job["N"], job["dt"]
    dsys = discopt.DSystem(mvi, np.arange(N + 1) * dt)
    X0, U0 = lay.x_to_trep(arr[key + "X0"]), lay.u_to_trep(arr[key + "U0"])
    Xd, Ud = lay.x_to_trep(arr[key + "Xd"]), lay.u_to_trep(arr[key + "Ud"])
    Q, R = lay.w_to_trep(arr[key + "Q"], lay.px), lay.w_to_trep(arr[key + "R"], lay.pu)
    Qp, Rp = lay.w_to_trep(arr[key + "Qproj"], lay.px), lay.w_to_trep(arr[key + "Rproj"], lay.pu)
    names = {"steepest": "steepest", "quasi-newton": "quasi", "newton": "newton"}
    schedule = [(names[m], c) for m, c in job["schedule"]]

    class Monitor(discopt.DOptimizerMonitor):
        def __init__(self):
            self.records = {}

        def step_info(self, method, cost, dcost, X, U, dX, dU, Kproj):
            self.current = (method, cost, dcost)

        def step_begin(self, iteration):
            self.iteration = iteration

        def step_termination(self, cost, dcost):
            self.records[self.iteration] = self.current

        def step_completed(self, method, cost, nX, nU):
            self.records[self.iteration] = self.current

    def select_method(i):
        for method, count in schedule:
            if count is None or i < count:
                return method
            i -= count
        return schedule[-1][0]

    def run():
        cost = discopt.DCost(Xd, Ud, Q, R)
        mon = Monitor()
        opt = discopt.DOptimizer(dsys, cost, monitor=mon)
        opt.Qproj = lambda k: Qp
        opt.Rproj = lambda k: Rp
        opt.armijo_alpha = job["armijo_alpha"]
        opt.armijo_beta = job["armijo_beta"]
        opt.descent_tolerance = job["opt_tol"]
        opt.select_method = select_method
        try:
            converged, X, U = opt.optimize(X0, U0, max_steps=job["max_iter"])
            message = "converged" if converged else "max_steps reached"
        except trep.ConvergenceError as exc:  # Armijo failure raises
            converged, X, U, message = False, None, None, f"ConvergenceError: {exc}"
        return converged, X, U, opt, mon, message

    (converged, X, U, opt, mon, message), wall = _best(run, job["repeat"])
    its = sorted(mon.records)
    out[key + "converged"] = bool(converged)
    out[key + "message"] = message
    out[key + "wall"] = wall
    out[key + "iterations"] = len(its)
    out[key + "methods"] = np.array([mon.records[i][0] for i in its])
    out[key + "cost_history"] = np.array([mon.records[i][1] for i in its])
    out[key + "dgz_history"] = np.array([mon.records[i][2] for i in its])
    if X is not None:
        out[key + "X"] = X[:, lay.px]
        out[key + "U"] = U[:, lay.pu]
        out[key + "cost"] = opt.calc_cost(X, U)


def worker(job_file, in_file, out_file):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    job = json.loads(Path(job_file).read_text())
    arr = dict(np.load(in_file))
    import numpy
    import scipy
    import trep

    out = {"trep_version": trep.__version__, "trep_file": trep.__file__, "numpy": numpy.__version__,
           "scipy": scipy.__version__, "python": platform.python_version()}
    for task in job["tasks"]:
        key = task["key"] + "/"
        {"simulate": _worker_simulate, "optimize": _worker_optimize}[task["kind"]](trep, task, arr, out, key)
    np.savez(out_file, **{k: np.asarray(v) for k, v in out.items()})


# =====================================================================================
# vitraj side
# =====================================================================================

def _names(m):
    return {"config": list(m.config_names), "dynamic": list(m.dynamic_names),
            "kinematic": list(m.kinematic_names), "input": list(m.input_names),
            "constraint": list(m.constraint_names)}


def _sim_cases(steps, dt):
    """(name, model file, model, q0, dq0, u (N, nu), rho (N, nk) or None)."""
    from vitraj.model.files import load_model
    from vitraj.pipeline import consistent_pose

    t = np.arange(1, steps + 1) * dt  # rho_k = q_{k+1}[K] at t_{k+1}; u_k on [t_k, t_{k+1}]
    tk = t - dt
    cases = []
    f = MODELS / "pendulum.toml"
    m = load_model(f)
    cases.append(("pendulum", f, m, [1.0], [0.5], 0.5 * np.sin(1.3 * tk)[:, None], None))
    f = MODELS / "double_pendulum.toml"
    m = load_model(f)
    cases.append(("double_pendulum", f, m, [0.4, -0.3], [0.0, 0.5],
                  np.column_stack([0.3 * np.sin(1.1 * tk), -0.2 * np.cos(0.7 * tk)]), None))
    f = MODELS / "cart_pole.toml"
    m = load_model(f)
    cases.append(("cart_pole", f, m, [0.0, 0.5], [0.2, 0.0], (0.5 * np.sin(0.9 * tk))[:, None], None))
    f = MODELS / "marionette_arm.toml"
    m = load_model(f)
    q0 = consistent_pose(m, [0.6, 0.4, 0.0, 0.0])
    rho = np.column_stack([q0[2] + 0.1 * np.sin(1.5 * t), q0[3] - 0.1 * np.sin(0.8 * t) ** 2])
    cases.append(("marionette_arm", f, m, q0, np.zeros(4), np.zeros((steps, 0)), rho))
    return cases


def _opt_cases(names):
    """The problems of bench_opt.py: (name, model file, DiscreteProblem args...)."""
    import bench_opt  # same directory

    out = []
    for name in names:
        prob, eta0, schedule = bench_opt.CASES[name]()
        model_file = {"pendulum_swingup": "pendulum.toml", "cart_pendulum": "cart_pole.toml",
                      "marionette_arm_feasible_8s": "marionette_arm.toml"}[name]
        out.append((name, MODELS / model_file, prob, eta0, schedule))
    return out


def _run_worker(trep_python, tasks, arrays, timeout):
    with tempfile.TemporaryDirectory(prefix="bench_trep_") as tmp:
        tmp = Path(tmp)
        (tmp / "job.json").write_text(json.dumps({"tasks": tasks}))
        np.savez(tmp / "in.npz", **arrays)
        env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
        proc = subprocess.run([trep_python, str(Path(__file__).resolve()), "--worker", str(tmp / "job.json"),
                               str(tmp / "in.npz"), str(tmp / "out.npz")], env=env, capture_output=True,
                              text=True, timeout=timeout)
        if proc.returncode != 0:
            sys.stderr.write(proc.stdout[-4000:] + proc.stderr[-8000:])
            sys.exit(f"bench_trep: the trep worker failed (exit {proc.returncode}); see its output above")
        with np.load(tmp / "out.npz") as f:
            return {k: f[k] for k in f.files}


def check_trep(trep_python):
    """None if ``trep_python`` imports trep, else the reason."""
    if not Path(trep_python).exists():
        return f"no interpreter at {trep_python}"
    proc = subprocess.run([trep_python, "-c", "import trep, trep.discopt; print(trep.__version__)"],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        return (proc.stderr.strip().splitlines() or ["import failed"])[-1]
    return None


def _relmax(d, ref):
    return float(np.abs(d).max() / max(np.abs(ref).max(), 1e-300))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--trep-python", default=DEFAULT_TREP_PYTHON,
                    help="interpreter that can import trep (default: $TREP_PYTHON or /tmp/trepvenv/bin/python)")
    ap.add_argument("--steps", type=int, default=2000, help="simulation steps (dt = --dt)")
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--tol", type=float, default=1e-12, help="Newton tolerance of both integrators")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--trep-threads", type=int, default=1)
    ap.add_argument("--opt-cases", nargs="*",
                    default=["pendulum_swingup", "cart_pendulum", "marionette_arm_feasible_8s"],
                    help="bench_opt.py cases to optimize with both (none: skip the optimization)")
    ap.add_argument("--opt-tol", type=float, default=1e-8, help="stop when |Dg.zeta| < this (both)")
    ap.add_argument("--max-iter", type=int, default=100)
    ap.add_argument("--proj", nargs="+", choices=("cost", "identity"), default=["cost", "identity"],
                    help="projection LQR weights of both optimizers, each variant run: the cost's "
                         "(vitraj's default) and/or identity (trep's default)")
    ap.add_argument("--timeout", type=float, default=3600.0)
    ap.add_argument("--port-trep", metavar="SRC", help="apply the Python 3 port to the unpacked trep 1.0.2 "
                    "sdist in SRC (see the docstring) and exit")
    ap.add_argument("--worker", nargs=3, metavar=("JOB", "IN", "OUT"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(*args.worker)
        return
    if args.port_trep:
        port_trep(args.port_trep)
        return

    reason = check_trep(args.trep_python)
    if reason is not None:
        print(f"bench_trep: trep is not importable with {args.trep_python}: {reason}\n"
              "Install it as described in this script's docstring, or pass --trep-python "
              "(or set TREP_PYTHON) to an interpreter that has it.", file=sys.stderr)
        sys.exit(2)

    import warnings

    sys.path.insert(0, str(HERE))
    from vitraj.dynamics.discrete import DiscreteSystem
    from vitraj.dynamics.vi import MidpointVI
    from vitraj.optimize.discrete import DiscreteProblem

    tasks, arrays, local = [], {}, {}
    for name, path, m, q0, dq0, u, rho in _sim_cases(args.steps, args.dt):
        vi = MidpointVI(m, args.dt, tol=args.tol)
        sysd = DiscreteSystem(vi)
        sim = lambda: vi.simulate(q0, args.steps, rho=rho, u=u, dq0=dq0)  # noqa: E731
        traj, wall = _best(sim, args.repeat)
        eta = sysd.from_trajectory(traj)
        sysd.linearize(eta)  # warm
        (A, B), lwall = _best(lambda: sysd.linearize(eta), args.repeat)
        key = f"sim_{name}"
        arrays[key + "/X0"] = eta.X[0]
        arrays[key + "/U"] = eta.U
        arrays[key + "/Xv"] = eta.X
        arrays[key + "/Uv"] = eta.U
        tasks.append({"kind": "simulate", "key": key, "model": str(path), "dt": args.dt,
                      "tol": args.tol, "threads": args.trep_threads, "repeat": args.repeat, "names": _names(m)})
        local[key] = dict(name=name, model=m, eta=eta, A=A, B=B, wall=wall, lin_wall=lwall)

    for (name, path, prob0, eta0, schedule), proj in [(c, pr) for c in _opt_cases(args.opt_cases)
                                                      for pr in args.proj]:
        nx, nU = prob0.system.nx, prob0.system.nU
        if proj == "identity":
            prob = DiscreteProblem(prob0.system, prob0.cost_fn, Q_proj=np.eye(nx), R_proj=np.eye(nU),
                                   P_proj=np.eye(nx))
        else:
            prob = DiscreteProblem(prob0.system, prob0.cost_fn)
        c = prob.cost_fn
        m = prob.system.model
        key = f"opt_{name}_{proj}"
        N = c.N
        arrays.update({key + "/X0": eta0.X, key + "/U0": eta0.U, key + "/Xd": c.Xd, key + "/Ud": c.Ud,
                       key + "/Q": c.Q[0], key + "/R": c.R[0], key + "/Qproj": prob.Q_proj[0],
                       key + "/Rproj": prob.R_proj[0]})
        if not (np.allclose(c.Q, c.Q[0]) and np.allclose(c.R, c.R[0]) and c.S is None
                and np.allclose(c.P1, c.Q[-1]) and np.allclose(prob.P_proj, prob.Q_proj[-1])
                and np.allclose(prob.Q_proj, prob.Q_proj[0]) and np.allclose(prob.R_proj, prob.R_proj[0])
                and prob.S_proj is None):
            raise SystemExit(f"bench_trep: case {name}: only constant Q, R (P1 = Q, no S) map onto trep's "
                             "DCost and DOptimizer.Qproj/Rproj")
        tasks.append({"kind": "optimize", "key": key, "model": str(path), "dt": prob.system.dt, "N": N,
                      "tol": args.tol, "threads": args.trep_threads, "repeat": args.repeat,
                      "names": _names(m), "schedule": schedule, "opt_tol": args.opt_tol,
                      "max_iter": args.max_iter, "armijo_alpha": 1e-4, "armijo_beta": 0.7})
        # vitraj, with its integrator at the same Newton tolerance as trep's
        prob.system.vi.tol = args.tol

        def solve():
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                return prob.solve(eta0, schedule=schedule, max_iter=args.max_iter, atol=args.opt_tol, rtol=0.0,
                                  armijo_alpha=1e-4, armijo_beta=0.7)

        solve()  # warm (first use of the second-derivative kernels)
        res, wall = _best(solve, args.repeat)
        local[key] = dict(name=name, proj=proj, res=res, wall=wall)

    t0 = time.perf_counter()
    tr = _run_worker(args.trep_python, tasks, arrays, args.timeout)
    worker_wall = time.perf_counter() - t0

    sim_rows, opt_rows = [], []
    for key, loc in local.items():
        if key.startswith("sim_"):
            eta, m = loc["eta"], loc["model"]
            nq, nd = m.nq, m.nd
            Xt, lamt = tr[key + "/X"], tr[key + "/lam"]
            F, At, Bt = tr[key + "/F"], tr[key + "/A"], tr[key + "/B"]
            dX = Xt - eta.X
            samples = sorted({0, len(eta.U) // 2, len(eta.U) - 1})
            sim_rows.append({
                "model": loc["name"], "steps": len(eta.U), "dt": args.dt, "nq": nq, "nd": nd, "nk": m.nk,
                "nc": m.nc,
                "max_dq": float(np.abs(dX[:, :nq]).max()), "max_dp": float(np.abs(dX[:, nq:nq + nd]).max()),
                "max_dlam": float(np.abs(lamt - eta.lam).max()) if m.nc else 0.0,
                "max_q": float(np.abs(eta.X[:, :nq]).max()), "max_p": float(np.abs(eta.X[:, nq:nq + nd]).max()),
                "one_step_max_dX": float(np.abs(F - eta.X[1:]).max()),
                "max_dA": float(np.abs(At - loc["A"]).max()), "max_dB": float(np.abs(Bt - loc["B"]).max()),
                "rel_dA": _relmax(At - loc["A"], loc["A"]), "rel_dB": _relmax(Bt - loc["B"], loc["B"]),
                "max_A": float(np.abs(loc["A"]).max()), "max_B": float(np.abs(loc["B"]).max()),
                "samples": {str(k): {"A_vitraj": loc["A"][k].tolist(), "A_trep": At[k].tolist(),
                                     "B_vitraj": loc["B"][k].tolist(), "B_trep": Bt[k].tolist()}
                            for k in samples},
                "vitraj_sim_s": loc["wall"], "trep_sim_s": float(tr[key + "/wall"]),
                "vitraj_steps_per_s": len(eta.U) / loc["wall"],
                "trep_steps_per_s": len(eta.U) / float(tr[key + "/wall"]),
                "sim_speedup": float(tr[key + "/wall"]) / loc["wall"],
                "vitraj_lin_us_per_step": 1e6 * loc["lin_wall"] / len(eta.U),
                "trep_lin_us_per_step": 1e6 * float(tr[key + "/lin_wall"]) / len(eta.U),
                "lin_speedup": float(tr[key + "/lin_wall"]) / loc["lin_wall"],
            })
        else:
            res = loc["res"]
            row = {"case": loc["name"], "proj": loc["proj"], "vitraj_converged": bool(res.converged),
                   "vitraj_message": res.message, "vitraj_iterations": res.iterations,
                   "vitraj_methods": [h.method for h in res.history], "vitraj_cost": res.cost,
                   "vitraj_fallbacks": [h.fallbacks for h in res.history],
                   "vitraj_dgz_history": [h.dgz for h in res.history], "vitraj_s": loc["wall"],
                   "trep_converged": bool(tr[key + "/converged"]), "trep_message": str(tr[key + "/message"]),
                   "trep_iterations": int(tr[key + "/iterations"]),
                   "trep_methods": [str(s) for s in tr[key + "/methods"]],
                   "trep_dgz_history": tr[key + "/dgz_history"].tolist(), "trep_s": float(tr[key + "/wall"])}
            if key + "/X" in tr:
                row["trep_cost"] = float(tr[key + "/cost"])
                row["max_dX_final"] = float(np.abs(tr[key + "/X"] - res.trajectory.X).max())
                row["max_dU_final"] = float(np.abs(tr[key + "/U"] - res.trajectory.U).max())
            # the first iteration whose Dg.zeta differs (relative 1e-6): where the two runs part
            row["first_differing_iteration"] = next(
                (i for i, (a, b) in enumerate(zip(row["vitraj_dgz_history"], row["trep_dgz_history"]))
                 if abs(a - b) > 1e-6 * abs(a) + 1e-12), None)
            row["opt_speedup"] = row["trep_s"] / row["vitraj_s"]
            row["vitraj_ms_per_iter"] = 1e3 * row["vitraj_s"] / max(1, row["vitraj_iterations"])
            row["trep_ms_per_iter"] = 1e3 * row["trep_s"] / max(1, row["trep_iterations"])
            row["per_iter_speedup"] = row["trep_ms_per_iter"] / row["vitraj_ms_per_iter"]
            opt_rows.append(row)

    print(f"trep {tr['trep_version']} ({tr['trep_file']}), numpy {tr['numpy']}, Python {tr['python']}; "
          f"dt = {args.dt}, {args.steps} steps, Newton tol {args.tol:g}, best of {args.repeat}")
    print()
    print(f"{'model':16s} {'max|dq|':>9s} {'max|dp|':>9s} {'max|dlam|':>9s} {'1-step dX':>9s} {'max|dA|':>9s} "
          f"{'max|dB|':>9s} {'rel dA':>8s} {'rel dB':>8s}")
    for r in sim_rows:
        print(f"{r['model']:16s} {r['max_dq']:9.2e} {r['max_dp']:9.2e} {r['max_dlam']:9.2e} "
              f"{r['one_step_max_dX']:9.2e} {r['max_dA']:9.2e} {r['max_dB']:9.2e} {r['rel_dA']:8.1e} "
              f"{r['rel_dB']:8.1e}")
    print()
    print(f"{'model':16s} {'vitraj st/s':>12s} {'trep st/s':>10s} {'speedup':>8s} {'vitraj us/lin':>13s} "
          f"{'trep us/lin':>11s} {'speedup':>8s}")
    for r in sim_rows:
        print(f"{r['model']:16s} {r['vitraj_steps_per_s']:12.0f} {r['trep_steps_per_s']:10.0f} "
              f"{r['sim_speedup']:7.1f}x {r['vitraj_lin_us_per_step']:13.2f} {r['trep_lin_us_per_step']:11.1f} "
              f"{r['lin_speedup']:7.1f}x")
    if opt_rows:
        print()
        print(f"{'optimization':27s} {'proj':8s} {'it v/t':>7s} {'vitraj cost':>14s} {'trep cost':>14s} "
              f"{'max|dX|':>9s} {'vitraj ms':>9s} {'trep ms':>9s} {'speedup':>8s} {'per iter':>8s}")
        for r in opt_rows:
            tc = r.get("trep_cost", float("nan"))
            dx = r.get("max_dX_final", float("nan"))
            its = f"{r['vitraj_iterations']}/{r['trep_iterations']}"
            print(f"{r['case']:27s} {r['proj']:8s} {its:>7s} {r['vitraj_cost']:14.8g} "
                  f"{tc:14.8g} {dx:9.2e} {1e3 * r['vitraj_s']:9.1f} {1e3 * r['trep_s']:9.1f} "
                  f"{r['opt_speedup']:7.1f}x {r['per_iter_speedup']:7.1f}x")
            if not (r["vitraj_converged"] and r["trep_converged"]):
                print(f"  converged: vitraj {r['vitraj_converged']}, trep {r['trep_converged']} "
                      f"({r['trep_message']})")
            k = r["first_differing_iteration"]
            if k is not None:
                fb = "; ".join(r["vitraj_fallbacks"][k]) if k < len(r["vitraj_fallbacks"]) else ""
                print(f"  iterates part at iteration {k} (Dg.zeta vitraj {r['vitraj_dgz_history'][k]:.6g}, "
                      f"trep {r['trep_dgz_history'][k]:.6g}){'; vitraj: ' + fb if fb else ''}")
    out = {"settings": {"dt": args.dt, "steps": args.steps, "tol": args.tol, "repeat": args.repeat,
                        "trep_threads": args.trep_threads, "opt_tol": args.opt_tol, "max_iter": args.max_iter,
                        "proj": args.proj},
           "trep": {"version": str(tr["trep_version"]), "file": str(tr["trep_file"]), "numpy": str(tr["numpy"]),
                    "scipy": str(tr["scipy"]), "python": str(tr["python"]), "interpreter": args.trep_python},
           "vitraj_numpy": np.__version__, "worker_wall_s": worker_wall,
           "simulate": sim_rows, "optimize": opt_rows}
    (HERE / "results").mkdir(exist_ok=True)
    (HERE / "results" / "bench_trep.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
