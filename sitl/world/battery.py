"""The emulated vehicle's battery: a pack that drains with the current its thrusters draw.

A deliberately simple model (Thevenin with no RC branch), per physics step ``dt``::

    I      = hotel_current_a + sum_i I_T200(V, pwm_i)          (A; T200 data, current_a column)
    charge = charge - I dt / (3600 capacity_ah)                (state of charge, 0..1)
    V_oc   = empty_v + charge (full_v - empty_v)               (open-circuit voltage, linear)
    V      = V_oc - internal_resistance_ohm I                  (terminal voltage: sags under load)

``I_T200(V, pwm)`` is Blue Robotics' published current of one T200 at that pulse width,
interpolated at the terminal voltage of the previous step (one 2.5 ms step of delay breaks the
algebraic loop between current and voltage). The terminal voltage is what the emulator reports
(SYS_STATUS, BATTERY_STATUS) and what its thrusters get: the truth plant takes the T200 thrust
curve at :meth:`Battery.thrust_voltage`, the terminal voltage clamped to the published 10-20 V
and rounded to ``VOLTAGE_STEP`` (so that a few curves serve a whole dive). Real packs have a
curved discharge (flat in the middle, a knee near empty) and a recovery after a load; neither is
modelled. Parameters: ``battery:`` of config/sitl.yaml.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.thrust.thrusters import T200Curve

__all__ = ["BatteryModel", "Battery", "VOLTAGE_STEP"]

VOLTAGE_STEP = 0.01   #: V: the thrust curve is taken at the terminal voltage rounded to this


@dataclass(frozen=True)
class BatteryModel:
    """``battery:`` of config/sitl.yaml (see the file for each field)."""

    full_v: float = 16.8
    empty_v: float = 13.0
    capacity_ah: float = 18.0
    internal_resistance_ohm: float = 0.02
    hotel_current_a: float = 1.0
    charge: float = 1.0

    def __post_init__(self) -> None:
        if not (self.empty_v < self.full_v and self.capacity_ah > 0 and self.internal_resistance_ohm >= 0
                and self.hotel_current_a >= 0 and 0.0 <= self.charge <= 1.0):
            raise ValueError(f"BatteryModel {self!r}: needs empty_v < full_v, capacity_ah > 0, "
                             f"resistance and hotel current >= 0, charge in [0, 1]")


class Battery:
    """The pack's state (see the module docstring): :attr:`charge`, :attr:`current` (A),
    :attr:`voltage` (terminal, V) and :attr:`consumed_ah`."""

    def __init__(self, model: BatteryModel, curve_path: str) -> None:
        self.model = model
        self.curve_path = curve_path
        self.range_v = T200Curve.voltage_range(curve_path)
        self.charge = float(model.charge)
        self.consumed_ah = 0.0
        self.current = float(model.hotel_current_a)
        self.voltage = self.open_circuit() - model.internal_resistance_ohm * self.current
        self._curves: dict[float, T200Curve] = {}

    def open_circuit(self) -> float:
        m = self.model
        return m.empty_v + self.charge * (m.full_v - m.empty_v)

    def thrust_voltage(self) -> float:
        """The voltage of the thrust (and current) curve now: the terminal voltage, clamped to
        the published range and rounded to :data:`VOLTAGE_STEP`."""
        lo, hi = self.range_v
        v = min(max(self.voltage, lo), hi)
        return min(max(round(v / VOLTAGE_STEP) * VOLTAGE_STEP, lo), hi)

    def curve(self) -> T200Curve:
        """The T200 curve at :meth:`thrust_voltage` (cached per voltage step)."""
        v = self.thrust_voltage()
        c = self._curves.get(v)
        if c is None:
            if len(self._curves) > 256:
                self._curves.clear()
            c = self._curves[v] = T200Curve.load(v, self.curve_path)
        return c

    def step(self, dt: float, pwm: Any) -> float:
        """Advance ``dt`` s with thrusters at pulses ``pwm`` (us; 0 = no pulse, no current);
        returns the new terminal voltage."""
        p = np.asarray(pwm, dtype=float)
        amps = self.curve().current(p) * (p > 0.0)
        m = self.model
        self.current = m.hotel_current_a + float(np.sum(amps))
        used = self.current * dt / 3600.0
        self.consumed_ah += used
        self.charge = max(0.0, self.charge - used / m.capacity_ah)
        self.voltage = self.open_circuit() - m.internal_resistance_ohm * self.current
        if not math.isfinite(self.voltage):      # cannot happen with finite inputs
            raise ValueError(f"battery: non-finite voltage from pwm {pwm!r}")
        return self.voltage
