"""The lab's read-only GUI panels, shared by every browser (``server.gui``).

Header and status, per-step reward terms, the live depth image, colour legends, the
per-episode safety plots, the slip-model plot, training progress, the comparison card
and the message log. Each ``update_*`` method takes plain values (a
:class:`app.session.Frame`, episode records, a training status) and is called by the
viewer's publisher at a bounded rate; none of them reads the env.

The controls (which differ per browser: an operator may change things, a visitor only
watches) are made per client by :mod:`app.viewer`, inside the containers made here.
"""

from __future__ import annotations

import math
import time
from typing import Any, Optional

import numpy as np

from . import series as ser
from .lesson_view import LessonPanel
from .scene import (DEPTH_MAX_M, DEPTH_STOPS, DEPTH_TICKS, SLIP_MAX, SLIP_STOPS, SLOPE_MAX_DEG, depth_image, legend_html,
                    slope_stops)

_PLOT_HEIGHT = 170
_X = {"x": {"time": False}}


def _series(label: str, colour: str, **kw: Any) -> dict[str, Any]:
    return {"label": label, "stroke": colour, "width": 2, **kw}


def _md(text: str) -> str:
    """Escape markdown emphasis (agent labels such as "A* (planner)")."""
    return str(text).replace("*", "\\*").replace("_", "\\_")


