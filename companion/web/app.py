"""The companion's web page and its API (FastAPI), served from the web thread (companion.web.server).

Routes (relative URLs throughout, so the page works under BlueOS's ``/extensionv2/<name>/``):

- ``GET /`` the page (``static/``: HTML, JS, CSS and the logo, no build step, nothing from a CDN);
- ``GET /register_service``, ``GET /cockpit_extras.json``: what BlueOS and Cockpit read
  (companion.web.register); ``/docs`` and ``/openapi.json``: FastAPI's own;
- ``GET /api/state``: the latest snapshot; ``GET /api/path``: the path, its reference and the
  mission's plan; ``GET /api/stream``: server-sent events, one snapshot every 1/``stream_hz`` s;
- ``POST /api/release``: always allowed, no token: the next tick releases through the supervisor
  (neutral, MANUAL, SERVO functions back) if engaged;
- ``GET /api/settings``; ``POST /api/settings``, ``POST /api/mission``: need ``web.token`` as
  ``Authorization: Bearer <token>`` (401 without, 403 wrong or none configured), and apply at the
  tick, never while engaged (409).

Bad input never reaches the service as a traceback: bodies over ``max_body`` are 413, POSTs above
``post_rate`` per second 429, streams beyond ``max_streams`` 503, malformed JSON 400 or 422, and
anything that raises anyway is one log line and a 500 (:class:`Guard`). A stream client that stops
reading is dropped: each has a bounded queue, and a full queue or a send that does not complete
within ``send_timeout`` ends its stream.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from fastapi import FastAPI, Request
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles

from companion.config import ConfigError
from companion.service.settings import TRAJECTORIES, WEB_SETTINGS, CompanionConfig, with_settings
from companion.web import register
from companion.web.state import SettingsRequest, Snapshot, WebLink

__all__ = ["create_app", "WebStats", "Guard", "STATIC"]

log = logging.getLogger("companion.web")

STATIC = Path(__file__).resolve().parent / "static"
#: a stream message carries the last this many path samples (a client that missed more re-reads /api/path)
TAIL = 10


@dataclass
class WebStats:
    """What the web side did, for tests and the log."""

    streams: int = 0             # stream clients now
    streamed: int = 0            # stream clients ever
    dropped: int = 0             # stream clients dropped for not reading
    refused: int = 0             # requests answered 413, 429 or 503 by the guard or the stream limit
    errors: int = 0              # requests that raised (500)
    releases: int = 0            # Release requests accepted


def _json(obj: Any) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()


def _error(status: int, detail: str) -> JSONResponse:
    return JSONResponse({"detail": detail}, status_code=status)


class _Bucket:
    """A token bucket: ``rate`` per second, ``burst`` at once."""

    def __init__(self, rate: float, burst: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.rate, self.burst, self.clock = rate, burst, clock
        self.tokens, self.t = burst, clock()

    def take(self) -> bool:
        now = self.clock()
        self.tokens = min(self.burst, self.tokens + (now - self.t) * self.rate)
        self.t = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            return True
        return False


class Guard:
    """The outermost ASGI layer: body size, POST rate, and no exception out of the app."""

    def __init__(self, app: Any, stats: WebStats, *, max_body: int, post_rate: float, post_burst: float) -> None:
        self.app = app
        self.stats = stats
        self.max_body = max_body
        self.bucket = _Bucket(post_rate, post_burst)

    async def _reply(self, send: Any, status: int, detail: str) -> None:
        body = _json({"detail": detail})
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode()), (b"connection", b"close")]})
        await send({"type": "http.response.body", "body": body})

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = dict(scope.get("headers") or [])
        length = headers.get(b"content-length")
        if length is not None:
            try:
                n = int(length)
            except ValueError:
                n = -1
            if n < 0 or n > self.max_body:
                self.stats.refused += 1
                await self._reply(send, 413 if n > self.max_body else 400,
                                  f"request body over {self.max_body} bytes" if n > self.max_body
                                  else "bad Content-Length")
                return
        if scope.get("method") in ("GET", "HEAD", "OPTIONS"):
            receive_app = receive
        else:        # the whole (small) body first, bounded: too large is a 413 before the app runs
            body = bytearray()
            while True:
                msg = await receive()
                if msg["type"] != "http.request":
                    return                             # the client went away
                body += msg.get("body", b"")
                if len(body) > self.max_body:
                    self.stats.refused += 1
                    await self._reply(send, 413, f"request body over {self.max_body} bytes")
                    return
                if not msg.get("more_body", False):
                    break
            if not self.bucket.take():     # after the body: a reply before it would reset the connection
                self.stats.refused += 1
                await self._reply(send, 429, "too many requests: slow down")
                return
            replayed = False

            async def receive_app() -> dict:
                nonlocal replayed
                if not replayed:
                    replayed = True
                    return {"type": "http.request", "body": bytes(body), "more_body": False}
                return await receive()
        started = False

        async def tracking_send(msg: dict) -> None:
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            await self.app(scope, receive_app, tracking_send)
        except Exception as exc:  # a bug in a handler: one line, a 500, the service flies on
            self.stats.errors += 1
            log.error("web: %s %s failed: %s: %s", scope.get("method"), scope.get("path"),
                      type(exc).__name__, exc)
            if not started:
                await self._reply(send, 500, "internal error (logged by the companion)")


class _Client:
    def __init__(self, size: int) -> None:
        self.queue: asyncio.Queue[bytes] = asyncio.Queue(maxsize=size)
        self.dropped = False
        self.seq = -1        # the last snapshot queued for it (each is sent once)


class _Streams:
    """Pushes the latest snapshot to every stream client at ``hz`` (see the module docstring)."""

    def __init__(self, link: WebLink, stats: WebStats, *, hz: float, max_clients: int, queue: int,
                 send_timeout: float) -> None:
        self.link, self.stats = link, stats
        self.period = 1.0 / hz
        self.max_clients = max_clients
        self.queue_size = queue
        self.send_timeout = send_timeout
        self.clients: set[_Client] = set()
        self._seq = -1

    def message(self, snap: Snapshot) -> bytes:
        body = snap.state()
        body["path_tail"] = snap.path_tail(min(TAIL, snap.path_n))
        return b"event: state\ndata: " + _json(body) + b"\n\n"

    def _drop(self, client: _Client, why: str) -> None:
        if not client.dropped:
            client.dropped = True
            self.stats.dropped += 1
            log.info("web: a stream client was dropped (%s)", why)

    async def run(self) -> None:
        while True:
            self.push()
            await asyncio.sleep(self.period)

    def push(self) -> None:
        """Queue the latest snapshot for every client that does not have it yet."""
        snap = self.link.latest()
        if snap is not None and snap.seq != self._seq and self.clients:
            self._seq = snap.seq
            msg = self.message(snap)
            for c in list(self.clients):
                if c.seq == snap.seq:     # a client that opened on this one has it
                    continue
                c.seq = snap.seq
                try:
                    c.queue.put_nowait(msg)
                except asyncio.QueueFull:
                    self._drop(c, "it stopped reading: its queue is full")

    def open(self) -> _Client | None:
        if len(self.clients) >= self.max_clients:
            return None
        c = _Client(self.queue_size)
        self.clients.add(c)
        self.stats.streams = len(self.clients)
        self.stats.streamed += 1
        snap = self.link.latest()
        if snap is not None:
            c.queue.put_nowait(self.message(snap))
            c.seq = snap.seq
        return c

    def close(self, c: _Client) -> None:
        self.clients.discard(c)
        self.stats.streams = len(self.clients)


class _EventStream(Response):
    """text/event-stream from one client's queue until it disconnects or is dropped."""

    def __init__(self, streams: _Streams, client: _Client) -> None:
        super().__init__(media_type="text/event-stream")
        self.streams, self.client = streams, client

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        streams, client = self.streams, self.client
        timeout = streams.send_timeout

        async def watch_disconnect() -> None:
            while (await receive())["type"] != "http.disconnect":
                pass

        gone = asyncio.ensure_future(watch_disconnect())
        try:
            await send({"type": "http.response.start", "status": 200,
                        "headers": [(b"content-type", b"text/event-stream"), (b"cache-control", b"no-cache"),
                                    (b"x-accel-buffering", b"no")]})
            chunk = b"retry: 1000\n\n"
            while not client.dropped:
                try:
                    await asyncio.wait_for(send({"type": "http.response.body", "body": chunk,
                                                 "more_body": True}), timeout)
                except asyncio.TimeoutError:
                    streams._drop(client, f"a send did not complete within {timeout:g} s")
                    break
                get = asyncio.ensure_future(client.queue.get())
                await asyncio.wait({get, gone}, return_when=asyncio.FIRST_COMPLETED)
                if gone.done():
                    get.cancel()
                    return
                chunk = get.result()
            if not gone.done():
                try:         # the client is dropped: end the response (bounded: it may not read)
                    await asyncio.wait_for(send({"type": "http.response.body", "body": b"",
                                                 "more_body": False}), 0.5)
                except asyncio.TimeoutError:
                    pass
        except asyncio.CancelledError:
            # the server is stopping with this browser still reading (uvicorn cancels what is
            # left after its graceful timeout): the stream just ends, no traceback in the service
            return
        finally:
            gone.cancel()
            streams.close(client)


