"""The worker pool over real Zenoh sessions and real `simworker serve` processes on 127.0.0.1."""

import json
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from malformed import batch as job_batch
from malformed import cases, valid_job
from protocol import DEEPSIMHO_V1, Keys, error_from_wire, packb, results_from_wire, unpackb
from simworker.batch import simulate_configs
from simworker.configs import save_configs
from simworker.results import results_to_arrays
from trainer.labels.pool import NoWorkersError, PoolOptions, SimPool
from zenoh_helpers import WorkerProcess, cube_workload, free_loopback_endpoint, unique_namespace, wait_until

pytestmark = pytest.mark.timeout(240)


@pytest.fixture
def endpoint():
    return free_loopback_endpoint()


@pytest.fixture
def namespace():
    return unique_namespace()


@pytest.fixture
def workers(tmp_path):
    started = []

    def start(endpoint, namespace, *extra, procs=1):
        w = WorkerProcess(endpoint, namespace, tmp_path, *extra, procs=procs)
        started.append(w)
        return w

    yield start
    for w in started:
        w.stop()


def make_pool(endpoint, namespace, **over):
    opts = dict(namespace=namespace, listen=[endpoint], batch_size=4, query_timeout_s=30.0, no_worker_timeout_s=60.0)
    opts.update(over)
    return SimPool(PoolOptions(**opts))


def assert_same_results(got, want):
    a, b = results_to_arrays(got, DEEPSIMHO_V1), results_to_arrays(want, DEEPSIMHO_V1)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_killed_worker_loses_no_job_and_duplicates_none(endpoint, namespace, workers):
    batch = cube_workload(600)
    jobs = batch.jobs(DEEPSIMHO_V1)
    want = simulate_configs(batch, DEEPSIMHO_V1)
    with make_pool(endpoint, namespace) as pool:
        pool.add_assets(batch.topology, batch.object)
        a = workers(endpoint, namespace)
        workers(endpoint, namespace)
        pool.wait_for_workers(2, 60)
        futures = pool.submit_many(jobs)
        wait_until(lambda: pool.counts["done"] >= 100, 60, "100 results")
        a.signal(signal.SIGKILL)  # mid-run, with batches in flight
        replacement = workers(endpoint, namespace)
        got = [f.result(timeout=120) for f in futures]
        stats = pool.stats()
        assert replacement.proc.poll() is None
    assert [r.job_id for r in got] == [j.job_id for j in jobs]
    assert stats["done"] == 600 and stats["failed"] == 0
    assert stats["retries"] >= 1, "the kill should have interrupted batches in flight"
    assert_same_results(got, want)


def test_stopped_worker_is_routed_around_within_the_timeout(endpoint, namespace, workers):
    batch = cube_workload(120, seed=1)
    timeout_s = 2.0
    # no audit: with two workers an audit of the healthy one's label can only run on the hung one, and the
    # pool's close would wait out its 60 s suspension for it (the routing is what this test is about)
    with make_pool(endpoint, namespace, query_timeout_s=timeout_s, suspend_s=60.0, audit_fraction=0.0) as pool:
        pool.add_assets(batch.topology, batch.object)
        hung = workers(endpoint, namespace)
        workers(endpoint, namespace)
        pool.wait_for_workers(2, 60)
        pool.map(batch.jobs(DEEPSIMHO_V1)[:8])  # both workers warm
        hung.signal(signal.SIGSTOP)
        got = pool.map(batch.jobs(DEEPSIMHO_V1))
        retries = pool.stats()["retries"]
        # the pool gave up on the hung worker once, at its query timeout, and sent it nothing more: what it
        # held (at most max_in_flight batches of batch_size) went to the other worker, once
        hung_id = next(w for w in pool.workers if f"-{hung.pid}-" in w)
        suspended = pool._workers[hung_id].suspended_until > time.monotonic()
        hung.signal(signal.SIGCONT)
    assert suspended
    assert 1 <= retries <= pool.options.max_in_flight_per_worker * pool.options.batch_size
    assert_same_results(got, simulate_configs(batch, DEEPSIMHO_V1))


