"""MAVLink 2 message signing: the secret key file and the signing state of a pymavlink parser.

Signing (MAVLink 2 "message signing") appends to every frame a 48-bit timestamp (10 us units
since 2015-01-01) and the first 6 bytes of SHA-256(key + frame). A receiver with the key refuses
frames that are unsigned, signed with another key, or replayed (timestamp not newer than the last
one of that link/system/component). Both sides of this project use it the same way:

- the companion (:class:`companion.vehicle.link.Link`, ``link.signing_key`` in companion.yaml or
  ``rov-companion run --signing-key FILE``) refuses unsigned or wrongly signed vehicle frames, and
- the emulator (``rov-sitl --signing-key FILE``) refuses unsigned or wrongly signed commands,
  overrides and parameter writes (as ArduPilot does once a key is set; it accepts only the radio's
  unsigned RADIO_STATUS).

The key file holds either 64 hexadecimal digits (the 32-byte key itself) or a passphrase of at
least 8 characters, hashed with SHA-256 into the key (as MAVProxy's ``signing setup`` and
QGroundControl do). It must be readable by the service user only: a file that its group or
others may read or write is refused with one line naming the file and its mode. The key and the
passphrase are never logged, printed or put in an error message.

Verification order (the rule of :func:`apply_signing`; pymavlink's own ``check_signature``
breaks it by storing the stream timestamp before comparing the signature, so that one forged
frame with timestamp 2**48-1 locks every later genuine frame out):

1. the SHA-256 signature is computed and compared first (constant time); a frame whose
   signature does not verify is refused and changes nothing;
2. only then is the timestamp judged, against the link's own history and monotonic time,
   never against the wall clock (an NTP step, or a topside PC whose clock runs fast, must not
   lock the vehicle out): refused if it is not newer than the last accepted one of its
   (link id, system, component) stream (a replay); if it opens a new stream more than 60 s
   behind our own timestamp (pymavlink's and ArduPilot's rule) or more than
   :data:`MAX_NEW_STREAM_AHEAD_S` ahead of it (a clock off by more than a day); or if a known
   stream runs more than :data:`MAX_AHEAD_S` ahead of the monotonic time elapsed since its first
   accepted frame (a stream cannot stamp faster than time passes);
3. only a frame that passed both updates any state: its stream's timestamp and our own
   outgoing timestamp (raised to it, as pymavlink and ArduPilot do).

Our own outgoing timestamp starts at the wall clock when signing is turned on and then follows
monotonic time (:func:`refresh_timestamp`), raised to every accepted frame: a wall-clock step
after start changes nothing, and a companion restarted with its clock an hour behind catches up
with the vehicle's stream at its first accepted frame (the vehicle's timestamp is at least the
last one it accepted from us), so its commands are newer than the last ones ArduSub saw.

So no frame made without the key can change the signing state, and neither can a signed
frame from an implausible future.
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import os
import re
import stat
import struct
import time
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from companion.config import ConfigError, resolve

__all__ = ["SigningKey", "load_key", "write_key_file", "apply_signing", "refresh_timestamp",
           "signing_timestamp", "timestamp_time", "refused_counts", "describe",
           "verify_signed_frame", "KEY_BYTES", "RADIO_STATUS_ID", "MAX_AHEAD_S"]

log = logging.getLogger(__name__)

KEY_BYTES = 32
RADIO_STATUS_ID = 109          #: the only message ArduPilot accepts unsigned once signing is on
_EPOCH_2015 = 1420070400       #: MAVLink signing timestamps count from 2015-01-01 00:00 UTC
_HEX_KEY = re.compile(r"^[0-9a-fA-F]{64}$")
_MIN_PASSPHRASE = 8
_MAX_KEY_FILE = 4096
_UNITS_PER_S = 100_000          #: signing timestamps count 10 us units
_NEW_STREAM_BEHIND = 60 * _UNITS_PER_S   #: a new stream may start at most 60 s behind us
_SIG_BLOCK = struct.Struct("<BIH")       #: link id, timestamp low 32 bits, high 16 bits
#: A known stream whose timestamp runs more than this many seconds ahead of the monotonic time
#: since its first accepted frame is refused. (Before: ahead of the wall clock.) Both ends of this project stamp from the wall clock (signing_timestamp),
#: plus 10 us per frame sent, so a genuine peer is ahead only by the difference of the two
#: clocks; ArduPilot and pymavlink already refuse a new stream more than 60 s behind their own
#: timestamp, i.e. the two clocks must agree within a minute for the link to come up at all.
MAX_AHEAD_S = 60.0
#: A new stream may open at most this far ahead of our own timestamp (a peer's clock a day off)
MAX_NEW_STREAM_AHEAD_S = 86400.0


@dataclass(frozen=True)
class SigningKey:
    """A 32-byte signing key and the file it came from; ``repr`` never shows the key."""

    secret: bytes
    source: str = ""

    def __post_init__(self) -> None:
        if len(self.secret) != KEY_BYTES:
            raise ValueError(f"a MAVLink signing key has {KEY_BYTES} bytes")

    def __repr__(self) -> str:
        return f"SigningKey(source={self.source!r})"

    __str__ = __repr__


def load_key(path: str | os.PathLike[str]) -> SigningKey:
    """Read a signing key file; one-line :class:`ConfigError` if it is missing, unsafe or bad.

    The file must be a regular file readable by this process and by no group or other user
    (mode 0600 or 0400).
    """
    p = resolve(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        raise ConfigError(f"{p}: signing key file not found") from None
    except OSError as exc:
        raise ConfigError(f"{p}: signing key file cannot be read: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):
        raise ConfigError(f"{p}: signing key must be a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise ConfigError(f"{p}: signing key file has mode {mode:04o}: it must be readable by the "
                          f"service user only (chmod 600 {p})")
    if st.st_size > _MAX_KEY_FILE:
        raise ConfigError(f"{p}: signing key file is {st.st_size} bytes: must hold 64 hex digits "
                          f"or a passphrase (at most {_MAX_KEY_FILE} bytes)")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{p}: signing key file cannot be read: {exc.strerror or exc}") from None
    try:
        text = raw.decode("utf-8").strip()
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: signing key file must be text: 64 hex digits or a passphrase") from None
    if _HEX_KEY.match(text):
        secret = bytes.fromhex(text)
    elif len(text) >= 32 and re.fullmatch(r"[0-9a-fA-F]+", text):
        raise ConfigError(f"{p}: signing key has {len(text)} hex digits: a key has exactly 64")
    elif len(text) >= _MIN_PASSPHRASE and "\n" not in text:
        secret = hashlib.sha256(text.encode("utf-8")).digest()
    else:
        raise ConfigError(f"{p}: signing key file must hold 64 hex digits or one passphrase line "
                          f"of at least {_MIN_PASSPHRASE} characters")
    return SigningKey(secret, str(p))


def write_key_file(path: str | os.PathLike[str], secret: bytes | None = None) -> SigningKey:
    """Create a key file (mode 0600) holding ``secret`` (default: 32 random bytes) as hex."""
    secret = os.urandom(KEY_BYTES) if secret is None else bytes(secret)
    key = SigningKey(secret, str(path))
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, (secret.hex() + "\n").encode())
    finally:
        os.close(fd)
    return key


def signing_timestamp(now: float | None = None) -> int:
    """The MAVLink signing timestamp (10 us units since 2015-01-01) for wall time ``now``."""
    t = time.time() if now is None else now
    return int(max(t - _EPOCH_2015, 0.0) * _UNITS_PER_S)


def timestamp_time(stamp: int) -> float:
    """The wall time (s since 1970) a signing timestamp stands for: :func:`signing_timestamp`'s inverse."""
    return int(stamp) / _UNITS_PER_S + _EPOCH_2015


