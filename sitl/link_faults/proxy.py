"""A fault-injecting MAVLink proxy for tests and ``rov-bench faults`` (loopback only).

The proxy sits between the companion and the emulator (or any two MAVLink peers) and damages
the traffic at MAVLink-frame granularity: the byte stream of each direction is cut into frames
(MAVLink 1 and 2 framing, signature included), and each frame may be

- lost (``loss``), delayed (``delay_s`` + uniform ``jitter_s``, first in first out),
- duplicated (``duplicate``), swapped with the next frame (``reorder``),
- corrupted (``corrupt``: 1-3 random bits flipped anywhere in the frame),
- rewritten (a ``tamper`` function, e.g. :func:`bad_telemetry`: NaN, inf, jumps, time going
  backwards, re-encoded with a valid CRC), or
- swallowed by a blackout (random ones at ``blackout_rate`` per second lasting ``blackout_s``,
  or one asked for with :meth:`FaultProxy.blackout`).

Every probability draws from ``random.Random(seed)`` per direction, so a run is reproducible
given the same traffic. Bytes between frames (junk) are passed on unchanged.

:class:`FaultChannel` is the pure core (feed bytes with a time stamp, take the frames due at a
time): unit tests drive it with a fake clock. :class:`FaultProxy` runs channels on sockets in
one thread: TCP (one upstream connection per client; when either end closes, so does the other,
which is how an emulator restart reaches the companion) or UDP (:class:`UdpFaultProxy`). Both
bind 127.0.0.1 only, forward only to loopback and stop by themselves after ``max_seconds``.

Also here: helpers to build MAVLink frames with a valid or broken CRC and to mutate frames
(:func:`build_frame`, :func:`mutate_frame`, :func:`random_frames`), used by the fuzz tests and
``rov-bench faults --fuzz``, and :func:`proxied_flight`, the lockstep flight of
:mod:`sitl.harness.lockstep` with this proxy between the companion and the emulator.
"""

from __future__ import annotations

import heapq
import logging
import math
import os
import random
import selectors
import socket
import struct
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field, fields, replace
from typing import Any, Callable, Iterator

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from sitl.emulator.server import close_quietly, drain_wakeups  # noqa: E402

__all__ = ["FaultSpec", "FaultStats", "FrameSplitter", "FaultChannel", "FaultProxy",
           "UdpFaultProxy", "Tamper", "bad_telemetry", "build_frame", "mutate_frame",
           "random_frames", "frame_message", "proxied_flight", "ProxiedFlight", "UP", "DOWN"]

log = logging.getLogger(__name__)

UP, DOWN = "up", "down"           #: up: client (companion) -> upstream (vehicle); down: back
_V1, _V2 = 0xFE, 0xFD
_LOOPBACK = ("127.0.0.1", "localhost")
_MAX_BUFFER = 1 << 20             #: bytes waiting for a slow socket before frames are dropped


