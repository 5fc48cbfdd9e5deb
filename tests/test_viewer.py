"""The lab server without a browser: a real ViserServer, a real session, real training processes.

- scene code: the rover mesh, quaternions, terrain decimation, handles mutated by a
  snapshot, the trail in chunks;
- the session: episodes play, settings apply at the next reset and say so, browser input
  is validated, the comparison runs;
- access: a raw websocket client speaking viser's protocol (what a crafted browser would
  send) cannot change a setting without the operator token, and can with it;
- training: a crash inside the worker is reported and the server keeps serving, a new
  run starts after it, a run can be stopped (and a hung one terminated).
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from lunar_demo.app.scene import LIDAR_EVERY, SceneView, rover_mesh
from lunar_env.geometry import quat_wxyz
from lunar_demo.app.session import ASTAR, LabSession
from lunar_demo.app.trainer import TrainingManager
from lunar_demo.agents.store import list_agents, shipped_agents_dir
from lunar_env.rover import urdf_path
from lunar_env.terrain import flat

viser = pytest.importorskip("viser")


def wait_until(pred, timeout: float = 30.0, every: float = 0.05, what: str = "condition"):
    t_end = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(every)


@pytest.fixture
def server():
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


@pytest.fixture
def session(tmp_path):
    s = LabSession(stage="scene1", small=True, agent="astar", mode="kinematic", runs_dir=tmp_path / "runs")
    yield s
    s.close()


# ----------------------------------------------------------------------------- scene
def test_rover_mesh_has_the_urdf_dimensions():
    m = rover_mesh(urdf_path())
    ext = m.bounds[1] - m.bounds[0]
    assert np.allclose(ext, (0.51, 0.43, 0.25), atol=0.01)  # SPEC "The rover"
    assert m.visual.face_colors[:, :3].std() > 0  # chassis, deck and wheels keep their colours


def test_quaternion_matches_rotation():
    from viser.transforms import SO3

    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.normal(size=4)
        r = SO3(q / np.linalg.norm(q)).as_matrix()
        assert np.allclose(SO3(quat_wxyz(r)).as_matrix(), r, atol=1e-9)


def test_one_km_map_is_decimated_for_display(server):
    hm = flat(1000.0, 0.5)  # 2001 × 2001 cells, what scene3 drives on
    scene = SceneView(server)
    scene.set_terrain(hm)
    info = scene.terrain_info()
    assert info["cells"] == 2001 * 2001
    assert info["step"] == 5 and info["vertices"] <= 250_000


def test_snapshot_poses_rover_rays_goal_and_trail(server, session):
    scene = SceneView(server)
    scene.set_terrain(session.heightmap)
    snap = session.frame.snap
    scene.update(snap, d_goal=1.0, episode=1, trail=True)
    assert np.allclose(scene.rover.position, snap["position"])
    pts = scene.lidar.points
    assert pts.shape == (180, 2, 3)
    # The default fan is light: every LIDAR_EVERY-th ray, misses cut short, the rest zero length.
    drawn = np.linalg.norm(pts[:, 1] - pts[:, 0], axis=1) > 0
    assert drawn.sum() <= 180 // LIDAR_EVERY + 1 and not drawn[1:LIDAR_EVERY].any()
    scene.show_all_rays(True)
    scene.update(snap, d_goal=1.0, episode=1, trail=True)
    assert np.allclose(scene.lidar.points[:, 1], snap["lidar_endpoints"], atol=1e-5)
    assert np.allclose(scene.goal.position, snap["goal"])
    # Drive 40 steps: the trail grows in one chunk, then a new episode clears it.
    session.set_agent(ASTAR)
    wait_until(lambda: not session.playback.commands.empty(), what="A* to load")
    session.playback.apply_commands()
    for _ in range(40):
        session.playback.step()
    snap = session.env.snapshot()
    scene.update(snap, d_goal=1.0, episode=1, trail=True)
    assert len(scene._trail) == 1 and scene._trail_drawn == 40
    assert scene._trail[0].points.shape == (40, 2, 3)
    # Hits and misses get different colours.
    cols = scene.lidar.colors[:, 0]
    hits = np.asarray(snap["lidar_hits"])
    if hits.any() and (~hits).any():
        assert not np.array_equal(cols[hits][0], cols[~hits][0])
    session.playback.new_episode()
    scene.update(session.env.snapshot(), d_goal=1.0, episode=2, trail=True)
    assert scene._trail_drawn == 0 and not scene._trail[0].visible


def test_a_scene_update_moves_handles_and_never_resends_the_terrain(server, session):
    """A tick poses existing handles; only the trail may add a chunk now and then. (The rate
    a browser receives is `lunar-demo serve-bench`'s measurement, not a timed test's.)"""
    scene = SceneView(server)
    scene.set_terrain(session.heightmap)
    snap = session.frame.snap
    added: list[str] = []
    api = server.scene
    for name in [n for n in dir(api) if n.startswith("add_")]:
        orig = getattr(api, name)
        setattr(api, name, lambda *a, _o=orig, _n=name, **k: (added.append(_n), _o(*a, **k))[1])
    try:
        for k in range(200):
            s = dict(snap, position=snap["position"] + [0.01 * k, 0, 0])
            with server.atomic():
                scene.update(s, d_goal=1.0, episode=1, trail=k % 5 == 0)
    finally:
        for name in [n for n in dir(api) if n.startswith("add_")]:
            if name in api.__dict__:
                delattr(api, name)
    assert not [n for n in added if "mesh" in n], added
    assert len(added) <= 40, f"{len(added)} new scene nodes in 200 ticks: {sorted(set(added))}"


# ----------------------------------------------------------------------------- session
def test_session_plays_episode_after_episode(session):
    session.start()
    wait_until(lambda: session.history, timeout=60, what="a finished episode")
    rec = session.history[0]
    for k in ("success", "return", "path_length_m", "slip_rate_measured", "slip_angle_measured_deg",
              "max_pitch_deg", "max_roll_deg", "agent", "stage"):
        assert k in rec
    assert rec["agent"] == ASTAR
    seq = session.frame.seq
    wait_until(lambda: session.frame.seq > seq + 5, what="playback to go on")
    assert session.frame.snap["lidar_endpoints"].shape == (180, 3)


def test_a_setting_applies_at_the_next_reset_and_says_so(session):
    before = session.env.cfg.reward.alpha_s
    msg = session.configure("alpha_s", 0.0)
    assert "next reset" in msg
    session.playback.tick()
    assert session.env.cfg.reward.alpha_s == before  # the running episode keeps its settings
    assert session.settings()["alpha_s"] == 0.0
    session.reset()
    session.playback.tick()  # the reset hands the env the session's pending config
    assert session.env.cfg.reward.alpha_s == 0.0
    assert session.frame.reward["alpha_s"] == 0.0


def test_stage_switch_builds_the_new_map(session):
    hm = session.heightmap
    v = session.versions.map
    session.set_stage("scene2")
    session.playback.tick()
    assert session.stage == "scene2" and session.heightmap is not hm and session.versions.map == v + 1
    assert session.env.cfg.name == "scene2-small"
    assert session.settings()["alpha_s"] == 1.0  # scene2's own α_s (scene1 has 0.5)


def test_browser_input_is_validated(session, tmp_path):
    pending = session.settings()
    assert "between" in session.configure("alpha_s", 1e9)
    assert "between" in session.configure("theta_max", float("nan"))
    assert "one of" in session.configure("mode", "warp")
    assert "unknown setting" in session.configure("terrain.dem_path", "/etc/passwd")
    assert session.settings() == pending
    assert "unknown stage" in session.set_stage("../../etc/passwd")
    assert "unknown agent" in session.set_agent(str(tmp_path))  # a path is not an agent label
    assert "unknown agent" in session.set_agent("/etc")
    assert "a name is" in session.save_agent("../evil")
    assert "a name is" in session.save_agent("a/b")
    assert "seed" in session.reset(seed=-1)
    assert "timesteps" in session.train("ppo", "fast", 10**12)
    assert "unknown algorithm" in session.train("a2c", "fast", 1000)
    assert not list(Path(session.runs_dir).glob("train-*"))


def test_compare_runs_astar_and_names_missing_agents(session):
    session.start()
    session.compare()
    wait_until(lambda: session.compare_result is not None and session.compare_state == "idle", timeout=60,
               what="the comparison")
    res = session.compare_result
    assert "astar" in res["agents"] and len(res["paths"]["astar"]) > 2
    shipped = {json.loads((f / "agent.json").read_text())["algo"] for f in list_agents(shipped_agents_dir()).values()}
    for algo in ("ppo", "dqn"):  # each algorithm either drove or is named as missing
        assert (algo in res["agents"]) == (algo in shipped) and (algo in res["missing"]) == (algo not in shipped)
        if algo in res["agents"]:
            assert len(res["paths"][algo]) >= 2
    # Small scene1 is no task of the paper's: no Table 5 (500 m test scenes) beside it.
    assert not res["paper"] or "astar" not in res["paper"].get("agents", {})
    from lunar_demo.app.compare_card import paper_figures

    assert paper_figures("test3")["agents"]["astar"]["path_length_m"] == pytest.approx(691.54)
    assert paper_figures("scene1-small") == {} and "astar" not in paper_figures("scene2")["agents"]


def test_teleop_drives_only_when_told(session):
    session.start()
    session.set_agent("keyboard / teleop")
    wait_until(lambda: session.agent_label == "keyboard / teleop", what="teleop")
    step = session.frame.snap["step"]
    time.sleep(0.5)
    assert session.frame.snap["step"] == step  # stands still
    assert session.teleop("forward") == "teleop: forward"
    wait_until(lambda: session.frame.snap["step"] == step + 5, what="5 teleop steps")
    assert session.action == 2


# ----------------------------------------------------------------------------- access
class RawClient:
    """Speaks viser's websocket protocol like a browser would (no JS: a crafted client)."""

    def __init__(self, url: str, **connect_kwargs) -> None:
        """``connect_kwargs`` go to ``websockets.sync.client.connect`` (``origin=``; ``sock=`` to
        reach 127.0.0.1 under the URL's host name, as a DNS-rebinding page does)."""
        import msgspec
        from websockets.sync.client import connect

        from lunar_demo.app.browser import decode_frame

        self._enc = msgspec.msgpack.encode
        self.ws = connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None, **connect_kwargs)
        self.msgs: list[dict] = []
        self._lock = threading.Lock()

        def rx() -> None:
            try:
                while True:
                    m = decode_frame(self.ws.recv())
                    with self._lock:
                        self.msgs.extend(m)
            except Exception:  # noqa: BLE001 - closed
                pass

        threading.Thread(target=rx, daemon=True).start()
        self.send({"type": "ViewerCameraMessage", "wxyz": [1, 0, 0, 0], "position": [0, 0, 5], "fov": 1.0,
                   "near": 0.01, "far": 1000.0, "image_height": 600, "image_width": 800, "look_at": [0, 0, 0],
                   "up_direction": [0, 0, 1]})

    def send(self, msg: dict) -> None:
        self.ws.send(self._enc(msg))

    def gui(self, label: str, disabled: bool | None = None) -> dict:
        """The latest GUI element with this label (optionally: drawn disabled or not)."""
        def find():
            with self._lock:
                return next((m for m in reversed(self.msgs) if m.get("type", "").startswith("Gui")
                             and (m.get("props") or {}).get("label") == label
                             and (disabled is None or m["props"].get("disabled") is disabled)), None)

        return wait_until(find, timeout=20, what=f"GUI element {label!r}")

    def close(self) -> None:
        self.ws.close()


