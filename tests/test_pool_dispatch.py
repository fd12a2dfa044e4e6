"""benchmarks/pool_dispatch.py --quick: one client against 8 instant workers over real Zenoh sessions
(every result comes back, for its own job, with no retry); its figures are printed, not asserted."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

pytestmark = pytest.mark.timeout(180)


def test_the_dispatch_benchmark_runs_quick(capsys):
    import pool_dispatch

    (row,) = pool_dispatch.main(["--quick"])
    assert row["workers"] == 8 and row["jobs"] == 2000 and row["retries"] == 0
    assert row["batches"] >= 2 * 2000 // 16  # two rounds (warm-up + 1), batches of at most 16
    assert row["labels_per_s"] > 0 and row["client_cpu_us_per_label"] > 0
    assert "labels/s" in capsys.readouterr().out


def test_a_gpu_worker_gets_the_batch_size_and_in_flight_it_asks_for():
    import pool_dispatch

    jobs = pool_dispatch.jobs_for(512)
    gpu = pool_dispatch.measure(2, jobs, 1, 16, 2, 1, advertise={"backend": "warp", "max_batch": 128, "max_in_flight": 2})
    assert gpu["largest_batch"] == 128 and gpu["retries"] == 0  # 512 jobs over 2 x 2 slots of 128
    cpu = pool_dispatch.measure(2, jobs, 1, 16, 2, 1, advertise={"backend": "mujoco", "max_batch": 128,
                                                                   "max_in_flight": 2})
    assert cpu["largest_batch"] == 16  # a CPU worker keeps the pool's own batch size


def _policy(pending: int, workers: list[tuple[int, int | None]], batch_size=16, in_flight=2, min_batch=4):
    """The pool's batch length for its first worker, given ``pending`` jobs and workers as (batches in
    flight, max_batch): the policy alone, on a pool object without a session."""

    from trainer.labels.jobqueue import JobQueues, WorkerState
    from trainer.labels.pool import PoolOptions

    workers = {f"w{i}": WorkerState(f"w{i}", in_flight=n, max_batch=mb, backend="warp" if mb else "mujoco")
               for i, (n, mb) in enumerate(workers)}
    queues = JobQueues(PoolOptions(batch_size=batch_size, max_in_flight_per_worker=in_flight, min_batch=min_batch),
                       workers)
    queues.cpu.extend(range(pending))
    return queues.batch_len(workers["w0"], now=0.0)


def test_the_batch_policy_fills_batches_when_the_pool_is_busy_and_spreads_a_short_queue():
    idle = [(0, None)] * 8  # 8 idle workers: 16 free slots of 16 jobs
    assert _policy(1000, idle) == 16  # a long queue: full batches
    assert _policy(128, idle) == 8  # a short one is spread over every free slot (128 / 16)
    assert _policy(20, idle) == 4  # but never below min_batch while the queue has that many
    assert _policy(3, idle) == 3
    # 127 of 128 workers busy: the few free slots take full batches (busy slots do not count)
    assert _policy(200, [(0, None)] + [(2, None)] * 127) == 16
    # a GPU worker that asked for 128-job batches gets a floor scaled with it
    assert _policy(40, [(0, 128), (0, None)], min_batch=4) == 32


def test_warp_profile_jobs_go_to_gpu_workers_only():
    """A pool of a CPU worker and a GPU worker (as their stats say): jobs of the deepsimho-v1-warp profile
    reach the GPU worker alone (a CPU worker would answer them with an error), the others either."""
    import multiprocessing
    import os

    import pool_dispatch

    from protocol import DEEPSIMHO_V1_WARP, SimJob
    from simworker.transport import free_loopback_endpoint
    from trainer.labels.pool import PoolOptions, SimPool

    ep, ns = free_loopback_endpoint(), f"route-{os.getpid()}"
    ctx = multiprocessing.get_context("spawn")
    stop, readies = ctx.Event(), [ctx.Event(), ctx.Event()]
    kinds = [{"backend": "mujoco", "max_batch": 16, "max_in_flight": 2},
             {"backend": "warp", "max_batch": 8, "max_in_flight": 2}]
    procs = [ctx.Process(target=pool_dispatch.instant_workers, args=(ep, ns, 1, r, stop, k)) for r, k in zip(readies, kinds)]
    cpu_jobs = pool_dispatch.jobs_for(200)
    warp_jobs = [SimJob(**{**j.__dict__, "job_id": f"w{i}", "profile": DEEPSIMHO_V1_WARP.name,
                           "profile_hash": DEEPSIMHO_V1_WARP.hash}) for i, j in enumerate(pool_dispatch.jobs_for(200))]
    with SimPool(PoolOptions(namespace=ns, listen=[ep])) as pool:
        for p in procs:
            p.start()
        try:
            for r in readies:
                assert r.wait(60)
            pool.wait_for_workers(2, 60)
            mixed = [j for pair in zip(cpu_jobs, warp_jobs) for j in pair]
            got = pool.map(mixed)
        finally:
            stop.set()
            for p in procs:
                p.join(30)
    by = {r.job_id: r.simulator for r in got}
    assert {by[j.job_id] for j in warp_jobs} == {"instant warp"}
    assert {by[j.job_id] for j in cpu_jobs} <= {"instant warp", "instant mujoco"}
    assert "instant mujoco" in {by[j.job_id] for j in cpu_jobs}  # the CPU worker was used for its jobs
