"""Helpers for the service tests: request bodies, an in-process executor, live servers."""

from __future__ import annotations

import copy
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from service.app import create_app
from service.server import Server, config
from service.settings import Settings
from worker.engine.methods import DEFAULT
from worker.engine.model.reference import X1, as_request, chain_problem, double_integrator
from worker.execution import QueueFull, Task

ROOT = Path(__file__).resolve().parents[2]

DI = as_request(double_integrator(), X1)
"""The reference double integrator (:mod:`worker.engine.model.reference`) from x1 = (0.1, 0.9), as a request body."""

def di_request(method: str = "chance", **options: Any) -> dict[str, Any]:
    body = copy.deepcopy(DI)
    body["method"] = method
    if options:
        body["options"] = options
    return body


def with_value(body: dict[str, Any], path: tuple[str | int, ...], value: Any) -> dict[str, Any]:
    """A deep copy of ``body`` with the field at ``path`` (keys and indices) set to ``value``."""
    body = copy.deepcopy(body)
    node: Any = body
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return body


N40 = 40
X40 = [-8.5, 8.0] * (N40 // 2)
X40_SLOW = [2.5] * N40    # W* ~ 0.9836 with a nonzero standard error: certification can always use more points
"""n = 40 (docs/method.md, reference problems): the alternating initial state (W* ~ 0.999)."""


def timed_request(seconds: float, x0: list[float] | None = None) -> dict[str, Any]:
    """An FTBU request on the n = 40 chain that keeps certifying until its time limit, ``seconds``."""
    return as_request(chain_problem(N40, 10.0, 8.0), X40_SLOW if x0 is None else x0, method=DEFAULT,
                      options={"time_limit_s": seconds, "tolerance": 1e-5, "max_points": 1 << 20})


class InlineExecutor:
    """An :class:`~worker.execution.pool.Executor` that runs ``outcome(fn, payload)`` at submit time, in-process.

    The default outcome is the real computation; a test passes another to produce a
    given exception (raised from ``submit`` for :class:`QueueFull`, else on the future).
    """

    workers = 1
    capacity = 4

    def __init__(self, outcome: Callable[[Callable[..., Any], Any], Any] | None = None) -> None:
        self.outcome = outcome or (lambda fn, payload: fn(payload))
        self.submitted: list[tuple[Any, float | None]] = []
        self.running = False

    def start(self) -> None:
        self.running = True

    def shutdown(self, grace_s: float = 0.0) -> None:
        self.running = False

    def ready(self) -> bool:
        return self.running

    def in_flight(self) -> int:
        return 0

    def task_pid(self, task_id: str) -> int | None:
        return None

    def submit(self, fn: Callable[..., Any], payload: Any, *, timeout: float | None = None, task_id: str | None = None,
               on_start: Callable[..., Any] | None = None, on_progress: Callable[..., Any] | None = None,
               deadline_s: float | None = None, priority: int = 0) -> Task:
        task = Task(task_id or "inline")
        self.submitted.append((payload, timeout))
        try:
            result = self.outcome(fn, payload)
        except QueueFull:
            raise
        except BaseException as exc:  # delivered like a worker's exception
            task.free()
            task.future.set_exception(exc)
        else:
            task.free()
            task.future.set_result(result)
        return task


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LiveServer:
    """The app under uvicorn in a thread on a loopback port, with a real process pool."""

    def __init__(self, data_dir: Path, **settings: Any) -> None:
        settings.setdefault("workers", 2)
        self.settings = Settings(host="127.0.0.1", port=free_port(), data_dir=data_dir, **settings)
        self.app = create_app(self.settings)
        self.url = f"http://127.0.0.1:{self.settings.port}"
        self.server = Server(config(self.app, self.settings, log_level="warning", lifespan="on"), self.app)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> LiveServer:
        self.thread.start()
        end = time.monotonic() + 120      # two lanes of workers, each importing the engine, on a loaded machine
        while not self.server.started:
            if time.monotonic() > end or not self.thread.is_alive():
                raise RuntimeError("the server did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=60)

    @property
    def jobs(self) -> Any:
        return self.app.state.jobs


class ServerProcess:
    """``python -m service`` in its own process group (so a crash can be simulated with SIGKILL)."""

    def __init__(self, data_dir: Path, *args: str, env: dict[str, str] | None = None) -> None:
        self.env = {**os.environ, **(env or {})}
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.cmd = [sys.executable, "-m", "service", "--port", str(self.port), "--data-dir", str(data_dir), *args]
        self.log = data_dir / f"server-{self.port}.log"
        self.proc: subprocess.Popen[bytes] | None = None

    def __enter__(self) -> ServerProcess:
        self.log.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log, "wb") as out:
            self.proc = subprocess.Popen(self.cmd, cwd=ROOT, env=self.env, stdout=out, stderr=subprocess.STDOUT,
                                         start_new_session=True)
        end = time.monotonic() + 60
        while True:
            try:
                if httpx.get(self.url + "/readyz", timeout=1).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            if self.proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"server did not start:\n{self.log.read_text()}")
            time.sleep(0.1)

    def __exit__(self, *exc: object) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.terminate()

    def crash(self) -> None:
        """SIGKILL the server and everything it started (its process group)."""
        assert self.proc is not None
        os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=30)

    def terminate(self) -> int:
        """SIGTERM: a graceful shutdown; the exit code."""
        assert self.proc is not None
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=60)
        finally:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def big_system(n: int, m: int, horizon: int) -> dict[str, Any]:
    """A random stable-ish n-state, m-input system with box sets (the size of the issue's examples)."""
    rng = np.random.default_rng(0)
    A = 0.9 * np.eye(n) + 0.01 * rng.standard_normal((n, n))
    return {"system": {"A": A.round(4).tolist(), "B": (0.1 * rng.standard_normal((n, m))).round(4).tolist(),
                       "disturbance": {"type": "gaussian", "mean": [0.0] * n, "cov": (0.01 * np.eye(n)).tolist()}},
            "horizon": horizon, "input_set": {"lower": [-1.0] * m, "upper": [1.0] * m},
            "safe_set": {"lower": [-10.0] * n, "upper": [10.0] * n},
            "target_set": {"lower": [-5.0] * n, "upper": [5.0] * n}, "x0": [0.0] * n, "method": DEFAULT}