@pytest.fixture
def guarded_viewer(session):
    from lunar_demo.app.viewer import LabViewer

    v = LabViewer(session, host="127.0.0.1", port=0, token_required=True, token="sesame")
    session.start()
    v.start()
    yield v
    v.close()


def test_visitor_cannot_change_a_setting_operator_can(guarded_viewer, session):
    v = guarded_viewer
    alpha = session.settings()["alpha_s"]
    visitor = RawClient(f"ws://127.0.0.1:{v.port}/")
    slider = visitor.gui("α_s (Eq. 3 safety weight)")
    assert slider["props"]["disabled"] is True  # drawn locked
    # A crafted update from the visitor is refused server-side.
    visitor.send({"type": "GuiUpdateMessage", "uuid": slider["uuid"], "updates": {"value": 0.0}})
    time.sleep(1.0)
    assert session.settings()["alpha_s"] == alpha
    # A wrong token does not unlock; the operator URL's token does.
    box = visitor.gui("Operator token")
    visitor.send({"type": "GuiUpdateMessage", "uuid": box["uuid"], "updates": {"value": "open"}})
    time.sleep(0.5)
    visitor.send({"type": "GuiUpdateMessage", "uuid": slider["uuid"], "updates": {"value": 0.0}})
    time.sleep(1.0)
    assert session.settings()["alpha_s"] == alpha
    operator = RawClient(f"ws://127.0.0.1:{v.port}/?token=sesame")
    s2 = operator.gui("α_s (Eq. 3 safety weight)")
    assert s2["props"]["disabled"] is False
    operator.send({"type": "GuiUpdateMessage", "uuid": s2["uuid"], "updates": {"value": 0.25}})
    wait_until(lambda: session.settings()["alpha_s"] == 0.25, timeout=10, what="the operator's change")
    # The visitor may unlock with the token typed into the page: it gets an operator's controls.
    visitor.send({"type": "GuiUpdateMessage", "uuid": box["uuid"], "updates": {"value": "sesame"}})
    unlocked = visitor.gui("α_s (Eq. 3 safety weight)", disabled=False)
    visitor.send({"type": "GuiUpdateMessage", "uuid": unlocked["uuid"], "updates": {"value": 0.5}})
    wait_until(lambda: session.settings()["alpha_s"] == 0.5, timeout=10, what="the unlocked visitor's change")
    visitor.close()
    operator.close()


