"""Which model and which stand a result belongs to, from its ``result.json``.

The optimizer writes ``result.json`` next to ``result.npz`` with ``model``
(path of the model file), ``model_hash`` (SHA-256 of that file) and ``stand``
(path of the stand file it kept the inputs within, or null).  Playback uses
them to

* find the stand when ``vitraj play`` is given none (:func:`resolve_stand`);
* refuse a result of another model than the one the stand file names in
  ``[stand] model`` (:func:`check_model`), and a result whose kinematic
  variables are not exactly the stand's axes' ``drives``.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

__all__ = ["MismatchError", "result_model_name", "check_model", "resolve_stand", "stand_candidates"]


class MismatchError(ValueError):
    """A result and a stand that do not belong together (one-line message)."""


def _model_file(meta: dict, result_dir: Path) -> Path | None:
    """The result's model file if it can still be found with the recorded hash."""
    raw = meta.get("model")
    if not isinstance(raw, str) or not raw:
        return None
    want = meta.get("model_hash")
    p = Path(raw)
    cands = [p] if p.is_absolute() else [Path.cwd() / p, result_dir / p]
    cands.append(_models_dir() / p.name)
    for c in cands:
        try:
            if c.is_file() and (not isinstance(want, str)
                                or hashlib.sha256(c.read_bytes()).hexdigest() == want):
                return c
        except OSError:
            continue
    return None


def _models_dir() -> Path:
    from ..model.files import models_dir

    return models_dir()


def result_model_name(meta: dict | None, result_dir: Path) -> tuple[str | None, str]:
    """The name of the model a result was optimized for, and how it was found.

    The name is the ``[model] name`` of the model file recorded in
    ``result.json`` (found again by its SHA-256, in the recorded place, next to
    the result or in the shipped ``models/``), else the file's stem.

    Returns
    -------
    name : str or None
        None if ``result.json`` names no model.
    how : str
        A short note for messages.
    """
    if meta and "model" in meta and meta["model"] is not None and not (isinstance(meta["model"], str)
                                                                       and meta["model"]):
        raise MismatchError(f"{result_dir / 'result.json'}: model: expected the model file's path (a string), "
                            f"got {meta['model']!r}")
    if not meta or not isinstance(meta.get("model"), str) or not meta["model"]:
        return None, "result.json names no model"
    f = _model_file(meta, result_dir)
    if f is not None:
        from .stand import StandFileError, read_toml

        try:
            name = read_toml(f, "model file").get("model", {}).get("name")
        except (StandFileError, AttributeError):
            name = None
        if isinstance(name, str) and name:
            return name, f"[model] name of {f}"
    return Path(meta["model"]).stem, f"file name of {meta['model']}"


def check_model(stand, result, meta: dict | None, result_dir: Path) -> str:
    """Refuse a result that does not belong to the stand; return a note on what was checked.

    Raises
    ------
    MismatchError
        If the stand file names a model (``[stand] model``) and the result was
        optimized for another, or if the result's kinematic variables are not
        the stand's axes' ``drives``.
    """
    src = result.path or "result"
    kn = list(result.kinematic_names)
    missing = [d for d in stand.drives if d not in kn]
    extra = [k for k in kn if k not in stand.drives]
    if missing or extra:
        raise MismatchError(f"{src}: kinematic_names {kn} do not match the drives of stand "
                            f"{stand.name!r} ({stand.path}): axes drive {stand.drives}"
                            + (f"; not in the result: {missing}" if missing else "")
                            + (f"; driven by no axis: {extra}" if extra else ""))
    if stand.model is None:
        return "stand file names no model: not checked"
    name, how = result_model_name(meta, result_dir)
    if name is None:
        return f"{how}: cannot check it against the stand's model {stand.model!r}"
    if name != stand.model:
        raise MismatchError(f"{src}: optimized for model {name!r} ({how}), but stand "
                            f"{stand.path or stand.name} is built for model {stand.model!r} "
                            "([stand] model); optimize for this stand's model or use its stand file")
    return f"model {name!r} matches the stand ({how})"


def stand_candidates(named: str, result_dir: Path) -> list[Path]:
    """Where a stand path recorded in ``result.json`` may be, in the order tried.

    An absolute path is taken as it is.  A relative one is tried next to the
    result (a stand file kept with it), then relative to the current
    directory (where the optimizer ran, typically), then by its file name in
    the shipped ``models/`` folder.
    """
    p = Path(named)
    if p.is_absolute():
        return [p]
    out = [result_dir / p, result_dir / p.name, Path.cwd() / p, _models_dir() / p.name]
    seen, uniq = set(), []
    for c in out:
        k = str(c.resolve()) if c.exists() else str(c)
        if k not in seen:
            seen.add(k)
            uniq.append(c)
    return uniq


def resolve_stand(meta: dict | None, result_dir: Path, result_path) -> Path:
    """The stand file a result names (for ``vitraj play RESULT`` without ``--stand``).

    Raises
    ------
    MismatchError
        If ``result.json`` is missing, names no stand, or names one that
        cannot be found (the message says where it looked).
    """
    if meta is None:
        raise MismatchError(f"{result_path}: no result.json next to it to name a stand; "
                            "give --stand FILE")
    named = meta.get("stand")
    if named is None or named == "":
        how = ("a simulation, which no stand limits" if meta.get("command") == "simulate"
               else "optimized with no stand (--stand none)")
        raise MismatchError(f"{result_dir / 'result.json'}: stand: the result names no stand ({how}); "
                            "give --stand FILE")
    if not isinstance(named, str):
        raise MismatchError(f"{result_dir / 'result.json'}: stand: expected a path, got {named!r}")
    cands = stand_candidates(named, result_dir)
    for c in cands:
        if c.is_file():
            return c
    raise MismatchError(f"{result_dir / 'result.json'}: stand: {named!r} not found (looked at "
                        f"{', '.join(str(c) for c in cands)}); give --stand FILE")
