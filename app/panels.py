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

from .scene import SLIP_MAX, SLIP_STOPS, SLOPE_MAX_DEG, depth_image, legend_html, slope_stops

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


class Panels:
    """Shared displays; ``tabs`` holds the containers the per-client controls go into."""

    def __init__(self, server, title: str = "lunar-demo lab") -> None:
        gui = server.gui
        self.server = server
        self.header = gui.add_markdown(f"**{title}** — starting…", order=0)
        # Per-client access line and token field go at order 1 (made in app.viewer).
        with gui.add_folder("Live: reward terms and sensors", order=10):
            self.terms = gui.add_markdown("…", order=10)
            self.depth = gui.add_image(np.zeros((160, 160, 3), np.uint8), label="depth camera (80×80, 0.1–10 m: warm = near)",
                                       format="jpeg", jpeg_quality=80, order=11)
            self.legend = gui.add_html(self._legends("physics"), order=12)
        tabs = gui.add_tab_group(order=20)
        self.tabs = {name: tabs.add_tab(name) for name in ("Run", "Reward", "Metrics", "Train", "Compare")}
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
            self.metrics_note = gui.add_markdown("Plots fill in as episodes end (the rover's own episodes).", order=1)
        # Plots with data that comes later are made on their first data: viser's uPlot never
        # draws a chart that was created with empty arrays, whatever data it gets afterwards.
        self._plot_specs = {
            "return": ("Metrics", 2, "Return per episode", (_series("episode", "#aaa"), _series("return", "#6cf")), _X),
            "success": ("Metrics", 3, "Success rate (last 20 episodes)",
                        (_series("episode", "#aaa"), _series("success rate", "#3c9")), {**_X, "y": {"range": (0, 1)}}),
            "path": ("Metrics", 4, "Path length [m]", (_series("episode", "#aaa"), _series("path length [m]", "#ddd")),
                     _X),
            "slip": ("Metrics", 5, "Mean slip rate", (_series("episode", "#aaa"), _series("measured", "#ffb000"),
                                                      _series("model (Eq. 6)", "#a67", dash=(4, 4))), _X),
            "angle": ("Metrics", 6, "Mean slip angle [deg]", (_series("episode", "#aaa"),
                                                              _series("measured", "#ff5a5a"),
                                                              _series("model (Eq. 6)", "#a67", dash=(4, 4))), _X),
            "attitude": ("Metrics", 7, "Max pitch and roll [deg]", (_series("episode", "#aaa"),
                                                                    _series("max |pitch|", "#c8f"),
                                                                    _series("max |roll|", "#8cf")), _X),
            "train": ("Train", 62, "Training progress", (_series("seconds", "#aaa"), _series("timesteps / budget", "#6cf"),
                                                         _series("success rate (window)", "#3c9")),
                      {**_X, "y": {"range": (0, 1)}}),
        }
        self.plots: dict[str, Any] = {}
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
                   legend_html("terrain elevation", slope_stops(name="elevation"), round(zrange[0], 1),
                               round(zrange[1], 1), " m"))
        return (terrain
                + legend_html("trail: measured slip ratio", SLIP_STOPS, 0.0, SLIP_MAX, "", note=note)
                + "<div style='font-size:0.8em'>lidar: <span style='color:rgb(255,70,40)'>■ hit</span> "
                  "<span style='color:rgb(70,120,230)'>■ no return (20 m)</span> · "
                  "<span style='color:rgb(40,220,90)'>● goal (radius d_goal)</span> · "
                  "<span style='color:#fff'>— A* path</span> · "
                  "<span style='color:rgb(255,0,255)'>| rover beacon</span></div>")

    def update_header(self, frame, stage_label: str, provenance: str, terrain: dict[str, Any], status: str,
                      steps_per_s: float = 0.0) -> None:
        s = frame.snap
        state = "paused" if frame.paused else f"playing at {steps_per_s:.0f} steps/s" if steps_per_s else "playing"
        self.header.content = (
            f"**lunar-demo lab** · {stage_label} · **{_md(frame.agent)}** · episode {frame.episode} (seed {frame.seed}) · "
            f"step {s['step']}/{frame.max_steps} · {s['mode']} · {state}  \n"
            f"<small>{provenance}; drawn from every {terrain['step']}. cell ({terrain['vertices']:,} of "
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
    def update_metrics(self, history: list[dict[str, Any]], last: int = 200) -> None:
        h = history[-last:]
        if not h:
            return
        ep = np.array([r["episode"] for r in h], np.float64)

        def col(k: str) -> np.ndarray:
            return np.array([float(r[k]) for r in h], np.float64)

        succ = col("success")
        roll = np.array([succ[max(0, i - 19): i + 1].mean() for i in range(len(succ))])
        self.plot("return", (ep, col("return")))
        self.plot("success", (ep, roll))
        self.plot("path", (ep, col("path_length_m")))
        self.plot("slip", (ep, col("slip_rate_measured"), col("slip_rate_model")))
        self.plot("angle", (ep, col("slip_angle_measured_deg"), col("slip_angle_model_deg")))
        self.plot("attitude", (ep, col("max_pitch_deg"), col("max_roll_deg")))
        ok = int(succ[-20:].sum())
        self.metrics_note.content = (f"{len(history)} episodes so far; last 20: {ok} reached the goal. "
                                     f"Latest: {h[-1]['agent']} on {h[-1]['stage']}, {h[-1]['termination']}.")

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
    def update_compare(self, result: Optional[dict[str, Any]], state: str) -> None:
        if state == "running":
            self.compare_md.content = "**Compare:** running PPO, DQN and A* from this episode's start and goal…"
            return
        if not result:
            return
        names = [("ppo", "PPO"), ("dqn", "DQN"), ("astar", "A*")]
        rows = [
            ("result", None, lambda r: r.get("termination", "—")),
            ("path length [m]", "path_length_m", lambda r: _fmt(r.get("path_length_all_m"), ".1f")),
            ("slip rate (measured)", "slip_rate", lambda r: _fmt(r.get("slip_rate_measured"), ".4f")),
            ("slip angle [deg] (measured)", "slip_angle_deg", lambda r: _fmt(r.get("slip_angle_measured_deg"), ".3f")),
            ("slip rate (model)", None, lambda r: _fmt(r.get("slip_rate_model"), ".4f")),
            ("max pitch [deg]", "max_pitch_deg", lambda r: _fmt(r.get("max_pitch_deg"), ".2f")),
            ("max roll [deg]", "max_roll_deg", lambda r: _fmt(r.get("max_roll_deg"), ".2f")),
        ]
        paper = result.get("paper", {})
        head = "| Table 5 | " + " | ".join(n for _, n in names) + " |\n|---|" + "---|" * len(names)
        body = []
        for label, pkey, get in rows:
            cells = []
            for key, _ in names:
                r = result["agents"].get(key)
                v = get(r) if r is not None else "—"
                if pkey and pkey in paper.get(key, {}):
                    v += f" [{paper[key][pkey]:g}]"
                cells.append(v)
            body.append(f"| {label} | " + " | ".join(cells) + " |")
        agents = "; ".join(f"{n}: {result['agents'][k]['label']}" for k, n in names if k in result["agents"])
        missing = "  \n".join(f"{k.upper()}: {m}" for k, m in result.get("missing", {}).items())
        self.compare_md.content = (
            f"**Compare** on {result['stage']} ({result['mode']} mode), one episode from the same start and goal. "
            f"Paths: PPO blue, DQN violet, A* white.  \n" + head + "\n" + "\n".join(body) +
            "\n\n[paper's Table 5 in brackets: means over 10 start/goal pairs > 500 m apart on its test scenes, "
            "so expect other numbers on this map]  \n" + agents + ("  \n" + missing if missing else ""))

    # ------------------------------------------------------------------ log
    def update_log(self, messages) -> None:
        lines = []
        for t, text, level in list(messages)[-6:][::-1]:
            mark = {"error": "⚠ ", "warn": "! "}.get(level, "")
            lines.append(f"`{time.strftime('%H:%M:%S', time.localtime(t))}` {mark}{_md(text)}")
        self.log_md.content = "  \n".join(lines)
