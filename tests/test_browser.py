"""The lab in a real headless browser: ``lunar-demo serve`` in its own process, driven by Chromium.

One server and one browser for the whole file (SwiftShader WebGL draws ~1 frame/s and a
page costs ~1 GB, so the steps share them and run in order): the page shows terrain,
rover, rays and panels; the stage picker switches to scene1; α_s changes the reward
terms; Train updates progress, plot and agent list; Stop stops; a second browser sees
the same run; a visitor without the token cannot change a setting (and the token
unlocks it). Screenshots go to ``$LUNAR_DEMO_ARTIFACTS`` (default: pytest's temp folder)
and their paths are printed at the end.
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
SHOTS: list[str] = []
ALPHA = "α_s (Eq. 3 safety weight)"



@pytest.fixture(scope="module")
def artifacts(tmp_path_factory, request):
    folder = Path(os.environ.get("LUNAR_DEMO_ARTIFACTS") or tmp_path_factory.mktemp("browser-artifacts"))
    folder.mkdir(parents=True, exist_ok=True)
    yield folder
    rep = request.config.pluginmanager.get_plugin("terminalreporter")
    if rep is not None and SHOTS:
        rep.write_line("")
        rep.write_line("browser test screenshots:")
        for p in SHOTS:
            rep.write_line(f"  {p}")


def shot(page: LabPage, folder: Path, name: str) -> str:
    page.dismiss_notifications()
    p = page.screenshot(str(folder / name))
    SHOTS.append(p)
    return p


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    with served_lab(["--host", "127.0.0.1", "--port", "8765", "--agent", "astar"],
                    tmp_path_factory.mktemp("serve-runs"), cwd=ROOT) as served:
        yield served


@pytest.fixture(scope="module")
def operator(browser, lab):
    page = LabPage(browser, lab.operator, width=1280, height=800)
    page.wait_text("you may change settings", timeout=60)
    page.dismiss_notifications()
    return page


@pytest.fixture(scope="module")
def visitor(browser, lab):
    return LabPage(browser, lab.visitor, width=1024, height=700)


def terms(page: LabPage) -> dict[str, str]:
    """The reward-terms table as {term: value}."""
    text = page.page.locator("table").filter(has_text="r_dis (Eq. 4").first.inner_text()  # not a lesson's table
    rows = [r.split("\t") for r in text.splitlines() if "\t" in r]
    return {r[0].strip(): r[-1].strip() for r in rows}


# --------------------------------------------------------------------------- the run
def test_page_shows_terrain_rover_rays_and_panels(operator, visitor, artifacts):
    rep = operator.wait_for(lambda: (lambda r: r if r["non_background"] > 0.3 and r["rover_pixels"] >= 20 else None)(
        canvas_report(operator.canvas_rgb())), timeout=90, what="terrain and rover on the canvas")
    assert rep["std"] > 10  # not a flat fill
    body = operator.panel_text()
    for text in ("r = r_dis + α_s·r_safe", "depth camera", "terrain slope", "lidar:", "scene2"):
        assert text in body
    shot(operator, artifacts, "01_first_view_scene2.png")


def test_stage_picker_switches_to_scene1(operator, artifacts):
    before = operator.canvas_rgb().astype(np.int32)
    assert "641,601 points" in operator.panel_text()  # scene2: 801 × 801 cells
    operator.tab("Run")
    operator.select("Stage", "scene1")
    operator.wait_for(lambda: "40,401 of 40,401 points" in operator.panel_text(), timeout=60,
                      what="scene1's 201 × 201 map in the header")
    operator.pause(3.0)
    after = operator.canvas_rgb().astype(np.int32)
    h, w = min(before.shape[0], after.shape[0]), min(before.shape[1], after.shape[1])
    assert np.abs(after[:h, : w * 2 // 3] - before[:h, : w * 2 // 3]).mean() > 8  # the terrain looks different
    shot(operator, artifacts, "02_scene1.png")


def test_alpha_s_changes_the_reward_terms(operator, artifacts):
    operator.tab("Reward")
    operator.set_number(ALPHA, 0)
    # It says when it applies, until the next reset applies it (small scene1's episodes end every
    # few seconds, and a loaded machine may draw the panel only after that reset).
    operator.wait_for(lambda: "→ 0.00 at the next reset" in operator.panel_text()
                      or terms(operator).get("α_s (Eq. 3)") == "0.00", timeout=30,
                      what="α_s = 0 pending or applied in the reward terms")
    operator.click("Reset now to apply")

    def applied():
        t = terms(operator)
        # right after the reset the terms read "—" until the first step's reward
        r = t.get("r = r_dis + α_s·r_safe", "—").strip("*")
        return t if t.get("α_s (Eq. 3)") == "0.00" and r != "—" else None

    t = operator.wait_for(applied, timeout=30, what="α_s = 0 in the reward terms")
    r = float(t["r = r_dis + α_s·r_safe"].strip("*"))
    r_dis = float(t["r_dis (Eq. 4: progress, ±10 goal/collision)"])
    assert r == pytest.approx(r_dis, abs=1e-3)  # Eq. 3 with α_s = 0
    shot(operator, artifacts, "03_alpha_s_0.png")


def plot_pixels(page: LabPage, title: str) -> str:
    """The drawn pixels of the uPlot chart with this title (as a data URL)."""
    return page.page.evaluate("""(title) => {
        for (const u of document.querySelectorAll('.uplot')) {
            const t = u.querySelector('.u-title');
            if (t && t.textContent.includes(title)) return u.querySelector('canvas').toDataURL();
        }
        return '';
    }""", title)


def test_train_updates_progress_plot_and_agent_list(operator, artifacts):
    operator.tab("Train")
    before = plot_pixels(operator, "Training progress")  # "" until the run reports: the chart comes with data
    operator.set_number("Timesteps", 256)
    operator.click("Train")
    operator.wait_text("train-1-ppo", timeout=60)
    operator.wait_for(lambda: re.search(r"train-1-ppo .*: (running|done)", operator.panel_text()), timeout=180,
                      what="training progress")
    operator.wait_for(lambda: "finished after" in operator.panel_text(), timeout=240, what="the run to finish")
    m = re.search(r"timesteps ([\d,]+) / 256", operator.panel_text())
    assert m and int(m.group(1).replace(",", "")) >= 256
    # The progress plot was drawn (uPlot draws on an animation frame: a busy page takes a while).
    operator.wait_for(lambda: plot_pixels(operator, "Training progress") not in ("", before), timeout=30,
                      what="the progress plot to be drawn")
    operator.page.get_by_text("finished after").first.scroll_into_view_if_needed()
    shot(operator, artifacts, "04_trained.png")
    operator.tab("Run")
    operator.open_dropdown("Agent")
    operator.page.get_by_role("option", name="trained: train-1-ppo").wait_for(timeout=30_000)
    operator.page.keyboard.press("Escape")


def test_stop_ends_training(operator, artifacts):
    operator.tab("Train")
    operator.set_number("Timesteps", 200_000)
    operator.click("Train")
    operator.wait_for(lambda: re.search(r"train-2-ppo .*: running", operator.panel_text()), timeout=180,
                      what="the second run to report progress")
    operator.click("Stop")
    operator.wait_for(lambda: re.search(r"train-2-ppo .*: stopped", operator.panel_text()), timeout=120,
                      what="the run to stop")
    operator.page.get_by_text("train-2-ppo — PPO").first.scroll_into_view_if_needed()
    shot(operator, artifacts, "05_stopped.png")


def test_second_browser_sees_the_same_run(visitor, operator, artifacts):
    visitor.wait_text("Watching", timeout=90)
    visitor.dismiss_notifications()
    visitor.wait_for(lambda: "40,401 of 40,401 points" in visitor.panel_text(), timeout=30, what="scene1")
    assert terms(visitor).get("α_s (Eq. 3)") == "0.00"
    visitor.tab("Train")
    visitor.wait_for(lambda: re.search(r"train-2-ppo .*: stopped", visitor.panel_text()), timeout=30,
                     what="the operator's training run")
    ep = lambda p: int(re.search(r"episode (\d+) \(seed", p.panel_text()).group(1))  # noqa: E731
    assert abs(ep(visitor) - ep(operator)) <= 1
    shot(visitor, artifacts, "06_visitor.png")


def test_visitor_cannot_change_a_setting(visitor, operator, lab, artifacts):
    visitor.tab("Run")
    assert visitor.is_disabled("Stage")
    visitor.open_dropdown("Stage")
    visitor.pause(1.5)
    assert visitor.page.get_by_role("option", name="scene3").count() == 0  # no list to pick from
    visitor.tab("Reward")
    assert visitor.is_disabled(ALPHA)  # a locked number box: viser's slider has an unlockable one beside it
    box = visitor.field(ALPHA)
    try:  # whatever the page lets a visitor type, the server refuses it
        box.fill("1.5", timeout=3000)
        box.press("Tab", timeout=3000)
    except Exception:  # noqa: BLE001 - the box is disabled as well
        pass
    visitor.pause(2.0)
    assert terms(operator)["α_s (Eq. 3)"] == "0.00"  # no "→ 1.50 at the next reset"
    assert "40,401 of 40,401 points" in operator.panel_text()  # the stage is unchanged
    visitor.fill("Operator token", "not-the-token")
    visitor.pause(2.0)
    assert "Watching" in visitor.panel_text()
    visitor.fill("Operator token", lab.token)
    visitor.wait_text("you may change settings", timeout=30)
    visitor.tab("Run")
    visitor.wait_for(lambda: not visitor.is_disabled("Stage"), timeout=30, what="the controls to unlock")
    shot(visitor, artifacts, "07_visitor_unlocked.png")
