"""The shipped lessons are valid data, and a broken lesson file gets a clear error."""

from pathlib import Path

import pytest

from lunar_demo.agents.evaluate import BUILTIN_AGENTS
from lunar_demo.app.lessons import LessonError, load_lessons, parse_lesson
from lunar_demo.app.session import SETTINGS
from lunar_demo.curricula import stage_names

SHIPPED = Path(__file__).resolve().parents[1] / "assets" / "agents"


def _known():
    agents = set(BUILTIN_AGENTS) | {p.name for p in SHIPPED.iterdir() if (p / "agent.json").exists()}
    return dict(stages=stage_names(), agents=agents, settings=SETTINGS)


def test_shipped_lessons_load_in_order_and_name_real_stages_agents_settings():
    lessons = load_lessons(**_known())
    assert len(lessons) >= 6
    assert [l.number for l in lessons] == list(range(1, len(lessons) + 1))
    assert lessons[0].heading.startswith("Lesson 1: ")
    text = " ".join(l.title + " " + l.body for l in lessons)
    # The topics the issue asks for, each by what it must show.
    for needle in ("Table 1", "5 Hz", "Eq. (3)", "Eq. (4)", "Eq. (5)", "slip = A", "θ_max",
                   "hazards", "curriculum", "DQN", "A\\*", "α_s = 0"):
        assert needle in text, needle
    assert {l.camera for l in lessons} <= {"chase", "top"}


GOOD = """---
number: 1
title: t
stage: scene1
agent: straight
camera: top
settings: {alpha_s: 0.0}
try: do
expect: see
---
Body.
"""


def test_a_lesson_file_parses_with_its_settings():
    l = parse_lesson(GOOD, "x.md", stages=["scene1"], agents=["straight"], settings=["alpha_s"])
    assert (l.stage, l.agent, l.camera, dict(l.settings), l.body) == ("scene1", "straight", "top",
                                                                         {"alpha_s": 0.0}, "Body.")
    assert l.ab == ""  # no A/B unless the lesson names B
    l = parse_lesson(GOOD.replace("agent: straight", "agent: straight\nab: straight"), "x.md", agents=["straight"])
    assert l.ab == "straight"


@pytest.mark.parametrize("change, message", [
    (("stage: scene1", "stage: scene9"), "unknown stage 'scene9'"),
    (("agent: straight", "agent: nope"), "unknown agent 'nope'"),
    (("camera: top", "camera: side"), "camera must be one of"),
    (("settings: {alpha_s: 0.0}", "settings: {alpha: 0.0}"), "unknown setting(s) alpha"),
    (("number: 1", "number: zero"), "number must be a whole number"),
    (("try: do\n", ""), "missing try"),
    (("Body.", ""), "no text after its front matter"),
    (("title: t", "title: t\ncolour: red"), "unknown field(s) colour"),
    (("---\nnumber", "number"), "starts with a '---' line"),
    (("title: t", "title: t\nfigures: ppo_scene1"), "figures must be a list of shipped agents' names"),
    (("agent: straight", "agent: straight\nab: nope"), "unknown ab 'nope'"),
])
def test_a_broken_lesson_names_the_file_and_the_field(change, message):
    with pytest.raises(LessonError) as e:
        parse_lesson(GOOD.replace(*change, 1), "x.md", stages=["scene1"], agents=["straight"],
                     settings=["alpha_s"])
    assert str(e.value).startswith("x.md: ") and message in str(e.value)


def test_lesson_numbers_must_run_without_gaps(tmp_path):
    (tmp_path / "a.md").write_text(GOOD)
    (tmp_path / "b.md").write_text(GOOD.replace("number: 1", "number: 3"))
    with pytest.raises(LessonError, match=r"must run 1..2 once each, found \[1, 3\]"):
        load_lessons(tmp_path)
    (tmp_path / "b.md").write_text(GOOD.replace("number: 1", "number: 2"))
    assert [l.number for l in load_lessons(tmp_path)] == [1, 2]


def test_the_curriculum_lesson_shows_the_shipped_runs_training_curves():
    import viser

    from lunar_demo.app.lesson_view import LessonDesk, LessonPanel, training_curve

    desk = LessonDesk(stages=["scene1", "hazards", "scene2", "scene3"])
    (five,) = [l for l in desk.lessons if l.number == 5]
    # the curriculum's own line: ppo_scene1 → (runs 5-7) ppo_scene2_r7 → (runs 8, 11) ppo_scene3
    assert five.figures == ("ppo_scene1", "ppo_scene2_r7", "ppo_scene3")
    img, caption = training_curve("ppo_scene2_r7")
    assert img.ndim == 3 and img.shape[2] == 3 and img.shape[1] == 440 and "assets/agents/ppo_scene2_r7" in caption
    assert training_curve("no_such_agent")[0] is None
    server = viser.ViserServer(port=0, verbose=False)
    try:
        tab = server.gui.add_tab_group().add_tab("Lessons")
        panel = LessonPanel(server, tab)

        class _Session:  # what lesson_markdown reads
            stage, agent_label = "scene2", "shipped: ppo_scene2"
            stage_label = staticmethod(lambda s=None: s or "scene2")
            agent_options = staticmethod(lambda: ["shipped: ppo_scene2", "shipped: ppo_scene1"])
            settings = staticmethod(lambda: dict(alpha_s=1.0, slip_a=0.07, slip_b=0.1, slip_c=1.32, slip_d=0.16,
                                                 theta_max=20.0, phi_max=20.0, slip_source="model"))

        desk.current = 5
        panel.update(desk, _Session())
        assert len(panel._figure_handles) == 3 and "Lesson 5" in panel.md.content
        desk.current = 4
        panel.update(desk, _Session())
        assert panel._figure_handles == []
    finally:
        server.stop()
