"""Who may change the lab, and the one adapter to viser's internals.

Two modes (``lunar-demo serve``):

* **local** (no ``--host``: bound to 127.0.0.1). A browser is the operator only when
  its websocket names this lab's own address as ``Host`` — 127.0.0.1, localhost or
  [::1] with the lab's port — and, when it sends an ``Origin`` (every browser does),
  that Origin is the same address. A page of any other site open in the same browser
  (its Origin differs), and a DNS-rebinding page (``Host: rebind.evil.example:PORT``:
  the attacker's name resolved to 127.0.0.1) are served **watch-only**.
* **classroom** (``--host`` given, e.g. 0.0.0.0). Only a browser that presents the
  operator token — in its websocket URL's ``token`` parameter (the printed operator
  URL) or typed into the page — may change anything; every other browser watches.
  Wrong tokens from one address earn a growing wait (:class:`Backoff`) before the
  next one is even checked.

Watching means: the scene, panels and plots stream to the browser, its controls are
drawn disabled, and every control message it sends is refused server-side.

Viser keeps the websocket handshake (path, headers, peer address) on a private
connection object and has no hook for a malformed incoming message. Only
:class:`ViserAdapter` here reads those internals; ``tests/test_faults_serve.py``
fails when viser moves them. Should that happen at run time, the adapter fails
closed: no handshake means no local operator (the token still works).
"""

from __future__ import annotations

import asyncio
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

    @property
    def token(self) -> Optional[str]:
        """The ``token`` query parameter (the operator URL puts it in viser's ``websocket`` URL)."""
        return (parse_qs(urlsplit(self.path or "/").query).get("token") or [None])[0]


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


def operator_url(host: str, port: int, token: str) -> str:
    ws = f"ws://{host}:{port}/?token={token}"
    return f"http://{host}:{port}/?websocket={quote(ws, safe='')}"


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
                 backoff: Optional[Backoff] = None) -> None:
        self.required = bool(required)
        self.token = token or secrets.token_urlsafe(12)
        self.host, self.port = host, int(port)
        self.backoff = backoff or Backoff()
        self._operators: set[int] = set()
        self._why: dict[int, str] = {}  # client -> why it watches
        self._lock = threading.Lock()

    def check(self, text: Optional[str]) -> bool:
        return bool(text) and secrets.compare_digest(str(text).strip().encode(), self.token.encode())

    def try_token(self, remote: str, text: Optional[str]) -> tuple[bool, str]:
        """Check a token from this address under the back-off; returns (ok, message)."""
        wait = self.backoff.wait_s(remote)
        if wait > 0:
            return False, f"Too many wrong tokens from this address: wait {wait:.0f} s, then try again."
        if self.check(text):
            self.backoff.succeeded(remote)
            return True, ""
        # Shorter than the token: unfinished typing, never right; it costs no back-off.
        if text and len(str(text).strip()) >= len(self.token):
            wait = self.backoff.failed(remote)
            if wait > 0:
                return False, f"That is not the operator token. Wait {wait:.0f} s before the next try."
        return False, "That is not the operator token."

    def admit(self, client_id: int, hs: Optional[Handshake]) -> bool:
        """Register a browser from its handshake; returns whether it is an operator."""
        if self.required:
            presented = hs.token if hs is not None else None
            if presented is None:
                ok, why = False, "no token"
            else:
                ok, why = self.try_token(hs.remote if hs is not None else "?", presented)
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
    messages are dispatched by ``WebsockMessageHandler._handle_incoming_message``.
    """

    _adapters: "weakref.WeakSet[ViserAdapter]" = weakref.WeakSet()

    def __init__(self, server) -> None:
        self.server = server
        self._ws = getattr(server, "_websock_server", None)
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
        return out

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
                         origin=headers.get("Origin"), remote=str(remote[0]) if remote else "?")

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
