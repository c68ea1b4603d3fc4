"""The companion's web page and API (companion.web): what BlueOS and Cockpit read, the page, Release,
the token, the stream, and bad input answered with an HTTP error, never a traceback.

Most tests drive the ASGI app in-process (Starlette's TestClient); the stream and flood tests run
the real uvicorn server in its thread on 127.0.0.1 and talk to it over sockets, with bounded waits.
"""

import json
import logging
import re
import select
import socket
import threading
import time
from types import SimpleNamespace

import warnings

import httpx
import numpy as np
import pytest

with warnings.catch_warnings():     # Starlette's TestClient announces a move to httpx2; httpx works
    warnings.simplefilter("ignore", DeprecationWarning)
    from fastapi.testclient import TestClient

from companion.safety.supervisor import Mode
from companion.service.companion import Companion
from companion.service.flight import TickReport
from companion.service.settings import TRAJECTORIES, load_companion_config
from companion.web import register
from companion.web.app import STATIC, create_app
from companion.web.server import WebError, WebServer
from companion.web.state import PATH_HZ, SnapshotPublisher, WebLink

TOKEN = "a-token-of-twenty-chars"


@pytest.fixture(scope="module")
def cfg():
    return load_companion_config("companion.yaml", web_token=TOKEN)


@pytest.fixture
def companion(cfg):
    return Companion(cfg)


def tick(companion, now=1.0, **report):
    """What the end of a tick does for the page: take the page's requests, publish a snapshot."""
    companion._take_web_requests()
    rep = TickReport(now, companion.supervisor.mode, **report)
    return companion._publisher.publish(companion, rep)


class Ticker:
    """The companion's tick in a thread, as far as the page sees it: requests taken, snapshots
    published, every ``period`` s (a bounded wait on an event, not a sleep for syncing)."""

    def __init__(self, companion, period=0.02):
        self.companion, self.period = companion, period
        self.stop = threading.Event()
        self.ticks = 0
        self.thread = threading.Thread(target=self.run, daemon=True)

    def run(self):
        while not self.stop.wait(self.period):
            self.ticks += 1
            tick(self.companion, now=self.ticks * self.period)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(5)


@pytest.fixture
def client(companion):
    app, stats = create_app(companion.web, lambda: companion.cfg)
    with TestClient(app) as c:
        c.stats = stats
        yield c


# -- what BlueOS and Cockpit read -------------------------------------------------------------
def test_register_service_answers_what_the_blueos_helper_reads(client):
    r = client.get("/register_service")
    assert r.status_code == 200
    d = r.json()
    for key in ("name", "description", "icon", "company", "version", "webpage", "api"):
        assert isinstance(d[key], str) and d[key], key
    assert d["works_in_relative_paths"] is True and d["api"] == "/docs"
    assert re.fullmatch(r"\d+\.\d+\.\d+", d["version"])
    assert client.get(d["extras"]["cockpit"]).status_code == 200
    assert client.get("/docs").status_code == 200 and client.get("/openapi.json").status_code == 200


def test_cockpit_extras_offer_the_page_as_a_widget_and_release_as_an_http_action(client):
    d = client.get(register.COCKPIT_EXTRAS_PATH).json()
    assert d["target_system"] == "Cockpit" and d["target_cockpit_api_version"]
    (widget,) = d["widgets"]
    assert widget["iframe_url"] == "/" and client.get(widget["iframe_icon"]).status_code == 200
    (action,) = d["actions"]
    assert action["type"] == "http-request" and action["config"]["method"] == "POST"
    url = action["config"]["url"]
    assert url == f"http://{{{{ vehicle-address }}}}/extensionv2/{register.sanitized_name()}/api/release"
    assert client.post("/api/release", content=action["config"]["body"],
                       headers=action["config"]["headers"]).status_code == 202


# -- the page -------------------------------------------------------------------------------
def test_the_page_loads_everything_from_the_companion_by_relative_urls(client):
    r = client.get("/")
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    html = r.text
    refs = re.findall(r'(?:src|href)="([^"]+)"', html)
    assert refs and all(not ref.startswith(("/", "http:", "https:", "//")) for ref in refs), refs
    for ref in refs:
        assert client.get("/" + ref).status_code == 200, ref
    js = (STATIC / "app.js").read_text()
    urls = re.findall(r'(?:fetch|EventSource)\(\s*"([^"]+)"', js)
    assert set(urls) == {"api/path", "api/stream", "api/release", "api/mission", "api/settings"}
    for text in (html, js, (STATIC / "style.css").read_text()):
        assert "http://" not in text and "https://" not in text     # no CDN, nothing from outside


