"""The pool's audit of its workers: the comparison of two answers and the book of every worker's audits.

A share of the labels the pool returns (``PoolOptions.audit_fraction``) is simulated a second time on
another worker (on another host when the pool has one). Two answers agree when they have the same
status and, when ok, the same stable side and SDs within the tolerance: ``sd_tolerance_m`` or
``sd_rel_tolerance`` of the larger SD, whichever is larger. When they disagree a third
worker referees: the answer it agrees with stands and the other worker is charged with a disagreement;
when it agrees with both or neither, or when there is no third worker, nobody is charged
(``unresolved``). A worker charged ``quarantine_after`` times within its last ``window`` audits is
quarantined: the pool sends it no more jobs, drops its answers still in flight, and simulates again
elsewhere every label it returned since its last passed audit (the book keeps up to ``history`` of them
per worker); the new answers go to the pool's relabel listeners (the label cache replaces its rows).

The tolerance: on one CPU, labels are bit-identical; between CPU kinds they differ in the last bits
(libm and numpy choose their code by the CPU's features) and contact amplifies that, in proportion to
how far the object slides. ``benchmarks/audit_tolerance.py`` measured it on 400 noisy grasps
(docs/operations.md, "The audit"): moving each object by one unit in the last place changed 373 SDs, by
at most 0.05 mm where the grasp was stable and by at most 4.1% of the SD where it was not; no side
flipped. The defaults (1 mm, 10%) are 20x and 2.4x above those.

This module holds no threads and no transport: the pool calls it under its own lock.
"""

from __future__ import annotations

import collections
import math
import random
from dataclasses import dataclass, field

import numpy as np

from protocol import STATUS_OK, SimJob, SimResult

# |dSD| between two honest answers for the same job; see the module's docstring and docs/operations.md.
DEFAULT_FRACTION = 0.01  # the share of labels audited: small, but on
DEFAULT_SD_TOLERANCE_M = 0.001
DEFAULT_SD_REL_TOLERANCE = 0.10
DEFAULT_WINDOW = 10
DEFAULT_QUARANTINE_AFTER = 3
DEFAULT_HISTORY = 5000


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
    audited: int = 0  # comparisons it took part in (its label audited, or its answer auditing another's)
    agreed: int = 0
    disagreements: int = 0  # comparisons resolved against it
    unresolved: int = 0
    quarantined: bool = False
    quarantined_after: int = 0  # its audits when it was quarantined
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
                 seed: int | None = None, max_pairs: int = 100_000):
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
        self.fraction, self.sd_tolerance_m, self.sd_rel_tolerance = fraction, sd_tolerance_m, sd_rel_tolerance
        self.window, self.quarantine_after, self.history = window, quarantine_after, history
        self._rng = random.Random(seed)
        self.workers: dict[str, WorkerAudit] = {}
        self.counts = collections.Counter()  # audited, agreed, disagreed, refereed, unresolved, skipped, ...
        self.same_side = collections.Counter()  # over pairs of ok answers: same / differs
        self._dsd_m: collections.deque = collections.deque(maxlen=max_pairs)  # |dSD| of every ok pair

    def worker(self, wid: str) -> WorkerAudit:
        w = self.workers.get(wid)
        if w is None:
            w = self.workers[wid] = WorkerAudit(wid, self.window, self.history)
        return w

    def sample(self) -> bool:
        """Whether to audit the label just returned."""
        return self.fraction > 0 and self._rng.random() < self.fraction

    def record_label(self, wid: str, seq: int, job: SimJob) -> None:
        """A label that worker ``wid`` returned (to the trainer or to the label cache)."""
        w = self.worker(wid)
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
        """Worker ``wid`` agreed in an audit: its labels up to ``upto_seq`` need not be simulated again."""
        w = self.worker(wid)
        w.audited += 1
        w.agreed += 1
        w.recent.append(False)
        while w.history and w.history[0][0] <= upto_seq:
            w.history.popleft()

    def unresolved(self, wid: str) -> None:
        w = self.worker(wid)
        w.audited += 1
        w.unresolved += 1
        w.recent.append(False)

    def charge(self, wid: str) -> bool:
        """A disagreement resolved against ``wid``; whether it must be quarantined now."""
        w = self.worker(wid)
        w.audited += 1
        w.disagreements += 1
        w.recent.append(True)
        return not w.quarantined and w.charged_recently() >= self.quarantine_after

    def quarantine(self, wid: str) -> list[SimJob]:
        """Mark ``wid`` quarantined; the jobs of its labels since its last passed audit (to simulate again)."""
        w = self.worker(wid)
        w.quarantined = True
        w.quarantined_after = w.audited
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
