"""``lunar-demo serve``: the browser lab (Viser) around one :class:`app.session.LabSession`.

Three threads, one direction of data:

* the session's playback thread steps the env and publishes a plain
  :class:`~app.session.Frame` (``env.snapshot()`` plus labels) 20 times a second;
* the viewer's publisher thread (here) reads the latest frame and mutates the scene
  handles inside ``server.atomic()`` at most ``scene_hz`` times a second, and the
  text, image and plot panels at ``gui_hz`` — so a websocket carries ~0.2 MB/s;
* viser's callback threads only check who is asking and call a session method that
  queues the request. Nothing slow runs in a callback; training runs in a child
  process (:mod:`app.trainer`).

Access (:mod:`app.access`). Bound to 127.0.0.1 (the default) a browser is the operator
when its page came from this lab's own local address (Host 127.0.0.1, localhost or
[::1] with the lab's port, and a matching Origin): only this machine can connect, and
whoever can use it can run ``lunar-demo`` anyway. A page of another site, or a
DNS-rebinding page that reaches 127.0.0.1 under its own name, only watches. With
``--host`` (a classroom: ``--host 0.0.0.0``) visitors watch; only a browser that
presents the operator token printed at start may change settings, train or save. The
printed operator URL carries the token in the ``websocket`` query parameter that
viser's client honours (the server reads it from the websocket request); anyone may
also type the token into the "Operator token" field, with a growing wait after wrong
ones. Every control is made per browser, disabled for visitors, and every callback
checks server-side which browser sent it — a crafted message from a visitor is refused
like a click, and a malformed one is skipped with one log line per browser per interval.

No control takes a file-system path: stages, agents and saved names are chosen from
lists the server made (shipped agents, agents trained or saved under its runs folder).
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable, Optional

import numpy as np

from .access import Access, ViserAdapter, operator_url
from .panels import Panels
from .scene import SceneView
from .session import ASTAR, CHOICES, DEM_STAGE, TELEOP_ACTIONS, LabSession

log = logging.getLogger("lunar_demo.serve")


# =========================================================================== per-browser controls
class ClientControls:
    """One browser's controls, wired to the session (disabled for a visitor)."""

    def __init__(self, viewer: "LabViewer", client, operator: bool, remote: str = "?") -> None:
        self.viewer = viewer
        self.client = client
        self.operator = operator
        self.remote = remote  # the browser's address: wrong tokens back off per address
        s = viewer.session
        gui = _Recorder(client.gui)
        self.gui = gui
        p = viewer.panels
        self.locked: list[Any] = []  # operator-only handles (drawn disabled for a visitor)
        self._refused_at = self._notified_at = -1e9
        self.follow_yaw: Optional[float] = None
        off = not operator

        self.access_md = gui.add_markdown(self._access_text(), order=1)
        # Only a classroom lab has a token to type (a local lab prints none).
        self.token_box = gui.add_text("Operator token", "", visible=off and viewer.access.required, order=2,
                                      hint="Paste the token printed by `lunar-demo serve` to unlock the controls")
        self.token_box.on_update(self._on_token)

        cur = s.settings()
        with p.tabs["Run"]:
            self.stage = self._lock(gui.add_dropdown("Stage", s.stages, initial_value=s.stage, disabled=off, order=1,
                                                     hint="Curriculum stage (a new map and a new episode)"))
            self._wire(self.stage, lambda v: s.set_stage(v))
            agents = s.agent_options()
            self.agent = self._lock(gui.add_dropdown(
                "Agent", agents, initial_value=s.agent_label if s.agent_label in agents else agents[0],
                disabled=off, order=2, hint="Shipped agents, agents trained or saved here, A*, random, teleop"))
            self._wire(self.agent, lambda v: s.set_agent(v))
            self.mode = self._lock(gui.add_dropdown("Dynamics", CHOICES["mode"], initial_value=cur["mode"], disabled=off,
                                                    order=3, hint="physics: PyBullet contact, measured slip; "
                                                                  "kinematic: Eq. 2, fast, no slip"))
            self._wire(self.mode, lambda v: s.configure("mode", v))
            self.play = self._lock(gui.add_button_group("Playback", ["play", "pause", "step"], disabled=off, order=4))
            self._wire(self.play, self._on_play, click=True)
            self.seed = self._lock(gui.add_number("Seed", s.next_seed, min=0, max=2**31 - 1, step=1, disabled=off,
                                                  order=5, hint="Reset starts an episode with this seed"))
            self.reset = self._lock(gui.add_button("Reset (applies pending settings)", disabled=off, order=6))
            self._wire(self.reset, lambda: s.reset(int(self.seed.value)), click=True)
            self.speed = self._lock(gui.add_slider("Speed [steps/s]", 1, 60, 1, int(s.speed), disabled=off, order=7,
                                                   hint="Control steps per second: 5 = real time, 20 = 4×"))
            self._wire(self.speed, lambda v: s.set_speed(v))
            self.follow = gui.add_checkbox("Follow camera", True, order=8, hint="Chase the rover (this browser only)")
            self.colour = self._lock(gui.add_dropdown("Terrain colour", ("slope", "elevation"),
                                                      initial_value=viewer.scene.colour, disabled=off, order=9))
            self._wire(self.colour, viewer.set_colouring)
            self.show_astar = self._lock(gui.add_checkbox("Show A* path", s.show_astar, disabled=off, order=10,
                                                          hint="Plan and draw A*'s path for every episode"))
            self._wire(self.show_astar, lambda v: s.set_show_astar(v))
            self.teleop = self._lock(gui.add_button_group("Teleop (agent: keyboard / teleop)", list(TELEOP_ACTIONS),
                                                          disabled=off, order=11))
            self._wire(self.teleop, lambda: s.teleop(self.teleop.value), click=True)
            if operator:
                self._add_hotkeys()
        with p.tabs["Reward"]:
            sl = self._slider
            self.settings = {
                "alpha_s": sl("α_s (Eq. 3 safety weight)", 0.0, 2.0, 0.05, cur["alpha_s"], 1),
                "slip_a": sl("A (slip = A·e^{Bθ})", 0.0, 0.5, 0.005, cur["slip_a"], 2),
                "slip_b": sl("B [1/deg]", -0.2, 0.3, 0.005, cur["slip_b"], 3),
                "slip_c": sl("C (β = C·e^{D|φ|}) [deg]", 0.0, 5.0, 0.02, cur["slip_c"], 4),
                "slip_d": sl("D [1/deg]", -0.1, 0.4, 0.005, cur["slip_d"], 5),
                "theta_max": sl("θ_max [deg] (pitch limit)", 5.0, 45.0, 0.5, cur["theta_max"], 6),
                "phi_max": sl("φ_max [deg] (roll limit)", 5.0, 45.0, 0.5, cur["phi_max"], 7),
                "d_goal": sl("d_goal [m] (goal radius)", 0.2, 5.0, 0.1, cur["d_goal"], 8),
                "d_min": sl("d_min [m] (collision distance)", 0.0, 2.0, 0.05, cur["d_min"], 9),
            }
            self.settings["slip_source"] = self._lock(gui.add_dropdown(
                "Slip in the reward", CHOICES["slip_source"], initial_value=cur["slip_source"], disabled=off, order=10,
                hint="model: Eq. 6 from pitch and roll; measured: from the physics (a what-if)"))
            for name, h in self.settings.items():
                self._wire(h, lambda v, name=name: s.configure(name, v))
            self.apply = self._lock(gui.add_button("Reset now to apply", disabled=off, order=11))
            self._wire(self.apply, lambda: s.reset(), click=True)
        with p.tabs["Train"]:
            self.algo = self._lock(gui.add_dropdown("Algorithm", ("ppo", "dqn"), disabled=off, order=1))
            self.preset = self._lock(gui.add_dropdown("Preset", ("fast", "paper"), disabled=off, order=2,
                                                      hint="fast: CPU minutes; paper: Tables 2 and 4"))
            self.timesteps = self._lock(gui.add_number("Timesteps", 20_000, min=64, max=5_000_000, step=64,
                                                       disabled=off, order=3))
            self.train_stages = self._lock(gui.add_dropdown("Train on", ("current", "curriculum"), disabled=off, order=4,
                                                            hint="current: this stage; curriculum: scene1 → hazards → scene2 → scene3"))
            # On a 2-core laptop one env in the trainer's own process trains about as fast
            # as two worker processes (the gradient updates dominate) and needs ~0.7 GB less.
            self.n_envs = self._lock(gui.add_number("Parallel envs", 1 if (os.cpu_count() or 1) <= 2 else 2, min=1,
                                                    max=16, step=1, disabled=off, order=4.5,
                                                    hint="Envs stepping in parallel (worker processes when > 1)"))
            self.drive_live = self._lock(gui.add_checkbox("Rover drives the latest policy while training",
                                                          s.drive_live, disabled=off, order=5))
            self._wire(self.drive_live, lambda v: setattr(s, "drive_live", bool(v)) or "")
            self.train = self._lock(gui.add_button("Train", disabled=off, order=6, color="green"))
            self._wire(self.train, lambda: s.train(self.algo.value, self.preset.value, int(self.timesteps.value),
                                                   self.train_stages.value, n_envs=int(self.n_envs.value)), click=True)
            self.stop = self._lock(gui.add_button("Stop", disabled=off, order=7, color="red"))
            self._wire(self.stop, s.stop_training, click=True)
            self.save_name = self._lock(gui.add_text("Save as", "", disabled=off, order=8,
                                                     hint="A name (letters, digits, - and _); saved under the runs folder"))
            self.save = self._lock(gui.add_button("Save trained agent", disabled=off, order=9))
            self._wire(self.save, lambda: s.save_agent(self.save_name.value), click=True)
        with p.tabs["Compare"]:
            self.compare = self._lock(gui.add_button("Compare PPO, DQN and A*", disabled=off, order=1))
            self._wire(self.compare, s.compare, click=True)
            self.clear = self._lock(gui.add_button("Hide comparison paths", disabled=off, order=2))
            self._wire(self.clear, viewer.hide_compare, click=True)
        self.synced = (-1, -1, "")

    # ---------------------------------------------------------------- helpers
    def _slider(self, label, lo, hi, step, value, order):
        value = float(min(max(value, lo), hi))
        return self._lock(self.gui.add_slider(label, lo, hi, step, value, disabled=not self.operator, order=order))

    def _lock(self, handle):
        self.locked.append(handle)
        return handle

    def _access_text(self) -> str:
        """What this browser may do, and how a watcher becomes the operator (nothing echoed from the request)."""
        a = self.viewer.access
        if not a.required:
            if self.operator:
                return ("<small>**Operator** (local lab): this page was opened from this machine's lab address, so "
                        "it may change settings, train and save.</small>")
            why = a.why_watching(self.client.client_id) or "this page did not come from this lab's local address"
            return (f"<small>**Watching** (read-only): {why}, so this browser may only watch; its controls are "
                    f"locked. To change settings, open http://127.0.0.1:{a.port}/ in a browser on the machine that "
                    "runs the lab.</small>")
        if self.operator:
            return "<small>**Operator**: you may change settings, train and save.</small>"
        return ("<small>**Watching** (read-only): controls are locked. The lecturer's browser holds the operator "
                "token; with it, paste it into 'Operator token' below.</small>")

    def _watch_only_text(self) -> str:
        if self.viewer.access.required:
            return "This browser cannot change the lab: it has no operator token."
        return (f"This page did not come from this lab's local address; open http://127.0.0.1:"
                f"{self.viewer.access.port}/ on the lab's machine to change settings.")

    def _wire(self, handle, fn: Callable[..., str], click: bool = False) -> None:
        """Attach ``fn`` behind the server-side operator check."""
        viewer = self.viewer

        def cb(event) -> None:
            if event.client_id is None:
                return  # our own value sync, not a browser
            if not viewer.access.is_operator(event.client_id):
                now = time.monotonic()
                if now - self._refused_at > 10.0:  # one line per browser per 10 s, not a flood
                    self._refused_at = now
                    log.warning("refused a change from watch-only browser %s", event.client_id)
                # A notification is a new message each time: one per browser per 2 s, so a
                # client that floods changes and never reads cannot pile them up.
                if event.client is not None and now - self._notified_at > 2.0:
                    self._notified_at = now
                    event.client.add_notification("Watch only", self._watch_only_text(), auto_close_seconds=4,
                                                  color="red")
                self.sync(force=True)
                return
            try:
                msg = fn() if click else fn(handle.value)
            except Exception as exc:  # noqa: BLE001 - a bad input is a message, not a dead callback
                log.exception("control failed")
                msg = f"error: {exc}"
            if msg and event.client is not None:
                event.client.add_notification("lunar-demo", msg, auto_close_seconds=4)

        (handle.on_click if click else handle.on_update)(cb)

    def _add_hotkeys(self) -> None:
        s = self.viewer.session
        keys = {"W": "forward", "A": "left", "Q": "gentle left", "E": "gentle right", "D": "right", "S": "slow"}
        for key, cmd in keys.items():
            h = self.gui.add_command(f"Teleop: {cmd}", description="drive 1 s (agent: keyboard / teleop)", hotkey=key)

            def trigger(event, cmd=cmd) -> None:
                if self.viewer.access.is_operator(getattr(event, "client_id", self.client.client_id)):
                    s.teleop(cmd)

            h.on_trigger(trigger)

    def _on_play(self) -> str:
        v = self.play.value
        s = self.viewer.session
        if v == "step":
            return s.step_once()
        return s.set_paused(v == "pause")

    def _on_token(self, event) -> None:
        if event.client_id is None or event.client_id != self.client.client_id:
            return
        access = self.viewer.access
        if not access.required or not self.token_box.value:
            return
        ok, msg = access.try_token(self.remote, self.token_box.value)
        if ok:
            access.grant(self.client.client_id)
            self.viewer.rebuild_controls(self.client)
            self.client.add_notification("Unlocked", "This browser is now an operator.", auto_close_seconds=4)
        else:
            if "wait" in msg.lower():
                log.warning("wrong operator tokens from %s: backing off", self.remote)
            self.client.add_notification("Wrong token", msg, auto_close_seconds=4, color="red")

    def remove(self) -> None:
        """Take this browser's controls off its page (before making an operator's set)."""
        self.gui.remove_all()

    def sync(self, force: bool = False) -> None:
        """Show the session's settings, stage and agent (after a change from any browser)."""
        s = self.viewer.session
        key = (s.versions.settings, s.versions.agents, s.stage + s.agent_label)
        if key == self.synced and not force:
            return
        self.synced = key
        cur = s.settings()
        for name, h in self.settings.items():
            v = cur[name]
            h.value = float(min(max(v, h.min), h.max)) if isinstance(v, float) else v
        self.mode.value = cur["mode"]
        self.stage.value = s.stage
        opts = tuple(s.agent_options())
        if tuple(self.agent.options) != opts:
            self.agent.options = opts
        if s.agent_label in opts:
            self.agent.value = s.agent_label
        self.speed.value = int(round(min(max(s.speed, 1), 60)))
        self.show_astar.value = s.show_astar
        self.colour.value = self.viewer.scene.colour
        self.drive_live.value = s.drive_live


