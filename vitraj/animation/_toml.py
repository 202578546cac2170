"""Internal helpers: read a TOML file and check its values with key-path errors."""

from __future__ import annotations

import math

import numpy as np

from ..tomlfile import TomlFileError, parse_toml, read_toml
from .errors import AnimationFileError

_MISSING = object()
#: Values of the ``translation`` key of mapping and retarget files (BVH conventions).
TRANSLATION_CHOICES = ("auto", "add", "replace")
#: the largest size of a number in these files (as vitraj.model.model.MAX_MAGNITUDE for
#: model files): beyond it a value is a typo, and the solvers lose every digit of the rest
MAX_MAGNITUDE = 1e12


def read_toml_file(path) -> dict:
    """Parse a TOML file; every failure (unreadable, not UTF-8, invalid TOML, nested too
    deeply) becomes AnimationFileError with the line when known."""
    try:
        return read_toml(path)[1]
    except TomlFileError as exc:
        raise AnimationFileError(exc.path, exc.reason, line=exc.line) from None


def parse_toml_text(text: str, source: str | None) -> dict:
    """Parse TOML text; syntax errors become AnimationFileError with the line."""
    try:
        return parse_toml(text, source)
    except TomlFileError as exc:
        raise AnimationFileError(source, exc.reason, line=exc.line) from None


def describe(value) -> str:
    """Short description of a value for error messages."""
    r = repr(value)
    return r if len(r) <= 40 else r[:37] + "..."


class Checker:
    """Typed access to TOML tables that reports file and key path on error."""

    def __init__(self, source: str | None):
        self.source = source

    def error(self, key: str | None, reason: str) -> AnimationFileError:
        return AnimationFileError(self.source, reason, key=key)

    def table(self, value, key: str) -> dict:
        if not isinstance(value, dict):
            raise self.error(key, f"expected a table, got {describe(value)}")
        return value

    def known_keys(self, table: dict, allowed, key: str) -> None:
        for k in table:
            if k not in allowed:
                where = f"{key}.{k}" if key else k
                raise self.error(where, "unknown key (expected one of: "
                                 + ", ".join(sorted(allowed)) + ")")

    def number(self, table: dict, name: str, key: str, default=_MISSING, *,
               nonneg: bool = False, nonzero: bool = False) -> float:
        where = f"{key}.{name}" if key else name
        if name not in table:
            if default is _MISSING:
                raise self.error(where, "missing required value")
            return default
        return self.as_number(table[name], where, nonneg=nonneg, nonzero=nonzero)

    def as_number(self, value, where: str, *, nonneg: bool = False,
                  nonzero: bool = False) -> float:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise self.error(where, f"expected a number, got {describe(value)}")
        x = float(value)
        if not math.isfinite(x):
            raise self.error(where, f"expected a finite number, got {describe(value)}")
        if abs(x) > MAX_MAGNITUDE:
            raise self.error(where, f"must be at most {MAX_MAGNITUDE:g} in size, got {describe(value)}")
        if nonneg and x < 0:
            raise self.error(where, f"must be >= 0, got {describe(value)}")
        if nonzero and x == 0:
            raise self.error(where, "must be non-zero")
        return x

    def _lookup(self, table: dict, name: str, key: str, default):
        """``(where, value, found)``; a missing value without a default is an error."""
        where = f"{key}.{name}" if key else name
        if name not in table:
            if default is _MISSING:
                raise self.error(where, "missing required value")
            return where, default, False
        return where, table[name], True

    def string(self, table: dict, name: str, key: str, default=_MISSING,
               choices=None) -> str:
        where, value, found = self._lookup(table, name, key, default)
        if not found:
            return value
        if not isinstance(value, str):
            raise self.error(where, f"expected a string, got {describe(value)}")
        if choices is not None and value not in choices:
            raise self.error(where, f"{describe(value)} is not one of: " + ", ".join(choices))
        return value

    def boolean(self, table: dict, name: str, key: str, default=_MISSING) -> bool:
        where, value, found = self._lookup(table, name, key, default)
        if found and not isinstance(value, bool):
            raise self.error(where, f"expected true or false, got {describe(value)}")
        return value

    def header(self, data: dict, allowed) -> tuple:
        """The top table of a version-1 file with ``name``, ``description`` and a BVH
        ``translation`` ("auto", "add" or "replace"): checks the keys against
        ``allowed``; returns ``(name, description, translation)``."""
        self.table(data, "")
        self.known_keys(data, allowed, "")
        if "version" in data and (isinstance(data["version"], bool) or data["version"] != 1):
            raise self.error("version", f"unsupported version {describe(data['version'])} (expected 1)")
        return (self.string(data, "name", "", default=""), self.string(data, "description", "", default=""),
                self.string(data, "translation", "", default="auto", choices=TRANSLATION_CHOICES))

    def integer(self, value, where: str, *, nonneg: bool = False) -> int:
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise self.error(where, f"expected an integer, got {describe(value)}")
        if nonneg and value < 0:
            raise self.error(where, f"must be >= 0, got {describe(value)}")
        return int(value)

    def vector(self, value, where: str, size: int) -> list:
        if not isinstance(value, list) or len(value) != size:
            raise self.error(where, f"expected {size} numbers, got {describe(value)}")
        return [self.as_number(v, f"{where}[{i}]") for i, v in enumerate(value)]

    def array(self, table: dict, name: str, key: str) -> list:
        where = f"{key}.{name}" if key else name
        value = table[name]
        if not isinstance(value, list):
            raise self.error(where, f"expected an array, got {describe(value)}")
        return value
