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
  elsewhere, for the relabel listeners (the label cache). See :mod:`trainer.audit`.
- Metrics: this client answers (and puts every ``stats_every_s``) JSON on
  ``deepsimho/<ns>/clients/<id>/stats``, the audit's figures included.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import json
import logging
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path

from protocol import (
    DEFAULT_NAMESPACE,
    PROTOCOL_VERSION,
    CodecError,
    HandTopology,
    Keys,
    ObjectMesh,
    ProtocolError,
    SimJob,
    SimResult,
    error_from_wire,
    get_profile,
    packb,
    results_from_wire,
    unpackb,
)
from protocol.profile import ENGINE_MUJOCO_WARP

from .audit import (
    DEFAULT_FRACTION,
    DEFAULT_HISTORY,
    DEFAULT_QUARANTINE_AFTER,
    DEFAULT_SD_REL_TOLERANCE,
    DEFAULT_SD_TOLERANCE_M,
    DEFAULT_WINDOW,
    AuditBook,
    AuditCase,
    WorkerAudit,
)

log = logging.getLogger("trainer.pool")


EXPIRY_CHECK_S = 0.05  # how often the queue is scanned for jobs past their deadline or without workers


class PoolError(RuntimeError):
    """A job could not be simulated by the pool."""


class NoWorkersError(PoolError):
    """No simulation worker was available for too long."""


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
    # The audit (trainer/audit.py): the share of labels simulated again on another worker, the |dSD| two
    # honest answers may differ by (metres, or that share of the larger SD), and the rule that quarantines
    # a worker: charged with ``audit_quarantine_after`` disagreements within its last ``audit_window`` audits.
    audit_fraction: float = DEFAULT_FRACTION
    audit_sd_tolerance_m: float = DEFAULT_SD_TOLERANCE_M
    audit_sd_rel_tolerance: float = DEFAULT_SD_REL_TOLERANCE
    audit_window: int = DEFAULT_WINDOW
    audit_quarantine_after: int = DEFAULT_QUARANTINE_AFTER
    audit_history: int = DEFAULT_HISTORY  # labels kept per worker to simulate again if it is quarantined
    audit_seed: int | None = None  # None: unpredictable, so a worker cannot tell which answers are checked


def _needs_gpu(profile_name: str) -> bool:
    """Whether a profile runs on the MuJoCo Warp engine (an unknown name: no, a worker answers it)."""
    try:
        return get_profile(profile_name).engine == ENGINE_MUJOCO_WARP
    except KeyError:
        return False


@dataclass(eq=False)
class _Job:
    wire_id: str
    job: SimJob
    wire: dict
    future: Future
    enqueued: float
    attempts: int = 0
    last_error: str = ""
    gpu: bool = False  # a profile of the MuJoCo Warp engine: only a GPU worker (backend warp) runs it
    # "job" (the caller's), "relabel" (a quarantined worker's label simulated again), "audit" (a second
    # answer) or "referee" (a third); the last two run only on a worker not in ``exclude`` and, when
    # ``avoid_host`` is set, on another host.
    role: str = "job"
    exclude: frozenset = frozenset()
    avoid_host: str = ""
    case: AuditCase | None = None


@dataclass(eq=False)
class _Worker:
    worker_id: str
    in_flight: int = 0
    suspended_until: float = 0.0
    batches: int = 0
    # What a worker that says it is not a CPU MuJoCo worker (a GPU worker: ``backend`` in its stats) asks
    # for: larger batches, more in flight. None: the pool's own batch_size and max_in_flight_per_worker.
    max_batch: int | None = None
    max_in_flight: int | None = None
    backend: str = "mujoco"  # from its stats; until they arrive it counts as a CPU worker
    described: bool = False  # its stats have been read (host, backend, capacity)
    book: WorkerAudit | None = None  # the audit's ledger of it (what its stats say, its audits)

    @property
    def gpu(self) -> bool:
        """A GPU worker: the only kind that runs a MuJoCo Warp profile's jobs."""
        return self.backend != "mujoco"

    @property
    def host(self) -> str:
        """Its host, from its stats ("" until they arrive)."""
        return self.book.host if self.book is not None else ""

    @property
    def quarantined(self) -> bool:
        """Quarantined by the audit: it gets no jobs and its answers are dropped."""
        return self.book is not None and self.book.quarantined


