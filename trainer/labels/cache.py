"""A persistent cache of simulation labels, so that each configuration is simulated once.

Ground-truth configurations come back every epoch; their labels never change for a given simulation
profile and simulator, so they are answered from here. What a label depends on, and so what the cache
checks before it answers:

- the job's arrays and its asset hashes, and the profile's name and hash (``job_key``; never the job id);
- the simulator that produced it (``SimResult.simulator``, e.g. ``"mujoco 4.0.1"``): a row is answered
  only to a cache opened for the same simulator, so a MuJoCo upgrade never reuses old labels. A result
  from another simulator (a worker of another version) is passed on and not stored (``refused``).

Only ``ok`` results are stored: an error may be transient. SQLite in WAL mode: one file, readable with any
SQLite tool; a writer killed mid-write leaves the committed rows intact (the write-ahead log is replayed on
the next open); several processes (two trainers) may share one file: writes wait for each other
(``busy_timeout``), and the hit and miss counters are kept in the file, updated atomically
(``counters()``), besides this process's own ``hits``/``misses``.
"""

from __future__ import annotations

import sqlite3
import threading
from concurrent.futures import Future
from pathlib import Path

from protocol import STATUS_OK, SimJob, SimResult, packb, unpackb

from .jobs import job_key  # noqa: F401  (the cache's key; tests and callers import it from here)

# Rows of the first schema (a table ``labels`` without the simulator) are never read: they may come
# from another MuJoCo version. They stay in the file, untouched.
TABLE = "labels_v2"
BUSY_TIMEOUT_MS = 60_000  # how long a writer waits for another process's transaction


def default_simulator() -> str:
    """The simulator string of this installation's CPU workers (what their results name)."""
    from simworker.engine import SIMULATOR

    return SIMULATOR