def test_state_is_503_before_the_first_tick_then_the_snapshot(client, companion):
    assert client.get("/api/state").status_code == 503
    tick(companion)
    d = client.get("/api/state").json()
    assert d["supervisor"] == "WAIT_LINK" and d["armed"] is False
    assert d["position"] is None and d["error_m"] is None      # no position: none shown, not 0,0,0
    assert d["mission"]["trajectory"] == "sine" and d["error_kind"] == "believed"


def test_the_snapshot_shows_no_position_before_a_position_source_and_samples_the_path():
    link = WebLink()
    pub = SnapshotPublisher(link)
    comp = SimpleNamespace(
        counters=SimpleNamespace(releases={}), supervisor=SimpleNamespace(
            mode=Mode.ACTIVE, reason="engaged", refused="", release_cause=""),
        reference=None, gates=SimpleNamespace(has_position=False), output=None, vehicle_mode=19,
        armed=True, kalman=None, health=None, refusal=SimpleNamespace(line=""),
        cfg=load_companion_config("companion.yaml"))
    x = np.zeros(12)
    s = pub.publish(comp, TickReport(0.0, Mode.ACTIVE, x=x))
    assert s.position is None and s.path_n == 0 and s.vehicle_mode == "MANUAL"
    comp.gates.has_position = True
    for k in range(40):                                       # 2 s at 20 Hz
        x = np.r_[0.1 * k, 0.0, 5.0, np.zeros(9)]
        s = pub.publish(comp, TickReport(k * 0.05, Mode.ACTIVE, x=x, x_ref=x + 0.3))
    assert s.position == (3.9, 0.0, 5.0) and s.error_m == pytest.approx(0.3 * 3 ** 0.5, abs=1e-3)
    assert s.path_n == pytest.approx(2.0 * PATH_HZ, abs=1)
    comp.counters.releases = {"released from the web page": 1}
    comp.supervisor.release_cause = "released from the web page"
    s = pub.publish(comp, TickReport(2.0, Mode.RELEASING, x=x))
    assert [e.cause for e in s.releases] == ["released from the web page"]
    json.dumps(s.state(), allow_nan=False)


# -- Release and the token ------------------------------------------------------------------
def test_release_needs_no_token_and_is_taken_by_the_next_tick(client, companion):
    r = client.post("/api/release")
    assert r.status_code == 202 and r.json()["accepted"] is True
    companion._take_web_requests()
    assert companion._release_pressed is True
    assert companion._inputs(1.0, np.zeros(12)).operator_release is True
    companion._take_web_requests()                  # taken once: the next tick sees nothing
    assert companion._release_pressed is False


@pytest.mark.parametrize("headers,status", [
    ({}, 401), ({"Authorization": "Bearer "}, 401), ({"Authorization": "Basic eDp5"}, 401),
    ({"Authorization": "Bearer not-the-token-at-all"}, 403)])
def test_a_settings_change_without_the_token_is_refused(client, companion, headers, status):
    for path, body in (("/api/mission", {"trajectory": "helix"}),
                       ("/api/settings", {"mission.duration": 30})):
        r = client.post(path, json=body, headers=headers)
        assert r.status_code == status, (path, r.text)
    assert companion.cfg.trajectory == "sine" and companion.cfg.duration == 100.0


