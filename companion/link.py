"""The MAVLink link to ArduSub (pymavlink): heartbeat, parameters, message rates, RC overrides.

MAVLink 2 always (override channels 9-18 exist only there), source system 255 by default
(ArduSub obeys overrides only from ``SYSID_MYGCS``). The link knows nothing of the controller:
it moves plain numbers in and out. Every PWM that leaves through :meth:`Link.send_motor_pwm`
is clamped to [1100, 1900].
"""

from __future__ import annotations

import logging
import math
import os
import re
import time
from typing import Any, Callable, Iterable

os.environ.setdefault("MAVLINK20", "1")   # must precede the pymavlink import: MAVLink 2 framing

from pymavlink import mavutil  # noqa: E402

from companion.signing import (SigningKey, apply_signing, describe, load_key,  # noqa: E402
                               refresh_timestamp, refused_counts)

__all__ = ["Link", "LinkError", "parse_endpoint", "PWM_MIN", "PWM_MAX", "PWM_NEUTRAL",
           "CHAN_IGNORE_HIGH", "CHAN_RELEASE_HIGH"]

log = logging.getLogger(__name__)

PWM_MIN, PWM_MAX, PWM_NEUTRAL = 1100, 1900, 1500
UINT16_MAX = 65535
CHAN_IGNORE_LOW = UINT16_MAX      #: chan1-8: UINT16_MAX = ignore, 0 = release
CHAN_IGNORE_HIGH = 0              #: chan9-18: 0 or UINT16_MAX = ignore
CHAN_RELEASE_HIGH = UINT16_MAX - 1  #: chan9-18: UINT16_MAX - 1 = release to RC

_ENDPOINT = re.compile(r"^(tcp|tcpin|udp|udpin|udpout):([A-Za-z0-9_.\-]+|\[[0-9a-fA-F:]+\]):(\d{1,5})$")
_SERIAL = re.compile(r"^(/dev/[A-Za-z0-9_./\-]+|COM\d+)(,\d+)?$")


class LinkError(RuntimeError):
    """A link problem phrased as one line (bad connection string, vehicle not answering)."""


def parse_endpoint(url: str) -> str:
    """Validate a pymavlink connection string; return it unchanged or raise :class:`LinkError`."""
    m = _ENDPOINT.match(url)
    if m:
        port = int(m.group(3))
        if not 1 <= port <= 65535:
            raise LinkError(f"connection '{url}': port must be in [1, 65535]")
        return url
    if _SERIAL.match(url):
        return url
    raise LinkError(
        f"connection '{url}': must be tcp:HOST:PORT, udpin:HOST:PORT, udpout:HOST:PORT or a serial "
        "device such as /dev/ttyACM0,115200 (e.g. tcp:127.0.0.1:5777 on BlueOS, tcp:127.0.0.1:5760 for rov-sitl)")


def _peer_closed() -> None:
    raise ConnectionError("the vehicle closed the connection")