def test_a_thousand_malformed_messages_over_zenoh_then_a_valid_batch(endpoint, namespace, workers):
    all_cases, (topo, obj, v) = cases(seed=2)
    # One request over the array size limit but under the message limit travels through Zenoh too.
    big = job_batch(dict(valid_job(topo, obj, v, "huge"), hand_verts=np.zeros((1_500_000, 3))))
    all_cases.append((packb(big, limits=__import__("protocol").Limits(max_array_bytes=64 << 20)),
                      ("error", "exceeds the limit")))
    assert len(all_cases) >= 1000
    keys = Keys(namespace)
    with make_pool(endpoint, namespace) as pool:
        pool.add_assets(topo, obj)
        w = workers(endpoint, namespace)
        pool.wait_for_workers(1, 60)
        (wid,) = pool.workers
        key = keys.worker_jobs(wid)

        def ask(payload):
            replies = list(pool.session.get(key, payload=payload, timeout=30.0))
            assert len(replies) == 1
            r = replies[0]
            return (True, r.ok.payload.to_bytes()) if r.ok is not None else (False, r.err.payload.to_bytes())

        for payload, expect in all_cases:
            ok, reply = ask(payload)
            if expect[0] == "error":
                assert not ok
                msg, _ = error_from_wire(unpackb(reply))
                assert msg and expect[1] in msg, (expect, msg)
            else:
                assert ok
                (r,) = results_from_wire(unpackb(reply))
                assert r.status == expect[1] and expect[2] in r.error, (expect, r.status, r.error)
        assert w.proc.poll() is None, w.log()
        ok, reply = ask(packb(job_batch(valid_job(topo, obj, v, "good"))))
        (r,) = results_from_wire(unpackb(reply))
        stats = json.loads(list(pool.session.get(keys.worker_stats(wid), timeout=5))[0].ok.payload.to_bytes())
    from helpers import job
    from simworker.engine import Simulator

    sim = Simulator()
    sim.add_hand_topology(topo)
    sim.add_object(obj)
    want = sim.simulate(job(v, topo, obj, job_id="good"))
    assert r.status == "ok" and r.displacement_m == want.displacement_m
    assert stats["bad_messages"] >= 500 and stats["jobs"] >= 450


def test_sigterm_finishes_the_batch_in_flight_then_exits(endpoint, namespace, workers):
    """Two batches reach the worker: it finishes the one it is simulating, hands the queued one back
    (the pool resends it to another worker) and exits cleanly. Whichever batch it is simulating when the
    signal lands (the first, or a later one when the signal comes after a batch ended), it ends on a whole
    batch and everything else is done elsewhere, with the same results."""
    batch = cube_workload(400, seed=3)
    with make_pool(endpoint, namespace, batch_size=100, max_in_flight_per_worker=2) as pool:
        pool.add_assets(batch.topology, batch.object)
        w = workers(endpoint, namespace)
        pool.wait_for_workers(1, 60)
        futures = pool.submit_many(batch.jobs(DEEPSIMHO_V1))
        # SIGTERM while the worker simulates a batch with the next queued behind it: its stats (answered by
        # another thread during the simulation) say one request waits
        wid = pool.workers[0]
        wait_until(lambda: worker_stats(pool, wid).get("queue_depth") == 1, 30, "the second batch queued")
        w.signal(signal.SIGTERM)
        assert w.proc.wait(30) == 0
        workers(endpoint, namespace)
        got = [f.result(timeout=60) for f in futures]
        stats = pool.stats()
    m = re.search(r"stopped after (\d+) jobs \((\d+) queued requests handed back\)", w.log())
    assert m, w.log()[-2000:]
    done_here, handed_back = int(m.group(1)), int(m.group(2))
    # whole batches only, not all of them: the one in flight finished, the rest simulated by the other worker
    assert done_here % 100 == 0 and 100 <= done_here < 400, done_here
    assert stats["retries"] >= 100 * handed_back
    assert stats["done"] == 400 and stats["failed"] == 0
    assert_same_results(got, simulate_configs(batch, DEEPSIMHO_V1))


def worker_stats(pool, wid) -> dict:
    for reply in pool.session.get(pool.keys.worker_stats(wid), timeout=2.0):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
    return {}


def test_no_workers_is_a_clear_error_not_a_hang(endpoint, namespace):
    batch = cube_workload(3)
    with make_pool(endpoint, namespace, no_worker_timeout_s=1.0) as pool:
        futures = pool.submit_many(batch.jobs(DEEPSIMHO_V1))
        t0 = time.monotonic()
        for f in futures:
            with pytest.raises(NoWorkersError, match="no simulation worker"):
                f.result(timeout=30)
        assert time.monotonic() - t0 < 10