# ---------------------------------------------------------------------------------------------
# What to do to one direction
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FaultSpec:
    """Faults of one direction; probabilities are per frame, in [0, 1]."""

    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0
    blackout_rate: float = 0.0     # random blackouts per second (Poisson)
    blackout_s: float = 0.0        # length of each random blackout
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("loss", "duplicate", "reorder", "corrupt"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"FaultSpec.{name} = {v!r}: must be a probability in [0, 1]")
        for name in ("delay_s", "jitter_s", "blackout_rate", "blackout_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v <= 3600.0):
                raise ValueError(f"FaultSpec.{name} = {v!r}: must be a number in [0, 3600]")

    @property
    def clean(self) -> bool:
        return all(getattr(self, f.name) == 0 for f in fields(self) if f.name != "seed")


@dataclass
class FaultStats:
    """What a channel did (frames unless said otherwise)."""

    bytes_in: int = 0
    frames: int = 0
    junk_bytes: int = 0
    delivered: int = 0
    lost: int = 0
    blacked_out: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    tampered: int = 0
    injected: int = 0
    overflow: int = 0

    def add(self, other: "FaultStats") -> None:
        for f in fields(self):
            setattr(self, f.name, getattr(self, f.name) + getattr(other, f.name))

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


#: a frame rewriter: bytes of one frame -> bytes to send instead (None: drop it)
Tamper = Callable[[bytes], "bytes | None"]


# ---------------------------------------------------------------------------------------------
# Framing
# ---------------------------------------------------------------------------------------------
def frame_length(buf: bytes | bytearray, i: int = 0) -> int | None:
    """Length of the MAVLink frame starting at ``buf[i]`` (a magic byte), None if incomplete."""
    magic = buf[i]
    if magic == _V2:
        if len(buf) - i < 3:
            return None
        return 12 + buf[i + 1] + (13 if buf[i + 2] & 0x01 else 0)
    if len(buf) - i < 2:
        return None
    return 8 + buf[i + 1]


class FrameSplitter:
    """Cuts a byte stream into MAVLink frames and junk (bytes before a magic byte).

    Frames are not checked (the receiver does that): a corrupted length only mis-cuts until the
    next magic byte, as in any MAVLink parser.
    """

    def __init__(self) -> None:
        self.buf = bytearray()

    def feed(self, data: bytes) -> list[tuple[bool, bytes]]:
        """(is_frame, bytes) pieces complete so far, in stream order."""
        self.buf += data
        out: list[tuple[bool, bytes]] = []
        buf = self.buf
        i = 0
        while i < len(buf):
            if buf[i] not in (_V1, _V2):
                j = i
                while j < len(buf) and buf[j] not in (_V1, _V2):
                    j += 1
                out.append((False, bytes(buf[i:j])))
                i = j
                continue
            n = frame_length(buf, i)
            if n is None or len(buf) - i < n:
                break
            out.append((True, bytes(buf[i:i + n])))
            i += n
        del buf[:i]
        return out

    @property
    def pending(self) -> int:
        return len(self.buf)


# ---------------------------------------------------------------------------------------------
# The pure core
# ---------------------------------------------------------------------------------------------
class FaultChannel:
    """One direction: frames in (with the time they arrived), damaged frames out when due."""

    REORDER_HOLD_S = 0.2     #: a frame held for reordering goes out after this if nothing follows

    def __init__(self, spec: FaultSpec, *, tamper: Tamper | None = None, seed_offset: int = 0) -> None:
        self.spec = spec
        self.tamper = tamper
        self.rng = random.Random(spec.seed * 1000003 + seed_offset)
        self.splitter = FrameSplitter()
        self.stats = FaultStats()
        self._queue: list[tuple[float, int, bytes, float]] = []   # (due, order, bytes, arrived)
        self._order = 0
        self._last_due = -math.inf
        self._held: tuple[bytes, float] | None = None              # (frame, arrived)
        self._blackouts: list[tuple[float, float]] = []             # [start, end) windows
        self._random_until = -math.inf
        self._next_random_blackout: float | None = None

    # -- blackouts -----------------------------------------------------------------------------
    def blackout(self, start: float, seconds: float) -> None:
        """Swallow every frame that arrives in [start, start + seconds)."""
        self._blackouts.append((start, start + seconds))

    def in_blackout(self, now: float) -> bool:
        s = self.spec
        if s.blackout_rate > 0 and s.blackout_s > 0:
            if self._next_random_blackout is None:
                self._next_random_blackout = now + self.rng.expovariate(s.blackout_rate)
            while now >= self._next_random_blackout:
                start = self._next_random_blackout
                self._random_until = max(self._random_until, start + s.blackout_s)
                self._next_random_blackout = start + s.blackout_s + self.rng.expovariate(s.blackout_rate)
            if now < self._random_until:
                return True
        self._blackouts = [w for w in self._blackouts if w[1] > now]
        return any(a <= now < b for a, b in self._blackouts)

    # -- in ------------------------------------------------------------------------------------
    def _schedule(self, data: bytes, now: float, arrived: float) -> None:
        s = self.spec
        due = now + s.delay_s + (self.rng.random() * s.jitter_s if s.jitter_s > 0 else 0.0)
        due = max(due, self._last_due)      # FIFO: jitter never reorders by itself
        self._last_due = due
        heapq.heappush(self._queue, (due, self._order, data, arrived))
        self._order += 1

    def _corrupt(self, frame: bytes) -> bytes:
        b = bytearray(frame)
        for _ in range(self.rng.randint(1, 3)):
            i = self.rng.randrange(len(b))
            b[i] ^= 1 << self.rng.randrange(8)
        return bytes(b)

    def feed(self, data: bytes, now: float) -> None:
        """Bytes that arrived at ``now``."""
        self.stats.bytes_in += len(data)
        s = self.spec
        for is_frame, piece in self.splitter.feed(data):
            if not is_frame:
                self.stats.junk_bytes += len(piece)
                self._schedule(piece, now, now)
                continue
            self.stats.frames += 1
            if self.tamper is not None:
                new = self.tamper(piece)
                if new != piece:
                    self.stats.tampered += 1
                if new is None:
                    continue
                piece = new
            if self.in_blackout(now):
                self.stats.blacked_out += 1
                continue
            if s.loss and self.rng.random() < s.loss:
                self.stats.lost += 1
                continue
            if s.corrupt and self.rng.random() < s.corrupt:
                piece = self._corrupt(piece)
                self.stats.corrupted += 1
            copies = 1
            if s.duplicate and self.rng.random() < s.duplicate:
                copies = 2
                self.stats.duplicated += 1
            if self._held is None and s.reorder and self.rng.random() < s.reorder:
                self._held = (piece, now)
                self.stats.reordered += 1
                if copies == 2:
                    self._schedule(piece, now, now)
                continue
            for _ in range(copies):
                self._schedule(piece, now, now)
            if self._held is not None:           # the held frame goes out after this one
                held, t = self._held
                self._held = None
                self._schedule(held, now, t)

    def inject(self, data: bytes, now: float) -> None:
        """Send ``data`` as it is (no faults), in order with the rest."""
        self.stats.injected += 1
        self._schedule(bytes(data), now, now)

    # -- out -----------------------------------------------------------------------------------
    def due(self, now: float) -> list[tuple[bytes, float]]:
        """(bytes, arrival time) of everything due at ``now``, in order."""
        if self._held is not None and now - self._held[1] >= self.REORDER_HOLD_S:
            held, t = self._held
            self._held = None
            self._schedule(held, now, t)
        out = []
        while self._queue and self._queue[0][0] <= now:
            _, _, data, arrived = heapq.heappop(self._queue)
            out.append((data, arrived))
        return out

    def next_due(self) -> float:
        t = self._queue[0][0] if self._queue else math.inf
        if self._held is not None:
            t = min(t, self._held[1] + self.REORDER_HOLD_S)
        return t

    @property
    def idle(self) -> bool:
        """Nothing waiting to go out (a partial frame still being received does not count)."""
        return not self._queue and self._held is None


# ---------------------------------------------------------------------------------------------
# Sockets
# ---------------------------------------------------------------------------------------------
def _loopback(host: str, what: str) -> str:
    if host not in _LOOPBACK:
        raise ValueError(f"{what} {host!r}: the fault proxy only talks to 127.0.0.1")
    return "127.0.0.1"


#: tap(direction, frame bytes, arrival time, delivery time) for every piece delivered
Tap = Callable[[str, bytes, float, float], None]


class _Session:
    """One TCP client and its upstream connection."""

    def __init__(self, index: int, client: socket.socket, upstream: socket.socket,
                 channels: dict[str, FaultChannel]) -> None:
        self.index = index
        self.socks = {DOWN: client, UP: upstream}      # where each direction is written to
        self.channels = channels
        self.out = {UP: bytearray(), DOWN: bytearray()}
        self.closed = False
        host, port = upstream.getsockname()[:2]
        self.upstream_name = f"tcp {host}:{port}"    # how the emulator names this client


class FaultProxy:
    """A TCP MAVLink proxy with faults on 127.0.0.1 (see the module docstring).

    ``upstream``: the port (or ``(host, port)``) of the vehicle side. ``up`` / ``down``: the
    faults of each direction. Use as a context manager; :attr:`port` / :attr:`url` is where the
    companion connects. ``max_seconds`` bounds its life.
    """

    def __init__(self, upstream: int | tuple[str, int], *, up: FaultSpec = FaultSpec(),
                 down: FaultSpec = FaultSpec(), listen_port: int = 0,
                 tamper_up: Tamper | None = None, tamper_down: Tamper | None = None,
                 tap: Tap | None = None, max_seconds: float = 3600.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        host, port = ("127.0.0.1", upstream) if isinstance(upstream, int) else upstream
        self.upstream = (_loopback(host, "upstream"), int(port))
        self.specs = {UP: up, DOWN: down}
        self.tampers = {UP: tamper_up, DOWN: tamper_down}
        self.tap = tap
        self.max_seconds = float(max_seconds)
        self.clock = clock
        self._listen_port = int(listen_port)
        self.sel = selectors.DefaultSelector()
        self.sock: socket.socket | None = None
        self.sessions: list[_Session] = []
        self._closed_stats = {UP: FaultStats(), DOWN: FaultStats()}
        self.connections = 0
        self.refused = 0            # clients closed because the upstream was not there
        self.upstream_closed = 0    # sessions ended by the upstream side
        self._lock = threading.RLock()
        self._cv = threading.Condition(self._lock)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._pending_blackout: float | None = None
        self._blackout_end = -math.inf
        self._blackout_directions: tuple[str, ...] = (UP, DOWN)

    # -- lifecycle -----------------------------------------------------------------------------
    @property
    def port(self) -> int:
        assert self.sock is not None, "start() first"
        return self.sock.getsockname()[1]

    @property
    def url(self) -> str:
        return f"tcp:127.0.0.1:{self.port}"

    def start(self) -> "FaultProxy":
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", self._listen_port))
        s.listen(8)
        s.setblocking(False)
        self.sock = s
        self.sel.register(s, selectors.EVENT_READ, ("listen", None))
        self.sel.register(self._wake_r, selectors.EVENT_READ, ("wake", None))
        self._thread = threading.Thread(target=self._run, name="fault-proxy", daemon=True)
        self._thread.start()
        log.info("fault proxy 127.0.0.1:%d -> %s:%d (up %s, down %s)", self.port, *self.upstream,
                 self.specs[UP], self.specs[DOWN])
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        self._wake()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)

    def __enter__(self) -> "FaultProxy":
        return self.start() if self._thread is None else self

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _wake(self) -> None:
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass

    # -- control from other threads ------------------------------------------------------------
    def blackout(self, seconds: float, directions: tuple[str, ...] = (UP, DOWN)) -> None:
        """The given directions (default both; ``(UP,)``: companion -> vehicle only) swallow
        every frame for ``seconds`` from now, on every session, also one that connects meanwhile."""
        bad = [d for d in directions if d not in (UP, DOWN)]
        if bad or not directions:
            raise ValueError(f"blackout directions {directions!r}: UP and/or DOWN")
        with self._lock:
            self._pending_blackout = max(self._pending_blackout or 0.0, float(seconds))
            self._blackout_directions = tuple(directions)
            self._start_blackout()

    def _start_blackout(self) -> None:
        if self._pending_blackout is None:
            return
        now = self.clock()
        for sess in self.sessions:
            for d, ch in sess.channels.items():
                if d in self._blackout_directions:
                    ch.blackout(now, self._pending_blackout)
        self._blackout_end = now + self._pending_blackout
        self._pending_blackout = None

    def set_spec(self, direction: str, spec: FaultSpec) -> None:
        """Change the faults of ``direction`` from now on (current and later sessions); frames
        already scheduled keep their delivery time, and delivery stays first in first out."""
        if direction not in (UP, DOWN):
            raise ValueError(f"direction {direction!r}: UP or DOWN")
        with self._lock:
            self.specs[direction] = spec
            for sess in self.sessions:
                sess.channels[direction].spec = spec
        self._wake()

    def inject(self, direction: str, data: bytes) -> None:
        """Send raw bytes in ``direction`` (UP or DOWN) on the current session(s), no faults."""
        with self._lock:
            now = self.clock()
            for sess in self.sessions:
                sess.channels[direction].inject(data, now)
        self._wake()

    def set_tamper(self, direction: str, tamper: Tamper | None) -> None:
        with self._lock:
            self.tampers[direction] = tamper
            for sess in self.sessions:
                sess.channels[direction].tamper = tamper

    def stats(self, direction: str) -> FaultStats:
        """Totals of one direction over all sessions so far."""
        with self._lock:
            total = FaultStats()
            total.add(self._closed_stats[direction])
            for sess in self.sessions:
                total.add(sess.channels[direction].stats)
            return total

    @property
    def session(self) -> _Session | None:
        """The newest open session (the current client), if any."""
        with self._lock:
            return self.sessions[-1] if self.sessions else None

    def wait_idle(self, up_bytes: int = 0, down_bytes: int = 0, timeout: float = 5.0) -> bool:
        """Wait until the current session has read at least ``up_bytes`` / ``down_bytes`` in
        each direction and nothing is waiting to go out; False after ``timeout`` s (wall)."""
        deadline = time.monotonic() + timeout

        def done() -> bool:
            sess = self.session
            if sess is None:
                return True
            if sess.channels[UP].stats.bytes_in < up_bytes or \
                    sess.channels[DOWN].stats.bytes_in < down_bytes:
                return False
            return all(ch.idle for ch in sess.channels.values()) and not any(sess.out.values())

        with self._cv:
            while not done():
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not self.running:
                    return done()
                self._cv.wait(min(remaining, 0.1))
            return True

    # -- the thread ----------------------------------------------------------------------------
    def _run(self) -> None:
        end = time.monotonic() + self.max_seconds
        try:
            while not self._stop.is_set() and time.monotonic() < end:
                with self._lock:
                    nxt = min((ch.next_due() for s in self.sessions for ch in s.channels.values()),
                              default=math.inf)
                timeout = 0.05 if not math.isfinite(nxt) else min(max(nxt - self.clock(), 0.0), 0.05)
                for key, _ in self.sel.select(timeout):
                    kind, obj = key.data
                    if kind == "wake":
                        drain_wakeups(self._wake_r)
                    elif kind == "listen":
                        self._accept()
                    else:
                        self._read(obj[0], obj[1])
                with self._cv:
                    self._deliver()
                    self._cv.notify_all()
            if time.monotonic() >= end:
                log.warning("fault proxy: stopping after max_seconds = %.0f s", self.max_seconds)
        except Exception:   # report, never die silently
            log.exception("fault proxy failed")
        finally:
            with self._cv:
                for sess in list(self.sessions):
                    self._close(sess, "proxy stopped")
                self._cv.notify_all()
            close_quietly(self.sel, self.sock, self._wake_r, self._wake_w)

    def _accept(self) -> None:
        assert self.sock is not None
        for _ in range(8):
            try:
                client, _addr = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            try:
                upstream = socket.create_connection(self.upstream, timeout=1.0)
            except OSError as exc:
                log.info("fault proxy: upstream %s:%d not there (%s): closing the client",
                         *self.upstream, exc)
                self.refused += 1
                client.close()
                continue
            for s in (client, upstream):
                s.setblocking(False)
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                idx = self.connections
                self.connections += 1
                channels = {d: FaultChannel(self.specs[d], tamper=self.tampers[d],
                                            seed_offset=2 * idx + (d == DOWN)) for d in (UP, DOWN)}
                sess = _Session(idx, client, upstream, channels)
                self.sessions.append(sess)
                if self._blackout_end > self.clock():
                    for d, ch in channels.items():
                        if d in self._blackout_directions:
                            ch.blackout(self.clock(), self._blackout_end - self.clock())
            # client bytes travel UP, upstream bytes travel DOWN
            self.sel.register(client, selectors.EVENT_READ, ("peer", (sess, UP)))
            self.sel.register(upstream, selectors.EVENT_READ, ("peer", (sess, DOWN)))

    def _read(self, sess: _Session, direction: str) -> None:
        if sess.closed:
            return
        src = sess.socks[DOWN if direction == UP else UP]
        try:
            data = src.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError as exc:
            self._close(sess, f"{'client' if direction == UP else 'upstream'} error: {exc}")
            return
        if not data:
            if direction == DOWN:
                self.upstream_closed += 1
            self._close(sess, f"{'client' if direction == UP else 'upstream'} closed")
            return
        with self._lock:
            sess.channels[direction].feed(data, self.clock())

    def _deliver(self) -> None:
        now = self.clock()
        for sess in list(self.sessions):
            for direction, ch in sess.channels.items():
                for data, arrived in ch.due(now):
                    buf = sess.out[direction]
                    if len(buf) + len(data) > _MAX_BUFFER:
                        ch.stats.overflow += 1
                        continue
                    buf += data
                    ch.stats.delivered += 1
                    if self.tap is not None:
                        try:
                            self.tap(direction, data, arrived, now)
                        except Exception:  # a bench's tap must not kill the proxy
                            log.exception("fault proxy: tap failed")
                if sess.out[direction]:
                    try:
                        n = sess.socks[direction].send(sess.out[direction])
                        del sess.out[direction][:n]
                    except (BlockingIOError, InterruptedError):
                        pass
                    except OSError as exc:
                        self._close(sess, f"send failed: {exc}")
                        break

    def _close(self, sess: _Session, why: str) -> None:
        if sess.closed:
            return
        sess.closed = True
        for s in sess.socks.values():
            try:
                self.sel.unregister(s)
            except (KeyError, ValueError):
                pass
            try:
                s.close()
            except OSError:
                pass
        if sess in self.sessions:
            self.sessions.remove(sess)
        for d, ch in sess.channels.items():
            self._closed_stats[d].add(ch.stats)
        log.info("fault proxy: session %d ended (%s)", sess.index, why)


class UdpFaultProxy:
    """The same faults on UDP: listens on 127.0.0.1 (``port``), forwards to an upstream UDP
    port; the first sender is the client. Each frame goes out as its own datagram."""

    def __init__(self, upstream_port: int, *, up: FaultSpec = FaultSpec(),
                 down: FaultSpec = FaultSpec(), listen_port: int = 0, max_seconds: float = 3600.0,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.upstream = ("127.0.0.1", int(upstream_port))
        self.channels = {UP: FaultChannel(up, seed_offset=0), DOWN: FaultChannel(down, seed_offset=1)}
        self.clock = clock
        self.max_seconds = max_seconds
        self.client: tuple[str, int] | None = None
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", int(listen_port)))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        for s in (self.front, self.back):
            s.setblocking(False)
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        return self.front.getsockname()[1]

    def stats(self, direction: str) -> FaultStats:
        with self._lock:
            return replace(self.channels[direction].stats)

    def start(self) -> "UdpFaultProxy":
        self._thread = threading.Thread(target=self._run, name="udp-fault-proxy", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    def __enter__(self) -> "UdpFaultProxy":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.front, selectors.EVENT_READ, UP)
        sel.register(self.back, selectors.EVENT_READ, DOWN)
        end = time.monotonic() + self.max_seconds
        try:
            while not self._stop.is_set() and time.monotonic() < end:
                nxt = min(ch.next_due() for ch in self.channels.values())
                timeout = 0.02 if not math.isfinite(nxt) else min(max(nxt - self.clock(), 0.0), 0.02)
                for key, _ in sel.select(timeout):
                    sock = key.fileobj
                    for _ in range(64):
                        try:
                            data, addr = sock.recvfrom(65535)  # type: ignore[union-attr]
                        except (BlockingIOError, InterruptedError):
                            break
                        except OSError:
                            break
                        with self._lock:
                            if key.data == UP:
                                if self.client is None:
                                    self.client = addr
                                if addr != self.client:
                                    continue
                            elif addr[1] != self.upstream[1]:
                                continue
                            self.channels[key.data].feed(data, self.clock())
                with self._lock:
                    now = self.clock()
                    for direction, ch in self.channels.items():
                        dest = self.upstream if direction == UP else self.client
                        sock = self.back if direction == UP else self.front
                        for data, _ in ch.due(now):
                            if dest is None:
                                continue
                            try:
                                sock.sendto(data, dest)
                                ch.stats.delivered += 1
                            except OSError:
                                ch.stats.overflow += 1
        finally:
            sel.close()
            for s in (self.front, self.back):
                s.close()


# ---------------------------------------------------------------------------------------------
# Building, reading and damaging frames
# ---------------------------------------------------------------------------------------------
def _crc_extra(msg_id: int) -> int:
    cls = mavlink2.mavlink_map.get(msg_id)
    return cls.crc_extra if cls is not None else 0


def build_frame(msg_id: int, payload: bytes, *, sysid: int = 1, compid: int = 1, seq: int = 0,
                crc_ok: bool = True, v1: bool = False) -> bytes:
    """A MAVLink frame around ``payload`` (any bytes, truncated to 255) with the right CRC
    (``crc_extra`` of the message id) or a wrong one."""
    payload = bytes(payload[:255])
    if v1:
        header = struct.pack("<BBBBBB", _V1, len(payload), seq & 0xFF, sysid & 0xFF, compid & 0xFF,
                             msg_id & 0xFF)
    else:
        header = struct.pack("<BBBBBBBBBB", _V2, len(payload), 0, 0, seq & 0xFF, sysid & 0xFF,
                             compid & 0xFF, msg_id & 0xFF, (msg_id >> 8) & 0xFF, (msg_id >> 16) & 0xFF)
    crc = mavlink2.x25crc(header[1:] + payload)
    crc.accumulate(bytes([_crc_extra(msg_id if not v1 else msg_id & 0xFF)]))
    value = crc.crc if crc_ok else crc.crc ^ 0x5A5A
    return header + payload + struct.pack("<H", value)


def frame_message(frame: bytes) -> Any:
    """Decode one frame (no signing check); None if it is not a valid message."""
    p = mavlink2.MAVLink(None)
    p.robust_parsing = True
    try:
        msgs = p.parse_buffer(frame) or []
    except Exception:  # a decoder bug on bad input: not a message
        return None
    for m in msgs:
        t = m.get_type()
        if t != "BAD_DATA" and not t.startswith("UNKNOWN"):   # unknown ids have no CRC check
            return m
    return None


def _encode(msg: Any, sysid: int, compid: int, seq: int) -> bytes:
    enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    enc.seq = seq
    return bytes(msg.pack(enc))


def mutate_frame(frame: bytes, rng: random.Random, *, keep_crc: bool = False) -> bytes:
    """A damaged copy of ``frame``: bit flips, truncation, a byte inserted or removed, or the
    payload length changed. With ``keep_crc`` the CRC is recomputed so the damage reaches the
    decoder (random field values) instead of the CRC check."""
    b = bytearray(frame)
    how = rng.randrange(5)
    if how == 0:
        for _ in range(rng.randint(1, 4)):
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
    elif how == 1:
        b = b[:rng.randrange(1, len(b))]
    elif how == 2:
        b.insert(rng.randrange(len(b) + 1), rng.randrange(256))
    elif how == 3 and len(b) > 1:
        del b[rng.randrange(1, len(b))]
    else:
        if len(b) > 1:
            b[1] = rng.randrange(256)
    if keep_crc and len(b) >= 12 and b[0] == _V2:
        msg_id = b[7] | (b[8] << 8) | (b[9] << 16)
        payload = bytes(b[10:-2])
        b = bytearray(build_frame(msg_id, payload, sysid=b[5], compid=b[6], seq=b[4]))
    return bytes(b)


#: messages both sides act on: what a fuzzer should aim at
INTERESTING_IDS = (0, 11, 20, 21, 23, 30, 32, 33, 36, 65, 69, 70, 74, 75, 76, 109, 111, 137, 253)


def random_frames(rng: random.Random, n: int, *, sysid: int | None = None) -> list[bytes]:
    """``n`` fuzz cases: random bytes, random payloads for known message ids with a valid CRC
    (the decoder sees arbitrary field values: NaN, huge numbers, bad strings), and mutations
    of those with and without a valid CRC."""
    out = []
    ids = list(mavlink2.mavlink_map)
    for _ in range(n):
        kind = rng.randrange(4)
        if kind == 0:
            out.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))))
            continue
        msg_id = rng.choice(INTERESTING_IDS) if rng.random() < 0.7 else rng.choice(ids)
        size = rng.randrange(0, 256) if rng.random() < 0.3 else mavlink2.mavlink_map[msg_id].unpacker.size
        payload = bytes(rng.randrange(256) for _ in range(size))
        sid = sysid if sysid is not None else rng.choice([1, 255, rng.randrange(256)])
        frame = build_frame(msg_id, payload, sysid=sid, compid=rng.choice([1, 190, 191, 0]),
                            seq=rng.randrange(256), crc_ok=kind != 3)
        if kind == 2:
            frame = mutate_frame(frame, rng, keep_crc=rng.random() < 0.5)
        out.append(frame)
    return out


