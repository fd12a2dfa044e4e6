"""What the audit's repairs mean for the rows a caller already has: corrections, and settling a set of rows.

The audit (:mod:`.audit`) replaces labels after they went out: every label a quarantined worker returned
(its last ``audit_history``) is simulated again elsewhere, and a label a referee found wrong is replaced
by the agreed answer. :class:`Corrections` keeps those new answers by the caller's job id, so that any
rows still in the caller's hands can be corrected; :func:`settle` (through ``SimPool.settle``) makes a
list of rows trustworthy before it is written or used: a corrected row takes its correction, a row a
quarantined worker answered (in this run, or a label cache row of a worker quarantined since) is
simulated again by another worker, and a row that cannot be is marked (status ``error``, why) and
counted, never passed on as a label.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
from dataclasses import dataclass, field

from protocol import STATUS_ERROR, SimJob, SimResult

#: rows a settle simulates again, at most this many rounds (a row's new answer may come from a worker
#: quarantined in the meantime)
SETTLE_ROUNDS = 3
#: how a marked row's error begins (status error): the label came from a quarantined worker
UNREPAIRED_PREFIX = "audit: "


@dataclass
class Settled:
    """Rows after :func:`settle`, in the order given, and what was done to them (row indices)."""

    results: list[SimResult]
    relabelled: list[int] = field(default_factory=list)  # took the audit's correction
    resimulated: list[int] = field(default_factory=list)  # a quarantined worker's answer, simulated again now
    unrepaired: list[int] = field(default_factory=list)  # still a quarantined worker's: marked error
    quarantined: list[str] = field(default_factory=list)  # the workers whose rows these were

    @property
    def changed(self) -> list[int]:
        """Every row whose label differs from the one first returned (sorted)."""
        return sorted(set(self.relabelled) | set(self.resimulated) | set(self.unrepaired))

    def summary(self) -> str:
        """One line for a command's summary, or "" when nothing was done."""
        if not self.changed:
            return ""
        who = f" (quarantined: {', '.join(self.quarantined)})" if self.quarantined else ""
        return (f"audit repairs: {len(self.relabelled)} rows took the audit's correction, {len(self.resimulated)} "
                f"simulated again, {len(self.unrepaired)} could not be and are marked error{who}")


def unrepaired_result(r: SimResult, why: str) -> SimResult:
    """``r`` marked as a row whose label cannot be trusted: status error, NaN metrics, the reason."""
    return SimResult(job_id=r.job_id, status=STATUS_ERROR, error=UNREPAIRED_PREFIX + why, profile=r.profile,
                     profile_hash=r.profile_hash, simulator=r.simulator, worker_id=r.worker_id)


def is_unrepaired(r: SimResult) -> bool:
    """Whether ``r`` is a row :func:`settle` marked (a quarantined worker's label, not simulated again)."""
    return r.status == STATUS_ERROR and r.error.startswith(UNREPAIRED_PREFIX)


class Corrections:
    """The audit's replacement labels, by the caller's job id (the newest ``limit`` kept); thread-safe."""

    def __init__(self, limit: int = 100_000):
        self._by_id: collections.OrderedDict[str, tuple[SimJob, SimResult]] = collections.OrderedDict()
        self._lock = threading.Lock()
        self.limit = limit

    def add(self, job: SimJob, result: SimResult) -> None:
        with self._lock:
            self._by_id.pop(job.job_id, None)
            self._by_id[job.job_id] = (job, result)
            while len(self._by_id) > self.limit:
                self._by_id.popitem(last=False)

    def get(self, job: SimJob) -> SimResult | None:
        """The correction of ``job``'s label, when one is known for this very job (the same id and content)."""
        with self._lock:
            got = self._by_id.get(job.job_id)
        if got is None:
            return None
        fixed_job, result = got
        if fixed_job is not job:
            from .jobs import job_key

            if job_key(fixed_job) != job_key(job):  # another caller's job of the same id
                return None
        return result

    def __len__(self) -> int:
        with self._lock:
            return len(self._by_id)

    def __contains__(self, job_id: str) -> bool:
        with self._lock:
            return job_id in self._by_id


