"""Frames handled just before the tick (companion.service.loop, Companion.between_ticks) in the
service's wall-budget mode: within the budget one message at a time, nothing lost or handled
twice, a failed read left for the tick, the mode's flags as at the tick's start."""

import time

import pytest

import companion.vehicle.link as link_module
from companion.safety.supervisor import Mode
from companion.service.loop import lead
from sitl.harness.lockstep import advance_reading, flight


class _Perf:
    """link.py's ``time`` with a perf_counter that moves only when told (each handled message)."""

    def __init__(self) -> None:
        self.t = 1000.0

    def perf_counter(self) -> float:
        return self.t

    def __getattr__(self, name):
        return getattr(time, name)


def _service_budget(f, monkeypatch) -> _Perf:
    """The lockstep companion with the service's wall budget and a controllable wall clock."""
    comp = f.companion
    monkeypatch.setattr(comp, "wall_budget", True)
    monkeypatch.setattr(comp.link, "poll_budget_s", link_module.POLL_BUDGET_S)
    perf = _Perf()
    monkeypatch.setattr(link_module, "time", perf)
    return perf


@pytest.mark.integration
def test_a_backlog_is_judged_one_message_at_a_time_within_the_budget_and_the_tick_takes_the_rest(monkeypatch):
    with flight() as f:
        f.engage()
        comp, link, period = f.companion, f.companion.link, f.period
        perf = _service_budget(f, monkeypatch)
        seqs = []
        real = comp.session.handle

        def costly(msg, now):                    # each message costs 1 ms of the budget
            if msg.get_srcComponent() == comp.cfg.target_component:
                seqs.append(msg.get_seq())
            perf.t += 0.001
            return real(msg, now)

        monkeypatch.setattr(comp.session, "handle", costly)
        advance_reading(f.emu, link, 0.2)        # a burst: 0.2 s of telemetry waits
        comp.between_ticks(f.emu.time + lead(period))
        early = len(seqs)
        assert 1 <= early <= 5                   # 4 ms of budget: 4 messages and the one over it
        comp.tick(f.emu.time)
        assert len(seqs) > 30                    # the tick handled the rest of the burst
        # the vehicle numbers its frames: consecutive, so none lost and none handled twice
        assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:])), seqs


@pytest.mark.integration
def test_no_time_left_before_the_tick_handles_nothing(monkeypatch):
    with flight() as f:
        f.engage()
        comp, link = f.companion, f.companion.link
        _service_budget(f, monkeypatch)
        advance_reading(f.emu, link, f.period)
        before = link.received
        comp.between_ticks(f.emu.time + 0.0005)  # inside the 1 ms guard
        assert link.received == before
        comp.between_ticks(f.emu.time + lead(f.period))
        assert link.received > before


@pytest.mark.integration
def test_a_failed_read_is_left_for_the_ticks_poll_to_close_the_link(monkeypatch):
    """As before frames were handled early: the link stays open until the tick's poll, which
    closes it after what came before the failure is handled."""
    with flight() as f:
        f.engage()
        comp, link = f.companion, f.companion.link
        _service_budget(f, monkeypatch)
        advance_reading(f.emu, link, f.period)
        link._rx_failed = ConnectionResetError("peer reset")
        before = link.received
        comp.between_ticks(f.emu.time + lead(f.period))
        assert link.is_open and link.received > before     # what arrived is handled, still open
        comp.tick(f.emu.time)
        assert not link.is_open


@pytest.mark.integration
def test_frames_before_the_tick_see_the_supervisors_mode(monkeypatch):
    """The gates' "engaged" flag is set from the supervisor before the frames are judged, also
    after a tick that raised before its end."""
    with flight() as f:
        f.engage()
        comp = f.companion
        comp.gates.active = comp.session.active = False     # as left by a tick that raised
        assert comp.supervisor.mode is Mode.ACTIVE
        comp.between_ticks(f.emu.time + lead(f.period))
        assert comp.gates.active and comp.session.active
