"""vitraj: discrete mechanics and projection-operator trajectory optimization for
string-driven mechanisms (marionettes).

Public entry points are imported lazily so that ``import vitraj`` stays cheap:
``load_model``, ``ModelBuilder``, ``Model``, ``ModelError``, ``MidpointVI``,
``ConvergenceError``, ``from_urdf``; the researcher's API (:mod:`vitraj.api`):
``Desired``, ``Weights``, ``track``, ``run``, ``load_result``, ``Result``, ``Problem``,
``load_problem``, ``ProblemFileError``.
"""

__version__ = "0.1.0"

_LAZY = {
    "Model": ("vitraj.model.model", "Model"),
    "ModelBuilder": ("vitraj.model.model", "ModelBuilder"),
    "ModelError": ("vitraj.model.model", "ModelError"),
    "load_model": ("vitraj.model.files", "load_model"),
    "from_urdf": ("vitraj.model.pinocchio_io", "from_urdf"),
    "MidpointVI": ("vitraj.dynamics.vi", "MidpointVI"),
    "ConvergenceError": ("vitraj.dynamics.vi", "ConvergenceError"),
    "Desired": ("vitraj.api", "Desired"),
    "Weights": ("vitraj.api", "Weights"),
    "track": ("vitraj.api", "track"),
    "run": ("vitraj.api", "run"),
    "load_result": ("vitraj.api", "load_result"),
    "Result": ("vitraj.api", "Result"),
    "Problem": ("vitraj.problem", "Problem"),
    "load_problem": ("vitraj.problem", "load_problem"),
    "ProblemFileError": ("vitraj.problem", "ProblemFileError"),
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        mod, attr = _LAZY[name]
        return getattr(importlib.import_module(mod), attr)
    raise AttributeError(f"module 'vitraj' has no attribute {name!r}")


__all__ = sorted(_LAZY) + ["__version__"]
