"""Who may change the lab, and the one adapter to viser's internals.

Two modes (``lunar-demo serve``):

* **local** (no ``--host``: bound to 127.0.0.1). A browser is the operator only when
  its websocket names this lab's own address as ``Host`` — 127.0.0.1, localhost or
  [::1] with the lab's port — and, when it sends an ``Origin`` (every browser does),
  that Origin is the same address. A page of any other site open in the same browser
  (its Origin differs), and a DNS-rebinding page (``Host: rebind.evil.example:PORT``:
  the attacker's name resolved to 127.0.0.1) are served **watch-only**.
* **classroom** (``--host`` given, e.g. 0.0.0.0). Only a browser that presents the
  operator token may change anything; every other browser watches. The printed
  operator URL is ``http://HOST:PORT/login?token=…``: the lab answers it with a
  redirect to ``/`` that sets an HttpOnly, SameSite=Strict cookie
  (:class:`OperatorCookie`: an expiry signed with this server's random key), so the
  address bar — on a projector, say — then holds only ``http://HOST:PORT/``, and the
  page's websocket carries the cookie. The token may also be typed into the page's
  "Operator token" field, or (programs) sent as the websocket URL's ``token``
  parameter. Wrong tokens from one address, on ``/login`` or typed, earn a growing
  wait (:class:`Backoff`) before the next one is even checked.

Watching means: the scene, panels and plots stream to the browser, its controls are
drawn disabled, and every control message it sends is refused server-side.

Viser keeps the websocket handshake (path, headers, peer address) on a private
connection object, serves its page from a private ``process_request`` hook of its
websockets server, and has no hook for a malformed incoming message. Only
:class:`ViserAdapter` here reads those internals; ``tests/test_faults_serve.py``
fails when viser moves them. Should that happen at run time, the adapter fails
closed: no handshake means no local operator and no cookie, no ``/login`` route
means the operator types the token (both logged).
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import html
import http
import logging
import secrets
import threading
import time
import warnings
import weakref
from dataclasses import dataclass
from typing import Any, Callable, Optional
from urllib.parse import parse_qs, quote, urlsplit

log = logging.getLogger("lunar_demo.serve")

LOOPBACK_NAMES = ("127.0.0.1", "localhost", "[::1]")


# =========================================================================== the handshake
@dataclass(frozen=True)
class Handshake:
    """What a browser's websocket upgrade request said (all as sent, untrusted)."""

    path: str = "/"
    host: Optional[str] = None  # the Host header
    origin: Optional[str] = None  # the Origin header (None: not a browser)
    remote: str = "?"  # the peer's IP address
    cookie: Optional[str] = None  # the Cookie header

    @property
    def token(self) -> Optional[str]:
        """The ``token`` query parameter (the operator URL puts it in viser's ``websocket`` URL)."""
        return (parse_qs(urlsplit(self.path or "/").query).get("token") or [None])[0]

    def cookie_value(self, name: str) -> Optional[str]:
        """One cookie's value from the Cookie header (None when absent)."""
        return cookie_value(self.cookie, name)


def cookie_value(header: Optional[str], name: str) -> Optional[str]:
    for part in (header or "").split(";"):
        k, eq, v = part.strip().partition("=")
        if eq and k == name:
            return v.strip().strip('"')
    return None


def _netloc(host: str, default_port: int) -> Optional[tuple[str, int]]:
    """``"LocalHost:8080"`` → ``("localhost", 8080)``; None when it does not parse."""
    try:
        u = urlsplit("//" + host.strip())
        name = (u.hostname or "").lower()
        port = u.port if u.port is not None else default_port
    except ValueError:
        return None
    if not name:
        return None
    return (f"[{name}]" if ":" in name else name), int(port)


