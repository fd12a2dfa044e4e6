"""How many labels per second one SimPool client can dispatch and collect, and the client's CPU per
label, against 8, 32 and 128 workers that answer at once with precomputed results: real Zenoh sessions
on loopback, the real worker protocol (liveliness tokens, job queryables, msgpack job and result
batches), no simulation.

    python benchmarks/pool_dispatch.py [--workers 8 32 128] [--jobs 20000] [--procs 4] [--batch-size 16]
        [--in-flight 2] [--quick]

The instant workers run in ``--procs`` processes (one Zenoh client session each, the workers split
between them: each worker has its own id, token and queryable, as ``simworker serve`` gives it). A job
carries a real configuration (a 16-part hand of examples/make_example.py, ~1000 vertices); a reply
carries a real result (trajectory, final pose), so the bytes per label are a trainer's. The client's CPU
is ``time.process_time()`` of this process (every thread, Zenoh's included) from the first submit to the
last result. ``--quick`` (the test suite's): 8 workers, 2000 jobs.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from protocol import DEEPSIMHO_V1, PROTOCOL_VERSION, Keys, SimJob, SimResult, packb, unpackb  # noqa: E402
from simworker.transport import free_loopback_endpoint, open_session  # noqa: E402


def result_template() -> dict:
    """A real-sized result on the wire (its job id replaced per job)."""
    r = SimResult(job_id="", status="ok", displacement_m=0.004, stable=True, contact=True, penetration_m=0.001,
                  final_trans=np.array([0.0, 0.01, 0.5]), final_rot=np.eye(3), trajectory=np.zeros((10, 3)),
                  profile=DEEPSIMHO_V1.name, profile_hash=DEEPSIMHO_V1.hash, simulator="instant",
                  timing_s={"step": 0.0})
    return r.to_wire()


def instant_workers(endpoint: str, namespace: str, n: int, ready, stop, advertise: dict | None = None) -> None:
    """``n`` workers on one client session, answering every job batch at once; with ``advertise`` their
    stats say so (e.g. ``{"backend": "warp", "max_batch": 64, "max_in_flight": 4}``: a GPU worker)."""
    keys = Keys(namespace)
    session = open_session("client", [endpoint], (), None, retry_s=30)
    # the simulator field says which kind of worker answered (tests/test_pool_dispatch.py routes by it)
    template = {**result_template(), "simulator": f"instant {(advertise or {}).get('backend', 'mujoco')}"}
    handles = []
    for i in range(n):
        wid = f"instant-{os.getpid()}-{i}"
        key = keys.worker_jobs(wid)

        def on_query(q, key=key):
            jobs = unpackb(q.payload.to_bytes())["jobs"]
            results = [{**template, "job_id": j["job_id"]} for j in jobs]
            with q:
                q.reply(key, packb({"v": PROTOCOL_VERSION, "kind": "results", "results": results}))

        handles.append(session.declare_queryable(key, on_query))
        if advertise:
            stats_key = keys.worker_stats(wid)

            def on_stats(q, stats_key=stats_key):
                with q:
                    q.reply(stats_key, json.dumps({"worker_id": wid, **advertise}))

            handles.append(session.declare_queryable(stats_key, on_stats))
        handles.append(session.liveliness().declare_token(keys.worker_alive(wid)))
    ready.set()
    stop.wait()
    for h in handles:
        h.undeclare()
    session.close()


def jobs_for(n: int) -> list[SimJob]:
    from examples.make_example import make_configs

    batch, _ = make_configs(4, 0)
    topo, obj = batch.topology.hash, batch.object.hash
    return [SimJob.of(f"j{i}", hand_verts=batch.hand_verts[i % 4], hand=topo, obj=obj, obj_rot=batch.obj_rot[i % 4],
                      obj_trans=batch.obj_trans[i % 4], profile=DEEPSIMHO_V1) for i in range(n)]


def measure(n_workers: int, jobs: list[SimJob], procs: int, batch_size: int, in_flight: int,
            repeats: int, advertise: dict | None = None) -> dict:
    from trainer.labels.pool import PoolOptions, SimPool

    endpoint, ns = free_loopback_endpoint(), f"dispatch-{os.getpid()}"
    ctx = multiprocessing.get_context("spawn")
    stop = ctx.Event()
    procs = max(1, min(procs, n_workers))
    split = [n_workers // procs + (i < n_workers % procs) for i in range(procs)]
    readies = [ctx.Event() for _ in split]
    pool = SimPool(PoolOptions(namespace=ns, listen=[endpoint], batch_size=batch_size,
                               max_in_flight_per_worker=in_flight))
    workers = [ctx.Process(target=instant_workers, args=(endpoint, ns, k, r, stop, advertise))
               for k, r in zip(split, readies)]
    try:
        for w in workers:
            w.start()
        for r in readies:
            r.wait(60)
        pool.wait_for_workers(n_workers, 60)
        if advertise:  # the pool reads a new worker's stats in the background: let it
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not all(w.described for w in pool._workers.values()):
                time.sleep(0.01)
        rates, cpu = [], []
        for _ in range(repeats + 1):  # the first round warms up (connections, queues): not counted
            t0, c0 = time.perf_counter(), time.process_time()
            futures = pool.submit_many(jobs)
            results = [f.result(timeout=120) for f in futures]
            wall, busy = time.perf_counter() - t0, time.process_time() - c0
            assert [r.job_id for r in results] == [j.job_id for j in jobs] and all(r.status == "ok" for r in results)
            rates.append(len(jobs) / wall)
            cpu.append(busy / len(jobs))
        return {"workers": n_workers, "jobs": len(jobs), "labels_per_s": statistics.median(rates[1:]),
                "client_cpu_us_per_label": 1e6 * statistics.median(cpu[1:]),
                "batches": pool.counts["batches"], "retries": pool.counts["retries"],
                "largest_batch": max(t.n_jobs for t in pool.batch_timings)}
    finally:
        pool.close()
        stop.set()
        for w in workers:
            w.join(30)
            if w.is_alive():
                w.kill()


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--workers", type=int, nargs="+", default=[8, 32, 128])
    ap.add_argument("--jobs", type=int, default=20000)
    ap.add_argument("--procs", type=int, default=4, help="processes holding the instant workers")
    ap.add_argument("--batch-size", type=int, default=16)
    ap.add_argument("--in-flight", type=int, default=2, help="batches in flight per worker")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.quick:
        args.workers, args.jobs, args.repeats = [8], 2000, 1
    jobs = jobs_for(args.jobs)
    payload = len(packb({"jobs": [jobs[0].to_wire()]}))
    rows = []
    print(f"{len(jobs)} jobs of {payload / 1e3:.1f} kB, batches of {args.batch_size}, {args.in_flight} in flight "
          f"per worker, {os.cpu_count()} cpus")
    print(f"{'workers':>8}{'labels/s':>11}{'client us/label':>17}{'batches':>9}{'retries':>9}")
    for n in args.workers:
        row = measure(n, jobs, args.procs, args.batch_size, args.in_flight, args.repeats)
        rows.append(row)
        print(f"{n:>8}{row['labels_per_s']:>11.0f}{row['client_cpu_us_per_label']:>17.1f}{row['batches']:>9}"
              f"{row['retries']:>9}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
