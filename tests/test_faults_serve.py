"""Fault injection against ``lunar-demo serve`` (issue 12): real servers, crafted clients.

- a corrupt agent refuses the start (exit 2, one paragraph), a background serve that
  inherited SIGINT ignored still stops on Ctrl-C;
- a DNS-rebinding page only watches a local lab, and is told so;
- wrong tokens back off; malformed messages are skipped (no traceback, the
  connection and the server go on);
- 20 visitors leave the operator its updates; clients that never read do not make the
  server's memory grow;
- the viser internals :class:`app.access.ViserAdapter` reads (and its ``/login`` route
  in front of viser's page server) are where it expects them;
- ``lunar-demo soak`` runs and passes.
"""

from __future__ import annotations

import gc
import http.client
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import msgspec
import pytest

from lunar_demo.agents.store import shipped_agents_dir
from tests.test_viewer import RawClient, guarded_viewer, session, wait_until  # noqa: F401 - fixtures

viser = pytest.importorskip("viser")

ALPHA = "α_s (Eq. 3 safety weight)"
CAMERA = {"type": "ViewerCameraMessage", "wxyz": [1, 0, 0, 0], "position": [0, 0, 5], "fov": 1.0, "near": 0.01,
          "far": 1000.0, "image_height": 600, "image_width": 800, "look_at": [0, 0, 0], "up_direction": [0, 0, 1]}
CLI = [sys.executable, "-c", "from lunar_demo.app.cli import main; main()"]


@pytest.fixture
def local_viewer(session):
    from lunar_demo.app.viewer import LabViewer

    v = LabViewer(session, port=0)  # no --host: local mode
    session.start()
    v.start()
    yield v
    v.close()


