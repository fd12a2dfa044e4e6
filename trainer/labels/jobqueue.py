"""The pool's queued work and its workers as the dispatcher sees them: which queue a worker serves, how
many jobs its next batch takes, what expires. No threads and no transport: the pool calls this under its
lock.

Three queues: jobs any worker runs, jobs of a MuJoCo Warp profile (only a GPU worker runs them; a CPU
worker would answer them with an error; a GPU worker serves them first), and the audit's second and third
answers, which run only on a worker other than the ones that answered before.
"""

from __future__ import annotations

import collections
from concurrent.futures import Future
from dataclasses import dataclass
from protocol import Keys, SimJob, get_profile
from protocol.profile import ENGINE_MUJOCO_WARP

EXPIRY_CHECK_S = 0.05  # how often the queue is scanned for jobs past their deadline or without workers

# What a queued job is for: the caller's ("job"), a quarantined worker's label simulated again ("relabel"),
# the audit's second answer ("audit") or its third ("referee").
JOB, RELABEL, AUDIT, REFEREE = "job", "relabel", "audit", "referee"
# The audit's counters of the internal jobs (AuditBook.counts): simulations asked for, and those that failed.
SIMS_COUNTER = {AUDIT: "audit_sims", REFEREE: "referee_sims", RELABEL: "relabel_sims"}
FAILED_COUNTER = {AUDIT: "audit_failed", REFEREE: "referee_failed", RELABEL: "relabel_failed"}


class PoolError(RuntimeError):
    """A job could not be simulated by the pool."""


class NoWorkersError(PoolError):
    """No simulation worker was available for too long."""


def needs_gpu(profile_name: str) -> bool:
    """Whether a profile runs on the MuJoCo Warp engine (an unknown name: no, a worker answers it)."""
    try:
        return get_profile(profile_name).engine == ENGINE_MUJOCO_WARP
    except KeyError:
        return False


@dataclass(eq=False)
class QueuedJob:
    wire_id: str
    job: SimJob
    wire: dict
    future: Future
    enqueued: float
    attempts: int = 0
    last_error: str = ""
    gpu: bool = False  # a profile of the MuJoCo Warp engine: only a GPU worker (backend warp) runs it
    role: str = JOB  # JOB, RELABEL, AUDIT or REFEREE
    # AUDIT and REFEREE jobs run only on a worker not in ``exclude`` and, with ``avoid_host``, on another host
    exclude: frozenset = frozenset()
    avoid_host: str = ""
    # a REFEREE job: the builds (host, CPU, simulator) of the two parties, which its worker shares with neither
    avoid_builds: frozenset = frozenset()
    case: object = None  # the audit's AuditCase of an AUDIT or REFEREE job

    @classmethod
    def of(cls, wire_id: str, job: SimJob, now: float, **kw) -> "QueuedJob":
        """A job queued under the pool's own id ``wire_id``, with a running future."""
        wire = job.to_wire()
        wire["job_id"] = wire_id
        fut: Future = Future()
        fut.set_running_or_notify_cancel()
        return cls(wire_id, job, wire, fut, now, **kw)


@dataclass(eq=False)
class WorkerState:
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
    book: object = None  # the audit's WorkerAudit of it (what its stats say, its audits)

    @property
    def gpu(self) -> bool:
        """A GPU worker: the only kind that runs a MuJoCo Warp profile's jobs."""
        return self.backend != "mujoco"

    @property
    def host(self) -> str:
        """Its host, from its stats ("" until they arrive)."""
        return self.book.host if self.book is not None else ""

    @property
    def build(self) -> tuple[str, str, str]:
        """What it runs on, from its stats: (host, CPU model, simulator); empty strings until they arrive."""
        b = self.book
        return (b.host, b.cpu_model, b.simulator) if b is not None else ("", "", "")

    @property
    def quarantined(self) -> bool:
        """Quarantined by the audit: it gets no jobs and its answers are dropped."""
        return self.book is not None and self.book.quarantined


