"""The Lessons tab in a real headless browser: ``lunar-demo serve --small`` driven by Chromium.

One lab and one browser for the module (two pages: the lecturer and a visitor), the
steps in order: the Lessons tab comes first; Next sets up lesson 1 (stage, agent,
settings, camera) and the visitor's page follows; a setting change starts a new,
labelled plot series (the legend shows both), and Clear plots empties the charts; then
each further lesson loads its scene. With ``LUNAR_DEMO_LESSON_SHOTS=docs/img/lessons``
the run also saves a 1600×1000 screenshot of every lesson there (the README's).
"""

from __future__ import annotations

import io
import os
import re
import time
from pathlib import Path
from typing import Optional

import pytest

from lunar_demo.app.browser import LabPage, served_lab, unavailable
from lunar_demo.app.lessons import load_lessons

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(unavailable() is not None, reason=f"no browser: {unavailable()}"),
]

ROOT = Path(__file__).resolve().parents[1]
ALPHA = "α_s (Eq. 3 safety weight)"
LESSONS = load_lessons()
#: Each stage's own α_s (curricula/*.yaml): what a lesson's "paper values" put back.
STAGE_ALPHA = {"scene1": "0.5", "scene2": "1", "hazards": "1"}
TIMES: dict[int, float] = {}  # lesson → seconds from the click to its text on the page


@pytest.fixture(scope="module")
def shots(request):
    folder = Path(os.environ["LUNAR_DEMO_LESSON_SHOTS"]) if os.environ.get("LUNAR_DEMO_LESSON_SHOTS") else None
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    yield folder
    rep = request.config.pluginmanager.get_plugin("terminalreporter")
    if rep is not None and TIMES:
        rep.write_line("")
        rep.write_line("lesson switches (click → lesson text on the page): " +
                       ", ".join(f"{n}: {t:.1f} s" for n, t in sorted(TIMES.items())) +
                       (f"; screenshots in {folder}" if folder else ""))


def shot(page: LabPage, folder: Optional[Path], name: str) -> None:
    """A 1600×1000 screenshot as a 128-colour PNG (< 300 kB) (when screenshots were asked for). The
    browser's own "Software WebGL rendering detected" notice (headless Chromium draws
    without a GPU) is left out: a lecturer's browser does not show it."""
    if folder is None:
        return
    from PIL import Image

    page.dismiss_notifications()
    page.page.evaluate("""() => {  // the largest small box that holds the notice: the card, never the page
        let card = null, area = 0;
        for (const e of document.querySelectorAll('div')) {
            const r = e.getBoundingClientRect();
            if (e.textContent.includes('Software WebGL rendering detected') && r.width < 500 && r.height < 300
                && r.width * r.height > area) { card = e; area = r.width * r.height; }
        }
        if (card) card.style.visibility = 'hidden';
    }""")
    page.pause(0.5)
    img = Image.open(io.BytesIO(page.page.screenshot())).convert("RGB")
    path = folder / name
    for colours in (128, 48):  # a busy top-down map needs the fewer colours to stay under 300 kB
        img.quantize(colors=colours, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE).save(path, optimize=True)
        if path.stat().st_size < 300_000:
            break


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    with served_lab(["--host", "127.0.0.1", "--port", "8766",
                     "--small", "--stage", "scene2", "--agent", "astar"],
                    tmp_path_factory.mktemp("lesson-runs"), cwd=ROOT) as served:
        yield served


@pytest.fixture(scope="module")
def pages(browser, lab):
    """The lecturer's page (1600×1000, the screenshots' size) and a visitor's, loading together."""
    op = LabPage(browser, lab.operator, width=1600, height=1000)
    vis = LabPage(browser, lab.visitor, width=1024, height=700)
    op.wait_text("you may change settings", timeout=90)
    vis.wait_text("Watching", timeout=90)
    op.dismiss_notifications()
    return op, vis


@pytest.fixture(scope="module")
def operator(pages):
    return pages[0]


@pytest.fixture(scope="module")
def visitor(pages):
    return pages[1]


def header(page: LabPage) -> str:
    return page.page.get_by_text("lunar-demo lab ·").first.inner_text()


def lesson_text(page: LabPage) -> str:
    return page.page.locator("h3").filter(has_text=re.compile(r"^Lesson \d+:")).first.locator("xpath=..").inner_text()


def checked(page: LabPage, label: str) -> bool:
    return page.field(label).is_checked()


def legend(page: LabPage, title: str) -> list[str]:
    """The legend labels of the uPlot chart with this title ([] when there is no such chart)."""
    return page.page.evaluate("""(title) => {
        for (const u of document.querySelectorAll('.uplot')) {
            const t = u.querySelector('.u-title');
            if (t && t.textContent.includes(title))
                return [...u.querySelectorAll('.u-legend .u-series .u-label')].map(e => e.textContent);
        }
        return [];
    }""", title)


def go_to_lesson(page: LabPage, n: int) -> str:
    """Press Next (from lesson n − 1) and wait until lesson n's scene is ready; returns its text."""
    lesson = LESSONS[n - 1]
    page.tab("Lessons")
    t0 = time.monotonic()
    page.click("Next lesson")
    page.wait_text(f"Lesson {n}: {lesson.title}", timeout=30)
    TIMES[n] = time.monotonic() - t0
    return page.wait_for(lambda: (lambda t: t if "ready" in t and f"Lesson {n} of" in t else None)(lesson_text(page)),
                         timeout=120, what=f"lesson {n}'s scene (stage {lesson.stage}, agent {lesson.agent})")