def verify_signed_frame(mav: Any, msgbuf: bytes | bytearray, src_system: int,
                        src_component: int, *, max_ahead_s: float = MAX_AHEAD_S,
                        now: float | None = None) -> bool:
    """Judge one signed MAVLink 2 frame (``msgbuf`` ends with the 13-byte signature block).

    True only if the signature verifies under ``mav.signing.secret_key`` and the timestamp passes
    the rules of the module docstring (item 2); ``now`` is monotonic time (default
    ``time.monotonic()``). Only then are ``mav.signing.stream_timestamps[stream]`` and
    ``mav.signing.timestamp`` updated; a refused frame changes no state at all (the caller counts it).
    """
    s = mav.signing
    if s.secret_key is None or len(msgbuf) < 13:
        return False
    h = hashlib.sha256()
    h.update(s.secret_key)
    h.update(bytes(msgbuf[:-6]))
    if not hmac.compare_digest(h.digest()[:6], bytes(msgbuf[-6:])):
        return False
    link_id, tlow, thigh = _SIG_BLOCK.unpack(bytes(msgbuf[-13:-6]))
    timestamp = tlow | (thigh << 32)
    stream = (link_id, int(src_system), int(src_component))
    mono = time.monotonic() if now is None else now
    anchors = _anchors(s)
    last = s.stream_timestamps.get(stream)
    if last is not None:
        if timestamp <= last:
            return False                                  # replayed or reordered
        ts0, t0 = anchors.get(stream, (last, mono))
        if timestamp > ts0 + int((mono - t0 + max_ahead_s) * _UNITS_PER_S):
            return False                                  # stamps faster than time passes
    else:
        if timestamp + _NEW_STREAM_BEHIND < s.timestamp:
            return False                                  # a new stream from the past
        if timestamp > int(s.timestamp) + int(MAX_NEW_STREAM_AHEAD_S * _UNITS_PER_S):
            return False                                  # a clock more than a day off
        anchors[stream] = (timestamp, mono)
    s.stream_timestamps[stream] = timestamp
    s.timestamp = max(int(s.timestamp), timestamp)
    return True