def test_a_shared_toggle_shows_in_every_browser_at_once(guarded_viewer, session):
    v = guarded_viewer
    c = RawClient(f"ws://127.0.0.1:{v.port}/")
    try:
        pin = c.gui("Pin the re-scored task")
        assert pin["value"] is False
        time.sleep(2.0)  # past the lab's start (its first agent and episode sync every browser anyway)
        session.set_rescore_pin(True)  # as another browser's click does; no setting or agent changes

        def shown():
            with c._lock:
                return any(m.get("type") == "GuiUpdateMessage" and m.get("uuid") == pin["uuid"]
                           and m["updates"].get("value") is True for m in c.msgs)

        wait_until(shown, timeout=10, what="the pin in the other browser")
    finally:
        c.close()


def test_operator_url_is_a_sign_in_link(guarded_viewer):
    from urllib.parse import parse_qs, urlsplit

    url = urlsplit(guarded_viewer.urls()["operator"])
    assert url.path == "/login" and parse_qs(url.query)["token"] == ["sesame"]
    assert guarded_viewer.urls()["visitor"].endswith(f":{guarded_viewer.port}/")


def test_local_server_needs_no_token(session):
    from lunar_demo.app.viewer import LabViewer

    v = LabViewer(session, port=0)
    try:
        session.start()
        v.start()
        c = RawClient(f"ws://127.0.0.1:{v.port}/")
        assert c.gui("α_s (Eq. 3 safety weight)")["props"]["disabled"] is False
        c.close()
    finally:
        v.close()


