"""The what-if tools in a real headless browser: re-scoring and the quick fine-tune.

One ``lunar-demo serve`` (small hazards stage, A* driving, a classroom lab with a token)
and one Chromium for the module, as tests/test_browser.py: the Reward tab's table ranks
the candidate paths and reorders them when α_s moves (the new order predicted from the
terms the table shows, r_dis + α_s·r_safe); the Train tab fine-tunes the driving agent at
the trainer's smallest budget into a new named agent and shows the before/after card,
while the rover keeps its agent. A visitor sees both, with its controls locked.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Optional

import pytest

from lunar_demo.app.browser import LabPage, served_lab, unavailable

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(unavailable() is not None, reason=f"no browser: {unavailable()}"),
]

ROOT = Path(__file__).resolve().parents[1]
ALPHA = "α_s (Eq. 3 safety weight)"
PIN = "Pin the re-scored task"
ROWS_JS = """() => Array.from(document.querySelectorAll('table.lunar-rescore tbody tr[data-rdis]')).map(
    tr => [tr.dataset.key, parseFloat(tr.dataset.rdis), parseFloat(tr.dataset.rsafe)])"""



@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    folder = Path(os.environ.get("LUNAR_DEMO_ARTIFACTS") or tmp_path_factory.mktemp("browser-whatif"))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    with served_lab(["--host", "127.0.0.1", "--port", "8771", "--agent", "astar", "--stage", "hazards", "--small"],
                    tmp_path_factory.mktemp("whatif-serve-runs"), cwd=ROOT) as served:
        yield served


@pytest.fixture(scope="module")
def operator(browser, lab):
    page = LabPage(browser, lab.operator, width=1400, height=1000)
    page.wait_text("you may change settings", timeout=60)
    page.dismiss_notifications()
    return page


def ranking(page: LabPage) -> list[tuple[str, float, float]]:
    """The table's rows, best first: (path key, r_dis, r_safe)."""
    return [tuple(r) for r in page.page.evaluate(ROWS_JS)]


def predicted(rows, alpha: float) -> list[str]:
    """The order r_dis + α·r_safe gives (a stable sort: exact ties keep their order, as on the server)."""
    return [k for k, _, _ in sorted(rows, key=lambda r: -(r[1] + alpha * r[2]))]


def reordering_alpha(rows, now: float) -> Optional[float]:
    """An α_s in the control's range [0, 5] whose order differs from the one at ``now``, with no
    near-tie between unequal returns (the server sums per step, the prediction once: ~1e-12 apart);
    None when no α_s reorders them (e.g. A* drove the straight line: one path dominates)."""
    order = predicted(rows, now)
    for alpha in sorted((round(0.05 * k, 2) for k in range(101)), key=lambda a: -abs(a - now)):
        totals = sorted((r[1] + alpha * r[2] for r in rows), reverse=True)
        gaps = [a - b for a, b in zip(totals, totals[1:]) if a != b]
        if predicted(rows, alpha) != order and min(gaps, default=1.0) > 1e-6:
            return alpha
    return None


def alpha_now(page: LabPage) -> float:
    return float(re.search(r"constants α_s = ([\d.]+)", page.panel_text()).group(1))


def pin_a_reorderable_task(page: LabPage, tries: int = 8):
    """Pin a task whose candidate paths some α_s reorders. A task where one path is both shorter and
    safer has no such α_s (seen in CI: A* drove the straight line), so unpin and take a later episode."""
    seen = []
    for _ in range(tries):
        page.wait_for(lambda: len(ranking(page)) >= 3, timeout=120, what="the re-scoring table")
        page.field(PIN).click(force=True)
        page.wait_text("pinned (new episodes are not taken)", timeout=30)
        rows, now = ranking(page), alpha_now(page)
        if reordering_alpha(rows, now) is not None:
            return rows, now
        seen.append(rows)
        page.field(PIN).click(force=True)  # unpin: the next ended episode becomes the task
        page.wait_for(lambda: ranking(page) != rows, timeout=180, what="a new re-scored task")
    raise AssertionError(f"no α_s in [0, 5] reorders the paths of {tries} tasks: {seen}")


def test_rescoring_reorders_paths_when_alpha_s_moves(operator, browser, lab, artifacts):
    operator.tab("Reward")
    before, now = pin_a_reorderable_task(operator)
    assert [k for k, _, _ in before] == predicted(before, now)  # ranked by return
    alpha = reordering_alpha(before, now)
    operator.set_number(ALPHA, alpha)
    operator.wait_text(f"constants α_s = {alpha:.2f}", timeout=30)
    after = ranking(operator)
    assert [r[1:] for r in sorted(after)] == [r[1:] for r in sorted(before)]  # the same paths, re-scored
    assert [k for k, _, _ in after] == predicted(before, alpha) != [k for k, _, _ in before]
    operator.page.locator("table.lunar-rescore").scroll_into_view_if_needed()
    operator.page.screenshot(path=str(artifacts / "whatif_rescore.png"))
    visitor = LabPage(browser, lab.visitor, width=1024, height=700)
    try:
        visitor.wait_text("Watching", timeout=90)
        visitor.tab("Reward")
        visitor.wait_for(lambda: [k for k, _, _ in ranking(visitor)] == predicted(before, alpha), timeout=30,
                         what="the visitor's table")
        assert visitor.is_disabled(PIN)
    finally:
        visitor.page.close()


def test_fine_tune_makes_a_named_agent_and_a_before_after_card(operator, lab, artifacts):
    operator.tab("Run")
    operator.select("Agent", "shipped: ppo_scene1")
    operator.tab("Train")
    operator.wait_text("The rover drives shipped: ppo_scene1", timeout=60)
    operator.set_number("Fine-tune minutes", 0.01)  # the trainer's least budget: one PPO rollout
    operator.click("Fine-tune the current agent")
    operator.wait_text("before / after", timeout=400)
    text = operator.panel_text()
    name = re.search(r"Fine-tune (ppo_scene1-ft-alpha[\d.]+-1)", text).group(1)
    assert "before: shipped: ppo_scene1" in text and f"after: trained: {name}" in text
    assert (lab.runs / name / "agent.json").is_file()
    assert "The rover drives shipped: ppo_scene1" in text  # the fine-tuned agent waits to be picked
    operator.dismiss_notifications()
    operator.page.get_by_text("before / after").first.scroll_into_view_if_needed()
    operator.page.screenshot(path=str(artifacts / "whatif_finetune.png"))
