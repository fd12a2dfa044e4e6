"""The worker's message handling, independent of Zenoh: request bytes in, reply bytes out.

``JobService.handle`` never raises. A request that is not a job batch at all (not msgpack, wrong
protocol version, no job list, too large) gets an error reply naming the problem; inside a valid
batch, every job gets exactly one result, in order: malformed jobs and jobs whose assets cannot be
found get ``status="error"``, bad values ``"invalid"``, and the rest are simulated.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from protocol import (
    DEFAULT_LIMITS,
    Decomposition,
    STATUS_ERROR,
    CodecError,
    HandTopology,
    JobProblem,
    Limits,
    ObjectMesh,
    ProtocolError,
    SimJob,
    SimResult,
    asset_from_wire,
    error_to_wire,
    jobs_from_wire,
    packb,
    result_batch_to_wire,
    unpackb,
)

from .decompose import from_decomposition
from .engine import SIMULATOR, Simulator
from .stats import WorkerStats

# Asset bytes fetched by content hash, or None when nobody has it.
AssetFetcher = Callable[[str], "bytes | None"]
# How long a failed asset lookup is remembered, so a flood of bad hashes costs one lookup each.
NEGATIVE_ASSET_TTL_S = 5.0


class JobService:
    def __init__(self, simulator: Simulator, fetch_asset: AssetFetcher | None, stats: WorkerStats,
                 limits: Limits = DEFAULT_LIMITS):
        self.sim = simulator
        self.fetch_asset = fetch_asset
        self.stats = stats
        self.limits = limits
        self._missing: dict[str, float] = {}
        self.simulator = getattr(simulator, "simulator", SIMULATOR)  # what the error results name
        if fetch_asset is not None and simulator.fetch_pieces is None:
            simulator.fetch_pieces = self._fetch_pieces

    def _fetch_pieces(self, key: str):
        """A decomposition that someone on the network already computed, or None."""
        data = self.fetch_asset(key)
        if data is None:
            return None
        try:
            dec = Decomposition.from_wire(unpackb(data, self.limits), "decomposition.", self.limits)
        except ProtocolError:
            return None  # compute it ourselves
        if dec.key != key:
            return None
        self.stats.asset_fetches += 1
        return from_decomposition(dec)

    # ------------------------------------------------------------------ assets

    def _ensure_asset(self, h: str) -> str | None:
        """Make asset ``h`` known to the simulator; return why it cannot be, or None."""
        if h in self.sim.objects or h in self.sim.topologies:
            self.stats.asset_hits += 1
            return None
        self.stats.asset_misses += 1
        now = time.monotonic()
        if self._missing.get(h, 0.0) > now:
            return f"unknown asset {h}: nobody serves it (looked up less than {NEGATIVE_ASSET_TTL_S:g} s ago)"
        if self.fetch_asset is None:
            return f"unknown asset {h}"
        data = self.fetch_asset(h)
        self.stats.asset_fetches += 1
        if data is None:
            self._missing[h] = now + NEGATIVE_ASSET_TTL_S
            return f"unknown asset {h}: nobody serves it"
        try:
            asset = asset_from_wire(unpackb(data, self.limits), self.limits)
        except ProtocolError as exc:
            self._missing[h] = now + NEGATIVE_ASSET_TTL_S
            return f"asset {h} is malformed: {exc}"
        if asset.hash != h:  # nothing on the wire is trusted, not even a content-addressed asset
            self._missing[h] = now + NEGATIVE_ASSET_TTL_S
            return f"asset {h} does not match its content (hash {asset.hash})"
        if isinstance(asset, ObjectMesh):
            self.sim.add_object(asset)
        elif isinstance(asset, HandTopology):
            self.sim.add_hand_topology(asset)
        return None

    # ------------------------------------------------------------------ requests

    def handle(self, payload: bytes, arrived: float | None = None) -> tuple[bool, bytes]:
        """(True, result batch) or (False, error reply)."""
        arrived = time.monotonic() if arrived is None else arrived
        try:
            items = jobs_from_wire(unpackb(payload, self.limits), self.limits)
        except ProtocolError as exc:  # CodecError included
            self.stats.bad_messages += 1
            return False, packb(error_to_wire(str(exc)))
        t0 = time.monotonic()
        results: list[SimResult | None] = []
        runnable: list[tuple[int, SimJob]] = []
        for item in items:
            if isinstance(item, JobProblem):
                results.append(SimResult(job_id=item.job_id, status=STATUS_ERROR, error=str(item.error),
                                         simulator=self.simulator))
                continue
            problem = next(filter(None, (self._ensure_asset(h) for h in (item.hand_topology, item.object))), None)
            if problem:
                results.append(SimResult(job_id=item.job_id, status=STATUS_ERROR, error=problem, profile=item.profile,
                                         profile_hash=item.profile_hash, simulator=self.simulator))
                continue
            results.append(None)
            runnable.append((len(results) - 1, item))
        # A batch-capable simulator (the Warp backend) gets the whole batch at once; the CPU one job by job.
        simulate_batch = getattr(self.sim, "simulate_batch", None)
        jobs = [job for _, job in runnable]
        done = simulate_batch(jobs) if simulate_batch else [self.sim.simulate(job) for job in jobs]
        for (i, _), r in zip(runnable, done):
            results[i] = r
        self.stats.decompositions = dict(self.sim.decompositions)
        self.stats.record_batch(results, arrived, time.monotonic() - t0)
        timing = {"queued": t0 - arrived, "handle": time.monotonic() - t0}
        try:
            return True, packb(result_batch_to_wire(results, timing), self.limits)
        except CodecError as exc:  # e.g. a result batch over the size limit
            return False, packb(error_to_wire(f"results could not be encoded: {exc}"))