def local_origin_ok(hs: Optional[Handshake], port: int, bound_host: str = "127.0.0.1") -> tuple[bool, str]:
    """Is this the lab's own page on this machine? Returns (ok, why not)."""
    if hs is None:
        return False, "the lab could not read this page's websocket request"
    bound = f"[{bound_host}]" if ":" in bound_host and not bound_host.startswith("[") else bound_host
    names = {*LOOPBACK_NAMES, (_netloc(bound, port) or ("", 0))[0]}
    host = _netloc(hs.host or "", 80)
    if host is None or host[0] not in names or host[1] != port:
        return False, "this page did not come from this lab's local address"
    if hs.origin is None:
        return True, ""  # no Origin: a program, not a browser page (browsers always send one)
    try:
        o = urlsplit(hs.origin.strip())
        scheme = o.scheme
        oname = (o.hostname or "").lower()
        ohost = (f"[{oname}]" if ":" in oname else oname,
                 o.port if o.port is not None else {"http": 80, "https": 443}.get(scheme, -1))
    except ValueError:
        scheme, ohost = "", None
    if scheme not in ("http", "https") or ohost != host:
        return False, "this page came from another site"
    return True, ""


def same_origin(hs: Handshake) -> bool:
    """Did the page come from the address it connects to? (No Origin: a program, not a page.)"""
    if hs.origin is None:
        return True
    host = _netloc(hs.host or "", 80)
    try:
        o = urlsplit(hs.origin.strip())
        name = (o.hostname or "").lower()
        origin = (f"[{name}]" if ":" in name else name, o.port if o.port is not None else 80)
    except ValueError:
        return False
    return o.scheme == "http" and host is not None and origin == host


LOGIN_PATH = "/login"


def operator_url(host: str, port: int, token: str) -> str:
    """The printed operator URL: opened once, it trades the token for a cookie and shows ``/``."""
    return f"http://{host}:{port}{LOGIN_PATH}?token={quote(token, safe='')}"


# =========================================================================== the cookie
class OperatorCookie:
    """The operator's cookie: ``v1.<expiry>.<HMAC-SHA256(key, expiry)>``, with this server's random key.

    Nothing is stored: a forged value fails the signature, an old one its expiry, and one
    from an earlier run of the lab (or another lab on this machine: cookies are per host,
    not per port, so the name carries the port) the key.
    """

    def __init__(self, port: int = 0, ttl_s: float = 12 * 3600.0, key: Optional[bytes] = None,
                 clock: Callable[[], float] = time.time) -> None:
        self.port, self.ttl_s, self.clock = int(port), float(ttl_s), clock
        self._key = key or secrets.token_bytes(32)

    @property
    def name(self) -> str:
        return f"lunar_demo_op_{self.port}"

    def _sign(self, expiry: str) -> str:
        return hmac.new(self._key, f"v1.{expiry}".encode(), hashlib.sha256).hexdigest()

    def issue(self) -> str:
        expiry = str(int(self.clock() + self.ttl_s))
        return f"v1.{expiry}.{self._sign(expiry)}"

    def header(self, value: str) -> str:
        """The ``Set-Cookie`` header value."""
        return f"{self.name}={value}; Max-Age={int(self.ttl_s)}; Path=/; HttpOnly; SameSite=Strict"

    def check(self, value: Optional[str]) -> tuple[bool, str]:
        """(valid, why not)."""
        if not value:
            return False, "no token"
        parts = value.split(".")
        if len(parts) != 3 or parts[0] != "v1" or not parts[1].isdigit():
            return False, "its operator cookie is not one this lab issued"
        if not hmac.compare_digest(parts[2].encode(), self._sign(parts[1]).encode()):
            return False, "its operator cookie is not from this run of the lab (or was altered)"
        if int(parts[1]) <= self.clock():
            return False, "its operator cookie has expired"
        return True, ""


