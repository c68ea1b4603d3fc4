"""rov-bench loop measures the page's cost in one run: segments alternate between no server and
the page served to stream readers in another process, and the tick on and off is compared."""

from types import SimpleNamespace

import numpy as np
import pytest

from companion.safety.supervisor import Mode
from companion.service.companion import Companion
from companion.service.flight import TickReport
from companion.service.settings import load_companion_config
from sitl.bench.realtime import PageSegments, _page_cost


def test_the_page_cost_is_on_minus_off_for_the_median_and_the_p99():
    keys = ("tick_ms", "tick_call_ms", "tick_cpu_ms")
    per = {"off": {k: list(np.linspace(1.0, 2.0, 101)) for k in keys},
           "on": {k: list(np.linspace(1.2, 3.0, 101)) for k in keys}}
    cost = _page_cost(per, [0.0, 0.0, 0.0, 0.5])
    d = cost["tick_ms"]["difference"]
    assert d["median"] == pytest.approx(2.1 - 1.5) and d["p99"] == pytest.approx(2.982 - 1.99)
    assert cost["ticks"] == {"off": 101, "on": 101}
    assert cost["web_cpu_in_tick_ms"]["ticks_touched"] == 0.25 and cost["web_cpu_in_tick_ms"]["max"] == 0.5


@pytest.mark.integration
def test_the_segments_alternate_between_no_server_and_readers_on_the_page():
    comp = Companion(load_companion_config("companion.yaml"))
    comp._publisher.publish(comp, TickReport(0.0, Mode.WAIT_LINK))     # the stream's first event
    page = PageSegments(comp, readers=2, segment_s=0.3)
    page.start()
    try:
        assert page.wait_segments(4, timeout=30)
        phases = [p for p, _ in page.segments[:4]]
        assert phases == ["off", "on", "off", "on"], page.segments
        assert page.phase in ("off", "on", "switching")
    finally:
        page.stop()
    assert page.phase == "switching" and not page._thread.is_alive()
    assert page._readers.poll() == 0                       # the readers' process ended by itself
