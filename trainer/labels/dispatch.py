"""One batch of jobs to one worker, as a Zenoh query on its jobs key, and where the batch's time went."""

from __future__ import annotations

import time
from dataclasses import dataclass

from protocol import PROTOCOL_VERSION, CodecError, ProtocolError, SimResult, error_from_wire, packb, results_from_wire, unpackb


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


def send_batch(session, zenoh, key: str, wires: list[dict], worker_id: str, timeout_s: float, done) -> None:
    """Send the jobs ``wires`` to a worker's jobs ``key``; ``done(got, error, retry, timed_out, timing)``
    once the query ends (on a Zenoh thread; here when it cannot be sent): ``got`` the results by wire id,
    ``error`` why some are missing ("" when none is), ``retry`` whether another worker may try them,
    ``timed_out`` whether the worker took too long, ``timing`` a BatchTiming or None."""
    t0 = time.perf_counter()
    try:
        payload = packb({"v": PROTOCOL_VERSION, "kind": "jobs", "jobs": wires})
    except CodecError as exc:
        done({}, f"jobs could not be encoded: {exc}", False, False, None)
        return
    timing = BatchTiming(len(wires), time.perf_counter() - t0, 0.0)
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
                state["error"] = f"malformed reply from worker {worker_id}: {exc}"
        else:
            raw = reply.err.payload.to_bytes()
            try:
                state["error"], state["retry"] = error_from_wire(unpackb(raw))
            except ProtocolError:
                text = raw.decode("utf-8", "replace")
                state["error"] = f"worker {worker_id}: {text}"
                state["timed_out"] = "timeout" in text.lower()
        timing.decode_s += time.perf_counter() - t

    def on_done() -> None:
        timing.round_trip_s = time.perf_counter() - sent
        timing.sim_s = sum(r.worker_s for r in got.values())
        error = state["error"] or ("" if got else f"worker {worker_id} ended the query without a reply")
        done(got, error, state["retry"], state["timed_out"], timing)

    sent = time.perf_counter()
    try:
        session.get(key, zenoh.handlers.Callback(on_reply, on_done), payload=payload, timeout=timeout_s)
    except Exception as exc:  # noqa: BLE001 - e.g. session closed
        done({}, f"query could not be sent: {exc}", True, False, None)
