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