def test_publisher_sends_frames_and_panels(guarded_viewer, session):
    v = guarded_viewer
    n = v.scene_updates
    wait_until(lambda: v.scene_updates > n + 10, timeout=10, what="scene updates")
    wait_until(lambda: "r = r_dis" in v.panels.terms.content, timeout=10, what="the reward-terms panel")
    assert "episode" in v.panels.header.content



def test_a_comparison_of_an_earlier_task_is_marked_on_its_card(guarded_viewer, session):
    v = guarded_viewer
    session.set_paused(True)  # small scene1's episodes end every few seconds: hold this one
    session.compare()
    wait_until(lambda: "| this task |" in v.panels.compare_md.content, timeout=60, what="the comparison's table")
    assert "Not the task in view" not in v.panels.compare_md.content
    compared = session.compare_result["episode"]
    assert compared is not None
    session.reset()  # another start and goal
    wait_until(lambda: "Not the task in view" in v.panels.compare_md.content, timeout=10, what="the stale mark")
    text = v.panels.compare_md.content
    assert f"episode {compared}'s task" in text and "| this task |" in text  # the old table stays, marked


def test_the_stale_compare_card_names_both_episodes():
    from lunar_demo.app.compare_card import compare_markdown

    res = {"agents": {"astar": {"label": "A*", "termination": "goal"}}, "paths": {}, "missing": {}, "paper": {},
           "stage": "scene1-small", "mode": "physics", "episode": 3}
    fresh = compare_markdown(res, "idle")
    stale = compare_markdown(res, "stale", episode=5)
    assert "Not the task in view" not in fresh
    assert stale.endswith(fresh) and "episode 3's task" in stale and "(episode 5)" in stale
    assert "earlier task" in compare_markdown({**res, "episode": None}, "stale")

