"""Local mode: ``simworker serve --procs N`` started by the pool, connected to the pool's own session
(which listens on a free loopback port as a router): the same code path as a cluster."""

from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys

log = logging.getLogger("trainer.labels.local")


class LocalWorkers:
    """``n`` worker processes on this machine (one ``simworker serve`` parent), stopped with the pool.
    Niced: on a machine the trainer shares with its workers, the trainer (and the messages it exchanges)
    should not wait behind simulations; they end by themselves if this process dies (``--parent-pid``)."""

    def __init__(self, n: int, endpoints: list[str], namespace: str, nice: int, cache_dir=None, zenoh_config=None):
        cmd = [sys.executable, "-m", "simworker", "serve", "--procs", str(n), "--namespace", namespace,
               "--parent-pid", str(os.getpid()), "--nice", str(nice)]
        for ep in endpoints:
            cmd += ["--connect", ep]
        if cache_dir:
            cmd += ["--cache-dir", str(cache_dir)]
        if zenoh_config:
            cmd += ["--zenoh-config", str(zenoh_config)]
        env = dict(os.environ, DEEPSIMHO_LOG_LEVEL=os.environ.get("DEEPSIMHO_LOG_LEVEL", "WARNING"))
        self.proc = subprocess.Popen(cmd, env=env)
        log.info("started %d local workers (pid %d) on %s", n, self.proc.pid, ", ".join(endpoints))

    def stop(self, timeout_s: float = 60.0) -> None:
        p = self.proc
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
