"""Reading TOML files, once for every loader (model, animation, mapping, stand files).

:func:`read_toml` turns every way a file can fail to be TOML into one
:class:`TomlFileError` (file, line when known, reason): missing, unreadable or a
directory; not UTF-8; invalid TOML; nested too deeply for the parser. Each loader
re-raises it as its own error type, so the command line reports one line. On Python
3.10 the parser is ``tomli`` (the standard library's ``tomllib`` from 3.11).
:func:`format_string` and :func:`format_key` are the writers' quoting (model files,
problem files).
"""

from __future__ import annotations

import re
from pathlib import Path

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover - exercised by forcing the fallback in tests
    import tomli as tomllib  # type: ignore[no-redef]

__all__ = ["TomlFileError", "read_toml", "parse_toml", "format_string", "format_key"]


class TomlFileError(ValueError):
    """A file that could not be read as TOML.

    Attributes
    ----------
    path : str
    reason : str
    line : int or None
        1-based line of the problem, when known.
    """

    def __init__(self, path, reason: str, line: int | None = None):
        self.path, self.reason, self.line = str(path), reason, line
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {reason}")


def read_toml(path) -> tuple[str, dict]:
    """Read and parse a TOML file; returns ``(text, data)``.

    Raises
    ------
    TomlFileError
        The file is missing, unreadable, a directory, not UTF-8 text, not valid TOML, or
        nested too deeply.
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except IsADirectoryError:
        raise TomlFileError(path, "is a directory, not a file") from None
    except OSError as exc:
        raise TomlFileError(path, f"cannot read the file: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8-sig")  # a byte-order mark (some Windows editors write one) is dropped
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise TomlFileError(path, f"the file is not valid UTF-8 text ({exc.reason})", line) from None
    return text, parse_toml(text, path)


def parse_toml(text: str, source) -> dict:
    """Parse TOML text from ``source`` (a name for messages); errors as :func:`read_toml`."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"line (\d+)", msg)
        raise TomlFileError(source, f"invalid TOML: {msg}", int(m.group(1)) if m else None) from None
    except RecursionError:
        raise TomlFileError(source, "invalid TOML: arrays or tables nested too deeply") from None


def format_string(s: str) -> str:
    """A TOML basic string (quotes, backslashes and control characters escaped)."""
    out = ['"']
    for ch in str(s):
        o = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif o < 0x20 or o == 0x7F:
            out.append(f"\\u{o:04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def format_key(k: str) -> str:
    """A TOML key: bare when it can be, else quoted (:func:`format_string`)."""
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else format_string(k)
