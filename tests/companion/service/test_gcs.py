"""What the topside sees of the companion (companion.service.gcs): NAMED_VALUE_FLOAT at 4 Hz and
STATUSTEXT on every engage, release (with its cause), engage refusal and dead thruster."""

from types import SimpleNamespace

import numpy as np
import pytest

from companion.safety.causes import Cause
from companion.safety.supervisor import Mode
from companion.service.flight import TickReport
from companion.service.gcs import NAMES, STATE_CODES, VALUES_HZ, GcsReport
from companion.service.settings import load_companion_config, with_settings
from sitl.harness.lockstep import flight

GUIDED, MANUAL = 4, 19


class RecordingLink:
    def __init__(self):
        self.values, self.texts = [], []

    def send_named_float(self, name, value):
        assert len(name) <= 10
        self.values.append((name, value))
        return True

    def send_statustext(self, severity, text):
        self.texts.append((severity, text))
        return True


def fake_companion():
    return SimpleNamespace(
        supervisor=SimpleNamespace(refused="", release_kind=None, release_cause=""),
        counters=SimpleNamespace(releases={}), health=SimpleNamespace(failures=[]),
        gates=SimpleNamespace(has_position=True), cfg=load_companion_config("companion.yaml"))


def result(sigma, solve_ms=1.5):
    z = np.zeros(6)
    return SimpleNamespace(sigma_hat=np.asarray(sigma, float), solved=True, solve_ms=solve_ms, tau=z)


def test_the_values_go_at_4_hz_and_the_error_only_against_a_reference():
    link, comp = RecordingLink(), fake_companion()
    gcs = GcsReport(link)
    x = np.zeros(12)
    for k in range(40):                                          # 2 s at 20 Hz
        rep = TickReport(k * 0.05, Mode.ACTIVE, x=x, x_ref=x + np.r_[0.3, 0.4, np.zeros(10)],
                         result=result([1.0, -7.5, 2.0, 0, 0, 0]))
        gcs.update(rep.now, comp, rep)
    names = [n for n, _ in link.values]
    for name in NAMES:
        assert names.count(name) == pytest.approx(2.0 * VALUES_HZ, abs=1), name
    last = dict(link.values[-4:])
    assert last == {"ROV_ERR": pytest.approx(0.5), "ROV_SOLVE": 1.5, "ROV_STATE": STATE_CODES[Mode.ACTIVE],
                    "ROV_SIGMA": 7.5}
    link.values.clear()
    gcs.update(10.0, comp, TickReport(10.0, Mode.STANDBY, x=x))       # no reference: no error sent
    assert dict(link.values) == {"ROV_SOLVE": 1.5, "ROV_STATE": 2.0, "ROV_SIGMA": 0.0}


def test_a_message_on_engage_release_refusal_and_dead_thruster_once_each():
    link, comp = RecordingLink(), fake_companion()
    gcs = GcsReport(link)
    sup = comp.supervisor

    def tick(t, mode):
        gcs.update(t, comp, TickReport(t, mode))

    sup.refused = "mission: sine climbs 10.0 m from 12.0 m"
    tick(0.0, Mode.STANDBY)
    tick(0.05, Mode.STANDBY)                                       # the same refusal: said once
    sup.refused = ""
    tick(0.1, Mode.ACTIVE)
    tick(0.15, Mode.ACTIVE)
    comp.health.failures.append(SimpleNamespace(message=lambda: "thruster 5 failed (dead or stuck)"))
    tick(0.2, Mode.ACTIVE)
    sup.release_kind, sup.release_cause = Cause.OPERATOR_RELEASE, "released from the web page"
    comp.counters.releases = {"released from the web page": 1}
    tick(0.25, Mode.RELEASING)
    sup.release_kind, sup.release_cause = Cause.STALE_TELEMETRY, "stale telemetry"
    comp.counters.releases = {"released from the web page": 1, "stale telemetry": 1}
    tick(0.3, Mode.RELEASING)
    assert link.texts == [
        (4, "companion: engage refused: mission: sine climbs 10.0 m from 12.0 m"),
        (5, "companion: engaged: sine (relative), thrusters + L1"),
        (2, "companion: thruster 5 failed (dead or stuck)"),
        (5, "companion: released: released from the web page"),
        (4, "companion: released: stale telemetry")]


@pytest.mark.integration
def test_the_topside_sees_the_refusal_the_engage_the_values_and_the_release():
    """Against the emulator: what the companion sends reaches the topside (255/190) through the
    vehicle's routing. The sine does not fit above max_depth 12.6 m (refused); the mission is
    changed to a hold as the page would, and a fresh GUIDED engages."""
    with flight(max_depth=12.6) as f:
        got = []

        def pump():
            while (m := f.topside.conn.recv_match(blocking=False)) is not None:
                # texts as the vehicle's onboard computer (1/191: QGC shows only its vehicle's
                # texts), the values as the companion's own system (255/191)
                source = {"STATUSTEXT": (1, 191), "NAMED_VALUE_FLOAT": (255, 191)}.get(m.get_type())
                if source == (m.get_srcSystem(), m.get_srcComponent()):
                    got.append((f.emu.time, m))

        def texts():
            """The texts as a GCS shows them: the chunks of one nonzero ``id`` joined in order."""
            out, parts = [], {}
            for _, m in got:
                if m.get_type() != "STATUSTEXT":
                    continue
                if not m.id:
                    out.append(m.text)
                    continue
                parts.setdefault(m.id, {})[m.chunk_seq] = m.text
                if len(m.text) < 50:             # the last chunk of that id
                    out.append("".join(t for _, t in sorted(parts.pop(m.id).items())))
            # texts cut at the chunk limit end on a full chunk
            return out + ["".join(t for _, t in sorted(p.items())) for p in parts.values()]

        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.gcs.set_mode(GUIDED)
        f.step(int(1.0 / f.period))
        assert f.companion.supervisor.mode is Mode.STANDBY
        f.companion.apply_config(with_settings(f.companion.cfg, {"mission.trajectory": "hold"}))
        f.gcs.set_mode(MANUAL)
        # the companion has seen MANUAL and is ready (STANDBY's 1 Hz heartbeat may first show the
        # old GUIDED: an engage on it is released as a pilot mode change once MANUAL shows)
        f.run_until(lambda r: r.mode is Mode.STANDBY and f.companion.vehicle_mode == MANUAL
                    and not f.companion.release.active, 5.0)
        f.step(2)
        f.gcs.set_mode(GUIDED)
        f.run_until(lambda r: r.mode is Mode.ACTIVE and r.x_ref is not None, 5.0)
        t_active = f.emu.time
        for _ in range(int(3.0 / f.period)):
            f.step()
            pump()
        f.companion.web.request_release("test")
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        for _ in range(40):                 # the last frames through the emulator's thread
            f.step()
            pump()
            if any("released" in t for t in texts()):
                break
        values = [(t, m.name, m.value) for t, m in got if m.get_type() == "NAMED_VALUE_FLOAT"]
        for name in NAMES:
            n = sum(1 for t, nm, _ in values if nm == name and t_active + 0.5 <= t <= t_active + 2.5)
            assert n >= 2 * 2.0, (name, n)                      # >= 2 Hz over 2 s while engaged
        assert any(t.startswith("companion: engage refused: mission:") for t in texts()), texts()
        assert "companion: engaged: hold (relative), thrusters + L1" in texts()
        assert "companion: released: released from the web page" in texts()