def healthz_worst(url: str, busy: Callable[[], Any], probes: float = 3.0) -> tuple[float, list[Any]]:
    """Worst /healthz latency (s) while ``busy`` runs three times at once in threads; their results."""
    out: list[Any] = []
    threads = [threading.Thread(target=lambda: out.append(busy())) for _ in range(3)]
    for t in threads:
        t.start()
    worst, end = 0.0, time.monotonic() + probes
    with httpx.Client(base_url=url, timeout=30) as probe:
        while time.monotonic() < end and any(t.is_alive() for t in threads) or worst == 0.0:
            t0 = time.monotonic()
            assert probe.get("/healthz").status_code == 200
            worst = max(worst, time.monotonic() - t0)
            time.sleep(0.05)
    for t in threads:
        t.join()
    return worst, out


class LimitedServer(ServerProcess):
    """``python -m service`` with a low open-file limit (as a small container has)."""

    def __init__(self, data_dir: Path, nofile: int, *args: str, env: dict[str, str] | None = None) -> None:
        super().__init__(data_dir, *args, env=env)
        self.cmd = ["prlimit", f"--nofile={nofile}:{nofile}", *self.cmd]


def wait_for(cond: Callable[[], bool], seconds: float) -> float:
    """Poll ``cond`` every 50 ms until it holds (failing past ``seconds``); the seconds it took."""
    t0 = time.monotonic()
    while not cond():
        assert time.monotonic() - t0 < seconds, "condition not reached"
        time.sleep(0.05)
    return time.monotonic() - t0
