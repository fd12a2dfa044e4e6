"""Workers found and lost through their liveliness tokens (``deepsimho/<ns>/workers/<id>/alive``), and each
new worker's stats read once: what it runs on (the audit's ledger and its choice of another host) and, for
a GPU worker, the batch size and batches in flight it asks for. Also the pool's own metrics, answered and
put on ``deepsimho/<ns>/clients/<id>/stats``."""

from __future__ import annotations

import json
import threading
import time

from .jobqueue import WorkerState


def undeclare(entity) -> None:
    """Undeclare a subscriber or queryable that may already be gone with the session."""
    try:
        entity.undeclare()
    except Exception:  # noqa: BLE001 - already gone with the session
        pass


class Discovery:
    """Keeps ``workers`` (worker id -> WorkerState, the pool's) current under ``cond`` (the pool's lock,
    notified on every change); ``book`` is the audit's ledger; ``last_seen`` when a worker last appeared."""

    def __init__(self, session, keys, zenoh, cond: threading.Condition, workers: dict, book):
        self.session, self.keys, self._zenoh, self._cond, self.workers, self.book = session, keys, zenoh, cond, workers, book
        self.last_seen = time.monotonic()
        self._sub = session.liveliness().declare_subscriber(keys.all_workers_alive, self._on_liveliness, history=True)

    def _on_liveliness(self, sample) -> None:
        try:
            wid = self.keys.worker_id_of(str(sample.key_expr))
        except ValueError:
            return
        with self._cond:
            if sample.kind == self._zenoh.SampleKind.PUT:
                if wid not in self.workers:
                    self.workers[wid] = WorkerState(wid, book=self.book.worker(wid))
                    self._ask_capacity(wid)
                self.last_seen = time.monotonic()
            else:
                self.workers.pop(wid, None)
            self._cond.notify_all()

    def _ask_capacity(self, wid: str) -> None:
        """Read a new worker's stats once, in the background: host, CPU model, backend and simulator go
        to its ledger; a worker whose ``backend`` is not ``mujoco`` (one GPU simulating many worlds at
        once) gets the ``max_batch`` and ``max_in_flight`` it names; a CPU worker keeps the pool's options."""
        def on_reply(reply) -> None:
            try:
                d = json.loads(reply.ok.payload.to_bytes())
                if not isinstance(d, dict):
                    return
                backend = str(d.get("backend", "mujoco"))
            except Exception:  # noqa: BLE001 - an error reply, an old worker, a malformed answer: defaults
                return
            with self._cond:
                book = self.book.worker(wid)
                book.host, book.cpu_model = str(d.get("host", ""))[:256], str(d.get("cpu_model", ""))[:256]
                book.pid = int(d["pid"]) if isinstance(d.get("pid"), int) else 0
                book.backend, book.simulator = backend[:64], str(d.get("simulator", ""))[:64]
                w = self.workers.get(wid)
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

    def close(self) -> None:
        undeclare(self._sub)


class StatsPublisher:
    """Answers queries for ``stats()`` (a JSON-ready dict) on the client's stats key and puts it there
    every ``every_s`` until ``closed()``; waits on ``cond`` (notified at close)."""

    def __init__(self, session, keys, zenoh, client_id: str, stats, cond: threading.Condition, closed, every_s: float):
        self.session, self._zenoh, self._stats, self._cond, self._closed = session, zenoh, stats, cond, closed
        self.key, self.every_s = keys.client_stats(client_id), every_s
        self._queryable = session.declare_queryable(self.key, self._on_query)
        self._thread = threading.Thread(target=self._loop, name="simpool-stats", daemon=True)
        self._thread.start()

    def _json(self) -> str:
        return json.dumps(self._stats())

    def _on_query(self, query) -> None:
        with query:
            query.reply(self.key, self._json(), encoding=self._zenoh.Encoding.APPLICATION_JSON)

    def _loop(self) -> None:
        while True:
            with self._cond:
                if self._closed():
                    return
                self._cond.wait(self.every_s)
                if self._closed():
                    return
            try:
                self.session.put(self.key, self._json(), encoding=self._zenoh.Encoding.APPLICATION_JSON)
            except Exception:  # noqa: BLE001 - the session may be closing
                return

    def close(self) -> None:
        undeclare(self._queryable)