def bad_telemetry(kind: str, message: str = "ATTITUDE", *, every: int = 1,
                  offset: float = 50.0) -> Tamper:
    """A tamper that spoils every ``every``-th ``message`` (ATTITUDE or LOCAL_POSITION_NED) frame,
    re-encoded with a valid CRC: ``kind`` is ``nan``, ``inf``, ``jump`` (+``offset`` on the
    angles or positions) or ``backwards`` (``time_boot_ms`` 500 ms in the past). Signed frames
    lose their signature (a receiver with signing refuses them). ``.active`` switches it."""
    if kind not in ("nan", "inf", "jump", "backwards"):
        raise ValueError(f"bad_telemetry kind {kind!r}: must be nan, inf, jump or backwards")
    if message not in ("ATTITUDE", "LOCAL_POSITION_NED"):
        raise ValueError(f"bad_telemetry message {message!r}: ATTITUDE or LOCAL_POSITION_NED")
    target = mavlink2.MAVLINK_MSG_ID_ATTITUDE if message == "ATTITUDE" \
        else mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
    seen = [0]

    def tamper(frame: bytes) -> bytes | None:
        if not tamper.active or len(frame) < 12 or frame[0] != _V2:  # type: ignore[attr-defined]
            return frame
        if (frame[7] | (frame[8] << 8) | (frame[9] << 16)) != target:
            return frame
        seen[0] += 1
        if seen[0] % every:
            return frame
        msg = frame_message(frame)
        if msg is None:
            return frame
        names = ("roll", "pitch", "yaw") if message == "ATTITUDE" else ("x", "y", "z")
        if kind == "nan":
            setattr(msg, names[0], math.nan)
        elif kind == "inf":
            setattr(msg, names[2], math.inf)
        elif kind == "jump":
            for n in names:
                setattr(msg, n, getattr(msg, n) + (offset if message != "ATTITUDE" else 1.0))
        else:
            msg.time_boot_ms = max(int(msg.time_boot_ms) - 500, 0)
        tamper.count += 1  # type: ignore[attr-defined]
        return _encode(msg, frame[5], frame[6], frame[4])

    tamper.active = True   # type: ignore[attr-defined]
    tamper.count = 0       # type: ignore[attr-defined]
    return tamper


