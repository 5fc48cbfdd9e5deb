"""Classroom mode in a real headless browser (issue 11): no token on screen, visitors locked.

One classroom lab (``serve --host 127.0.0.1``: the token is required) in its own process
and one Chromium for the whole file, as in ``tests/test_browser.py``:

- the operator opens the printed operator URL (``/login?token=…``): the address bar then
  holds only ``http://HOST:PORT/``, the cookie is HttpOnly, and the page may change α_s;
- a visitor's inputs are all locked — every input on every tab, the sliders' number
  boxes included — except its own view controls and the token field;
- a value forced into a visitor's box (its ``disabled`` removed, a number typed) snaps
  back to the lab's value and the visitor is told why; a crafted message for an input
  that does nothing by itself (Timesteps) snaps back too.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from lunar_demo.app.browser import LabPage, ProtocolClient, served_lab, unavailable
from lunar_demo.app.controls import TABS, setting_control

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(unavailable() is not None, reason=f"no browser: {unavailable()}"),
]

ROOT = Path(__file__).resolve().parents[1]
ALPHA = "α_s (Eq. 3 safety weight)"
CONTROLS = [setting_control(c) if isinstance(c, str) else c for tab in TABS.values() for c in tab]
#: What a visitor may still use: its own view controls and the token field.
UNLOCKED = {"Operator token"} | {c.label for c in CONTROLS if not c.operator_only}



@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    with served_lab(["--host", "127.0.0.1", "--port", "0", "--stage", "scene1",
                     "--small", "--mode", "kinematic", "--agent", "astar"],
                    tmp_path_factory.mktemp("serve-access"), cwd=ROOT) as served:
        yield served


@pytest.fixture(scope="module")
def operator(browser, lab):
    page = LabPage(browser, lab.operator, width=1024, height=700)  # its own browser context: its own cookies
    page.wait_text("you may change settings", timeout=90)
    page.dismiss_notifications()
    return page


@pytest.fixture(scope="module")
def visitor(browser, lab):
    page = LabPage(browser, lab.visitor, width=1024, height=700)
    page.wait_text("Watching", timeout=90)
    return page


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    folder = Path(os.environ.get("LUNAR_DEMO_ARTIFACTS") or tmp_path_factory.mktemp("browser-access"))
    folder.mkdir(parents=True, exist_ok=True)
    return folder


# --------------------------------------------------------------------------- the operator
def test_the_operator_url_leaves_no_token_on_screen_and_signs_in(operator, visitor, lab):
    assert "/login?token=" in lab.operator and lab.token in lab.operator  # what serve printed
    assert operator.page.url == lab.visitor  # after the redirect: the plain address
    assert lab.token not in operator.page.url and "token" not in operator.page.url
    cookies = operator.page.context.cookies()
    assert [c["httpOnly"] for c in cookies] == [True] and cookies[0]["sameSite"] == "Strict"
    assert lab.token not in cookies[0]["value"]
    assert operator.page.evaluate("document.cookie") == ""  # HttpOnly: no script on the page reads it
    assert visitor.page.context.cookies() == []
    operator.tab("Reward")
    operator.set_number(ALPHA, 0.25)  # an operator's change: every browser shows it
    visitor.tab("Reward")
    visitor.wait_for(lambda: visitor.field(ALPHA).input_value() == "0.25", timeout=30,
                     what="the operator's α_s on the visitor's page")


# --------------------------------------------------------------------------- the visitor
LOCKED_JS = """(allowed) => {
    const rowLabel = (el) => {  // a viser row: a label and its control side by side in one Flex
        const up = (n) => n.parentElement && n.parentElement.closest('.mantine-Flex-root');
        for (let n = el.closest('.mantine-Flex-root'); n; n = up(n)) {
            const l = n.querySelector('label');
            if (l) return l.innerText.trim();
        }
        return '(unlabelled)';
    };
    const open = [];
    for (const el of document.querySelectorAll('input:not([type=hidden]), textarea, select, [role=slider]')) {
        const r = el.getBoundingClientRect();
        if (r.width === 0 || r.height === 0) continue;  // not on this tab
        const locked = el.disabled || el.readOnly || el.getAttribute('aria-disabled') === 'true'
            || el.hasAttribute('data-disabled');
        if (!locked && !allowed.includes(rowLabel(el))) open.push(rowLabel(el) + ' <' + el.tagName + '>');
    }
    return open;
}"""


def test_a_visitor_has_every_input_locked(visitor):
    seen = 0
    for tab, controls in TABS.items():
        visitor.tab(tab)
        visitor.pause(1.0)
        open_inputs = visitor.page.evaluate(LOCKED_JS, sorted(UNLOCKED))
        assert open_inputs == [], f"{tab} tab: a visitor may still change {open_inputs}"
        for ctl in (setting_control(c) if isinstance(c, str) else c for c in controls):
            if ctl.kind == "button":
                names = [ctl.label]
            elif ctl.kind == "buttons":
                names = list(ctl.options)
            else:
                assert visitor.is_disabled(ctl.label) is ctl.operator_only, f"{tab}: {ctl.label}"
                seen += 1
                continue
            for name in names:
                assert visitor.page.get_by_role("button", name=name, exact=True).is_disabled(), f"{tab}: {name}"
    # The slider's number box is the one viser leaves unlocked; the visitor's is a locked box.
    assert seen >= 15


def test_a_value_forced_into_a_visitors_box_snaps_back_with_a_notice(visitor, operator, artifacts):
    visitor.tab("Reward")
    visitor.dismiss_notifications()
    box = visitor.field(ALPHA)
    box.evaluate("el => el.removeAttribute('disabled')")  # what a student's devtools can do
    box.fill("1.5")
    box.press("Tab")
    visitor.wait_text("is back at the lab's value, 0.25", timeout=30)
    visitor.wait_for(lambda: box.input_value() == "0.25", timeout=30, what="the visitor's box back at 0.25")
    assert "Watch only" in visitor.panel_text()
    visitor.pause(1.5)  # the notice's slide-in
    visitor.screenshot(str(artifacts / "visitor_snapped_back.png"))
    # A second forced change past the 2 s throttle replaces the notice instead of stacking another.
    box.evaluate("el => el.removeAttribute('disabled')")
    box.fill("1.75")
    box.press("Tab")
    visitor.wait_for(lambda: box.input_value() == "0.25", timeout=30, what="the visitor's box back again")
    visitor.pause(1.0)
    assert visitor.page.get_by_text("Watch only", exact=True).count() == 1
    operator.tab("Reward")
    assert operator.field(ALPHA).input_value() == "0.25"  # the lab still runs 0.25


def test_a_crafted_message_for_a_per_browser_input_snaps_back(lab, visitor):
    c = ProtocolClient(lab.visitor.replace("http://", "ws://"))
    try:
        box = c.gui("Timesteps")
        assert box["props"]["disabled"] is True
        start = box["value"]
        c.set("Timesteps", start * 3)

        def back() -> bool:
            with c.traffic.lock:
                ups = [m for m in c.traffic.messages if m.get("type") == "GuiUpdateMessage"
                       and m.get("uuid") == box["uuid"] and "value" in (m.get("updates") or {})]
            return bool(ups) and ups[-1]["updates"]["value"] == start

        t_end = time.monotonic() + 20
        while not back():
            assert time.monotonic() < t_end, "the crafted Timesteps value did not snap back"
            time.sleep(0.2)
    finally:
        c.close()
