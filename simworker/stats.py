"""Worker statistics, answered as JSON on ``deepsimho/<ns>/workers/<id>/stats``.

Fields (all numbers; times in seconds): ``worker_id``, ``host``, ``pid``, ``simulator``, ``uptime_s``,
``jobs`` (results returned), ``batches``, ``errors`` (results whose status is not ok), ``by_status``
(count per status), ``bad_messages`` (requests answered with an error reply), ``labels_per_s``
(over the last ``window_s``), ``latency_p50_s``/``latency_p95_s`` (per job, arrival of its batch to
its result, over the last 1000 jobs), ``sim_p50_s`` (simulation time per job), ``busy_fraction``
(time simulating over uptime), ``busy_s`` (seconds simulating since start), ``asset_hits``/``asset_misses`` (asset lookups), ``asset_fetches``
(assets fetched over Zenoh), ``decompositions`` (count per source: convex, cache, coacd),
``queue_depth`` (requests waiting), ``cpu_model`` (the CPU's name from ``/proc/cpuinfo``: the pool's
audit keeps it beside the worker's disagreements, since labels differ in the last bits between CPU
kinds), ``backend`` (``mujoco`` or ``warp``), ``max_batch`` and
``max_in_flight`` (the batch size and batches in flight the worker is built for: 16 and 2 for a CPU
worker, larger for a GPU worker).
"""

from __future__ import annotations

import collections
import functools
import os
import platform
import socket
import threading
import time

import numpy as np


@functools.cache
def cpu_model() -> str:
    """This machine's CPU model (``model name`` in ``/proc/cpuinfo``; else what ``platform`` knows)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


class WorkerStats:
    def __init__(self, worker_id: str, simulator: str, window_s: float = 60.0, backend: str = "mujoco",
                 max_batch: int = 16, max_in_flight: int = 2):
        self.worker_id = worker_id
        self.simulator = simulator
        # What the worker asks of a pool client: a GPU worker is one worker that takes larger batches
        # and more of them in flight (defaults: the pool's own, trainer/labels/pool.py).
        self.backend, self.max_batch, self.max_in_flight = backend, max_batch, max_in_flight
        self.window_s = window_s
        self.started = time.monotonic()
        self.lock = threading.Lock()
        self.jobs = 0
        self.batches = 0
        self.bad_messages = 0
        self.by_status: collections.Counter = collections.Counter()
        self.asset_hits = 0
        self.asset_misses = 0
        self.asset_fetches = 0
        self.decompositions: dict[str, int] = {}
        self.busy_s = 0.0
        self.queue_depth = 0
        self._latency = collections.deque(maxlen=1000)
        self._sim = collections.deque(maxlen=1000)
        self._done_times = collections.deque(maxlen=100_000)

    def record_batch(self, results, arrived: float, sim_s: float) -> None:
        now = time.monotonic()
        with self.lock:
            self.batches += 1
            self.busy_s += sim_s
            for r in results:
                self.jobs += 1
                self.by_status[r.status] += 1
                self._latency.append(now - arrived)
                if "step" in r.timing_s:
                    self._sim.append(r.worker_s)
                self._done_times.append(now)

    def snapshot(self) -> dict:
        now = time.monotonic()
        with self.lock:
            while self._done_times and self._done_times[0] < now - self.window_s:
                self._done_times.popleft()
            uptime = now - self.started
            window = min(self.window_s, uptime) or 1.0
            lat = np.array(self._latency) if self._latency else np.array([np.nan])
            sim = np.array(self._sim) if self._sim else np.array([np.nan])
            return {
                "worker_id": self.worker_id,
                "host": socket.gethostname(),
                "pid": os.getpid(),
                "simulator": self.simulator,
                "cpu_model": cpu_model(),
                "backend": self.backend,
                "max_batch": self.max_batch,
                "max_in_flight": self.max_in_flight,
                "uptime_s": round(uptime, 3),
                "jobs": self.jobs,
                "batches": self.batches,
                "errors": self.jobs - self.by_status.get("ok", 0),
                "by_status": dict(self.by_status),
                "bad_messages": self.bad_messages,
                "labels_per_s": round(len(self._done_times) / window, 3),
                "latency_p50_s": _num(np.percentile(lat, 50)),
                "latency_p95_s": _num(np.percentile(lat, 95)),
                "sim_p50_s": _num(np.percentile(sim, 50)),
                "busy_fraction": round(self.busy_s / uptime, 4) if uptime > 0 else 0.0,
                "busy_s": round(self.busy_s, 4),
                "asset_hits": self.asset_hits,
                "asset_misses": self.asset_misses,
                "asset_fetches": self.asset_fetches,
                "decompositions": dict(self.decompositions),
                "queue_depth": self.queue_depth,
            }


def _num(x: float) -> float | None:
    return None if not np.isfinite(x) else round(float(x), 6)