# ---------------------------------------------------------------------------------------------
# Lockstep flight through the proxy (tests)
# ---------------------------------------------------------------------------------------------
@dataclass
class ProxiedFlight:
    """:class:`sitl.harness.lockstep.Flight` with a :class:`FaultProxy` between companion and emulator.

    The emulator listens on two ports: the companion's (through the proxy) and the GCS's
    (direct). Each step waits (bounded) until the proxy has passed on every byte either side
    wrote, so that lockstep stays deterministic with a zero-delay proxy; as in the plain flight,
    the period advances one physics step at a time, the link reading what arrived after each
    and the frames handled just before the tick as the service's loop does
    (:func:`sitl.harness.lockstep.advance_to_tick`; the wait is then for the emulator's bytes).
    """

    emu: Any
    companion: Any
    gcs: Any
    proxy: FaultProxy
    topside: Any = None        # QGroundControl (255/190) on the GCS port, heartbeating each second
    topside_alive: bool = True
    reports: list[Any] = field(default_factory=list)
    thruster_pwm: list[Any] = field(default_factory=list)
    times: list[float] = field(default_factory=list)

    @property
    def period(self) -> float:
        return self.companion.cfg.period

    def sync(self) -> None:
        """Wait (bounded) until the proxy passed on what both ends of its session sent."""
        sess = self.proxy.session
        conn = self.companion.link.conn
        if sess is None or conn is None:
            return
        up = int(conn.mav.total_bytes_sent)
        down = self.emu.call(lambda e: sum(p.bytes_written for p in e.server.peers()
                                           if p.name == sess.upstream_name))
        self.proxy.wait_idle(up_bytes=up, down_bytes=down, timeout=5.0)

    def step(self, n: int = 1) -> Any:
        from sitl.harness.clients import heartbeat_each_second
        from sitl.harness.lockstep import advance_to_tick

        rep = None
        for _ in range(n):
            if self.topside_alive:
                heartbeat_each_second(self.topside, self.emu.time, self.period)
            rep = self.companion.tick(advance_to_tick(self.emu, self.companion, self.period, self.sync))
            self.sync()
            self.reports.append(rep)
            self.thruster_pwm.append(self.emu.snapshot().thruster_pwm.copy())
            self.times.append(self.emu.time)
        return rep

    def run_until(self, predicate: Callable[[Any], bool], max_seconds: float) -> Any:
        for _ in range(int(round(max_seconds / self.period))):
            rep = self.step()
            if predicate(rep):
                return rep
        raise AssertionError(f"condition not reached within {max_seconds} s of simulated time "
                             f"(mode {self.companion.supervisor.mode.value})")


