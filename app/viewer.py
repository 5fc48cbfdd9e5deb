"""The browser lab (Viser) around one :class:`app.session.LabSession`: ``LabViewer``, the publisher.

Three threads, one direction of data:

* the session's playback thread (:mod:`app.playback`) steps the env and publishes a plain
  :class:`~app.playback.Frame` (``env.snapshot()`` plus labels) 20 times a second;
* the viewer's publisher thread (here) reads the latest frame and mutates the scene
  handles inside ``server.atomic()`` at most ``scene_hz`` times a second, and the
  text, image and plot panels at ``gui_hz`` — so a websocket carries ~0.2 MB/s;
* viser's callback threads only check who is asking and call a session method that
  queues the request (each browser's controls: :mod:`app.controls`). Nothing slow runs in a callback; training runs in a child
  process (:mod:`app.trainer`).

Access (:mod:`app.access`). Bound to 127.0.0.1 (the default) a browser is the operator
when its page came from this lab's own local address (Host 127.0.0.1, localhost or
[::1] with the lab's port, and a matching Origin): only this machine can connect, and
whoever can use it can run ``lunar-demo`` anyway. A page of another site, or a
DNS-rebinding page that reaches 127.0.0.1 under its own name, only watches. With
``--host`` (a classroom: ``--host 0.0.0.0``) visitors watch; only a browser that
presents the operator token printed at start may change settings, train or save. The
printed operator URL (``/login?token=…``) trades the token for an HttpOnly cookie and
redirects to ``/``, so the token leaves the address bar; anyone may also type the token
into the "Operator token" field, with a growing wait after wrong ones. Every control is
made per browser, disabled for visitors (a slider as a locked number box), and every
callback checks server-side which browser sent it — a crafted message from a visitor is refused
like a click, and a malformed one is skipped with one log line per browser per interval.

Start-up (``lunar-demo serve``) is :mod:`app.serve`.

No control takes a file-system path: stages, agents and saved names are chosen from
lists the server made (shipped agents, agents trained or saved under its runs folder).
"""

from __future__ import annotations

import contextlib
import io
import logging
import socket
import threading
import time
from typing import Optional

from .access import Access, ViserAdapter, operator_url
from .chase import ChaseCamera, chase_pose, point_cameras
from .controls import ClientControls
from .lesson_view import LessonView
from . import ab_view, whatif
from .panels import Panels
from .scene import SceneView
from .session import LabSession

log = logging.getLogger("lunar_demo.serve")


# =========================================================================== the viewer
def is_viser_notify_race(exc: BaseException) -> bool:
    """viser's message buffer pulses its asyncio.Event from the caller's thread as well as
    the event loop's, which now and then races the loop ("deque mutated during iteration").
    The message itself is already queued, and the next one wakes the sender: nothing is lost."""
    return isinstance(exc, RuntimeError) and "mutated during iteration" in str(exc)


def report_publish_error(exc: BaseException) -> None:
    """One log line for a failed publish: a warning for viser's harmless wake-up race (it
    is not ours to fix, and must not fail a soak), the whole traceback for anything else."""
    if is_viser_notify_race(exc):
        log.warning("viser's message wake-up raced the event loop (%s); the update is queued", exc)
    else:
        log.error("publishing failed", exc_info=exc)


