"""Every parameter of the public API has a numpydoc entry, and every entry names a real
parameter (issue 15; after python-control's docstring test).

The public API is ``vitraj.__all__``: its functions, its classes (the constructor's
parameters are documented in the class docstring, numpydoc's convention) and the
classes' public methods, including those inherited from other vitraj classes. A
parameter counts as documented when it is named in the ``Parameters`` or ``Other
Parameters`` section (``a, b : type`` documents both ``a`` and ``b``).
"""

import inspect
import warnings

from numpydoc import docscrape  # the test extra has it

import vitraj

SECTIONS = ("Parameters", "Other Parameters")


def public_callables():
    """``(label, object)`` of every public function, class and method of ``vitraj.__all__``."""
    out = []
    for name in vitraj.__all__:
        obj = getattr(vitraj, name)
        if inspect.isfunction(obj):
            out.append((name, obj))
        elif inspect.isclass(obj):
            out.append((name, obj))
            seen = set()
            for base in obj.__mro__:
                if not base.__module__.startswith("vitraj"):
                    continue  # Exception's, object's, ... are not ours to document
                for attr, raw in vars(base).items():
                    if attr.startswith("_") or attr in seen:
                        continue
                    seen.add(attr)
                    if isinstance(raw, (staticmethod, classmethod)) or inspect.isfunction(raw):
                        out.append((f"{name}.{attr}", getattr(obj, attr)))
    return out


def signature_names(obj):
    """``(named, variadic)``: the parameters a caller passes by name (``self``, ``cls``
    and private ``_name`` ones excluded), and the ``*args`` / ``**kwargs`` names."""
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return [], []
    named, variadic = [], []
    for p in sig.parameters.values():
        if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
            variadic.append(p.name)
        elif p.name not in ("self", "cls") and not p.name.startswith("_"):
            named.append(p.name)
    return named, variadic


def documented_names(obj):
    """Parameter names of the numpydoc ``Parameters`` and ``Other Parameters`` sections
    (a docstring numpydoc cannot parse, or warns about, fails the test)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        doc = docscrape.ClassDoc(obj) if inspect.isclass(obj) else docscrape.FunctionDoc(obj)
    names = []
    for section in SECTIONS:
        for entry in doc[section]:
            names.extend(part.strip().lstrip("*") for part in entry.name.split(","))
    return [n for n in names if n]


def undocumented(obj):
    """Parameters of ``obj`` without a numpydoc entry."""
    named, _ = signature_names(obj)
    if not named:
        return []
    have = set(documented_names(obj))
    return [p for p in named if p not in have]


def stale(obj):
    """Documented parameter names that ``obj`` does not have."""
    named, variadic = signature_names(obj)
    real = set(named) | set(variadic)
    return [n for n in documented_names(obj) if n not in real]


CALLABLES = public_callables()


def test_the_public_api_is_walked():
    labels = {label for label, _ in CALLABLES}
    assert {"track", "run", "Model", "Model.mass_matrix", "ModelBuilder.add_body", "MidpointVI.step",
            "Desired.from_arrays", "Desired.index", "Weights.from_dict", "Result.save",
            "Problem.with_overrides"} <= labels
    assert len(CALLABLES) > 50


def test_the_checks_find_gaps_and_stale_entries():
    """The two checks on small examples: a missing entry, a stale one, a shared one."""

    def example(a, b=1, *rest, _private=0, **options):
        """Example.

        Parameters
        ----------
        a, gone : float
        **options
        """

    class Example:
        """Example.

        Parameters
        ----------
        x : int
        """

        def __init__(self, x, y):
            pass

    assert undocumented(example) == ["b"]
    assert stale(example) == ["gone"]
    assert undocumented(Example) == ["y"] and stale(Example) == []


def test_every_parameter_is_documented():
    missing = [f"{label}: {', '.join(gaps)}" for label, obj in CALLABLES if (gaps := undocumented(obj))]
    assert not missing, (f"{len(missing)} public callables have parameters without a numpydoc entry:\n"
                         + "\n".join(missing))


def test_every_documented_parameter_exists():
    extra = [f"{label}: {', '.join(names)}" for label, obj in CALLABLES if (names := stale(obj))]
    assert not extra, (f"{len(extra)} public callables document parameters they do not have:\n"
                       + "\n".join(extra))