@contextmanager
def proxied_flight(*, engage_now: bool = False, emulator: dict[str, Any] | None = None,
                   up: FaultSpec = FaultSpec(), down: FaultSpec = FaultSpec(),
                   tamper_down: Tamper | None = None, tamper_up: Tamper | None = None,
                   config: str = "companion.yaml", **overrides: Any) -> Iterator[ProxiedFlight]:
    """Emulator (lockstep, two loopback ports) + proxy + GCS (system 250) + companion."""
    from companion.service.settings import load_companion_config
    from sitl.harness.lockstep import DEEP_START, lockstep_companion
    from sitl.harness.clients import MavClient, running_emulator, sign_like_the_vehicle

    opts = dict(emulator or {})
    opts.setdefault("listen", ["tcp:127.0.0.1:0", "tcp:127.0.0.1:0"])
    opts.setdefault("x0", DEEP_START)
    with running_emulator(lockstep=True, **opts) as emu:
        with FaultProxy(emu.ports[0], up=up, down=down, tamper_down=tamper_down,
                        tamper_up=tamper_up, max_seconds=600.0) as proxy:
            cfg = load_companion_config(config, connect=proxy.url, **overrides)
            comp = lockstep_companion(cfg, emu, engage_now=engage_now)
            comp.prepare()
            with MavClient(emu.ports[1], source_system=250) as gcs, \
                    MavClient(emu.ports[1], source_system=255, source_component=190) as topside:
                try:
                    sign_like_the_vehicle(topside, opts.get("signing_key"))
                    topside.heartbeat()
                    yield ProxiedFlight(emu, comp, gcs, proxy, topside)
                finally:
                    comp.link.close()

