"""Side by side (A/B) and the Sweeps view in a real headless browser (issue 11, issue 14).

One ``lunar-demo serve`` (scene1 small, kinematic, A*) and one browser for the module:
the A/B view shows two rovers (the lab's magenta beacon and B's cyan one) and the shared
card; the Sweeps tab starts a real tiny sweep (α_s = 1; 512 steps; 2 evaluation
episodes), lists its study with the trade-off plot, and loads a trial's agent into the
rover and as B; a visitor sees it all with every control locked.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np
import pytest

from lunar_demo.app.browser import canvas_report, LabPage, served_lab, unavailable

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(unavailable() is not None, reason=f"no browser: {unavailable()}"),
]

ROOT = Path(__file__).resolve().parents[1]


def cyan_pixels(rgb: np.ndarray) -> int:
    """Pixels of B's cyan beacon and body (app.ab_view.B_RGB)."""
    img = rgb.astype(np.int32)
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    return int(((r < 100) & (g > 150) & (b > 170)).sum())


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    folder = Path(os.environ.get("LUNAR_DEMO_ARTIFACTS") or tmp_path_factory.mktemp("browser-ab"))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    with served_lab(["--host", "127.0.0.1", "--port", "8767", "--stage", "scene1",
                     "--small", "--mode", "kinematic", "--agent", "astar"],
                    tmp_path_factory.mktemp("serve-ab-runs"), cwd=ROOT) as served:
        yield served


@pytest.fixture(scope="module")
def operator(browser, lab):
    page = LabPage(browser, lab.operator, width=1280, height=800)
    page.wait_text("you may change settings", timeout=60)
    page.dismiss_notifications()
    return page


def test_the_ab_view_shows_two_rovers_and_the_shared_card(operator, browser, lab, artifacts):
    operator.wait_for(lambda: canvas_report(operator.canvas_rgb())["rover_pixels"] >= 20, timeout=90,
                      what="the lab's rover on the canvas")
    before = cyan_pixels(operator.canvas_rgb())
    operator.tab("Compare")
    operator.select("B's agent", "random")  # a path of its own: the two rovers part
    operator.set_number("B's α_s", 0)
    operator.pause(1.0)  # the box's value reaches the server before the click
    operator.click("start A/B")
    operator.wait_text("A/B on the same tasks", timeout=30)

    def both_rovers() -> bool:
        # One frame with B's cyan rover and A's magenta beacon: two rovers. (One frame read
        # alone once showed no beacon in CI; the cause was not found.)
        rgb = operator.canvas_rgb()
        return cyan_pixels(rgb) > before + 15 and canvas_report(rgb)["rover_pixels"] >= 20

    operator.wait_for(both_rovers, timeout=60, what="B's cyan rover beside A's magenta one on the canvas")
    # The card accumulates paired episodes (A* on scene1 small ends one every few seconds).
    operator.wait_for(lambda: re.search(r"success\s+\d+/[1-9]", operator.panel_text()), timeout=90,
                      what="the first paired episode on the card")
    text = operator.panel_text()
    assert "B (cyan): random with α_s = 0" in text, text[text.find("A/B on"):][:300]
    for row in ("path length [m]", "slip rate (Eq. 6 model", "max pitch [deg]", "max roll [deg]", "A − B"):
        assert row in text
    assert "more to go" in text  # the verdict waits for enough pairs
    operator.dismiss_notifications()
    operator.screenshot(str(artifacts / "ab_two_rovers.png"))
    visitor = LabPage(browser, lab.visitor, width=1024, height=700)
    try:
        # The page's load and the lab's first message share the loaded cores with the A/B's
        # two rovers: one CI run took 43 s to connect this visitor and then ran out of a 60 s wait.
        visitor.wait_text("Watching", timeout=120)
        visitor.tab("Compare")
        visitor.wait_text("A/B on the same tasks", timeout=30)
        assert visitor.page.get_by_role("button", name="start A/B", exact=True).is_disabled()
        assert visitor.is_disabled("B's agent")
    finally:
        visitor.page.close()


def test_the_sweeps_view_lists_a_study_and_loads_a_trials_agent(operator, lab, artifacts):
    operator.tab("Sweeps")
    operator.wait_text("No study in this lab's runs folder yet", timeout=60)
    operator.fill("Sweep α_s values", "1")  # one trial: the least that shows it all
    operator.set_number("Steps per trial", 512)
    operator.set_number("Eval episodes per trial", 2)
    operator.click("start sweep")
    operator.wait_for(lambda: "running: lab-scene1-alpha_s-" in operator.panel_text(), timeout=30,
                      what="the sweep to run")
    assert re.search(r"about \d+ (s|min) left", operator.panel_text())  # the ETA
    # Trials appear as they finish; the study's row counts them.
    operator.wait_for(lambda: re.search(r"lab-scene1-alpha_s-\S+\s+reward.alpha_s\s+1 / 0 / 0",
                                        operator.panel_text()), timeout=240, what="the trial to finish")
    operator.wait_for(lambda: operator.page.get_by_text("success vs slip, a point per trial").count() > 0,
                      timeout=30, what="the trade-off plot")
    operator.open_dropdown("Sweep trial")
    operator.page.get_by_role("option", name=re.compile(r"^#0 alpha_s=1 ")).click(force=True)
    # As B first, beside the lab's own agent (A/B refuses a B that is A: the rover would hide it).
    operator.click("run as B")
    operator.tab("Compare")
    operator.wait_for(lambda: re.search(r"B \(cyan\): sweep: lab-scene1-alpha_s-\S+ #0", operator.panel_text()),
                      timeout=60, what="the trial's agent as B")
    operator.tab("Sweeps")
    operator.click("drive the rover")
    operator.wait_for(lambda: re.search(r"· sweep: lab-scene1-alpha_s-\S+ #0 · episode", operator.panel_text()),
                      timeout=90, what="the trial's agent driving the rover")
    operator.dismiss_notifications()
    operator.screenshot(str(artifacts / "sweeps_view.png"))