# =========================================================================== rate limit
class Backoff:
    """A growing wait after wrong tokens, per client address.

    The first ``free`` wrong tokens cost nothing (typos); each further one doubles the
    wait, from ``base_s`` up to ``max_s``. While an address waits its attempts are not
    checked at all, right or wrong: a guesser gets one try per wait. A right token
    clears the count.
    """

    def __init__(self, free: int = 3, base_s: float = 1.0, max_s: float = 30.0) -> None:
        self.free, self.base_s, self.max_s = int(free), float(base_s), float(max_s)
        self._state: dict[str, tuple[int, float]] = {}  # address -> (failures, may try again at)
        self._lock = threading.Lock()

    def wait_s(self, key: str) -> float:
        with self._lock:
            _, until = self._state.get(key, (0, 0.0))
        return max(0.0, until - time.monotonic())

    def failed(self, key: str) -> float:
        """Count a wrong token; returns the wait before the next one is checked."""
        with self._lock:
            n = self._state.get(key, (0, 0.0))[0] + 1
            wait = 0.0 if n <= self.free else min(self.max_s, self.base_s * 2 ** (n - self.free - 1))
            self._state[key] = (n, time.monotonic() + wait)
            if len(self._state) > 10_000:  # many addresses: keep the ones still waiting
                now = time.monotonic()
                self._state = {k: v for k, v in self._state.items() if v[1] > now}
        return wait

    def succeeded(self, key: str) -> None:
        with self._lock:
            self._state.pop(key, None)


# =========================================================================== access
class Access:
    """Who may change things: local pages of this lab (local mode), or token holders (``--host``).

    Args:
        required: a token is needed (classroom mode).
        token: the operator token (random when None).
        host, port: the bound address (local mode's own address); ``port`` may be set later.
        backoff: the wrong-token rate limit.
    """

    def __init__(self, required: bool, token: Optional[str] = None, host: str = "127.0.0.1", port: int = 0,
                 backoff: Optional[Backoff] = None, cookie: Optional[OperatorCookie] = None) -> None:
        self.required = bool(required)
        self.token = token or secrets.token_urlsafe(12)
        self.host, self.port = host, int(port)
        self.backoff = backoff or Backoff()
        self.cookie = cookie or OperatorCookie(self.port)
        self.login_served = False  # the /login route is installed (ViserAdapter.route_http)
        self._operators: set[int] = set()
        self._why: dict[int, str] = {}  # client -> why it watches
        self._lock = threading.Lock()

    def check(self, text: Optional[str]) -> bool:
        return bool(text) and secrets.compare_digest(str(text).strip().encode(), self.token.encode())

    def try_token(self, remote: str, text: Optional[str], typed: bool = True) -> tuple[bool, str]:
        """Check a token from this address under the back-off; returns (ok, message).

        ``typed``: from the page's field, where a text shorter than the token is unfinished
        typing and costs nothing; every other wrong token (``/login``, a websocket URL) counts.
        """
        wait = self.backoff.wait_s(remote)
        if wait > 0:
            return False, f"Too many wrong tokens from this address: wait {wait:.0f} s, then try again."
        if self.check(text):
            self.backoff.succeeded(remote)
            return True, ""
        if text and (not typed or len(str(text).strip()) >= len(self.token)):
            wait = self.backoff.failed(remote)
            if wait > 0:
                return False, f"That is not the operator token. Wait {wait:.0f} s before the next try."
        return False, "That is not the operator token."

    def admit(self, client_id: int, hs: Optional[Handshake]) -> bool:
        """Register a browser from its handshake; returns whether it is an operator."""
        if self.required:
            if hs is None:
                ok, why = False, "no token"
            elif hs.token is not None:  # a program's websocket URL
                ok, why = self.try_token(hs.remote, hs.token, typed=False)
            else:
                ok, why = self.cookie_ok(hs)
        else:
            ok, why = local_origin_ok(hs, self.port, self.host)
        with self._lock:
            if ok:
                self._operators.add(client_id)
                self._why.pop(client_id, None)
            else:
                self._operators.discard(client_id)
                self._why[client_id] = why
        return ok

    def cookie_ok(self, hs: Handshake) -> tuple[bool, str]:
        """Does this websocket carry a valid operator cookie from this lab's own page?

        No back-off: a cookie is 256 bits of signature, not a guess, and a stale one from
        the lab's previous run is common (a restarted lab).
        """
        value = hs.cookie_value(self.cookie.name)
        if value is None:
            return False, "no token"
        if not same_origin(hs):
            return False, "this page came from another site"
        return self.cookie.check(value)

    def http(self, path: str, headers, remote: str) -> Optional[tuple[int, list[tuple[str, str]], bytes]]:
        """Answer ``/login?token=…`` (None: not ours, viser serves it). Returns (status, headers, body).

        The right token: 303 to ``/`` with the operator cookie. A wrong or absent one: no
        cookie, the back-off, and a page saying what to do.
        """
        u = urlsplit(path or "/")
        if u.path != LOGIN_PATH:
            return None
        plain = [("Cache-Control", "no-store"), ("Referrer-Policy", "no-referrer")]
        if not self.required:  # a local lab needs no token
            return 303, [("Location", "/"), *plain], b""
        token = (parse_qs(u.query).get("token") or [None])[0]
        waiting = self.backoff.wait_s(remote) > 0  # not even checked: 429
        if token is None:
            ok, msg = False, self.try_token(remote, None)[1] if waiting else "This link carries no operator token."
        else:
            ok, msg = self.try_token(remote, token, typed=False)
        if ok:
            log.info("the operator signed in from %s (cookie set)", remote)
            return 303, [("Location", "/"), ("Set-Cookie", self.cookie.header(self.cookie.issue())), *plain], b""
        if not waiting:  # one line per checked token: a guesser gets one per wait
            log.warning("a wrong operator token on %s from %s: no cookie", LOGIN_PATH, remote)
        return (429 if waiting else 403), [("Content-Type", "text/html; charset=utf-8"), *plain], \
            _login_refused_page(msg)

    def why_watching(self, client_id: int) -> str:
        with self._lock:
            return self._why.get(client_id, "")

    def grant(self, client_id: int) -> None:
        with self._lock:
            self._operators.add(client_id)
            self._why.pop(client_id, None)

    def forget(self, client_id: int) -> None:
        with self._lock:
            self._operators.discard(client_id)
            self._why.pop(client_id, None)

    def is_operator(self, client_id: Optional[int]) -> bool:
        if client_id is None:
            return False
        with self._lock:
            return client_id in self._operators