def _rss_mb(pid: int | None = None) -> float:
    with open(f"/proc/{pid or 'self'}/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6


def _access_md(client: RawClient) -> str:
    """The access line the page shows this browser (the latest one)."""
    def find():
        with client._lock:
            return next((m["props"]["_markdown"] for m in reversed(client.msgs)
                         if m.get("type") == "GuiMarkdownMessage"
                         and any(w in m["props"].get("_markdown", "") for w in ("Operator", "Watching"))), None)

    return wait_until(find, timeout=20, what="the access text")


def _camera_moves(client: RawClient) -> int:
    with client._lock:
        return sum(1 for m in client.msgs if m.get("type") == "SetCameraPositionMessage")


def _rover_updates(client: RawClient) -> int:
    with client._lock:
        return sum(1 for m in client.msgs if m.get("name") == "/rover" and "Position" in str(m.get("type", "")))


# ============================================================================ start and stop
def _serve_cmd(tmp_path: Path, *extra: str) -> list[str]:
    return CLI + ["serve", "--stage", "scene1", "--small", "--mode", "kinematic", "--port", "0",
                  "--runs-dir", str(tmp_path / "runs"), *extra]


def test_serve_refuses_an_agent_whose_policy_is_truncated(tmp_path):
    """Issue 12, Reliability 3: the lab used to start, and nothing ever drove."""
    agent = tmp_path / "broken"
    shutil.copytree(shipped_agents_dir() / "ppo_light_scene1", agent)
    data = (agent / "policy.pt").read_bytes()
    (agent / "policy.pt").write_bytes(data[: len(data) // 3])
    proc = subprocess.Popen(_serve_cmd(tmp_path, "--agent", str(agent)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=180)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"serve started with a truncated policy.pt and kept serving:\n{out}\n{err[-2000:]}")
    assert proc.returncode == 2, err
    assert "Traceback" not in err and "http://" not in out
    msg = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(msg) == 1 and "policy.pt does not load" in msg[0] and "did not start" in msg[0], err


def test_a_background_serve_stops_on_ctrl_c(tmp_path):
    """Issue 12, Reliability 6: started from a script (`serve &`) SIGINT arrives ignored."""
    proc = subprocess.Popen(_serve_cmd(tmp_path, "--agent", "astar"), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    try:
        lines = []
        t_end = time.monotonic() + 180
        while time.monotonic() < t_end:
            line = proc.stdout.readline()
            lines.append(line)
            if "Ctrl-C stops the server" in line or not line:
                break
        assert any("Ctrl-C stops" in ln for ln in lines), "".join(lines)
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            pytest.fail("serve ignored SIGINT (it inherited SIG_IGN and kept it)")
        assert proc.returncode in (0, 130)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ============================================================================ access
def test_a_dns_rebinding_page_only_watches_a_local_lab_and_is_told_so(local_viewer, session):
    """Issue 12, Security 1-2: Host and Origin both name the attacker's host, resolved to 127.0.0.1."""
    v = local_viewer
    evil = f"rebind.evil.example:{v.port}"
    alpha = session.settings()["alpha_s"]
    c = RawClient(f"ws://{evil}/", sock=socket.create_connection(("127.0.0.1", v.port)), origin=f"http://{evil}")
    try:
        c.send(CAMERA)
        slider = c.gui(ALPHA)
        assert slider["props"]["disabled"] is True
        c.send({"type": "GuiUpdateMessage", "uuid": slider["uuid"], "updates": {"value": 1.9}})
        time.sleep(1.0)
        session.playback.tick()
        assert session.settings()["alpha_s"] == alpha
        assert not any(v.access.is_operator(cid) for cid in v.clients)
        text = _access_md(c)
        assert "Operator (local" not in text and "Watching" in text and "may only watch" in text
        assert f"http://127.0.0.1:{v.port}/" in text  # where the operator's page is
        assert "rebind.evil.example" not in text  # nothing from the request is echoed into the page
    finally:
        c.close()
    # The lab's own local addresses are the operator, with or without an Origin.
    for host in (f"127.0.0.1:{v.port}", f"localhost:{v.port}"):
        ok = RawClient(f"ws://{host}/", sock=socket.create_connection(("127.0.0.1", v.port)),
                       origin=f"http://{host}")
        try:
            assert ok.gui(ALPHA)["props"]["disabled"] is False
            assert "Operator" in _access_md(ok)
        finally:
            ok.close()
    # The right Host with another site's Origin, or the right name on another port, only watches.
    for host, origin in ((f"127.0.0.1:{v.port}", "http://evil.example"),
                         (f"127.0.0.1:{v.port + 1}", f"http://127.0.0.1:{v.port + 1}")):
        bad = RawClient(f"ws://{host}/", sock=socket.create_connection(("127.0.0.1", v.port)), origin=origin)
        try:
            assert bad.gui(ALPHA)["props"]["disabled"] is True
        finally:
            bad.close()


@pytest.mark.parametrize("host, origin, ok", [
    ("127.0.0.1:8080", None, True),  # a program (browsers always send an Origin)
    ("localhost:8080", "http://localhost:8080", True),
    ("LocalHost:8080", "http://localhost:8080", True),
    ("[::1]:8080", "http://[::1]:8080", True),
    ("rebind.evil.example:8080", "http://rebind.evil.example:8080", False),  # DNS rebinding
    ("127.0.0.1:8080", "http://evil.example", False),  # another site's page
    ("127.0.0.1:8080", "null", False),  # a sandboxed frame or a file
    ("127.0.0.1:8080", "http://127.0.0.1:8081", False),
    ("127.0.0.1:8081", "http://127.0.0.1:8081", False),  # another port: another server's page
    ("127.0.0.1:8080@evil.example", None, False),
    (None, None, False),
])
def test_the_local_lab_admits_only_its_own_address(host, origin, ok):
    from lunar_demo.app.access import Handshake, local_origin_ok

    assert local_origin_ok(Handshake(host=host, origin=origin), 8080)[0] is ok
    assert local_origin_ok(None, 8080)[0] is False  # no handshake (viser changed): fail closed


def test_a_refused_cross_origin_visitor_is_not_told_it_is_the_operator(local_viewer):
    """Issue 12, Security 2: a page of another site watching a local lab read "Operator (local server…)"."""
    v = local_viewer
    c = RawClient(f"ws://127.0.0.1:{v.port}/", origin="http://evil.example")
    try:
        assert c.gui(ALPHA)["props"]["disabled"] is True
        text = _access_md(c)
        assert "Operator" not in text, text
        assert "another site" in text and "may only watch" in text
        assert c.gui("Operator token")["props"]["visible"] is False  # a local lab prints no token to type
    finally:
        c.close()


def test_wrong_tokens_back_off(guarded_viewer, session):
    """Issue 12, Security 5: after a few wrong tokens even the right one waits."""
    from lunar_demo.app.access import Backoff

    v = guarded_viewer
    v.access.backoff = Backoff(free=2, base_s=3.0, max_s=3.0)
    # Through the URL (what a guessing script does).
    for _ in range(3):
        c = RawClient(f"ws://127.0.0.1:{v.port}/?token=guess1")
        assert c.gui(ALPHA)["props"]["disabled"] is True
        c.close()
    early = RawClient(f"ws://127.0.0.1:{v.port}/?token=sesame")
    try:
        assert early.gui(ALPHA)["props"]["disabled"] is True, "the right token was checked during the back-off"
    finally:
        early.close()
    time.sleep(3.2)
    late = RawClient(f"ws://127.0.0.1:{v.port}/?token=sesame")
    try:
        assert late.gui(ALPHA)["props"]["disabled"] is False
    finally:
        late.close()
    # Through the page's token field. Shorter than the token: unfinished typing, free.
    c = RawClient(f"ws://127.0.0.1:{v.port}/")
    try:
        box = c.gui("Operator token")
        for text in ("s", "se", "ses", "sesam"):
            c.send({"type": "GuiUpdateMessage", "uuid": box["uuid"], "updates": {"value": text}})
        for text in ("wrong1", "wrong2", "wrong3"):
            c.send({"type": "GuiUpdateMessage", "uuid": box["uuid"], "updates": {"value": text}})
        time.sleep(0.5)
        c.send({"type": "GuiUpdateMessage", "uuid": box["uuid"], "updates": {"value": "sesame"}})
        time.sleep(1.0)
        client_ids = list(v.clients)
        assert not any(v.access.is_operator(cid) for cid in client_ids), "unlocked during the back-off"
        time.sleep(3.0)
        c.send({"type": "GuiUpdateMessage", "uuid": box["uuid"], "updates": {"value": "sesame "}})
        assert c.gui(ALPHA, disabled=False)
    finally:
        c.close()


MALFORMED = [
    b"\x00\x01 not msgpack",
    b"\x93\x01\x02\x03",  # a msgpack list, not a message
    msgspec.msgpack.encode({"type": "NoSuchMessage"}),
    msgspec.msgpack.encode({"type": "ViewerCameraMessage", "wxyz": [1, 0, 0, 0]}),  # fields missing
    msgspec.msgpack.encode(dict(CAMERA, wxyz="bad")),
]


def test_malformed_messages_are_skipped_without_tracebacks(local_viewer, session, capfd, caplog, monkeypatch):
    """Issue 12, Security 3: each one printed a traceback and dropped the connection."""
    from lunar_demo.app import access

    BAD_MESSAGES = access.BadMessageLog()  # a fresh interval: client ids restart at 0 on every server
    monkeypatch.setattr(access, "BAD_MESSAGES", BAD_MESSAGES)
    v = local_viewer
    c = RawClient(f"ws://127.0.0.1:{v.port}/")
    slider = c.gui(ALPHA)
    capfd.readouterr()
    n0 = BAD_MESSAGES.total
    for _ in range(20):
        for raw in MALFORMED:
            c.ws.send(raw)
        c.ws.send("a text frame")
        for updates in (5, {"value": "x"}, {"nosuch": 1}):  # decode, then make viser's GUI handler raise
            c.send({"type": "GuiUpdateMessage", "uuid": slider["uuid"], "updates": updates})
    # The same connection still works: the operator's change applies, frames keep coming.
    c.send({"type": "GuiUpdateMessage", "uuid": slider["uuid"], "updates": {"value": 0.35}})
    wait_until(lambda: session.settings()["alpha_s"] == 0.35, timeout=10, what="a valid change after the junk")
    n = _rover_updates(c)
    wait_until(lambda: _rover_updates(c) > n + 5, timeout=10, what="frames after the junk")
    assert len(v.clients) == 1
    c.close()
    gc.collect()  # asyncio reports a never-retrieved task exception when the task is collected
    time.sleep(0.5)
    err = capfd.readouterr().err
    assert "Traceback" not in err + caplog.text, (err + caplog.text)[-3000:]
    assert not [r for r in caplog.records if r.exc_info], "a log record with a traceback"
    assert BAD_MESSAGES.total - n0 >= 20 * len(MALFORMED)
    lines = [r for r in caplog.records if "malformed" in r.getMessage()]
    assert 1 <= len(lines) <= 3, lines  # one line per client per interval, not one per message


@pytest.mark.slow
def test_twenty_visitors_leave_the_operator_its_updates(guarded_viewer, session):
    """Issue 12: with 20 simultaneous visitors the operator keeps most of its rover updates.

    A ratio to the operator's own rate alone, measured in the same test: the absolute rate
    (issue 12: above 10 per s) depends on the machine's load and is measured by
    ``lunar-demo serve-bench`` (README, "The browser lab"), not asserted here."""
    v = guarded_viewer
    op = RawClient(f"ws://127.0.0.1:{v.port}/?token=sesame")
    visitors = []

    def rate(seconds: float) -> float:
        n0, t0 = _rover_updates(op), time.monotonic()
        time.sleep(seconds)
        return (_rover_updates(op) - n0) / (time.monotonic() - t0)

    try:
        assert op.gui(ALPHA)["props"]["disabled"] is False
        time.sleep(2.0)
        alone = rate(6.0)
        assert alone > 0.0, "the operator got no rover updates at all"
        for _ in range(20):
            visitors.append(RawClient(f"ws://127.0.0.1:{v.port}/"))
        wait_until(lambda: len(v.clients) == 21, timeout=60, what="21 browsers")
        for c in visitors:
            c.gui(ALPHA)
        time.sleep(2.0)
        cams = [_camera_moves(c) for c in visitors]
        crowded = rate(8.0)
        # Session 26: the followers' chase view cost the publisher 70 % of its time (viser recomputed
        # each browser's camera orientation), and the operator got 2-4 updates/s of its 17 with 20
        # visitors; app/chase.py computes it once (17 of 17 on an idle machine). Starving is near 0.
        assert crowded >= 0.5 * alone, (f"the operator got {crowded:.1f} rover updates/s with 20 visitors, "
                                        f"against {alone:.1f} alone")
        moved = [_camera_moves(c) - n for c, n in zip(visitors, cams)]
        assert min(moved) >= 8, f"a visitor's chase view moved {min(moved)} times in 8 s (10 per s sent)"
        # and it can still change things
        s = op.gui(ALPHA)
        op.send({"type": "GuiUpdateMessage", "uuid": s["uuid"], "updates": {"value": 0.45}})
        wait_until(lambda: session.settings()["alpha_s"] == 0.45, timeout=10, what="the operator's change")
    finally:
        for c in visitors + [op]:
            c.close()


class SilentClient:
    """A websocket client that reads its first screenful, then never reads again (sans-I/O)."""

    def __init__(self, port: int) -> None:
        from websockets.client import ClientProtocol
        from websockets.uri import parse_uri

        self.sock = socket.create_connection(("127.0.0.1", port))
        self.proto = ClientProtocol(parse_uri(f"ws://127.0.0.1:{port}/"),
                                    subprotocols=[f"viser-v{viser.__version__}"], max_size=None)
        self.proto.send_request(self.proto.connect())
        self._flush()
        self.msgs: list[dict] = []
        self.sock.settimeout(30.0)
        while self.proto.state.name == "CONNECTING":
            self._pump(self.sock.recv(1 << 16))
        assert self.proto.state.name == "OPEN", self.proto.handshake_exc

    def _flush(self) -> None:
        for data in self.proto.data_to_send():
            if data:
                self.sock.sendall(data)

    def _pump(self, data: bytes) -> None:
        from websockets.frames import Frame, Opcode

        from lunar_demo.app.browser import decode_frame

        self.proto.receive_data(data)
        for ev in self.proto.events_received():
            if isinstance(ev, Frame) and ev.opcode == Opcode.BINARY:
                self.msgs.extend(decode_frame(bytes(ev.data)))
        self._flush()  # pongs

    def read_for(self, seconds: float) -> None:
        self.sock.settimeout(0.2)
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            try:
                self._pump(self.sock.recv(1 << 20))
            except socket.timeout:
                continue
        self.sock.settimeout(5.0)

    def send(self, msg: dict) -> None:
        self.proto.send_binary(msgspec.msgpack.encode(msg))
        self._flush()

    def close(self) -> None:
        self.sock.close()


@pytest.mark.slow
def test_clients_that_never_read_do_not_grow_the_servers_memory(guarded_viewer, session):
    """Issue 12: clients that stop reading (one of them flooding crafted changes) for 70 s.

    What bounds them: viser coalesces queued updates of one scene node into the newest,
    websockets stops writing to a socket whose buffers are full, its keepalive drops a
    client that does not answer pings (20 s + 20 s), and refusals are notified once per
    browser per interval, not once per message.
    """
    from lunar_demo.app.access import ViserAdapter

    v = guarded_viewer
    adapter = ViserAdapter(v.server)
    op = RawClient(f"ws://127.0.0.1:{v.port}/?token=sesame")
    silent = [SilentClient(v.port) for _ in range(5)]
    try:
        for c in silent:
            c.send(CAMERA)
            c.read_for(3.0)
        wait_until(lambda: len(v.clients) == 6, timeout=30, what="6 browsers")
        uuid = next(m["uuid"] for m in silent[0].msgs if (m.get("props") or {}).get("label") == ALPHA)
        time.sleep(3.0)
        rss0 = _rss_mb()
        backlog_max = 0
        t_end = time.monotonic() + 70.0
        k = 0
        while time.monotonic() < t_end:
            try:
                for _ in range(200):  # crafted changes the visitor never reads the refusals of
                    silent[0].send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": 0.1 + k % 7 * 0.01}})
                    k += 1
            except OSError:
                pass  # dropped
            backlog_max = max([backlog_max] + [adapter.backlog(cid) for cid in list(v.clients)])
            time.sleep(0.5)
        gc.collect()
        growth = _rss_mb() - rss0
        n0 = _rover_updates(op)
        wait_until(lambda: _rover_updates(op) > n0 + 10, timeout=10, what="the operator's updates")
        assert growth < 30.0, f"server RSS grew {growth:.0f} MB with clients that never read"
        assert backlog_max < 2000, backlog_max
        assert len(v.clients) == 1, "clients that never read were not dropped"
    finally:
        op.close()
        for c in silent:
            c.close()


# ============================================================================ viser internals
def test_the_viser_internals_the_adapter_reads_are_there(server):
    """Fails when a viser upgrade moves what app.access.ViserAdapter reads (pin viser, or update the adapter)."""
    from viser.infra import _infra

    from lunar_demo.app.access import Access, ViserAdapter, install_message_guard

    a = ViserAdapter(server)
    assert a.missing() == []
    install_message_guard()
    assert getattr(_infra._message_consumer, "_lunar_demo_guard", False)
    # The HTTP route in front of viser's page server: /login trades the token for the cookie.
    port = server.get_port()
    access = Access(True, "abc", port=port)
    assert a.route_http(access.http), "viser's websockets server (and its process_request) moved"
    login = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    login.request("GET", "/login?token=abc")
    r = login.getresponse()
    assert r.status == 303 and r.getheader("Location") == "/", "the /login route does not answer"
    cookie = r.getheader("Set-Cookie").split(";")[0]
    page = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    page.request("GET", "/")
    assert page.getresponse().status == 200  # viser still serves its page behind the route
    seen = []
    server.on_client_connect(lambda client: seen.append(client.client_id))
    c = RawClient(f"ws://127.0.0.1:{port}/?token=abc", origin=f"http://127.0.0.1:{port}",
                  additional_headers={"Cookie": cookie})
    try:
        wait_until(lambda: seen, timeout=10, what="the connection")
        hs = a.handshake(seen[0])
        assert hs is not None, "viser no longer keeps the websocket request on its connection"
        assert hs.host == f"127.0.0.1:{port}" and hs.origin == f"http://127.0.0.1:{port}"
        assert hs.token == "abc" and hs.remote == "127.0.0.1"
        assert f"{access.cookie.name}={hs.cookie_value(access.cookie.name)}" == cookie
        assert access.cookie_ok(hs)[0]
        assert isinstance(a.backlog(seen[0]), int)
        assert a.drop(seen[0], "test")
        wait_until(lambda: a.handshake(seen[0]) is None, timeout=10, what="the drop")
    finally:
        c.close()


from tests.test_viewer import server  # noqa: E402,F401 - fixture


# ============================================================================ soak
@pytest.mark.slow
def test_soak_two_minutes_passes(tmp_path):
    """CI's soak: `lunar-demo soak --minutes 2` (serve, a client, an agent driving; RSS, episodes, errors)."""
    port = _free_port()
    r = subprocess.run(CLI + ["soak", "--minutes", os.environ.get("LUNAR_DEMO_SOAK_MINUTES", "2"), "--small",
                              "--mode", "kinematic", "--port", str(port), "--json"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    import json

    res = json.loads(r.stdout)
    assert res["ok"] and res["episodes"] >= 1 and not res["errors"]
    assert len(res["samples"]) >= 6 and res["rss_baseline_mb"] > 0
    assert "RSS" in r.stderr and "episodes" in r.stderr  # the progress lines


def test_soak_counts_episodes_and_fails_on_errors(tmp_path):
    """The verdict's inputs (the server's log lines), and a soak whose server cannot start exits 1."""
    from lunar_demo.app import soak

    lines = ["12:00:00 INFO episode 1 (A* (planner)) reached the goal after 56 steps",
             "12:00:01 ERROR playback tick failed", "Traceback (most recent call last):",
             "error: --agent x: policy.pt does not load", "12:00:02 WARNING refused a change from watch-only browser 3"]
    assert [bool(soak._ERROR.search(ln)) for ln in lines] == [False, True, True, True, False]
    assert [bool(soak._EPISODE.search(ln)) for ln in lines] == [True, False, False, False, False]
    r = subprocess.run(CLI + ["soak", "--minutes", "0.2", "--small", "--mode", "kinematic", "--port",
                              str(_free_port()), "--agent", str(tmp_path / "no-such-agent")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "FAILED" in r.stdout and "Traceback" not in r.stderr


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_visers_wake_up_race_is_a_warning_and_other_publish_errors_keep_their_traceback(caplog):
    """Found by a 60-minute soak: viser's Event.set() from our thread raced its event loop
    once in 30 minutes ("deque mutated during iteration"); the message was already queued."""
    import logging

    from lunar_demo.app.viewer import report_publish_error

    with caplog.at_level(logging.WARNING, logger="lunar_demo.serve"):
        report_publish_error(RuntimeError("deque mutated during iteration"))
        report_publish_error(ValueError("a bad frame"))
    (race, bad) = caplog.records
    assert race.levelno == logging.WARNING and "raced" in race.getMessage() and race.exc_info is None
    assert bad.levelno == logging.ERROR and bad.exc_info is not None
