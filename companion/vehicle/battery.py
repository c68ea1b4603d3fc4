"""The battery voltage the thrust bounds follow, judged from what ArduSub reports.

A T200's thrust at a pulse width depends on its supply voltage (Blue Robotics' data, 10-20 V);
a 4S pack drains from 16.8 V to about 13 V in a dive. ArduSub reports the pack in two messages
(MAVLink common.xml):

- ``BATTERY_STATUS`` (one per battery, ``id``): ``voltages[]`` in mV, cells 1-10, and
  ``voltages_ext[]`` cells 11-14. A monitor that measures only the pack (ArduSub's analog
  monitor, the Blue Robotics power sense module) puts the pack voltage in cell 0 and
  UINT16_MAX in the others; above 65534 mV cell 0 holds 65534 and the rest follows in cell 1.
  A cell-measuring monitor fills one entry per cell. Either way the pack voltage is the sum of
  the entries that are not UINT16_MAX (``voltages_ext``: 0 = not used). Only battery 0, the one
  ArduSub also reports in SYS_STATUS, powers the thrusters here.
- ``SYS_STATUS.voltage_battery``: mV of the first battery; UINT16_MAX = not sent (ArduPilot
  sends 0 without a monitor).

Everything arriving over MAVLink is untrusted. :class:`BatteryJudge` takes pack voltages and
keeps :attr:`BatteryJudge.voltage`, the one the thrust bounds use: a missing, non-finite or
out-of-range sample (outside the T200 data's voltages) is ignored; one more than ``max_jump_v``
from the smoothed voltage is a glitch, unless ``confirm_samples`` samples in a row agree with it
(a real step, e.g. a monitor that settled); the first voltage of a link also needs that many.
Accepted samples are low-passed (``time_constant_s``: a sag under a thrust burst is real but
brief), and :attr:`voltage` moves only once the smoothed voltage is ``hysteresis_v`` away from it,
so the bounds are not re-computed on every sample. Each kind of rejection is logged once.
"""

from __future__ import annotations

import logging
import math
import numbers
from dataclasses import dataclass
from typing import Any

from companion.config import read_yaml
from companion.thrust.thrusters import T200Curve

__all__ = ["BatteryMonitorConfig", "BatteryJudge", "load_battery_monitor",
           "battery_status_volts", "sys_status_volts", "UINT16_MAX"]

log = logging.getLogger(__name__)

UINT16_MAX = 0xFFFF   #: MAVLink's "no value" of an unsigned 16-bit field (common.xml)
_MAX_SAMPLE_S = 1.0   # s: the most time one sample stands for in the low-pass


def _mv_to_v(mv: Any) -> float | None:
    """A uint16 mV field in V; None for 0, UINT16_MAX or anything that is not an integer."""
    if isinstance(mv, bool) or not isinstance(mv, (int, float)) or not math.isfinite(mv):
        return None
    if mv <= 0 or mv >= UINT16_MAX or mv != int(mv):
        return None
    return float(mv) / 1000.0


def battery_status_volts(msg: Any) -> float | None:
    """The pack voltage (V) of a BATTERY_STATUS of battery 0; None: another battery, or none given."""
    if getattr(msg, "id", None) != 0:
        return None
    total, seen = 0.0, False
    for field, unused in (("voltages", (UINT16_MAX,)), ("voltages_ext", (0, UINT16_MAX))):
        for mv in list(getattr(msg, field, None) or []):
            if mv in unused:
                continue
            v = _mv_to_v(mv)
            if v is None:
                return None
            total, seen = total + v, True
    return total if seen else None


def sys_status_volts(msg: Any) -> float | None:
    """SYS_STATUS.voltage_battery in V; None when not sent (0 or UINT16_MAX)."""
    return _mv_to_v(getattr(msg, "voltage_battery", None))


@dataclass(frozen=True)
class BatteryMonitorConfig:
    """``battery.monitor`` of the vehicle YAML (see the file for each field)."""

    time_constant_s: float = 5.0
    hysteresis_v: float = 0.15
    max_jump_v: float = 1.5
    confirm_samples: int = 5
    request_hz: float = 1.0
    initial_v: float = 16.0                  # battery.voltage: until the vehicle reports one
    range_v: tuple[float, float] = (10.0, 20.0)   # the T200 data's voltages


