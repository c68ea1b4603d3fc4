"""The vehicle clock mapped onto the companion's (fake clocks throughout)."""

import math

import numpy as np
import pytest

from companion.estimation.vclock import VehicleClock, unwrap_us

OFF = 1234.5    # companion time when the vehicle booted


def feed(clock, t_from, t_to, rate=50.0, latency=0.003, vehicle=lambda t: t - OFF):
    """Samples measured at companion times [t_from, t_to) arriving ``latency`` later."""
    for k in range(round((t_to - t_from) * rate)):
        t = t_from + k / rate
        clock.observe(t + latency, vehicle(t))


def test_unknown_until_observed_and_after_reset():
    c = VehicleClock()
    assert not c.synced and c.age(5.0, 1.0) == math.inf and math.isnan(c.to_local(1.0))
    assert not c.implausible(5.0, 1e9)       # nothing to judge by yet
    c.observe(OFF + 2.0, 2.0)
    assert c.synced and c.offset() == pytest.approx(OFF)
    assert c.to_local(3.0) == pytest.approx(OFF + 3.0)
    assert c.age(OFF + 3.5, 3.0) == pytest.approx(0.5)
    c.reset()
    assert not c.synced and c.age(OFF + 3.5, 3.0) == math.inf


@pytest.mark.parametrize("stall", [5.0, 60.0])
def test_a_backlog_after_a_stall_is_old(stall):
    c = VehicleClock()
    feed(c, OFF, OFF + 20.0)
    # the companion stops for `stall` s; the vehicle keeps stamping; all of it is read at once
    now = OFF + 20.0 + stall
    stamps = np.arange(20.0, 20.0 + stall, 0.02)
    for v in stamps:
        c.observe(now, v)
    # the first backlog sample, measured `stall` s ago, is that old: the estimate errs by the
    # best latency seen (3 ms) plus at most max_rise * stall
    assert c.age(now, stamps[0]) == pytest.approx(stall, abs=0.003 + c.max_rise * (stall + 0.05))
    assert c.offset() - (OFF + 0.003) <= c.max_rise * (stall + 0.05)


def test_a_hard_window_would_forget_but_this_does_not():
    c = VehicleClock()
    feed(c, OFF, OFF + 5.0)
    before = c.offset()
    # 100 s with samples that all arrive 0.7 s late (a flood): the offset barely moves
    feed(c, OFF + 5.0, OFF + 105.0, latency=0.7)
    assert c.offset() - before <= c.max_rise * 101.0
    assert c.age(OFF + 105.0 + 0.7, 105.0) > 0.55     # late telemetry is judged late


@pytest.mark.parametrize("ppm", [100.0, -100.0])
def test_clock_drift_is_followed(ppm):
    rng = np.random.default_rng(1)
    c = VehicleClock()
    rate = 1.0 + ppm * 1e-6      # vehicle seconds per companion second
    worst, ahead = 0.0, -math.inf
    for k in range(20 * 1000):           # 1000 s at 20 Hz: 0.1 s of accumulated drift
        t = OFF + k / 20.0
        lat = float(rng.uniform(0.002, 0.020))
        v = (t - OFF) * rate
        ahead = max(ahead, c.ahead(t + lat, v))
        c.observe(t + lat, v)
        worst = max(worst, abs(c.age(t + lat, v) - lat))
    assert worst < 0.02           # ages right within the latency jitter, after 0.1 s of drift
    assert ahead < c.ahead_tolerance


def test_timesync_is_preferred_while_recent():
    c = VehicleClock(timesync_valid=10.0)
    # telemetry comes with a constant 80 ms delay: arrivals alone cannot see it
    feed(c, OFF, OFF + 5.0, latency=0.080)
    now = OFF + 5.0
    assert c.age(now, 5.0 - 0.08) == pytest.approx(0.0, abs=1e-3)
    # TIMESYNC: the vehicle read its clock (tc1) half a 4 ms round trip before `now`
    assert c.on_timesync(now, now - 0.002 - OFF, 0.004)
    assert c.timesync_active(now)
    assert c.age(now, 5.0 - 0.08) == pytest.approx(0.08, abs=3e-3)
    # stale TIMESYNC: back to the arrivals' bound
    feed(c, OFF + 5.0, OFF + 16.0, latency=0.080)
    assert not c.timesync_active()
    assert c.age(OFF + 16.0, 16.0 - 0.08) == pytest.approx(0.0, abs=2e-3)


