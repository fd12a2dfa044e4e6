"""The pool's audit of its workers: the comparison of two answers and the book of every worker's audits.

A share of the labels the pool returns (``PoolOptions.audit_fraction``) is simulated a second time on
another worker (on another host when the pool has one). Two answers agree when they have the same
status and, when ok, the same stable side and SDs within the tolerance: ``sd_tolerance_m`` or
``sd_rel_tolerance`` of the larger SD, whichever is larger. When they disagree a third
worker referees: the answer it agrees with stands and the other worker is charged with a disagreement;
when it agrees with both or neither, or when there is no third worker, nobody is charged
(``unresolved``). A worker is quarantined when charged ``quarantine_after`` times within its last
``window`` audits, or when its charges are more than honest variation explains (a sequential test:
EVIDENCE_THRESHOLD below), so that one wrong on a tenth of its answers goes as surely as one wrong on
all. A worker's first labels are all audited (its probation: MESH_PROBATION on a mesh), and again after
each charge. Quarantined, it gets no more jobs, its answers still in flight are dropped, and every label
it returned (the book keeps its last ``history``) is simulated again elsewhere: a worker wrong now and then
passes most audits, so a passed audit clears nothing. The new answers go to the pool's relabel listeners
(the label cache replaces its rows).

The tolerance: on one CPU, labels are bit-identical; between CPU kinds they differ in the last bits
(libm and numpy choose their code by the CPU's features) and contact amplifies that, in proportion to
how far the object slides. ``benchmarks/audit_tolerance.py`` measured it on 400 noisy grasps
(docs/operations.md, "The audit"): moving each object by one unit in the last place changed 373 SDs, by
at most 0.05 mm where the grasp was stable and by at most 4.1% of the SD where it was not; no side
flipped. The defaults (1 mm, 10%) are 20x and 2.4x above those.

This module holds no threads and no transport: the pool calls it (:class:`AuditDesk`, the decisions; 
:class:`AuditBook`, the ledger) under its own lock.
"""

from __future__ import annotations

import collections
import dataclasses
import itertools
import logging
import math
import random
import time
from dataclasses import dataclass, field

import numpy as np

from protocol import STATUS_OK, SimJob, SimResult

from .jobqueue import AUDIT, REFEREE, RELABEL, SIMS_COUNTER, QueuedJob, needs_gpu

log = logging.getLogger("trainer.labels.audit")

# |dSD| between two honest answers for the same job; see the module's docstring and docs/operations.md.
DEFAULT_FRACTION = 0.01  # the share of labels audited: small, but on
DEFAULT_SD_TOLERANCE_M = 0.001
DEFAULT_SD_REL_TOLERANCE = 0.10
DEFAULT_WINDOW = 10
DEFAULT_QUARANTINE_AFTER = 3
DEFAULT_HISTORY = 5000
# each worker's first labels to a client are all audited (its probation), whatever the fraction: a worker
# that lies from the start is quarantined on its first answers, not after 3 / fraction of them. On a mesh
# (workers the client did not start) the probation is long enough that a worker wrong on a tenth of its
# answers shows it (3 disagreements expected in 30; P(at least 2) = 0.82), and it starts again after a
# charge; a pool of local workers alone keeps the short one (the user's own processes, usually 2: no referee).
DEFAULT_PROBATION = 3
MESH_PROBATION = 30
# The sequential rule (CUSUM of the log-likelihood ratio per audit): an honest worker disagrees beyond the
# tolerance at a rate of at most HONEST_RATE (the tolerance study: no disagreement in 3,200 pairs of CPU-like
# variants and one-ulp moves, docs/operations.md, whose 95% bound is 3 / 3,200), a faulty one at FAULTY_RATE
# or more (a worker wrong on 3% of its answers). Each charge adds log(FAULTY/HONEST) = 3.4, each passed audit
# log((1 - FAULTY) / (1 - HONEST)) = -0.03, never below 0; at EVIDENCE_THRESHOLD = log(10^5) = 11.5 the
# worker is quarantined: 4 charges close together (within about 70 audits). A worker wrong on every answer
# goes at its 4th, one wrong on a tenth within its first 60 audits in about 9 runs of 10 (the probation
# restarts at each charge, so it stays audited); one honest but at the bound would go once in about 10^5
# audits (the average run length of this CUSUM under the honest rate), an honest one as measured, never.
HONEST_RATE = 1e-3
FAULTY_RATE = 0.03
EVIDENCE_THRESHOLD = math.log(1e5)
CHARGE_EVIDENCE = math.log(FAULTY_RATE / HONEST_RATE)
PASS_EVIDENCE = math.log((1 - FAULTY_RATE) / (1 - HONEST_RATE))


