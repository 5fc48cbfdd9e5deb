"""The A/B view: B's rover and trail in the 3D scene, and the shared paired card.

B is drawn as a cyan copy of the rover with a cyan beacon and a "B" label; the lab's own
rover gets an "A" label (a child of its frame, so it follows it) while A/B runs. The
card (Compare tab) shows A's and B's figures over the paired episodes so far and, from
:data:`app.ab.MIN_PAIRS` pairs on, the verdict. Everything here reads plain values (an
:class:`app.ab.BFrame`, the card); nothing reads an env.
"""

from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np

from lunar_env.geometry import quat_wxyz

from .ab import FIGURES, MIN_PAIRS, ABRun, settings_text
from .scene import TRAIL_LIFT_M, polyline_segments, rover_mesh

B_RGB = (0, 230, 255)  # cyan: no terrain, ray, path or beacon colour is (the browser test looks for it)
B_TRAIL_RGB = (0, 200, 230)
B_TRAIL_CHUNK = 128
_IDLE = ("**A/B** runs a second rover, **B**, on the same map and the same tasks as the lab's rover "
         "(**A**): pick B's agent and α_s above, then **Start A/B**. The card below fills in as the pairs of "
         "episodes end; from {n} pairs on it gives a paired verdict (McNemar's exact test on success).")


def _md(text: str) -> str:
    return str(text).replace("*", "\\*").replace("_", "\\_")


def _f(v: float, fmt: str, signed: bool = False) -> str:
    return "—" if v is None or not math.isfinite(v) else format(v, ("+" if signed else "") + fmt)


def card_markdown(ab: Optional[ABRun], a_label: str, min_pairs: int = MIN_PAIRS) -> str:
    """The shared card: A's and B's figures over the paired episodes, and the verdict."""
    if ab is None:
        return _IDLE.format(n=min_pairs)
    c = ab.card.counts()
    n = c["episodes"]
    b_set = settings_text(ab.settings)
    head = (f"**A/B** on the same tasks — **A**: {_md(a_label)} (the lab's settings) · **B** (cyan): "
            f"{_md(ab.label)}" + (f" with {_md(b_set)}" if b_set else " (the same settings)") +
            f" · {n} paired episode{'s' if n != 1 else ''}" + ("" if ab.running else " · **stopped**"))
    if ab.error:
        head += f"  \n⚠ {_md(ab.error)}"
    if n == 0:
        return head + "  \nThe card fills in when both rovers have ended their first shared episode."
    m = ab.card.means()
    mode = ab.card.pairs[-1]["mode"]
    src = "measured" if mode == "physics" else "Eq. 6 model: kinematic mode measures none"
    rows = [f"| success | {c['success_a']}/{n} | {c['success_b']}/{n} | "
            f"{_f(100 * m['success']['diff'], '.0f', True)} points |"]
    for key, label, fmt in FIGURES:
        if key in ("slip", "slip_angle"):
            label = f"{label} ({src})"
        r = m[key]
        se = f" ± {_f(r['se'], fmt)}" if math.isfinite(r["se"]) else ""
        rows.append(f"| {label} | {_f(r['a'], fmt)} | {_f(r['b'], fmt)} | {_f(r['diff'], fmt, True)}{se} |")
    table = "| mean over the pairs | A | B | A − B (± s.e.) |\n|---|---|---|---|\n" + "\n".join(rows)
    return head + "  \n" + table + "\n\n" + verdict_text(ab, min_pairs)


def verdict_text(ab: ABRun, min_pairs: int = MIN_PAIRS) -> str:
    v = ab.card.verdict(min_pairs)
    if v is None:
        left = min_pairs - len(ab.card)
        return f"Verdict after {min_pairs} pairs: {left} more to go."
    p = v["p_value"]
    disc = f"A alone reached the goal on {v['only_a']} tasks, B alone on {v['only_b']}"
    if p < 0.05:
        better = "A" if v["only_a"] > v["only_b"] else "B"
        verdict = f"**{better} reaches the goal more often** (McNemar exact p = {p:.3g} < 0.05)"
    else:
        verdict = (f"**no significant difference in success** (McNemar exact p = {p:.3g}; more pairs may "
                   "tell them apart)")
    return f"Verdict on {v['tasks']} paired tasks: {verdict}. {disc}."


