"""The audit's quarantines shared on the mesh, so that one client's finding protects every client.

A worker's record (``deepsimho/<ns>/quarantine/<worker id>``, JSON) says it is quarantined, by which
client, when and why, with what the worker said it runs on. Every pool

- answers queries for the records it holds (its own quarantines and those it adopted), so a client that
  starts later asks once at its start and trusts none of them;
- puts a record when its audit quarantines a worker, and adopts the records others put;
- drops a quarantine when a record says ``"quarantined": false`` (an operator's ``trainer quarantine
  lift``).

The records live as long as some client on the mesh holds them; the label cache file keeps them across
runs (:class:`~trainer.labels.cache.LabelCache`), and a client opened on that file publishes them again.
Workers' audit records (``deepsimho/<ns>/audit/<worker id>``: audits passed since the last charge, when
that was, the sequential rule's evidence) are shared the same way (:class:`AuditRecordBoard`).
A worker cannot put or answer these keys on a secure mesh (deploy/zenoh, the ``trainer`` role only).
"""

from __future__ import annotations

import json
import logging
import time

from .discovery import undeclare

log = logging.getLogger("trainer.labels.quarantine")

STARTUP_QUERY_S = 2.0  # how long a new pool waits for the records held by the clients already there
RECORD_FIELDS = ("worker_id", "quarantined", "by", "at_unix", "reason", "host", "pid", "cpu_model", "simulator",
                 "audited", "disagreements")


def parse_record(payload: bytes, wid: str) -> dict | None:
    """A record from the mesh, its fields checked (the worker id is the key's), or None."""
    try:
        d = json.loads(payload)
    except (ValueError, UnicodeDecodeError):
        return None
    if not isinstance(d, dict) or not isinstance(d.get("quarantined"), bool):
        return None
    out = {"worker_id": wid, "quarantined": d["quarantined"]}
    for k in ("by", "reason", "host", "cpu_model", "simulator"):
        out[k] = str(d.get(k, ""))[:256]
    for k in ("pid", "audited", "disagreements"):
        out[k] = d[k] if isinstance(d.get(k), int) and not isinstance(d.get(k), bool) else 0
    out["at_unix"] = float(d["at_unix"]) if isinstance(d.get("at_unix"), (int, float)) else 0.0
    return out


def make_record(worker, by: str, reason: str, quarantined: bool = True) -> dict:
    """The record of an audit's WorkerAudit ``worker`` (or a lift of it)."""
    return {"worker_id": worker.worker_id, "quarantined": quarantined, "by": by, "at_unix": time.time(),
            "reason": reason, "host": worker.host, "pid": worker.pid, "cpu_model": worker.cpu_model,
            "simulator": worker.simulator, "audited": worker.audited, "disagreements": worker.disagreements}


class RecordBoard:
    """This pool's part in one family of shared per-worker records (``all_key``: ``.../<worker id>``):
    ``on_record(record)`` for every record another client publishes or holds (and for this pool's own);
    ``held()`` gives the records this pool answers queries with; ``parse(payload, wid)`` checks one."""

    what = "records"

    def __init__(self, session, zenoh, all_key: str, key_of, worker_of, parse, on_record, held):
        """Declares its queryable and subscriber; the owner asks the mesh (:meth:`ask`, :func:`ask_all`)."""
        self.session, self._zenoh = session, zenoh
        self._all, self._key_of, self._worker_of, self._parse = all_key, key_of, worker_of, parse
        self._on_record, self._held = on_record, held
        self._queryable = session.declare_queryable(all_key, self._on_query)
        self._sub = session.declare_subscriber(all_key, self._on_sample)

    def ask(self, timeout_s: float = STARTUP_QUERY_S) -> int:
        """Ask the clients on the mesh for the records they hold (waits for their answers); how many."""
        return ask_all([self], timeout_s)[0]

    def _query(self, timeout_s: float):
        """The query for the records the mesh's clients hold, sent; its replies come as they arrive."""
        try:
            return self.session.get(self._all, timeout=timeout_s)
        except Exception as exc:  # noqa: BLE001 - a mesh that denies the key (an older router config): no sharing
            log.warning("%s: could not ask the mesh (%s)", self.what, exc)
            return ()

    def _take_replies(self, replies) -> int:
        n = 0
        try:
            for reply in replies:
                if reply.ok is not None and self._take(str(reply.ok.key_expr), reply.ok.payload.to_bytes()):
                    n += 1
        except Exception as exc:  # noqa: BLE001 - as above
            log.warning("%s: could not ask the mesh (%s)", self.what, exc)
        return n

    def publish(self, record: dict) -> None:
        try:
            self.session.put(self._key_of(record["worker_id"]), json.dumps(record),
                             encoding=self._zenoh.Encoding.APPLICATION_JSON)
        except Exception as exc:  # noqa: BLE001 - the session may be closing, or the key denied
            log.warning("%s of %s not published: %s", self.what, record["worker_id"], exc)

    def _take(self, key: str, payload: bytes) -> bool:
        try:
            wid = self._worker_of(key)
        except ValueError:
            return False
        record = self._parse(payload, wid)
        if record is None:
            log.warning("%s on %s ignored: not a record", self.what, key)
            return False
        self._on_record(record)
        return True

    def _on_sample(self, sample) -> None:
        self._take(str(sample.key_expr), sample.payload.to_bytes())

    def _on_query(self, query) -> None:
        with query:
            for record in self._held():
                try:
                    query.reply(self._key_of(record["worker_id"]), json.dumps(record),
                                encoding=self._zenoh.Encoding.APPLICATION_JSON)
                except Exception:  # noqa: BLE001 - the querier left
                    return

    def close(self) -> None:
        undeclare(self._sub)
        undeclare(self._queryable)


def ask_all(boards: list[RecordBoard], timeout_s: float = STARTUP_QUERY_S) -> list[int]:
    """Ask the mesh for every board's records at once (one wait, not one per board); how many each got."""
    queries = [(b, b._query(timeout_s)) for b in boards]
    return [b._take_replies(q) for b, q in queries]


class QuarantineBoard(RecordBoard):
    """The quarantine records (``quarantine/<worker id>``, :func:`parse_record`)."""

    what = "quarantine records"

    def __init__(self, session, keys, zenoh, on_record, held):
        super().__init__(session, zenoh, keys.all_quarantines, keys.quarantine, keys.quarantined_worker_of,
                         parse_record, on_record, held)


def parse_audit_record(payload: bytes, wid: str) -> dict | None:
    """A worker's audit record from the mesh (AuditBook.record_of), its fields checked, or None."""
    try:
        d = json.loads(payload)
    except (ValueError, UnicodeDecodeError):
        return None
    if not isinstance(d, dict):
        return None
    out = {"worker_id": wid}
    for k in ("agreed_since_charge", "audited", "disagreements"):
        v = d.get(k)
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            return None
        out[k] = v
    for k in ("evidence", "last_charge_unix"):
        v = d.get(k, 0.0)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0 or v == float("inf"):
            return None
        out[k] = float(v)
    return out


class AuditRecordBoard(RecordBoard):
    """Workers' audit records (``audit/<worker id>``, :func:`parse_audit_record`): a worker's record
    before trust, shared so that a client new to the mesh does not put a known worker on probation
    again, and a charge anywhere starts it again everywhere."""

    what = "audit records"

    def __init__(self, session, keys, zenoh, on_record, held):
        super().__init__(session, zenoh, keys.all_audit_records, keys.audit_record, keys.audited_worker_of,
                         parse_audit_record, on_record, held)
