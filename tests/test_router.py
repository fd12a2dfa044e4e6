"""The router's behaviour, pinned: a router killed mid-run and restarted, and a mesh of two routers, with
router processes (``simworker router``), worker processes and ``trainer label`` as an operator runs them."""

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import zenoh

from protocol import DEEPSIMHO_V1, Keys
from simworker.batch import simulate_configs
from simworker.configs import save_configs
from simworker.transport import make_config
from trainer.labels.pool import PoolOptions, SimPool
from test_pool import assert_same_results
from zenoh_helpers import RouterProcess, WorkerProcess, cube_workload, free_loopback_endpoint, unique_namespace, wait_until

pytestmark = pytest.mark.timeout(300)
DEPLOY = Path(__file__).resolve().parents[1] / "deploy"


def worker_jobs(endpoint: str, namespace: str) -> dict[str, int]:
    """Each worker's job count, from its stats, through the router at ``endpoint``."""
    s = zenoh.open(make_config("client", [endpoint]))
    try:
        return {d["worker_id"]: d["jobs"] for d in (json.loads(r.ok.payload.to_bytes())
                                                     for r in s.get(Keys(namespace).all_workers_stats, timeout=3)
                                                     if r.ok is not None)}
    finally:
        s.close()


def test_router_killed_mid_label_and_restarted_loses_nothing(tmp_path):
    ep, ns = free_loopback_endpoint(), unique_namespace()
    batch = cube_workload(400, seed=5)
    cfg = tmp_path / "configs.npz"
    save_configs(cfg, batch)
    offline = subprocess.run([sys.executable, "-m", "simworker", "simulate", str(cfg), "--out", str(tmp_path / "sim.npz"),
                              "--quiet"], capture_output=True, text=True, timeout=180)
    assert offline.returncode == 0, offline.stderr
    router = RouterProcess(ep, tmp_path)
    worker = WorkerProcess(ep, ns, tmp_path)
    label = None
    try:
        wait_until(lambda: worker_jobs(ep, ns), 60, "the worker behind the router")
        label = subprocess.Popen([sys.executable, "-m", "trainer", "label", str(cfg), "--out", str(tmp_path / "pool.npz"),
                                  "--connect", ep, "--namespace", ns, "--no-worker-timeout", "120", "--quiet"],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # mid-run: the worker has answered some batches, far from all
        wait_until(lambda: sum(worker_jobs(ep, ns).values()) >= 64, 120, "the first labels", poll_s=0.05)
        router.kill()
        assert label.poll() is None, "the label job ended before the router was killed"
        time.sleep(3.0)
        router.start()  # same endpoint; the worker and the trainer reconnect by themselves
        out, err = label.communicate(timeout=240)
        assert label.returncode == 0, err
    finally:
        if label is not None and label.poll() is None:
            label.kill()
        worker.stop()
        router.stop()
    # every label arrived, byte for byte what the simulator gives offline
    assert (tmp_path / "sim.npz").read_bytes() == (tmp_path / "pool.npz").read_bytes()


def render_router_b(tmp_path: Path, listen: str, router_a: str) -> Path:
    text = (DEPLOY / "zenoh" / "router-b.json5").read_text()
    for old, new in (("tcp/[::]:7447", listen), ("tcp/router-a:7447", router_a)):
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "router-b.json5"
    path.write_text(text)
    return path


def test_a_router_mesh_serves_and_survives_losing_one_router(tmp_path):
    ep_a, ep_b, ns = free_loopback_endpoint(), free_loopback_endpoint(), unique_namespace()
    a = RouterProcess(ep_a, tmp_path)
    b = RouterProcess(ep_b, tmp_path, config=render_router_b(tmp_path, ep_b, ep_a))
    on_b = WorkerProcess(ep_b, ns, tmp_path)
    on_a = None
    batch = cube_workload(500, seed=6)
    jobs = batch.jobs(DEEPSIMHO_V1)
    want = simulate_configs(batch, DEEPSIMHO_V1)
    try:
        with SimPool(PoolOptions(connect=[ep_a], namespace=ns, batch_size=4, no_worker_timeout_s=120)) as pool:
            pool.add_assets(batch.topology, batch.object)
            # the trainer on router A reaches a worker on router B
            pool.wait_for_workers(1, 60)
            assert_same_results(pool.map(jobs[:40]), want[:40])
            on_a = WorkerProcess(ep_a, ns, tmp_path)
            pool.wait_for_workers(2, 60)
            futures = pool.submit_many(jobs)
            wait_until(lambda: pool.counts["done"] >= 200, 120, "labels from both routers' workers", poll_s=0.02)
            served = worker_jobs(ep_a, ns)
            assert len(served) == 2 and min(served.values()) > 0, served  # both workers took batches
            b.kill()  # router B and every batch its worker held are gone
            got = [f.result(timeout=240) for f in futures]
            stats = pool.stats()
        assert stats["failed"] == 0 and stats["retries"] >= 1, stats  # B's batches went again, to A's worker
        assert_same_results(got, want)
    finally:
        for w in (on_a, on_b):
            if w is not None:
                w.stop()
        b.stop()
        a.stop()