# ----------------------------------------------------------------------------- training
def _hanging_worker(spec, queue, stop_event) -> None:
    time.sleep(600)  # ignores Stop: the manager must terminate it


def _dying_worker(spec, queue, stop_event) -> None:
    os._exit(3)  # no report at all


def test_a_worker_that_dies_is_reported(tmp_path):
    tr = TrainingManager(tmp_path, worker=_dying_worker)
    tr.start("ppo", "fast", 1000, ["scene1"])
    wait_until(lambda: tr.status.state == "error", timeout=60, what="the death to be noticed")
    assert "exit code 3" in tr.status.error


def test_a_hung_worker_is_terminated_on_stop(tmp_path):
    tr = TrainingManager(tmp_path, worker=_hanging_worker, stop_grace_s=1.0)
    tr.start("ppo", "fast", 1000, ["scene1"])
    time.sleep(1.0)
    assert "stopping" in tr.stop()
    wait_until(lambda: tr.status.state == "stopped", timeout=30, what="termination")
    with pytest.raises(ValueError, match="between"):
        tr.start("ppo", "fast", 1, ["scene1"])


@pytest.mark.slow
def test_training_crash_is_shown_and_a_new_run_trains(guarded_viewer, session):
    """A spec that raises inside the worker: error string in the session and the panel,
    the server still serves, then a real tiny run trains, lists its agent and saves it."""
    v = guarded_viewer
    tr = session.jobs.ensure_trainer()
    tr.start("ppo", "fast", 256, ["no-such-stage"])
    wait_until(lambda: tr.status.state == "error", timeout=120, what="the crash report")
    assert "unknown stage 'no-such-stage'" in tr.status.error
    wait_until(lambda: "training crashed" in v.panels.train_md.content, timeout=10, what="the crash in the panel")
    wait_until(lambda: any("crashed" in m[1] for m in session.messages), timeout=10, what="the crash message")
    with urllib.request.urlopen(f"http://127.0.0.1:{v.port}/", timeout=10) as r:
        assert r.status == 200
    seq = session.frame.seq
    wait_until(lambda: session.frame.seq > seq + 5, what="playback after the crash")
    # A new run starts and finishes (64 steps, one env).
    assert "training train-2-ppo" in session.train("ppo", "fast", 64, n_envs=1)
    wait_until(lambda: tr.status.state in ("done", "error"), timeout=240, what="the tiny run")
    assert tr.status.state == "done", tr.status.error
    assert tr.status.timesteps >= 64 and tr.status.history
    wait_until(lambda: "trained: train-2-ppo" in session.agent_options(), timeout=10, what="the new agent")
    assert (session.runs_dir / "train-2-ppo" / "live" / "agent.json").is_file()  # hot-load snapshots
    session.set_agent("trained: train-2-ppo")
    wait_until(lambda: session.agent_label == "trained: train-2-ppo", timeout=60, what="the policy to drive")
    assert "saving" in session.save_agent("my-first-ppo")
    wait_until(lambda: "saved: my-first-ppo" in session.agent_options(), timeout=20, what="the saved agent")
    assert "already exists" in session.save_agent("my-first-ppo")


@pytest.mark.slow
def test_stop_ends_a_real_run(session):
    tr = session.jobs.ensure_trainer()
    session.train("ppo", "fast", 200_000, n_envs=1)
    wait_until(lambda: tr.status.state == "running" and tr.status.timesteps > 0, timeout=180, what="progress")
    session.stop_training()
    wait_until(lambda: tr.status.state in ("stopped", "done", "error"), timeout=120, what="the stop")
    assert tr.status.state == "stopped", tr.status.message
    assert tr.status.timesteps < 200_000
    assert (tr.run_folder() / "agent.json").is_file()  # a stopped run still saves its policy


