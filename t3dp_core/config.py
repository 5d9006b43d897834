"""Typed dataclass configs read from and written to YAML.

Every config in t3dp is a (possibly nested) dataclass. ``load_config(Cls, "cfg.yaml")`` builds one with
strict type checks (an unknown key or a wrong type is an error naming the field); ``save_config`` writes it back.

    >>> from t3dp_core.pointcloud import PreprocessConfig
    >>> cfg = load_config(PreprocessConfig, {"num_points": 512})

A field's allowed values are written once, beside its default: ``bounded(10.0, lo=0.5, hi=200.0)`` or
``among("timed", SCHEDULES)``; the dataclass's ``__post_init__`` calls :func:`check_fields`, and the ROS nodes
build their parameter checks and descriptors from the same metadata (:func:`field_rule`). What a field means is
written once too, in the class docstring (``name: text [unit]`` entries, :func:`field_docs`), which the nodes'
parameter descriptions read.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import re
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping, TypeVar

import dacite
import yaml

T = TypeVar("T")

__all__ = ["Bounds", "ConfigError", "among", "bounded", "check_fields", "config_to_dict", "field_docs", "field_rule",
           "load_config", "save_config", "unknown_keys"]

#: The metadata keys of :func:`bounded` and :func:`among` fields.
BOUNDS_KEY, CHOICES_KEY = "t3dp.bounds", "t3dp.choices"


@dataclasses.dataclass(frozen=True)
class Bounds:
    """The values a numeric field may take: finite, ``lo <= v <= hi`` (``lo_open``: ``lo < v``), either side open
    when None, and the ``special`` values outside them (``-1`` = automatic, ...). NaN and infinities never are (an
    infinite timeout would switch a watchdog off)."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    special: tuple[float, ...] = ()

    def __contains__(self, value: float) -> bool:
        if not math.isfinite(value):
            return False
        if value in self.special:
            return True
        if self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo):
            return False
        return self.hi is None or value <= self.hi

    def describe(self) -> str:
        """``in 0 .. 1``, ``> 0``, ``>= 1``, ``<= 64``, with ``-1 or `` before it for special values."""
        g = lambda v: f"{v:g}" if isinstance(v, float) else str(v)  # noqa: E731
        if self.lo is not None and self.hi is not None and not self.lo_open:
            text = f"in {g(self.lo)} .. {g(self.hi)}"
        elif self.lo is not None and self.hi is not None:
            text = f"in ({g(self.lo)}, {g(self.hi)}]"
        elif self.lo is not None:
            text = f"{'>' if self.lo_open else '>='} {g(self.lo)}"
        elif self.hi is not None:
            text = f"<= {g(self.hi)}"
        else:
            text = "any value"
        return " or ".join([*(g(s) for s in self.special), text])


def bounded(default: Any, *, lo: float | None = None, hi: float | None = None, lo_open: bool = False,
            special: tuple[float, ...] = ()) -> Any:
    """A dataclass field with its default and :class:`Bounds` (checked by :func:`check_fields`)."""
    return dataclasses.field(default=default, metadata={BOUNDS_KEY: Bounds(lo, hi, lo_open, tuple(special))})


def among(default: str, choices: tuple[str, ...]) -> Any:
    """A dataclass field whose value is one of ``choices`` (checked by :func:`check_fields`)."""
    return dataclasses.field(default=default, metadata={CHOICES_KEY: tuple(choices)})


