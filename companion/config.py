"""Validated YAML configuration.

Every config file of the project is read through :class:`Section`, which turns a bad value into
one :class:`ConfigError` line naming the file, the field and what is allowed, e.g.::

    config/vehicle/bluerov2_heavy.yaml: quadratic_damping.Yvv = 21.66: must be a number in [-1000, 0]

Command-line entry points catch :class:`ConfigError` and print that line instead of a traceback.
"""

from __future__ import annotations

import math
import os
import reprlib
from pathlib import Path
from typing import Any, Iterable, Sequence

import yaml

__all__ = ["ConfigError", "Section", "config_dir", "read_yaml", "resolve"]


class ConfigError(ValueError):
    """A configuration problem, already phrased as one line for the operator."""


def config_dir() -> Path:
    """The config folder: ``$ROV_CONFIG_DIR`` if set, else ``config/`` beside the packages."""
    env = os.environ.get("ROV_CONFIG_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1] / "config"


def resolve(path: str | os.PathLike[str]) -> Path:
    """A path as given if it exists, else relative to :func:`config_dir`."""
    p = Path(path)
    if p.exists() or p.is_absolute():
        return p
    q = config_dir() / p
    return q if q.exists() else p


def read_yaml(path: str | os.PathLike[str]) -> "Section":
    """Read a YAML mapping from ``path`` and wrap it as the root :class:`Section`."""
    p = resolve(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read: {exc}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise ConfigError(f"{p}:{where}: invalid YAML: {problem}") from None
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: must be a YAML mapping at the top level, got {type(data).__name__}")
    return Section(data, str(p), "")


_REQUIRED: Any = object()

_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict = 2, 8, 6
_REPR.maxstring, _REPR.maxother = 60, 60


def _short(value: Any) -> str:
    """A bounded repr for error messages: a hostile YAML (nested aliases) stays one short line."""
    return _REPR.repr(value)


def _fmt(x: float) -> str:
    return f"{x:g}"


class Section:
    """A mapping from a YAML file, with typed and range-checked accessors.

    ``prefix`` is the dotted path of this section inside the file, used in error messages.
    """

    def __init__(self, data: dict[str, Any], file: str, prefix: str) -> None:
        self.data = data
        self.file = file
        self.prefix = prefix

    # -- helpers -------------------------------------------------------------------------
    def where(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key

    def fail(self, key: str, message: str) -> ConfigError:
        return ConfigError(f"{self.file}: {self.where(key)}: {message}")

    def _get(self, key: str, default: Any) -> Any:
        if key in self.data:
            return self.data[key]
        if default is _REQUIRED:
            raise self.fail(key, "missing (required)")
        return default

    def has(self, key: str) -> bool:
        return key in self.data

    def keys(self) -> list[str]:
        return [str(k) for k in self.data]

    def only(self, allowed: Iterable[str]) -> None:
        """Reject keys that are not in ``allowed`` (catches typos such as ``Xuu`` vs ``Xu``)."""
        allowed = list(allowed)
        for key in self.data:
            if key not in allowed:
                raise self.fail(str(key), f"unknown field (allowed: {', '.join(allowed)})")

    # -- accessors -----------------------------------------------------------------------
    def entry(self, name: str, what: str) -> "Section":
        """The sub-section called ``name`` of a file of named entries (trajectories, conditions,
        presets); an unknown name is one line listing the known ones."""
        if name not in self.data:
            raise ConfigError(f"{self.file}: unknown {what} {name!r} (known: {', '.join(self.keys())})")
        return self.section(name)

    def section(self, key: str, default: Any = None) -> "Section":
        value = self._get(key, _REQUIRED if default is None else default)
        if value is None:
            value = {}
        if not isinstance(value, dict):
            raise self.fail(key, f"must be a mapping, got {_short(value)}")
        return Section(value, self.file, self.where(key))

    def number(self, key: str, lo: float, hi: float, default: float | None = None,
               *, lo_open: bool = False) -> float:
        """A finite real number in [lo, hi] (or (lo, hi] with ``lo_open``); required unless defaulted."""
        value = self._get(key, _REQUIRED if default is None else default)
        rng = f"{'(' if lo_open else '['}{_fmt(lo)}, {_fmt(hi)}]"
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.fail(key, f"= {_short(value)}: must be a number in {rng}")
        x = float(value)
        if not math.isfinite(x) or x > hi or x < lo or (lo_open and x == lo):
            raise self.fail(key, f"= {_short(value)}: must be a number in {rng}")
        return x

    def integer(self, key: str, lo: int, hi: int, default: int | None = None) -> int:
        value = self._get(key, _REQUIRED if default is None else default)
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise self.fail(key, f"= {_short(value)}: must be an integer in [{lo}, {hi}]")
        return int(value)

    def boolean(self, key: str, default: bool | None = None) -> bool:
        value = self._get(key, _REQUIRED if default is None else default)
        if not isinstance(value, bool):
            raise self.fail(key, f"= {_short(value)}: must be true or false")
        return value

    def string(self, key: str, default: str | None = None) -> str:
        value = self._get(key, _REQUIRED if default is None else default)
        if not isinstance(value, str) or not value:
            raise self.fail(key, f"= {_short(value)}: must be a non-empty string")
        return value

    def choice(self, key: str, options: Sequence[str], default: str | None = None) -> str:
        value = self._get(key, _REQUIRED if default is None else default)
        if value not in options:
            raise self.fail(key, f"= {_short(value)}: must be one of {', '.join(options)}")
        return str(value)

    def vector(self, key: str, n: int, lo: float, hi: float, default: Sequence[float] | None = None,
               ) -> list[float]:
        """A list of exactly ``n`` finite numbers, each in [lo, hi]."""
        value = self._get(key, _REQUIRED if default is None else list(default))
        rng = f"[{_fmt(lo)}, {_fmt(hi)}]"
        msg = f"= {_short(value)}: must be a list of {n} numbers, each in {rng}"
        if not isinstance(value, (list, tuple)) or len(value) != n:
            raise self.fail(key, msg)
        out = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise self.fail(key, msg)
            x = float(v)
            if not math.isfinite(x) or not lo <= x <= hi:
                raise self.fail(key, msg)
            out.append(x)
        return out

    def items(self, key: str) -> list[Any]:
        value = self._get(key, _REQUIRED)
        if not isinstance(value, list) or not value:
            raise self.fail(key, f"= {_short(value)}: must be a non-empty list")
        return value

