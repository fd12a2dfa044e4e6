"""Simulate a whole ConfigBatch in one or several local processes.

Each configuration is simulated independently from a freshly reset state, so the results do not
depend on how rows are split across processes: they are bit-identical for any ``procs``. The object
is decomposed once, in the parent, before any child starts; children stay alive for the whole batch.

Children are forked when that is safe: forking is 3x faster to start than ``spawn`` (which re-imports
MuJoCo, trimesh and libigl in every child), but a process that has opened a Zenoh session must not
fork (docs/facts.md, Zenoh), so once ``zenoh`` has been imported we use ``forkserver`` instead.
"""

from __future__ import annotations

import multiprocessing
import sys
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from protocol import SimProfile, SimResult
from protocol.profile import ENGINE_MUJOCO_WARP

from .configs import ConfigBatch
from .engine import Simulator
from .objects import ObjectMeshError

_worker_sim: Simulator | None = None


def make_simulator(batch: ConfigBatch, cache_dir: Path | None) -> Simulator:
    sim = Simulator(cache_dir)
    sim.add_object(batch.object)
    sim.add_hand_topology(batch.topology)
    return sim


def _init_worker(batch_assets: ConfigBatch, cache_dir: Path | None) -> None:
    global _worker_sim
    _worker_sim = make_simulator(batch_assets, cache_dir)


def _simulate_chunk(jobs) -> list[SimResult]:
    assert _worker_sim is not None
    return [_worker_sim.simulate(j) for j in jobs]


def default_start_method() -> str:
    methods = multiprocessing.get_all_start_methods()
    if "fork" in methods and "zenoh" not in sys.modules:
        return "fork"
    return "forkserver" if "forkserver" in methods else "spawn"


def simulate_configs(
    batch: ConfigBatch,
    profile: SimProfile,
    procs: int = 1,
    cache_dir: Path | None = None,
    progress: Callable[[int], None] | None = None,
    chunk_size: int = 4,
    start_method: str | None = None,
    simulator: Simulator | None = None,
    device: str | None = None,
) -> list[SimResult]:
    """One result per row, in row order. ``progress(n)`` is called as rows finish. ``simulator`` (one
    made by :func:`make_simulator` for this batch) is reused in this process when given. A MuJoCo Warp
    profile runs in this process, in batches of parallel worlds on the Warp ``device`` (``procs`` is
    ignored; raises ``WarpUnavailable`` without the warp extra)."""
    if profile.engine == ENGINE_MUJOCO_WARP:
        return _simulate_warp(batch, profile, cache_dir, progress, simulator, device)
    sim = simulator or make_simulator(batch, cache_dir)
    try:
        sim.prepared_object(profile, batch.object.hash)  # decompose once, before any child starts
    except ObjectMeshError:
        pass  # every row will say why
    jobs = batch.jobs(profile)
    if procs <= 1 or len(jobs) <= 1:
        results = []
        for j in jobs:
            results.append(sim.simulate(j))
            if progress:
                progress(1)
        return results

    # Only the assets travel to the children (no per-row arrays in the initializer).
    assets = ConfigBatch(batch.topology, batch.object, batch.hand_verts[:0], batch.obj_rot[:0], batch.obj_trans[:0],
                         batch.gravity_mps2)
    results: list[SimResult | None] = [None] * len(jobs)
    with ProcessPoolExecutor(
        max_workers=procs,
        mp_context=multiprocessing.get_context(start_method or default_start_method()),
        initializer=_init_worker,
        initargs=(assets, cache_dir),
    ) as pool:
        futures = {}
        for start in range(0, len(jobs), chunk_size):
            futures[pool.submit(_simulate_chunk, jobs[start:start + chunk_size])] = start
        for fut in as_completed(futures):
            start = futures[fut]
            chunk = fut.result()
            results[start:start + len(chunk)] = chunk
            if progress:
                progress(len(chunk))
    return results  # type: ignore[return-value]


def _simulate_warp(batch: ConfigBatch, profile: SimProfile, cache_dir: Path | None,
                   progress: Callable[[int], None] | None, simulator: Simulator | None,
                   device: str | None) -> list[SimResult]:
    from .warp_backend import WarpSimulator

    sim = simulator if isinstance(simulator, WarpSimulator) else WarpSimulator(cache_dir, device=device)
    sim.add_object(batch.object)
    sim.add_hand_topology(batch.topology)
    jobs = batch.jobs(profile)
    results: list[SimResult] = []
    for start in range(0, len(jobs), sim.max_worlds):
        chunk = sim.simulate_batch(jobs[start:start + sim.max_worlds])
        results += chunk
        if progress:
            progress(len(chunk))
    return results
