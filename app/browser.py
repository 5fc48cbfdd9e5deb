"""Driving the lab in a real headless browser (Playwright + Chromium): tests and ``serve-bench``.

One place for the browser flags, for finding viser's controls by their labels, for
reading the websocket traffic a page receives, and for checking what the 3D canvas
shows. Chromium renders WebGL through SwiftShader here (1-3 fps, ~1 GB), so callers
keep sessions few and short.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, Optional

import numpy as np

CHROMIUM = os.environ.get("LUNAR_DEMO_CHROMIUM", "/usr/bin/chromium")
FLAGS = [
    "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
]


def unavailable() -> Optional[str]:
    """Why a browser cannot be driven here, or None when it can."""
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install 'lunar-demo[test]')"
    if not (os.path.isfile(CHROMIUM) or shutil.which(CHROMIUM)):
        return f"no Chromium at {CHROMIUM} (apt install chromium, or set LUNAR_DEMO_CHROMIUM)"
    return None


@dataclass
class ServedLab:
    """A ``lunar-demo serve`` child process and the URLs it printed."""

    proc: subprocess.Popen
    operator: str
    visitor: str
    token: Optional[str]
    runs: Path


@contextlib.contextmanager
def served_lab(args: list[str], runs: Path, cwd: Optional[Path] = None, timeout: float = 90.0) -> Iterator[ServedLab]:
    """``lunar-demo serve ARGS --runs-dir RUNS`` until its operator and visitors' URLs (and,
    with ``--host``, its token) are printed; at the end SIGINT and a clean exit (exit 0
    within 120 s: CI shares two cores), killed otherwise. Its stderr goes to RUNS/stderr.log."""
    cmd = [sys.executable, "-m", "lunar_demo.app.cli", "serve", *args, "--runs-dir", str(runs)]
    want = {"operator", "visitor"} | ({"token"} if "--host" in args else set())
    with open(runs / "stderr.log", "w") as err:
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=err, text=True, bufsize=1)
    got: dict[str, str] = {}
    t_end = time.monotonic() + timeout
    try:
        for line in proc.stdout:
            if "operator (" in line:
                got["operator"] = re.search(r"(http://\S+)", line).group(1)
            elif "visitors" in line:
                got["visitor"] = re.search(r"(http://\S+)", line).group(1)
            elif "operator token:" in line:
                got["token"] = line.split("operator token:")[1].split()[0]
            if want <= set(got) or time.monotonic() > t_end:
                break
        if not want <= set(got):
            raise RuntimeError(f"serve did not print its URLs ({', '.join(sorted(want - set(got)))} missing); "
                               f"see {runs / 'stderr.log'}")
        yield ServedLab(proc, got["operator"], got["visitor"], got.get("token"), runs)
        proc.send_signal(signal.SIGINT)
        code = proc.wait(120)
        if code != 0:
            raise RuntimeError(f"serve exited with {code} after SIGINT; see {runs / 'stderr.log'}")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def launch(playwright):
    return playwright.chromium.launch(executable_path=CHROMIUM, args=FLAGS, headless=True)


@dataclass
class Traffic:
    """Websocket frames a client received: times, sizes, whether each moved the rover.

    Also when the terrain mesh and the first rover pose arrived (the scene is delivered;
    what the browser then takes to draw it is its own business).
    """

    t0: float = field(default_factory=time.monotonic)
    frames: list[tuple[float, int, bool]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)
    terrain_at: Optional[float] = None
    rover_at: Optional[float] = None
    keep: bool = False  # keep decoded messages (the protocol client looks up GUI elements)
    messages: list[dict[str, Any]] = field(default_factory=list)

    def add(self, payload: Any) -> None:
        data = payload if isinstance(payload, (bytes, bytearray)) else str(payload).encode()
        now = time.monotonic()
        msgs = decode_frame(bytes(data))
        rover = any(m.get("name") == "/rover" and "Position" in str(m.get("type", "")) for m in msgs)
        with self.lock:
            self.frames.append((now, len(data), rover))
            if self.terrain_at is None and any(str(m.get("name", "")).startswith("/terrain/") for m in msgs):
                self.terrain_at = now
            if self.rover_at is None and rover:
                self.rover_at = now
            if self.keep:
                self.messages.extend(m for m in msgs if str(m.get("type", "")).startswith("Gui"))

    def scene_delivered_at(self) -> Optional[float]:
        return max(self.terrain_at, self.rover_at) if self.terrain_at and self.rover_at else None

    def rates(self, since: float, until: Optional[float] = None) -> dict[str, float]:
        """Rover-pose updates per second, frames per second and bytes per second in [since, until]."""
        until = until or time.monotonic()
        with self.lock:
            fr = [f for f in self.frames if since <= f[0] <= until]
        dt = max(until - since, 1e-9)
        return {"scene_updates_per_s": sum(1 for f in fr if f[2]) / dt, "frames_per_s": len(fr) / dt,
                "bytes_per_s": sum(f[1] for f in fr) / dt, "seconds": dt}


def decode_frame(data: bytes) -> list[dict[str, Any]]:
    """The messages of one server→browser viser frame (8-byte sizes, zstd msgpack, raw buffers).

    Binary arrays stay as placeholders; names, types and small props are readable.
    """
    try:
        import msgspec
        import zstandard

        n = int.from_bytes(data[0:8], "little")
        c = int.from_bytes(data[8:16], "little")
        inner = zstandard.ZstdDecompressor().decompress(data[16 : 16 + c], max_output_size=n)
        msgs = msgspec.msgpack.decode(inner).get("messages", ())
    except Exception:  # noqa: BLE001 - not a viser frame
        return []
    return [m for m in msgs if isinstance(m, dict)]


class ProtocolClient:
    """A client that speaks viser's websocket protocol without drawing anything.

    What a browser on a machine with a GPU receives, minus the software-rendering load
    headless Chromium puts on this machine; ``serve-bench --client websocket``.
    """

    def __init__(self, url: str, origin: Optional[str] = None) -> None:
        import msgspec
        import viser
        from websockets.sync.client import connect

        self._encode = msgspec.msgpack.encode
        self.traffic = Traffic(keep=True)
        self.ws = connect(url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None,
                          origin=origin or url.replace("ws://", "http://").split("/?")[0].rstrip("/"))
        self._rx = threading.Thread(target=self._receive, daemon=True)
        self._rx.start()
        self.send({"type": "ViewerCameraMessage", "wxyz": [1, 0, 0, 0], "position": [0, 0, 5], "fov": 1.0,
                   "near": 0.01, "far": 1000.0, "image_height": 800, "image_width": 1280, "look_at": [0, 0, 0],
                   "up_direction": [0, 0, 1]})

    def _receive(self) -> None:
        try:
            while True:
                self.traffic.add(self.ws.recv())
        except Exception:  # noqa: BLE001 - closed
            pass

    def send(self, msg: dict[str, Any]) -> None:
        self.ws.send(self._encode(msg))

    def gui(self, label: str, timeout: float = 30.0) -> dict[str, Any]:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self.traffic.lock:
                for m in reversed(self.traffic.messages):
                    if str(m.get("type", "")).startswith("Gui") and (m.get("props") or {}).get("label") == label:
                        return m
            time.sleep(0.1)
        raise TimeoutError(f"no GUI element {label!r} arrived")

    def set(self, label: str, value: Any) -> None:
        self.send({"type": "GuiUpdateMessage", "uuid": self.gui(label)["uuid"], "updates": {"value": value}})

    def click(self, label: str) -> None:
        self.set(label, True)  # how viser's client reports a button press

    def text_of(self, needle: str) -> str:
        """The latest markdown content that contains ``needle`` ("" if none)."""
        with self.traffic.lock:
            for m in reversed(self.traffic.messages):
                d = {**(m.get("props") or {}), **(m.get("updates") or {})}
                c = d.get("_markdown") or d.get("content")  # markdown travels as "_markdown"
                if isinstance(c, str) and needle in c:
                    return c
        return ""

    def close(self) -> None:
        self.ws.close()


class LabPage:
    """A browser tab on the lab, with helpers that find viser's controls by label."""

    def __init__(self, browser, url: str, width: int = 1280, height: int = 800, traffic: bool = False) -> None:
        self.page = browser.new_page(viewport={"width": width, "height": height})
        self.traffic = Traffic() if traffic else None
        if self.traffic is not None:
            self.page.on("websocket", lambda ws: ws.on("framereceived", self.traffic.add))
        self.page.goto(url)

    # ---------------------------------------------------------------- waiting
    def wait_text(self, text: str, timeout: float = 30.0) -> None:
        self.page.get_by_text(text, exact=False).first.wait_for(timeout=timeout * 1000)

    def pause(self, seconds: float) -> None:
        """Wait while Playwright keeps delivering events (``time.sleep`` would hold them back)."""
        self.page.wait_for_timeout(seconds * 1000)

    def wait_for(self, predicate, timeout: float = 30.0, every: float = 0.5, what: str = "condition"):
        t_end = time.monotonic() + timeout
        while True:
            v = predicate()
            if v:
                return v
            if time.monotonic() > t_end:
                raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
            self.pause(every)

    def panel_text(self) -> str:
        return self.page.inner_text("body")

    def dismiss_notifications(self) -> None:
        for b in self.page.locator("button.mantine-Notification-closeButton, .mantine-Notification-root button").all():
            try:
                b.click(timeout=500)
            except Exception:  # noqa: BLE001 - gone already
                pass

    # ---------------------------------------------------------------- controls
    # Clicks are forced: Playwright's actionability checks wait for animation frames, and
    # a SwiftShader page draws about one a second; callers wait for the server's effect.
    def tab(self, name: str, timeout: float = 60.0) -> None:
        t_end = time.monotonic() + timeout
        tries = 0
        while True:
            tab = self.page.get_by_role("tab", name=name, exact=True)
            forced, tries = tries % 2 == 0, tries + 1
            try:
                # A forced click lands on whatever is on top at the tab's centre (a toast that
                # arrived late), and fails outright while the panel is still laid out off-screen
                # (seen in CI on a fresh 1024×700 visitor page); every other try dispatches the
                # click to the tab element itself, wherever it is.
                tab.click(force=True, timeout=10_000) if forced else tab.dispatch_event("click")
                self.page.get_by_role("tab", name=name, exact=True, selected=True).wait_for(timeout=10_000)
                return
            except Exception:  # noqa: BLE001 - a click lost while the page was busy drawing: again
                if time.monotonic() > t_end:
                    raise

    def open_dropdown(self, label: str) -> None:
        box = self.field(label)
        box.wait_for(state="visible", timeout=30_000)  # e.g. its tab still being drawn
        box.click(force=True)

    def select(self, label: str, option: str) -> None:
        self.open_dropdown(label)
        self.page.get_by_role("option", name=option, exact=True).click(force=True)

    def label(self, label: str):
        return self.page.locator("label").filter(has_text=re.compile("^" + re.escape(label) + "$")).first

    def control(self, label: str):
        """The element a viser label's ``for`` names: an input, or a slider's root."""
        return self.page.locator(f'[id="{self.label(label).get_attribute("for")}"]')

    def field(self, label: str):
        """The text/number/select/checkbox input in a viser control's row (for a slider: its number box).

        Viser rows are a label and the control side by side; a label's ``for`` does not
        always name the input (text inputs get generated ids), the row always holds it.
        """
        row = self.label(label).locator("xpath=ancestor::div[contains(@class, 'mantine-Flex-root')][1]")
        return row.locator("input:not([type=hidden])").first

    def set_number(self, label: str, value: float) -> None:
        """Type into a number input (or a slider's number box) and commit with Tab."""
        box = self.field(label)
        box.fill(str(value))
        box.press("Tab")

    def fill(self, label: str, text: str) -> None:
        """Type into a text box and commit with Enter.

        Viser sends a text box's value as it is typed, so the change may already have
        removed the box (the operator token, once accepted, hides its field): then there
        is nothing left to press Enter in, and that is not a failure.
        """
        from playwright.sync_api import TimeoutError as PlaywrightTimeout

        box = self.field(label)
        box.fill(text)
        try:
            box.press("Enter", timeout=5000)
        except PlaywrightTimeout:
            if self.label(label).is_visible():
                raise

    def click(self, name: str) -> None:
        self.page.get_by_role("button", name=name, exact=True).click(force=True)

    def is_disabled(self, label: str) -> bool:
        return bool(self.field(label).is_disabled())

    # ---------------------------------------------------------------- canvas
    def canvas_rgb(self) -> np.ndarray:
        """The 3D view's pixels (the largest canvas on the page; plots are canvases too)."""
        from PIL import Image

        box = self.page.evaluate("""() => {
            let best = null, area = 0;
            for (const c of document.querySelectorAll('canvas')) {
                const r = c.getBoundingClientRect();
                if (r.width * r.height > area) { area = r.width * r.height; best = r; }
            }
            return best && {x: best.x, y: best.y, width: best.width, height: best.height};
        }""")
        if not box:
            return np.zeros((1, 1, 3), np.uint8)
        png = self.page.screenshot(clip=box)
        return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))

    def screenshot(self, path: str) -> str:
        self.page.screenshot(path=path)
        return path


def canvas_report(rgb: np.ndarray) -> dict[str, float]:
    """What a canvas shows: lit non-background fraction, colour spread, pixels of the rover's magenta beacon."""
    img = rgb.astype(np.int32)
    bg = np.median(img[:8].reshape(-1, 3), axis=0)  # the sky at the top edge
    diff = np.abs(img - bg).sum(axis=-1)
    # Lit terrain: unlike the background and unlit (black) geometry, it has some brightness.
    non_bg = float(((diff > 40) & (img.max(axis=-1) > 70)).mean())
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    rover = int(((r > 170) & (b > 170) & (g < 110)).sum())  # app.scene.BEACON_RGB
    return {"non_background": non_bg, "std": float(img.std()), "rover_pixels": rover}