def _anchors(s: Any) -> dict[tuple[int, int, int], tuple[int, float]]:
    """Each stream's first accepted timestamp and the monotonic time it came (kept on the
    parser's signing state, created on first use)."""
    a = getattr(s, "rov_anchors", None)
    if a is None:
        a = s.rov_anchors = {}
    return a


def apply_signing(mav: Any, key: SigningKey, *, link_id: int = 0, sign_outgoing: bool = True,
                  accept_unsigned: Iterable[int] = (), max_ahead_s: float = MAX_AHEAD_S) -> None:
    """Turn signing on in a pymavlink ``MAVLink`` object (parser and encoder).

    Unsigned frames are refused except the message ids in ``accept_unsigned``; wrongly signed,
    replayed and far-future (``max_ahead_s``) frames are always refused, in the order of the
    module docstring: a frame changes the signing state only once its signature verified.
    The check is bound to this ``mav`` object only (its ``check_signature``); pymavlink and
    other parsers are not touched. Refused frames become pymavlink ``BAD_DATA`` ("Invalid
    signature") and are counted by pymavlink's ``decode`` (see :func:`refused_counts`).
    """
    allowed = frozenset(int(i) for i in accept_unsigned)
    ahead = float(max_ahead_s)

    def allow_unsigned(_mav: Any, msg_id: int) -> bool:
        return msg_id in allowed

    def check_signature(self: Any, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        return verify_signed_frame(self, msgbuf, src_system, src_component, max_ahead_s=ahead)

    s = mav.signing
    s.secret_key = key.secret
    s.sign_outgoing = sign_outgoing
    s.allow_unsigned_callback = allow_unsigned
    s.link_id = int(link_id) & 0xFF
    s.timestamp = max(int(s.timestamp or 0), signing_timestamp())
    s.rov_base = (int(s.timestamp), time.monotonic())    # from here on, our clock is monotonic
    mav.check_signature = types.MethodType(check_signature, mav)


def refresh_timestamp(mav: Any, now: float | None = None) -> None:
    """Keep the outgoing timestamp moving with monotonic time ``now`` since signing was turned on.

    pymavlink adds one unit (10 us) per signed frame sent, so a link that sends fewer than
    100 000 frames a second falls behind real time; a receiver that (re)starts later refuses a new
    stream more than a minute behind its own clock. The wall clock is read only once, when
    signing is turned on: a later step of it moves nothing.
    """
    s = mav.signing
    if s.secret_key is None:
        return
    base = getattr(s, "rov_base", None)
    if base is None:
        base = s.rov_base = (int(s.timestamp), time.monotonic())
    mono = time.monotonic() if now is None else now
    s.timestamp = max(int(s.timestamp), base[0] + int((mono - base[1]) * _UNITS_PER_S))


def refused_counts(mav: Any) -> tuple[int, int]:
    """(unsigned refused, wrongly signed / replayed / far-future) frames of a parser with signing on.

    pymavlink's ``decode`` adds one to ``badsig_count`` for every signed frame that our check
    refuses (then one to ``reject_count`` too unless its id may come unsigned) and one to
    ``reject_count`` for every refused unsigned frame.
    """
    s = mav.signing
    bad = int(s.badsig_count)
    return max(int(s.reject_count) - bad, 0), bad


def describe(key: SigningKey | None) -> str:
    """What may be logged about a key: where it came from, never its bytes."""
    return "off" if key is None else f"on (key file {Path(key.source).name or '?'})"
