"""The live web view of ``localize --web [ADDR:]PORT``: a page that updates as estimates arrive
(the tank and its beacons seen from above, the position with its 2-sigma ellipse and a trail,
the truth when a dataset is replayed, per-beacon RSS and SNR or per-pair TDOA quality, the
failsafe state and the autopilot link).

Why aiohttp: one maintained package (aio-libs) that serves the page and a Server-Sent Events
stream from an asyncio loop in a thread of its own, with aarch64 wheels for the Pi; the page is
plain HTML and JavaScript (hippoloc/ops/webview.html), so nothing is built. SSE rather than
WebSockets: the data flows one way, browsers reconnect by themselves, and a test or `curl`
can read it as text.

The pipeline never waits for the view: ``estimate``/``measurement`` put a message on the
view's loop (``call_soon_threadsafe``) and return; each browser has a bounded queue, and a
browser too slow to keep up loses its oldest messages, never the pipeline's time.
Loopback only unless ``allow_remote`` (``--web-remote``), as for MAVLink listening.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import threading
from collections import deque
from importlib import resources

import numpy as np

from ..errors import HippolocError

TRAIL = 600                 # positions kept for the trail (a minute at 10 Hz)
CLIENT_QUEUE = 256          # messages per browser before its oldest are dropped
# At most this many connections at once; one more is closed as it is accepted. ~1,150 loopback
# connections (a service's default limit is 1,024 descriptors) took every descriptor: accept
# failed, and the pipeline's next file open ended the run ("Too many open files", exit 2). A
# browser tab holds two or three; a tank's few watchers need far fewer than this.
MAX_CONNECTIONS = 64
# asyncio accepts up to the listen backlog's count of sockets each time the listener is ready
# (selector_events._accept_connection), before any is refused: a churn of connect-and-close
# took the run's descriptors 100 at a time (issue 21's fuzzer, under a 256-descriptor limit)
ACCEPT_BACKLOG = 16
# descriptors kept for the pipeline whatever a browser does: its files, the dongle, the link
PIPELINE_RESERVE = 64
# A connection that has not sent a whole request head this long after it opened is closed
# (64 connections that sent nothing locked every browser out, issue 32). A browser sends its
# request the moment it connects; nginx's client_header_timeout is 60 s by default, for the
# whole Internet; on a tank's network 10 s is far beyond any browser.
HEADER_TIMEOUT_S = 10.0
# Between requests on a kept-alive connection: nginx's keepalive_timeout default (aiohttp's
# own, 3630 s, let idle browsers hold their places for an hour)
KEEPALIVE_TIMEOUT_S = 75.0
HEAD_END = b"\r\n\r\n"


def connection_limit(max_connections: int = MAX_CONNECTIONS) -> int:
    """The connections the view may hold: MAX_CONNECTIONS, or fewer where the process's
    descriptor limit (a service's LimitNOFILE) leaves less beside what is open, the pipeline's
    reserve and a backlog's worth of sockets in flight; at least one."""
    import resource

    soft = resource.getrlimit(resource.RLIMIT_NOFILE)[0]
    if soft == resource.RLIM_INFINITY:
        return max_connections
    try:
        in_use = len(os.listdir("/proc/self/fd"))
    except OSError:
        in_use = 32
    return max(1, min(max_connections, soft - in_use - PIPELINE_RESERVE - 2 * ACCEPT_BACKLOG))


class _Refused(asyncio.Protocol):
    """A connection over MAX_CONNECTIONS: closed at once, its descriptor given back."""

    def connection_made(self, transport) -> None:
        transport.abort()


class _BoundedConnections:
    """The HTTP server's protocol factory, counting the connections it lets in from the
    moment it makes their handler to their connection_lost: asyncio makes handlers for a
    burst of accepts before any of them is connected, so aiohttp's own list of connections
    (filled in connection_made) let a flood overshoot the bound under load (65 of 64).

    A connection that has not sent its request head within HEADER_TIMEOUT_S is closed; and
    when the bound is reached, the oldest such connection makes room for the newcomer (a
    browser sends its request at once, so the sockets that sent nothing are the ones to go:
    the operator's browser gets in however many idle connections are held). Only when every
    held connection has sent a request is a newcomer refused."""

    def __init__(self, server, limit: int):
        from aiohttp.web_protocol import RequestHandler

        bound = self

        class CountedHandler(RequestHandler):
            counted = False                           # its place is one of bound.active's

            def connection_made(self, transport):
                self._tail = b""                      # the last bytes before this read's
                self.head_done = False
                self._hippoloc_transport = transport
                bound.waiting[self] = None            # insertion order: oldest first
                self._head_timer = server._loop.call_later(HEADER_TIMEOUT_S, self._head_timed_out)
                return super().connection_made(transport)

            def data_received(self, data):
                if not self.head_done:
                    seen = self._tail + data          # a head's end split across reads, too
                    self._tail = seen[-(len(HEAD_END) - 1):]
                    if HEAD_END in seen:
                        self._head_arrived()
                return super().data_received(data)

            def _head_arrived(self):
                self.head_done = True
                bound.waiting.pop(self, None)
                self._head_timer.cancel()

            def _head_timed_out(self):
                if not self.head_done:
                    bound.timed_out += 1
                    self._hippoloc_transport.abort()

            def connection_lost(self, exc):
                bound.release(self)
                if getattr(self, "_head_timer", None) is not None:
                    self._head_timer.cancel()
                return super().connection_lost(exc)

        # what aiohttp's Server.__call__ makes (aiohttp 3.x: the server, its loop, its kwargs)
        self.make = lambda: CountedHandler(server, loop=server._loop, **server._kwargs)
        self.limit, self.active, self.refused, self.evicted, self.timed_out = limit, 0, 0, 0, 0
        self.waiting: dict = {}           # handlers that have not sent a request head yet

    def release(self, handler) -> None:
        """``handler``'s place given back, once (an eviction gives it back before its
        connection_lost comes)."""
        self.waiting.pop(handler, None)
        if handler.counted:
            handler.counted = False
            self.active -= 1

    def __call__(self):
        if self.active >= self.limit and self.waiting:
            oldest = next(iter(self.waiting))
            self.release(oldest)              # its place now: the newcomer takes it
            self.evicted += 1
            oldest._hippoloc_transport.abort()
        if self.active >= self.limit:
            self.refused += 1
            return _Refused()
        self.active += 1
        handler = self.make()
        handler.counted = True
        return handler


def parse_web_address(text: str, allow_remote: bool = False) -> tuple[str, int]:
    """``[ADDR:]PORT`` -> (host, port); one error for a bad one or a non-loopback address
    without ``allow_remote``."""
    from ..drivers.mavlink_url import host_is_loopback

    host, _, port_text = str(text).rpartition(":")
    host = host or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise HippolocError(f"--web {text!r}: expected [ADDR:]PORT, e.g. 8080 or 127.0.0.1:8080") from None
    if not 0 <= port < 65536:
        raise HippolocError(f"--web {text!r}: port {port} is outside 0-65535")
    if not host_is_loopback(host) and not allow_remote:
        raise HippolocError(f"--web {text!r}: refusing to serve beyond this machine ({host}); "
                            "add --web-remote to allow it")
    return host, port


def _finite(x):
    return [None if not math.isfinite(v) else round(float(v), 5) for v in np.ravel(x)]


class LiveView:
    def __init__(self, address: str, tank, truth: dict | None = None, allow_remote: bool = False,
                 status=None, log=print):
        self.host, self.port = parse_web_address(address, allow_remote)
        self.log = log
        self.status = status                    # () -> dict (failsafe, link), polled at 2 Hz
        self._truth = truth
        self._trail: deque = deque(maxlen=TRAIL)
        self._truth_trail: deque = deque(maxlen=TRAIL)
        self._last: dict = {}                   # the latest message of each kind
        self._clients: set = set()
        self._tank = self._describe(tank)
        self._loop: asyncio.AbstractEventLoop | None = None
        self.connections: _BoundedConnections | None = None   # the server's, once it listens
        self.loop_errors: dict = {}              # asyncio's errors by kind: count
        self._ready = threading.Event()
        self._error: Exception | None = None
        self._thread = threading.Thread(target=self._serve, name="live-view", daemon=True)

    @staticmethod
    def _describe(tank) -> dict:
        d = {"name": getattr(tank.tank, "name", ""), "size_m": list(tank.tank.size_m),
             "em": [], "acoustic": []}
        if tank.em is not None:
            d["em"] = [{"id": b.id, "p": list(b.position_m)} for b in tank.em.beacons]
        if tank.acoustic is not None:
            d["acoustic"] = [{"id": b.id, "p": list(b.position_m)} for b in tank.acoustic.beacons]
        return d

    # -- the pipeline's side (any thread) ---------------------------------------------------
    def estimate(self, t_s: float, p_xyz, P_xyz, hpl_m: float | None = None, state: str | None = None,
                 reason: str = "") -> None:
        msg = {"type": "estimate", "t": round(float(t_s), 3), "p": _finite(p_xyz),
               "P": _finite(np.asarray(P_xyz)[:2, :2])}
        if state is not None:       # the estimate's integrity (estimation/integrity.py)
            msg.update(state=state, hpl=_finite([hpl_m])[0], reason=reason)
        if self._truth is not None and len(self._truth["t_s"]):
            tt = self._truth["t_s"]
            if tt[0] <= t_s <= tt[-1]:
                msg["truth"] = _finite([np.interp(t_s, tt, self._truth[c]) for c in ("x_m", "y_m", "z_m")])
        self._post(msg)

    def measurement(self, kind: str, t_s: float, info: dict) -> None:
        def clean(k, v):
            if k == "pair" or isinstance(v, str):
                return v
            if isinstance(v, (np.ndarray, list, tuple)):
                return _finite(v)
            return _finite([v])[0]
        self._post({"type": kind, "t": round(float(t_s), 3), **{k: clean(k, v) for k, v in info.items()}})

    def _post(self, msg: dict) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._broadcast, msg)

    # -- the view's loop ----------------------------------------------------------------------
    def _broadcast(self, msg: dict) -> None:
        if msg["type"] == "estimate":
            self._trail.append(msg["p"][:2])
            if "truth" in msg:
                self._truth_trail.append(msg["truth"][:2])
        self._last[msg["type"]] = msg
        text = json.dumps(msg)
        for q in list(self._clients):
            if q.full():
                q.get_nowait()                  # a slow browser loses its oldest message
            q.put_nowait(text)

    def snapshot(self) -> dict:
        return {"type": "snapshot", "tank": self._tank, "trail": list(self._trail),
                "truth_trail": list(self._truth_trail), "last": self._last}

    async def _page(self, request):
        from aiohttp import web

        html = resources.files("hippoloc.ops").joinpath("webview.html").read_text()
        return web.Response(text=html, content_type="text/html")

    async def _state(self, request):
        from aiohttp import web

        return web.json_response(self.snapshot())

    async def _events(self, request):
        from aiohttp import web

        resp = web.StreamResponse(headers={"Content-Type": "text/event-stream", "Cache-Control": "no-cache"})
        await resp.prepare(request)
        q: asyncio.Queue = asyncio.Queue(maxsize=CLIENT_QUEUE)
        self._clients.add(q)
        try:
            await resp.write(f"data: {json.dumps(self.snapshot())}\n\n".encode())
            while True:
                try:
                    text = await asyncio.wait_for(q.get(), timeout=15)
                except asyncio.TimeoutError:
                    text = None
                await resp.write((f"data: {text}\n\n" if text else ": keep-alive\n\n").encode())
        except (ConnectionResetError, asyncio.CancelledError):
            pass
        finally:
            self._clients.discard(q)
        return resp

    async def _poll_status(self):
        while True:
            if self.status is not None:
                try:
                    self._broadcast({"type": "status", **self.status()})
                except Exception as exc:       # noqa: BLE001 - the view must not stop the run
                    self._broadcast({"type": "status", "error": str(exc)})
            await asyncio.sleep(0.5)

    def _serve(self) -> None:
        from .priority import deferred_thread

        deferred_thread()        # a browser's view can wait; the loop and the inputs cannot
        try:
            from aiohttp import web
        except ImportError:
            self._error = HippolocError("--web needs aiohttp: pip install 'hippoloc[web]'")
            self._ready.set()
            return
        loop = asyncio.new_event_loop()
        asyncio.set_event_loop(loop)
        app = web.Application()
        app.add_routes([web.get("/", self._page), web.get("/state", self._state), web.get("/events", self._events)])
        # at the run's end, event streams still open are given half a second (aiohttp waits
        # 60 s by default: a browser kept open held the run's exit for close()'s 5 s)
        runner = web.AppRunner(app, handle_signals=False, shutdown_timeout=0.5,
                               keepalive_timeout=KEEPALIVE_TIMEOUT_S, logger=self._http_logger())
        try:
            loop.run_until_complete(runner.setup())
            # aiohttp's own server (its TCPSite) under a bound on the connections it holds
            self.connections = _BoundedConnections(runner.server, connection_limit(MAX_CONNECTIONS))
            loop.set_exception_handler(self._loop_exception)
            server = loop.run_until_complete(loop.create_server(self.connections, self.host, self.port,
                                                                reuse_address=True, backlog=ACCEPT_BACKLOG))
            self.port = server.sockets[0].getsockname()[1]      # the real one for port 0
        except OSError as exc:
            self._error = HippolocError(f"--web {self.host}:{self.port}: cannot listen ({exc.strerror or exc})")
            self._ready.set()
            return
        self._loop = loop
        poll = loop.create_task(self._poll_status())
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            poll.cancel()
            server.close()
            loop.run_until_complete(runner.cleanup())
            # event streams aiohttp gave up waiting for: cancelled and finished here, not
            # destroyed pending at close (asyncio's "Task was destroyed but it is pending!")
            pending = asyncio.all_tasks(loop)
            for task in pending:
                task.cancel()
            loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            loop.close()

    def _http_logger(self):
        """aiohttp's server log as one line per kind of trouble, said once (a request line over
        8190 bytes printed aiohttp's traceback into the run's log, issue 32); the client gets
        aiohttp's own 400 all the same."""
        import logging

        view = self

        class OneLine(logging.Handler):
            def emit(self, record):
                exc = record.exc_info[1] if record.exc_info else None
                what = " ".join(str(exc).split())[:120] if exc is not None else ""
                kind = f"{type(exc).__name__}: {what}" if exc is not None else record.getMessage()
                view.loop_errors[kind] = view.loop_errors.get(kind, 0) + 1
                if view.loop_errors[kind] == 1:
                    view.log(f"live view: a bad request ({kind}); the run goes on; said once")

        logger = logging.getLogger(f"hippoloc.webview.{id(self)}")
        logger.propagate = False
        logger.handlers[:] = [OneLine()]
        return logger

    def _loop_exception(self, loop, context) -> None:
        """asyncio's errors, as one line each kind, once: out of descriptors, asyncio stops
        accepting for a second and tries again (the listener survives); its default handler
        logged a traceback each time."""
        exc = context.get("exception")
        kind = f"{context.get('message', 'error')}: {exc}" if exc else str(context.get("message", "error"))
        self.loop_errors[kind] = self.loop_errors.get(kind, 0) + 1
        if self.loop_errors[kind] == 1:
            self.log(f"live view: {kind} (the run goes on; said once)")

    # -- lifetime -----------------------------------------------------------------------------
    def start(self) -> "LiveView":
        self._thread.start()
        self._ready.wait(10)
        if self._error is not None:
            raise self._error
        self.log(f"live view at http://{self.host}:{self.port}/")
        return self

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}/"

    def close(self) -> None:
        if self._loop is not None:
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=5)
            self._loop = None
