"""``lunar-demo serve-bench``: the lab's targets measured the way a lecturer meets them.

It starts ``lunar-demo serve`` as a separate process, opens its URL in headless
Chromium and reports:

* ``first_view_s``: from starting ``serve`` to a canvas that shows the terrain and the
  rover (non-background pixels over most of the canvas and the rover's magenta beacon
  on screen) — targets ≤ 10 s for scene2, ≤ 20 s for a 1 km map — and
  ``scene_delivered_s``, when the terrain mesh and the first rover pose had arrived;
* ``idle`` and ``training``: rover-pose updates per second that reach the page and
  websocket bytes per second to it (Chromium's own record of received frames), without
  and then with a PPO run started from the page's Train button — targets ≥ 15
  updates/s and ≤ 1 MB/s while training;
* ``rss_mb``: memory of the ``serve`` process (and with its training children) —
  target ≤ 2 GiB on scene3;
* ``ab``: rover-pose updates per second while an A/B pair drives (Compare tab, Start A/B:
  a second rover on the same tasks, stepped in its own env, ``app/ab.py``) — target ≥ 15;
* ``lessons``: from picking a lesson (the Lessons tab) to its text in the page, and to its
  scene ready (stage, agent, settings): one on the stage in view, one on another stage
  (a new map) — target ≤ 2 s to visible;
* ``rescore``: from setting α_s (the Reward tab's number box) to the what-if table showing
  the paths re-scored under it (``app/rescore.py``) — target ≤ 1 s.

Chromium renders through SwiftShader on a machine without a GPU, which costs most of a
core of its own, so its numbers are a pessimistic bound for a laptop whose browser draws
on a GPU. ``--client websocket`` watches with a client that speaks viser's protocol and
draws nothing: the server's side alone (no first-view time, only scene delivery).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Optional


def _rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return 0.0


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for c in children.get(p, []):
            out.append(c)
            todo.append(c)
    return out


def memory(pid: int) -> dict[str, float]:
    """RSS [MB] of a process, and of it with all its descendants (Linux /proc)."""
    own = _rss_mb(pid)
    return {"serve_mb": own, "with_children_mb": own + sum(_rss_mb(c) for c in _descendants(pid))}


def run(stage: str = "scene2", dem: Optional[Path] = None, train: bool = True, seconds: float = 20.0,
        port: int = 8093, agent: str = "auto", client: str = "chromium", log: Callable[[str], None] = print,
        shots: Optional[Path] = None) -> dict[str, Any]:
    """Start ``serve``, watch it with a client, return the measurements (see the module docstring).

    Args:
        client: "chromium" (headless Chromium drawing the page) or "websocket" (a client
            speaking viser's protocol without drawing: the server's side alone).
    """
    from .browser import unavailable

    if client not in ("chromium", "websocket"):
        raise ValueError(f"unknown client {client!r}; use chromium or websocket")
    if client == "chromium" and unavailable():
        raise RuntimeError(f"serve-bench --client chromium needs a browser: {unavailable()}; "
                           "or use --client websocket")
    shots = Path(shots or tempfile.mkdtemp(prefix="serve-bench-"))
    shots.mkdir(parents=True, exist_ok=True)
    runs = Path(tempfile.mkdtemp(prefix="serve-bench-runs-"))
    cmd = [sys.executable, "-m", "lunar_demo.app.cli", "serve", "--port", str(port), "--runs-dir", str(runs), "--agent", agent]
    cmd += ["--dem", str(dem)] if dem is not None else ["--stage", stage]
    res: dict[str, Any] = {
        "stage": stage if dem is None else f"dem:{Path(dem).name}", "agent": agent,
        "command": "lunar-demo " + " ".join(cmd[3:]), "cores": os.cpu_count(),
        "client": "headless Chromium (SwiftShader WebGL)" if client == "chromium" else "websocket (no drawing)",
        "load_average_at_start": os.getloadavg()[0], "screenshots": [],
        "targets": {"first_view_s_max": 20.0 if stage == "scene3" or dem is not None or stage.startswith("test")
                    else 10.0, "scene_updates_per_s_min": 15.0, "bytes_per_s_max": 1e6, "rss_mb_max_scene3": 2048.0,
                    "rescore_s_max": 1.0, "lesson_visible_s_max": 2.0, "ab_updates_per_s_min": 15.0},
    }
    pw = browser = None
    if client == "chromium":
        from playwright.sync_api import sync_playwright

        from .browser import launch

        pw = sync_playwright().start()
        browser = launch(pw)  # started first: its own start-up is not the lab's
    log("serve-bench: starting lunar-demo serve…")
    t0 = time.monotonic()
    err = open(shots / "serve.stderr.log", "w")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, bufsize=1,
                            cwd=str(Path(__file__).resolve().parents[1]))
    try:
        url = None
        for line in proc.stdout:  # the printed URL is the "ready" signal
            m = re.search(r"(http://\S+)", line)
            if m and ("open " in line or "operator" in line):
                url = m.group(1)
                break
        if url is None:
            raise RuntimeError(f"serve exited ({proc.poll()}) without printing a URL; see {err.name}")
        res["url_printed_s"] = time.monotonic() - t0
        if client == "chromium":
            _measure_chromium(res, browser, url, t0, proc.pid, train, seconds, shots, log)
        else:
            _measure_websocket(res, url, t0, proc.pid, train, seconds, log)
        res["rss_mb_end"] = memory(proc.pid)
        res["load_average_at_end"] = os.getloadavg()[0]
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
        err.close()
        if browser is not None:
            browser.close()
            pw.stop()
    res["runs_dir"] = str(runs)
    return res


def _sample_memory(pid: int, seconds: float, pause: Callable[[float], None]) -> dict[str, float]:
    peak = memory(pid)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        pause(1.0)
        m = memory(pid)
        peak = {k: max(peak[k], m[k]) for k in peak}
    return peak


def _measure_idle(res, pid, seconds, wait, traffic, panel_text, log) -> None:
    """Memory, then scene updates and bytes per second over up to 10 s with nobody clicking."""
    res["rss_mb_idle"] = memory(pid)
    wait(2.0)
    t = time.monotonic()
    wait(min(10.0, seconds))
    res["idle"] = traffic.rates(t)
    res["idle"]["playback_steps_per_s"] = _playback_rate(panel_text())
    log(f"serve-bench: idle {res['idle']['scene_updates_per_s']:.1f} updates/s, "
        f"{res['idle']['bytes_per_s'] / 1e3:.0f} kB/s")


ALPHA_LABEL = "α_s (Eq. 3 safety weight)"
RESCORE_VALUES = (0.35, 0.65, 0.95, 0.45, 0.75)  # α_s values set in turn (none a stage's own)


def _measure_rescore(res, set_alpha: Callable[[float], None], shows: Callable[[str], bool],
                     pause: Callable[[float], None], log) -> None:
    """Seconds from setting α_s to the what-if table re-scored under it (a few moves; median and max)."""
    t_end = time.monotonic() + 120
    while not shows("What-if: re-scoring</b> episode"):  # the first ended episode's table
        if time.monotonic() > t_end:
            res["rescore"] = {"error": "no re-scoring table within 120 s"}
            return
        pause(0.2)
    lat = []
    for v in RESCORE_VALUES:
        t = time.monotonic()
        set_alpha(v)
        while not shows(f"constants α_s = {v:.2f}"):
            if time.monotonic() - t > 10.0:
                break
            pause(0.02)
        lat.append(time.monotonic() - t)
    lat.sort()
    res["rescore"] = {"median_s": lat[len(lat) // 2], "max_s": lat[-1], "moves": len(lat)}
    log(f"serve-bench: re-scoring {res['rescore']['median_s']:.2f} s after a slider move (max {lat[-1]:.2f} s)")


def _measure_chromium(res, browser, url, t0, pid, train, seconds, shots, log) -> None:
    from .browser import LabPage, canvas_report

    page = LabPage(browser, url, traffic=True)
    report: dict[str, float] = {}

    def visible():
        nonlocal report
        report = canvas_report(page.canvas_rgb())
        return report["non_background"] > 0.3 and report["rover_pixels"] >= 20

    page.wait_for(visible, timeout=90, every=0.25, what="terrain and rover on the canvas")
    res["first_view_s"] = time.monotonic() - t0
    delivered = page.traffic.scene_delivered_at()
    res["scene_delivered_s"] = delivered - t0 if delivered else None
    res["first_view_canvas"] = report
    page.dismiss_notifications()
    res["screenshots"].append(page.screenshot(str(shots / "first_view.png")))
    log(f"serve-bench: first view after {res['first_view_s']:.1f} s")
    _measure_idle(res, pid, seconds, page.pause, page.traffic, page.panel_text, log)
    page.tab("Reward")
    _measure_rescore(res, lambda v: page.set_number(ALPHA_LABEL, v),
                     lambda text: text.replace("</b>", "") in page.panel_text(), page.pause, log)
    _measure_ab(res, lambda: (page.tab("Compare"), page.click("start A/B")), lambda: page.click("stop A/B"),
                lambda: "paired episode" in page.panel_text(), page.panel_text, page.traffic, page.pause, seconds, log)
    def lessons() -> None:  # last: a lesson changes the stage and the agent
        page.tab("Lessons")
        _measure_lessons(res, lambda h: page.select("Lesson", h), lambda *needles: all(
            n.replace("### ", "").replace("*", "") in page.panel_text() for n in needles), page.pause, log)

    if not train:
        lessons()
        return
    page.tab("Train")
    page.set_number("Timesteps", 1_000_000)
    page.click("Train")
    page.wait_for(lambda: re.search(r"train-\d+-ppo .*: running", page.panel_text()), timeout=180,
                  what="training to report progress")
    page.pause(2.0)
    t = time.monotonic()
    res["rss_mb_training_peak"] = _sample_memory(pid, seconds, page.pause)
    res["training"] = page.traffic.rates(t)
    txt = page.panel_text()
    res["training"]["playback_steps_per_s"] = _playback_rate(txt)
    fps = re.search(r"([\d.]+) steps/s · loss", txt)
    res["training"]["train_steps_per_s"] = float(fps.group(1)) if fps else None
    res["screenshots"].append(page.screenshot(str(shots / "training.png")))
    log(f"serve-bench: training {res['training']['scene_updates_per_s']:.1f} updates/s, "
        f"{res['training']['bytes_per_s'] / 1e3:.0f} kB/s")
    page.click("Stop")
    page.wait_for(lambda: re.search(r": (stopped|done)", page.panel_text()), timeout=120, what="training to stop")
    lessons()


def _measure_websocket(res, url, t0, pid, train, seconds, log) -> None:
    from .browser import ProtocolClient

    c = ProtocolClient(url.replace("http://", "ws://"))
    t_end = time.monotonic() + 90
    while c.traffic.scene_delivered_at() is None:
        if time.monotonic() > t_end:
            raise TimeoutError("the scene did not arrive within 90 s")
        time.sleep(0.05)
    res["scene_delivered_s"] = c.traffic.scene_delivered_at() - t0
    res["first_view_s"] = None  # nothing is drawn: see scene_delivered_s
    log(f"serve-bench: scene delivered after {res['scene_delivered_s']:.1f} s")
    _measure_idle(res, pid, seconds, time.sleep, c.traffic, lambda: c.text_of("lunar-demo lab"), log)
    _measure_rescore(res, lambda v: c.set(ALPHA_LABEL, v), lambda text: bool(c.text_of(text)), time.sleep, log)
    _measure_ab(res, lambda: c.set("Side by side (A/B)", "start A/B"), lambda: c.set("Side by side (A/B)", "stop A/B"),
                lambda: bool(c.text_of("paired episode")), lambda: c.text_of("lunar-demo lab"), c.traffic, time.sleep,
                seconds, log)
    def lessons() -> None:  # last: a lesson changes the stage and the agent
        _measure_lessons(res, lambda h: c.set("Lesson", h),
                         lambda *needles: all(n in c.text_of(needles[0]) for n in needles), time.sleep, log)
        c.close()

    if not train:
        lessons()
        return
    c.set("Timesteps", 1_000_000)
    time.sleep(0.5)
    c.click("Train")
    t_end = time.monotonic() + 180
    while not re.search(r"train-\d+-ppo\*\* .*: \*\*running", c.text_of("steps/s · loss")):
        if time.monotonic() > t_end:
            raise TimeoutError("training did not report progress within 180 s")
        time.sleep(0.2)
    time.sleep(2.0)
    t = time.monotonic()
    res["rss_mb_training_peak"] = _sample_memory(pid, seconds, time.sleep)
    res["training"] = c.traffic.rates(t)
    res["training"]["playback_steps_per_s"] = _playback_rate(c.text_of("lunar-demo lab"))
    fps = re.search(r"([\d.]+) steps/s · loss", c.text_of("steps/s · loss"))
    res["training"]["train_steps_per_s"] = float(fps.group(1)) if fps else None
    log(f"serve-bench: training {res['training']['scene_updates_per_s']:.1f} updates/s, "
        f"{res['training']['bytes_per_s'] / 1e3:.0f} kB/s")
    c.click("Stop")
    lessons()


def _measure_lessons(res, pick, text_has, pause, log) -> None:
    """Seconds from picking a lesson to its heading in the page, and to its scene being ready
    ("ready" in the lesson line): lesson 3 (scene2, the stage in view when serve-bench starts
    on scene2), then lesson 1 (scene1: a new map)."""
    from .lessons import load_lessons

    res["lessons"] = []
    for n in (3, 1):
        lesson = next(l for l in load_lessons() if l.number == n)
        t = time.monotonic()
        pick(lesson.heading)
        row: dict[str, Any] = {"lesson": n, "stage": lesson.stage}
        t_end = t + 120
        while "ready_s" not in row and time.monotonic() < t_end:
            now = time.monotonic() - t
            if "visible_s" not in row and text_has(f"### {lesson.heading}"):
                row["visible_s"] = now
            if "visible_s" in row and text_has(f"### {lesson.heading}", "camera · *ready*"):
                row["ready_s"] = now
            pause(0.05)
        res["lessons"].append(row)
        log(f"serve-bench: lesson {n} ({lesson.stage}) visible after {row.get('visible_s', float('nan')):.2f} s, "
            f"ready after {row.get('ready_s', float('nan')):.1f} s")


def _measure_ab(res, start, stop, shows, panel_text, traffic, pause, seconds, log) -> None:
    """Rover-pose updates reaching the client while the lab's rover and a B rover (the same
    agent, the lab's settings) drive side by side, over up to 10 s."""
    start()
    t_end = time.monotonic() + 120
    while not shows():
        if time.monotonic() > t_end:
            res["ab"] = {"error": "no A/B card within 120 s"}
            return
        pause(0.5)
    pause(2.0)  # B has loaded its agent and joined
    t = time.monotonic()
    pause(min(10.0, seconds))
    res["ab"] = traffic.rates(t)
    res["ab"]["playback_steps_per_s"] = _playback_rate(panel_text())
    stop()
    log(f"serve-bench: A/B {res['ab']['scene_updates_per_s']:.1f} updates/s, "
        f"{res['ab']['bytes_per_s'] / 1e3:.0f} kB/s")


