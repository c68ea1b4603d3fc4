"""The MAVLink link to ArduSub (pymavlink): heartbeat, parameters, message rates, RC overrides.

MAVLink 2 always (override channels 9-18 exist only there), source system 255 by default
(ArduSub obeys overrides only from ``SYSID_MYGCS``). The link knows nothing of the controller:
it moves plain numbers in and out. Every PWM that leaves through :meth:`Link.send_motor_pwm`
is clamped to [1100, 1900].

Everything that arrives is untrusted:

- **Receiving** (:meth:`Link.poll`) drains the socket every call, within a time budget: the
  frames are cut from the byte stream by their header, and only those of the target
  system/component are decoded (CRC, signing) by pymavlink; the others are counted in
  ``foreign`` from their header alone (about 0.4 us a frame against 10-14 us for a pymavlink
  decode, measured on the development machine), except HEARTBEATs of type GCS, which are decoded
  and recorded in ``gcs_heartbeats``. ``drained`` says whether the socket was emptied,
  ``backlog_frames`` estimates what is left when the budget ran out.
- **Parameters**: a PARAM_VALUE is adopted into ``params`` only as the answer to a
  PARAM_REQUEST_READ or PARAM_SET of that name sent within ``param_window_s``
  (:data:`PARAM_WINDOW_S`), with a sane ``param_count`` (constant on one link) and
  ``param_index`` (65535, i.e. -1, as ArduPilot sends for by-name reads and PARAM_SET echoes,
  or the index this name always had). Others are kept apart in ``unsolicited``: ArduPilot
  sends PARAM_VALUE to every link when anyone sets a parameter, so an unsolicited
  SERVOn_FUNCTION is a warning sign to verify by reading it back. :class:`ParamWrite` confirms a
  write only by read-back: the echo must match, then a PARAM_REQUEST_READ sent after it must be
  answered with the same value. Without signing, a forger with the vehicle's system id who
  answers inside the window still wins; signing (companion.vehicle.signing) is what stops that.
- **TIMESYNC** (:meth:`Link.timesync_if_due`): tc1 = 0, ts1 = the link's clock in ns; an answer
  counts only from the target, with tc1 != 0 and a ts1 sent in the last
  :data:`TIMESYNC_MAX_AGE_S`. ArduPilot (GCS_MAVLINK::handle_timesync) answers with tc1 = the
  time it received the request, ``AP_HAL::micros64() * 1000`` ns since boot: ``rtt_s``,
  ``rtt_median_s`` and ``timesync_samples`` (companion time, vehicle seconds, rtt) map the
  vehicle's clock. The round trip ends when the answer *arrived*, not when it was handled: see
  below.

Arrival stamps. Every chunk of bytes read is stamped with the link's clock at the read, and a
frame takes the stamp of the read that brought its last byte. :meth:`poll` reads at the tick;
between ticks, :func:`sleep_reading` (the service loop's wait, companion.service.loop) blocks in
select() on the sockets of the links opened in its thread and reads each chunk as it arrives
(:meth:`Link.receive`: bytes only, decoded at the next poll within its budget), so a TIMESYNC
round trip is what the link took, to a few ms, not rounded up to the 50 ms tick (measured before
this: 100/150/250/300 ms at 35/70/105/143 ms each way, from the emulator both in lockstep and
through the fault proxy in real time). The lockstep harness (sitl.harness.lockstep) does the
same on simulated time: it advances one physics step at a time and calls :meth:`Link.receive`
after each. TIMESYNC uses the stamp, and ATTITUDE, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW and
RC_CHANNELS are kept with it in :attr:`Link.stamped` (the link's delay from the vehicle's own stamps,
companion.estimation.linkdelay); the other messages are timed by the poll that hands them on
(the service acts on them at the tick).
"""

from __future__ import annotations

import fcntl
import logging
import math
import os
import re
import selectors
import socket
import statistics
import struct
import termios
import threading
import time
import weakref
from collections import deque
from typing import Any, Callable, Iterable

os.environ.setdefault("MAVLINK20", "1")   # must precede the pymavlink import: MAVLink 2 framing

from pymavlink import mavutil  # noqa: E402

from companion.vehicle.ardusub import PWM_MAX, PWM_MIN, PWM_NEUTRAL, SCRIPT_PWM_SCALE
from companion.vehicle.signing import (SigningKey, apply_signing, describe, load_key,  # noqa: E402
                               refresh_timestamp, refused_counts)

__all__ = ["Link", "LinkError", "ParamWrite", "parse_endpoint", "sleep_reading", "MAV_SEVERITY",
           "CHAN_IGNORE_HIGH", "CHAN_RELEASE_HIGH", "POLL_BUDGET_S", "PARAM_WINDOW_S",
           "PARAM_RETRY_S", "TIMESYNC_PERIOD_S", "RECEIVE_KEEP"]

log = logging.getLogger(__name__)

#: what a muted link (the service's quiet mode: the topside is lost and the companion has
#: released) does not send. HEARTBEAT as the GCS refreshes ArduSub's GCS failsafe, and
#: RC_CHANNELS_OVERRIDE its pilot-input failsafe; a COMMAND_LONG could change its mode or arming
#: while its own failsafe acts; STATUSTEXT and NAMED_VALUE_FLOAT speak to a topside that is
#: gone. Parameter reads and writes, TIMESYNC and the mission protocol still go out: none of
#: them refreshes a failsafe, and a release's restore of the motor functions must still land
#: and be confirmed (without it ArduSub's own failsafe cannot drive the motors, and once the
#: link is back ArduPilot's routing only forwards the topside's heartbeat to a link that has
#: spoken, so a link that said nothing never heard it again).
MUTED_SENDS = frozenset({"heartbeat_send", "rc_channels_override_send", "command_long_send",
                         "statustext_send", "named_value_float_send", "set_actuator_control_target_send"})