def disagreement(a: SimResult, b: SimResult, sd_tolerance_m: float = DEFAULT_SD_TOLERANCE_M,
                 sd_rel_tolerance: float = DEFAULT_SD_REL_TOLERANCE) -> str | None:
    """Why two answers for the same job disagree, or None when they agree."""
    if a.status != b.status:
        return f"status {a.status} against {b.status}"
    if a.status != STATUS_OK:
        return None
    if bool(a.stable) != bool(b.stable):
        return f"stable {bool(a.stable)} against {bool(b.stable)}"
    d = abs(float(a.displacement_m) - float(b.displacement_m))
    if not d <= max(sd_tolerance_m, sd_rel_tolerance * max(float(a.displacement_m), float(b.displacement_m))):
        # (NaN disagrees too)
        return f"SD {1e3 * a.displacement_m:.3f} against {1e3 * b.displacement_m:.3f} mm"
    return None


@dataclass
class WorkerAudit:
    """One worker's audits, what it says it runs on, and the labels it returned since its last passed
    audit (``history``: (sequence number, job))."""

    worker_id: str
    window: int
    history_len: int
    host: str = ""
    pid: int = 0
    cpu_model: str = ""
    backend: str = ""
    simulator: str = ""
    returned: int = 0  # labels of its that went out
    audited: int = 0  # comparisons it took part in (its label audited, or its answer auditing another's)
    agreed: int = 0
    disagreements: int = 0  # comparisons resolved against it
    unresolved: int = 0
    quarantined: bool = False
    quarantined_after: int = 0  # its audits when it was quarantined
    evidence: float = 0.0  # the sequential rule's statistic (see EVIDENCE_THRESHOLD)
    agreed_since_charge: int = 0  # its record: audits passed since its last charge (kept in the label cache)
    last_charge_unix: float = 0.0  # when it was last charged, here or by another client (0: never)
    probation_from: int = 0  # its probation counts labels returned from this one (after a charge: again)
    history_dropped: int = 0  # labels older than the history kept: they cannot be simulated again
    recent: collections.deque = field(default_factory=collections.deque)  # charged (True) or not, newest last
    history: collections.deque = field(default_factory=collections.deque)

    def __post_init__(self) -> None:
        self.recent = collections.deque(maxlen=self.window)
        self.history = collections.deque(maxlen=self.history_len)

    def charged_recently(self) -> int:
        return sum(self.recent)

    def to_dict(self) -> dict:
        return {"worker_id": self.worker_id, "host": self.host, "pid": self.pid, "cpu_model": self.cpu_model, "backend": self.backend,
                "simulator": self.simulator, "audited": self.audited, "agreed": self.agreed,
                "disagreements": self.disagreements, "unresolved": self.unresolved, "quarantined": self.quarantined,
                "evidence": round(self.evidence, 3),
                "quarantined_after": self.quarantined_after, "unaudited_labels": len(self.history), "history_dropped": self.history_dropped}