def _login_refused_page(msg: str) -> bytes:
    """What a browser shows for a refused ``/login`` (nothing echoed from the request)."""
    return (f"<!doctype html><html><head><meta charset=utf-8><title>lunar-demo lab: not signed in</title></head>"
            f"<body style='font-family:sans-serif;max-width:40em;margin:3em auto'>"
            f"<h2>lunar-demo lab: not signed in as the operator</h2><p>{html.escape(msg)}</p>"
            "<p>Open the operator URL that <code>lunar-demo serve</code> printed (check the token), or open "
            "<a href='/'>the lab</a> to watch and paste the token into its <em>Operator token</em> field.</p>"
            "</body></html>").encode()


# =========================================================================== malformed messages
class BadMessageLog:
    """One log line per client per interval for malformed websocket messages (no tracebacks)."""

    def __init__(self, interval_s: float = 10.0) -> None:
        self.interval_s = float(interval_s)
        self._seen: dict[str, list[Any]] = {}  # who -> [count since the last line, time of that line, last error]
        self._lock = threading.Lock()
        self.total = 0

    def report(self, who: str, exc: BaseException) -> None:
        what = f"{type(exc).__name__}: {str(exc).splitlines()[0][:120] if str(exc) else ''}".rstrip(": ")
        now = time.monotonic()
        with self._lock:
            self.total += 1
            st = self._seen.get(who)
            if st is None or now - st[1] >= self.interval_s:
                n = (st[0] if st else 0) + 1
                self._seen[who] = [0, now, what]
                if len(self._seen) > 1000:
                    self._seen = {k: v for k, v in self._seen.items() if now - v[1] < self.interval_s}
            else:
                st[0] += 1
                st[2] = what
                return
        if n == 1:
            log.warning("%s sent a malformed message (%s); ignored it (more are counted, one line per %.0f s)",
                        who, what, self.interval_s)
        else:
            log.warning("%s sent %d malformed messages (last: %s); ignored them", who, n, what)


BAD_MESSAGES = BadMessageLog()


