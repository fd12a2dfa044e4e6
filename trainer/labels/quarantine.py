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


class QuarantineBoard:
    """This pool's part in the shared records: ``on_record(record)`` for every record another client
    publishes or holds (and for this pool's own, which it ignores as already known); ``held()`` gives
    the records this pool answers queries with."""

    def __init__(self, session, keys, zenoh, on_record, held):
        self.session, self.keys, self._zenoh, self._on_record, self._held = session, keys, zenoh, on_record, held
        self._queryable = session.declare_queryable(keys.all_quarantines, self._on_query)
        self._sub = session.declare_subscriber(keys.all_quarantines, self._on_sample)
        self.ask()

    def ask(self, timeout_s: float = STARTUP_QUERY_S) -> int:
        """Ask the clients on the mesh for the records they hold (waits for their answers); how many."""
        n = 0
        try:
            for reply in self.session.get(self.keys.all_quarantines, timeout=timeout_s):
                if reply.ok is not None and self._take(str(reply.ok.key_expr), reply.ok.payload.to_bytes()):
                    n += 1
        except Exception as exc:  # noqa: BLE001 - a mesh that denies the key (an older router config): no sharing
            log.warning("quarantine records: could not ask the mesh (%s)", exc)
        return n

    def publish(self, record: dict) -> None:
        try:
            self.session.put(self.keys.quarantine(record["worker_id"]), json.dumps(record),
                             encoding=self._zenoh.Encoding.APPLICATION_JSON)
        except Exception as exc:  # noqa: BLE001 - the session may be closing, or the key denied
            log.warning("quarantine record of %s not published: %s", record["worker_id"], exc)

    def _take(self, key: str, payload: bytes) -> bool:
        try:
            wid = self.keys.quarantined_worker_of(key)
        except ValueError:
            return False
        record = parse_record(payload, wid)
        if record is None:
            log.warning("quarantine record on %s ignored: not a record", key)
            return False
        self._on_record(record)
        return True

    def _on_sample(self, sample) -> None:
        self._take(str(sample.key_expr), sample.payload.to_bytes())

    def _on_query(self, query) -> None:
        with query:
            for record in self._held():
                try:
                    query.reply(self.keys.quarantine(record["worker_id"]), json.dumps(record),
                                encoding=self._zenoh.Encoding.APPLICATION_JSON)
                except Exception:  # noqa: BLE001 - the querier left
                    return

    def close(self) -> None:
        undeclare(self._sub)
        undeclare(self._queryable)