UINT16_MAX = 65535
CHAN_IGNORE_LOW = UINT16_MAX      #: chan1-8: UINT16_MAX = ignore, 0 = release
CHAN_IGNORE_HIGH = 0              #: chan9-18: 0 or UINT16_MAX = ignore
CHAN_RELEASE_HIGH = UINT16_MAX - 1  #: chan9-18: UINT16_MAX - 1 = release to RC


def safe_pwm(value: float) -> int:
    """A PWM the companion may send: clamped to [PWM_MIN, PWM_MAX], neutral when not finite."""
    v = float(value)
    return PWM_NEUTRAL if not math.isfinite(v) else int(round(min(max(v, PWM_MIN), PWM_MAX)))


#: time one :meth:`Link.poll` may spend: 10 % of the default 20 Hz tick. A pymavlink decode
#: costs 10-14 us a frame on the development machine (a few times more on a Raspberry Pi 4): the
#: ~150 frames/s the vehicle sends cost well under 1 ms a tick, a 20 000 frames/s flood of
#: foreign frames (~0.4 us each, header only) about 0.5 ms.
POLL_BUDGET_S = 0.005
MIN_FRAMES_PER_POLL = 32          #: handled per poll whatever the budget: progress under load
READ_CHUNK = 16384                #: bytes per socket read
#: bytes :meth:`Link.receive` may hold for the next poll: beyond them it reads nothing more (the
#: socket keeps the rest). A 50 ms tick of the vehicle's ~150 frames/s is ~0.3 kB, of a
#: 20 000 frames/s flood ~30 kB.
RECEIVE_KEEP = 1 << 18
#: a PARAM_VALUE is an answer if a PARAM_REQUEST_READ or PARAM_SET of its name left within this
#: many seconds (several round trips of a slow telemetry link; requests are re-sent every
#: PARAM_RETRY_S while unanswered, which keeps the window open while a write is pending)
PARAM_WINDOW_S = 2.0
#: :class:`ParamWrite` re-sends a PARAM_SET or PARAM_REQUEST_READ after this long without an
#: answer (ArduPilot answers within a main-loop cycle or two; at least 2.5 measured round trips)
PARAM_RETRY_S = 0.4
PARAM_INDEX_UNKNOWN = 65535       #: param_index -1 on the wire: ArduPilot's by-name reads and set echoes
PARAM_COUNT_VOTES = 3             #: agreeing answers that make a changed param_count the new one
UNSOLICITED_KEEP = 64
TIMESYNC_PERIOD_S = 1.0
TIMESYNC_MAX_AGE_S = 10.0         #: a ts1 older than this is forgotten (an answer to it is refused)
TIMESYNC_MEDIAN_OF = 9
TIMESYNC_KEEP = 64
#: messages whose vehicle stamp is kept with their arrival stamp in :attr:`Link.stamped`
STAMPED_TYPES = frozenset({"ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW", "RC_CHANNELS"})
STAMPED_KEEP = 1024               #: ~8 s of the shipped 50 + 50 + 10 + 20 Hz
GCS_PEERS_KEEP = 32               #: GCS peers remembered (the oldest forgotten first)
STATUSTEXT_CHUNKS = 4             #: a STATUSTEXT longer than 50 characters: at most this many chunks

#: MAV_SEVERITY by name, for callers that do not import pymavlink (STATUSTEXT)
MAV_SEVERITY = {"EMERGENCY": 0, "ALERT": 1, "CRITICAL": 2, "ERROR": 3, "WARNING": 4, "NOTICE": 5,
                "INFO": 6, "DEBUG": 7}

_MAGIC_V1, _MAGIC_V2 = 0xFE, 0xFD
_HEARTBEAT_ID = 0
_MAV_TYPE_GCS = 6


def _f32(v: float) -> float:
    """``v`` as the float32 that PARAM_SET / PARAM_VALUE carry (inf if out of range)."""
    try:
        return struct.unpack("<f", struct.pack("<f", float(v)))[0]
    except (OverflowError, struct.error):
        return math.copysign(math.inf, float(v))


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


#: the open links; :func:`sleep_reading` reads those opened in its own thread
_OPEN: "weakref.WeakSet[Link]" = weakref.WeakSet()
_OPEN_LOCK = threading.Lock()


def sleep_reading(seconds: float) -> None:
    """``time.sleep(seconds)`` that reads, as their bytes arrive, the open links of this thread.

    Blocks in select() on the links opened by the calling thread (:attr:`Link.wants_receive`)
    until ``seconds`` of monotonic time have passed; each link that becomes readable is read at
    once (:meth:`Link.receive`), its bytes stamped with that link's clock. Decoding waits for
    the next :meth:`Link.poll`, within its budget. With no such link it is ``time.sleep``.
    Links of other threads are never touched (their owner polls them).
    """
    deadline = time.monotonic() + max(float(seconds), 0.0)
    me = threading.get_ident()
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return
        with _OPEN_LOCK:
            links = [ln for ln in _OPEN if ln._owner == me and ln.wants_receive]
        if not links:
            time.sleep(remaining)
            return
        with selectors.DefaultSelector() as sel:
            for ln in links:
                fd = ln.fileno()
                if fd is not None:
                    try:
                        sel.register(fd, selectors.EVENT_READ, ln)
                    except (KeyError, ValueError, OSError):   # shared or dead fd: poll reads it
                        continue
            if not sel.get_map():
                time.sleep(remaining)
                return
            ready = sel.select(remaining)
        for key, _ in ready:
            key.data.receive()