# =========================================================================== the adapter
class ViserAdapter:
    """The only code that reads viser's private state. Each method says what it relies on.

    viser 1.1: ``ViserServer._websock_server`` (a ``WebsockServer``) keeps
    ``_live_connections`` (client id → the ``websockets`` ``ServerConnection``, whose
    ``request`` is the upgrade request), ``_client_state_from_id`` (client id → its
    outgoing ``message_buffer``) and ``_background_event_loop``; its per-connection
    reader is the module function ``viser.infra._infra._message_consumer`` and incoming
    messages are dispatched by ``WebsockMessageHandler._handle_incoming_message``. It
    serves its page through the ``process_request`` of the ``websockets`` ``Server``
    that its ``_background_worker``'s ``start_server`` task holds as ``serve_future``
    (``websockets`` reads ``Server.process_request`` for every new connection).
    """

    _adapters: "weakref.WeakSet[ViserAdapter]" = weakref.WeakSet()

    def __init__(self, server) -> None:
        self.server = server
        self._ws = getattr(server, "_websock_server", None)
        self._http = None  # viser's websockets Server, once found
        self._warned = False
        ViserAdapter._adapters.add(self)
        install_message_guard()

    def missing(self) -> list[str]:
        """The internals this adapter needs that the installed viser lacks (empty: all there)."""
        from viser.infra import _infra

        out = []
        if self._ws is None:
            out.append("ViserServer._websock_server")
        for name in ("_live_connections", "_client_state_from_id", "_background_event_loop"):
            if self._ws is not None and not hasattr(self._ws, name):
                out.append(f"WebsockServer.{name}")
        if not callable(getattr(_infra, "_message_consumer", None)):
            out.append("viser.infra._infra._message_consumer")
        if not callable(getattr(getattr(_infra, "WebsockMessageHandler", None), "_handle_incoming_message", None)):
            out.append("WebsockMessageHandler._handle_incoming_message")
        if self._ws is not None and not hasattr(self._http_server(), "process_request"):
            out.append("the start_server task's serve_future.process_request")
        return out

    def _http_server(self):
        """The ``websockets`` Server that viser's event loop serves (None when it cannot be found)."""
        if getattr(self, "_http", None) is not None:
            return self._http
        loop = getattr(self._ws, "_background_event_loop", None)
        if loop is None or loop.is_closed():
            return None

        async def find():
            for task in asyncio.all_tasks():
                coro = task.get_coro()
                frame = getattr(coro, "cr_frame", None)
                if frame is not None and getattr(coro, "__qualname__", "").endswith("<locals>.start_server"):
                    return frame.f_locals.get("serve_future")
            return None

        try:
            self._http = asyncio.run_coroutine_threadsafe(find(), loop).result(5.0)
        except Exception:  # noqa: BLE001 - a stopped loop, a timeout: not found
            self._http = None
        return self._http

    def route_http(self, handler: Callable[[str, Any, str], Optional[tuple[int, list, bytes]]]) -> bool:
        """Let ``handler(path, headers, remote)`` answer plain HTTP requests before viser's page server.

        The handler returns (status, [(header, value)], body), or None to leave the request
        to viser. Returns False (and logs) when viser's server is not where this expects it.
        """
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        server = self._http_server()
        if not hasattr(server, "process_request"):
            log.error("cannot add the lab's HTTP routes (viser's internals changed?): the operator must paste "
                      "the token into the page; missing: %s", ", ".join(self.missing()) or "?")
            return False
        inner = server.process_request

        def process_request(connection, request):
            if str(request.headers.get("Upgrade", "")).lower() != "websocket":
                remote = getattr(connection, "remote_address", None)
                out = handler(str(request.path), request.headers, str(remote[0]) if remote else "?")
                if out is not None:
                    status, headers, body = out
                    h = Headers(headers)
                    h["Content-Length"] = str(len(body))
                    h["Connection"] = "close"
                    return Response(int(status), http.HTTPStatus(int(status)).phrase, h, body)
            return inner(connection, request) if inner is not None else None

        server.process_request = process_request
        return True

    def _connection(self, client_id: int):
        conns = getattr(self._ws, "_live_connections", None)
        return conns.get(client_id) if isinstance(conns, dict) else None

    def handshake(self, client_id: int) -> Optional[Handshake]:
        """A browser's upgrade request (None when viser no longer keeps it: callers fail closed)."""
        conn = self._connection(client_id)
        req = getattr(conn, "request", None)
        headers = getattr(req, "headers", None)
        if req is None or headers is None:
            if not self._warned:
                self._warned = True
                log.error("cannot read browser %s's websocket request (viser's internals changed?): "
                          "local browsers are watch-only; missing: %s", client_id, ", ".join(self.missing()) or "?")
            return None
        remote = getattr(conn, "remote_address", None)
        return Handshake(path=str(getattr(req, "path", "/") or "/"), host=headers.get("Host"),
                         origin=headers.get("Origin"), remote=str(remote[0]) if remote else "?",
                         cookie=headers.get("Cookie"))

    def client_id_of(self, connection) -> Optional[int]:
        conns = getattr(self._ws, "_live_connections", None) or {}
        for cid, c in list(conns.items()):
            if c is connection:
                return cid
        return None

    def backlog(self, client_id: int) -> int:
        """Messages queued for this browser that it has not taken yet."""
        st = (getattr(self._ws, "_client_state_from_id", None) or {}).get(client_id)
        buf = getattr(getattr(st, "message_buffer", None), "message_from_id", None)
        return len(buf) if buf is not None else 0

    def drop(self, client_id: int, reason: str) -> bool:
        """Close one browser's websocket (a browser reconnects and gets the scene again)."""
        conn = self._connection(client_id)
        loop = getattr(self._ws, "_background_event_loop", None)
        if conn is None or loop is None:
            return False
        try:
            asyncio.run_coroutine_threadsafe(conn.close(1008, reason[:120]), loop)
        except RuntimeError:  # the loop has stopped
            return False
        return True

    @classmethod
    def who(cls, connection=None, client_id: Optional[int] = None) -> str:
        """``"browser 3 (127.0.0.1)"`` for log lines."""
        for a in list(cls._adapters):
            cid = client_id if client_id is not None else a.client_id_of(connection)
            conn = a._connection(cid) if cid is not None else None
            if conn is not None and (connection is None or conn is connection):
                addr = getattr(conn, "remote_address", None)
                return f"browser {cid} ({addr[0] if addr else '?'})"
        addr = getattr(connection, "remote_address", None)
        return f"browser {client_id if client_id is not None else '?'} ({addr[0] if addr else '?'})"


