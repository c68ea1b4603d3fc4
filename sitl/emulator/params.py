"""ArduSub's parameters as the emulator keeps them: profiles (4.5 / 4.7 names), types, a store.

A :class:`ParamProfile` comes from ``config/params/ardusub-<version>.yaml``: every parameter
with its ArduPilot type and default, and the names it carries on the wire in that firmware
version. Inside the emulator a parameter is always addressed by its *canonical* (4.5) name,
e.g. ``SYSID_MYGCS``; on the wire (PARAM_VALUE, PARAM_SET, params files) the profile's name is
used, e.g. ``MAV_GCS_SYSID`` for 4.7.

:class:`ParamStore` holds the values, applies ArduPilot's float -> integer conversion on set
(``AP_Param::set_float``: +-0.01 then truncate, clamp to the type's range) and persists to an
ArduPilot-style params file (``NAME,VALUE`` lines; Mission Planner and QGC formats are read too)
so that parameters survive a restart, like ArduSub's EEPROM.
"""

from __future__ import annotations

import logging
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Mapping

from companion.config import ConfigError, Section, read_yaml, resolve
from companion.vehicle.ardusub import (MOTOR_FUNCTION_BASE, N_MOTORS, is_passthrough, motor_function,
                                       passthrough_motor)

__all__ = ["ParamSpec", "ParamProfile", "ParamStore", "load_profile", "read_params_file",
           "PROFILES", "MAV_PARAM_TYPE", "reboot_guard"]

log = logging.getLogger(__name__)

#: profile version -> file in config/params/
PROFILES: dict[str, str] = {"4.5": "params/ardusub-4.5.yaml", "4.7": "params/ardusub-4.7.yaml"}

#: AP_Param type name -> MAV_PARAM_TYPE (mavlink common.xml)
MAV_PARAM_TYPE: dict[str, int] = {"INT8": 2, "INT16": 4, "INT32": 6, "FLOAT": 9}

_INT_RANGE = {"INT8": (-128, 127), "INT16": (-32768, 32767), "INT32": (-2147483648, 2147483647)}
_NAME_RE = re.compile(r"^[A-Z][A-Z0-9_]{0,15}$")   # MAVLink param_id: at most 16 characters


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: canonical (4.5) name, AP_Param type name and default value."""

    name: str
    type: str
    default: float

    @property
    def mav_type(self) -> int:
        return MAV_PARAM_TYPE[self.type]

    def convert(self, value: float) -> float:
        """``value`` as ArduPilot stores it for this type (AP_Param::set_float)."""
        if self.type == "FLOAT":
            return float(value)
        lo, hi = _INT_RANGE[self.type]
        v = float(value) + (0.01 if value >= 0 else -0.01)
        return float(int(min(max(v, lo), hi)))


@dataclass(frozen=True)
class ParamProfile:
    """A firmware version's parameter set: specs in canonical names, in index order."""

    version: str
    specs: tuple[ParamSpec, ...]
    wire: Mapping[str, str]          # canonical -> wire name
    firmware: tuple[int, int, int]
    source: str = ""

    def wire_name(self, canonical: str) -> str:
        return self.wire.get(canonical, canonical)


def _expand(sec: Section, key: str) -> list[ParamSpec]:
    """One YAML entry -> specs; ``NAME{n}X`` with ``n: [lo, hi]`` expands to a family."""
    item = sec.section(key)
    item.only(["type", "default", "n", "per"])
    ptype = item.choice("type", list(MAV_PARAM_TYPE))
    default = item.number("default", -1e9, 1e9)
    if "{n}" not in key:
        if not _NAME_RE.match(key):
            raise sec.fail(key, "parameter names are 1-16 characters A-Z, 0-9, _")
        return [ParamSpec(key, ptype, default)]
    rng = item.vector("n", 2, 0, 99)
    lo, hi = int(rng[0]), int(rng[1])
    if lo > hi:
        raise item.fail("n", f"= {rng!r}: must be [lo, hi] with lo <= hi")
    per_raw = item.data.get("per") or {}
    if not isinstance(per_raw, dict):
        raise item.fail("per", f"= {per_raw!r}: must be a mapping member -> default")
    per = Section(per_raw, sec.file, item.where("per"))
    out = []
    for n in range(lo, hi + 1):
        name = key.replace("{n}", str(n))
        if not _NAME_RE.match(name):
            raise sec.fail(key, f"expands to {name!r}: names are 1-16 characters A-Z, 0-9, _")
        d = per.number(n, -1e9, 1e9, default) if n in per_raw else default  # type: ignore[arg-type]
        out.append(ParamSpec(name, ptype, d))
    for k in per_raw:
        if not isinstance(k, int) or not lo <= k <= hi:
            raise per.fail(str(k), f"member must be an integer in [{lo}, {hi}]")
    return out