def _playback_rate(text: str) -> Optional[float]:
    m = re.search(r"playing at (\d+) steps/s", text)
    return float(m.group(1)) if m else None


def format_report(res: dict[str, Any]) -> str:
    lines = [f"serve-bench: {res['stage']}, agent {res['agent']}, on {res['cores']} cores (load average "
             f"{res['load_average_at_start']:.1f} → {res.get('load_average_at_end', float('nan')):.1f}), "
             f"client: {res['client']}",
             f"  URL printed after      {res['url_printed_s']:.1f} s"]
    if res.get("scene_delivered_s") is not None:
        lines.append(f"  scene delivered after  {res['scene_delivered_s']:.1f} s  (terrain mesh and rover pose received)")
    if res.get("first_view_s") is not None:
        lines.append(f"  first view after       {res['first_view_s']:.1f} s  (terrain and rover drawn; target ≤ "
                     f"{res['targets']['first_view_s_max']:g} s)")
    for key in ("idle", "ab", "training"):
        if key in res and "error" not in res[key]:
            r = res[key]
            extra = f", training at {r['train_steps_per_s']:.0f} steps/s" if r.get("train_steps_per_s") else ""
            if r.get("playback_steps_per_s"):
                extra += f", playback {r['playback_steps_per_s']:.0f} steps/s"
            lines.append(f"  {key:<9} scene updates {r['scene_updates_per_s']:.1f}/s, websocket "
                         f"{r['bytes_per_s'] / 1e3:.0f} kB/s per client{extra}")
    for row in res.get("lessons", []):
        lines.append(f"  lesson {row['lesson']} ({row['stage']:<7})   visible after {row.get('visible_s', float('nan')):.2f} s "
                     f"(target ≤ {res['targets']['lesson_visible_s_max']:g} s), ready after "
                     f"{row.get('ready_s', float('nan')):.1f} s")
    rs = res.get("rescore") or {}
    if "median_s" in rs:
        lines.append(f"  re-scoring             {rs['median_s']:.2f} s after a slider move (median of {rs['moves']}, "
                     f"max {rs['max_s']:.2f} s; target ≤ {res['targets']['rescore_s_max']:g} s)")
    elif rs:
        lines.append(f"  re-scoring             {rs['error']}")
    lines.append(f"  memory idle            serve {res['rss_mb_idle']['serve_mb']:.0f} MB "
                 f"(with children {res['rss_mb_idle']['with_children_mb']:.0f} MB)")
    if "rss_mb_training_peak" in res:
        m = res["rss_mb_training_peak"]
        lines.append(f"  memory training peak   serve {m['serve_mb']:.0f} MB (with training processes "
                     f"{m['with_children_mb']:.0f} MB)")
    lines.append("  screenshots: " + ", ".join(res.get("screenshots", [])))
    return "\n".join(lines)
