"""``lunar-demo serve``: start the browser lab, print where to open it, run until Ctrl-C.

Reads a ``--dem`` and makes it rover-scale, makes the :class:`app.session.LabSession`
(refusing a corrupt ``--agent`` before anything serves), the :class:`app.viewer.LabViewer`,
and logs to stderr and ``<runs>/serve.log``. See :mod:`app.viewer` for the threads and
:mod:`app.access` for who may change what.
"""

from __future__ import annotations

import logging
import math
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Optional

from .session import DEM_STAGE, LabSession
from .viewer import LabViewer

log = logging.getLogger("lunar_demo.serve")


def serve(
    stage: Optional[str] = None,
    agent: str = "auto",
    dem: Optional[Path] = None,
    port: int = 8080,
    host: Optional[str] = None,
    runs_dir: Optional[Path] = None,
    mode: str = "physics",
    small: bool = False,
    seed: int = 0,
    token: Optional[str] = None,
    out=sys.stdout,
    ready: Optional[Callable[[LabViewer], None]] = None,
    stop: Optional[threading.Event] = None,
) -> None:
    """Run the browser lab until Ctrl-C (or ``stop`` is set): see the module docstring.

    Args:
        stage: starting stage (default scene2, or the loaded DEM when ``dem`` is given).
        agent: "auto", "astar", "random", "teleop", a shipped agent's name or an agent folder.
        dem: a real DEM file to offer as the "loaded DEM" stage.
        port: TCP port (the next free one if taken; 0 for any).
        host: bind address; None binds 127.0.0.1 with every local browser an operator,
            anything given requires the operator token for changes.
        runs_dir: where training runs and saved agents go (default ``runs/serve-<time>``).
        mode: dynamics of the playback ("physics" or "kinematic").
        small: use the stages' small variants.
        seed: first episode seed.
        token: the operator token (random when None).
        out: where the URLs are printed.
        ready: called with the viewer once it serves (tests).
        stop: an event that ends the server when set (tests).
    """
    t0 = time.perf_counter()
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C must stop the lab. Started in the background of a non-interactive shell
        # (`lunar-demo serve &` in a script) the process inherits SIGINT ignored, and
        # Python then keeps SIG_IGN instead of installing its handler (as train does).
        signal.signal(signal.SIGINT, signal.default_int_handler)
    runs_dir = Path(runs_dir) if runs_dir is not None else Path("runs") / f"serve-{time.strftime('%Y%m%d-%H%M%S')}"
    _setup_logging()
    session = _make_session(stage, agent, dem, runs_dir, mode, small, seed)
    file_log = _log_to_file(runs_dir)  # only once the input proved good: a typo leaves no empty run folder behind
    try:
        viewer = LabViewer(session, host=host or "127.0.0.1", port=port, token_required=host is not None, token=token)
    except BaseException:
        session.close()
        logging.getLogger("lunar_demo").removeHandler(file_log)
        raise
    session.start()
    viewer.start()
    out.write("\n".join(_banner(session, viewer, runs_dir, time.perf_counter() - t0)) + "\n")
    out.flush()
    log.info("serving %s on %s:%s", session.stage_label(), viewer.host, viewer.port)
    if ready is not None:
        ready(viewer)
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        while not stop.wait(0.5):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        out.write("lunar-demo lab: stopping…\n")
        out.flush()
        session.close()
        viewer.close()
        logging.getLogger("lunar_demo").removeHandler(file_log)
        file_log.close()