def load_profile(version: str = "4.5") -> ParamProfile:
    """The parameter profile of ArduSub ``version`` ("4.5" or "4.7"), validated."""
    if version not in PROFILES:
        raise ConfigError(f"--profile {version!r}: must be one of {', '.join(PROFILES)}")
    return _load_profile_file(PROFILES[version])


def _load_profile_file(path: str | os.PathLike[str]) -> ParamProfile:
    root = read_yaml(path)
    root.only(["version", "firmware", "params", "base", "rename", "rename_prefix"])
    version = root.string("version")
    fw = root.vector("firmware", 3, 0, 255)
    firmware = (int(fw[0]), int(fw[1]), int(fw[2]))
    if root.has("base"):
        base_name = root.string("base")
        base = _load_profile_file(Path(root.file).parent / base_name)
        specs = list(base.specs)
        wire = dict(base.wire)
    else:
        specs, wire = [], {}
    if root.has("params"):
        psec = root.section("params")
        for key in psec.keys():
            for spec in _expand(psec, key):   # a base parameter keeps its index, new ones append
                names_now = [s.name for s in specs]
                if spec.name in names_now:
                    specs[names_now.index(spec.name)] = spec
                else:
                    specs.append(spec)
    names = {s.name for s in specs}
    ren = root.section("rename", {})
    for old in ren.keys():
        if old not in names:
            raise ren.fail(old, "renames a parameter the profile does not have")
        new = ren.string(old)
        if not _NAME_RE.match(new):
            raise ren.fail(old, f"= {new!r}: names are 1-16 characters A-Z, 0-9, _")
        wire[old] = new
    pre = root.section("rename_prefix", {})
    for old in pre.keys():
        new = pre.string(old)
        for s in specs:
            if s.name.startswith(old):
                renamed = new + s.name[len(old):]
                if not _NAME_RE.match(renamed):
                    raise pre.fail(old, f"gives {renamed!r}: longer than 16 characters")
                wire[s.name] = renamed
    if not specs:
        raise root.fail("params", "no parameters")
    wires = [wire.get(s.name, s.name) for s in specs]
    if len(set(wires)) != len(wires):
        dup = sorted({w for w in wires if wires.count(w) > 1})
        raise ConfigError(f"{root.file}: duplicate wire names {dup}")
    return ParamProfile(version, tuple(specs), wire, firmware, root.file)