def test_elevation_colouring_is_a_second_mesh_shown_instead(guarded_viewer):
    v = guarded_viewer
    assert set(v.scene._terrain) == {"slope"}
    v.set_colouring("elevation")
    wait_until(lambda: "elevation" in v.scene._terrain, timeout=10, what="the elevation mesh")
    assert v.scene._terrain["elevation"].visible and not v.scene._terrain["slope"].visible
    wait_until(lambda: "terrain elevation" in v.panels.legend.content, timeout=10, what="the elevation legend")
    v.set_colouring("slope")
    wait_until(lambda: v.scene._terrain["slope"].visible, timeout=10, what="slope again")


@pytest.mark.skipif(not (Path(__file__).resolve().parents[2] / "shared" / "dem").is_dir(), reason="no ../shared/dem")
def test_a_loaded_dem_is_a_stage(tmp_path):
    from lunar_demo.app.session import DEM_STAGE
    from lunar_demo.app.serve import _stage_dem
    from lunar_env.dem import read_dem

    tif = Path(__file__).resolve().parents[2] / "shared" / "dem" / "Shoemaker_final_adj_5mpp_surf_1k.tif"
    s = LabSession(stage=DEM_STAGE, agent="astar", mode="kinematic", dem=_stage_dem(read_dem(tif), 0),
                   runs_dir=tmp_path / "runs")
    try:
        assert DEM_STAGE in s.stages
        assert "real DEM" in s.heightmap.provenance.describe()
        assert min(s.heightmap.size_m) >= 1000.0 and s.heightmap.cell == 0.5
        assert s.env.cfg.goal_distance_m == 200.0
        assert "switching" in s.set_stage("scene1")
        s.playback.tick()
        assert "real DEM" not in s.heightmap.provenance.describe()
    finally:
        s.close()


def test_a_foreign_web_page_is_only_a_visitor_of_a_local_lab(session):
    """Any website open in the lecturer's browser could script a websocket to 127.0.0.1."""
    import msgspec
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    from lunar_demo.app.viewer import LabViewer

    v = LabViewer(session, port=0)
    try:
        session.start()
        v.start()
        ws = connect(f"ws://127.0.0.1:{v.port}/", subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                     origin="http://evil.example")
        def drain() -> None:  # read the server's messages until the socket closes
            with contextlib.suppress(ConnectionClosed):
                while True:
                    ws.recv()

        threading.Thread(target=drain, daemon=True).start()
        ws.send(msgspec.msgpack.encode({"type": "ViewerCameraMessage", "wxyz": [1, 0, 0, 0], "position": [0, 0, 5],
                                        "fov": 1.0, "near": 0.01, "far": 1000.0, "image_height": 600,
                                        "image_width": 800, "look_at": [0, 0, 0], "up_direction": [0, 0, 1]}))
        wait_until(lambda: v.clients, timeout=10, what="the connection")
        assert not v.access.is_operator(next(iter(v.clients)))
        ws.close()
    finally:
        v.close()


def test_the_lab_starts_with_an_agent_only_where_its_evaluation_succeeded(tmp_path):
    # A newcomer watches a shipped agent only where its evaluation there reached 90 % (scene1's
    # at >= 99 %; scene2's best since session 15), else A*; of several, the best evaluated.
    from lunar_demo.app.catalog import ASTAR, INITIAL_AGENT_MIN_SUCCESS, eval_success

    s1 = LabSession(stage="scene1", small=True, mode="kinematic", runs_dir=tmp_path / "a")
    s2 = LabSession(stage="scene2", small=True, mode="kinematic", runs_dir=tmp_path / "b")
    try:
        label = s1.initial_agent
        assert label.startswith("shipped: ")
        assert eval_success(s1.catalog.folder(label), "scene1") >= INITIAL_AGENT_MIN_SUCCESS
        scene2_agents = [f for f in list_agents(shipped_agents_dir()).values()
                         if "scene2" in (json.loads((f / "agent.json").read_text()).get("stages") or [])]
        good = {f"shipped: {f.name}" for f in scene2_agents if eval_success(f, "scene2") >= INITIAL_AGENT_MIN_SUCCESS}
        assert s2.initial_agent in good if good else s2.initial_agent == ASTAR
        if good:  # the best evaluated there (all of scene2's are PPO)
            best = max(eval_success(s2.catalog.folder(g), "scene2") for g in good)
            assert eval_success(s2.catalog.folder(s2.initial_agent), "scene2") == best
    finally:
        for s in (s1, s2):
            s.close()