class Link:
    """One MAVLink connection to one vehicle (target system/component), non-blocking polling."""

    def __init__(self, url: str, *, source_system: int = 255, source_component: int = 191,
                 target_system: int = 1, target_component: int = 1,
                 heartbeat_period: float = 1.0, clock: Callable[[], float] = time.monotonic,
                 signing_key: SigningKey | str | os.PathLike[str] | None = None,
                 poll_budget_s: float = POLL_BUDGET_S, param_window_s: float = PARAM_WINDOW_S,
                 timesync_period: float = TIMESYNC_PERIOD_S) -> None:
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
        self.muted = False                # True: the service's quiet mode (MUTED_SENDS)
        self.bad_frames = 0
        self.foreign = 0
        self.received = 0
        # receiving: the byte stream is cut into frames here (see poll)
        self.poll_budget_s = poll_budget_s
        self.drained = True               # the last poll emptied the socket
        self.backlog_frames = 0           # estimate of the frames the last poll left waiting
        self.last_poll_frames = 0
        self.last_poll_s = 0.0
        self._rx = bytearray()
        self._rx_pos = 0
        self._rx_base = 0                 # stream offset of _rx[0] (bytes read on this connection)
        #: (stream offset just after a read's last byte, the link's clock at that read), oldest first
        self._rx_stamps: deque[tuple[int, float]] = deque()
        self._rx_failed: BaseException | None = None   # a read between ticks failed: close at poll
        self._arrived = -math.inf         # the arrival stamp of the frame being handled
        #: (arrival stamp, message) of the vehicle's time-stamped telemetry (STAMPED_TYPES), oldest
        #: first, for whoever judges the link's delay (companion.estimation.linkdelay); drained there
        self.stamped: deque[tuple[float, Any]] = deque(maxlen=STAMPED_KEEP)
        self._owner = threading.get_ident()   # the thread whose sleep_reading reads this link
        self._frame_bytes = 30.0          # running mean frame length, for backlog_frames
        self._peer_parser: Any = None     # decodes foreign GCS heartbeats (no signing state)
        #: last HEARTBEAT time of each GCS peer (MAV_TYPE_GCS) other than this link itself
        self.gcs_heartbeats: dict[tuple[int, int], float] = {}
        # parameters (see the module docstring)
        self.param_window_s = param_window_s
        self.param_count: int | None = None
        self.param_rejected = 0           # answers refused for their count/index/value
        self.unsolicited: deque[tuple[float, str, float]] = deque(maxlen=UNSOLICITED_KEEP)
        self.unsolicited_count = 0
        self.on_unsolicited: Callable[[float, str, float], None] | None = None
        #: called with (time, name, value) for every answer adopted into ``params``
        self.on_param: Callable[[float, str, float], None] | None = None
        self.overrides_sent = 0           # RC_CHANNELS_OVERRIDE frames with PWM handed to the socket
        self.last_override: dict[int, int] = {}   # ... the last one's {channel: us}, as clamped
        self.param_seq = 0                # number of the last adopted answer (never reset)
        #: adopted answers, oldest first: (seq, time, name, value); ParamWrite reads it
        self.param_log: deque[tuple[int, float, str, float]] = deque(maxlen=256)
        self._param_requested: dict[str, float] = {}
        self._param_index: dict[str, int] = {}
        self._index_name: dict[int, str] = {}
        self._count_votes = (0, 0)        # (changed param_count seen, how many times in a row)
        # TIMESYNC
        self.timesync_period = timesync_period
        self._last_ts_sent = -math.inf
        self._ts_pending: dict[int, float] = {}
        self.rtt_s: float | None = None
        self._rtts: deque[float] = deque(maxlen=TIMESYNC_MEDIAN_OF)
        #: (companion time of the answer, vehicle time of the exchange in s, rtt in s)
        self.timesync_samples: deque[tuple[float, float, float]] = deque(maxlen=TIMESYNC_KEEP)
        self.on_timesync: Callable[[float, float, float], None] | None = None
        self.timesync_rejected = 0
        # MAVLink 2 signing (companion.vehicle.signing): a key file or a loaded key; None = off
        self.signing_key: SigningKey | None = (
            None if signing_key is None else
            signing_key if isinstance(signing_key, SigningKey) else load_key(signing_key))
        self._refused_before = (0, 0)     # refused by signing on connections now closed
        self._opened_at = -math.inf       # when the connection opened (NAMED_VALUE_FLOAT's time_boot_ms)
        self._statustext_id = 0           # the last id of a chunked STATUSTEXT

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
        self._opened_at = self.clock()
        self._reset_receive_state()
        self._owner = threading.get_ident()
        with _OPEN_LOCK:
            _OPEN.add(self)
        log.info("opened %s as system %d component %d, signing %s", self.url,
                 self.source_system, self.source_component, describe(self.signing_key))

    def _reset_receive_state(self) -> None:
        """A new connection: no partial frame, and what was learnt of parameters and time
        belongs to the old one (``param_seq`` keeps counting)."""
        self._rx = bytearray()
        self._rx_pos = 0
        self._rx_base = 0
        self._rx_stamps.clear()
        self._rx_failed = None
        self.drained, self.backlog_frames = True, 0
        self.params.clear()
        self.param_count = None
        self._param_requested.clear()
        self._param_index.clear()
        self._index_name.clear()
        self._count_votes = (0, 0)
        self.param_log.clear()
        self._last_ts_sent = -math.inf
        self._ts_pending.clear()
        self.rtt_s = None
        self._rtts.clear()
        self.stamped.clear()

    @property
    def refused(self) -> tuple[int, int]:
        """Frames refused by signing so far: (unsigned, wrongly signed or replayed)."""
        u, b = self._refused_before
        if self.conn is not None and self.signing_key is not None:
            cu, cb = refused_counts(self.conn.mav)
            u, b = u + cu, b + cb
        return u, b

    def close(self) -> None:
        with _OPEN_LOCK:
            _OPEN.discard(self)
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

    @property
    def vehicle_in_failsafe(self) -> bool:
        """The vehicle's last HEARTBEAT says a failsafe of its own is on (system_status CRITICAL
        or EMERGENCY: ArduSub sets it while any failsafe is triggered)."""
        hb = self.vehicle_heartbeat
        return bool(hb is not None and int(hb.system_status) in (mavutil.mavlink.MAV_STATE_CRITICAL,
                                                                  mavutil.mavlink.MAV_STATE_EMERGENCY))

    def heartbeat_age(self, now: float | None = None) -> float:
        return (self.clock() if now is None else now) - self.last_vehicle_heartbeat

    # -- receive ---------------------------------------------------------------------------
    def poll(self, budget_s: float | None = None, *, read: bool = True,
             min_frames: int = MIN_FRAMES_PER_POLL, handle: Callable[[Any], None] | None = None,
             close: bool = True) -> list[Any]:
        """Messages from the target vehicle waiting now, oldest first, without blocking.

        ``read`` False: only what :meth:`receive` has already read is handled, nothing more is
        read from the socket (a lockstep harness that reads after every simulated step, so that
        what the emulator's thread wrote between two steps is read at a simulated time, not at
        whatever moment of wall time the tick polled).

        Guarantees: reads until the socket is empty (``drained`` True) unless ``budget_s``
        (default ``poll_budget_s``) of wall time is spent first (``drained`` False,
        ``backlog_frames`` an estimate of what waits; it is handled by the next call). At least
        ``min_frames`` (:data:`MIN_FRAMES_PER_POLL`) frames are handled per call: progress
        under load (0 before a tick, where the tick's deadline comes first). With ``handle``
        each message goes to it as soon as it is decoded, inside the budget (nothing is
        returned): what the budget leaves stays undecoded for the next call. ``close`` False:
        a read that failed since the last poll is left for the next poll to act on (the link
        stays open until then). Frames of other systems or
        components are never decoded (counted in ``foreign``), except GCS HEARTBEATs
        (``gcs_heartbeats``); PARAM_VALUE and TIMESYNC answers are checked as the module
        docstring says. A broken connection closes the link; a frame that breaks the parser is
        counted in ``bad_frames``.
        """
        out: list[Any] = []
        self.last_poll_frames = 0
        if self.conn is None:
            self.drained, self.backlog_frames = True, 0
            return out
        t0 = time.perf_counter()
        deadline = t0 + (self.poll_budget_s if budget_s is None else budget_s)
        now = self.clock()
        drained = False
        while True:
            if not self._handle_buffered(out, now, deadline, min_frames, handle) or self.conn is None:
                break           # budget spent, or the link closed while handling a frame
            data = self._read() if read or (self._rx_failed is not None and close) else b""
            if data is None:    # closed
                break
            if not data:
                drained = True
                break
            self._append(data, now)
        consumed = self._rx_base + self._rx_pos
        while self._rx_stamps and self._rx_stamps[0][0] <= consumed:
            self._rx_stamps.popleft()          # reads whose bytes are all handled
        self.drained = drained
        self.backlog_frames = 0 if drained else self._estimate_backlog()
        self.last_poll_s = time.perf_counter() - t0
        return out

    def _read(self) -> bytes | None:
        """What the connection has now (b"" if nothing), None if it broke (then closed; a failure
        met by :meth:`receive` closes it here, once what came before it is handled)."""
        exc = self._rx_failed
        if exc is None:
            try:
                data = self.conn.recv(READ_CHUNK)
            except (OSError, ConnectionError) as e:
                exc = e
        if exc is not None:
            log.warning("receive failed: %s", exc)
            self.close()
            return None
        return bytes(data) if data else b""

    def _append(self, data: bytes, at: float) -> None:
        """Bytes read at ``at`` (the link's clock) into the receive buffer, stamped."""
        if self._rx_pos:
            del self._rx[:self._rx_pos]
            self._rx_base += self._rx_pos
            self._rx_pos = 0
        self._rx += data
        self._rx_stamps.append((self._rx_base + len(self._rx), at))

    def _arrival(self, end: int, default: float) -> float:
        """When the byte before buffer index ``end`` was read (frames come in order, so the
        stamps of reads that ended before it are dropped)."""
        stamps, pos = self._rx_stamps, self._rx_base + end
        while stamps and stamps[0][0] < pos:
            stamps.popleft()
        return stamps[0][1] if stamps else default

    # -- receive between ticks -------------------------------------------------------------
    def fileno(self) -> int | None:
        """The connection's file descriptor for select() (None: closed, or not selectable)."""
        fd = getattr(self.conn, "fd", None) if self.conn is not None else None
        return fd if isinstance(fd, int) and fd >= 0 else None

    @property
    def wants_receive(self) -> bool:
        """Open, selectable, no read failed since the last poll, and under :data:`RECEIVE_KEEP`
        bytes waiting for it: :func:`sleep_reading` should wait on this link."""
        return (self.conn is not None and self._rx_failed is None and self.fileno() is not None
                and len(self._rx) - self._rx_pos < RECEIVE_KEEP)

    def receive(self, now: float | None = None) -> int:
        """Read what the connection has now into the receive buffer, stamped ``now`` (default
        the link's clock), without decoding: the next :meth:`poll` handles it. Returns the bytes
        read. Never blocks, never closes: a failed read is kept and closes the link at the next
        poll, after what arrived before it is handled. Reads nothing while :attr:`wants_receive`
        is False (over :data:`RECEIVE_KEEP` bytes wait)."""
        if not self.wants_receive:
            return 0
        now = self.clock() if now is None else now
        got = 0
        while len(self._rx) - self._rx_pos < RECEIVE_KEEP:
            try:
                data = self.conn.recv(READ_CHUNK)
            except (OSError, ConnectionError) as exc:
                self._rx_failed = exc
                break
            if not data:
                break
            self._append(bytes(data), now)
            got += len(data)
        return got

    def _estimate_backlog(self) -> int:
        waiting = len(self._rx) - self._rx_pos
        port = getattr(self.conn, "port", None)
        try:
            if isinstance(port, socket.socket):
                buf = bytearray(4)
                fcntl.ioctl(port.fileno(), termios.FIONREAD, buf)
                waiting += int.from_bytes(buf, "little", signed=True)
            elif port is not None and hasattr(port, "in_waiting"):
                waiting += int(port.in_waiting)
        except (OSError, ValueError):
            pass
        return max(1, int(waiting / self._frame_bytes))

    def _handle_buffered(self, out: list[Any], now: float, deadline: float, min_frames: int,
                         handle: Callable[[Any], None] | None) -> bool:
        """Handle the complete frames in the receive buffer (:meth:`poll`'s ``min_frames`` and
        ``handle``); False if the budget ran out."""
        buf, i, n = self._rx, self._rx_pos, len(self._rx)
        ts, tc = self.target_system, self.target_component
        try:
            while i < n:
                if self.last_poll_frames >= min_frames and time.perf_counter() > deadline:
                    return False
                magic = buf[i]
                if magic == _MAGIC_V2:
                    if n - i < 10:
                        break
                    length = buf[i + 1] + (25 if buf[i + 2] & 1 else 12)   # signature: 13 more
                    if n - i < length:
                        break
                    sysid, compid, msgid = buf[i + 5], buf[i + 6], buf[i + 7] | buf[i + 8] << 8 | buf[i + 9] << 16
                    payload = i + 10
                elif magic == _MAGIC_V1:
                    if n - i < 6:
                        break
                    length = buf[i + 1] + 8
                    if n - i < length:
                        break
                    sysid, compid, msgid = buf[i + 3], buf[i + 4], buf[i + 5]
                    payload = i + 6
                else:           # junk up to the next magic byte (pymavlink: one "Bad prefix")
                    a, b = buf.find(b"\xfd", i), buf.find(b"\xfe", i)
                    nxt = min(x for x in (a, b, n) if x >= 0)
                    self.bad_frames += 1
                    i = nxt
                    continue
                self.last_poll_frames += 1
                self._frame_bytes += (length - self._frame_bytes) * 0.05
                start, i = i, i + length
                if sysid == ts and (not tc or compid == tc):
                    msg = self._decode(bytes(buf[start:i]))
                    if msg is not None and (msg.get_srcSystem() != ts or (tc and msg.get_srcComponent() != tc)):
                        self.bad_frames += 1     # the parser returned other bytes than this header's
                        msg = None
                    if msg is not None:
                        self._arrived = self._arrival(i, now)
                        self._accept(msg, now, out)
                        if handle is not None and out:   # (raising: finally below)
                            for m in out:
                                handle(m)
                            out.clear()
                        if self.conn is None:
                            return True
                    continue
                self.foreign += 1   # another system, or another component of it
                if msgid == _HEARTBEAT_ID and buf[start + 1] > 4 and buf[payload + 4] == _MAV_TYPE_GCS:
                    self._gcs_heartbeat(bytes(buf[start:i]), now)
        finally:
            self._rx_pos = i
        return True

    def _decode(self, frame: bytes) -> Any:
        """One frame of the target through pymavlink (CRC, signing); None if refused."""
        mav = self.conn.mav
        try:
            msg = mav.parse_char(frame)
        except Exception as exc:  # a parser bug on hostile bytes must not kill the loop
            self.bad_frames += 1
            log.warning("malformed MAVLink dropped: %s", exc)
            msg = None
        if mav.buf_len() or msg is None:
            # the frame was cut exactly as pymavlink cuts it, so nothing may stay behind
            mav.buf, mav.buf_index = bytearray(), 0
            mav.expected_length = 8
        if msg is None:
            return None
        if msg.get_type() == "BAD_DATA":
            if not str(getattr(msg, "reason", "")).startswith("Invalid signature"):
                self.bad_frames += 1     # refused by signing: counted in ``refused``
            return None
        return msg

    def _gcs_heartbeat(self, frame: bytes, now: float) -> None:
        """A foreign frame that looks like a GCS HEARTBEAT: decode it (CRC) and remember its source."""
        if self._peer_parser is None:
            self._peer_parser = type(self.conn.mav)(None)
            self._peer_parser.robust_parsing = True
        p = self._peer_parser
        try:
            msg = p.parse_char(frame)
        except Exception:  # hostile bytes: just not a heartbeat
            msg = None
        p.buf, p.buf_index, p.expected_length = bytearray(), 0, 8
        if msg is None or msg.get_type() != "HEARTBEAT" or msg.type != mavutil.mavlink.MAV_TYPE_GCS:
            return
        self._note_gcs(msg.get_srcSystem(), msg.get_srcComponent(), now)

    def _note_gcs(self, sysid: int, compid: int, now: float) -> None:
        key = (sysid, compid)
        if key == (self.source_system, self.source_component):
            return                       # our own heartbeat, echoed by a router
        if key not in self.gcs_heartbeats and len(self.gcs_heartbeats) >= GCS_PEERS_KEEP:
            del self.gcs_heartbeats[min(self.gcs_heartbeats, key=self.gcs_heartbeats.__getitem__)]
        if key not in self.gcs_heartbeats:
            log.info("GCS heartbeat from %d/%d", sysid, compid)
        self.gcs_heartbeats[key] = now

    def _accept(self, msg: Any, now: float, out: list[Any]) -> None:
        """One message of the target, handled at ``now`` (the poll); it arrived at
        ``self._arrived`` (its read's stamp)."""
        self.received += 1
        mtype = msg.get_type()
        if mtype == "HEARTBEAT":
            if msg.type == mavutil.mavlink.MAV_TYPE_GCS:
                self._note_gcs(msg.get_srcSystem(), msg.get_srcComponent(), now)
                return
            if msg.get_srcComponent() == self.target_component:
                self.last_vehicle_heartbeat = now
                self.vehicle_heartbeat = msg
        elif mtype == "PARAM_VALUE":
            self._on_param_value(msg, now)
        elif mtype == "TIMESYNC":
            self._on_timesync(msg, self._arrived)
        elif mtype in STAMPED_TYPES and msg.get_srcComponent() == self.target_component:
            self.stamped.append((self._arrived, msg))
        out.append(msg)

    # -- parameters and time, as received ----------------------------------------------------
    def _on_param_value(self, msg: Any, now: float) -> None:
        raw = msg.param_id
        name = (raw if isinstance(raw, str) else bytes(raw).decode("ascii", "replace")).rstrip("\x00")
        value = float(msg.param_value)
        if not (0 < len(name) <= 16 and name.isascii() and name.isprintable()):
            self.param_rejected += 1
            return
        if now - self._param_requested.get(name, -math.inf) > self.param_window_s:
            self.unsolicited.append((now, name, value))
            self.unsolicited_count += 1
            log.debug("unsolicited PARAM_VALUE %s = %g kept apart", name, value)
            if self.on_unsolicited is not None:
                self.on_unsolicited(now, name, value)
            return
        why = self._param_meta_problem(name, int(msg.param_count), int(msg.param_index))
        if why is None and not math.isfinite(value):
            why = "a value that is not a number (ArduPilot: no such parameter)"
        if why is not None:
            self.param_rejected += 1
            log.warning("PARAM_VALUE %s refused: %s", name, why)
            return
        self.params[name] = value
        self.param_seq += 1
        self.param_log.append((self.param_seq, now, name, value))
        if self.on_param is not None:
            self.on_param(now, name, value)

    def _param_meta_problem(self, name: str, count: int, index: int) -> str | None:
        """Why an answer's param_count / param_index cannot be the vehicle's (None: sane).

        param_count is learnt from the first answer and must stay; a different count seen in
        :data:`PARAM_COUNT_VOTES` answers in a row becomes the new one (ArduPilot recounts when a
        parameter enables a group), and forgets the indexes. param_index is 65535 (unknown) or
        below param_count, the index this name always had, and no other name's.
        """
        if not 0 < count < PARAM_INDEX_UNKNOWN:
            return f"param_count {count}"
        if self.param_count is None:
            self.param_count = count
        elif count != self.param_count:
            seen, votes = self._count_votes
            votes = votes + 1 if seen == count else 1
            self._count_votes = (count, votes)
            if votes < PARAM_COUNT_VOTES:
                return f"param_count {count}, this link's is {self.param_count}"
            log.warning("the vehicle now counts %d parameters (was %d)", count, self.param_count)
            self.param_count = count
            self._param_index.clear()
            self._index_name.clear()
        self._count_votes = (0, 0)
        if index == PARAM_INDEX_UNKNOWN:
            return None
        if index >= self.param_count:
            return f"param_index {index} of {self.param_count}"
        known = self._param_index.get(name)
        if known is not None and known != index:
            return f"param_index {index}, it was {known}"
        owner = self._index_name.get(index)
        if owner is not None and owner != name:
            return f"param_index {index} is {owner}'s"
        self._param_index[name] = index
        self._index_name[index] = name
        return None

    def _on_timesync(self, msg: Any, now: float) -> None:
        """An answer that arrived at ``now`` (its arrival stamp, see the module docstring)."""
        if int(msg.tc1) == 0:
            return                       # the vehicle's own request: not ours to measure
        for ts1, sent in list(self._ts_pending.items()):
            if now - sent > TIMESYNC_MAX_AGE_S:
                del self._ts_pending[ts1]
        sent = self._ts_pending.pop(int(msg.ts1), None)
        rtt = None if sent is None else now - sent
        if rtt is None or not 0.0 <= rtt <= TIMESYNC_MAX_AGE_S or int(msg.tc1) < 0:
            self.timesync_rejected += 1
            return
        vehicle_s = int(msg.tc1) * 1e-9
        self.rtt_s = rtt
        self._rtts.append(rtt)
        self.timesync_samples.append((now, vehicle_s, rtt))
        if self.on_timesync is not None:
            self.on_timesync(now, vehicle_s, rtt)

    @property
    def rtt_median_s(self) -> float | None:
        """Median of the last :data:`TIMESYNC_MEDIAN_OF` round trips (None before any)."""
        return statistics.median(self._rtts) if self._rtts else None

    def param_requested_at(self, name: str) -> float:
        """When a request for ``name`` last left (-inf: never on this link)."""
        return self._param_requested.get(name, -math.inf)

    # -- send ------------------------------------------------------------------------------
    def _send(self, fn: str, *args: Any) -> bool:
        if self.conn is None or (self.muted and fn in MUTED_SENDS):
            return False
        try:
            getattr(self.conn.mav, fn)(*args)
            return True
        except (OSError, ConnectionError) as exc:
            log.warning("send failed: %s", exc)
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

    def timesync_if_due(self, now: float | None = None) -> bool:
        """TIMESYNC request once per ``timesync_period`` (due by ``now``); True if sent.

        tc1 = 0 and ts1 = the link's clock *as the request leaves*, in ns: a tick's ``now`` is
        when the tick began, and what it did before this call (the poll's telemetry, several ms
        with the Kalman filter) is not the link's (rov-companion at 35 ms each way through the
        fault proxy: 85 ms timed from the tick's start, 75 ms at the proxy)."""
        now = self.clock() if now is None else now
        if now - self._last_ts_sent < self.timesync_period:
            return False
        self._last_ts_sent = now
        sent = self.clock()
        ts1 = round(sent * 1e9)
        while ts1 in self._ts_pending or ts1 == 0:
            ts1 += 1
        if not self._send("timesync_send", 0, ts1):
            return False
        self._ts_pending[ts1] = sent
        while len(self._ts_pending) > 2 * TIMESYNC_MAX_AGE_S / max(self.timesync_period, 0.1) + 2:
            del self._ts_pending[next(iter(self._ts_pending))]
        return True

    def set_message_interval(self, msg: int | str, rate_hz: float) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL for a message, by its id or its name ("ATTITUDE")."""
        msg_id = getattr(mavutil.mavlink, f"MAVLINK_MSG_ID_{msg}") if isinstance(msg, str) else int(msg)
        interval = -1 if rate_hz <= 0 else int(1e6 / rate_hz)
        self._send("command_long_send", self.target_system, self.target_component,
                   mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, interval, 0, 0, 0, 0, 0)

    def request_param(self, name: str) -> bool:
        """PARAM_REQUEST_READ by name; opens the answer window of ``name``. True if sent."""
        self._param_requested[name] = self.clock()
        return self._send("param_request_read_send", self.target_system, self.target_component,
                          name.encode(), -1)

    def set_param(self, name: str, value: float) -> bool:
        """PARAM_SET (REAL32); the value is unknown until an answer. True if sent."""
        self.params.pop(name, None)
        self._param_requested[name] = self.clock()
        return self._send("param_set_send", self.target_system, self.target_component, name.encode(),
                          float(value), mavutil.mavlink.MAV_PARAM_TYPE_REAL32)

    def command(self, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self._send("command_long_send", self.target_system, self.target_component, cmd, 0, *p)

    def set_mode(self, custom_mode: int) -> None:
        """Ask ArduSub for a mode: MAV_CMD_DO_SET_MODE with the custom mode (ArduSub answers
        COMMAND_ACK; its heartbeat confirms the switch)."""
        self.command(mavutil.mavlink.MAV_CMD_DO_SET_MODE,
                     mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode)

    def send_motor_pwm(self, channel_pwm: dict[int, int]) -> bool:
        """RC_CHANNELS_OVERRIDE with ``{channel (1..18): pwm}``; other channels ignored.

        Every value is clamped to [1100, 1900]; a non-finite value becomes neutral.
        """
        chans = [CHAN_IGNORE_LOW] * 8 + [CHAN_IGNORE_HIGH] * 10
        sent: dict[int, int] = {}
        for ch, value in channel_pwm.items():
            chans[ch - 1] = sent[ch] = safe_pwm(value)
        ok = self._send("rc_channels_override_send", self.target_system, self.target_component, *chans)
        if ok:
            self.overrides_sent += 1
            self.last_override = sent
        return ok

    def send_script_pwm(self, motor_pwm: Iterable[float]) -> bool:
        """The eight thrusters' PWM for the output script (companion/vehicle/lua/rov_output.lua):
        SET_ACTUATOR_CONTROL_TARGET with ``controls[m - 1] = (pwm_m - 1500) / 400``, then an
        RC_CHANNELS_OVERRIDE that ignores every channel, which only keeps ArduSub's pilot-input
        timer fresh as the passthrough's overrides do (companion.safety.topside stops both).

        Every value is clamped to [1100, 1900]; a non-finite value becomes neutral. Counted in
        :attr:`overrides_sent`, and :attr:`last_override` maps motor m to channel 8 + m as the
        passthrough does (the output and delay watches compare SERVO_OUTPUT_RAW with it)."""
        sent: dict[int, int] = {}
        for m, value in enumerate(motor_pwm, start=1):
            sent[8 + m] = safe_pwm(value)
        if len(sent) != 8:
            raise ValueError(f"expected 8 motor PWMs, got {len(sent)}")
        controls = [(sent[8 + m] - PWM_NEUTRAL) / SCRIPT_PWM_SCALE for m in range(1, 9)]
        usec = int(max(0.0, self.clock() - self._opened_at) * 1e6) if math.isfinite(self._opened_at) else 0
        ok = self._send("set_actuator_control_target_send", usec, 0, self.target_system,
                        self.target_component, controls)
        if ok:
            self.overrides_sent += 1
            self.last_override = sent
            self._send("rc_channels_override_send", self.target_system, self.target_component,
                       *([CHAN_IGNORE_LOW] * 8 + [CHAN_IGNORE_HIGH] * 10))
        return ok

    def send_statustext(self, severity: int, text: str) -> bool:
        """STATUSTEXT (MAV_SEVERITY ``severity``, 0 emergency .. 7 debug) for the pilot: what
        QGroundControl and Cockpit show as a message (``companion: engaged``, ``waypoint 3/7
        reached``). Text over 50 characters goes in chunks of 50 with one nonzero ``id`` (MAVLink
        2), at most :data:`STATUSTEXT_CHUNKS` of them. True if all were sent.

        Sent as a component of the *vehicle's* system (system ``target_system``, component
        ``source_component``, MAV_COMP_ID_ONBOARD_COMPUTER by default), not as system 255:
        QGroundControl shows the texts of its vehicle's components and drops those of other
        systems (seen on ArduSub 4.7 SITL), and ArduSub forwards a message without a target to its
        other links. Only these frames' source system changes; the link goes on as ``source_system``."""
        if not 0 <= severity <= 7:
            raise ValueError(f"STATUSTEXT severity {severity}: must be 0 (emergency) to 7 (debug)")
        if self.conn is None or self.muted:      # said as the GCS's companion: not while quiet
            return False
        data = "".join(ch if ch.isprintable() else "?" for ch in text).encode("utf-8", "replace")
        chunks = [data[i:i + 50] for i in range(0, len(data), 50)][:STATUSTEXT_CHUNKS] or [b""]
        if len(chunks) > 1 and len(chunks[-1]) == 50:
            # a chunked text ends at the first chunk holding a NUL (QGroundControl's
            # StatusTextHandler completes it there; without one it waits for its timeout)
            chunks.append(b"")
        mav = self.conn.mav
        before = mav.srcSystem
        mav.srcSystem = self.target_system
        try:
            if len(chunks) == 1:
                return self._send("statustext_send", severity, chunks[0], 0, 0)
            self._statustext_id = self._statustext_id % 65535 + 1
            return all([self._send("statustext_send", severity, c, self._statustext_id, k)
                        for k, c in enumerate(chunks)])
        finally:
            mav.srcSystem = before

    def send_named_float(self, name: str, value: float) -> bool:
        """NAMED_VALUE_FLOAT ``name`` (1-10 ASCII characters) = ``value``, stamped with the
        milliseconds since the link opened: a plottable variable in Cockpit's data lake."""
        if not 0 < len(name) <= 10 or not name.isascii() or not name.isprintable():
            raise ValueError(f"NAMED_VALUE_FLOAT name {name!r}: 1 to 10 printable ASCII characters")
        ms = int((self.clock() - self._opened_at) * 1e3) & 0xFFFFFFFF if math.isfinite(self._opened_at) else 0
        return self._send("named_value_float_send", ms, name.encode(), float(value))

    def release_channels(self, channels: Iterable[int]) -> bool:
        """Hand the given channels back to RC (0 on 1-8, UINT16_MAX-1 on 9-18)."""
        chans = [CHAN_IGNORE_LOW] * 8 + [CHAN_IGNORE_HIGH] * 10
        for ch in channels:
            chans[ch - 1] = 0 if ch <= 8 else CHAN_RELEASE_HIGH
        return self._send("rc_channels_override_send", self.target_system, self.target_component, *chans)

    # -- missions, one-off messages and texts (companion.vehicle.mission_download) ---------
    def request_mission_list(self, mission_type: int = mavutil.mavlink.MAV_MISSION_TYPE_MISSION) -> bool:
        """MISSION_REQUEST_LIST: the vehicle answers MISSION_COUNT (or MISSION_ACK DENIED during
        an upload). True if sent."""
        return self._send("mission_request_list_send", self.target_system, self.target_component,
                          mission_type)

    def request_mission_item(self, seq: int,
                             mission_type: int = mavutil.mavlink.MAV_MISSION_TYPE_MISSION) -> bool:
        """MISSION_REQUEST_INT for item ``seq``: answered with MISSION_ITEM_INT. True if sent."""
        return self._send("mission_request_int_send", self.target_system, self.target_component,
                          int(seq), mission_type)

    def ack_mission(self, result: int = mavutil.mavlink.MAV_MISSION_ACCEPTED,
                    mission_type: int = mavutil.mavlink.MAV_MISSION_TYPE_MISSION) -> bool:
        """MISSION_ACK: the end of a download, as a GCS sends it. True if sent."""
        return self._send("mission_ack_send", self.target_system, self.target_component, result,
                          mission_type)

    def request_message(self, name: str) -> bool:
        """MAV_CMD_REQUEST_MESSAGE for one message by name ("GPS_GLOBAL_ORIGIN"). True if sent."""
        msg_id = getattr(mavutil.mavlink, f"MAVLINK_MSG_ID_{name}")
        return self._send("command_long_send", self.target_system, self.target_component,
                          mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE, 0, msg_id, 0, 0, 0, 0, 0, 0)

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
        for msg in self.poll():          # what already waits predates the requests: unsolicited
            if on_message is not None:
                on_message(msg)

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

    def write_params(self, values: dict[str, float], timeout: float = 3.0,
                     on_message: Callable[[Any], None] | None = None,
                     retry_s: float = PARAM_RETRY_S) -> bool:
        """PARAM_SET each value and confirm it by read-back (:class:`ParamWrite`), paced by
        ``retry_s`` of wall time, for at most ``timeout`` s; True if all were confirmed."""
        writer = ParamWrite(self, values, retry_s=retry_s)
        return self.wait(lambda: writer.step(time.monotonic()), timeout, on_message)


