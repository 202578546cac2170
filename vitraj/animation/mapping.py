"""Mapping a conceptual model's animation onto a dynamic model's configurations.

Following the seed paper (section III), configurations that the conceptual
model animates ("mapped") follow their channel and are weighted heavily;
configurations it does not have ("free": string lengths, string-origin
positions, ...) are set to a nominal value and weighted lightly, so the
optimizer may move them as it needs to.

A mapped configuration follows ``q = offset + sign * scale * channel(t)``, hence
``dq = sign * scale * dchannel/dt`` (analytic from the curves, including any
time scale). ``sign`` is +1 or -1 and ``scale`` a non-zero factor (e.g. a unit
conversion); keeping them apart makes a mirrored joint explicit.

The model is duck-typed: anything with ``config_names`` (a list of str), or a
plain list of names.

TOML format (``*.map.toml``)
----------------------------
::

    version = 1                 # optional; only 1 is defined
    name = "waving_arm"         # optional
    description = "..."         # optional
    translation = "auto"        # optional: how a BVH clip's position channels combine
                                # with its OFFSETs: "auto" (detect), "add" or "replace"
                                # (vitraj.animation.bvh); a mapped position channel is
                                # the joint's local translation along its axis

    [defaults]                  # optional; values shown are the built-in defaults
    weight = 100.0              # weight of a mapped configuration (DEFAULT_WEIGHT)
    free_weight = 0.01          # weight of a free configuration (DEFAULT_FREE_WEIGHT)
    free_nominal = 0.0          # nominal value of a free configuration (DEFAULT_FREE_NOMINAL)

    [[map]]                     # one entry per mapped configuration
    channel = "shoulder"        # channel of the animation (required)
    config = "shoulder"         # configuration of the model (required)
    sign = 1                    # +1 or -1 (default 1)
    scale = 1.0                 # non-zero (default 1)
    offset = 0.0                # added after sign and scale (default 0)
    weight = 100.0              # >= 0 (default: defaults.weight)

    [free.string_length]        # optional per-configuration settings of free configs
    nominal = 0.0               # default: defaults.free_nominal
    weight = 0.01               # default: defaults.free_weight

Every configuration of the model not named by a ``[[map]]`` entry is free. Two
entries for the same configuration, an entry naming a channel the animation does
not have or a configuration the model does not have, a ``[free.X]`` table for a
mapped or unknown configuration, and non-numeric or out-of-range values raise
:class:`~vitraj.animation.errors.AnimationFileError` naming the file, the key
(e.g. ``map[1].config``) and the reason.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ._toml import TRANSLATION_CHOICES, Checker, describe, parse_toml_text, read_toml_file
from .errors import AnimationFileError
from .resample import SampledAnimation, check_span, resample

__all__ = [
    "DEFAULT_WEIGHT",
    "DEFAULT_FREE_WEIGHT",
    "DEFAULT_FREE_NOMINAL",
    "ChannelMap",
    "FreeConfig",
    "Mapping",
    "DesiredTrajectory",
    "load_mapping",
    "parse_mapping",
    "mapping_from_dict",
    "desired_trajectory",
    "parse_free_tables",
    "parse_defaults",
    "TRANSLATION_CHOICES",
]

#: Default weight of a mapped configuration ("heavy").
DEFAULT_WEIGHT = 100.0
#: Default weight of a free (unmapped) configuration ("light").
DEFAULT_FREE_WEIGHT = 0.01
#: Default nominal value of a free configuration.
DEFAULT_FREE_NOMINAL = 0.0


@dataclass(frozen=True)
class ChannelMap:
    """One mapped configuration: ``q[config] = offset + sign * scale * channel``.

    Parameters
    ----------
    channel : str
        Animation channel.
    config : str
        Model configuration.
    sign : {1.0, -1.0}
    scale : float
        Non-zero.
    offset : float
    weight : float
        >= 0.
    key : str
        Key path of the entry in its file (for error messages).
    """

    channel: str
    config: str
    sign: float = 1.0
    scale: float = 1.0
    offset: float = 0.0
    weight: float = DEFAULT_WEIGHT
    key: str = ""

    @property
    def gain(self) -> float:
        """``sign * scale``."""
        return self.sign * self.scale


@dataclass(frozen=True)
class FreeConfig:
    """Settings of one free configuration.

    Parameters
    ----------
    config : str
    nominal : float
    weight : float
        >= 0.
    key : str
        Key path in its file.
    """

    config: str
    nominal: float = DEFAULT_FREE_NOMINAL
    weight: float = DEFAULT_FREE_WEIGHT
    key: str = ""


@dataclass(frozen=True)
class DesiredTrajectory:
    """A desired trajectory for a dynamic model, on a uniform time grid.

    Attributes
    ----------
    t : ndarray, shape (N+1,)
        Times [s], ``t[k] = k dt``.
    q : ndarray, shape (N+1, nq)
        Desired configurations, columns ordered as :attr:`config_names`.
    dq : ndarray, shape (N+1, nq)
        Their time derivatives (analytic from the curves; zero for free ones).
    weights : ndarray, shape (nq,)
        Tracking weight per configuration.
    mapped : ndarray of bool, shape (nq,)
        True where the configuration follows an animation channel.
    config_names : tuple of str
        The model's configuration names.
    ddq : ndarray, shape (N+1, nq), optional
        Second time derivatives, when known.
    channels : tuple of str
        Per configuration, the channel it follows ("" if free).
    """

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    weights: np.ndarray
    mapped: np.ndarray
    config_names: tuple
    ddq: np.ndarray | None = None
    channels: tuple = field(default=())

    def __post_init__(self):
        n1, nq = len(self.t), len(self.config_names)
        object.__setattr__(self, "config_names", tuple(self.config_names))
        for name, shape in (("q", (n1, nq)), ("dq", (n1, nq)), ("weights", (nq,)),
                            ("mapped", (nq,))):
            a = getattr(self, name)
            if np.shape(a) != shape:
                raise ValueError(f"DesiredTrajectory.{name} must have shape {shape}, "
                                 f"got {np.shape(a)}")
        if self.ddq is not None and np.shape(self.ddq) != (n1, nq):
            raise ValueError(f"DesiredTrajectory.ddq must have shape {(n1, nq)}")
        if not self.channels:
            object.__setattr__(self, "channels", ("",) * nq)

    @property
    def N(self) -> int:
        """Number of time steps."""
        return len(self.t) - 1

    @property
    def nq(self) -> int:
        """Number of configurations."""
        return len(self.config_names)

    @property
    def dt(self) -> float:
        """Time step [s]."""
        return float(self.t[1] - self.t[0]) if len(self.t) > 1 else 0.0

    def index(self, name: str) -> int:
        """Column of a configuration.

        Parameters
        ----------
        name : str
            One of :attr:`config_names`.

        Returns
        -------
        int

        Raises
        ------
        KeyError
            No such configuration (the message lists them).
        """
        try:
            return self.config_names.index(name)
        except ValueError:
            raise KeyError(f"no configuration {name!r}; configurations are "
                           f"{list(self.config_names)}") from None

    def __getitem__(self, name: str) -> np.ndarray:
        """Desired values of one configuration, shape (N+1,)."""
        return self.q[:, self.index(name)]


class Mapping:
    """Conceptual channels to dynamic-model configurations.

    Parameters
    ----------
    entries : sequence of ChannelMap
        Mapped configurations (each configuration at most once).
    free : sequence of FreeConfig
        Settings of particular free configurations (others use the defaults).
    free_weight, free_nominal : float
        Defaults for free configurations not listed in ``free``.
    name, description : str
    source : str, optional
        File the mapping was read from (for error messages).
    translation : {"auto", "add", "replace"}
        The BVH translation convention of the clips this mapping is meant for
        (what :func:`~vitraj.animation.loading.read_animation` is given).
    """

    def __init__(self, entries: Sequence[ChannelMap], free: Sequence[FreeConfig] = (), *,
                 free_weight: float = DEFAULT_FREE_WEIGHT,
                 free_nominal: float = DEFAULT_FREE_NOMINAL,
                 name: str = "", description: str = "", source: str | None = None,
                 translation: str = "auto"):
        self.entries = tuple(entries)
        self.translation = translation
        self.free = {f.config: f for f in free}
        self.free_weight = float(free_weight)
        self.free_nominal = float(free_nominal)
        self.name = name
        self.description = description
        self.source = source
        seen = {}
        for i, e in enumerate(self.entries):
            key = e.key or f"map[{i}]"
            if e.config in seen:
                raise AnimationFileError(source, f"duplicate mapping of configuration "
                                         f"{e.config!r} (also mapped by {seen[e.config]})",
                                         key=f"{key}.config")
            seen[e.config] = key
            if e.sign not in (1.0, -1.0):
                raise AnimationFileError(source, f"sign must be 1 or -1, got {e.sign!r}",
                                         key=f"{key}.sign")
            if not (np.isfinite(e.scale) and e.scale != 0):
                raise AnimationFileError(source, "scale must be a non-zero finite number",
                                         key=f"{key}.scale")
            if not (np.isfinite(e.weight) and e.weight >= 0):
                raise AnimationFileError(source, "weight must be a finite number >= 0",
                                         key=f"{key}.weight")
        for c, f in self.free.items():
            if c in seen:
                raise AnimationFileError(source, f"configuration {c!r} is mapped "
                                         f"({seen[c]}) and cannot also be free",
                                         key=f.key or f"free.{c}")

    @property
    def channels(self) -> tuple:
        """Animation channels used, in entry order (without repeats)."""
        return tuple(dict.fromkeys(e.channel for e in self.entries))

    def __repr__(self):
        pairs = ", ".join(f"{e.channel}->{e.config}" for e in self.entries)
        return f"Mapping({self.name!r}: {pairs})"

    def check(self, config_names: Sequence[str], channel_names: Sequence[str] | None = None):
        """Check the mapping against a model's configurations and an animation's channels.

        Parameters
        ----------
        config_names : sequence of str
        channel_names : sequence of str, optional

        Raises
        ------
        AnimationFileError
            Unknown configuration or channel, naming file and key.
        """
        cfg = list(config_names)
        for i, e in enumerate(self.entries):
            key = e.key or f"map[{i}]"
            if e.config not in cfg:
                raise AnimationFileError(self.source, f"unknown configuration {e.config!r}; "
                                         f"the model has {cfg}", key=f"{key}.config")
            if channel_names is not None and e.channel not in channel_names:
                names = list(channel_names)
                shown = names if len(names) <= 12 else names[:12] + ["..."]
                raise AnimationFileError(self.source, f"unknown channel {e.channel!r}; the "
                                         f"animation has {shown}", key=f"{key}.channel")
        for c, f in self.free.items():
            if c not in cfg:
                raise AnimationFileError(self.source, f"unknown configuration {c!r}; the "
                                         f"model has {cfg}", key=f.key or f"free.{c}")

    def weights(self, config_names: Sequence[str]) -> tuple:
        """Weights and mapped mask for a model's configurations.

        Parameters
        ----------
        config_names : sequence of str

        Returns
        -------
        weights : ndarray, shape (nq,)
        mapped : ndarray of bool, shape (nq,)
        """
        self.check(config_names)
        cfg = list(config_names)
        w = np.empty(len(cfg))
        mapped = np.zeros(len(cfg), dtype=bool)
        for j, c in enumerate(cfg):
            f = self.free.get(c)
            w[j] = f.weight if f else self.free_weight
        for e in self.entries:
            j = cfg.index(e.config)
            w[j] = e.weight
            mapped[j] = True
        return w, mapped

    def apply(self, resampled, config_names: Sequence[str]) -> DesiredTrajectory:
        """Desired trajectory from channels already on the time grid.

        Parameters
        ----------
        resampled : ResampledAnimation
            Output of :func:`~vitraj.animation.resample.resample`.
        config_names : sequence of str
            The model's configurations, in order.

        Returns
        -------
        DesiredTrajectory
        """
        cfg = list(config_names)
        self.check(cfg, resampled.channel_names)
        w, mapped = self.weights(cfg)
        n1 = len(resampled.t)
        q = np.zeros((n1, len(cfg)))
        dq = np.zeros_like(q)
        ddq = np.zeros_like(q)
        chans = [""] * len(cfg)
        for j, c in enumerate(cfg):
            f = self.free.get(c)
            q[:, j] = f.nominal if f else self.free_nominal
        for e in self.entries:
            j = cfg.index(e.config)
            k = resampled.channel_names.index(e.channel)
            q[:, j] = e.offset + e.gain * resampled.values[:, k]
            dq[:, j] = e.gain * resampled.rates[:, k]
            ddq[:, j] = e.gain * resampled.accelerations[:, k]
            chans[j] = e.channel
        return DesiredTrajectory(t=resampled.t.copy(), q=q, dq=dq, weights=w, mapped=mapped,
                                 config_names=tuple(cfg), ddq=ddq, channels=tuple(chans))


def _config_names(model) -> list:
    names = getattr(model, "config_names", model)
    if callable(names):
        names = names()
    names = list(names)
    if not all(isinstance(n, str) for n in names):
        raise TypeError("model.config_names must be a list of str")
    return names


def desired_trajectory(animation, mapping: Mapping, model, dt: float,
                       duration: float | None = None, *, time_scale: float = 1.0,
                       start: float | None = None) -> DesiredTrajectory:
    """Turn an animation into a desired trajectory of a dynamic model.

    Parameters
    ----------
    animation : Animation
        E.g. a :class:`~vitraj.animation.keyframes.KeyframeAnimation` or
        ``BVH.to_animation()``.
    mapping : Mapping
    model : object with ``config_names``, or a sequence of str
        The dynamic model.
    dt : float
        Time step [s].
    duration : float, optional
        ``T`` [s]; see :func:`~vitraj.animation.resample.resample`.
    time_scale : float
        Stretch factor (2 = twice as slow).
    start : float, optional
        Animation time at ``t = 0`` (default: its start).

    Returns
    -------
    DesiredTrajectory

    Raises
    ------
    AnimationFileError
        Unknown channels or configurations (naming the mapping file and key), or a
        span the animation does not cover (:func:`~vitraj.animation.resample.check_span`).
    """
    cfg = _config_names(model)
    mapping.check(cfg, list(animation.channel_names))
    tau, src = check_span(animation, dt, duration, start=start, time_scale=time_scale,
                          source=getattr(animation, "source", None) or getattr(animation, "name", None))
    if isinstance(animation, SampledAnimation):  # samples before the start do not shape the motion
        animation = animation.window(src[0], src[-1])
    res = resample(animation, dt, duration, time_scale=time_scale, start=start,
                   channels=mapping.channels)
    return mapping.apply(res, cfg)


# ------------------------------------------------------------------ reading
_TOP_KEYS = {"version", "name", "description", "translation", "defaults", "map", "free"}

_DEFAULT_KEYS = {"weight", "free_weight", "free_nominal"}
_MAP_KEYS = {"channel", "config", "sign", "scale", "offset", "weight"}
_FREE_KEYS = {"nominal", "weight"}


def parse_defaults(c: Checker, data: dict) -> tuple:
    """The ``[defaults]`` table of a mapping or retarget file: ``(weight, free_weight,
    free_nominal)``, the built-in defaults where it leaves them out."""
    d = c.table(data.get("defaults", {}), "defaults")
    c.known_keys(d, _DEFAULT_KEYS, "defaults")
    return (c.number(d, "weight", "defaults", DEFAULT_WEIGHT, nonneg=True),
            c.number(d, "free_weight", "defaults", DEFAULT_FREE_WEIGHT, nonneg=True),
            c.number(d, "free_nominal", "defaults", DEFAULT_FREE_NOMINAL))


def parse_free_tables(c: Checker, table, nominal, weight) -> list:
    """The ``[free.<config>]`` tables of a mapping or retarget file.

    Parameters
    ----------
    c : Checker
    table : dict
        The ``free`` table.
    nominal, weight : float or None
        Defaults for keys a table leaves out (None: not given).

    Returns
    -------
    list of FreeConfig
    """
    free = []
    for cname, ft in c.table(table, "free").items():
        key = f"free.{cname}"
        c.table(ft, key)
        c.known_keys(ft, _FREE_KEYS, key)
        free.append(FreeConfig(cname, nominal=c.number(ft, "nominal", key, nominal),
                               weight=c.number(ft, "weight", key, weight, nonneg=True),
                               key=key))
    return free


def load_mapping(path) -> Mapping:
    """Read a mapping TOML file (format in the module docstring).

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    Mapping

    Raises
    ------
    AnimationFileError
        Naming the file and the line (TOML syntax) or key, and the reason.
    """
    return mapping_from_dict(read_toml_file(path), source=str(Path(path)))


def parse_mapping(text: str, source: str | None = None) -> Mapping:
    """Parse mapping TOML text.

    Parameters
    ----------
    text : str
    source : str, optional
        Name used in error messages.

    Returns
    -------
    Mapping
    """
    return mapping_from_dict(parse_toml_text(text, source), source=source)


def mapping_from_dict(data: dict, source: str | None = None) -> Mapping:
    """Build a mapping from parsed TOML data.

    Parameters
    ----------
    data : dict
    source : str, optional

    Returns
    -------
    Mapping
    """
    c = Checker(source)
    name, description, translation = c.header(data, _TOP_KEYS)
    w_map, w_free, nom_free = parse_defaults(c, data)
    if "map" not in data:
        raise c.error("map", "missing: give at least one [[map]] entry")
    entries_raw = c.array(data, "map", "")
    entries = []
    for i, e in enumerate(entries_raw):
        key = f"map[{i}]"
        c.table(e, key)
        c.known_keys(e, _MAP_KEYS, key)
        sign = c.number(e, "sign", key, 1.0)
        if sign not in (1.0, -1.0):
            raise c.error(f"{key}.sign", f"must be 1 or -1, got {describe(e['sign'])}")
        entries.append(ChannelMap(
            channel=c.string(e, "channel", key),
            config=c.string(e, "config", key),
            sign=sign,
            scale=c.number(e, "scale", key, 1.0, nonzero=True),
            offset=c.number(e, "offset", key, 0.0),
            weight=c.number(e, "weight", key, w_map, nonneg=True),
            key=key))
    free = parse_free_tables(c, data.get("free", {}), nom_free, w_free)
    return Mapping(entries, free, free_weight=w_free, free_nominal=nom_free, name=name,
                   description=description, source=source, translation=translation)