def load_battery_monitor(path: str = "vehicle/bluerov2_heavy.yaml") -> BatteryMonitorConfig:
    """Read ``battery:`` of a vehicle YAML; one-line ConfigError on a bad value."""
    root = read_yaml(path)
    curve = root.section("thrusters").path("curve", "thrusters/t200.yaml")
    lo, hi = T200Curve.voltage_range(curve)
    bat = root.section("battery")
    mon = bat.section("monitor", {})
    mon.only(["time_constant_s", "hysteresis_v", "max_jump_v", "confirm_samples", "request_hz"])
    d = BatteryMonitorConfig()
    return BatteryMonitorConfig(
        time_constant_s=mon.number("time_constant_s", 0.0, 600.0, d.time_constant_s),
        hysteresis_v=mon.number("hysteresis_v", 0.0, 2.0, d.hysteresis_v),
        max_jump_v=mon.number("max_jump_v", 0.1, 10.0, d.max_jump_v),
        confirm_samples=mon.integer("confirm_samples", 1, 100, d.confirm_samples),
        request_hz=mon.number("request_hz", 0.0, 50.0, d.request_hz),
        initial_v=bat.number("voltage", lo, hi), range_v=(lo, hi))


class BatteryJudge:
    """The battery voltage the thrust bounds follow (see the module docstring).

    :meth:`sample` takes one reported pack voltage at time ``now`` (s, the companion's clock);
    :attr:`voltage` is the judged one (``cfg.initial_v`` until a link confirms one), and
    :attr:`changes` counts its moves. :meth:`forget` starts afresh for a new link (the pack may
    have been changed meanwhile) but keeps :attr:`voltage` until the new link confirms one.
    """

    def __init__(self, cfg: BatteryMonitorConfig) -> None:
        self.cfg = cfg
        self.voltage = float(cfg.initial_v)
        self.changes = 0
        self.accepted = 0
        self.rejected: dict[str, int] = {}
        self._said: set[str] = set()
        self.forget()

    def forget(self) -> None:
        self.smoothed: float | None = None
        self._t: float | None = None
        self._cand: list[float] = []          # consecutive samples far from the smoothed voltage

    def _reject(self, kind: str, volts: Any, source: str, why: str = "") -> bool:
        """Count a rejected sample by ``kind``; the first of each kind is logged."""
        self.rejected[kind] = self.rejected.get(kind, 0) + 1
        if kind not in self._said:
            self._said.add(kind)
            log.warning("battery voltage %s from %s ignored (%s): the thrust bounds stay at %.2f V"
                        " (said once)", volts if isinstance(volts, str) else f"{volts!r} V",
                        source or "the vehicle", why or kind, self.voltage)
        return False

    def sample(self, now: float, volts: float | None, source: str = "") -> bool:
        """Judge one reported pack voltage (None: the message held none); True when
        :attr:`voltage` moved (the bounds must follow)."""
        if volts is None:
            return self._reject("missing", "none", source)
        if isinstance(volts, bool) or not isinstance(volts, numbers.Real):
            return self._reject("not a number", repr(volts), source)
        v = float(volts)
        if not math.isfinite(v):
            return self._reject("not finite", v, source)
        lo, hi = self.cfg.range_v
        if not lo <= v <= hi:
            return self._reject("out of range", v, source, f"outside the T200 data's {lo:g}-{hi:g} V")
        if self.smoothed is None or abs(v - self.smoothed) > self.cfg.max_jump_v:
            if self._cand and abs(v - sum(self._cand) / len(self._cand)) > self.cfg.max_jump_v:
                self._cand = []
            self._cand.append(v)
            if len(self._cand) < self.cfg.confirm_samples:
                if self.smoothed is not None:
                    self._reject("jump", v, source, f"more than {self.cfg.max_jump_v:g} V from the "
                                 f"smoothed {self.smoothed:.2f} V, unconfirmed")
                return False
            mean = sum(self._cand) / len(self._cand)
            if self.smoothed is None:
                self.smoothed, self._t = mean, now
                log.info("battery: %.2f V reported (%s)", mean, source or "the vehicle")
            else:
                log.warning("battery: a step to %.2f V confirmed by %d samples", mean, len(self._cand))
                self._filter(now, mean)
            self._cand = []
        else:
            self._cand = []
            self._filter(now, v)
        self.accepted += 1
        assert self.smoothed is not None
        if abs(self.smoothed - self.voltage) < self.cfg.hysteresis_v or self.smoothed == self.voltage:
            return False
        log.info("battery: %.2f V (was %.2f V): thrust bounds follow", self.smoothed, self.voltage)
        self.voltage = self.smoothed
        self.changes += 1
        return True

    def _filter(self, now: float, v: float) -> None:
        """Low-pass by time; a sample stands for at most ``_MAX_SAMPLE_S`` (after a gap in the
        stream, one sagged sample must not carry the weight of the whole gap)."""
        assert self.smoothed is not None and self._t is not None
        dt = min(max(0.0, now - self._t), _MAX_SAMPLE_S)
        self._t = max(self._t, now)
        tau = self.cfg.time_constant_s
        a = 1.0 if tau <= 0 else -math.expm1(-dt / tau)
        self.smoothed += a * (v - self.smoothed)