class ParamWrite:
    """Write parameters without blocking, paced, each confirmed by read-back.

    Per name: PARAM_SET; once an adopted answer after it shows the wanted value (as float32),
    PARAM_REQUEST_READ; the name is confirmed when an adopted answer after that read shows the
    value too. Another value seen after the read means the write did not hold: PARAM_SET again.
    A request is re-sent only after ``retry_s`` (or 2.5 measured round trips if longer) without an
    answer; at most ``burst`` requests leave per :meth:`step`. A name already known to hold the
    value starts at the read-back. A confirmed name that is later answered with another value
    is written again. Answers are read from ``link.param_log`` in order, so none is missed
    unless more than its length arrive between two steps (then the pending read-backs are
    asked again rather than trusted).
    """

    SET, READ, DONE = "set", "read", "done"

    def __init__(self, link: Link, values: dict[str, float], *, retry_s: float = PARAM_RETRY_S,
                 burst: int = 16) -> None:
        self.link = link
        self.want = {n: _f32(v) for n, v in values.items()}
        self.retry_s = retry_s
        self.burst = burst
        self.stage = {n: self.READ if link.params.get(n) == v else self.SET for n, v in self.want.items()}
        self._last_sent = {n: -math.inf for n in self.want}       # last request of the stage
        self._last_set = {n: -math.inf for n in self.want}
        self._since = {n: math.inf for n in self.want}            # answers after this seq count
        self._seen = link.param_seq
        self.sets = 0
        self.reads = 0

    @property
    def confirmed(self) -> set[str]:
        return {n for n, st in self.stage.items() if st == self.DONE}

    @property
    def done(self) -> bool:
        return all(st == self.DONE for st in self.stage.values())

    def _retry(self) -> float:
        rtt = self.link.rtt_median_s
        return self.retry_s if rtt is None else max(self.retry_s, 2.5 * rtt)

    def _read_answers(self) -> None:
        log_ = self.link.param_log
        gap = bool(log_) and log_[0][0] > self._seen + 1
        for seq, _t, name, value in log_:
            if seq <= self._seen:
                continue
            self._seen = seq
            st = self.stage.get(name)
            if st is None or seq <= self._since[name]:
                continue
            good = value == self.want[name]
            if st == self.SET and good:
                self.stage[name], self._last_sent[name] = self.READ, -math.inf   # read back now
            elif st == self.READ and gap:
                self._last_sent[name] = -math.inf        # answers were missed: read again
            elif st == self.READ:
                self.stage[name] = self.DONE if good else self.SET
                self._last_sent[name] = self._last_set[name]
            elif st == self.DONE and not good:
                self.stage[name] = self.SET
                log.warning("%s changed to %g after it was confirmed at %g: writing it again",
                            name, value, self.want[name])
        self._seen = max(self._seen, self.link.param_seq)

    def step(self, now: float) -> bool:
        """Handle the answers adopted since the last step, send what is due; True when every
        value is confirmed by read-back."""
        self._read_answers()
        retry = self._retry()
        sent = 0
        for name, value in self.want.items():
            st = self.stage[name]
            if st == self.DONE or sent >= self.burst or now - self._last_sent[name] < retry:
                continue
            if st == self.SET and now - self._last_set[name] < retry:
                continue
            self._since[name] = self.link.param_seq
            if st == self.SET:
                self.link.set_param(name, value)
                self._last_set[name] = now
                self.sets += 1
            else:
                self.link.request_param(name)
                self.reads += 1
            self._last_sent[name] = now
            sent += 1
        return self.done
