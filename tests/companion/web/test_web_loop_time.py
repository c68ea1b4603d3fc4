"""A server stopped with browsers still reading ends their streams without a traceback in the
service (uvicorn cancels what is left after its graceful timeout)."""

import logging
import socket

import pytest

from companion.safety.supervisor import Mode
from companion.service.companion import Companion
from companion.service.flight import TickReport
from companion.service.settings import load_companion_config
from companion.web.app import create_app
from companion.web.server import WebServer


@pytest.mark.integration
def test_stopping_the_server_with_two_browsers_reading_logs_no_traceback(caplog):
    comp = Companion(load_companion_config("companion.yaml"))
    comp._publisher.publish(comp, TickReport(0.0, Mode.WAIT_LINK))
    app, stats = create_app(comp.web, lambda: comp.cfg)
    server = WebServer(app, "127.0.0.1", 0)
    server.start()
    socks = []
    try:
        for _ in range(2):
            s = socket.create_connection(("127.0.0.1", server.port), timeout=5)
            s.sendall(b"GET /api/stream HTTP/1.1\r\nHost: x\r\n\r\n")
            got = b""
            for _ in range(4):                       # head, retry, then the first event (chunks)
                got += s.recv(65536)
                if b"event: state" in got:
                    break
            assert b"event: state" in got
            socks.append(s)
        assert stats.streams == 2
        with caplog.at_level(logging.INFO):
            server.stop()
    finally:
        for s in socks:
            s.close()
    assert "Traceback" not in caplog.text and "Exception in ASGI" not in caplog.text
    assert stats.streams == 0
