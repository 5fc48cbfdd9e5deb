"""The Reward tab's what-if table and the candidate paths in the 3D view (:mod:`app.rescore`).

A shared, read-only display (``server.gui`` inside ``panels.tabs["Reward"]``, and
``server.scene`` lines), updated by the viewer's publisher through :meth:`RescoreView.update`
at its gui rate. Nothing here plans or scores: the session's :class:`app.rescore.Rescorer`
does that on its own thread; the view only hands it each frame and draws its latest result.
"""

from __future__ import annotations

import html
from typing import Any, Optional

import numpy as np

from .rescore import CANDIDATES, RescoreResult
from .scene import draw_path

LIFT_M = 0.18  # [m] candidate paths float this far above the terrain (over the rover's trail)
TABLE_CLASS = "lunar-rescore"  # the table's class (the browser tests find it by this)


def _f(v: float, fmt: str = ".2f") -> str:
    return format(v, fmt)


def constants_line(r) -> str:
    """The constants a ranking was scored under, as the table's caption says them."""
    return (f"α_s = {r.alpha_s:.2f}, A = {r.slip_a:g}, B = {r.slip_b:g}, C = {r.slip_c:g}, D = {r.slip_d:g}, "
            f"θ_max = {r.theta_max:g}°, φ_max = {r.phi_max:g}°")


def table_html(res: Optional[RescoreResult], state: str, pinned: bool) -> str:
    """The ranking as an HTML table (best return first), with the task and the constants."""
    if res is None:
        return (f"<div><b>What-if: re-scoring</b> — {html.escape(state)}. When an episode ends, its start, goal "
                "and map are re-scored here for the agent's path, A*, A*-safe and the straight line.</div>")
    t, r = res.task, res.reward
    swatch = "<span style='color:rgb({},{},{})'>■</span>"
    head = ("#", "path", "return", "r_dis", "α_s·r_safe", "mean slip", "mean β [°]", "max |pitch| / |roll| [°]",
            "steps", "end")
    rows = []
    for k, s in enumerate(res.scores, start=1):
        colour = CANDIDATES[s.key][1]
        label = s.label + (" (so far)" if s.key == "agent" and not t.finished else "")
        end = {"path end": "short of the goal", "attitude": "attitude limit (−10)", "goal": "goal (+10)"}.get(
            s.end, s.end)
        cells = (str(k), swatch.format(*colour) + " " + html.escape(label), f"<b>{_f(s.total)}</b>", _f(s.r_dis),
                 _f(r.alpha_s * s.r_safe + 0.0), _f(s.slip_mean, ".3f"), _f(s.beta_mean),
                 f"{s.max_pitch_deg:.1f} / {s.max_roll_deg:.1f}", str(s.steps), end)
        # Full-precision terms ride along as data attributes (the browser tests predict rankings from them).
        rows.append("<tr data-key='{}' data-rdis='{!r}' data-rsafe='{!r}'>{}</tr>".format(
            s.key, s.r_dis, s.r_safe, "".join(f"<td>{c}</td>" for c in cells)))
    for key, why in res.missing.items():
        rows.append(f"<tr data-key='{key}'><td>—</td><td>{html.escape(CANDIDATES[key][0])}</td>"
                    f"<td colspan='8'>{html.escape(why[:160])}</td></tr>")
    agent = f" by {html.escape(t.agent_label)}" if t.agent_label else ""
    pin = " · <b>pinned</b> (new episodes are not taken)" if pinned else ""
    caption = (f"<b>What-if: re-scoring</b> episode {t.episode} (seed {t.seed}{agent}) on {html.escape(t.stage)}, "
               f"{float(np.hypot(*(t.goal - t.start[:2]))):.1f} m start→goal{pin}<br>"
               f"<small>under the pending constants {constants_line(r)} · scored in {1e3 * res.score_s:.0f} ms · "
               "A*: the shortest path avoiding only slopes past θ_max/φ_max; A*-safe: 15° limit and a slope cost. "
               "Each path resampled at 0.2 m (v_max·dt), pitch/roll from the wheels on the height map, Eq. 6 "
               "slip, Eqs. 3–5 per step; collisions are not scored</small>")
    table = ("<table class='{}' style='font-size:0.8em;border-collapse:collapse'><thead><tr>{}</tr></thead>"
             "<tbody>{}</tbody></table>").format(TABLE_CLASS, "".join(f"<th>{h}</th>" for h in head), "".join(rows))
    return f"<div>{caption}{table}</div>"


class RescoreView:
    """The what-if table (Reward tab) and the candidates' lines in the 3D view.

    Args:
        server: the viser server (shared gui and scene).
        tab: the Reward tab's container.
        session: the lab session (its ``rescore`` and ``rescore_observe``).
    """

    def __init__(self, server, tab, session) -> None:
        self.server, self.session = server, session
        with tab:
            self.table = server.gui.add_html(table_html(None, session.rescore.state, False), order=50)
        self._lines: dict[str, Any] = {}
        self._shown: tuple = (None, None, None, None)

    def update(self, frame) -> None:
        """Hand the rescorer this frame (it takes an ended episode as the new task) and draw its result."""
        s = self.session
        s.rescore_observe(frame)
        rs = s.rescore
        res = rs.result
        key = (res, rs.state if res is None else "", rs.pinned, s.rescore_paths_shown)
        if key == self._shown:
            return
        self._shown = key
        self.table.content = table_html(res, rs.state, rs.pinned)
        self._draw(res if s.rescore_paths_shown else None)

    def _draw(self, res: Optional[RescoreResult]) -> None:
        scores = {sc.key: sc for sc in (res.scores if res is not None else ())}
        with self.server.atomic():
            for key, (_label, colour) in CANDIDATES.items():
                sc = scores.get(key)
                draw_path(self.server.scene, self._lines, key, f"/rescore/{key}", None if sc is None else sc.points,
                          colour, LIFT_M, 3.0)

