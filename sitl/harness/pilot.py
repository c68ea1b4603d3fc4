"""``python -m sitl.harness.pilot``: a scripted topside pilot for rehearsing on ``rov-sitl``.

What a QGroundControl pilot does on the first dive, as one bounded script: it heartbeats as
QGroundControl does (system 255, component 190; the companion's ``link.topside: required``
needs a topside), waits until the companion says STANDBY (its ``ROV_STATE`` NAMED_VALUE_FLOAT,
companion.service.gcs), arms, selects GUIDED, lets the companion fly for ``--fly`` seconds
(printing the companion's believed error, ``ROV_ERR``, and every STATUSTEXT, the vehicle's
and the companion's), then selects
MANUAL and disarms. With ``--joystick`` it also sends neutral MANUAL_CONTROL at 10 Hz, as QGC
does with a joystick enabled (on ArduSub 4.5 that writes channels 9-11, which are thrusters 1-3
in passthrough: rehearse 4.5 without it, see the README).

One line per event on stdout; exit 0 when the companion engaged, flew and released on the
pilot's MANUAL, 1 when a step did not happen within its bound, 2 on bad arguments. It connects
to 127.0.0.1 only.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from typing import Callable

from pymavlink import mavutil

from companion.service.gcs import STATE_CODES
from companion.safety.supervisor import Mode
from companion.ui import cliargs
from companion.vehicle.ardusub import GUIDED, MANUAL
from sitl.harness.clients import MavClient

COMPANION = 255                              # the companion's system id (link.source_system)


class Pilot:
    def __init__(self, port: int, joystick: bool, out: Callable[[str], None] = print) -> None:
        self.client = MavClient(port, source_system=255, source_component=190, heartbeat=False)
        self.joystick = joystick
        self.out = out
        self.state: int | None = None
        self.error: float | None = None
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._beat, daemon=True)

    def _beat(self) -> None:
        """QGC's heartbeat at 1 Hz and, with a joystick, neutral MANUAL_CONTROL at 10 Hz."""
        k = 0
        while not self.stop.is_set():
            with self.lock:
                if k % 10 == 0:
                    self.client.heartbeat()
                if self.joystick:
                    self.client.manual_control()
            k += 1
            self.stop.wait(0.1)          # the streams' own period

    def _read(self, seconds: float, until: Callable[[], bool] | None = None) -> bool:
        """Read the companion's values and messages for at most ``seconds``; True once ``until``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if until is not None and until():
                return True
            m = self.client.conn.recv_match(type=["NAMED_VALUE_FLOAT", "STATUSTEXT"], blocking=True,
                                            timeout=0.2)
            if m is None:
                continue
            if m.get_type() == "STATUSTEXT":     # the vehicle's and the companion's (routed)
                self.out(f"pilot: STATUSTEXT: {m.text}")
            elif m.get_srcSystem() != COMPANION:
                continue
            elif m.name == "ROV_STATE":
                self.state = int(round(m.value))
            elif m.name == "ROV_ERR":
                self.error = float(m.value)
        return until is not None and until()

    def _in(self, mode: Mode) -> Callable[[], bool]:
        return lambda: self.state == STATE_CODES[mode]

    def fly(self, seconds: float, wait: float) -> int:
        self.thread.start()
        try:
            if not self._read(wait, self._in(Mode.STANDBY)):
                self.out(f"pilot: the companion did not say STANDBY within {wait:g} s")
                return 1
            self.out("pilot: the companion is in STANDBY; arming")
            with self.lock:
                ack = self.client.arm()
            if ack.result != mavutil.mavlink.MAV_RESULT_ACCEPTED:
                self.out(f"pilot: arming refused (MAV_RESULT {ack.result})")
                return 1
            self.out("pilot: armed; selecting GUIDED")
            with self.lock:
                self.client.set_mode(GUIDED)
            if not self._read(10.0, self._in(Mode.ACTIVE)):
                self.out("pilot: the companion did not engage within 10 s")
                return 1
            self.out(f"pilot: the companion flies; selecting MANUAL in {seconds:g} s")
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                self._read(min(5.0, end - time.monotonic()))
                if self.state != STATE_CODES[Mode.ACTIVE]:
                    self.out("pilot: the companion released before the pilot took over")
                    return 1
                self.out("pilot: believed error " + ("-" if self.error is None else f"{self.error:.2f} m"))
            with self.lock:
                self.client.set_mode(MANUAL)
            if not self._read(10.0, self._in(Mode.STANDBY)):
                self.out("pilot: the companion did not hand back within 10 s")
                return 1
            with self.lock:
                self.client.disarm()
            self.out("pilot: MANUAL, the companion in STANDBY; disarmed")
            return 0
        finally:
            self.stop.set()
            self.thread.join(2.0)
            self.client.close()


def main(argv: list[str] | None = None) -> int:
    p = cliargs.Parser(prog="python -m sitl.harness.pilot",
                       description="a scripted QGroundControl pilot for rehearsing on rov-sitl")
    p.add_argument("--port", type=cliargs.int_in(1, 65535, "a TCP port"), default=5761,
                   help="rov-sitl's TCP port for the pilot on 127.0.0.1 (default 5761: start rov-sitl "
                        "with a second --listen tcp:127.0.0.1:5761)")
    p.add_argument("--fly", type=cliargs.positive_float, default=60.0, metavar="S",
                   help="seconds the companion flies before the pilot selects MANUAL (default 60)")
    p.add_argument("--wait", type=cliargs.positive_float, default=120.0, metavar="S",
                   help="seconds to wait for the companion's STANDBY (default 120: a first compile)")
    p.add_argument("--joystick", action="store_true",
                   help="send neutral MANUAL_CONTROL at 10 Hz, as QGC with a joystick does")
    args = p.parse_args(argv)
    try:
        pilot = Pilot(args.port, args.joystick)
    except OSError as exc:
        print(f"pilot: cannot connect to tcp:127.0.0.1:{args.port}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    try:
        return pilot.fly(args.fly, args.wait)
    except AssertionError as exc:       # a bounded wait of the client (no COMMAND_ACK, ...)
        print(f"pilot: {str(exc).splitlines()[0]}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"pilot: the link to rov-sitl failed: {exc.strerror or exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