def _fmt(v: Optional[float], fmt: str = ".3f", signed: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "—"
    return format(v, ("+" if signed else "") + fmt)


def every_nth(n: int) -> str:
    """"every cell", "every 2nd cell", "every 3rd", "every 11th", "every 22nd"."""
    if n <= 1:
        return "every"
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"every {n}{suffix}"


def elevation_legend(lo: float, hi: float, ticks: int = 4) -> str:
    """The elevation colour bar with labels that differ: centimetres on a gentle map, and
    "flat (±x cm)" where the whole map is within a few centimetres."""
    span = float(hi) - float(lo)
    stops = slope_stops(name="elevation")
    if span < 0.05:
        return legend_html(f"terrain elevation: flat (±{50 * span:.1f} cm)", stops, 0, 0, "",
                           ticks=(f"{100 * lo:.1f} cm", f"{100 * hi:.1f} cm"))
    scale, unit = (100.0, " cm") if span < 2.0 else (1.0, " m")
    step = scale * span / ticks
    digits = max(0, -int(math.floor(math.log10(step)))) if step < 1 else 0
    labels = tuple(f"{scale * (lo + span * k / ticks):.{digits}f}" for k in range(ticks + 1))
    return legend_html("terrain elevation", stops, 0, 0, "", ticks=(labels[0] + unit, *labels[1:-1], labels[-1] + unit))


#: The Metrics tab's per-episode charts: key → (order, title, measures, scales); a measure is
#: (name, episode-record column); the second measure of a chart is dashed. Column None:
#: the success rate over the last 20 episodes of the series.
METRIC_PLOTS: dict[str, tuple[float, str, tuple[tuple[str, Optional[str]], ...], dict[str, Any]]] = {
    "return": (2, "Return per episode", (("return", "return"),), _X),
    "success": (3, "Success rate (last 20 episodes of each series)", (("success rate", None),),
                {**_X, "y": {"range": (0, 1)}}),
    "path": (4, "Path length [m]", (("path length", "path_length_m"),), _X),
    "slip": (5, "Mean slip rate (solid: measured, dashed: model, Eq. 6)",
             (("measured", "slip_rate_measured"), ("model", "slip_rate_model")), _X),
    "angle": (6, "Mean slip angle [deg] (solid: measured, dashed: model, Eq. 6)",
              (("measured", "slip_angle_measured_deg"), ("model", "slip_angle_model_deg")), _X),
    "attitude": (7, "Max |pitch| (solid) and |roll| (dashed) [deg]",
                 (("pitch", "max_pitch_deg"), ("roll", "max_roll_deg")), _X),
}


class Panels:
    """Shared displays; ``tabs`` holds the containers the per-client controls go into."""

    def __init__(self, server, title: str = "lunar-demo lab") -> None:
        gui = server.gui
        self.server = server
        self.header = gui.add_markdown(f"**{title}** — starting…", order=0)
        # Per-client access line and token field go at order 1 (made in app.viewer). The
        # tabs come next, so a click on one changes what is in view; the live terms and
        # sensors follow them, in a folder a lecturer may fold away.
        tabs = gui.add_tab_group(order=5)
        self.tabs = {name: tabs.add_tab(name) for name in ("Lessons", "Run", "Reward", "Metrics", "Train", "Compare",
                                                                 "Sweeps")}
        with gui.add_folder("Live: reward terms and sensors", order=30):
            self.terms = gui.add_markdown("…", order=10)
            self.depth = gui.add_image(np.zeros((160, 160, 3), np.uint8), label="depth camera (80×80, warm = near)",
                                       format="jpeg", jpeg_quality=80, order=11)
            self.depth_scale = gui.add_html(legend_html("depth [m]", DEPTH_STOPS, 0.1, DEPTH_MAX_M, " m",
                                                        ticks=DEPTH_TICKS), order=12)
            self.legend = gui.add_html(self._legends("physics"), order=13)
        self.lesson = LessonPanel(server, self.tabs["Lessons"])
        with self.tabs["Reward"]:
            # Controls come first (order < 50), the slip model below them.
            self.slip_plot = gui.add_uplot(
                (np.zeros(2), np.zeros(2), np.zeros(2)),
                (_series("θ [deg]", "#aaa"), _series("slip(θ) = A·e^{Bθ}", "#ffb000"),
                 _series("|θ| ≤ θ_max", "#3c9", scale="lim", dash=(4, 4))),
                title="Eq. 6 slip ratio vs pitch θ", scales={**_X, "lim": {"range": (0, 1.05)}}, height=_PLOT_HEIGHT,
                order=60)
            self.beta_plot = gui.add_uplot(
                (np.zeros(2), np.zeros(2), np.zeros(2)),
                (_series("φ [deg]", "#aaa"), _series("β(φ) = C·e^{D|φ|} [deg]", "#ff5a5a"),
                 _series("|φ| ≤ φ_max", "#3c9", scale="lim", dash=(4, 4))),
                title="Eq. 6 slip angle β vs roll φ", scales={**_X, "lim": {"range": (0, 1.05)}}, height=_PLOT_HEIGHT,
                order=61)
            self.slip_note = gui.add_markdown("", order=62)
        with self.tabs["Metrics"]:
            self.metrics_note = gui.add_markdown("Plots fill in as episodes end (the rover's own episodes).",
                                                 order=1.5)
        # Plots with data that comes later are made on their first data: viser's uPlot never
        # draws a chart that was created with empty arrays, whatever data it gets afterwards.
        self._plot_specs = {
            "train": ("Train", 62, "Training progress", (_series("seconds", "#aaa"), _series("timesteps / budget", "#6cf"),
                                                         _series("success rate (window)", "#3c9")),
                      {**_X, "y": {"range": (0, 1)}}),
        }
        self.plots: dict[str, Any] = {}
        self._plot_labels: dict[str, tuple[str, ...]] = {}
        with self.tabs["Train"]:
            self.train_bar = gui.add_progress_bar(0.0, order=60)
            self.train_md = gui.add_markdown("No training yet. Pick an algorithm, preset and budget, then **Train**.",
                                             order=61)
        with self.tabs["Compare"]:
            self.compare_md = gui.add_markdown(
                "**Compare** runs PPO, DQN and A* from this episode's start and goal (one episode each, "
                "in the background) and draws their paths: PPO blue, DQN violet, A* white.", order=60)
        with gui.add_folder("Messages", order=90, expand_by_default=True):
            self.log_md = gui.add_markdown("", order=1)
        self._slip_key: Optional[tuple] = None
        self._legend_mode: tuple = ("physics", "slope", (0.0, 1.0))

    # ------------------------------------------------------------------ live
    @staticmethod
    def _legends(mode: str, colour: str = "slope", zrange: tuple[float, float] = (0.0, 1.0)) -> str:
        note = "" if mode == "physics" else " — kinematic mode measures no slip (switch to physics)"
        terrain = (legend_html("terrain slope", slope_stops(), 0.0, SLOPE_MAX_DEG, "°") if colour == "slope" else
                   elevation_legend(*zrange))
        return (terrain
                + legend_html("trail: measured slip ratio", SLIP_STOPS, 0.0, SLIP_MAX, "", note=note)
                + "<div style='font-size:0.8em'>lidar: <span style='color:rgb(255,70,40)'>■ hit</span> "
                  "<span style='color:rgb(70,120,230)'>■ no return (20 m)</span> · "
                  "<span style='color:rgb(40,220,90)'>● goal (radius d_goal)</span> · "
                  "<span style='color:#fff'>○ start</span> · "
                  "<span style='color:#fff'>— A* path</span> · "
                  "<span style='color:rgb(255,0,255)'>| rover beacon</span></div>")

    def update_header(self, frame, stage_label: str, provenance: str, terrain: dict[str, Any], status: str,
                      steps_per_s: float = 0.0, building: str = "") -> None:
        """``stage_label`` names the map in view; ``building`` the stage whose map is being
        built (a stage switch), shown until that map is drawn."""
        s = frame.snap
        state = "paused" if frame.paused else f"playing at {steps_per_s:.0f} steps/s" if steps_per_s else "playing"
        if building:
            stage_label += f" · ⏳ **{building}**"
        self.header.content = (
            f"**lunar-demo lab** · {stage_label} · **{_md(frame.agent)}** · episode {frame.episode} (seed {frame.seed}) · "
            f"step {s['step']}/{frame.max_steps} · {s['mode']} · {state}  \n"
            f"<small>{provenance}; drawn from {every_nth(terrain['step'])} cell ({terrain['vertices']:,} of "
            f"{terrain['cells']:,} points; the rover feels them all)</small>  \n{status}"
        )

    def update_terms(self, frame, pending: dict[str, Any]) -> None:
        """Per-step reward terms (Eqs. 3-6) and the quantities behind them."""
        s = frame.snap
        t = s["reward_terms"]
        info = s["info"]
        r = frame.reward
        a = r["alpha_s"]
        pa = pending.get("alpha_s", a)
        alpha = f"{a:.2f}" + (f" → {pa:.2f} at the next reset" if abs(pa - a) > 1e-12 else "")
        act = frame.action
        from lunar_env.env import ACTIONS

        act_s = f"{act}: v {ACTIONS[act][0]:g} m/s, ω {ACTIONS[act][1]:+g} rad/s" if act is not None else "—"
        src = r["slip_source"]
        rows = [
            ("r_dis (Eq. 4: progress, ±10 goal/collision)", _fmt(t.get("r_dis"), ".3f", True)),
            ("r_safe (Eq. 5: −slip·β, −10 past limits)", _fmt(t.get("r_safe"), ".3f", True)),
            ("α_s (Eq. 3)", alpha),
            ("**r = r_dis + α_s·r_safe**", "**" + _fmt(t.get("total"), ".3f", True) + "**"),
            (f"slip, model / measured{' (reward uses measured)' if src == 'measured' else ''}",
             f"{_fmt(info.get('slip_model'))} / {_fmt(info.get('slip_measured'))}"),
            ("β [deg], model / measured", f"{_fmt(info.get('slip_angle_model_deg'), '.2f')} / "
                                          f"{_fmt(info.get('slip_angle_measured_deg'), '.2f')}"),
            (f"pitch θ / roll φ [deg] (limits {r['theta_max']:g} / {r['phi_max']:g})",
             f"{_fmt(info.get('pitch_deg'), '.2f', True)} / {_fmt(info.get('roll_deg'), '.2f', True)}"),
            (f"nearest obstacle [m] (d_min {r['d_min']:g})", _fmt(info.get("nearest_obstacle"), ".2f")),
            (f"distance to goal [m] (d_goal {r['d_goal']:g})", _fmt(info.get("distance_to_goal"), ".2f")),
            ("action (Table 1)", act_s),
        ]
        if info.get("termination"):
            rows.append(("episode end", f"**{info['termination']}**"))
        self.terms.content = "| term | value |\n|---|---|\n" + "\n".join(f"| {k} | {v} |" for k, v in rows)

    def update_depth(self, frame) -> None:
        self.depth.image = depth_image(frame.snap["depth_m"])

    def update_legend(self, mode: str, colour: str = "slope", zrange: tuple[float, float] = (0.0, 1.0)) -> None:
        key = (mode, colour, zrange)
        if key != self._legend_mode:
            self._legend_mode = key
            self.legend.content = self._legends(mode, colour, zrange)

    # ------------------------------------------------------------------ reward
    def update_slip_model(self, settings: dict[str, Any]) -> None:
        """slip(θ) and β(φ) for the constants that apply at the next reset, limits marked."""
        key = tuple(settings[k] for k in ("slip_a", "slip_b", "slip_c", "slip_d", "theta_max", "phi_max"))
        if key == self._slip_key:
            return
        self._slip_key = key
        a, b, c, d, tmax, pmax = key
        th = np.linspace(-30.0, 30.0, 121)
        slip = np.clip(a * np.exp(b * th), 0.0, 1.0)
        self.slip_plot.data = (th, slip, (np.abs(th) <= tmax).astype(np.float64))
        ph = np.linspace(0.0, 30.0, 61)
        beta = c * np.exp(d * ph)
        self.beta_plot.data = (ph, beta, (ph <= pmax).astype(np.float64))
        self.slip_note.content = (
            f"A = {a:g}, B = {b:g}/°, C = {c:g}°, D = {d:g}/° (paper ref. [7]: 0.07, 0.10, 1.32, 0.16). "
            f"r_safe = −slip·β inside θ_max = {tmax:g}°, φ_max = {pmax:g}° (dashed box), −10 outside.")

    def plot(self, key: str, data: tuple[np.ndarray, ...]) -> None:
        """Set a chart's data, making the chart the first time it has any."""
        if len(data[0]) == 0:
            return
        h = self.plots.get(key)
        if h is not None:
            h.data = data
            return
        tab, order, title, series, scales = self._plot_specs[key]
        with self.tabs[tab]:
            self.plots[key] = self.server.gui.add_uplot(data, series, title=title, scales=scales,
                                                        height=_PLOT_HEIGHT, order=order)

    # ------------------------------------------------------------------ metrics
    def _metric_plot(self, key: str, data: tuple[np.ndarray, ...], series: tuple[dict[str, Any], ...]) -> None:
        """Set a metrics chart; a chart whose series changed (a new what-if) is made anew,
        as viser's uPlot keeps the series it was made with."""
        labels = tuple(sp["label"] for sp in series)
        h = self.plots.get(key)
        if h is not None and self._plot_labels.get(key) == labels:
            h.data = data
            return
        if h is not None:
            h.remove()
        order, title, _measures, scales = METRIC_PLOTS[key]
        with self.tabs["Metrics"]:
            self.plots[key] = self.server.gui.add_uplot(data, series, title=title, scales=scales,
                                                        height=_PLOT_HEIGHT + 40, order=order)
        self._plot_labels[key] = labels

    def clear_metrics(self) -> None:
        """Take the per-episode charts off the page (Metrics → Clear plots)."""
        for key in METRIC_PLOTS:
            h = self.plots.pop(key, None)
            if h is not None:
                h.remove()
            self._plot_labels.pop(key, None)

    def update_metrics(self, history: list[dict[str, Any]], last: int = 200, since: Optional[int] = None) -> None:
        """The per-episode charts: one series per run of agent, stage, mode and reward settings
        (:mod:`app.series`), from the episodes after ``since`` (the last Clear plots)."""
        h = ser.since(history, since, last)
        if not h:
            self.clear_metrics()
            if since is not None:
                self.metrics_note.content = (f"Plots cleared after episode {since}; they fill in again as "
                                             "episodes end.")
            return
        h = h[ser.segments(h)[0].first:]  # drop the episodes of series too old to draw
        segs = ser.segments(h)
        ep = np.array([r["episode"] for r in h], np.float64)
        for key, (_order, _title, measures, _scales) in METRIC_PLOTS.items():
            data, series = [ep], [_series("episode", "#aaa")]
            for i, seg in enumerate(segs):
                for j, (name, column) in enumerate(measures):
                    if column is None:  # the success rate, restarted with each series
                        y = ser.rolling_success(np.array([float(r["success"]) for r in h]), [seg])
                    else:
                        y = ser.split(np.array([ser.finite_or_nan(r.get(column)) for r in h]), [seg])[0]
                    data.append(y)
                    label = seg.label if j == 0 else f"{seg.label} ({name})"
                    series.append(_series(label, ser.PALETTE[i % len(ser.PALETTE)], **({"dash": (4, 4)} if j else {})))
            self._metric_plot(key, tuple(data), tuple(series))
        ok = int(sum(bool(r["success"]) for r in h[-20:]))
        self.metrics_note.content = (
            f"{len(history)} episodes so far; last 20: {ok} reached the goal. Latest: {_md(h[-1]['agent'])} on "
            f"{h[-1]['stage']}, {h[-1]['termination']}.  \n<small>A new series (colour, legend entry) starts "
            "whenever the agent, the stage or a reward setting changes.</small>")

    # ------------------------------------------------------------------ training
    def update_training(self, st) -> None:
        if st.state == "idle":
            return
        pct = 100.0 * min(1.0, st.timesteps / max(st.total, 1))
        self.train_bar.value = pct
        self.train_bar.animated = st.active
        self.train_bar.color = "red" if st.state == "error" else None
        loss = _fmt(st.loss, ".4g")
        elapsed = time.time() - st.started_at if st.started_at else 0.0
        lines = [
            f"**{st.run}** — {st.algo.upper()} ({st.preset}) on {', '.join(st.stages)}: **{st.state}**",
            f"timesteps **{st.timesteps:,}** / {st.total:,} · episodes {st.episodes} · {st.fps:.0f} steps/s · "
            f"loss {loss} · success {100 * st.success_rate:.0f} % (window) · stage {st.stage or '—'} · "
            f"{elapsed:.0f} s",
        ]
        if st.error:
            lines.append(f"**⚠ training crashed:** `{st.error}` — the lab keeps running; the traceback is in the "
                         "server log. Start a new run when ready.")
        elif st.message:
            lines.append(st.message)
        self.train_md.content = "  \n".join(lines)
        if st.history:
            h = np.array([(t, min(n / max(st.total, 1), 1.0), sr) for t, n, sr, _loss in st.history[-400:]], np.float64)
            self.plot("train", (h[:, 0], h[:, 1], h[:, 2]))

    # ------------------------------------------------------------------ compare
    def update_compare(self, result: Optional[dict[str, Any]], state: str, episode: Optional[int] = None) -> None:
        from .compare_card import compare_markdown  # the paper's figures only beside what they measure

        text = compare_markdown(result, state, episode)
        if text is not None:
            self.compare_md.content = text

    # ------------------------------------------------------------------ log
    def update_log(self, messages) -> None:
        lines = []
        for t, text, level in list(messages)[-6:][::-1]:
            mark = {"error": "⚠ ", "warn": "! "}.get(level, "")
            lines.append(f"`{time.strftime('%H:%M:%S', time.localtime(t))}` {mark}{_md(text)}")
        self.log_md.content = "  \n".join(lines)
