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
    import collections

    from trainer.pool import PoolOptions, SimPool, _Worker

    pool = SimPool.__new__(SimPool)
    pool.options = PoolOptions(batch_size=batch_size, max_in_flight_per_worker=in_flight, min_batch=min_batch)
    pool._workers = {f"w{i}": _Worker(f"w{i}", in_flight=n, max_batch=mb) for i, (n, mb) in enumerate(workers)}
    pool._pending = collections.deque(range(pending))
    return pool._batch_len(pool._workers["w0"], now=0.0)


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