@dataclass(eq=False)
class AuditCase:
    """One audited label: the job, the worker that answered it first and its answer, then the auditor's
    and (when they disagree) the referee's."""

    job: SimJob
    first: str
    first_result: SimResult
    first_seq: int
    second: str = ""
    second_result: SimResult | None = None
    second_seq: int = -1


class AuditBook:
    """Per-worker audit ledgers and the pool-wide counts (no locking: the pool holds its lock)."""

    def __init__(self, fraction: float, sd_tolerance_m: float = DEFAULT_SD_TOLERANCE_M,
                 sd_rel_tolerance: float = DEFAULT_SD_REL_TOLERANCE, window: int = DEFAULT_WINDOW,
                 quarantine_after: int = DEFAULT_QUARANTINE_AFTER, history: int = DEFAULT_HISTORY,
                 seed: int | None = None, max_pairs: int = 100_000, logins: bool = False,
                 probation: int = DEFAULT_PROBATION):
        if not 0.0 <= fraction <= 1.0:
            raise ValueError(f"audit_fraction must be in [0, 1], got {fraction!r}")
        if not sd_tolerance_m >= 0.0:
            raise ValueError(f"audit_sd_tolerance_m must be >= 0, got {sd_tolerance_m!r}")
        if not sd_rel_tolerance >= 0.0:
            raise ValueError(f"audit_sd_rel_tolerance must be >= 0, got {sd_rel_tolerance!r}")
        if not 1 <= quarantine_after <= window:
            raise ValueError(f"audit_quarantine_after must be in [1, audit_window={window}], got {quarantine_after!r}")
        if history < 0:
            raise ValueError(f"audit_history must be >= 0, got {history!r}")
        if probation < 0:
            raise ValueError(f"audit_probation must be >= 0, got {probation!r}")
        self.probation = probation
        self.fraction, self.sd_tolerance_m, self.sd_rel_tolerance = fraction, sd_tolerance_m, sd_rel_tolerance
        self.window, self.quarantine_after, self.history = window, quarantine_after, history
        # ``logins``: the mesh proves who answers (a worker id begins with its login and the router lets
        # no login declare another's ids: docs/operations.md, "Identity"), so a quarantine holds for the
        # login, every worker of it now and later (a restarted liar gets a new id, not a new login)
        self.logins = logins
        self.quarantined_logins: set[str] = set()
        self._rng = random.Random(seed)
        self.workers: dict[str, WorkerAudit] = {}
        self.record_listeners: list = []  # fn(record) for every change of a worker's record (the label cache's)
        self.counts = collections.Counter()  # audited, agreed, disagreed, refereed, unresolved, skipped, ...
        self.same_side = collections.Counter()  # over pairs of ok answers: same / differs
        self._dsd_m: collections.deque = collections.deque(maxlen=max_pairs)  # |dSD| of every ok pair

    def worker(self, wid: str) -> WorkerAudit:
        w = self.workers.get(wid)
        if w is None:
            w = self.workers[wid] = WorkerAudit(wid, self.window, self.history)
            if self.login_of(wid) in self.quarantined_logins:
                w.quarantined = True  # a new worker of a quarantined login: trusted with nothing
        return w

    def login_of(self, wid: str) -> str | None:
        """The login a worker id begins with (``<login>.<host>-<pid>-<hex>``), when the mesh proves it."""
        return wid.split(".", 1)[0] if self.logins and "." in wid else None

    def sample(self, wid: str | None = None) -> bool:
        """Whether to audit the label worker ``wid`` just returned: one of its first ``probation``, or
        drawn with probability ``fraction`` (the audit off, fraction 0: never)."""
        if self.fraction <= 0:
            return False
        if wid is not None:
            w = self.worker(wid)
            if w.returned - w.probation_from <= self.probation:
                self.counts["probation"] += 1
                return True
        return self._rng.random() < self.fraction

    def record_label(self, wid: str, seq: int, job: SimJob) -> None:
        """A label that worker ``wid`` returned (to the trainer or to the label cache)."""
        w = self.worker(wid)
        w.returned += 1
        if len(w.history) == w.history.maxlen:
            w.history_dropped += 1
        w.history.append((seq, job))

    def compare(self, case: AuditCase, a: SimResult, b: SimResult) -> str | None:
        """Compare two answers of one case and count the pair; the disagreement or None."""
        why = disagreement(a, b, self.sd_tolerance_m, self.sd_rel_tolerance)
        if a.status == b.status == STATUS_OK:
            self.same_side["same" if bool(a.stable) == bool(b.stable) else "differs"] += 1
            d = abs(float(a.displacement_m) - float(b.displacement_m))
            if math.isfinite(d):
                self._dsd_m.append(d)
        return why

    def passed(self, wid: str, upto_seq: int) -> None:
        """Worker ``wid`` agreed in an audit. Its other labels stay in its history: a worker wrong now and
        then passes most audits, so a passed one proves nothing about the labels around it (``upto_seq``
        is kept for the callers)."""
        w = self.worker(wid)
        w.audited += 1
        w.agreed += 1
        w.recent.append(False)
        w.evidence = max(0.0, w.evidence + PASS_EVIDENCE)
        w.agreed_since_charge += 1
        self._changed(w)

    def unresolved(self, wid: str) -> None:
        w = self.worker(wid)
        w.audited += 1
        w.unresolved += 1
        w.recent.append(False)

    def charge(self, wid: str) -> bool:
        """A disagreement resolved against ``wid``; whether it must be quarantined now: ``quarantine_after``
        charges within its last ``window`` audits, or the sequential rule's evidence over its threshold.
        The charge starts its probation again (its next labels all audited)."""
        w = self.worker(wid)
        w.audited += 1
        w.disagreements += 1
        w.recent.append(True)
        w.evidence += CHARGE_EVIDENCE
        w.probation_from = w.returned
        w.agreed_since_charge = 0
        w.last_charge_unix = max(time.time(), w.last_charge_unix)
        self._changed(w)
        return not w.quarantined and (w.charged_recently() >= self.quarantine_after or w.evidence >= EVIDENCE_THRESHOLD)

    def _changed(self, w: WorkerAudit) -> None:
        for fn in self.record_listeners:
            fn(self.record_of(w.worker_id))

    def record_of(self, wid: str) -> dict:
        """A worker's record, as the label cache and the mesh keep it across clients: the audits it passed
        since its last charge (a record of ``probation`` or more is trusted at the sampled fraction), when
        that charge was, and its evidence."""
        w = self.worker(wid)
        return {"worker_id": wid, "agreed_since_charge": w.agreed_since_charge, "evidence": round(w.evidence, 6),
                "audited": w.audited, "disagreements": w.disagreements, "last_charge_unix": w.last_charge_unix}

    def adopt_record(self, record: dict) -> bool:
        """A record kept by an earlier client or published by another: its evidence carries over; where it
        tells of a charge later than any known here, the worker's record starts again from that one (and
        its probation, unless the record has passed one since); a record since the same charge counts
        its passed audits. The probation is done when the record has ``probation`` passed audits.
        Whether anything changed."""
        try:
            wid, agreed = str(record["worker_id"]), int(record["agreed_since_charge"])
            evidence, charged = float(record["evidence"]), float(record.get("last_charge_unix", 0.0))
        except (KeyError, TypeError, ValueError):
            return False
        w = self.worker(wid)
        before = (w.evidence, w.agreed_since_charge, w.last_charge_unix, w.probation_from)
        w.evidence = max(w.evidence, evidence if math.isfinite(evidence) else 0.0)
        if math.isfinite(charged) and charged > w.last_charge_unix:  # charged elsewhere, after any charge here
            w.last_charge_unix, w.agreed_since_charge = charged, agreed
            if agreed < self.probation:
                w.probation_from = w.returned
        elif charged == w.last_charge_unix:
            w.agreed_since_charge = max(w.agreed_since_charge, agreed)
        if w.agreed_since_charge >= self.probation and w.returned - w.probation_from <= self.probation:
            w.probation_from = w.returned - self.probation - 1  # its record stands for the probation
        return before != (w.evidence, w.agreed_since_charge, w.last_charge_unix, w.probation_from)

    def why_quarantined(self, wid: str) -> str:
        w = self.worker(wid)
        if w.charged_recently() >= self.quarantine_after:
            return f"{w.charged_recently()} of its last {len(w.recent)} audits went against it"
        return (f"{w.disagreements} of its {w.audited} audits went against it, more than honest variation explains "
                f"(evidence {w.evidence:.1f} >= {EVIDENCE_THRESHOLD:.1f})")

    def quarantine(self, wid: str) -> list[SimJob]:
        """Mark ``wid`` quarantined; the jobs of every label it returned (the last ``history``) to simulate again."""
        w = self.worker(wid)
        w.quarantined = True
        w.quarantined_after = w.audited
        if self.login_of(wid):
            self.quarantined_logins.add(self.login_of(wid))
        jobs = [job for _, job in w.history]
        w.history.clear()
        self.counts["quarantined"] += 1
        return jobs

    def summary(self, labels: int) -> dict:
        """The pool-wide figures: comparisons, agreement, |dSD| median and p95 (m), extra simulations and
        their cost in % of the ``labels`` returned, quarantined workers."""
        c = self.counts
        d = np.asarray(self._dsd_m) if self._dsd_m else None
        pairs = self.same_side["same"] + self.same_side["differs"]
        extra = c["audit_sims"] + c["referee_sims"] + c["relabel_sims"]
        return {
            "fraction": self.fraction,
            "sd_tolerance_m": self.sd_tolerance_m,
            "sd_rel_tolerance": self.sd_rel_tolerance,
            "audited": c["audited"],  # labels compared with a second worker's answer
            "agreed": c["agreed"],
            "disagreed": c["disagreed"],
            "refereed": c["refereed"],
            "unresolved": c["unresolved"],
            "skipped": c["skipped"],  # sampled, but no other worker could run it
            "probation": c["probation"],  # of those audited: a worker's first labels, all audited
            "same_side_fraction": None if not pairs else round(self.same_side["same"] / pairs, 6),
            "dsd_median_m": None if d is None else float(np.median(d)),
            "dsd_p95_m": None if d is None else float(np.percentile(d, 95)),
            "extra_sims": extra,
            "audit_sims": c["audit_sims"],
            "referee_sims": c["referee_sims"],
            "relabel_sims": c["relabel_sims"],
            "cost_pct": round(100.0 * extra / labels, 3) if labels else 0.0,
            "corrected": c["corrected"],
            "relabelled": c["relabelled"],
            "quarantined": sorted(w.worker_id for w in self.workers.values() if w.quarantined),
            "workers": {wid: w.to_dict() for wid, w in sorted(self.workers.items())},
        }