@dataclass
class BatchTiming:
    """Where one batch's time went, seen from the client (seconds)."""

    n_jobs: int
    encode_s: float
    round_trip_s: float
    decode_s: float = 0.0
    worker_queued_s: float = 0.0
    worker_handle_s: float = 0.0
    sim_s: float = 0.0

    @property
    def transport_s(self) -> float:
        """Serialize + send + receive + deserialize: everything that is neither queueing nor work."""
        return self.encode_s + self.decode_s + max(0.0, self.round_trip_s - self.worker_queued_s - self.worker_handle_s)


class SimPool:
    def __init__(self, options: PoolOptions | None = None, session=None):
        import zenoh

        from simworker.transport import free_loopback_endpoint, open_session

        self.options = opts = options or PoolOptions()
        self.keys = Keys(opts.namespace)
        self.client_id = f"pool-{os.getpid()}-{secrets.token_hex(2)}"
        self._zenoh = zenoh
        self._local_proc: subprocess.Popen | None = None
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
        # Two queues: jobs any worker runs, and jobs of a MuJoCo Warp profile, which only a GPU worker runs
        # (a CPU worker would answer them with an error). A GPU worker serves the second queue first.
        self._pending: collections.deque[_Job] = collections.deque()
        self._pending_gpu: collections.deque[_Job] = collections.deque()
        self._workers: dict[str, _Worker] = {}
        self._assets: dict[str, bytes] = {}
        self._seq = itertools.count()
        self._closed = False
        self._started = time.monotonic()
        self._last_worker_seen = time.monotonic()
        self._expiry_checked = float("-inf")
        self.counts = collections.Counter()  # submitted, done, failed, retries, batches
        self._done_times: collections.deque = collections.deque(maxlen=100_000)
        self.batch_timings: collections.deque[BatchTiming] = collections.deque(maxlen=100_000)
        self.audit = AuditBook(opts.audit_fraction, opts.audit_sd_tolerance_m, opts.audit_sd_rel_tolerance,
                               opts.audit_window, opts.audit_quarantine_after, opts.audit_history, opts.audit_seed)
        self._pending_audit: collections.deque[_Job] = collections.deque()  # audit and referee jobs
        self._label_seq = itertools.count()  # orders the labels workers returned, for the audit's history
        self._relabel_listeners: list = []
        self._audit_work = 0  # audit, referee and relabel jobs not yet finished

        self._assets_q = session.declare_queryable(self.keys.all_assets, self._on_asset_query)
        self._stats_q = session.declare_queryable(self.keys.client_stats(self.client_id), self._on_stats_query)
        self._alive_sub = session.liveliness().declare_subscriber(
            self.keys.all_workers_alive, self._on_liveliness, history=True)
        self._dispatcher = threading.Thread(target=self._dispatch_loop, name="simpool-dispatch", daemon=True)
        self._dispatcher.start()
        self._stats_thread = threading.Thread(target=self._stats_loop, name="simpool-stats", daemon=True)
        self._stats_thread.start()
        if opts.local_workers:
            self._start_local_workers(opts.local_workers)

    # ------------------------------------------------------------------ public API

    def add_asset(self, asset: ObjectMesh | HandTopology) -> str:
        """Serve ``asset`` to workers; returns its content hash (what jobs reference)."""
        h = asset.hash
        with self._cond:
            if h not in self._assets:
                self._assets[h] = packb(asset.to_wire())
        return h

    def add_assets(self, *assets: ObjectMesh | HandTopology) -> list[str]:
        """Serve every asset (hand topologies and object meshes) that jobs will reference; their hashes."""
        return [self.add_asset(a) for a in assets]

    def submit(self, job: SimJob) -> Future:
        return self.submit_many([job])[0]

    def submit_many(self, jobs: list[SimJob]) -> list[Future]:
        now = time.monotonic()
        out = []
        with self._cond:
            if self._closed:
                raise PoolError("the pool is closed")
            for job in jobs:
                wire_id = f"{next(self._seq)}"
                wire = job.to_wire()
                wire["job_id"] = wire_id
                fut: Future = Future()
                fut.set_running_or_notify_cancel()
                gpu = _needs_gpu(job.profile)
                self._queue(gpu).append(_Job(wire_id, job, wire, fut, now, gpu=gpu))
                out.append(fut)
            self.counts["submitted"] += len(jobs)
            self._cond.notify_all()
        return out

    def add_relabel_listener(self, fn) -> None:
        """Call ``fn(job, result)`` (on a pool thread) for every label that replaces one already returned:
        a quarantined worker's labels simulated again, or a label the audit found wrong."""
        with self._cond:
            self._relabel_listeners.append(fn)

    def drain_audit(self, timeout_s: float = 60.0) -> bool:
        """Wait until no audit, referee or relabel job is queued or in flight; whether that happened."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._audit_work:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.1))
            return True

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
                "queue_depth": len(self._pending) + len(self._pending_gpu),
                "in_flight_batches": sum(w.in_flight for w in self._workers.values()),
                "submitted": self.counts["submitted"],
                "done": self.counts["done"],
                "failed": self.counts["failed"],
                "retries": self.counts["retries"],
                "batches": self.counts["batches"],
                "labels_per_s": round(len(self._done_times) / window, 3),
                "audit": self.audit.summary(self.counts["done"]),
            }

    def close(self) -> None:
        with self._cond:
            if self._closed:
                return
            self._closed = True
            pending = list(self._pending) + list(self._pending_gpu) + list(self._pending_audit)
            self._pending.clear()
            self._pending_gpu.clear()
            self._pending_audit.clear()
            self._audit_work = 0
            self._cond.notify_all()
        for j in pending:
            if not j.future.done():
                j.future.set_exception(PoolError("the pool was closed before the job ran"))
        self._dispatcher.join(5.0)
        if self._local_proc is not None:
            self._stop_local_workers()
        for entity in (self._alive_sub, self._assets_q, self._stats_q):
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001 - already gone with the session
                pass
        if self._own_session:
            self.session.close()

    def __enter__(self) -> "SimPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ local workers

    def _start_local_workers(self, n: int) -> None:
        # Niceness: on a machine the trainer shares with its workers, the trainer (and the messages it
        # exchanges) should not wait behind simulations.
        cmd = [sys.executable, "-m", "simworker", "serve", "--procs", str(n), "--namespace", self.keys.namespace,
               "--parent-pid", str(os.getpid()), "--nice", str(self.options.local_worker_nice)]
        for ep in self.listen_endpoints:
            cmd += ["--connect", ep]
        if self.options.cache_dir:
            cmd += ["--cache-dir", str(self.options.cache_dir)]
        if self.options.zenoh_config:
            cmd += ["--zenoh-config", str(self.options.zenoh_config)]
        env = dict(os.environ, DEEPSIMHO_LOG_LEVEL=os.environ.get("DEEPSIMHO_LOG_LEVEL", "WARNING"))
        self._local_proc = subprocess.Popen(cmd, env=env)
        log.info("started %d local workers (pid %d) on %s", n, self._local_proc.pid, ", ".join(self.listen_endpoints))

    def _stop_local_workers(self) -> None:
        p = self._local_proc
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(60)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    # ------------------------------------------------------------------ zenoh callbacks

    def _on_liveliness(self, sample) -> None:
        try:
            wid = self.keys.worker_id_of(str(sample.key_expr))
        except ValueError:
            return
        with self._cond:
            if sample.kind == self._zenoh.SampleKind.PUT:
                if wid not in self._workers:
                    self._workers[wid] = _Worker(wid, book=self.audit.worker(wid))
                    self._ask_capacity(wid)
                self._last_worker_seen = time.monotonic()
            else:
                self._workers.pop(wid, None)
            self._cond.notify_all()

    def _ask_capacity(self, wid: str) -> None:
        """Read a new worker's stats once, in the background: what it runs on (host, CPU model, backend,
        simulator: the audit's ledger and its choice of another host), and for a worker whose ``backend``
        is not ``mujoco`` (one GPU simulating many worlds at once) the ``max_batch`` and ``max_in_flight``
        it names; a CPU worker keeps the pool's options."""
        def on_reply(reply) -> None:
            try:
                d = json.loads(reply.ok.payload.to_bytes())
                if not isinstance(d, dict):
                    return
                backend = str(d.get("backend", "mujoco"))
            except Exception:  # noqa: BLE001 - an error reply, an old worker, a malformed answer: defaults
                return
            with self._cond:
                book = self.audit.worker(wid)
                book.host, book.cpu_model = str(d.get("host", ""))[:256], str(d.get("cpu_model", ""))[:256]
                book.pid = int(d["pid"]) if isinstance(d.get("pid"), int) else 0
                book.backend, book.simulator = backend[:64], str(d.get("simulator", ""))[:64]
                w = self._workers.get(wid)
                if w is None:
                    return
                w.described = True
                try:
                    batch, in_flight = int(d["max_batch"]), int(d["max_in_flight"])
                except (KeyError, TypeError, ValueError):
                    batch = in_flight = 0  # an old worker: the pool's defaults
                if backend != "mujoco" and batch > 0 and in_flight > 0:
                    w.max_batch, w.max_in_flight, w.backend = batch, in_flight, backend
                self._cond.notify_all()

        try:
            self.session.get(self.keys.worker_stats(wid), self._zenoh.handlers.Callback(on_reply, lambda: None),
                             timeout=10.0)
        except Exception:  # noqa: BLE001 - the session may be closing
            pass

    def _on_asset_query(self, query) -> None:
        with query:
            try:
                h = self.keys.asset_hash_of(str(query.key_expr))
            except ValueError:
                return
            data = self._assets.get(h)
            if data is None:
                data = self._cached_decomposition(h)
            if data is not None:
                query.reply(self.keys.asset(h), data)

    def _cached_decomposition(self, key: str) -> bytes | None:
        """Serve decompositions from this machine's cache (e.g. made by `simworker decompose`), then from
        those shipped for the library objects, so a cluster of workers does not run CoACD once per machine."""
        from simworker.decompose import cached_pieces, to_decomposition

        from .objects.decompositions import SHIPPED_CACHE_DIR

        pieces = cached_pieces(key, self.options.cache_dir)
        if pieces is None:
            pieces = cached_pieces(key, SHIPPED_CACHE_DIR)
        return None if pieces is None else packb(to_decomposition(key, pieces).to_wire())

    def _on_stats_query(self, query) -> None:
        with query:
            query.reply(self.keys.client_stats(self.client_id), json.dumps(self.stats()),
                        encoding=self._zenoh.Encoding.APPLICATION_JSON)

    def _stats_loop(self) -> None:
        key = self.keys.client_stats(self.client_id)
        while True:
            with self._cond:
                if self._closed:
                    return
                self._cond.wait(self.options.stats_every_s)
                if self._closed:
                    return
            try:
                self.session.put(key, json.dumps(self.stats()), encoding=self._zenoh.Encoding.APPLICATION_JSON)
            except Exception:  # noqa: BLE001 - the session may be closing
                return

    # ------------------------------------------------------------------ dispatch

    def _expire(self, now: float) -> list[tuple[Future, Exception]]:
        """Jobs that waited too long without any worker, or past their deadline. The queue is scanned
        only when something in it can expire (no worker, or job deadlines on) and at most every
        EXPIRY_CHECK_S: a scan per dispatched batch made dispatching quadratic in the queue's length."""
        o = self.options
        if now - self._expiry_checked < EXPIRY_CHECK_S:
            return []
        # An audit or referee job that no eligible worker took for no_worker_timeout_s (its other workers
        # left) is dropped: the audit of that label is skipped, nothing fails. (A short queue: a share of
        # the labels.)
        if any(now - j.enqueued > o.no_worker_timeout_s for j in self._pending_audit):
            self._expiry_checked = now
            keep = collections.deque()
            for j in self._pending_audit:
                if now - j.enqueued > o.no_worker_timeout_s:
                    self._end_internal(j, "skipped")
                else:
                    keep.append(j)
            self._pending_audit = keep
        gpu_less = self._pending_gpu and not any(w.gpu for w in self._workers.values())
        if self._workers and not gpu_less and o.job_deadline_s is None:
            return []
        self._expiry_checked = now
        out = []
        for gpu in (False, True):
            queue, keep = self._queue(gpu), []
            able = [w for w in self._workers.values() if w.gpu or not gpu]
            what = "GPU simulation worker (simworker serve --backend warp)" if gpu else "simulation worker"
            for j in queue:
                waited_without = now - max(j.enqueued, self._last_worker_seen)
                if not able and waited_without > o.no_worker_timeout_s:
                    out.append((j, NoWorkersError(
                        f"no {what} on {self.keys.prefix} for {o.no_worker_timeout_s:g} s; start one with "
                        f"`simworker serve --connect <endpoint> --namespace {self.keys.namespace}"
                        f"{' --backend warp' if gpu else ''}`")))
                elif o.job_deadline_s is not None and now - j.enqueued > o.job_deadline_s:
                    out.append((j, PoolError(f"job {j.job.job_id}: no result within {o.job_deadline_s:g} s"
                                             + (f" (last problem: {j.last_error})" if j.last_error else ""))))
                else:
                    keep.append(j)
            queue.clear()
            queue.extend(keep)
        for j, _ in out:
            if j.role == "job":
                self.counts["failed"] += 1
            else:
                self._end_internal(j, f"{j.role}_failed")
        return [(j.future, e) for j, e in out if j.role == "job"]

    def _in_flight_cap(self, w: _Worker) -> int:
        return w.max_in_flight or self.options.max_in_flight_per_worker

    def _queue(self, gpu: bool) -> collections.deque:
        return self._pending_gpu if gpu else self._pending

    def _batch_len(self, worker: _Worker, now: float, gpu: bool = False) -> int:
        """Up to the worker's batch size (``batch_size``, or what a GPU worker asked for) jobs, fewer when
        that would leave free workers idle: spread what is pending over the free slots (batches not yet in
        flight, weighted by batch size), so a short queue still keeps the whole pool busy. Free slots, not
        all of them: with most of the pool busy, the queue waits for few slots and goes in full batches
        (counting busy slots too cut a 128-worker pool's batches to 9 jobs on average)."""
        o = self.options
        queue = self._queue(gpu)
        free = sum((w.max_batch or o.batch_size) * (self._in_flight_cap(w) - w.in_flight)
                   for w in self._workers.values() if w.suspended_until <= now and (w.gpu or not gpu))
        size = worker.max_batch or o.batch_size
        share = -(-len(queue) * size // max(1, free))  # this worker's share of the queue, rounded up
        floor = max(1, min(size, o.min_batch * size // o.batch_size))
        return max(1, min(size, len(queue), max(floor, share)))

    def _queue_of(self, w: _Worker) -> bool | None:
        """Which queue this worker takes its next batch from (True: the Warp jobs, which a GPU worker
        serves first), or None when neither has a job for it."""
        if w.gpu and self._pending_gpu:
            return True
        return False if self._pending else None

    def _audits_for(self, w: _Worker, limit: int) -> list[_Job]:
        """Up to ``limit`` queued audit or referee jobs that worker ``w`` may run."""
        out = []
        for j in self._pending_audit:
            if len(out) >= limit:
                break
            if w.worker_id not in j.exclude and (w.gpu or not j.gpu) and not (j.avoid_host and w.host == j.avoid_host):
                out.append(j)
        return out

    def _pick_worker(self, now: float) -> _Worker | None:
        ready = [w for w in self._workers.values() if w.in_flight < self._in_flight_cap(w) and w.suspended_until <= now
                 and not w.quarantined and (self._queue_of(w) is not None or self._audits_for(w, 1))]
        return min(ready, key=lambda w: (w.in_flight / self._in_flight_cap(w), w.batches, w.worker_id), default=None)

    def _dispatch_loop(self) -> None:
        while True:
            with self._cond:
                if self._closed:
                    return
                now = time.monotonic()
                queued = self._pending or self._pending_gpu or self._pending_audit
                expired = self._expire(now) if queued else []
                worker = self._pick_worker(now) if queued else None
                if worker is None:
                    if not expired:
                        self._cond.wait(0.05)
                    batch = None
                else:
                    # Audit and referee jobs this worker may run first (few: a share of the labels), then
                    # the queue it serves.
                    size = worker.max_batch or self.options.batch_size
                    batch = self._audits_for(worker, size)
                    for j in batch:
                        self._pending_audit.remove(j)
                    gpu = self._queue_of(worker)
                    if gpu is not None and len(batch) < size:
                        queue = self._queue(gpu)
                        batch += [queue.popleft() for _ in range(min(self._batch_len(worker, now, gpu),
                                                                       size - len(batch)))]
                    worker.in_flight += 1
                    worker.batches += 1
                    self.counts["batches"] += 1
            for fut, exc in expired:
                if not fut.done():
                    fut.set_exception(exc)
            if batch:
                self._send(worker, batch)

    def _send(self, worker: _Worker, batch: list[_Job]) -> None:
        t0 = time.perf_counter()
        for j in batch:
            j.attempts += 1
        try:
            payload = packb({"v": PROTOCOL_VERSION, "kind": "jobs", "jobs": [j.wire for j in batch]})
        except CodecError as exc:
            self._finish(worker, batch, {}, f"jobs could not be encoded: {exc}", retry=False, timed_out=False)
            return
        timing = BatchTiming(len(batch), time.perf_counter() - t0, 0.0)
        got: dict[str, SimResult] = {}
        state = {"error": "", "retry": True, "timed_out": False}

        def on_reply(reply) -> None:
            t = time.perf_counter()
            if reply.ok is not None:
                try:
                    d = unpackb(reply.ok.payload.to_bytes())
                    for r in results_from_wire(d):
                        got.setdefault(r.job_id, r)
                    w = d.get("timing_s", {}) if isinstance(d, dict) else {}
                    timing.worker_queued_s = float(w.get("queued", 0.0))
                    timing.worker_handle_s = float(w.get("handle", 0.0))
                except ProtocolError as exc:
                    state["error"] = f"malformed reply from worker {worker.worker_id}: {exc}"
            else:
                raw = reply.err.payload.to_bytes()
                try:
                    state["error"], state["retry"] = error_from_wire(unpackb(raw))
                except ProtocolError:
                    text = raw.decode("utf-8", "replace")
                    state["error"] = f"worker {worker.worker_id}: {text}"
                    state["timed_out"] = "timeout" in text.lower()
            timing.decode_s += time.perf_counter() - t

        def on_done() -> None:
            timing.round_trip_s = time.perf_counter() - sent
            timing.sim_s = sum(r.worker_s for r in got.values())
            self.batch_timings.append(timing)
            error = state["error"] or ("" if got else f"worker {worker.worker_id} ended the query without a reply")
            self._finish(worker, batch, got, error, state["retry"], state["timed_out"])

        sent = time.perf_counter()
        try:
            self.session.get(self.keys.worker_jobs(worker.worker_id),
                             self._zenoh.handlers.Callback(on_reply, on_done),
                             payload=payload, timeout=self.options.query_timeout_s)
        except Exception as exc:  # noqa: BLE001 - e.g. session closed
            self._finish(worker, batch, {}, f"query could not be sent: {exc}", retry=True, timed_out=False)

    def _finish(self, worker: _Worker, batch: list[_Job], got: dict, error: str, retry: bool,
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
                    r.job_id = j.job.job_id
                    if j.role == "job":
                        settle.append((j.future, r, True))
                        self.counts["done"] += 1
                        self._done_times.append(now)
                        self._label_returned(worker, j, r)
                    elif j.role == "relabel":
                        relabels.append((j.job, r))
                        self.audit.counts["relabelled"] += 1
                        self._label_returned(worker, j, r)
                        self._end_internal(j)
                    else:
                        relabels += self._audit_answer(worker, j, r)
                        self._end_internal(j)
                    continue
                j.last_error = error
                if not retry or j.attempts >= self.options.max_attempts or self._closed:
                    why = "not retried" if not retry else f"after {j.attempts} attempts"
                    exc = PoolError(f"job {j.job.job_id}: {error} ({why})")
                    if j.role == "job":
                        settle.append((j.future, exc, False))
                        self.counts["failed"] += 1
                    else:
                        log.warning("%s job for %s failed: %s", j.role, j.job.job_id, exc)
                        self._end_internal(j, f"{j.role}_failed")
                else:
                    requeue.append(j)
            if requeue:
                self.counts["retries"] += len(requeue)
                self._pending_audit.extendleft(reversed([j for j in requeue if j.role in ("audit", "referee")]))
                for gpu in (False, True):
                    self._queue(gpu).extendleft(reversed([j for j in requeue
                                                          if j.gpu == gpu and j.role in ("job", "relabel")]))
            listeners = list(self._relabel_listeners) if relabels else []
            self._cond.notify_all()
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

    # ------------------------------------------------------------------ audit (under self._cond)

    def _label_returned(self, worker: _Worker, j: _Job, r: SimResult) -> None:
        """A label went out (to the caller or a relabel listener): note it in the worker's history and
        maybe audit it."""
        seq = next(self._label_seq)
        self.audit.record_label(worker.worker_id, seq, j.job)
        if self.audit.sample() and not self._queue_internal(
                AuditCase(j.job, worker.worker_id, r, seq), "audit", {worker.worker_id}, j.gpu):
            self.audit.counts["skipped"] += 1

    def _queue_internal(self, case: AuditCase, role: str, exclude: set, gpu: bool) -> bool:
        """Queue an audit or referee job of ``case`` for a worker not in ``exclude``; False when the pool
        has no such worker now."""
        others = [w for w in self._workers.values() if w.worker_id not in exclude and not w.quarantined
                  and (w.gpu or not gpu)]
        if not others:
            return False
        host = self.audit.worker(case.first).host
        avoid = host if role == "audit" and host and any(w.host and w.host != host for w in others) else ""
        # The second answer needs the label, not a finite-difference gradient (13x the simulations).
        job = dataclasses.replace(case.job, gradient=False) if case.job.gradient else case.job
        self._pending_audit.append(self._internal_job(job, role, gpu, exclude=frozenset(exclude), avoid_host=avoid,
                                                      case=case))
        return True

    def _internal_job(self, job: SimJob, role: str, gpu: bool, **kw) -> _Job:
        wire_id = f"{next(self._seq)}"
        wire = job.to_wire()
        wire["job_id"] = wire_id
        fut: Future = Future()
        fut.set_running_or_notify_cancel()
        self._audit_work += 1
        self.audit.counts[f"{role}_sims"] += 1
        return _Job(wire_id, job, wire, fut, time.monotonic(), gpu=gpu, role=role, **kw)

    def _end_internal(self, j: _Job, count: str | None = None) -> None:
        self._audit_work -= 1
        if count:
            self.audit.counts[count] += 1
        if not j.future.done():
            j.future.set_result(None)

    def _audit_answer(self, worker: _Worker, j: _Job, r: SimResult) -> list[tuple[SimJob, SimResult]]:
        """An audit or referee answer arrived: compare, charge, maybe quarantine. Returns the corrected
        labels for the relabel listeners."""
        book, case, wid = self.audit, j.case, worker.worker_id
        seq = next(self._label_seq)
        if j.role == "audit":
            case.second, case.second_result, case.second_seq = wid, r, seq
            book.counts["audited"] += 1
            why = book.compare(case, case.first_result, r)
            if why is None:
                book.counts["agreed"] += 1
                book.passed(case.first, case.first_seq)
                book.passed(wid, seq)
                return []
            book.counts["disagreed"] += 1
            log.info("audit: workers %s and %s disagree on job %s: %s", case.first, wid, case.job.job_id, why)
            if not self._queue_internal(case, "referee", {case.first, wid}, j.gpu):
                log.warning("audit: workers %s and %s disagree on job %s (%s) and no third worker can referee",
                            case.first, wid, case.job.job_id, why)
                book.counts["unresolved"] += 1
                book.unresolved(case.first)
                book.unresolved(wid)
            return []
        book.counts["refereed"] += 1
        first_ok = book.compare(case, case.first_result, r) is None
        second_ok = book.compare(case, case.second_result, r) is None
        if first_ok == second_ok:  # the referee agrees with both (near the tolerance) or with neither
            book.counts["unresolved"] += 1
            book.unresolved(case.first)
            book.unresolved(case.second)
            return []
        right, right_seq, wrong = ((case.first, case.first_seq, case.second) if first_ok
                                   else (case.second, case.second_seq, case.first))
        book.passed(right, right_seq)
        book.passed(wid, seq)
        out = []
        if not first_ok:  # the label that went out was wrong: the agreed answer replaces it
            book.counts["corrected"] += 1
            out.append((case.job, case.second_result))
        log.warning("audit: worker %s charged with a disagreement on job %s (referee %s sided with %s)",
                    wrong, case.job.job_id, wid, right)
        if book.charge(wrong):
            self._quarantine(wrong)
        return out

    def _quarantine(self, wid: str) -> None:
        book = self.audit.worker(wid)
        jobs = self.audit.quarantine(wid)  # marks it: its _Worker reads the same book
        log.warning("audit: worker %s (host %s, CPU %s, %s) quarantined: %d of its last %d audits went against it; "
                    "%d labels it returned since its last passed audit are simulated again elsewhere%s",
                    wid, book.host or "?", book.cpu_model or "?", book.simulator or "?", book.charged_recently(),
                    len(book.recent), len(jobs),
                    f" ({book.history_dropped} older ones were not kept)" if book.history_dropped else "")
        for job in jobs:
            gpu = _needs_gpu(job.profile)
            job = dataclasses.replace(job, gradient=False) if job.gradient else job  # the label, not the gradient
            self._queue(gpu).append(self._internal_job(job, "relabel", gpu, exclude=frozenset({wid})))
        self._cond.notify_all()