class LabViewer:
    """A viser server showing one session to every browser; see the module docstring.

    Args:
        session: the lab session (not started by the viewer).
        host, port: where to listen (port 0: any free port).
        token_required: visitors watch, operators need the token (``--host`` given).
        token: the operator token (random when None).
        scene_hz: most scene updates per second sent to browsers (the playback makes 20).
        gui_hz: text, depth image and plot updates per second.
        max_vertices: terrain display budget.
    """

    def __init__(self, session: LabSession, host: str = "127.0.0.1", port: int = 8080, token_required: bool = False,
                 token: Optional[str] = None, scene_hz: float = 30.0, gui_hz: float = 4.0,
                 max_vertices: int = 250_000) -> None:
        import viser

        self.session = session
        self.scene_hz, self.gui_hz = float(scene_hz), float(gui_hz)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner shows a URL without the token
            self.server = viser.ViserServer(host=host, port=port, label="lunar-demo lab", verbose=False)
        self.host = host
        self.port = self.server.get_port()
        self.adapter = ViserAdapter(self.server)  # the handshake of each browser; malformed messages skipped
        self.access = Access(token_required, token, host=host, port=self.port)
        self.access.login_served = self.adapter.route_http(self.access.http)  # /login: the token for a cookie
        self.server.gui.configure_theme(control_width="large", dark_mode=True, show_share_button=False,
                                        brand_color=(230, 180, 40))
        self.scene = SceneView(self.server, max_vertices=max_vertices)
        self.panels = Panels(self.server)
        self.lessons = LessonView()  # the Lessons tab, the map-build note, lesson and top-down cameras
        self.clients: dict[int, ClientControls] = {}
        self.chase = ChaseCamera()  # the followers' one smoothed heading
        self._clients_lock = threading.Lock()
        # The shared tab handles admit one `with` at a time: browsers connecting together
        # (viser runs connect callbacks in a thread pool) and the publisher making a plot
        # take turns, else a visitor's controls fail half-made.
        self._tabs_lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self.scene_updates = 0  # frames sent (for tests and the benchmark)
        self.map_version = -1
        self._seen: dict[str, int] = {}
        self._compare_shown = False
        self._draw_map()
        self._publish_scene(self.session.frame, trail=True)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)

    # ------------------------------------------------------------------ urls
    def urls(self) -> dict[str, str]:
        """The operator URL (``/login?token=…`` when a token is needed) and the visitors' URL.

        Opened, the operator URL sets the operator cookie and shows ``/``: the token leaves
        the address bar. Without the /login route (viser's internals moved) it is the plain
        page, and the operator pastes the token.
        """
        host = self.host
        if host in ("0.0.0.0", "::", ""):
            local = "127.0.0.1"
            lan = _lan_address()
        else:
            local = lan = host
        out = {"visitor": f"http://{lan}:{self.port}/"}
        login = self.access.required and self.access.login_served
        out["operator"] = operator_url(local, self.port, self.access.token) if login else f"http://{local}:{self.port}/"
        if self.access.required and lan != local:
            out["operator_remote"] = operator_url(lan, self.port, self.access.token) if login else out["visitor"]
        return out

    # ------------------------------------------------------------------ clients
    def _on_connect(self, client) -> None:
        hs = self.adapter.handshake(client.client_id)
        op = self.access.admit(client.client_id, hs)
        why = "" if op else self.access.why_watching(client.client_id)
        log.info("browser %s connected (%s)", client.client_id, "operator" if op else f"watching: {why}")
        snap = self.session.frame.snap
        cam = chase_pose(snap["position"], snap["yaw"])
        client.camera.position, client.camera.look_at = cam[0], cam[1]
        client.camera.up_direction = (0.0, 0.0, 1.0)
        with self._tabs_lock:
            ctl = ClientControls(self, client, op, remote=hs.remote if hs is not None else "?")
        with self._clients_lock:
            self.clients[client.client_id] = ctl

    def rebuild_controls(self, client) -> None:
        """Replace a browser's controls (a visitor who typed the token becomes an operator)."""
        with self._clients_lock:
            old = self.clients.pop(client.client_id, None)
        if old is not None:
            old.remove()
        with self._tabs_lock:
            ctl = ClientControls(self, client, self.access.is_operator(client.client_id),
                                 remote=old.remote if old is not None else "?")
        with self._clients_lock:
            self.clients[client.client_id] = ctl

    def _on_disconnect(self, client) -> None:
        self.access.forget(client.client_id)
        with self._clients_lock:
            self.clients.pop(client.client_id, None)

    def set_colouring(self, colour: str) -> str:
        if colour not in ("slope", "elevation"):
            return "unknown colouring"
        self._pending_colour = colour
        return f"terrain coloured by {colour}"

    def hide_compare(self) -> str:
        self._hide_compare = True
        return "comparison paths hidden"

    # ------------------------------------------------------------------ publishing
    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="lab-publisher", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(3.0)
        self.server.stop()

    def _draw_map(self) -> None:
        s = self.session
        with self.server.atomic():
            self.scene.set_terrain(s.heightmap)
        self.map_version = s.versions.map
        self.drawn_stage = s.stage_label()  # the header names the map in view
        self._zrange = (float(s.heightmap.heights.min()), float(s.heightmap.heights.max()))
        f = s.frame
        pos, look = chase_pose(f.snap["position"], f.snap["yaw"], back=14.0, up=7.0)
        self.server.initial_camera.position = pos
        self.server.initial_camera.look_at = look
        self.server.initial_camera.up = (0.0, 0.0, 1.0)

    def _publish_scene(self, frame, trail: bool) -> None:
        with self.server.atomic():
            self.scene.update(frame.snap, d_goal=frame.reward["d_goal"], episode=frame.episode, trail=trail)
            ab_view.publish_scene(self)  # rover B beside it (app/ab_view.py)
        self.scene_updates += 1

    def _changed(self, name: str, version: int) -> bool:
        if self._seen.get(name) != version:
            self._seen[name] = version
            return True
        return False

    def _loop(self) -> None:
        """Publish each new frame as it comes (at most ``scene_hz``), panels at ``gui_hz``."""
        s = self.session
        last_seq = -1
        last_scene = last_gui = last_trail = last_cam = 0.0
        while not self._stop.is_set():
            try:
                f = s.wait_frame(last_seq, timeout=0.05)
                now = time.monotonic()
                if s.versions.map != self.map_version:
                    self._draw_map()
                    last_trail = 0.0
                colour = getattr(self, "_pending_colour", None)
                if colour is not None:
                    self._pending_colour = None
                    with self.server.atomic():
                        self.scene.set_colouring(colour)
                if f.seq != last_seq and now - last_scene >= 1.0 / self.scene_hz:
                    trail = now - last_trail >= 1.0 / self.gui_hz
                    if trail:
                        last_trail = now
                    self._publish_scene(f, trail)
                    last_seq, last_scene = f.seq, now
                if now - last_cam >= 0.1:
                    last_cam = now
                    self._follow_cameras(f.snap)
                if now - last_gui >= 1.0 / self.gui_hz:
                    last_gui = now
                    with self._tabs_lock:
                        self._publish_gui(f)
            except Exception as exc:  # noqa: BLE001 - the publisher must outlive a bad frame
                report_publish_error(exc)
                self._stop.wait(0.2)

    def _publish_gui(self, f) -> None:
        s, p = self.session, self.panels
        pending = s.settings()
        status = ""
        if s.trainer is not None and s.trainer.status.active:
            st = s.trainer.status
            status = f"training {st.run}: {st.timesteps:,}/{st.total:,} steps, {st.fps:.0f} steps/s"
        elif s.messages:
            status = s.messages[-1][1]
        building = self.lessons.building(self)
        p.update_header(f, self.drawn_stage, self.scene.hm.provenance.describe(), self.scene.terrain_info(), status,
                        s.steps_per_s(), building=building)
        self.lessons.publish(self, building)
        p.update_terms(f, pending)
        p.update_depth(f)
        p.update_legend(f.snap["mode"], self.scene.colour, self._zrange)
        if self._changed("settings", s.versions.settings):
            p.update_slip_model(pending)
        if self._changed("episode", s.versions.episode) | self._changed("plots", s.plots_since):
            p.update_metrics(s.history, since=s.plots_since)
        if s.trainer is not None and (self._changed("training", s.versions.training) or s.trainer.status.active):
            p.update_training(s.trainer.status)
        if self._changed("messages", s.versions.messages):
            p.update_log(s.messages)
        whatif.publish(self, f)  # re-scoring table and paths, the Train card (app/whatif.py)
        ab_view.publish(self, f)  # the A/B card, the Sweeps tab, their pickers (app/ab_view.py)
        if self._changed("paths", s.versions.paths):
            self.scene.set_astar(s.astar_path)
        # A comparison belongs to its episode's task (the result names it): once the rover is on
        # another, its card says so and its paths go.
        res = s.compare_result
        stale = res is not None and res.get("episode") != f.episode
        if self._changed("compare", s.versions.compare) | self._changed("compare_stale", stale):
            state = "stale" if stale and s.compare_state == "idle" else s.compare_state
            p.update_compare(res, state, episode=f.episode)
            self.scene.set_compare(res if res is not None and state == "idle" else None)
        if getattr(self, "_hide_compare", False):
            self._hide_compare = False
            self.scene.set_compare(None)
        with self._clients_lock:
            clients = list(self.clients.values())
        for c in clients:
            try:
                c.sync()
            except Exception:  # noqa: BLE001 - a browser that just left
                pass

    # ------------------------------------------------------------------ cameras
    def _follow_cameras(self, snap) -> None:
        """Every browser that follows the rover gets the one shared chase view (app/chase.py)."""
        with self._clients_lock:
            clients = list(self.clients.values())
        cams = []
        for c in clients:
            try:
                if not self.lessons.top_down(self, c) and c.follow.value:
                    cams.append(c.client.camera)
            except Exception:  # noqa: BLE001 - the browser left
                pass
        if not cams:
            self.chase.reset()
            return
        pos, look = self.chase.pose(snap)
        point_cameras(cams, pos, look)  # a browser that left is skipped there


def _lan_address() -> str:
    """This machine's address on the local network (for the visitors' URL)."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("10.255.255.255", 1))  # no packet is sent: this only picks a route
            return s.getsockname()[0]
    except OSError:
        return socket.gethostname()
