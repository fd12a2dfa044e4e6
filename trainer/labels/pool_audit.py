"""The audit's side of the pool client (:class:`PoolAudit`, a part of :class:`trainer.labels.pool.SimPool`):
quarantine records shared on the mesh (adopted, lifted, published), the listeners that keep them (the
label cache), and the repairs a command waits for before it writes (``wait_repairs``, ``settle``).

It reads the pool's state under the pool's lock: ``_cond``, ``desk`` and ``audit`` (trainer/labels/audit.py),
``_records``, ``_quarantine_listeners``, ``_board``, ``_audit_board`` and ``_audit_out``
(trainer/labels/quarantine.py), ``corrections`` and
``settled`` (trainer/labels/repairs.py), ``_workers``, ``options``, ``client_id`` and ``submit_many``.
"""

from __future__ import annotations

import logging
import time

from protocol import SimJob, SimResult

from .jobqueue import RELABEL
from .quarantine import make_record
from .repairs import Settled, settle

log = logging.getLogger("trainer.labels.pool")


def _tell(listeners: list, record: dict) -> None:
    """Give a quarantine record to every listener (outside the pool's lock)."""
    for fn in listeners:
        try:
            fn(record)
        except Exception:  # noqa: BLE001 - a listener's bug must not stop the pool
            log.exception("quarantine listener %r failed", fn)