_GUARD_LOCK = threading.Lock()


def install_message_guard() -> None:
    """Make viser skip a malformed incoming message instead of dropping the connection.

    Unpatched, a message that does not decode ends the connection with a traceback on
    stderr ("connection handler failed"), and one that decodes but makes a handler
    raise prints "Task exception was never retrieved" with a traceback. Patched, each
    is counted in :data:`BAD_MESSAGES` (one line per client per interval) and the
    connection goes on. Idempotent; process-wide (every viser server here is a lab).
    """
    from viser.infra import _infra

    with _GUARD_LOCK:
        if getattr(_infra._message_consumer, "_lunar_demo_guard", False):
            return

        async def _message_consumer(websocket, handle_message: Callable[[Any], None], message_class) -> None:
            while True:
                raw = await websocket.recv()
                try:
                    if not isinstance(raw, bytes):
                        raise TypeError("a text frame (viser speaks binary msgpack)")
                    message = message_class.deserialize(raw)
                except Exception as exc:  # noqa: BLE001 - anything a client can send
                    BAD_MESSAGES.report(ViserAdapter.who(websocket), exc)
                    continue
                handle_message(message)

        _message_consumer._lunar_demo_guard = True  # type: ignore[attr-defined]
        _infra._message_consumer = _message_consumer

        handler_cls = _infra.WebsockMessageHandler
        inner = handler_cls._handle_incoming_message

        async def _handle_incoming_message(self, client_id, message) -> None:
            try:
                await inner(self, client_id, message)
            except Exception as exc:  # noqa: BLE001 - e.g. a GUI update of the wrong type
                BAD_MESSAGES.report(ViserAdapter.who(client_id=client_id), exc)

        handler_cls._handle_incoming_message = _handle_incoming_message
        # A decoded tuple field of the wrong length is a warning per distinct value; a
        # handler that then fails is reported above.
        warnings.filterwarnings("ignore", message=r"\[viser\] .* does not match annotation",
                                module=r"viser\.infra\._messages")