def test_unserved_asset_is_an_error_for_that_job(endpoint, namespace, workers):
    batch = cube_workload(2)
    with make_pool(endpoint, namespace) as pool:
        pool.add_asset(batch.topology)  # the object is never served
        workers(endpoint, namespace, "--asset-timeout", "2")
        pool.wait_for_workers(1, 60)
        got = pool.map(batch.jobs(DEEPSIMHO_V1))
    assert [r.status for r in got] == ["error", "error"]
    assert f"unknown asset {batch.object.hash}" in got[0].error


def test_supervisor_restarts_a_dead_worker_process(endpoint, namespace, workers):
    batch = cube_workload(30)
    with make_pool(endpoint, namespace) as pool:
        pool.add_assets(batch.topology, batch.object)
        sup = workers(endpoint, namespace, procs=2)
        pool.wait_for_workers(2, 60)
        victim = pool.workers[0]
        pid = int(victim.split("-")[-2])
        import os

        os.kill(pid, signal.SIGKILL)
        wait_until(lambda: victim not in pool.workers and len(pool.workers) == 2, 60, "a replacement worker")
        got = pool.map(batch.jobs(DEEPSIMHO_V1))
        assert all(r.status == "ok" for r in got)
        assert sup.stop() == 0


def test_trainer_label_gives_the_same_file_as_simworker_simulate(tmp_path):
    batch = cube_workload(40, seed=4)
    cfg = tmp_path / "configs.npz"
    save_configs(cfg, batch)
    run = lambda *a: subprocess.run([sys.executable, "-m", *a], capture_output=True, text=True, timeout=180)
    p = run("simworker", "simulate", str(cfg), "--out", str(tmp_path / "sim.npz"), "--quiet")
    assert p.returncode == 0, p.stderr
    p = run("trainer", "label", str(cfg), "--out", str(tmp_path / "pool.npz"), "--local-workers", "2")
    assert p.returncode == 0, p.stderr
    assert "40 configurations" in p.stdout and "on 2 workers" in p.stdout
    assert (tmp_path / "sim.npz").read_bytes() == (tmp_path / "pool.npz").read_bytes()


