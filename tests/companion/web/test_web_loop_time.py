"""The page's work goes in the control loop's idle time: the stream pusher is woken by the tick's
publish (at most at the stream's rate), not by a timer of its own that lands inside ticks; and a
server stopped with browsers still reading ends their streams without a traceback."""

import logging
import socket
import time

import pytest

from companion.safety.supervisor import Mode
from companion.service.companion import Companion
from companion.service.flight import TickReport
from companion.service.settings import load_companion_config
from companion.web.app import create_app
from companion.web.server import WebServer
from companion.web.state import WebLink


def test_publish_wakes_the_pusher_at_most_at_its_rate_on_average():
    link, woken = WebLink(), []
    comp = Companion(load_companion_config("companion.yaml"))
    link.on_publish(lambda: woken.append(time.monotonic()), 0.1)
    snap = comp._publisher.publish(comp, TickReport(0.0, Mode.WAIT_LINK))
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:           # publishes as fast as it can for 1 s
        link.publish(snap)
    assert 9 <= len(woken) <= 12, len(woken)
    link.on_publish(None)
    link.publish(snap)
    assert len(woken) <= 12


def open_streams(port, n):
    socks = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=5)
        s.sendall(b"GET /api/stream HTTP/1.1\r\nHost: x\r\n\r\n")
        assert s.recv(4096).startswith(b"HTTP/1.1 200")
        socks.append(s)
    return socks


@pytest.mark.integration
def test_without_publishes_the_pusher_sleeps_and_each_publish_is_pushed(caplog):
    comp = Companion(load_companion_config("companion.yaml"))
    comp._publisher.publish(comp, TickReport(0.0, Mode.WAIT_LINK))
    app, stats = create_app(comp.web, lambda: comp.cfg)
    server = WebServer(app, "127.0.0.1", 0)
    server.start()
    streams = app.app.state.streams
    socks = open_streams(server.port, 2)
    try:
        t = time.monotonic()
        while time.monotonic() - t < 0.5:            # no tick: nothing wakes the pusher
            socks[0].settimeout(0.05)
            try:
                socks[0].recv(65536)
            except socket.timeout:
                pass
        assert streams.wakeups == 0
        for k in range(3):                            # each tick's publish (0.1 s apart) is pushed
            comp._publisher.publish(comp, TickReport(0.1 * k, Mode.WAIT_LINK))
            for s in socks:
                s.settimeout(5)
                assert b"event: state" in s.recv(65536)
            time.sleep(0.11)          # the ticks' spacing at the stream's rate, not a synchronisation
        assert streams.wakeups == 3
        with caplog.at_level(logging.INFO):
            server.stop()                             # two browsers still reading
    finally:
        for s in socks:
            s.close()
    assert "Traceback" not in caplog.text and "Exception in ASGI" not in caplog.text