def read_params_file(path: str | os.PathLike[str]) -> dict[str, float]:
    """Read an ArduPilot params file: ``NAME,VALUE`` / ``NAME VALUE`` (Mission Planner) or
    ``SYS COMP NAME VALUE TYPE`` (QGroundControl); ``#`` starts a comment.

    A malformed line raises :class:`ConfigError` naming the file and the line.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read params file: {exc}") from None
    out: dict[str, float] = {}
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = [x for x in re.split(r"[,\s]+", line) if x]
        if len(parts) == 5 and parts[0].isdigit() and parts[1].isdigit():
            parts = parts[2:4]          # QGC: sys comp name value type
        if len(parts) != 2 or not _NAME_RE.match(parts[0]):
            raise ConfigError(f"{p}: line {lineno}: {raw.strip()!r}: expected NAME,VALUE")
        try:
            value = float(parts[1])
        except ValueError:
            value = math.nan
        if not math.isfinite(value):
            raise ConfigError(f"{p}: line {lineno}: {parts[0]} = {parts[1]!r}: must be a finite number")
        out[parts[0]] = value
    return out


class ParamStore:
    """The vehicle's parameter values, addressed by canonical name; optionally persisted.

    Precedence: profile defaults < ``base`` (e.g. MOT_n_DIRECTION from the vehicle YAML) <
    ``file`` < ``overrides``. ``file``: an ArduPilot params file. Values in it (wire names of the
    profile) override the defaults; every :meth:`set` rewrites it (atomically), so values survive a restart. Names in
    the file the profile does not know are kept out of the store and reported once in the log.
    """

    def __init__(self, profile: ParamProfile, file: str | os.PathLike[str] | None = None,
                 overrides: Mapping[str, float] | None = None, *,
                 base: Mapping[str, float] | None = None) -> None:
        self.profile = profile
        self.specs = {s.name: s for s in profile.specs}
        self.order = [s.name for s in profile.specs]
        self.values: dict[str, float] = {s.name: s.convert(s.default) for s in profile.specs}
        self._by_wire = {profile.wire_name(n): n for n in self.order}
        for key, value in (base or {}).items():
            name = self.canonical(key)
            if name is not None:
                self.values[name] = self.specs[name].convert(float(value))
        self.file = Path(file) if file is not None else None
        self.unknown_in_file: list[str] = []
        if self.file is not None and self.file.exists():
            for wire, value in read_params_file(self.file).items():
                name = self._by_wire.get(wire)
                if name is None:
                    self.unknown_in_file.append(wire)
                    continue
                self.values[name] = self.specs[name].convert(value)
            if self.unknown_in_file:
                log.info("%s: %d parameters not emulated, ignored (e.g. %s)", self.file,
                         len(self.unknown_in_file), ", ".join(self.unknown_in_file[:3]))
        for key, value in (overrides or {}).items():
            name = self.canonical(key)
            if name is None:
                raise ConfigError(f"parameter {key!r}: unknown in ArduSub {profile.version} "
                                  f"profile {profile.source}")
            if not math.isfinite(float(value)):
                raise ConfigError(f"parameter {key} = {value!r}: must be a finite number")
            self.values[name] = self.specs[name].convert(float(value))
        if self.file is not None and not self.file.exists():
            self.save()

    # -- names ---------------------------------------------------------------------------------
    def canonical(self, name: str) -> str | None:
        """Canonical name for a wire or canonical ``name``, or None if unknown."""
        if name in self._by_wire:
            return self._by_wire[name]
        return name if name in self.specs else None

    def from_wire(self, wire: str) -> str | None:
        """Canonical name of a parameter as named on the wire in this profile, or None."""
        return self._by_wire.get(wire)

    def wire(self, canonical: str) -> str:
        return self.profile.wire_name(canonical)

    def __len__(self) -> int:
        return len(self.order)

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and self.canonical(name) is not None

    def index(self, canonical: str) -> int:
        return self.order.index(canonical)

    # -- values --------------------------------------------------------------------------------
    def get(self, name: str) -> float:
        """Value of a parameter by canonical (or wire) name; KeyError if unknown."""
        v = self.values.get(name)
        if v is not None:
            return v
        c = self.canonical(name)
        if c is None:
            raise KeyError(name)
        return self.values[c]

    def set(self, name: str, value: float, *, save: bool = True) -> float | None:
        """Set a parameter as ArduPilot would (type conversion); returns the stored value, or
        None (nothing changed) for an unknown name or a non-finite value."""
        c = self.canonical(name)
        try:
            v = float(value)
        except (TypeError, ValueError):
            return None
        if c is None or not math.isfinite(v):
            return None
        self.values[c] = self.specs[c].convert(v)
        if save:
            self.save()
        return self.values[c]

    def items(self) -> Iterable[tuple[str, float]]:
        """(canonical name, value) in index order."""
        return ((n, self.values[n]) for n in self.order)

    def as_wire_dict(self) -> dict[str, float]:
        return {self.wire(n): v for n, v in self.items()}

    def save(self) -> None:
        """Write all values to :attr:`file` (if any), atomically."""
        if self.file is None:
            return
        lines = [f"# rov-sitl parameters, ArduSub {self.profile.version} names"]
        for n, v in self.items():
            text = f"{int(v)}" if self.specs[n].type != "FLOAT" else f"{v:.9g}"
            lines.append(f"{self.wire(n)},{text}")
        tmp = self.file.with_name(self.file.name + ".tmp")
        try:
            self.file.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
            os.replace(tmp, self.file)
        except OSError as exc:
            log.error("%s: cannot save parameters: %s", self.file, exc)


def profile_path(version: str) -> Path:
    """Path of the YAML behind a profile version."""
    return resolve(PROFILES[version])


def reboot_guard(store: "ParamStore") -> list[int]:
    """What companion/vehicle/lua/rov_reboot_guard.lua does at boot, on the store: with
    SCR_ENABLE = 1, RGUARD_ENABLE = 1 and FRAME_CONFIG = 2, every SERVO1..8 left at RCIN(8 + m)
    gets Motor m back, if all eight are Motor1..8 or RCIN9..16 and no motor is on two outputs once
    mapped back; otherwise nothing changes. Returns the outputs restored. (Its other rule, acting
    after 5 s disarmed in passthrough, is not modelled: real ArduSub is the truth, docs/reboot.md.)"""
    if int(store.get("SCR_ENABLE")) != 1 or int(store.get("RGUARD_ENABLE")) != 1 \
            or int(store.get("FRAME_CONFIG")) != 2:
        return []
    todo: dict[int, int] = {}
    motors: set[int] = set()
    for s in range(1, N_MOTORS + 1):
        fn = int(store.get(f"SERVO{s}_FUNCTION"))
        if MOTOR_FUNCTION_BASE < fn <= MOTOR_FUNCTION_BASE + N_MOTORS:
            motor = fn - MOTOR_FUNCTION_BASE
        elif is_passthrough(fn):
            motor = todo[s] = passthrough_motor(fn)
        else:
            return []
        if motor in motors:
            return []
        motors.add(motor)
    for s, motor in todo.items():
        store.set(f"SERVO{s}_FUNCTION", motor_function(motor))
    return sorted(todo)