class JobQueues:
    """The queued jobs and the dispatch policy over ``workers`` (worker id -> WorkerState, shared with
    the pool); ``options`` a PoolOptions."""

    def __init__(self, options, workers: dict[str, WorkerState]):
        self.options, self.workers = options, workers
        self.cpu: collections.deque[QueuedJob] = collections.deque()
        self.gpu: collections.deque[QueuedJob] = collections.deque()
        self.audit: collections.deque[QueuedJob] = collections.deque()
        self._expiry_checked = float("-inf")

    def of(self, gpu: bool) -> collections.deque:
        return self.gpu if gpu else self.cpu

    def __bool__(self) -> bool:
        return bool(self.cpu or self.gpu or self.audit)

    @property
    def depth(self) -> int:
        """The callers' jobs and relabels waiting (the audit's are not counted)."""
        return len(self.cpu) + len(self.gpu)

    def in_flight_cap(self, w: WorkerState) -> int:
        return w.max_in_flight or self.options.max_in_flight_per_worker

    def queue_of(self, w: WorkerState) -> bool | None:
        """Which queue this worker takes its next batch from (True: the Warp jobs, which a GPU worker
        serves first), or None when neither has a job for it."""
        if w.gpu and self.gpu:
            return True
        return False if self.cpu else None

    def batch_len(self, worker: WorkerState, now: float, gpu: bool = False) -> int:
        """Up to the worker's batch size (``batch_size``, or what a GPU worker asked for) jobs, fewer when
        that would leave free workers idle: spread what is pending over the free slots (batches not yet in
        flight, weighted by batch size), so a short queue still keeps the whole pool busy. Free slots, not
        all of them: with most of the pool busy, the queue waits for few slots and goes in full batches
        (counting busy slots too cut a 128-worker pool's batches to 9 jobs on average)."""
        o = self.options
        queue = self.of(gpu)
        free = sum((w.max_batch or o.batch_size) * (self.in_flight_cap(w) - w.in_flight)
                   for w in self.workers.values() if w.suspended_until <= now and (w.gpu or not gpu))
        size = worker.max_batch or o.batch_size
        share = -(-len(queue) * size // max(1, free))  # this worker's share of the queue, rounded up
        floor = max(1, min(size, o.min_batch * size // o.batch_size))
        return max(1, min(size, len(queue), max(floor, share)))

    def audits_for(self, w: WorkerState, limit: int) -> list[QueuedJob]:
        """Up to ``limit`` queued audit or referee jobs that worker ``w`` may run."""
        out = []
        for j in self.audit:
            if len(out) >= limit:
                break
            if w.worker_id not in j.exclude and (w.gpu or not j.gpu) and not (j.avoid_host and w.host == j.avoid_host) \
                    and w.build not in j.avoid_builds:
                out.append(j)
        return out

    def pick_worker(self, now: float) -> WorkerState | None:
        """The least loaded worker that is free, not suspended or quarantined, and has something to run."""
        ready = [w for w in self.workers.values() if w.in_flight < self.in_flight_cap(w) and w.suspended_until <= now
                 and not w.quarantined and (self.queue_of(w) is not None or self.audits_for(w, 1))]
        return min(ready, key=lambda w: (w.in_flight / self.in_flight_cap(w), w.batches, w.worker_id), default=None)

    def take(self, worker: WorkerState, now: float) -> list[QueuedJob]:
        """The next batch for ``worker``: the audit's jobs it may run first (few: a share of the labels),
        then from the queue it serves."""
        size = worker.max_batch or self.options.batch_size
        batch = self.audits_for(worker, size)
        for j in batch:
            self.audit.remove(j)
        gpu = self.queue_of(worker)
        if gpu is not None and len(batch) < size:
            queue = self.of(gpu)
            batch += [queue.popleft() for _ in range(min(self.batch_len(worker, now, gpu), size - len(batch)))]
        return batch

    def put_back(self, jobs: list[QueuedJob]) -> None:
        """Jobs to try again, ahead of the rest, in their order."""
        self.audit.extendleft(reversed([j for j in jobs if j.role in (AUDIT, REFEREE)]))
        for gpu in (False, True):
            self.of(gpu).extendleft(reversed([j for j in jobs if j.gpu == gpu and j.role in (JOB, RELABEL)]))

    def clear(self) -> list[QueuedJob]:
        """Every queued job, the queues emptied."""
        out = list(self.cpu) + list(self.gpu) + list(self.audit)
        self.cpu.clear()
        self.gpu.clear()
        self.audit.clear()
        return out

    def expire(self, now: float, last_worker_seen: float, skip_audit) -> list[tuple[QueuedJob, Exception]]:
        """Jobs that waited too long without any worker, or past their deadline, taken out of the queues
        with their exception; an audit or referee job that no eligible worker took for
        ``no_worker_timeout_s`` (its other workers left) goes to ``skip_audit(job)``: that audit is
        skipped, nothing fails. The queues are scanned only when something in them can expire (no
        worker, or job deadlines on) and at most every EXPIRY_CHECK_S: a scan per dispatched batch made
        dispatching quadratic in the queue's length."""
        o = self.options
        if now - self._expiry_checked < EXPIRY_CHECK_S:
            return []
        if any(now - j.enqueued > o.no_worker_timeout_s for j in self.audit):
            self._expiry_checked = now
            keep = collections.deque()
            for j in self.audit:
                if now - j.enqueued > o.no_worker_timeout_s:
                    skip_audit(j)
                else:
                    keep.append(j)
            self.audit = keep
        gpu_less = self.gpu and not any(w.gpu for w in self.workers.values())
        if self.workers and not gpu_less and o.job_deadline_s is None:
            return []
        self._expiry_checked = now
        out = []
        for gpu in (False, True):
            queue, keep = self.of(gpu), []
            able = [w for w in self.workers.values() if w.gpu or not gpu]
            what = "GPU simulation worker (simworker serve --backend warp)" if gpu else "simulation worker"
            for j in queue:
                waited_without = now - max(j.enqueued, last_worker_seen)
                if not able and waited_without > o.no_worker_timeout_s:
                    out.append((j, NoWorkersError(
                        f"no {what} on {Keys(o.namespace).prefix} for {o.no_worker_timeout_s:g} s; start one with "
                        f"`simworker serve --connect <endpoint> --namespace {o.namespace}"
                        f"{' --backend warp' if gpu else ''}`")))
                elif o.job_deadline_s is not None and now - j.enqueued > o.job_deadline_s:
                    out.append((j, PoolError(f"job {j.job.job_id}: no result within {o.job_deadline_s:g} s"
                                             + (f" (last problem: {j.last_error})" if j.last_error else ""))))
                else:
                    keep.append(j)
            queue.clear()
            queue.extend(keep)
        return out