def field_rule(cls: type, name: str) -> Bounds | tuple[str, ...] | None:
    """The :class:`Bounds` or choices of field ``name`` of dataclass ``cls`` (None: unconstrained)."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    return f.metadata.get(BOUNDS_KEY, f.metadata.get(CHOICES_KEY))


_DOC_ENTRY = re.compile(r"^(?P<indent> *)(?P<names>[a-z_][a-z0-9_]*(?:, [a-z_][a-z0-9_]*)*): (?P<text>.+)$")
_ROLE = re.compile(r":[a-z]+:`~?([^`]+)`")


@functools.cache
def field_docs(cls: type) -> Mapping[str, str]:
    """What each field of dataclass ``cls`` means, from its docstring's entries: a line ``name: text`` (or
    ``a, b: text`` for fields described together) and the lines indented under it, as one line of plain text
    (reST roles and literals reduced to their text). Fields the docstring does not describe are absent. Parsed
    once per class (a node declares one parameter per field)."""
    import inspect

    fields = {f.name for f in dataclasses.fields(cls)}
    out: dict[str, str] = {}
    current: list[str] | None = None
    indent = 0
    for line in inspect.cleandoc(cls.__doc__ or "").splitlines():
        m = _DOC_ENTRY.match(line)
        if m is not None and set(m["names"].split(", ")) <= fields:
            names, indent = m["names"].split(", "), len(m["indent"])
            current = [m["text"].strip()]
            for name in names:
                out[name] = current  # type: ignore[assignment]  # joined below
        elif current is not None and line.strip() and len(line) - len(line.lstrip()) > indent:
            current.append(line.strip())
        else:
            current = None
    return MappingProxyType({name: _ROLE.sub(r"\1", " ".join(parts)).replace("``", "")  # type: ignore[arg-type]
                             for name, parts in out.items()})


def check_fields(obj: Any, *, error: type[Exception] = ValueError) -> None:
    """Raise ``error`` naming the first field of ``obj`` outside its :func:`bounded` range or :func:`among` choices."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        bounds, choices = f.metadata.get(BOUNDS_KEY), f.metadata.get(CHOICES_KEY)
        if bounds is not None and value not in bounds:
            raise error(f"{f.name} must be {bounds.describe()}, got {value}")
        if choices is not None and value not in choices:
            raise error(f"{f.name} must be one of {', '.join(choices)}, got {value!r}")


class ConfigError(ValueError):
    """A config file or mapping does not match its dataclass."""


def unknown_keys(given, known, *, kind: str = "key") -> list[str]:
    """One problem per name in ``given`` that is not in ``known``, with the nearest known name (difflib):
    ``["unknown key 'max_step_radd' (did you mean 'max_step_rad'?)"]``; the one rule for every file and
    parameter set t3dp reads (configs, calibration, bundles, node parameters)."""
    import difflib

    known = list(known)
    out = []
    for name in sorted(str(g) for g in given):
        if name in known:
            continue
        near = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
        out.append(f"unknown {kind} {name!r}" + (f" (did you mean {near[0]!r}?)" if near else f" (known: {', '.join(known)})"))
    return out


def _check_keys(cls: type, data: dict[str, Any], where: str) -> None:
    import typing

    hints = typing.get_type_hints(cls)
    problems = unknown_keys(data, hints)
    if problems:
        raise ConfigError(f"{where}: " + "; ".join(problems))
    for key, value in data.items():
        if dataclasses.is_dataclass(hints[key]) and isinstance(value, dict):
            _check_keys(hints[key], value, f"{where}.{key}")


def _dacite_config() -> dacite.Config:
    return dacite.Config(strict=True, cast=[tuple], type_hooks={float: float})


def load_config(cls: type[T], source: str | os.PathLike | dict[str, Any] | None, **overrides: Any) -> T:
    """Build ``cls`` from a YAML path or a mapping; ``overrides`` replace top-level keys."""
    if source is None:
        data: dict[str, Any] = {}
    elif isinstance(source, dict):
        data = dict(source)
    else:
        path = Path(source)
        if not path.is_file():
            raise ConfigError(f"config file not found: {path}")
        data = yaml.safe_load(path.read_text()) or {}
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: expected a mapping at the top level, got {type(data).__name__}")
    data.update(overrides)
    _check_keys(cls, data, cls.__name__)
    try:
        return dacite.from_dict(cls, _coerce_numbers(cls, data), config=_dacite_config())
    except (dacite.DaciteError, TypeError, ValueError) as exc:
        raise ConfigError(f"{cls.__name__}: {exc}") from exc


def _coerce_numbers(cls: type, data: dict[str, Any]) -> dict[str, Any]:
    """YAML writes 1e-4 as a string and 1 as an int where a float is wanted: fix those before type checks."""
    hints = {f.name: f.type for f in dataclasses.fields(cls)}
    import typing

    resolved = typing.get_type_hints(cls)
    out = {}
    for key, value in data.items():
        t = resolved.get(key, hints.get(key))
        if t is float and isinstance(value, (int, str)) and not isinstance(value, bool):
            try:
                value = float(value)
            except ValueError:
                pass
        elif dataclasses.is_dataclass(t) and isinstance(value, dict):
            value = _coerce_numbers(t, value)
        out[key] = value
    return out


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """Plain, YAML-safe dict of a dataclass instance (tuples become lists)."""

    def plain(v: Any) -> Any:
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(dataclasses.asdict(cfg))


def save_config(cfg: Any, path: str | os.PathLike) -> Path:
    """Write ``cfg`` as YAML; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(config_to_dict(cfg), sort_keys=False))
    return path
