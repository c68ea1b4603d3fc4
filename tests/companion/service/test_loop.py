"""Fixed-rate loop on a fake clock: no drift, overruns counted and skipped."""

import pytest

from companion.service.loop import RateLoop


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t

    def sleep(self, dt):
        assert dt > 0
        self.t += dt


def test_deadlines_do_not_drift():
    clock = FakeClock()
    starts = []

    def tick(now):
        starts.append(now)
        clock.t += 0.013          # work shorter than the period

    loop = RateLoop(0.05, tick, clock=clock, sleep=clock.sleep)
    stats = loop.run(max_ticks=200)
    assert stats.ticks == 200 and stats.overruns == 0
    assert starts[-1] - starts[0] == pytest.approx(199 * 0.05, abs=1e-9)
    assert max(stats.start_lateness) < 1e-9


def test_overrun_counted_and_skips_missed_deadlines():
    clock = FakeClock()
    starts = []

    def tick(now):
        starts.append(now)
        clock.t += 0.12 if len(starts) == 3 else 0.01

    stats = RateLoop(0.05, tick, clock=clock, sleep=clock.sleep).run(max_ticks=6)
    assert stats.overruns == 1 and stats.skipped == 2
    # tick 3 started at 0.10 and ended at 0.22; the next runs at 0.25, not at 0.15 or 0.20
    assert starts[3] - starts[0] == pytest.approx(0.25)
    assert starts[4] - starts[0] == pytest.approx(0.30)


def test_stops_when_asked():
    clock = FakeClock()
    n = []
    loop = RateLoop(0.1, lambda now: n.append(now), clock=clock, sleep=clock.sleep,
                    should_stop=lambda: len(n) >= 7)
    assert loop.run().ticks == 7
    assert RateLoop(0.1, lambda now: None, clock=clock, sleep=clock.sleep).run(max_seconds=1.0).ticks == 10


def test_resync_after_blocking_setup_is_not_an_overrun():
    clock = FakeClock()
    starts = []
    loop = None

    def tick(now):
        starts.append(now)
        if len(starts) == 2:
            clock.t += 1.3          # preflight: blocking parameter reads
            loop.resync()
        else:
            clock.t += 0.01

    loop = RateLoop(0.05, tick, clock=clock, sleep=clock.sleep)
    stats = loop.run(max_ticks=5)
    assert stats.overruns == 0
    assert starts[2] - starts[1] == pytest.approx(1.3)      # the schedule restarts after it
    assert starts[3] - starts[2] == pytest.approx(0.05)


def test_the_loop_keeps_the_last_ticks_timing_in_a_fixed_ring_oldest_first():
    clock = FakeClock()
    k = []

    def tick(now):
        k.append(now)
        clock.t += 0.001 * (len(k) % 7)      # tick n takes (n mod 7) ms

    loop = RateLoop(0.05, tick, clock=clock, sleep=clock.sleep, keep=10)
    ring = loop.stats._dur
    stats = loop.run(max_ticks=4)
    assert stats.durations.tolist() == pytest.approx([0.001, 0.002, 0.003, 0.004])
    stats = loop.run(max_ticks=25)
    assert stats.ticks == 25 and stats.durations.shape == stats.start_lateness.shape == (10,)
    assert stats.durations.tolist() == pytest.approx([0.001 * (n % 7) for n in range(16, 26)])
    assert loop.stats._dur is ring           # the same buffer all along: nothing grows
    with pytest.raises(ValueError):
        RateLoop(0.05, tick, keep=0)


def test_between_runs_a_lead_before_each_deadline_and_the_tick_still_starts_on_it():
    """The frames are handled lead(period) before each tick (companion.service.loop): between
    gets the tick's deadline, the tick still starts on the deadline, and a tick that ends
    within the lead of the next deadline leaves the frames to that tick's own poll."""
    from companion.service.loop import lead

    clock = FakeClock()
    starts, calls = [], []

    def tick(now):
        starts.append(now)
        clock.t += 0.047 if len(starts) == 3 else 0.01   # tick 3 ends 3 ms before the next

    loop = RateLoop(0.05, tick, clock=clock, sleep=clock.sleep,
                    between=lambda deadline: calls.append((clock.t, deadline)))
    stats = loop.run(max_ticks=6)
    assert lead(0.05) == pytest.approx(0.005) and lead(0.01) == pytest.approx(0.0025)
    assert stats.overruns == 0 and max(stats.start_lateness) < 1e-9
    t0 = starts[0]
    # none before the first tick (due at once) nor before the fourth (3 ms left, under the lead)
    assert [round(d - t0, 9) for _, d in calls] == [0.05, 0.1, 0.2, 0.25]
    assert all(at == pytest.approx(d - 0.005) for at, d in calls)
    assert [round(s - t0, 9) for s in starts] == [0.0, 0.05, 0.1, 0.15, 0.2, 0.25]


def test_a_sleep_passed_in_without_between_waits_once_per_tick():
    clock = FakeClock()
    waits = []

    def sleep(dt):
        waits.append(dt)
        clock.sleep(dt)

    RateLoop(0.05, lambda now: None, clock=clock, sleep=sleep).run(max_ticks=4)
    assert waits == pytest.approx([0.05] * 3)