def test_trainer_label_without_router_fails_in_one_line(tmp_path):
    batch = cube_workload(2)
    cfg = tmp_path / "configs.npz"
    save_configs(cfg, batch)
    dead = free_loopback_endpoint()
    p = subprocess.run([sys.executable, "-m", "trainer", "label", str(cfg), "--out", str(tmp_path / "r.npz"),
                        "--connect", dead, "--connect-timeout", "2"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines()[-1].startswith("trainer: error: could not open a Zenoh client session")
    assert not (tmp_path / "r.npz").exists()


def test_trainer_status_shows_the_live_pool(endpoint, namespace, workers):
    batch = cube_workload(12)
    with make_pool(endpoint, namespace, audit_fraction=0.5, audit_seed=0) as pool:
        pool.add_assets(batch.topology, batch.object)
        workers(endpoint, namespace)
        workers(endpoint, namespace)
        pool.wait_for_workers(2, 60)
        pool.map(batch.jobs(DEEPSIMHO_V1))
        assert pool.drain_audit(60)  # the audit's second answers are in too
        p = subprocess.run([sys.executable, "-m", "trainer", "status", "--connect", endpoint, "--namespace", namespace],
                           capture_output=True, text=True, timeout=60)
        pj = subprocess.run([sys.executable, "-m", "trainer", "status", "--connect", endpoint, "--namespace",
                             namespace, "--json"], capture_output=True, text=True, timeout=60)
        client_id = pool.client_id
    assert p.returncode == 0, p.stderr
    assert f"deepsimho/{namespace}: 2 workers, 1 pool clients" in p.stdout
    assert client_id in p.stdout
    data = json.loads(pj.stdout)
    (c,) = data["clients"]
    # every label once, and every audit's second answer
    assert c["audit"]["extra_sims"] > 0 and sum(w["jobs"] for w in data["workers"]) == 12 + c["audit"]["extra_sims"]
    for w in data["workers"]:
        assert {"labels_per_s", "latency_p50_s", "latency_p95_s", "asset_hits", "uptime_s", "errors"} <= set(w)
    assert c["done"] == 12 and c["workers"] == 2 and c["queue_depth"] == 0


def label_with_a_new_worker(endpoint, namespace, workers, batch, client_cache, worker_cache):
    """One configuration labelled by a worker started now with its own cache; (result, worker stats)."""
    with make_pool(endpoint, namespace, cache_dir=client_cache) as pool:
        pool.add_assets(batch.topology, batch.object)
        workers(endpoint, namespace, "--cache-dir", str(worker_cache))
        pool.wait_for_workers(1, 60)
        (r,) = pool.map(batch.jobs(DEEPSIMHO_V1))
        (wid,) = pool.workers
        stats = json.loads(list(pool.session.get(Keys(namespace).worker_stats(wid), timeout=5))[0].ok.payload.to_bytes())
    return r, stats


def test_workers_fetch_a_decomposition_instead_of_recomputing_it(endpoint, namespace, workers, tmp_path):
    import trimesh

    from protocol import HandTopology, ObjectMesh
    from simworker.configs import ConfigBatch
    from simworker.decompose import convex_pieces
    from helpers import pads

    a = trimesh.creation.box(extents=[0.06, 0.02, 0.02])
    b = trimesh.creation.box(extents=[0.02, 0.06, 0.02])
    b.apply_translation([0.02, 0.02, 0])
    m = a.union(b, engine="manifold")
    obj = ObjectMesh(m.vertices, m.faces, "L")
    ours, theirs = tmp_path / "client-cache", tmp_path / "worker-cache"
    pieces, source = convex_pieces(obj.verts, obj.faces, obj.hash, DEEPSIMHO_V1.decomposition, ours)
    assert source == "coacd"
    v, f, lab = pads(0.0)
    batch = ConfigBatch(HandTopology(f, lab), obj, np.array([v + [0, 0, 1.0]]), np.eye(3)[None], np.zeros((1, 3)))
    r, stats = label_with_a_new_worker(endpoint, namespace, workers, batch, ours, theirs)
    assert r.status == "ok"
    assert stats["decompositions"] == {"network": 1}
    assert [p.name for p in (theirs / "coacd").glob("*.npz")] == [p.name for p in (ours / "coacd").glob("*.npz")]


def test_shipped_library_decompositions_reach_workers_with_empty_caches(endpoint, namespace, workers, tmp_path):
    from simworker.configs import ConfigBatch
    from simworker.decompose import cache_path, cached_pieces, decomposition_key
    from trainer.hand import load_hand
    from trainer.objects import load_object
    from trainer.objects.decompositions import SHIPPED_CACHE_DIR

    mug = load_object("025_mug")  # 29 pieces, about 30 s of CoACD on this machine
    key = decomposition_key(mug.hash, DEEPSIMHO_V1.decomposition)
    shipped = cached_pieces(key, SHIPPED_CACHE_DIR)
    assert shipped is not None, (f"no shipped decomposition for the mug's key {key}: the library or CoACD "
                                 "changed; run `python -m trainer.objects.decompositions`")
    hand = load_hand()
    verts = hand.rest().verts.detach().double().numpy() + np.array([0.0, 0.0, 1.0])  # far from the object: falls
    batch = ConfigBatch(hand.topology(), mug.as_asset(), verts, np.eye(3)[None], np.zeros((1, 3)))
    ours, theirs = tmp_path / "client-cache", tmp_path / "worker-cache"
    r, stats = label_with_a_new_worker(endpoint, namespace, workers, batch, ours, theirs)
    # Free fall for the whole run: the profile's sd_cap_m, |g| dt^2 n (n + 1) / 2 = 0.19796 m (semi-implicit
    # Euler from rest). Nothing touches the mug and gravity applies no torque, so its origin falls with its
    # centre of mass; the worker steps in float64, so what is left is rounding (4e-16 m measured). 1 um
    # still fails a wrong step count (one step: 4 mm), timestep or gravity, or any contact with the hand.
    assert r.status == "ok" and not r.contact
    assert r.displacement_m == pytest.approx(DEEPSIMHO_V1.sd_cap_m, abs=1e-6), r.displacement_m - DEEPSIMHO_V1.sd_cap_m
    assert DEEPSIMHO_V1.sd_cap_m == pytest.approx(0.19796, abs=1e-9)
    assert stats["decompositions"] == {"network": 1}
    got = cached_pieces(key, theirs)
    assert len(got) == len(shipped) and all(np.array_equal(a[0], b[0]) for a, b in zip(got, shipped))
    assert not cache_path(key, ours).exists()  # served from the shipped folder, not from the client's cache
