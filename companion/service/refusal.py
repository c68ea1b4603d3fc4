"""A preflight refusal held rather than exited on: the service stays up and asks again.

``rov-companion run`` under systemd (``Restart=on-failure``) used to exit 2 on a refusal and be
restarted, its ExecStopPost restoring the vehicle each time, in a loop until the parameter was
fixed. With the hold, the service stays in PREFLIGHT and says the one-line fix where the pilot
looks: the journal (an ERROR when the line changes), STATUSTEXT (then and every
:data:`TEXT_EVERY_S`, so a ground station connected later sees it too), the web page and the
status line (:attr:`PreflightHold.line`). It reads the parameters again as soon as the vehicle
announces one of preflight's parameters (a GCS set it: ArduPilot sends the new PARAM_VALUE to
every link), and otherwise every :data:`RETRY_S`; never more often than :data:`MIN_RETRY_S`, so
that a flood of announcements cannot turn PREFLIGHT into a loop of blocking reads.
"""

from __future__ import annotations

import logging
import math
from typing import Any

from companion.vehicle.preflight import GCS_SYSID_NAMES, PARAMS_TO_READ

__all__ = ["PreflightHold", "RETRY_S", "MIN_RETRY_S", "TEXT_EVERY_S"]

log = logging.getLogger("companion.service")

#: s between two reads of a refused vehicle when nothing is announced
RETRY_S = 10.0
#: s at least between two reads, whatever is announced
MIN_RETRY_S = 1.0
#: s between two STATUSTEXTs of the same refusal
TEXT_EVERY_S = 30.0


class PreflightHold:
    """The refusal a service holds on (``line``; "" none) and when to read the vehicle again."""

    def __init__(self) -> None:
        self.line = ""
        self.refusals = 0           # preflights refused (the first and every retry)
        self._at = -math.inf        # when the last refusal was
        self._announced = 0         # the session's announcement count at that refusal
        self._texted = -math.inf

    def due(self, now: float, announced: int) -> bool:
        """Whether preflight may run now (always, until a refusal is held)."""
        if not self.line:
            return True
        since = now - self._at
        return since >= RETRY_S or (announced != self._announced and since >= MIN_RETRY_S)

    def refuse(self, now: float, line: str, announced: int, link: Any, gcs: Any) -> None:
        """Hold ``line``: the journal and the topside hear it; the next read asks the vehicle
        afresh (the values cached from this one are dropped)."""
        self.refusals += 1
        if line != self.line:
            log.error("%s: staying in PREFLIGHT, reading the parameters again when one changes "
                      "(or every %g s)", line, RETRY_S)
            self._texted = -math.inf
        if now - self._texted >= TEXT_EVERY_S:
            self._texted = now
            gcs.text("ERROR", line)
        self.line, self._at, self._announced = line, now, announced
        for name in list(PARAMS_TO_READ) + list(GCS_SYSID_NAMES):
            link.params.pop(name, None)

    def passed(self, gcs: Any) -> None:
        """Preflight passed: the refusal is over (said once, if there was one)."""
        if self.line:
            log.info("preflight passed after %d refusals (was: %s)", self.refusals, self.line)
            gcs.text("NOTICE", "preflight passed")
        self.line = ""
