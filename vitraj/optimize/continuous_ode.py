"""Deprecated import path, kept for one release: the compiled ODE sweeps moved to
:mod:`vitraj.dynamics.continuous_ode`. Importing this module gives that module itself
(one module object, so its state, e.g. the loaded library, is shared)."""

from __future__ import annotations

import sys
import warnings

from ..dynamics import continuous_ode as _moved

warnings.warn("vitraj.optimize.continuous_ode moved to vitraj.dynamics.continuous_ode; the old path goes in "
              "the next release", DeprecationWarning, stacklevel=2)
sys.modules[__name__] = _moved
