"""MAVLink 2 message signing: the secret key file and the signing state of a pymavlink parser.

Signing (MAVLink 2 "message signing") appends to every frame a 48-bit timestamp (10 us units
since 2015-01-01) and the first 6 bytes of SHA-256(key + frame). A receiver with the key refuses
frames that are unsigned, signed with another key, or replayed (timestamp not newer than the last
one of that link/system/component). Both sides of this project use it the same way:

- the companion (:class:`companion.link.Link`, ``link.signing_key`` in companion.yaml or
  ``rov-companion run --signing-key FILE``) refuses unsigned or wrongly signed vehicle frames, and
- the emulator (``rov-sitl --signing-key FILE``) refuses unsigned or wrongly signed commands,
  overrides and parameter writes (as ArduPilot does once a key is set; it accepts only the radio's
  unsigned RADIO_STATUS).

The key file holds either 64 hexadecimal digits (the 32-byte key itself) or a passphrase of at
least 8 characters, hashed with SHA-256 into the key (as MAVProxy's ``signing setup`` and
QGroundControl do). It must be readable by the service user only: a file that its group or
others may read or write is refused with one line naming the file and its mode. The key and the
passphrase are never logged, printed or put in an error message.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import stat
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

from companion.config import ConfigError, resolve

__all__ = ["SigningKey", "load_key", "write_key_file", "apply_signing", "refresh_timestamp",
           "signing_timestamp", "refused_counts", "describe", "KEY_BYTES", "RADIO_STATUS_ID"]

log = logging.getLogger(__name__)

KEY_BYTES = 32
RADIO_STATUS_ID = 109          #: the only message ArduPilot accepts unsigned once signing is on
_EPOCH_2015 = 1420070400       #: MAVLink signing timestamps count from 2015-01-01 00:00 UTC
_HEX_KEY = re.compile(r"^[0-9a-fA-F]{64}$")
_MIN_PASSPHRASE = 8
_MAX_KEY_FILE = 4096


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
    return int(max(t - _EPOCH_2015, 0.0) * 100_000)


def apply_signing(mav: Any, key: SigningKey, *, link_id: int = 0, sign_outgoing: bool = True,
                  accept_unsigned: Iterable[int] = ()) -> None:
    """Turn signing on in a pymavlink ``MAVLink`` object (parser and encoder).

    Unsigned frames are refused except the message ids in ``accept_unsigned``; wrongly signed
    and replayed frames are always refused. Refused frames become pymavlink ``BAD_DATA``
    ("Invalid signature") and are counted (see :func:`refused_counts`).
    """
    allowed = frozenset(int(i) for i in accept_unsigned)

    def allow_unsigned(_mav: Any, msg_id: int) -> bool:
        return msg_id in allowed

    s = mav.signing
    s.secret_key = key.secret
    s.sign_outgoing = sign_outgoing
    s.allow_unsigned_callback = allow_unsigned
    s.link_id = int(link_id) & 0xFF
    s.timestamp = max(int(s.timestamp or 0), signing_timestamp())


def refresh_timestamp(mav: Any) -> None:
    """Keep the outgoing timestamp at least at the wall clock.

    pymavlink adds one unit (10 us) per signed frame sent, so a link that sends fewer than
    100 000 frames a second falls behind the wall clock; a receiver that (re)starts later
    refuses a new stream more than a minute behind its own clock.
    """
    s = mav.signing
    if s.secret_key is not None:
        s.timestamp = max(int(s.timestamp), signing_timestamp())


def refused_counts(mav: Any) -> tuple[int, int]:
    """(unsigned refused, wrongly signed or replayed) frames of a parser with signing on."""
    s = mav.signing
    bad = int(s.badsig_count)
    return max(int(s.reject_count) - bad, 0), bad


def describe(key: SigningKey | None) -> str:
    """What may be logged about a key: where it came from, never its bytes."""
    return "off" if key is None else f"on (key file {Path(key.source).name or '?'})"
