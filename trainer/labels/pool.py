"""The pool client: simulation jobs in, futures out, over any number of ``simworker serve`` workers.

- Discovery: workers are found (and lost) through their liveliness tokens.
- Dispatch: jobs are grouped into batches and sent to the least-loaded worker, at most
  ``max_in_flight_per_worker`` batches per worker, each on the worker's own key.
- Faults: a batch whose query ends without a result (worker killed, query timeout, worker shutting
  down) is sent again elsewhere; a worker whose query timed out gets no work for ``suspend_s``. Every
  job ends exactly once: with its result, or with an exception after ``max_attempts`` tries or when no
  worker has been seen for ``no_worker_timeout_s``.
- Assets: the object meshes and hand topologies that jobs reference are served by this client on
  ``deepsimho/<ns>/assets/<hash>``; workers fetch them once.
- Local mode (``local_workers=N``): this client's session listens on a free loopback port as a
  router and starts ``simworker serve --procs N`` connected to it: the same code path as a cluster.
- Audit: a share of the labels (``audit_fraction``) is simulated again on another worker and the
  answers compared; a worker that keeps disagreeing is quarantined and its recent labels simulated again
  elsewhere, for the relabel listeners (the label cache). See :mod:`trainer.labels.audit`; the records and
  repairs are :mod:`trainer.labels.pool_audit`'s part of the pool.
- Metrics: this client answers (and puts every ``stats_every_s``) JSON on
  ``deepsimho/<ns>/clients/<id>/stats``, the audit's figures included.
"""

from __future__ import annotations

import collections
import itertools
import json
import logging
import os
import secrets
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path

from protocol import DEFAULT_NAMESPACE, HandTopology, Keys, ObjectMesh, SimJob, SimResult

from .assets import AssetServer
from .audit import (
    DEFAULT_FRACTION,
    DEFAULT_HISTORY,
    DEFAULT_PROBATION,
    MESH_PROBATION,
    DEFAULT_QUARANTINE_AFTER,
    DEFAULT_SD_REL_TOLERANCE,
    DEFAULT_SD_TOLERANCE_M,
    DEFAULT_WINDOW,
    AuditBook,
    AuditDesk,
)
from .discovery import Discovery, StatsPublisher
from .dispatch import BatchTiming, send_batch
from .jobqueue import FAILED_COUNTER, JOB, JobQueues, NoWorkersError, PoolError, QueuedJob, WorkerState, needs_gpu
from .local import LocalWorkers
from .pool_audit import PoolAudit
from .quarantine import AuditRecordBoard, QuarantineBoard, ask_all
from .repairs import Corrections, Settled

log = logging.getLogger("trainer.labels.pool")

__all__ = ["BatchTiming", "NoWorkersError", "PoolError", "PoolOptions", "SimPool", "Settled"]


@dataclass
class PoolOptions:
    namespace: str = DEFAULT_NAMESPACE
    connect: list[str] = field(default_factory=list)  # client mode: the router(s) to connect to
    listen: list[str] = field(default_factory=list)  # router mode: let workers connect to us
    zenoh_config: str | None = None
    local_workers: int = 0
    batch_size: int = 16  # at most; fewer when the queue is short (see _batch_len)
    # at least this many jobs per batch while the queue has them: at the end of a burst, spreading the
    # last jobs one per idle worker cost a Zenoh query each (half of a 128-worker pool's batches held 1-3
    # jobs); a GPU worker's floor scales with its batch size
    min_batch: int = 4
    max_in_flight_per_worker: int = 2
    query_timeout_s: float = 300.0  # long enough for a first CoACD decomposition on the worker
    no_worker_timeout_s: float = 60.0
    job_deadline_s: float | None = None
    max_attempts: int = 5
    suspend_s: float = 30.0
    stats_every_s: float = 2.0
    cache_dir: Path | None = None  # for local workers
    connect_timeout_s: float = 30.0
    local_worker_nice: int = 5
    # The audit (trainer/labels/audit.py): the share of labels simulated again on another worker, the |dSD| two
    # honest answers may differ by (metres, or that share of the larger SD), and the rule that quarantines
    # a worker: charged with ``audit_quarantine_after`` disagreements within its last ``audit_window`` audits.
    audit_fraction: float = DEFAULT_FRACTION
    audit_sd_tolerance_m: float = DEFAULT_SD_TOLERANCE_M
    audit_sd_rel_tolerance: float = DEFAULT_SD_REL_TOLERANCE
    audit_window: int = DEFAULT_WINDOW
    audit_quarantine_after: int = DEFAULT_QUARANTINE_AFTER
    audit_history: int = DEFAULT_HISTORY  # labels kept per worker to simulate again if it is quarantined
    audit_seed: int | None = None  # None: unpredictable, so a worker cannot tell which answers are checked
    # True only where the router binds each worker login to the ids it begins (docs/operations.md,
    # "Identity"): a quarantine then holds for the login, the worker's restarts included. With one login
    # shared by every worker it would quarantine them all: leave it False there and on a plain mesh.
    audit_logins: bool = False
    # each worker's first labels audited, whatever the fraction (and again after a charge); None: MESH_PROBATION
    # on a mesh, DEFAULT_PROBATION for a pool of local workers alone (trainer/labels/audit.py)
    audit_probation: int | None = None
    # closing waits this long for the audit's jobs still to run (a quarantined worker's labels simulated
    # again, audits and referees in flight), saying so on the log; 0: close at once and drop them
    close_wait_s: float = 120.0