class ABView:
    """B's scene nodes (made on the first A/B run) and the card in the Compare tab.

    Args:
        server: the ``viser.ViserServer``.
        container: the Compare tab (the card goes in it).
    """

    def __init__(self, server, container) -> None:
        self.server = server
        with container:
            self.card = server.gui.add_markdown(_IDLE.format(n=MIN_PAIRS), order=80)
        self._nodes: dict[str, Any] = {}
        self._trail: list[Any] = []
        self._trail_drawn = 0
        self._trail_episode = -1
        self._seq = -1
        self._key: Optional[tuple] = None

    def _make_nodes(self) -> None:
        from lunar_env.rover import urdf_path

        sc = self.server.scene
        mesh = rover_mesh(urdf_path()).copy()
        mesh.visual.face_colors = np.tile(np.array([*B_RGB, 255], np.uint8), (len(mesh.faces), 1))
        self._nodes["frame"] = sc.add_frame("/ab_b", show_axes=False)
        self._nodes["body"] = sc.add_mesh_trimesh("/ab_b/body", mesh)
        self._nodes["beacon"] = sc.add_line_segments("/ab_b/beacon", np.array([[[0, 0, 0.2], [0, 0, 2.5]]], np.float32),
                                                     B_RGB, thickness=3.0, thickness_units="screen")
        self._nodes["label"] = sc.add_label("/ab_b/label", "B", position=(0.0, 0.0, 2.8))
        self._nodes["a_label"] = sc.add_label("/rover/ab_label", "A", position=(0.0, 0.0, 2.8))

    def _show(self, on: bool) -> None:
        for h in self._nodes.values():
            h.visible = on
        if not on:
            for h in self._trail:
                h.visible = False
            self._trail_drawn, self._trail_episode = 0, -1

    # ------------------------------------------------------------------ scene (publisher, in server.atomic())
    def update_scene(self, ab: Optional[ABRun]) -> None:
        """Pose B and extend its trail from its latest frame (hide B when A/B is off)."""
        f = ab.frame if ab is not None and ab.running else None
        if f is None:
            if self._nodes and self._nodes["frame"].visible:
                self._show(False)
            return
        if not self._nodes:
            self._make_nodes()
        elif not self._nodes["frame"].visible:
            self._show(True)
        if f.seq == self._seq:
            return
        self._seq = f.seq
        self._nodes["frame"].position = f.position
        self._nodes["frame"].wxyz = quat_wxyz(f.rotation)
        self._update_trail(f.path, f.episode)

    def _update_trail(self, path: np.ndarray, episode: int) -> None:
        n = len(path) - 1
        if episode != self._trail_episode or n < self._trail_drawn:
            for h in self._trail:
                h.visible = False
            self._trail_drawn, self._trail_episode = 0, episode
        if n <= self._trail_drawn or n < 1:
            return
        pts = np.asarray(path, np.float32).copy()
        pts[:, 2] += TRAIL_LIFT_M
        for k in range(self._trail_drawn // B_TRAIL_CHUNK, (n - 1) // B_TRAIL_CHUNK + 1):
            seg = polyline_segments(pts[k * B_TRAIL_CHUNK: min((k + 1) * B_TRAIL_CHUNK, n) + 1])
            if k < len(self._trail):
                self._trail[k].points = seg
                self._trail[k].visible = True
            else:
                self._trail.append(self.server.scene.add_line_segments(
                    f"/ab_trail/{k}", seg, B_TRAIL_RGB, thickness=3.0, thickness_units="screen"))
        self._trail_drawn = n

    # ------------------------------------------------------------------ card (publisher, at gui_hz)
    def update_card(self, ab: Optional[ABRun], a_label: str) -> None:
        key = None if ab is None else (id(ab), ab.version, ab.running, ab.error, a_label)
        if key != self._key:
            self._key = key
            self.card.content = card_markdown(ab, a_label)


# ---------------------------------------------------------------------- the viewer's hooks
class _Views:
    """The A/B card and B's nodes, the Sweeps card and plot, made on the publisher's first pass."""

    def __init__(self, viewer) -> None:
        from .sweeps_view import SweepsPanel

        tabs = viewer.panels.tabs
        self.ab = ABView(viewer.server, tabs["Compare"])
        self.sweeps = SweepsPanel(viewer.server, tabs["Sweeps"]) if "Sweeps" in tabs else None


def publish_scene(viewer) -> None:
    """Inside the scene's ``server.atomic()``: pose B beside the lab's rover."""
    views = viewer.__dict__.get("_ab_views")
    if views is not None:
        views.ab.update_scene(viewer.session.ab)


def publish(viewer, f) -> None:
    """At ``gui_hz``, under the viewer's tab lock: the A/B card, the Sweeps tab, the pickers."""
    from .catalog import TELEOP
    from .sweeps_view import sync_pickers

    s = viewer.session
    views = viewer.__dict__.get("_ab_views")
    if views is None:
        views = viewer.__dict__["_ab_views"] = _Views(viewer)
    views.ab.update_card(s.ab, s.agent_label)
    lab = s.sweeps
    if views.sweeps is not None:
        views.sweeps.update(lab)
    b_options = [o for o in s.agent_options() if o != TELEOP]
    with viewer._clients_lock:
        clients = list(viewer.clients.values())
    for c in clients:
        try:
            sync_pickers(c, lab, b_options)
        except Exception:  # noqa: BLE001 - a browser that just left
            pass


# ---------------------------------------------------------------------- the Compare tab's A/B controls (app/controls.py)
def b_options(session) -> tuple[str, ...]:
    from .catalog import TELEOP

    return tuple(o for o in session.agent_options() if o != TELEOP)


def b_initial(session) -> str:
    opts = b_options(session)
    return session.agent_label if session.agent_label in opts else opts[0]


def on_ab_buttons(c, value: str) -> str:
    if value == "stop A/B":
        return c.session.stop_ab()
    return c.session.start_ab(c.ab_agent.value, {"alpha_s": float(c.ab_alpha.value)})