def test_controls_come_from_the_table_unclamped_and_restore_the_papers_values(guarded_viewer, session):
    """One range everywhere (issue 13): a value the table allows is shown as it is, never clamped."""
    from lunar_env.settings import get

    assert "next reset" in session.configure("alpha_s", 3.0)
    operator = RawClient(f"ws://127.0.0.1:{guarded_viewer.port}/?token=sesame")
    slider = operator.gui("α_s (Eq. 3 safety weight)")
    spec = get("reward.alpha_s")
    assert (slider["props"]["min"], slider["props"]["max"], slider["props"]["step"]) == (spec.lo, spec.hi, spec.step)
    assert slider["value"] == 3.0
    operator.gui("Restore the paper's values")
    msg = session.restore_paper()
    assert "alpha_s = 1" in msg
    assert session.settings()["alpha_s"] == 1.0 and session.settings()["slip_a"] == 0.07
    assert session.restore_paper() == "the settings already are the paper's"
    operator.close()


# ----------------------------------------------------------------------------- chase camera
def test_the_shared_chase_view_equals_visers_own_setters():
    """app/chase.py copies the first follower's orientation to the others instead of having viser
    recompute it per browser; each copied camera must end as viser's setters would leave it, with
    the same position and look-at reaching its browser, and a browser with another up direction
    goes through the setters."""
    from lunar_demo.app.chase import _set_public, chase_pose, point_cameras

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    raws = []
    try:
        for n in range(4):
            raws.append(RawClient(f"ws://127.0.0.1:{server.get_port()}/"))
            wait_until(lambda: len(server.get_clients()) == n + 1, timeout=20, what=f"browser {n + 1}")
        time.sleep(0.5)  # each browser's camera report
        clients = [server.get_clients()[k] for k in sorted(server.get_clients())]
        for c in clients:
            c.camera.up_direction = (0.0, 0.0, 1.0)
        clients[3].camera.up_direction = (0.0, 1.0, 0.0)  # another up: viser's setters
        pos, look = chase_pose((3.0, -2.0, 0.4), 0.7)
        assert point_cameras([c.camera for c in clients[:2]] + [clients[3].camera], pos, look) == 1
        _set_public(clients[2].camera, pos, look)  # the reference: viser's setters alone
        ref = clients[2].camera
        for c in clients[:2]:
            assert np.allclose(c.camera.position, ref.position) and np.allclose(c.camera.look_at, ref.look_at)
            assert np.allclose(c.camera.wxyz, ref.wxyz)
        assert np.allclose(clients[3].camera.look_at, look) and not np.allclose(clients[3].camera.wxyz, ref.wxyz)

        def last(raw, kind):
            with raw._lock:
                return next(m for m in reversed(raw.msgs) if m.get("type") == kind)

        for kind, field in (("SetCameraPositionMessage", "position"), ("SetCameraLookAtMessage", "look_at")):
            wait_until(lambda: all(any(m.get("type") == kind for m in r.msgs) for r in raws), timeout=10,
                       what=kind)
            for r in raws:
                assert np.allclose(last(r, kind)[field], last(raws[2], kind)[field]), (kind, r)
        # An unmoved camera is sent nothing, as viser's setters send nothing.
        before = len(raws[1].msgs)
        assert point_cameras([c.camera for c in clients[:2]], pos, look) == 1
        time.sleep(0.5)
        assert not [m for m in raws[1].msgs[before:] if m.get("type", "").startswith("SetCamera")]
        # A browser that fails (it left) is skipped and the others still move.
        pos2, look2 = chase_pose((4.0, -2.0, 0.4), 0.9)
        assert point_cameras([object(), clients[0].camera, clients[1].camera], pos2, look2) == 1
        assert np.allclose(clients[1].camera.position, pos2) and np.allclose(clients[1].camera.look_at, look2)
        assert np.allclose(clients[1].camera.wxyz, clients[0].camera.wxyz)
    finally:
        for r in raws:
            r.close()
        server.stop()