def check_scene(page: LabPage, n: int, text: str) -> None:
    """The lesson's stage, agent, settings and camera are what the page shows."""
    lesson = LESSONS[n - 1]
    head = header(page)
    assert f"{lesson.stage} (small)" in head and lesson.agent in head, head
    assert f"{lesson.stage} (small)" in text and f"agent shipped: {lesson.agent}" in text
    assert f"α_s = {STAGE_ALPHA[lesson.stage]} ·" in text  # the stage's paper value
    assert "Try this:" in text and "What you should see:" in text
    if lesson.ab:  # the lesson's rover B drives beside A in the A/B view
        page.tab("Compare")
        page.wait_text(f"B (cyan): shipped: {lesson.ab}", timeout=60)
        page.tab("Lessons")
    if n > 1 and lesson.camera == LESSONS[n - 2].camera:
        return  # the camera stays (the Run tab is looked at where it changes)
    page.tab("Run")
    top = lesson.camera == "top"
    page.wait_for(lambda: checked(page, "Top-down view") == top and checked(page, "Follow camera") != top,
                  timeout=30, what=f"the {lesson.camera} camera")
    page.tab("Lessons")


# --------------------------------------------------------------------------- the run
def test_the_lessons_tab_comes_first_and_lists_the_lessons(operator):
    first = operator.page.get_by_role("tab").first
    assert first.inner_text().strip() == "Lessons" and first.get_attribute("aria-selected") == "true"
    for lesson in LESSONS:
        operator.wait_text(lesson.title, timeout=30)
    assert "every 2. cell" not in operator.panel_text()


def test_lesson_1_sets_up_its_scene_and_the_visitor_follows(operator, visitor, shots):
    text = go_to_lesson(operator, 1)
    check_scene(operator, 1, text)
    visitor.wait_text(f"Lesson 1: {LESSONS[0].title}", timeout=30)
    assert visitor.is_disabled("Lesson")
    assert visitor.page.get_by_role("button", name="Next lesson", exact=True).is_disabled()
    shot(operator, shots, "lesson_1.png")


def test_a_setting_change_starts_a_new_plot_series(operator):
    operator.tab("Metrics")
    first = operator.wait_for(lambda: next((l for l in legend(operator, "Return per episode")
                                            if "scene1-small · α_s=0.5" in l), None), timeout=120,
                              what="an episode of lesson 1 (scene1, α_s = 0.5) in the Return plot")
    operator.tab("Reward")
    operator.set_number(ALPHA, 2)
    # Pending until the next reset; small scene1's episodes end every few seconds, and a loaded
    # machine may draw the panel only after that reset has applied it (CI once missed the arrow).
    operator.wait_for(lambda: "→ 2.00 at the next reset" in operator.panel_text()
                      or re.search(r"α_s \(Eq\. 3\)\s+2\.00(?! →)", operator.panel_text()), timeout=30,
                      what="α_s = 2 pending or applied in the reward-terms panel")
    operator.click("Reset now to apply")
    operator.tab("Metrics")
    labels = operator.wait_for(lambda: (lambda l: l if any("scene1-small · α_s=2" in x for x in l) else None)(
        legend(operator, "Return per episode")), timeout=120, what="a second series after α_s = 2")
    assert first in labels  # the old series stays beside the new one
    assert len(legend(operator, "Mean slip rate")) >= 1 + 2 * 2  # measured and model per series


def test_clear_plots_empties_them(operator):
    # Paused, so no episode ends between the click and the look (small scene1's end every few
    # seconds, and CI once saw a loaded page only after the next one had refilled the plots).
    operator.tab("Run")
    operator.click("pause")
    operator.wait_for(lambda: "paused" in operator.panel_text(), timeout=30, what="playback paused")
    operator.tab("Metrics")
    assert legend(operator, "Return per episode")  # lesson 1's episodes so far
    operator.click("Clear plots")
    operator.wait_for(lambda: not legend(operator, "Return per episode"), timeout=30, what="the plots to go")
    operator.wait_text("Plots cleared after episode", timeout=10)
    operator.tab("Run")
    operator.click("play")
    operator.tab("Metrics")
    operator.wait_for(lambda: legend(operator, "Return per episode"), timeout=120,
                      what="the plots to fill in again as episodes end")


@pytest.mark.parametrize("n", range(2, len(LESSONS) + 1))
def test_each_lesson_loads_its_scene(operator, shots, n):
    text = go_to_lesson(operator, n)
    check_scene(operator, n, text)  # lesson 2 also puts α_s back from 2 to scene1's 0.5
    shot(operator, shots, f"lesson_{n}.png")


def test_the_visitor_follows_the_last_lesson(visitor):
    last = LESSONS[-1]
    visitor.wait_text(f"Lesson {last.number}: {last.title}", timeout=30)
    visitor.tab("Run")
    visitor.wait_for(lambda: checked(visitor, "Top-down view") == (last.camera == "top"), timeout=30,
                     what="the visitor's camera to follow the lesson")