def settle(jobs: list[SimJob], results: list[SimResult], corrections: Corrections, quarantined, resubmit,
           timeout_s: float | None = None) -> Settled:
    """Correct ``results`` (one per job): see the module's docstring. ``quarantined()`` gives the ids of
    the workers quarantined now; ``resubmit(jobs)`` the futures of jobs simulated again (not from a cache);
    ``timeout_s`` bounds each wait for one."""
    if len(jobs) != len(results):
        raise ValueError(f"settle: {len(jobs)} jobs but {len(results)} results")
    out = Settled(list(results))
    relabelled, resimulated = set(), set()
    for _ in range(SETTLE_ROUNDS):
        bad = quarantined()
        redo = []
        for i, job in enumerate(jobs):
            fixed = None if i in resimulated else corrections.get(job)
            if fixed is not None and fixed is not out.results[i] and fixed.worker_id not in bad:
                if job.gradient:  # a correction is the label alone (relabels skip the gradient): run it again
                    redo.append(i)
                    continue
                out.results[i] = dataclasses.replace(fixed, job_id=out.results[i].job_id or job.job_id)
                relabelled.add(i)
            if out.results[i].worker_id and out.results[i].worker_id in bad:
                redo.append(i)
        if not redo:
            break
        futures = resubmit([jobs[i] for i in redo])
        for i, f in zip(redo, futures):
            try:
                out.results[i] = f.result(timeout_s)
                resimulated.add(i)
            except Exception:  # noqa: BLE001 - the pool's error: the row stays a quarantined worker's, marked below
                pass
    bad = quarantined()
    for i, r in enumerate(out.results):
        if r.worker_id and r.worker_id in bad:
            out.quarantined.append(r.worker_id)
            out.results[i] = unrepaired_result(r, f"the label came from worker {r.worker_id}, quarantined by the "
                                                  "audit, and could not be simulated again")
            out.unrepaired.append(i)
    out.resimulated = sorted(resimulated - set(out.unrepaired))
    out.relabelled = sorted(relabelled - resimulated - set(out.unrepaired))
    out.quarantined = sorted(set(out.quarantined) | {results[i].worker_id for i in out.changed
                                                      if results[i].worker_id in bad})
    return out



def audit_lines(audit: dict) -> list[str]:
    """What a command's summary says of the audit (``SimPool.stats()["audit"]``): what it repaired in the
    command's outputs and whom it quarantined, and why it cannot act where it cannot."""
    out = audit.get("outputs", {})
    lines = []
    if audit["quarantined"] or any(out.values()):
        lines.append(f"audit: {audit['audited']} labels audited, quarantined: {', '.join(audit['quarantined']) or 'none'}"
                     f"; in the outputs {out.get('relabelled', 0)} rows took the audit's correction, "
                     f"{out.get('resimulated', 0)} were simulated again, {out.get('unrepaired', 0)} could not be "
                     "and are marked error")
    if audit.get("cannot_act"):
        lines.append(f"audit: cannot act: {audit['cannot_act']}")
    return lines


def settle_rows(labels, jobs: list[SimJob], results: list[SimResult], wait_s: float | None = 0.0) -> Settled:
    """``labels.settle`` (a SimPool or a CachedLabeller) where it has one, else the rows unchanged."""
    fn = getattr(labels, "settle", None)
    return fn(jobs, results, wait_s) if fn is not None else Settled(list(results))


def collect(labels, jobs: list[SimJob], futures, wait_s: float | None = 0.0) -> list[SimResult]:
    """The results of ``futures`` (one per job), settled (:func:`settle_rows`)."""
    return settle_rows(labels, jobs, [f.result() for f in futures], wait_s).results
