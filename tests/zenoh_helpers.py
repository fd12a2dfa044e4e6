"""Real worker processes and Zenoh sessions on 127.0.0.1 for integration tests.

Every test gets its own free port and namespace; every process started here is ended here, by PID.
"""

from __future__ import annotations

import os
import secrets
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from helpers import batch_of, cube_object, pads
from simworker.transport import free_loopback_endpoint


def unique_namespace() -> str:
    return f"test-{secrets.token_hex(4)}"


class WorkerProcess:
    """``simworker serve`` as a user starts it, in its own process."""

    def __init__(self, endpoint: str, namespace: str, log_dir: Path, *extra: str, procs: int = 1,
                 env: dict | None = None, program: tuple[str, ...] = ("-m", "simworker")):
        """``program``: what the Python interpreter runs (``tests/wrong_worker.py`` for a wrong worker)."""
        self.log_path = Path(log_dir) / f"worker-{secrets.token_hex(3)}.log"
        self._log = open(self.log_path, "w")
        cmd = [sys.executable, *program, "serve", "--connect", endpoint, "--namespace", namespace,
               "--procs", str(procs), *extra]
        env = dict(os.environ, DEEPSIMHO_LOG_LEVEL="INFO", **(env or {}))
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT, env=env)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, sig)

    def stop(self, timeout_s: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.signal(signal.SIGCONT)
            self.signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text()


class RouterProcess:
    """``simworker router`` as an operator starts it (a Zenoh router in its own process), on ``endpoint``;
    ``connect`` joins it to other routers (a mesh). ``start`` again after ``kill``: a restarted router."""

    def __init__(self, endpoint: str, log_dir: Path, *, connect=(), config: Path | None = None):
        self.endpoint, self.connect, self.config = endpoint, list(connect), config
        self.log_path = Path(log_dir) / f"router-{secrets.token_hex(3)}.log"
        self.proc: subprocess.Popen | None = None
        self.start()

    def start(self) -> None:
        cmd = [sys.executable, "-m", "simworker", "router", "--listen", self.endpoint]
        for ep in self.connect:
            cmd += ["--connect", ep]
        if self.config:
            cmd += ["--config", str(self.config)]
        with open(self.log_path, "a") as log:
            self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        wait_until(lambda: "router listening" in self.log_path.read_text() or self.proc.poll() is not None, 30,
                   "the router to listen")
        assert self.proc.poll() is None, self.log_path.read_text()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def kill(self) -> None:
        """SIGKILL: the router gets no chance to say goodbye to anyone."""
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait()

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()


def wait_until(predicate, timeout_s: float, what: str, poll_s: float = 0.005):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def cube_workload(n: int, seed: int = 0):
    """Fast configurations (a cube and two pads): squeezes, one-sided touches and free falls."""
    rng = np.random.default_rng(seed)
    v0, f, lab = pads(0.001)
    rows, trans = [], []
    for i in range(n):
        v = v0.copy()
        kind = i % 3
        if kind == 1:
            v[lab == 1] += [0.03, 0.0, 0.0]
        elif kind == 2:
            v += [0.0, 0.0, 0.2]
        t = rng.normal(size=3) * 0.05
        rows.append(v + t + rng.normal(size=3) * 1e-4)
        trans.append(t)
    return batch_of(rows, f, lab, cube_object(), trans=trans)


__all__ = ["RouterProcess", "WorkerProcess", "cube_workload", "free_loopback_endpoint", "unique_namespace", "wait_until"]
