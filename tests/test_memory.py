"""A served worker's memory stays flat while clients come and go (each ``trainer label`` run is a new
client). With Zenoh's shared-memory transport on, every new client session left about 16 MiB in the
worker and in the router for good (docs/operations.md); simworker/transport.py turns it off."""

import sys
from pathlib import Path

import numpy as np
import pytest

from protocol import DEEPSIMHO_V1
from trainer.labels.pool import PoolOptions, SimPool
from zenoh_helpers import RouterProcess, WorkerProcess, cube_workload, free_loopback_endpoint, unique_namespace

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from soak import rss_mib  # noqa: E402  (the soak benchmark's reading of VmRSS)

pytestmark = pytest.mark.timeout(300)
CLIENTS, JOBS_PER_CLIENT, WARM_UP = 30, 100, 10


def test_worker_memory_is_flat_over_thousands_of_jobs_from_many_clients(tmp_path):
    ep, ns = free_loopback_endpoint(), unique_namespace()
    router = RouterProcess(ep, tmp_path)
    worker = WorkerProcess(ep, ns, tmp_path)
    batch = cube_workload(JOBS_PER_CLIENT)
    jobs = batch.jobs(DEEPSIMHO_V1)
    worker_mib, router_mib = [], []
    try:
        for c in range(CLIENTS):
            with SimPool(PoolOptions(connect=[ep], namespace=ns)) as pool:
                pool.add_assets(batch.topology, batch.object)
                pool.wait_for_workers(1, 60)
                for j in jobs:
                    j.job_id = f"c{c}-{j.job_id}"
                results = pool.map(jobs)
            assert [r.status for r in results] == ["ok"] * JOBS_PER_CLIENT
            worker_mib.append(rss_mib(worker.pid))
            router_mib.append(rss_mib(router.pid))
    finally:
        worker.stop()
        router.stop()
    x = np.arange(WARM_UP, CLIENTS)
    for name, mib in (("worker", worker_mib), ("router", router_mib)):
        after = np.array(mib[WARM_UP:])
        slope = np.polyfit(x, after, 1)[0]  # MiB per client (100 jobs)
        # The leak grew each by 5-20 MiB per client. Without it the allocator still rises in steps while its
        # heap settles: up to 0.17 MiB per client and 5 MiB over these 20 clients on CI's machine, flat on
        # others. The bounds sit 4-6x above that noise and 5x below the smallest leak seen.
        assert slope < 1.0 and after[-1] - after[0] < 20.0, f"{name} RSS grows: {np.round(mib, 1).tolist()} MiB"
