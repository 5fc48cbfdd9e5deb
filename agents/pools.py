"""Where a sweep's trials run: :class:`LocalPool` (a fresh local process per trial) or
:class:`RayPool` (a Ray task per trial). Both take plain jobs and hand back
``(number, ok, payload)`` as trials end; the driver in :mod:`lunar_demo.agents.sweep` is
the only one that talks to the study."""

from __future__ import annotations

import os
import signal
import socket
from typing import Any, Callable, Optional

from .sweep_spec import SweepError

_PRELOAD = ["torch", "stable_baselines3", "lunar_demo.agents.train", "lunar_demo.agents.evaluate", "lunar_env.env"]


def _local_entry(fn: Callable[[dict], dict], job: dict[str, Any], conn) -> None:
    """A local trial process: its own process group (the driver stops the whole trial,
    vec-env workers included; the terminal's Ctrl-C reaches only the driver)."""
    os.setsid()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    try:
        conn.send(("ok", fn(job)))
    except BaseException as exc:  # noqa: BLE001 - reported to the driver, which marks the trial failed
        conn.send(("error", f"{type(exc).__name__}: {exc}"))
    finally:
        conn.close()


class LocalPool:
    """Each trial a fresh process forked from a forkserver that has the stack imported
    (a clean process per trial at a fraction of a second, not an interpreter start)."""

    def __init__(self, fn: Callable[[dict], dict]) -> None:
        import multiprocessing as mp

        self.fn = fn
        self.ctx = mp.get_context("forkserver")
        self.ctx.set_forkserver_preload(_PRELOAD)  # ignored if this process's forkserver already runs
        self.procs: dict[int, tuple[Any, Any]] = {}

    def submit(self, job: dict[str, Any]) -> None:
        recv, send = self.ctx.Pipe(duplex=False)
        p = self.ctx.Process(target=_local_entry, args=(self.fn, job, send), daemon=False)
        p.start()
        send.close()
        self.procs[job["number"]] = (p, recv)

    def wait(self, timeout: float) -> list[tuple[int, bool, Any]]:
        from multiprocessing.connection import wait

        if not self.procs:
            return []
        ready = wait([r for _, r in self.procs.values()] + [p.sentinel for p, _ in self.procs.values()], timeout)
        done = []
        for number, (p, recv) in list(self.procs.items()):
            if recv not in ready and p.sentinel not in ready:
                continue
            try:
                status, payload = recv.recv()
            except (EOFError, OSError):
                p.join(5)
                status, payload = "error", f"the trial process died (exit code {p.exitcode})"
            p.join(10)
            recv.close()
            del self.procs[number]
            done.append((number, status == "ok", payload))
        return done

    def cancel_all(self) -> None:
        for p, recv in self.procs.values():
            try:
                os.killpg(p.pid, signal.SIGKILL)  # the trial and the env workers it started
            except (ProcessLookupError, PermissionError):
                p.kill()
        for p, recv in self.procs.values():
            p.join(10)
            recv.close()
        self.procs.clear()

    def close(self) -> None:
        self.cancel_all()


def check_ray_address(address: str, timeout: float = 5.0) -> None:
    """Fail fast, with the fix, when a ``host:port`` (or ``ray://host:port``) is not reachable."""
    if address in ("", "auto", "local"):
        return
    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise SweepError(f"--ray-address {address!r} must look like HOST:PORT (the head node's GCS port, e.g. "
                         "10.0.0.5:6379), ray://HOST:10001, or auto")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise SweepError(f"--ray-address {address}: cannot reach it ({exc.strerror or exc}); start the cluster "
                         "with `ray start --head` on that machine, check the address and firewall, or leave "
                         "--ray-address out to run on a local Ray") from None


class RayPool:
    """Each trial a Ray task asking for as many CPUs as it runs envs (``max_retries=0``:
    a failed trial is Optuna's to retry, on the next run)."""

    def __init__(self, fn: Callable[[dict], dict], cpus: int, address: str = "", local_cpus: Optional[int] = None) -> None:
        import ray

        check_ray_address(address)
        self.ray = ray
        self.started = False
        if not ray.is_initialized():
            kw: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": "ERROR"}
            try:
                if address:
                    ray.init(address=address, **kw)
                else:
                    ray.init(num_cpus=local_cpus, **kw)
            except (ConnectionError, TimeoutError, RuntimeError, ValueError) as exc:
                raise SweepError(f"--backend ray: could not connect to Ray at {address or 'a new local instance'}: "
                                 f"{str(exc).splitlines()[0] if str(exc) else type(exc).__name__}") from None
            self.started = True
        self.task = ray.remote(num_cpus=cpus, max_retries=0)(fn)
        self.refs: dict[Any, int] = {}

    def capacity(self, cpus: int) -> int:
        return max(1, int(self.ray.cluster_resources().get("CPU", 1) // max(1, cpus)))

    def submit(self, job: dict[str, Any]) -> None:
        self.refs[self.task.remote(job)] = job["number"]

    def wait(self, timeout: float) -> list[tuple[int, bool, Any]]:
        if not self.refs:
            return []
        ready, _ = self.ray.wait(list(self.refs), num_returns=1, timeout=timeout)
        done = []
        for ref in ready:
            number = self.refs.pop(ref)
            try:
                done.append((number, True, self.ray.get(ref)))
            except Exception as exc:  # noqa: BLE001 - RayTaskError and friends: the trial failed
                lines = [ln for ln in str(exc).strip().splitlines() if ln.strip()]
                done.append((number, False, lines[-1] if lines else type(exc).__name__))
        return done

    def cancel_all(self) -> None:
        for ref in self.refs:
            try:
                self.ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - already finished
                pass
        self.refs.clear()

    def close(self) -> None:
        self.cancel_all()
        if self.started:
            self.ray.shutdown()