def _make_session(stage: Optional[str], agent: str, dem: Optional[Path], runs_dir: Path, mode: str, small: bool,
                  seed: int) -> LabSession:
    """The session, its DEM read and its named agent loaded (a corrupt one refuses the start)."""
    dem_hm = None
    if dem is not None:
        from lunar_env.dem import read_dem

        dem_hm = read_dem(dem)
    if stage is None:
        stage = DEM_STAGE if dem_hm is not None else "scene2"
    if dem_hm is not None:
        dem_hm = _stage_dem(dem_hm, seed)
    session = LabSession(stage=stage, agent=agent, mode=mode, small=small, dem=dem_hm, runs_dir=runs_dir, seed=seed)
    if agent in _BUILTIN_START_AGENTS:
        return session
    # An agent the user named must drive: a corrupt one refuses the start (as eval does),
    # rather than a lab in which nothing ever moves.
    try:
        session.preload_agent()
    except BaseException as exc:
        session.close()
        from lunar_demo.agents.store import AgentError

        if isinstance(exc, AgentError):
            raise AgentError(f"--agent {agent}: {exc}. The lab did not start: pick another agent "
                             "(auto, astar, a shipped name) or retrain or restore this one.") from None
        raise
    return session


def _banner(session: LabSession, viewer: LabViewer, runs_dir: Path, t_ready: float) -> list[str]:
    """What ``lunar-demo serve`` prints once it serves: the stage, the URLs, the token."""
    urls = viewer.urls()
    lines = [f"lunar-demo lab: {session.stage_label()}, {session.heightmap.provenance.describe()}",
             f"  ready in {t_ready:.1f} s; training runs and saved agents go to {runs_dir}"]
    if viewer.access.required:
        lines += [f"  operator (may change settings, train, save): {urls['operator']}"]
        if "operator_remote" in urls:
            lines += [f"  operator from another machine:               {urls['operator_remote']}"]
        lines += [f"  visitors (watch only):                       {urls['visitor']}",
                  f"  operator token: {viewer.access.token}  (or paste it into 'Operator token' in the page)"]
        if viewer.access.login_served:
            lines += ["  the operator URL signs a browser in (an HttpOnly cookie, good for 12 h or until the lab "
                      "stops), then shows the plain address: the token stays off a projected screen"]
        else:
            lines += ["  the lab could not add its sign-in page (see the log): open the address above and paste "
                      "the token"]
    else:
        lines += [f"  open {urls['operator']}  (local only: every browser on this machine is the operator; "
                  "use --host 0.0.0.0 for a classroom)"]
    return lines + ["  Ctrl-C stops the server."]


_BUILTIN_START_AGENTS = ("auto", "astar", "random", "teleop", "keyboard")


def _stage_dem(dem, seed: int):
    """A read DEM made rover-scale as scene3 does: ≤ 1 km, 0.5 m cells, procedural detail on a coarse DEM."""
    import dataclasses

    from lunar_demo.curricula import load_stage
    from lunar_env.procedural import add_detail
    from lunar_env.stage_map import dem_to_stage

    t = load_stage("scene3").terrain
    side = math.floor(min(dem.size_m))
    t = dataclasses.replace(t, size_m=float(min(t.size_m, side)), cell_m=max(min(t.cell_m, dem.cell), 0.25),
                            dem_add_detail=dem.cell > 1.0)
    return dem_to_stage(dem, t, seed, add_detail if t.dem_add_detail else None)


_LOG_FORMAT = logging.Formatter("%(asctime)s %(levelname)s %(message)s", "%H:%M:%S")


def _setup_logging() -> None:
    """Log to stderr (once per process)."""
    lg = logging.getLogger("lunar_demo")
    lg.setLevel(logging.INFO)
    if not any(getattr(h, "_lunar_demo", False) for h in lg.handlers):
        h = logging.StreamHandler(sys.stderr)
        h.setFormatter(_LOG_FORMAT)
        h._lunar_demo = True  # type: ignore[attr-defined]
        lg.addHandler(h)


def _log_to_file(runs_dir: Path) -> logging.Handler:
    """Also log to ``<runs_dir>/serve.log`` (training crashes keep their traceback there)."""
    runs_dir.mkdir(parents=True, exist_ok=True)
    fh = logging.FileHandler(runs_dir / "serve.log")
    fh.setFormatter(_LOG_FORMAT)
    logging.getLogger("lunar_demo").addHandler(fh)
    return fh