# =========================================================================== the viewer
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
        self.server.gui.configure_theme(control_width="large", dark_mode=True, show_share_button=False,
                                        brand_color=(230, 180, 40))
        self.scene = SceneView(self.server, max_vertices=max_vertices)
        self.panels = Panels(self.server)
        self.clients: dict[int, ClientControls] = {}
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
        """The operator URL (with the token when one is needed) and the visitors' URL."""
        host = self.host
        if host in ("0.0.0.0", "::", ""):
            local = "127.0.0.1"
            lan = _lan_address()
        else:
            local = lan = host
        out = {"visitor": f"http://{lan}:{self.port}/"}
        out["operator"] = operator_url(local, self.port, self.access.token) if self.access.required \
            else f"http://{local}:{self.port}/"
        if self.access.required and lan != local:
            out["operator_remote"] = operator_url(lan, self.port, self.access.token)
        return out

    # ------------------------------------------------------------------ clients
    def _on_connect(self, client) -> None:
        hs = self.adapter.handshake(client.client_id)
        op = self.access.admit(client.client_id, hs)
        why = "" if op else self.access.why_watching(client.client_id)
        log.info("browser %s connected (%s)", client.client_id, "operator" if op else f"watching: {why}")
        cam = self._chase_pose(self.session.frame.snap, None)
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
        self._zrange = (float(s.heightmap.heights.min()), float(s.heightmap.heights.max()))
        f = s.frame
        pos, look = self._chase_pose(f.snap, None, back=14.0, up=7.0)
        self.server.initial_camera.position = pos
        self.server.initial_camera.look_at = look
        self.server.initial_camera.up = (0.0, 0.0, 1.0)

    def _publish_scene(self, frame, trail: bool) -> None:
        with self.server.atomic():
            self.scene.update(frame.snap, d_goal=frame.reward["d_goal"], episode=frame.episode, trail=trail)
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
            except Exception:  # noqa: BLE001 - the publisher must outlive a bad frame
                log.exception("publishing failed")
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
        p.update_header(f, s.stage_label(), s.heightmap.provenance.describe(), self.scene.terrain_info(), status,
                        s.steps_per_s())
        p.update_terms(f, pending)
        p.update_depth(f)
        p.update_legend(f.snap["mode"], self.scene.colour, self._zrange)
        if self._changed("settings", s.versions.settings):
            p.update_slip_model(pending)
        if self._changed("episode", s.versions.episode):
            p.update_metrics(s.history)
        if s.trainer is not None and (self._changed("training", s.versions.training) or s.trainer.status.active):
            p.update_training(s.trainer.status)
        if self._changed("messages", s.versions.messages):
            p.update_log(s.messages)
        if self._changed("paths", s.versions.paths):
            self.scene.set_astar(s.astar_path)
        if self._changed("compare", s.versions.compare):
            p.update_compare(s.compare_result, s.compare_state)
            if s.compare_result is not None and s.compare_state == "idle":
                self.scene.set_compare(s.compare_result)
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
    @staticmethod
    def _chase_pose(snap, yaw: Optional[float], back: float = 6.0, up: float = 3.0):
        p = np.asarray(snap["position"], np.float64)
        y = snap["yaw"] if yaw is None else yaw
        fwd = np.array([math.cos(y), math.sin(y), 0.0])
        return p - back * fwd + np.array([0.0, 0.0, up]), p + 2.0 * fwd

    def _follow_cameras(self, snap) -> None:
        with self._clients_lock:
            clients = list(self.clients.values())
        for c in clients:
            if not c.follow.value:
                c.follow_yaw = None
                continue
            # Smooth the heading so the view does not swing with every wiggle of the rover.
            y = snap["yaw"]
            if c.follow_yaw is None:
                c.follow_yaw = y
            else:
                d = (y - c.follow_yaw + math.pi) % (2 * math.pi) - math.pi
                c.follow_yaw += 0.25 * d
            pos, look = self._chase_pose(snap, c.follow_yaw)
            try:
                with c.client.atomic():
                    c.client.camera.position = pos
                    c.client.camera.look_at = look
            except Exception:  # noqa: BLE001 - the browser left
                pass