class Link:
    """One MAVLink connection to one vehicle (target system/component), non-blocking polling."""

    def __init__(self, url: str, *, source_system: int = 255, source_component: int = 191,
                 target_system: int = 1, target_component: int = 1,
                 heartbeat_period: float = 1.0, clock: Callable[[], float] = time.monotonic,
                 signing_key: SigningKey | str | os.PathLike[str] | None = None) -> None:
        self.url = parse_endpoint(url)
        if not 1 <= source_system <= 255:
            raise LinkError(f"--source-system {source_system}: must be in [1, 255]")
        self.source_system = source_system
        self.source_component = source_component
        self.target_system = target_system
        self.target_component = target_component
        self.heartbeat_period = heartbeat_period
        self.clock = clock
        self.conn: Any = None
        self._last_hb_sent = -math.inf
        self.sent_heartbeats = 0
        self.last_vehicle_heartbeat = -math.inf
        self.vehicle_heartbeat: Any = None
        self.params: dict[str, float] = {}
        self.keepalive: Callable[[], None] | None = None
        self.bad_frames = 0
        self.foreign = 0
        self.received = 0
        # MAVLink 2 signing (companion.signing): a key file or a loaded key; None = off
        self.signing_key: SigningKey | None = (
            None if signing_key is None else
            signing_key if isinstance(signing_key, SigningKey) else load_key(signing_key))
        self._refused_before = (0, 0)     # refused by signing on connections now closed

    # -- connection ------------------------------------------------------------------------
    def open(self) -> None:
        self.close()
        try:
            self.conn = mavutil.mavlink_connection(
                self.url, source_system=self.source_system, source_component=self.source_component,
                dialect="ardupilotmega", autoreconnect=False, robust_parsing=True, retries=0)
        except Exception as exc:  # pymavlink raises plain Exceptions/OSErrors for every failure
            self.conn = None
            raise LinkError(f"connection '{self.url}': cannot open: {exc}") from None
        if hasattr(self.conn, "handle_eof"):
            # pymavlink's TCP class prints and carries on at EOF; make it a link error instead
            self.conn.handle_eof = _peer_closed
            self.conn.handle_disconnect = _peer_closed
        self.conn.WIRE_PROTOCOL_VERSION = "2.0"
        if hasattr(self.conn, "mav") and hasattr(self.conn.mav, "WIRE_PROTOCOL_VERSION"):
            self.conn.mav.WIRE_PROTOCOL_VERSION = "2.0"
        if self.signing_key is not None:
            apply_signing(self.conn.mav, self.signing_key)
        self._last_hb_sent = -math.inf
        self.last_vehicle_heartbeat = -math.inf
        log.info("link: opened %s as system %d component %d, signing %s", self.url,
                 self.source_system, self.source_component, describe(self.signing_key))

    @property
    def refused(self) -> tuple[int, int]:
        """Frames refused by signing so far: (unsigned, wrongly signed or replayed)."""
        u, b = self._refused_before
        if self.conn is not None and self.signing_key is not None:
            cu, cb = refused_counts(self.conn.mav)
            u, b = u + cu, b + cb
        return u, b

    def close(self) -> None:
        if self.conn is not None:
            self._refused_before = self.refused
            try:
                self.conn.close()
            except Exception:  # closing a dead socket must not mask the original problem
                pass
        self.conn = None

    @property
    def is_open(self) -> bool:
        return self.conn is not None

    @property
    def vehicle_armed(self) -> bool:
        """Armed, as the vehicle's last HEARTBEAT says (False before any)."""
        hb = self.vehicle_heartbeat
        return bool(hb is not None and hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def vehicle_mode(self) -> int | None:
        """ArduSub's custom_mode from the vehicle's last HEARTBEAT (None before any)."""
        hb = self.vehicle_heartbeat
        return None if hb is None else int(hb.custom_mode)

    def heartbeat_age(self, now: float | None = None) -> float:
        return (self.clock() if now is None else now) - self.last_vehicle_heartbeat

    # -- receive ---------------------------------------------------------------------------
    def poll(self, max_messages: int = 200) -> list[Any]:
        """All messages waiting now (from the target vehicle only), without blocking."""
        out: list[Any] = []
        if self.conn is None:
            return out
        for _ in range(max_messages):
            try:
                msg = self.conn.recv_match(blocking=False)
            except (OSError, ConnectionError) as exc:
                log.warning("link: receive failed: %s", exc)
                self.close()
                break
            except Exception as exc:  # a parser bug on hostile bytes must not kill the loop
                self.bad_frames += 1
                log.warning("link: malformed MAVLink dropped: %s", exc)
                continue
            if msg is None:
                break
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                if not str(getattr(msg, "reason", "")).startswith("Invalid signature"):
                    self.bad_frames += 1     # refused by signing: counted in ``refused``
                continue
            if msg.get_srcSystem() != self.target_system or (
                    self.target_component and msg.get_srcComponent() != self.target_component):
                self.foreign += 1            # another system, or another component of it
                continue
            self.received += 1
            if mtype == "HEARTBEAT" and msg.get_srcComponent() == self.target_component:
                if msg.type == mavutil.mavlink.MAV_TYPE_GCS:
                    continue
                self.last_vehicle_heartbeat = self.clock()
                self.vehicle_heartbeat = msg
            elif mtype == "PARAM_VALUE":
                name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode()
                self.params[name.rstrip("\x00")] = float(msg.param_value)
            out.append(msg)
        return out

    # -- send ------------------------------------------------------------------------------
    def _send(self, fn: str, *args: Any) -> bool:
        if self.conn is None:
            return False
        try:
            getattr(self.conn.mav, fn)(*args)
            return True
        except (OSError, ConnectionError) as exc:
            log.warning("link: send failed: %s", exc)
            self.close()
            return False

    def heartbeat_if_due(self, now: float | None = None) -> None:
        now = self.clock() if now is None else now
        if now - self._last_hb_sent >= self.heartbeat_period:
            self._last_hb_sent = now
            if self.signing_key is not None and self.conn is not None:
                refresh_timestamp(self.conn.mav)
            if self._send("heartbeat_send", mavutil.mavlink.MAV_TYPE_GCS,
                          mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavutil.mavlink.MAV_STATE_ACTIVE):
                self.sent_heartbeats += 1

    def set_message_interval(self, msg_id: int, rate_hz: float) -> None:
        interval = -1 if rate_hz <= 0 else int(1e6 / rate_hz)
        self._send("command_long_send", self.target_system, self.target_component,
                   mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval, 0, 0, 0, 0, 0)

    def request_param(self, name: str) -> None:
        self._send("param_request_read_send", self.target_system, self.target_component,
                   name.encode(), -1)

    def set_param(self, name: str, value: float) -> None:
        self.params.pop(name, None)
        self._send("param_set_send", self.target_system, self.target_component, name.encode(),
                   float(value), mavutil.mavlink.MAV_PARAM_TYPE_REAL32)

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self._send("command_long_send", self.target_system, self.target_component, cmd, 0, *p)

    def send_motor_pwm(self, channel_pwm: dict[int, int]) -> bool:
        """RC_CHANNELS_OVERRIDE with ``{channel (1..18): pwm}``; other channels ignored.

        Every value is clamped to [1100, 1900]; a non-finite value becomes neutral.
        """
        chans = [CHAN_IGNORE_LOW] * 8 + [CHAN_IGNORE_HIGH] * 10
        for ch, value in channel_pwm.items():
            v = float(value)
            v = PWM_NEUTRAL if not math.isfinite(v) else min(max(v, PWM_MIN), PWM_MAX)
            chans[ch - 1] = int(round(v))
        return self._send("rc_channels_override_send", self.target_system, self.target_component, *chans)

    def release_channels(self, channels: Iterable[int]) -> bool:
        """Hand the given channels back to RC (0 on 1-8, UINT16_MAX-1 on 9-18)."""
        chans = [CHAN_IGNORE_LOW] * 8 + [CHAN_IGNORE_HIGH] * 10
        for ch in channels:
            chans[ch - 1] = 0 if ch <= 8 else CHAN_RELEASE_HIGH
        return self._send("rc_channels_override_send", self.target_system, self.target_component, *chans)

    # -- blocking helpers (PREFLIGHT only, never in ACTIVE) --------------------------------
    def wait(self, predicate: Callable[[], bool], timeout: float,
             on_message: Callable[[Any], None] | None = None) -> bool:
        """Poll (and heartbeat) until ``predicate()`` or ``timeout`` wall-clock seconds.

        The deadline is on the monotonic wall clock, not the injected one: a lockstep clock that
        stands still must not make a wait endless.
        """
        deadline = time.monotonic() + timeout
        while True:
            for msg in self.poll():
                if on_message is not None:
                    on_message(msg)
            self.heartbeat_if_due()
            if self.keepalive is not None:
                self.keepalive()        # e.g. the systemd watchdog: blocked here, not hung
            if predicate():
                return True
            if time.monotonic() >= deadline or self.conn is None:
                return False
            time.sleep(0.002)  # pacing of a real-time poll loop, not test synchronisation

    def read_params(self, names: Iterable[str], timeout: float = 3.0, retries: int = 3,
                    on_message: Callable[[Any], None] | None = None,
                    any_of: Iterable[str] = ()) -> dict[str, float]:
        """Read ``names`` (all needed) and ``any_of`` (one of them is enough, e.g. the 4.5 and
        4.7 names of one parameter) with PARAM_REQUEST_READ; returns those that answered."""
        names, alternatives = list(names), list(any_of)

        def complete() -> bool:
            return all(n in self.params for n in names) and (
                not alternatives or any(n in self.params for n in alternatives))

        for _ in range(retries):
            if complete():
                break
            for n in names + alternatives:
                if n not in self.params:
                    self.request_param(n)
            self.wait(complete, timeout / retries, on_message)
        return {n: self.params[n] for n in names + alternatives if n in self.params}

    def write_params(self, values: dict[str, float], timeout: float = 3.0, retries: int = 3,
                     on_message: Callable[[Any], None] | None = None) -> bool:
        """PARAM_SET each value and verify it with the PARAM_VALUE echo; True if all verified."""
        for _ in range(retries):
            pending = {n: v for n, v in values.items() if self.params.get(n) != float(v)}
            if not pending:
                return True
            for n, v in pending.items():
                self.set_param(n, v)
            self.wait(lambda: all(self.params.get(n) == float(v) for n, v in values.items()),
                      timeout / retries, on_message)
        return all(self.params.get(n) == float(v) for n, v in values.items())