class SimPool(PoolAudit):
    """Simulation jobs in, futures out (see the module's docstring). Thread-safe; a context manager."""

    def __init__(self, options: PoolOptions | None = None, session=None):
        import zenoh

        from simworker.transport import free_loopback_endpoint, open_session

        self.options = opts = options or PoolOptions()
        self.keys = Keys(opts.namespace)
        self.client_id = f"pool-{os.getpid()}-{secrets.token_hex(2)}"
        self._zenoh = zenoh
        listen = list(opts.listen)
        if opts.local_workers and not listen and not opts.connect:
            listen = [free_loopback_endpoint()]
        self.listen_endpoints = listen
        self._own_session = session is None
        if session is None:
            mode = "router" if listen and not opts.connect else "client"
            session = open_session(mode, opts.connect, listen, opts.zenoh_config,
                                   retry_s=opts.connect_timeout_s if mode == "client" else 0.0)
        self.session = session

        self._cond = threading.Condition()
        self._workers: dict[str, WorkerState] = {}
        self.queues = JobQueues(opts, self._workers)
        self._seq = itertools.count()
        self._closed = False
        self._started = time.monotonic()
        self.counts = collections.Counter()  # submitted, done, failed, retries, batches
        self._done_times: collections.deque = collections.deque(maxlen=100_000)
        self.batch_timings: collections.deque[BatchTiming] = collections.deque(maxlen=100_000)
        self.audit = AuditBook(opts.audit_fraction, opts.audit_sd_tolerance_m, opts.audit_sd_rel_tolerance,
                               opts.audit_window, opts.audit_quarantine_after, opts.audit_history, opts.audit_seed,
                               logins=opts.audit_logins,
                               probation=opts.audit_probation if opts.audit_probation is not None else
                               (DEFAULT_PROBATION if opts.local_workers and not opts.connect else MESH_PROBATION))
        self.desk = AuditDesk(self.audit, self._workers, self.queues, lambda: f"{next(self._seq)}",
                              local_only=bool(opts.local_workers and not opts.connect))
        self.corrections = Corrections()  # the audit's replacement labels, by the caller's job id
        self.settled = collections.Counter()  # rows settle() relabelled, resimulated, left unrepaired

        self._assets = AssetServer(session, self.keys, opts.cache_dir)
        self._stats = StatsPublisher(session, self.keys, zenoh, self.client_id, self.stats, self._cond,
                                     lambda: self._closed, opts.stats_every_s)
        self._discovery = Discovery(session, self.keys, zenoh, self._cond, self._workers, self.audit)
        # Quarantines shared on the mesh (trainer/labels/quarantine.py): asked for before any job is sent.
        self._records: dict[str, dict] = {}  # worker id -> the record of its quarantine (ours or adopted)
        self._quarantine_listeners: list = []
        self._board = QuarantineBoard(session, self.keys, zenoh, self.adopt, self.quarantine_records)
        # ... and the workers' audit records: their probations carry over between clients
        self._audit_out: list[dict] = []  # records our audit changed, put on the mesh outside the lock
        self.audit.record_listeners.append(self._audit_out.append)
        self._audit_board = AuditRecordBoard(session, self.keys, zenoh, self._adopt_mesh_record, self._held_records)
        ask_all([self._board, self._audit_board])  # both families asked for at once: one wait, not two
        self._dispatcher = threading.Thread(target=self._dispatch_loop, name="simpool-dispatch", daemon=True)
        self._dispatcher.start()
        self._local = None
        if opts.local_workers:
            self._local = LocalWorkers(opts.local_workers, listen, opts.namespace, opts.local_worker_nice,
                                       opts.cache_dir, opts.zenoh_config)

    # ------------------------------------------------------------------ public API

    def add_asset(self, asset: ObjectMesh | HandTopology) -> str:
        """Serve ``asset`` to workers; returns its content hash (what jobs reference)."""
        return self._assets.add(asset)

    def add_assets(self, *assets: ObjectMesh | HandTopology) -> list[str]:
        """Serve every asset (hand topologies and object meshes) that jobs will reference; their hashes."""
        return [self._assets.add(a) for a in assets]

    def submit(self, job: SimJob) -> Future:
        return self.submit_many([job])[0]

    def submit_many(self, jobs: list[SimJob]) -> list[Future]:
        now = time.monotonic()
        out = []
        with self._cond:
            if self._closed:
                raise PoolError("the pool is closed")
            for job in jobs:
                gpu = needs_gpu(job.profile)
                j = QueuedJob.of(f"{next(self._seq)}", job, now, gpu=gpu)
                self.queues.of(gpu).append(j)
                out.append(j.future)
            self.counts["submitted"] += len(jobs)
            self._cond.notify_all()
        return out

    def job_slots(self) -> int:
        """Jobs the live workers take at once: each one's batch size times its batches in flight (a GPU
        worker's own, a CPU worker's the pool's)."""
        with self._cond:
            return sum((w.max_batch or self.options.batch_size) * (w.max_in_flight or self.options.max_in_flight_per_worker)
                       for w in self._workers.values() if not w.quarantined)

    def worker_stats(self, timeout_s: float = 2.0) -> list[dict]:
        """Every reachable worker's own stats (simworker/stats.py: jobs, ``busy_s``, queue depth, ...), asked
        now over the mesh; workers that do not answer within ``timeout_s`` are left out."""
        out = []
        try:
            for reply in self.session.get(self.keys.all_workers_stats, timeout=timeout_s):
                if reply.ok is not None:
                    try:
                        out.append(json.loads(reply.ok.payload.to_bytes()))
                    except ValueError:
                        pass
        except Exception:  # noqa: BLE001 - the session may be closing: nothing to say
            return out
        return out

    def map(self, jobs: list[SimJob]) -> list[SimResult]:
        """Simulate ``jobs`` and return their results in order (raises on the first failed job)."""
        return [f.result() for f in self.submit_many(jobs)]

    def wait_for_workers(self, n: int = 1, timeout_s: float = 60.0) -> int:
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while len(self._workers) < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise NoWorkersError(
                        f"{len(self._workers)} of {n} simulation workers on {self.keys.prefix} after {timeout_s:g} s")
                self._cond.wait(min(left, 0.1))
            return len(self._workers)

    @property
    def workers(self) -> list[str]:
        with self._cond:
            return sorted(self._workers)

    def stats(self) -> dict:
        now = time.monotonic()
        with self._cond:
            while self._done_times and self._done_times[0] < now - 30.0:
                self._done_times.popleft()
            window = min(30.0, now - self._started) or 1.0
            return {
                "client_id": self.client_id,
                "uptime_s": round(now - self._started, 3),
                "workers": len(self._workers),
                "queue_depth": self.queues.depth,
                "in_flight_batches": sum(w.in_flight for w in self._workers.values()),
                "submitted": self.counts["submitted"],
                "done": self.counts["done"],
                "failed": self.counts["failed"],
                "retries": self.counts["retries"],
                "batches": self.counts["batches"],
                "labels_per_s": round(len(self._done_times) / window, 3),
                "audit": {**self.audit.summary(self.counts["done"]), "cannot_act": self.desk.limits(),
                          "outputs": {k: self.settled[k] for k in ("relabelled", "resimulated", "unrepaired")}},
            }

    def close(self) -> None:
        if not self._closed:  # the audit's jobs still to run, up to close_wait_s (then dropped)
            self.wait_repairs(None, "closing")
        with self._cond:
            if self._closed:
                return
            self._closed = True
            pending = self.queues.clear()
            self.desk.work = 0
            self.desk.work_by_role.clear()
            self._cond.notify_all()
        for j in pending:
            if not j.future.done():
                j.future.set_exception(PoolError("the pool was closed before the job ran"))
        self._dispatcher.join(5.0)
        if self._local is not None:
            self._local.stop()
        for part in (self._discovery, self._assets, self._stats, self._board, self._audit_board):
            part.close()
        if self._own_session:
            self.session.close()

    def __enter__(self) -> "SimPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ dispatch

    def _expire(self, now: float) -> list[tuple[Future, Exception]]:
        out = self.queues.expire(now, self._discovery.last_seen, lambda j: self.desk.end(j, "skipped"))
        for j, _ in out:
            if j.role == JOB:
                self.counts["failed"] += 1
            else:
                self.desk.end(j, FAILED_COUNTER[j.role])
        return [(j.future, e) for j, e in out if j.role == JOB]

    def _dispatch_loop(self) -> None:
        while True:
            with self._cond:
                if self._closed:
                    return
                now = time.monotonic()
                queued = bool(self.queues)
                expired = self._expire(now) if queued else []
                worker = self.queues.pick_worker(now) if queued else None
                if worker is None:
                    if not expired:
                        self._cond.wait(0.05)
                    batch = None
                else:
                    batch = self.queues.take(worker, now)
                    worker.in_flight += 1
                    worker.batches += 1
                    self.counts["batches"] += 1
            for fut, exc in expired:
                if not fut.done():
                    fut.set_exception(exc)
            if batch:
                self._send(worker, batch)

    def _send(self, worker: WorkerState, batch: list[QueuedJob]) -> None:
        for j in batch:
            j.attempts += 1

        def done(got, error, retry, timed_out, timing):
            if timing is not None:
                self.batch_timings.append(timing)
            self._finish(worker, batch, got, error, retry, timed_out)

        send_batch(self.session, self._zenoh, self.keys.worker_jobs(worker.worker_id), [j.wire for j in batch],
                   worker.worker_id, self.options.query_timeout_s, done)

    def _finish(self, worker: WorkerState, batch: list[QueuedJob], got: dict, error: str, retry: bool,
                timed_out: bool) -> None:
        settle: list[tuple[Future, object, bool]] = []
        relabels: list[tuple[SimJob, SimResult]] = []
        now = time.monotonic()
        with self._cond:
            worker.in_flight -= 1
            if worker.quarantined and got:
                # Quarantined while this batch was out: none of its answers is used; others run the jobs.
                got, error, retry = {}, f"worker {worker.worker_id} is quarantined", True
            elif timed_out or not got:
                # Timed out (hung or swamped) or answered nothing: give its work to others for a while.
                worker.suspended_until = now + (self.options.suspend_s if timed_out else 1.0)
            requeue = []
            for j in batch:
                if j.future.done():
                    continue
                r = got.get(j.wire_id)
                if r is not None:
                    r.job_id, r.worker_id = j.job.job_id, worker.worker_id
                    if j.role == JOB:
                        settle.append((j.future, r, True))
                        self.counts["done"] += 1
                        self._done_times.append(now)
                        self.desk.label_returned(worker, j, r)
                    else:
                        relabels += self.desk.answered(worker, j, r)
                    continue
                j.last_error = error
                if not retry or j.attempts >= self.options.max_attempts or self._closed:
                    why = "not retried" if not retry else f"after {j.attempts} attempts"
                    exc = PoolError(f"job {j.job.job_id}: {error} ({why})")
                    if j.role == JOB:
                        settle.append((j.future, exc, False))
                        self.counts["failed"] += 1
                    else:
                        log.warning("%s job for %s failed: %s", j.role, j.job.job_id, exc)
                        self.desk.end(j, FAILED_COUNTER[j.role])
                else:
                    requeue.append(j)
            if requeue:
                self.counts["retries"] += len(requeue)
                self.queues.put_back(requeue)
            for job, r in relabels:
                self.corrections.add(job, r)
            listeners = list(self.desk.listeners) if relabels else []
            new_quarantine = bool(self.desk.new_quarantines)
            self._cond.notify_all()
        if new_quarantine:
            self._publish_quarantines()
        if self._audit_out:
            self._publish_audit_records()
        for fut, value, ok in settle:
            if ok:
                fut.set_result(value)
            else:
                fut.set_exception(value)
        for job, r in relabels:
            for fn in listeners:
                try:
                    fn(job, r)
                except Exception:  # noqa: BLE001 - a listener's bug must not stop the pool
                    log.exception("relabel listener %r failed", fn)