class AuditDesk:
    """The audit's decisions, under the pool's lock: which labels are audited and by whom, what a second
    and a third answer mean, whom to quarantine and what to simulate again. ``workers`` and ``queues``
    are the pool's (a dict of WorkerState and its JobQueues); ``new_id()`` names a queued job."""

    def __init__(self, book: AuditBook, workers: dict, queues, new_id, local_only: bool = False):
        self.book, self.workers, self.queues, self._new_id = book, workers, queues, new_id
        self.local_only = local_only  # a pool of local workers alone: its limits are no surprise
        self._label_seq = itertools.count()  # orders the labels workers returned, for the audit's history
        self.listeners: list = []  # relabel listeners: fn(job, result) for every label that replaces one
        self.work = 0  # audit, referee and relabel jobs not yet finished
        self.work_by_role = collections.Counter()  # the same by role (AUDIT, REFEREE, RELABEL)
        self._warned: set[str] = set()  # the limits already warned of
        self.new_quarantines: list[str] = []  # quarantined by this audit, for the pool to publish

    def describe_work(self) -> str:
        """What the unfinished internal jobs are, in words: "2 audits of returned labels in flight", "5 labels
        of a quarantined worker being simulated again", ..."""
        words = {AUDIT: ("audit of a returned label", "audits of returned labels"),
                 REFEREE: ("referee's third simulation of a disagreement", "referees' third simulations of disagreements"),
                 RELABEL: ("label of a quarantined worker being simulated again",
                           "labels of quarantined workers being simulated again")}
        parts = [f"{k} {words[r][k != 1]}" for r in (RELABEL, REFEREE, AUDIT) if (k := self.work_by_role[r]) > 0]
        return ", ".join(parts) or "nothing"

    def label_returned(self, worker, j, r: SimResult) -> None:
        """A label went out (to the caller or a relabel listener): note it in the worker's history and
        maybe audit it."""
        seq = next(self._label_seq)
        self.book.record_label(worker.worker_id, seq, j.job)
        if self.book.fraction > 0 and seq % 256 == 0:  # now and then: the pool's workers change
            self.warn_limits()
        if self.book.sample(worker.worker_id) and not self._queue_check(AuditCase(j.job, worker.worker_id, r, seq), AUDIT,
                                                        {worker.worker_id}, j.gpu):
            self.book.counts["skipped"] += 1

    def answered(self, worker, j, r: SimResult) -> list[tuple[SimJob, SimResult]]:
        """An internal job's answer arrived (a relabel, an audit or a referee); the labels that replace
        ones already returned, for the relabel listeners."""
        if j.role == RELABEL:
            self.book.counts["relabelled"] += 1
            self.label_returned(worker, j, r)
            self.end(j)
            return [(j.job, r)]
        out = self._audit_answer(worker, j, r)
        self.end(j)
        return out

    def end(self, j, count: str | None = None) -> None:
        """An internal job is finished (answered, failed: ``count``, or skipped)."""
        self.work -= 1
        self.work_by_role[j.role] -= 1
        if count:
            self.book.counts[count] += 1
        if not j.future.done():
            j.future.set_result(None)

    def _internal_job(self, job: SimJob, role: str, gpu: bool, **kw):
        self.work += 1
        self.work_by_role[role] += 1
        self.book.counts[SIMS_COUNTER[role]] += 1
        return QueuedJob.of(self._new_id(), job, time.monotonic(), gpu=gpu, role=role, **kw)

    def _queue_check(self, case: AuditCase, role: str, exclude: set, gpu: bool) -> bool:
        """Queue an audit or referee job of ``case`` for a worker not in ``exclude``; False when the pool
        has no such worker now."""
        others = [w for w in self.workers.values() if w.worker_id not in exclude and not w.quarantined
                  and (w.gpu or not gpu)]
        if not others:
            return False
        host = self.book.worker(case.first).host
        avoid = host if role == AUDIT and host and any(w.host and w.host != host for w in others) else ""
        # A referee shares a build (host, CPU, simulator) with neither party where the pool has such a
        # worker: two workers of one bad build must not referee each other.
        builds = frozenset()
        if role == REFEREE:
            parties = {self.workers[x].build for x in exclude if x in self.workers}
            if all(b[0] for b in parties) and any(w.build not in parties for w in others):
                builds = frozenset(parties)
        # The second answer needs the label, not a finite-difference gradient (13x the simulations).
        job = dataclasses.replace(case.job, gradient=False) if case.job.gradient else case.job
        self.queues.audit.append(self._internal_job(job, role, gpu, exclude=frozenset(exclude), avoid_host=avoid,
                                                    avoid_builds=builds, case=case))
        return True

    def _audit_answer(self, worker, j, r: SimResult) -> list[tuple[SimJob, SimResult]]:
        """Compare, charge, maybe quarantine."""
        book, case, wid = self.book, j.case, worker.worker_id
        seq = next(self._label_seq)
        if j.role == AUDIT:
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
            if not self._queue_check(case, REFEREE, {case.first, wid}, j.gpu):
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
            self.quarantine(wrong)
        return out

    def quarantine(self, wid: str, adopted: str = "") -> None:
        """Mark the worker (its WorkerState reads the same book) and queue every label it returned (the last
        ``audit_history``) to be simulated again by another worker. ``adopted``: why, when another
        client's record quarantines it (this audit's own finding is published by the pool)."""
        book = self.book.worker(wid)
        jobs = self.book.quarantine(wid)
        login = self.book.login_of(wid)
        for other in [o for o in self.book.workers.values() if login and o.worker_id != wid and not o.quarantined
                      and self.book.login_of(o.worker_id) == login]:  # its login's other workers with it
            self.quarantine(other.worker_id, adopted=f"the same login ({login}) as {wid}")
        why = adopted or self.book.why_quarantined(wid)
        if not adopted:
            self.new_quarantines.append(wid)
        log.warning("audit: worker %s (host %s, CPU %s, %s) quarantined: %s; "
                    "the %d labels it returned are simulated again elsewhere%s",
                    wid, book.host or "?", book.cpu_model or "?", book.simulator or "?", why, len(jobs),
                    f" ({book.history_dropped} older ones were not kept)" if book.history_dropped else "")
        relabels = {False: [], True: []}
        for job in jobs:
            gpu = needs_gpu(job.profile)
            job = dataclasses.replace(job, gradient=False) if job.gradient else job  # the label, not the gradient
            relabels[gpu].append(self._internal_job(job, RELABEL, gpu, exclude=frozenset({wid})))
        for gpu, js in relabels.items():  # ahead of the callers' queued work, in their order: repairs first
            self.queues.of(gpu).extendleft(reversed(js))

    def lift(self, wid: str) -> bool:
        """End a worker's quarantine (an operator's decision): it gets jobs again, its charges forgotten;
        whether it was quarantined."""
        w = self.book.workers.get(wid)
        if w is None or not w.quarantined:
            return False
        login = self.book.login_of(wid)
        self.book.quarantined_logins.discard(login)
        for o in [o for o in self.book.workers.values() if o is not w and login and o.quarantined
                  and self.book.login_of(o.worker_id) == login]:
            o.quarantined = False
            o.recent.clear()
        w.quarantined = False
        w.recent.clear()
        self.book.counts["lifted"] += 1
        log.warning("audit: the quarantine of worker %s is lifted", wid)
        return True

    def limits(self) -> str | None:
        """Why the audit cannot act now, or None: with fewer than three workers a disagreement has no
        referee (it is only counted, nobody is quarantined); with every worker on one host an audit on
        another host is impossible (a fault of the host's CPU or libraries agrees with itself)."""
        if self.book.fraction <= 0:
            return None
        live = [w for w in self.workers.values() if not w.quarantined]
        if len(live) < 3:
            return (f"{len(live)} worker{'s' if len(live) != 1 else ''} not quarantined: a disagreement has no "
                    "referee, so no worker can be quarantined (start a third)")
        hosts = {w.host for w in live}
        if len(hosts) == 1 and "" not in hosts:
            return f"every worker is on host {next(iter(hosts))}: no label is audited on another host"
        return None

    def warn_limits(self) -> None:
        """Log :meth:`limits` once for each reason it gives: a warning on a mesh, information for a pool
        of local workers only (one host by construction: the user chose it)."""
        why = self.limits()
        if why is not None and why.split(":")[0] not in self._warned:
            self._warned.add(why.split(":")[0])
            log.log(logging.INFO if self.local_only else logging.WARNING, "audit: %s", why)