class PoolAudit:
    """Quarantine records and repairs of a SimPool (see the module docstring)."""

    def add_relabel_listener(self, fn) -> None:
        """Call ``fn(job, result)`` (on a pool thread) for every label that replaces one already returned:
        a quarantined worker's labels simulated again, or a label the audit found wrong."""
        with self._cond:
            self.desk.listeners.append(fn)

    def adopt_audit_records(self, records: list[dict]) -> None:
        """Workers' audit records kept by an earlier client (the label cache's): a worker with a record of
        its probation's length is trusted at the sampled fraction at once."""
        with self._cond:
            for r in records:
                self.audit.adopt_record(r)

    def _adopt_mesh_record(self, record: dict) -> None:
        """An audit record another client put on the mesh or holds (trainer/labels/quarantine.py)."""
        with self._cond:
            self.audit.adopt_record(record)

    def _held_records(self) -> list[dict]:
        """The audit records this pool answers the mesh's queries with: every worker it has audited."""
        with self._cond:
            return [self.audit.record_of(wid) for wid, w in sorted(self.audit.workers.items()) if w.audited]

    def _publish_audit_records(self) -> None:
        """Put the records our audit changed (the latest of each worker's), outside the lock."""
        with self._cond:
            out, self._audit_out[:] = list(self._audit_out), []
            if self._closed:  # a batch that ended as the pool closed: its session is gone
                return
        for record in {r["worker_id"]: r for r in out}.values():
            self._audit_board.publish(record)

    def add_audit_record_listener(self, fn) -> None:
        """Call ``fn(record)`` (under the pool's lock) whenever a worker's audit record changes."""
        with self._cond:
            self.audit.record_listeners.append(fn)

    def add_quarantine_listener(self, fn) -> None:
        """Call ``fn(record)`` for every quarantine this pool learns of (its audit's or another client's)
        and every lift (``record["quarantined"]`` False): the label cache keeps them."""
        with self._cond:
            self._quarantine_listeners.append(fn)

    def ask_quarantines(self, timeout_s: float) -> int:
        """Ask the mesh's clients again for the quarantine records they hold (a pool asks once at its
        start); how many answers came."""
        return self._board.ask(timeout_s)

    def quarantine_records(self) -> list[dict]:
        """The records of the workers quarantined now (trainer/labels/quarantine.py)."""
        with self._cond:
            return [dict(r) for wid, r in sorted(self._records.items())]

    def adopt(self, record: dict, publish: bool = False) -> bool:
        """Take another client's record (or one the label cache kept): quarantine the worker here (its
        labels this pool returned are simulated again), or lift its quarantine; whether it changed
        anything. ``publish``: put it on the mesh as well (records from a file)."""
        wid = record["worker_id"]
        with self._cond:
            if record["quarantined"]:
                w = self.audit.worker(wid)
                if w.quarantined:
                    self._records.setdefault(wid, record)
                    return False
                for k in ("host", "cpu_model", "simulator"):
                    setattr(w, k, getattr(w, k) or record.get(k, ""))
                w.pid = w.pid or record.get("pid", 0)
                self._records[wid] = record
                self.desk.quarantine(wid, adopted=f"{record.get('by') or 'another client'} quarantined it"
                                                  f"{': ' + record['reason'] if record.get('reason') else ''}")
            else:
                self._records.pop(wid, None)
                if not self.desk.lift(wid):
                    return False
            listeners = list(self._quarantine_listeners)
            self._cond.notify_all()
        if publish:
            self._board.publish(record)
        _tell(listeners, record)
        return True

    def lift(self, worker_id: str, by: str = "") -> dict:
        """Lift a worker's quarantine here and on every client of the mesh (``trainer quarantine lift``);
        the lift's record."""
        record = {"worker_id": worker_id, "quarantined": False, "by": by or self.client_id, "at_unix": time.time(),
                  "reason": "lifted by an operator"}
        self.adopt(record)
        self._board.publish(record)
        return record

    def _publish_quarantines(self) -> None:
        """Put the records of the workers this pool's audit quarantined (outside the lock)."""
        with self._cond:
            new, self.desk.new_quarantines = self.desk.new_quarantines, []
            records = []
            for wid in new:
                self._records[wid] = r = make_record(self.audit.worker(wid), self.client_id, "the audit: "
                                                     f"{self.audit.worker(wid).charged_recently()} disagreements "
                                                     f"in its last {len(self.audit.worker(wid).recent)} audits")
                records.append(r)
            listeners = list(self._quarantine_listeners)
        for r in records:
            self._board.publish(r)
            _tell(listeners, r)

    def drain_audit(self, timeout_s: float = 60.0) -> bool:
        """Wait until no audit, referee or relabel job is queued or in flight; whether that happened."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self.desk.work:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.1))
            return True

    def wait_repairs(self, timeout_s: float | None = None, why: str = "waiting") -> bool:
        """Wait (up to ``timeout_s``, default ``close_wait_s``) for the audit's jobs still queued or in
        flight while a worker that may run them is there, saying so on the log; whether none is left."""
        limit = self.options.close_wait_s if timeout_s is None else timeout_s
        with self._cond:
            if not self.desk.work:
                return True
            if limit <= 0:
                return False
            # a label of a quarantined worker is a repair (a warning); an audit in flight is routine (info)
            (log.warning if self.desk.work_by_role[RELABEL] else log.info)(
                "%s: up to %g s for the audit's work: %s", why, limit, self.desk.describe_work())
            deadline = time.monotonic() + limit
            while self.desk.work and any(not w.quarantined for w in self._workers.values()):
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, 0.1))
            if self.desk.work:
                log.warning("%s: the audit's work could not finish: %s", why, self.desk.describe_work())
            return not self.desk.work

    def quarantined(self) -> set[str]:
        """The ids of the workers quarantined now."""
        with self._cond:
            return {wid for wid, w in self.audit.workers.items() if w.quarantined}

    def settle(self, jobs: list[SimJob], results: list[SimResult], wait_s: float | None = 0.0,
               timeout_s: float | None = None) -> Settled:
        """Make ``results`` (one per job) safe to write or use (trainer/labels/repairs.py): first wait up to
        ``wait_s`` (None: ``close_wait_s``) for the audit's repairs still running, then give each row the
        audit's correction, simulate again every row a quarantined worker answered, and mark (status error)
        those that could not be. Commands call it before they write; it costs nothing while no worker was
        ever quarantined and nothing was corrected."""
        if wait_s != 0.0:
            self.wait_repairs(wait_s, "before writing")
        if not len(self.corrections) and not self.quarantined():
            return Settled(list(results))
        out = settle(jobs, results, self.corrections, self.quarantined, self.submit_many, timeout_s)
        with self._cond:
            self.settled.update(relabelled=len(out.relabelled), resimulated=len(out.resimulated),
                                unrepaired=len(out.unrepaired))
        return out

