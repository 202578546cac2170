"""Deprecated import path, kept for one release: piecewise cubics moved to
:mod:`vitraj.dynamics.piecewise` (the dynamics layer's numerics; the optimizer imports
them from there)."""

from __future__ import annotations

import warnings

from ..dynamics.piecewise import Piecewise, gauss_legendre

__all__ = ["Piecewise", "gauss_legendre"]

warnings.warn("vitraj.optimize.piecewise moved to vitraj.dynamics.piecewise; the old path goes in the next "
              "release", DeprecationWarning, stacklevel=2)