def _client(request: Request) -> str:
    c = request.client
    return f"{c.host}:{c.port}" if c is not None else "?"


def create_app(link: WebLink, config: Callable[[], CompanionConfig], *, stream_hz: float = 10.0,
               max_streams: int = 8, stream_queue: int = 8, send_timeout: float = 2.0,
               max_body: int = 4096, post_rate: float = 10.0, post_burst: float = 20.0,
               settings_timeout: float = 2.0) -> tuple[Guard, WebStats]:
    """The page and its API over ``link``; ``config()`` is the service's current config.

    Returns the ASGI app (FastAPI behind :class:`Guard`) and its :class:`WebStats`.
    """
    stats = WebStats()
    streams = _Streams(link, stats, hz=stream_hz, max_clients=max_streams, queue=stream_queue,
                       send_timeout=send_timeout)

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        task = asyncio.ensure_future(streams.run())
        try:
            yield
        finally:
            task.cancel()

    app = FastAPI(title=register.NAME, version=register.version(), lifespan=lifespan,
                  description="The companion's live state, its path against the reference, Release, "
                              "and the mission (with web.token).")
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        return FileResponse(STATIC / "index.html", headers={"Cache-Control": "no-cache"})

    @app.get("/register_service", summary="What BlueOS's helper reads")
    def register_service() -> dict[str, Any]:
        return register.register_service()

    @app.get(register.COCKPIT_EXTRAS_PATH, summary="Cockpit's widgets and actions")
    def cockpit_extras() -> dict[str, Any]:
        return register.cockpit_extras()

    def latest() -> Snapshot | None:
        return link.latest()

    @app.get("/api/state", summary="The latest tick, as the page shows it")
    def state() -> Response:
        snap = latest()
        if snap is None:
            return _error(503, "the companion has not ticked yet")
        return Response(_json(snap.state()), media_type="application/json")

    @app.get("/api/path", summary="The path, its reference and the mission's plan")
    def path() -> Response:
        snap = latest()
        if snap is None:
            return _error(503, "the companion has not ticked yet")
        return Response(_json({"path_n": snap.path_n, "path": list(snap.path), "plan_id": snap.plan_id,
                               "plan": list(snap.plan)}), media_type="application/json")

    @app.get("/api/stream", summary="Server-sent events: one 'state' event per snapshot")
    def stream() -> Response:
        client = streams.open()
        if client is None:
            stats.refused += 1
            return _error(503, f"{max_streams} streams are open already")
        return _EventStream(streams, client)

    @app.post("/api/release", status_code=202, summary="Release: always allowed, no token")
    def release(request: Request) -> dict[str, Any]:
        who = _client(request)
        link.request_release(who)
        stats.releases += 1
        snap = latest()
        mode = snap.supervisor if snap is not None else "unknown"
        log.warning("web: Release pressed by %s (the companion is %s)", who, mode)
        return {"accepted": True, "supervisor": mode,
                "detail": "releasing at the next tick" if mode == "ACTIVE" else f"nothing engaged ({mode})"}

    def check_token(request: Request) -> JSONResponse | None:
        token = config().web_token
        given = request.headers.get("authorization", "")
        if not given.lower().startswith("bearer ") or not given[7:].strip():
            return JSONResponse({"detail": "a token is needed (Authorization: Bearer <web.token>)"},
                                status_code=401, headers={"WWW-Authenticate": "Bearer"})
        if token is None:
            return _error(403, "web.token is not set in companion.yaml: the page cannot change settings")
        if not hmac.compare_digest(given[7:].strip().encode(), token.encode()):
            return _error(403, "wrong token")
        return None

    def current(cfg: CompanionConfig) -> dict[str, Any]:
        return {name: getattr(cfg, field) for name, field in WEB_SETTINGS.items()}

    @app.get("/api/settings", summary="The settings the page may change, and the missions")
    def get_settings() -> dict[str, Any]:
        cfg = config()
        return {"settings": current(cfg), "trajectories": list(TRAJECTORIES),
                "token_configured": cfg.web_token is not None}

    def change(request: Request, changes: Any) -> Response:
        if not isinstance(changes, dict) or not changes:
            return _error(400, "the body must be a JSON object of settings, e.g. {\"mission.duration\": 60}")
        try:
            with_settings(config(), changes)     # checked here for the answer; applied by the tick
        except ConfigError as exc:
            return _error(400, str(exc))
        req = SettingsRequest(changes, who=_client(request))
        link.request_settings(req)
        if not req.done.wait(settings_timeout):
            return _error(503, f"the control loop did not take the change within {settings_timeout:g} s")
        if req.status != 200:
            return _error(req.status, req.message)
        log.info("web: %s changed %s", req.who, changes)
        return JSONResponse({"detail": req.message, "settings": current(config())})

    async def authorised_json(request: Request) -> tuple[Any, Response | None]:
        """The body of a change request as JSON, or the refusal to send (token, then JSON)."""
        denied = check_token(request)
        if denied is not None:
            return None, denied
        raw = await request.body()
        try:
            return json.loads(raw or b"null"), None
        except (ValueError, UnicodeDecodeError) as exc:
            return None, _error(400, f"malformed JSON: {exc}")

    @app.post("/api/settings", summary="Change settings (web.token); at the next engage, not while engaged")
    async def post_settings(request: Request) -> Response:
        changes, refused = await authorised_json(request)
        if refused is not None:
            return refused
        return await asyncio.to_thread(change, request, changes)

    @app.post("/api/mission", summary="Choose the mission (web.token): {\"trajectory\": NAME}")
    async def post_mission(request: Request) -> Response:
        body, refused = await authorised_json(request)
        if refused is not None:
            return refused
        if not isinstance(body, dict) or set(body) != {"trajectory"}:
            return _error(400, f"the body must be {{\"trajectory\": NAME}}, NAME one of {', '.join(TRAJECTORIES)}")
        return await asyncio.to_thread(change, request, {"mission.trajectory": body["trajectory"]})

    return Guard(app, stats, max_body=max_body, post_rate=post_rate, post_burst=post_burst), stats