class _Recorder:
    """A browser's ``client.gui`` that remembers every element it adds, so they can all be removed."""

    def __init__(self, gui) -> None:
        self._gui = gui
        self.handles: list[Any] = []

    def __getattr__(self, name: str):
        attr = getattr(self._gui, name)
        if not name.startswith("add_"):
            return attr

        def add(*args, **kwargs):
            h = attr(*args, **kwargs)
            self.handles.append(h)
            return h

        return add

    def remove_all(self) -> None:
        for h in reversed(self.handles):
            try:
                h.remove()
            except Exception:  # noqa: BLE001 - already gone with its browser
                pass
        self.handles.clear()


def _lan_address() -> str:
    """This machine's address on the local network (for the visitors' URL)."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("10.255.255.255", 1))  # no packet is sent: this only picks a route
            return s.getsockname()[0]
    except OSError:
        return socket.gethostname()


# =========================================================================== entry point
def serve(
    stage: Optional[str] = None,
    agent: str = "auto",
    dem: Optional[Path] = None,
    port: int = 8080,
    host: Optional[str] = None,
    runs_dir: Optional[Path] = None,
    mode: str = "physics",
    small: bool = False,
    seed: int = 0,
    token: Optional[str] = None,
    out=sys.stdout,
    ready: Optional[Callable[[LabViewer], None]] = None,
    stop: Optional[threading.Event] = None,
) -> None:
    """Run the browser lab until Ctrl-C (or ``stop`` is set): see the module docstring.

    Args:
        stage: starting stage (default scene2, or the loaded DEM when ``dem`` is given).
        agent: "auto", "astar", "random", "teleop", a shipped agent's name or an agent folder.
        dem: a real DEM file to offer as the "loaded DEM" stage.
        port: TCP port (the next free one if taken; 0 for any).
        host: bind address; None binds 127.0.0.1 with every local browser an operator,
            anything given requires the operator token for changes.
        runs_dir: where training runs and saved agents go (default ``runs/serve-<time>``).
        mode: dynamics of the playback ("physics" or "kinematic").
        small: use the stages' small variants.
        seed: first episode seed.
        token: the operator token (random when None).
        out: where the URLs are printed.
        ready: called with the viewer once it serves (tests).
        stop: an event that ends the server when set (tests).
    """
    t0 = time.perf_counter()
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C must stop the lab. Started in the background of a non-interactive shell
        # (`lunar-demo serve &` in a script) the process inherits SIGINT ignored, and
        # Python then keeps SIG_IGN instead of installing its handler (as train does).
        signal.signal(signal.SIGINT, signal.default_int_handler)
    runs_dir = Path(runs_dir) if runs_dir is not None else Path("runs") / f"serve-{time.strftime('%Y%m%d-%H%M%S')}"
    _setup_logging()
    dem_hm = None
    if dem is not None:
        from lunar_env.dem import read_dem

        dem_hm = read_dem(dem)
    if stage is None:
        stage = DEM_STAGE if dem_hm is not None else "scene2"
    if dem_hm is not None:
        dem_hm = _stage_dem(dem_hm, seed)
    session = LabSession(stage=stage, agent=agent, mode=mode, small=small, dem=dem_hm, runs_dir=runs_dir, seed=seed)
    if agent not in _BUILTIN_START_AGENTS:
        # An agent the user named must drive: a corrupt one refuses the start (as eval does),
        # rather than a lab in which nothing ever moves.
        try:
            session.preload_agent()
        except BaseException as exc:
            session.close()
            from agents.store import AgentError

            if isinstance(exc, AgentError):
                raise AgentError(f"--agent {agent}: {exc}. The lab did not start: pick another agent "
                                 "(auto, astar, a shipped name) or retrain or restore this one.") from None
            raise
    file_log = _log_to_file(runs_dir)  # only once the input proved good: a typo leaves no empty run folder behind
    try:
        viewer = LabViewer(session, host=host or "127.0.0.1", port=port, token_required=host is not None, token=token)
    except BaseException:
        session.close()
        logging.getLogger("lunar_demo").removeHandler(file_log)
        raise
    session.start()
    viewer.start()
    urls = viewer.urls()
    t_ready = time.perf_counter() - t0
    lines = [f"lunar-demo lab: {session.stage_label()}, {session.heightmap.provenance.describe()}",
             f"  ready in {t_ready:.1f} s; training runs and saved agents go to {runs_dir}"]
    if viewer.access.required:
        lines += [f"  operator (may change settings, train, save): {urls['operator']}"]
        if "operator_remote" in urls:
            lines += [f"  operator from another machine:               {urls['operator_remote']}"]
        lines += [f"  visitors (watch only):                       {urls['visitor']}",
                  f"  operator token: {viewer.access.token}  (or paste it into 'Operator token' in the page)"]
    else:
        lines += [f"  open {urls['operator']}  (local only: every browser on this machine is the operator; "
                  "use --host 0.0.0.0 for a classroom)"]
    lines += ["  Ctrl-C stops the server."]
    out.write("\n".join(lines) + "\n")
    out.flush()
    log.info("serving %s on %s:%s", session.stage_label(), viewer.host, viewer.port)
    if ready is not None:
        ready(viewer)
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        out.write("lunar-demo lab: stopping…\n")
        out.flush()
        session.close()
        viewer.close()
        logging.getLogger("lunar_demo").removeHandler(file_log)
        file_log.close()


_BUILTIN_START_AGENTS = ("auto", "astar", "random", "teleop", "keyboard")


def _stage_dem(dem, seed: int):
    """A read DEM made rover-scale as scene3 does: ≤ 1 km, 0.5 m cells, procedural detail on a coarse DEM."""
    import dataclasses

    from curricula import load_stage
    from lunar_env.procedural import add_detail
    from lunar_env.scene import dem_to_stage

    t = load_stage("scene3").terrain
    side = math.floor(min(dem.size_m))
    t = dataclasses.replace(t, size_m=float(min(t.size_m, side)), cell_m=max(min(t.cell_m, dem.cell), 0.25),
                            dem_add_detail=dem.cell > 1.0)
    return dem_to_stage(dem, t, seed, add_detail if t.dem_add_detail else None)


_LOG_FORMAT = logging.Formatter("%(asctime)s %(levelname)s %(message)s", "%H:%M:%S")


def _setup_logging() -> None:
    """Log to stderr (once per process)."""
    lg = logging.getLogger("lunar_demo")
    lg.setLevel(logging.INFO)
    if not any(getattr(h, "_lunar_demo", False) for h in lg.handlers):
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(_LOG_FORMAT)
        h._lunar_demo = True  # type: ignore[attr-defined]
        lg.addHandler(h)


def _log_to_file(runs_dir: Path) -> logging.Handler:
    """Also log to ``<runs_dir>/serve.log`` (training crashes keep their traceback there)."""
    runs_dir.mkdir(parents=True, exist_ok=True)
    fh = logging.FileHandler(runs_dir / "serve.log")
    fh.setFormatter(_LOG_FORMAT)
    logging.getLogger("lunar_demo").addHandler(fh)
    return fh