class LabelCache:
    """``get``/``put`` results by job, for one simulator (default: this installation's MuJoCo)."""

    def __init__(self, path: str | Path, simulator: str | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.simulator = simulator or default_simulator()
        self._lock = threading.Lock()
        self._db = sqlite3.connect(str(self.path), check_same_thread=False, isolation_level=None,
                                   timeout=BUSY_TIMEOUT_MS / 1000)
        self._db.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
        self._db.execute("PRAGMA journal_mode=WAL")
        # NORMAL in WAL mode: a killed process loses nothing committed; only a power cut may lose the
        # last transactions, never the file's consistency.
        self._db.execute("PRAGMA synchronous=NORMAL")
        self._db.execute(f"CREATE TABLE IF NOT EXISTS {TABLE} (key TEXT NOT NULL, simulator TEXT NOT NULL, "
                         "profile_hash TEXT NOT NULL, result BLOB NOT NULL, PRIMARY KEY (key, simulator))")
        self._db.execute("CREATE TABLE IF NOT EXISTS counters (name TEXT PRIMARY KEY, value INTEGER NOT NULL)")
        # Which worker answered each row (SimResult.worker_id), so that a worker quarantined later is known
        # in its cached rows too; added to files of an earlier version (their rows name no worker).
        columns = {row[1] for row in self._db.execute(f"PRAGMA table_info({TABLE})")}
        if "worker" not in columns:
            self._db.execute(f"ALTER TABLE {TABLE} ADD COLUMN worker TEXT NOT NULL DEFAULT ''")
        # The audit's quarantines (trainer/labels/quarantine.py), kept across runs: a quarantined worker's
        # rows are never answered (they count as misses, are simulated again and replaced).
        self._db.execute("CREATE TABLE IF NOT EXISTS quarantine (worker TEXT PRIMARY KEY, record TEXT NOT NULL)")
        # The audit's records of the workers (trainer/labels/audit.py: audits passed since the last charge),
        # so that a client started again does not put every worker on probation again.
        self._db.execute("CREATE TABLE IF NOT EXISTS audit_records (worker TEXT PRIMARY KEY, record TEXT NOT NULL)")
        self.hits = 0  # this process's lookups
        self.misses = 0
        self.refused = 0  # results not stored: another simulator than this cache's

    def get(self, job: SimJob) -> SimResult | None:
        return self.get_many([job])[0]

    def get_many(self, jobs: list[SimJob]) -> list[SimResult | None]:
        """The cached result of each job, or None; one transaction, counted in the shared counters."""
        keys = [job_key(j) for j in jobs]
        found: dict[str, tuple[bytes, str]] = {}
        with self._lock:
            for i in range(0, len(keys), 500):  # below SQLite's limit on bound parameters
                chunk = keys[i:i + 500]
                rows = self._db.execute(f"SELECT key, result, worker FROM {TABLE} WHERE simulator = ? AND worker NOT "
                                        f"IN (SELECT worker FROM quarantine) AND key IN ({','.join('?' * len(chunk))})",
                                        (self.simulator, *chunk)).fetchall()
                found.update((k, (blob, w)) for k, blob, w in rows)
            hits = sum(k in found for k in keys)
            self._count(hits, len(keys) - hits)
        self.hits += hits
        self.misses += len(keys) - hits
        out: list[SimResult | None] = []
        for job, k in zip(jobs, keys):
            if k not in found:
                out.append(None)
                continue
            blob, worker = found[k]
            r = SimResult.from_wire(unpackb(blob))
            r.job_id, r.worker_id = job.job_id, worker
            out.append(r)
        return out

    def put(self, job: SimJob, result: SimResult) -> bool:
        """Store an ``ok`` result of this cache's simulator; says whether it was stored."""
        if result.status != STATUS_OK or result.profile_hash != job.profile_hash:
            return False
        if result.simulator != self.simulator:
            self.refused += 1
            return False
        wire = result.to_wire()
        wire["timing_s"] = {}
        with self._lock:
            self._db.execute(f"INSERT OR REPLACE INTO {TABLE} (key, simulator, profile_hash, result, worker) "
                             "VALUES (?, ?, ?, ?, ?)",
                             (job_key(job), self.simulator, job.profile_hash, packb(wire), result.worker_id))
        return True

    def _count(self, hits: int, misses: int) -> None:
        self._db.execute("BEGIN IMMEDIATE")
        try:
            for name, n in (("hits", hits), ("misses", misses)):
                if n:
                    self._db.execute("INSERT INTO counters VALUES (?, ?) ON CONFLICT(name) DO UPDATE SET "
                                     "value = value + excluded.value", (name, n))
            self._db.execute("COMMIT")
        except BaseException:
            self._db.execute("ROLLBACK")
            raise

    def keep_quarantine(self, record: dict) -> None:
        """Keep a quarantine record (``record["quarantined"]``) or drop the worker's (a lift)."""
        import json

        with self._lock:
            if record["quarantined"]:
                self._db.execute("INSERT OR REPLACE INTO quarantine VALUES (?, ?)",
                                 (record["worker_id"], json.dumps(record)))
            else:
                self._db.execute("DELETE FROM quarantine WHERE worker = ?", (record["worker_id"],))

    def keep_audit_record(self, record: dict) -> None:
        """Keep a worker's audit record (AuditBook.record_of), replacing the one before."""
        import json

        with self._lock, self._db:
            self._db.execute("INSERT OR REPLACE INTO audit_records VALUES (?, ?)",
                             (str(record["worker_id"]), json.dumps(record)))

    def audit_records(self) -> list[dict]:
        """The workers' audit records this file keeps."""
        import json

        with self._lock:
            rows = self._db.execute("SELECT record FROM audit_records ORDER BY worker").fetchall()
        out = []
        for (text,) in rows:
            try:
                out.append(json.loads(text))
            except ValueError:
                pass
        return out

    def quarantine_records(self) -> list[dict]:
        """The quarantine records this file keeps."""

        from .quarantine import parse_record

        with self._lock:
            rows = self._db.execute("SELECT worker, record FROM quarantine ORDER BY worker").fetchall()
        return [r for r in (parse_record(text.encode(), wid) for wid, text in rows) if r is not None]

    def rows_of(self, worker_id: str) -> int:
        """How many rows of this simulator the worker answered (a quarantined worker's are not used)."""
        with self._lock:
            return self._db.execute(f"SELECT COUNT(*) FROM {TABLE} WHERE simulator = ? AND worker = ?",
                                    (self.simulator, worker_id)).fetchone()[0]

    def counters(self) -> dict[str, int]:
        """The hits and misses of every process that used this file."""
        with self._lock:
            rows = dict(self._db.execute("SELECT name, value FROM counters").fetchall())
        return {"hits": int(rows.get("hits", 0)), "misses": int(rows.get("misses", 0))}

    def __len__(self) -> int:
        with self._lock:
            return self._db.execute(f"SELECT COUNT(*) FROM {TABLE} WHERE simulator = ?",
                                    (self.simulator,)).fetchone()[0]

    def close(self) -> None:
        with self._lock:
            self._db.close()


class CachedLabeller:
    """Futures for labels: answered from the cache when known, else by the pool (and then cached)."""

    def __init__(self, pool, cache: LabelCache | None):
        self.pool = pool
        self.cache = cache
        self.replaced = 0  # rows the pool's audit replaced (a quarantined worker's, or found wrong)
        if cache is not None and hasattr(pool, "add_relabel_listener"):
            pool.add_relabel_listener(self._relabelled)
        if cache is not None and hasattr(pool, "add_quarantine_listener"):
            for record in cache.quarantine_records():  # kept by an earlier run: trusted by nobody here either
                pool.adopt(record, publish=True)
            for record in pool.quarantine_records():  # learnt from the mesh before the file was opened
                cache.keep_quarantine(record)
            pool.add_quarantine_listener(cache.keep_quarantine)
        if cache is not None and hasattr(pool, "adopt_audit_records"):  # the workers' records, across clients
            pool.adopt_audit_records(cache.audit_records())
            pool.add_audit_record_listener(cache.keep_audit_record)

    def _relabelled(self, job: SimJob, result: SimResult) -> None:
        """The pool's audit simulated an already returned label again: the new answer replaces the row."""
        if self.cache.put(job, result):
            self.replaced += 1

    def add_assets(self, *assets) -> list[str]:
        """Serve the assets through the pool (see ``SimPool.add_assets``)."""
        return self.pool.add_assets(*assets)

    def submit_many(self, jobs: list[SimJob]) -> list[Future]:
        out: list[Future | None] = [None] * len(jobs)
        # Gradient jobs need their finite-difference gradient, which the cache does not keep.
        looked = [i for i, job in enumerate(jobs) if self.cache is not None and not job.gradient]
        hits = self.cache.get_many([jobs[i] for i in looked]) if looked else []
        for i, hit in zip(looked, hits):
            if hit is not None:
                f: Future = Future()
                f.set_result(hit)
                out[i] = f
        todo = [i for i in range(len(jobs)) if out[i] is None]
        for i, fut in zip(todo, self.pool.submit_many([jobs[i] for i in todo])):
            if self.cache is not None:
                fut.add_done_callback(lambda f, job=jobs[i]: f.exception() is None and self.cache.put(job, f.result()))
            out[i] = fut
        return out  # type: ignore[return-value]

    def settle(self, jobs: list[SimJob], results: list[SimResult], wait_s: float | None = 0.0,
               timeout_s: float | None = None):
        """The pool's :meth:`~trainer.labels.pool.SimPool.settle` (rows the audit corrected, rows of a
        quarantined worker simulated again, cached ones included), the new rows written to the cache."""
        if not hasattr(self.pool, "settle"):
            from .repairs import Settled

            return Settled(list(results))
        out = self.pool.settle(jobs, results, wait_s, timeout_s)
        if self.cache is not None:
            for i in out.resimulated + out.relabelled:
                if self.cache.put(jobs[i], out.results[i]):
                    self.replaced += 1
        return out
