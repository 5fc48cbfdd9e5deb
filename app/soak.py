"""``lunar-demo soak``: the lab left running, watched for leaks and errors.

It starts ``lunar-demo serve`` as a separate process (an agent driving episode after
episode), keeps a websocket client connected that speaks viser's protocol (it reconnects
every ``reconnect_every_s``, so per-browser controls are made and removed too), and
every ``every_s`` prints the server's resident memory, the episodes finished, the rover
updates per second the client received and the errors so far.

It fails (the CLI exits 1) when the server's RSS grows more than ``max_growth`` (10 %)
over its value after the first minute (after half the run for runs under two minutes),
when any ERROR line or traceback appears in the server's log, when the client stops
receiving rover updates, or when the server does not stop cleanly on SIGINT.
"""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Optional

from .serve_bench import memory

_EPISODE = re.compile(r" INFO episode \d+ \(")
_ERROR = re.compile(r" ERROR |Traceback \(most recent call last\)|^(\w*Error|error): ")


def run(minutes: float = 60.0, stage: str = "scene1", agent: str = "auto", mode: str = "physics",
        small: bool = False, port: int = 8095, every_s: Optional[float] = None, reconnect_every_s: float = 300.0,
        max_growth: float = 0.10, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Soak the lab for ``minutes``; returns the samples and the verdict (``ok``, ``failures``)."""
    from .browser import ProtocolClient

    total_s = float(minutes) * 60.0
    every_s = float(every_s) if every_s else min(30.0, max(2.0, total_s / 12.0))
    baseline_at = 60.0 if total_s >= 120.0 else total_s / 2.0
    runs = Path(tempfile.mkdtemp(prefix="soak-runs-"))
    cmd = [sys.executable, "-m", "lunar_demo.app.cli", "serve", "--port", str(port), "--runs-dir", str(runs), "--agent", agent,
           "--stage", stage, "--mode", mode] + (["--small"] if small else [])
    res: dict[str, Any] = {"command": "lunar-demo " + " ".join(cmd[3:]), "minutes": float(minutes),
                           "baseline_at_s": baseline_at, "max_growth": max_growth, "samples": [], "errors": [],
                           "failures": []}
    log(f"soak: {res['command']} for {minutes:g} min; RSS baseline at {baseline_at:.0f} s, "
        f"limit +{100 * max_growth:.0f} %")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, bufsize=1,
                            cwd=str(Path(__file__).resolve().parents[1]))
    episodes = [0]
    errors: list[str] = res["errors"]

    def read_log() -> None:
        for line in proc.stderr:
            if _EPISODE.search(line):
                episodes[0] += 1
            elif _ERROR.search(line):
                errors.append(line.rstrip())

    threading.Thread(target=read_log, daemon=True).start()
    client: Optional[ProtocolClient] = None
    try:
        url = _served_url(proc)
        if url is None:
            proc.wait(30)
            time.sleep(0.2)  # the log reader's last lines
            res["failures"].append(f"serve exited with {proc.returncode} without serving")
            return _verdict(res, proc, episodes[0], runs)
        ws_url = url.replace("http://", "ws://")
        client = _connect(ws_url)
        t0 = last_conn = last_sample = time.monotonic()
        base: Optional[float] = None
        n_frames = 0
        k = 0
        while True:
            k += 1
            due = min(t0 + k * every_s, t0 + total_s)
            time.sleep(max(0.0, due - time.monotonic()))
            now = time.monotonic()
            t = now - t0
            rss = memory(proc.pid)["serve_mb"]
            with client.traffic.lock:
                n = sum(1 for f in client.traffic.frames if f[2])  # frames that moved the rover
            updates = (n - n_frames) / max(now - last_sample, 1e-6)
            n_frames, last_sample = n, now
            if base is None and t >= baseline_at - 1e-6:
                base = rss
            _record(res, log, t, rss, base, episodes[0], updates)
            if proc.poll() is not None:
                res["failures"].append(f"serve exited with {proc.returncode} at t={t:.0f} s")
                break
            if updates <= 0.0 and k > 1:  # the first interval may go to loading the agent
                res["failures"].append(f"the client received no rover updates in the {every_s:g} s before "
                                       f"t={t:.0f} s")
            if t >= total_s - 1e-6:
                break
            if now - last_conn >= reconnect_every_s:
                client.close()
                client = _connect(ws_url)
                last_conn, n_frames = now, 0
        _check_growth(res, base, baseline_at, max_growth)
    finally:
        if client is not None:
            client.close()
        _stop(proc, res)
    if proc.returncode not in (0, None) and not any("exited" in f for f in res["failures"]):
        res["failures"].append(f"serve exited with {proc.returncode} after SIGINT")
    time.sleep(0.2)  # the log reader's last lines
    return _verdict(res, proc, episodes[0], runs)


def _connect(ws_url: str):
    """A websocket client that counts frames only: an hour of GUI messages is not the server's memory."""
    from .browser import ProtocolClient

    c = ProtocolClient(ws_url)
    c.traffic.keep = False
    return c


def _record(res: dict[str, Any], log: Callable[[str], None], t: float, rss: float, base: Optional[float],
            episodes: int, updates: float) -> None:
    """One sample: kept in the result and printed as one line."""
    n_err = len(res["errors"])
    res["samples"].append({"t_s": round(t, 1), "rss_mb": round(rss, 1), "episodes": episodes,
                           "updates_per_s": round(updates, 1), "errors": n_err})
    growth = f"  ({100 * (rss / base - 1):+.1f} % of {base:.0f} MB)" if base else ""
    log(f"soak: t={t:6.0f} s  RSS {rss:7.1f} MB{growth}  episodes {episodes:4d}  "
        f"rover updates {updates:5.1f}/s  errors {n_err}")


def _served_url(proc) -> Optional[str]:
    """The URL ``serve`` prints once it is ready, or None when it exits first."""
    for line in proc.stdout:
        m = re.search(r"(http://\S+)", line)
        if m and "open " in line:
            return m.group(1)
    return None


def _check_growth(res: dict[str, Any], base: Optional[float], baseline_at: float, max_growth: float) -> None:
    """RSS after the baseline moment against the baseline: a failure past ``max_growth``."""
    res["rss_baseline_mb"] = base
    after = [s["rss_mb"] for s in res["samples"] if base is not None and s["t_s"] >= baseline_at]
    res["rss_max_after_baseline_mb"] = max(after) if after else None
    if base and after and max(after) > base * (1.0 + max_growth):
        res["failures"].append(f"RSS grew {100 * (max(after) / base - 1):.1f} % after {baseline_at:.0f} s "
                               f"({base:.0f} → {max(after):.0f} MB; limit {100 * max_growth:.0f} %)")


def _stop(proc, res: dict[str, Any]) -> None:
    """Ctrl-C to the server, as a user would; a failure if it does not stop within 30 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            res["failures"].append("serve did not stop within 30 s of SIGINT")


def _verdict(res: dict[str, Any], proc, episodes: int, runs: Path) -> dict[str, Any]:
    res["episodes"] = episodes
    errors = res["errors"]
    if errors:
        res["failures"].append(f"{len(errors)} error line(s) in the server's log, first: {errors[0][:200]}")
    res["ok"] = not res["failures"]
    res["runs_dir"] = str(runs)
    res.setdefault("rss_baseline_mb", None)
    res.setdefault("rss_max_after_baseline_mb", None)
    return res


def format_report(res: dict[str, Any]) -> str:
    s = res["samples"]
    lines = [f"soak: {res['minutes']:g} min of {res['command']}",
             f"  episodes completed   {res['episodes']}",
             f"  RSS                  {s[0]['rss_mb']:.0f} MB at {s[0]['t_s']:.0f} s, baseline "
             f"{res['rss_baseline_mb'] or float('nan'):.0f} MB at {res['baseline_at_s']:.0f} s, max after it "
             f"{res['rss_max_after_baseline_mb'] or float('nan'):.0f} MB, end {s[-1]['rss_mb']:.0f} MB" if s
             else "  RSS                  no samples",
             f"  rover updates        {min(x['updates_per_s'] for x in s):.1f}-{max(x['updates_per_s'] for x in s):.1f}/s"
             if s else "",
             f"  errors logged        {len(res['errors'])}",
             "  PASSED" if res["ok"] else "  FAILED: " + "; ".join(res["failures"])]
    return "\n".join(ln for ln in lines if ln)
