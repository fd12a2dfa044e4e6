"""A persistent cache of simulation labels, so that each configuration is simulated once.

Ground-truth configurations come back every epoch; their labels never change for a given simulation
profile, so they are answered from here. The key is a hash of everything the label depends on: the
job's arrays, its asset hashes and the profile hash (never the job id). SQLite by default: one file,
safe across processes, readable with any SQLite tool.
"""

from __future__ import annotations

import hashlib
import sqlite3
import threading
from concurrent.futures import Future
from pathlib import Path

import numpy as np

from protocol import STATUS_OK, SimJob, SimResult, packb, unpackb


def job_key(job: SimJob) -> str:
    h = hashlib.sha256()
    for part in (job.hand_topology, job.object, job.profile, job.profile_hash):
        h.update(part.encode())
        h.update(b"|")
    for a in (job.hand_verts, job.obj_rot, job.obj_trans, job.gravity_mps2):
        if a is None:
            h.update(b"none|")
        else:
            a = np.ascontiguousarray(a, dtype=np.float64)
            h.update(f"{a.shape}|".encode())
            h.update(a.tobytes())
    return h.hexdigest()


class LabelCache:
    """``get``/``put`` results by job; only ``ok`` results are kept (errors may be transient)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("CREATE TABLE IF NOT EXISTS labels (key TEXT PRIMARY KEY, profile_hash TEXT, result BLOB)")
        self.hits = 0
        self.misses = 0

    def get(self, job: SimJob) -> SimResult | None:
        with self._lock:
            row = self._db.execute("SELECT result FROM labels WHERE key = ?", (job_key(job),)).fetchone()
        if row is None:
            self.misses += 1
            return None
        self.hits += 1
        r = SimResult.from_wire(unpackb(row[0]))
        r.job_id = job.job_id
        return r

    def put(self, job: SimJob, result: SimResult) -> None:
        if result.status != STATUS_OK:
            return
        wire = result.to_wire()
        wire["timing_s"] = {}
        with self._lock:
            self._db.execute("INSERT OR REPLACE INTO labels VALUES (?, ?, ?)",
                             (job_key(job), job.profile_hash, packb(wire)))

    def __len__(self) -> int:
        with self._lock:
            return self._db.execute("SELECT COUNT(*) FROM labels").fetchone()[0]

    def close(self) -> None:
        self._db.close()


class CachedLabeller:
    """Futures for labels: answered from the cache when known, else by the pool (and then cached)."""

    def __init__(self, pool, cache: LabelCache | None):
        self.pool = pool
        self.cache = cache

    def add_assets(self, *assets) -> list[str]:
        """Serve the assets through the pool (see ``SimPool.add_assets``)."""
        return self.pool.add_assets(*assets)

    def submit_many(self, jobs: list[SimJob]) -> list[Future]:
        out: list[Future | None] = [None] * len(jobs)
        todo = []
        for i, job in enumerate(jobs):
            # Gradient jobs need their finite-difference gradient, which the cache does not keep.
            hit = self.cache.get(job) if self.cache is not None and not job.gradient else None
            if hit is not None:
                f: Future = Future()
                f.set_result(hit)
                out[i] = f
            else:
                todo.append(i)
        for i, fut in zip(todo, self.pool.submit_many([jobs[i] for i in todo])):
            if self.cache is not None:
                fut.add_done_callback(lambda f, job=jobs[i]: f.exception() is None and self.cache.put(job, f.result()))
            out[i] = fut
        return out  # type: ignore[return-value]