def test_without_a_configured_token_the_page_changes_nothing(cfg):
    import dataclasses

    comp = Companion(dataclasses.replace(cfg, web_token=None))
    app, _ = create_app(comp.web, lambda: comp.cfg)
    with TestClient(app) as c:
        r = c.post("/api/mission", json={"trajectory": "helix"}, headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 403 and "web.token is not set" in r.json()["detail"]
        assert c.get("/api/settings").json()["token_configured"] is False


def test_with_the_token_the_mission_changes_at_the_tick_between_engagements(client, companion):
    auth = {"Authorization": f"Bearer {TOKEN}"}
    assert client.get("/api/settings").json()["trajectories"] == list(TRAJECTORIES)
    with Ticker(companion):
        r = client.post("/api/mission", json={"trajectory": "helix"}, headers=auth)
        assert r.status_code == 200, r.text
        assert companion.cfg.trajectory == "helix"
        assert companion.flight.cfg is companion.cfg and companion.engage_gates.cfg is companion.cfg
        r = client.post("/api/settings", json={"mission.duration": 30, "mission.placement": "absolute"},
                        headers=auth)
        assert r.status_code == 200 and r.json()["settings"]["mission.duration"] == 30.0
        for body, word in (({"mission.trajectory": "loop"}, "must be one of"),
                           ({"limits.max_depth": 300}, "cannot be changed here"),
                           ({"mission.duration": -1}, "mission.duration")):
            r = client.post("/api/settings", json=body, headers=auth)
            assert r.status_code == 400 and word in r.json()["detail"] and "\n" not in r.json()["detail"]
        companion.supervisor.mode = Mode.ACTIVE          # engaged: no change under the flight
        r = client.post("/api/mission", json={"trajectory": "sine"}, headers=auth)
        assert r.status_code == 409 and companion.cfg.trajectory == "helix"


# -- bad input ------------------------------------------------------------------------------
def test_bad_input_gets_an_http_error_never_a_traceback(client, caplog):
    auth = {"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"}
    with caplog.at_level(logging.DEBUG):
        assert client.post("/api/settings", content=b"{not json", headers=auth).status_code == 400
        assert client.post("/api/mission", content=b"[1, 2]", headers=auth).status_code == 400
        assert client.post("/api/settings", content=b"\xff\xfe", headers=auth).status_code == 400
        assert client.post("/api/settings", content=b"x" * 100_000, headers=auth).status_code == 413

        def chunks():                              # no Content-Length: counted as it arrives
            for _ in range(100):
                yield b"x" * 1000

        assert client.post("/api/settings", content=chunks(), headers=auth).status_code == 413
        assert client.get("/api/nothing").status_code == 404
        assert client.put("/api/release").status_code == 405
    assert "Traceback" not in caplog.text


def test_a_handler_that_raises_is_one_log_line_and_a_500(client, companion, caplog, monkeypatch):
    def broken():
        raise RuntimeError("snapshot bug")

    monkeypatch.setattr(companion.web, "latest", broken)
    with caplog.at_level(logging.ERROR):
        r = client.get("/api/state")
    assert r.status_code == 500 and client.stats.errors == 1
    lines = [rec for rec in caplog.records if "snapshot bug" in rec.getMessage()]
    assert len(lines) == 1 and lines[0].exc_info is None and "Traceback" not in caplog.text


@pytest.mark.integration
def test_a_flood_of_posts_is_answered_429_and_release_still_gets_through_after(client):
    codes = [client.post("/api/release").status_code for _ in range(200)]
    assert codes.count(202) >= 20 and codes.count(429) >= 100 and set(codes) <= {202, 429}
    deadline = time.monotonic() + 5.0
    while client.post("/api/release").status_code != 202:     # the bucket refills (10 a second)
        assert time.monotonic() < deadline
        time.sleep(0.05)  # pacing requests to a rate limiter, not syncing


# -- the real server: stream rate, a reader that stops, raw garbage -------------------------
@pytest.fixture
def served(companion):
    app, stats = create_app(companion.web, lambda: companion.cfg, send_timeout=1.0)
    server = WebServer(app, "127.0.0.1", 0, send_buffer=8192)
    server.start()
    try:
        yield server, stats
    finally:
        server.stop()


def sse_events(url, seconds):
    """The 'state' events read from ``url`` within ``seconds`` (bounded by the read timeout)."""
    events = []
    deadline = time.monotonic() + seconds
    with httpx.stream("GET", url, timeout=5.0) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line.startswith("data: "):
                events.append(json.loads(line[6:]))
            if time.monotonic() > deadline:
                break
    return events


def test_a_client_that_opens_on_a_snapshot_is_not_sent_it_again():
    """The stream's open queues the latest snapshot; the next push must not queue it twice (the
    5 Hz stream test once read seq 4, 4, 9, ...)."""
    from companion.web.app import WebStats, _Streams

    class Snap:
        path_n = 0

        def __init__(self, seq):
            self.seq = seq

        def state(self):
            return {"seq": self.seq}

        def path_tail(self, n):
            return []

    latest = [Snap(3)]
    link = SimpleNamespace(latest=lambda: latest[0])
    streams = _Streams(link, WebStats(), hz=10.0, max_clients=4, queue=8, send_timeout=1.0)
    old = streams.open()
    streams.push()                       # seq 3 went out when `old` opened
    latest[0] = Snap(4)
    new = streams.open()                 # opens on seq 4
    streams.push()
    latest[0] = Snap(5)
    streams.push()

    def seqs(c):
        out = []
        while not c.queue.empty():
            out.append(json.loads(c.queue.get_nowait().split(b"data: ", 1)[1])["seq"])
        return out
    assert seqs(old) == [3, 4, 5] and seqs(new) == [4, 5]


@pytest.mark.integration
def test_the_stream_pushes_each_new_snapshot_at_5_hz_or_more(served, companion):
    server, stats = served
    with Ticker(companion):
        t = time.monotonic()
        events = sse_events(server.url + "api/stream", 2.0)
        rate = len(events) / (time.monotonic() - t)
    assert rate >= 5.0, rate
    seqs = [e["seq"] for e in events]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert stats.streamed == 1


@pytest.mark.integration
def test_a_stream_client_that_stops_reading_is_dropped(served, companion, caplog):
    server, stats = served
    companion.supervisor._refused = "x" * 20_000        # big snapshots fill the buffers in a second
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", server.port))
    sock.sendall(b"GET /api/stream HTTP/1.1\r\nHost: x\r\n\r\n")
    try:
        with Ticker(companion), caplog.at_level(logging.INFO):
            deadline = time.monotonic() + 20.0
            while stats.dropped == 0 or stats.streams != 0:
                assert time.monotonic() < deadline, (stats, "never dropped")
                select.select([], [], [], 0.05)         # a bounded wait, the socket never read
            # the server is still there for everyone else
            assert httpx.get(server.url + "api/state", timeout=5).status_code == 200
    finally:
        sock.close()
    assert "stream client was dropped" in caplog.text and "Traceback" not in caplog.text


def test_too_many_streams_are_refused_with_503(companion):
    app, stats = create_app(companion.web, lambda: companion.cfg, max_streams=2)
    server = WebServer(app, "127.0.0.1", 0)
    server.start()
    socks = []
    try:
        tick(companion)
        for _ in range(2):
            s = socket.create_connection(("127.0.0.1", server.port), timeout=5)
            s.sendall(b"GET /api/stream HTTP/1.1\r\nHost: x\r\n\r\n")
            assert s.recv(4096).startswith(b"HTTP/1.1 200")
            socks.append(s)
        assert httpx.get(server.url + "api/stream", timeout=5).status_code == 503
    finally:
        for s in socks:
            s.close()
        server.stop()


def test_garbage_on_the_socket_is_a_400_and_the_server_serves_on(served, companion, caplog):
    server, _ = served
    tick(companion)
    with caplog.at_level(logging.DEBUG):
        for junk in (b"\x00\xff garbage\r\n\r\n", b"GET / HTTP/1.1\r\nHost: x\r\nX: " + b"a" * 40_000,   # a head that never ends
                     b"POST /api/release HTTP/1.1\r\nHost: x\r\nContent-Length: zz\r\n\r\n"):
            with socket.create_connection(("127.0.0.1", server.port), timeout=5) as s:
                s.sendall(junk)
                assert s.recv(4096).split(b" ")[1] in (b"400", b"413", b"431"), junk[:20]
        assert httpx.get(server.url + "api/state", timeout=5).status_code == 200
    assert "Traceback" not in caplog.text


def test_a_port_in_use_is_one_line(served):
    server, _ = served
    app, _ = create_app(WebLink(), lambda: None)
    with pytest.raises(WebError) as err:
        WebServer(app, "127.0.0.1", server.port).start()
    assert f"cannot listen on 127.0.0.1:{server.port}" in str(err.value) and "\n" not in str(err.value)