def test_timesync_cannot_make_telemetry_younger_and_bad_answers_are_ignored():
    c = VehicleClock()
    feed(c, OFF, OFF + 2.0)
    now = OFF + 2.0
    bound = c.offset()
    # an answer claiming the vehicle is 1 s behind: no sample arrives before it is sent
    assert c.on_timesync(now, now - OFF - 1.0, 0.002)
    assert c.offset() == pytest.approx(bound)
    for rtt in (-0.1, 5.0, math.nan):
        assert not c.on_timesync(now, 1.0, rtt)
    assert not c.on_timesync(now, -1.0, 0.01)


def test_stamps_ahead_of_their_arrival_are_implausible():
    c = VehicleClock()
    feed(c, OFF, OFF + 2.0)
    now = OFF + 2.0
    assert not c.implausible(now, 2.0 - 0.01)
    assert not c.implausible(now, 2.0 + 0.05)      # within the tolerance (the bound's own error)
    assert c.implausible(now, 2.0 + 9.0)           # the +9 s teleport stamp
    assert c.ahead(now, 2.0 + 9.0) == pytest.approx(9.0, abs=0.01)


def test_a_vehicle_clock_that_slips_is_followed_with_timesync_not_without():
    """A loaded SITL skips 0.2 s of its own time: every later sample arrives 0.2 s 'later' on the
    companion's clock. With TIMESYNC (which sees the slip) the ages are back to the link's latency
    within the recent window; from arrivals alone the bound rises only slowly (conservative)."""
    for with_timesync in (True, False):
        c = VehicleClock()
        latency, slip = 0.02, 0.2
        t = 0.0
        for k in range(400):                      # 20 s at 20 Hz, the slip at 10 s
            t = k * 0.05
            v = t - latency - (slip if t >= 10.0 else 0.0)
            c.observe(t, v)
            if with_timesync and k % 20 == 0:     # 1 Hz, 10 ms each way
                c.on_timesync(t, t - 0.01 - (slip if t >= 10.0 else 0.0), 0.02)
        age = c.age(t, t - latency - slip)
        if with_timesync:
            assert age == pytest.approx(latency, abs=0.015)
        else:
            assert age > slip - 0.02                  # still judged old: safe, slow to forgive


def test_unwrap_us_follows_the_32_bit_microsecond_wrap():
    """SERVO_OUTPUT_RAW.time_usec is micros() cast to 32 bits: it wraps every 4294.967296 s."""
    wrap = 2**32 * 1e-6
    assert unwrap_us(1_500_000, 1.52) == pytest.approx(1.5)
    assert unwrap_us(1_000, wrap + 0.01) == pytest.approx(wrap + 0.001)        # just after a wrap
    assert unwrap_us(2**32 - 10_000, wrap + 0.01) == pytest.approx(wrap - 0.01)  # just before it
    assert unwrap_us(5_000_000, 3 * wrap + 5.2) == pytest.approx(3 * wrap + 5.0)
    assert unwrap_us(2**32 + 7, 0.0) == pytest.approx(7e-6)                    # out of range: mod
    assert math.isnan(unwrap_us(1, math.nan))


def test_the_recent_minimum_is_the_window_minimum_at_every_step():
    """The sliding minimum (O(1) a call: offset() is asked ~11 times a tick, and the min over a
    2 s window of 100 samples a second was 30 % of the tick's MAVLink-in time) gives what the
    minimum over the window's samples gives, with TIMESYNC above every arrival."""
    rng = np.random.default_rng(4)
    c = VehicleClock()
    seen = []
    for k in range(2000):
        now = 100.0 + 0.01 * k
        vehicle_s = now - (5.0 + 0.02 * rng.random() + (0.05 if k % 97 == 0 else 0.0))
        c.observe(now, vehicle_s)
        assert c.on_timesync(now, now - 99.0, 0.0)     # a TIMESYNC offset (99 s) above every arrival
        seen.append((now, now - vehicle_s))
        window = [d for t, d in seen if t >= now - c.recent_window]
        assert c.offset(now) == min(window)
